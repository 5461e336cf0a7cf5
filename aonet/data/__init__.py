"""Data: ONet's ShapeNet layout (dataset), a mesh -> layout builder, Choy-style renders, a synthetic set.

Names are imported lazily so that ``import aonet.data`` (and the CLI) stays light; the dataset pulls in torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "SYNSETS": "aonet.data.categories",
    "NAMES": "aonet.data.categories",
    "resolve_category": "aonet.data.categories",
    "ShapeNetDataset": "aonet.data.shapenet",
    "load_sample_dir": "aonet.data.shapenet",
    "BuildSettings": "aonet.data.build",
    "BuildSummary": "aonet.data.build",
    "MeshError": "aonet.data.build",
    "build_dataset": "aonet.data.build",
    "build_synthetic": "aonet.data.build",
    "collect_meshes": "aonet.data.build",
    "normalized_world_mat": "aonet.data.render",
    "input_frame_world_mat": "aonet.data.render",
    "split_models": "aonet.data.build",
    "write_shape": "aonet.data.build",
    "Renderer": "aonet.data.render",
    "choy_cameras": "aonet.data.render",
    "intrinsics": "aonet.data.render",
    "look_at": "aonet.data.render",
    "project": "aonet.data.render",
    "render_views": "aonet.data.render",
    "FAMILIES": "aonet.data.synthetic",
    "generate_shape": "aonet.data.synthetic",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'aonet.data' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
