"""aonet: single-image 3D reconstruction with attention-based Occupancy Networks (Salvi et al., IJCNN 2020).

Public API (imported lazily, so `import aonet` and the CLI start fast):
    build_model, load_model, save_model, get_config, OccupancyNetwork, Config, ModelConfig, AonetError, train,
    Reconstructor, reconstruct_files
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "build_model": "aonet.models",
    "OccupancyNetwork": "aonet.models",
    "load_model": "aonet.checkpoint",
    "save_model": "aonet.checkpoint",
    "get_config": "aonet.config",
    "Config": "aonet.config",
    "ModelConfig": "aonet.config",
    "AonetError": "aonet.errors",
    "train": "aonet.training",
    "Reconstructor": "aonet.reconstruct",
    "reconstruct_files": "aonet.reconstruct",
}

__all__ = list(_EXPORTS)

if (
    "torch" not in __import__("sys").modules
):  # the OpenMP wait policy must be in the environment before torch loads
    from aonet import threads as _threads

    _threads.configure_process()


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'aonet' has no attribute {name!r}")
