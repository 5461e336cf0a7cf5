"""The per-category ensemble manifest: which run reconstructs which category, the router, and a fallback.

A manifest is JSON::

    {"categories": {"chair": "runs/chair", "03636649": "runs/lamp"},
     "router": "runs/router", "fallback": "runs/all-classes", "threshold": 0.5}

Categories are names or synset ids; paths are relative to the manifest's folder unless absolute. "router" is
needed when there are several categories; "fallback" (an all-class run) is optional: images whose top router
probability is under "threshold" use it. The paper's final ensemble is attn 1-2 for every class except bench,
display and lamp (attn 3-4). `aonet.reconstruct.Reconstructor.from_ensemble` loads a manifest.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aonet.errors import AonetError


@dataclass
class EnsembleManifest:
    """A parsed manifest with resolved paths."""

    categories: dict[str, Path]
    """synset id -> run folder."""
    router: Path | None
    fallback: Path | None
    threshold: float
    source: str
    """Where it was read from (for messages)."""


def _path(value: Any, base: Path, where: str) -> Path:
    if not isinstance(value, str) or not value:
        raise AonetError(f"{where}: expected a path string, got {value!r}")
    p = Path(value).expanduser()
    return p if p.is_absolute() else base / p


KEYS = ("categories", "router", "fallback", "threshold")
"""The keys a manifest may hold."""


def _read(manifest: str | os.PathLike | dict[str, Any]) -> tuple[dict[str, Any], Path, str]:
    """(the manifest's JSON object, the folder its paths are relative to, its name for messages)."""
    if isinstance(manifest, dict):
        data, base, source = manifest, Path.cwd(), "<manifest>"
    else:
        path = Path(manifest)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such ensemble manifest")
        try:
            data = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise AonetError(f"{path}: not valid JSON ({exc})") from None
        base, source = path.parent, str(path)
    if not isinstance(data, dict):
        raise AonetError(f"{source}: expected a JSON object")
    unknown = set(data) - set(KEYS)
    if unknown:
        raise AonetError(
            f"{source}: unknown key(s) {', '.join(sorted(unknown))} (expected {', '.join(KEYS)})"
        )
    return data, base, source


def _threshold(data: dict[str, Any], source: str) -> float:
    try:
        threshold = float(data.get("threshold", 0.5))
    except (TypeError, ValueError):
        raise AonetError(f"{source}: threshold must be a number in [0, 1]") from None
    if not 0.0 <= threshold <= 1.0:
        raise AonetError(f"{source}: threshold must be in [0, 1], got {threshold}")
    return threshold


def _check_runs(spec: EnsembleManifest) -> None:
    """Refuse a manifest with nothing to reconstruct with, several categories without a router, or a missing folder."""
    source = spec.source
    if not spec.categories and spec.fallback is None:
        raise AonetError(f"{source}: no category models and no fallback")
    if len(spec.categories) > 1 and spec.router is None:
        raise AonetError(f"{source}: {len(spec.categories)} category models need a 'router'")
    for where, p in [
        *((f"categories.{k}", v) for k, v in spec.categories.items()),
        ("router", spec.router),
        ("fallback", spec.fallback),
    ]:
        if p is not None and not p.is_dir():
            raise FileNotFoundError(f"{source}: {where}: no such folder {p}")


def load_manifest(manifest: str | os.PathLike | dict[str, Any]) -> EnsembleManifest:
    """Parse and check an ensemble manifest (a JSON file path, or the dict itself with paths relative to the
    current directory).

    Raises:
        FileNotFoundError: the manifest or a folder it names does not exist.
        AonetError: malformed JSON, unknown keys, an unknown category, a bad threshold, several categories
            without a router.
    """
    from aonet.data.categories import resolve_category

    data, base, source = _read(manifest)
    cats = data.get("categories") or {}
    if not isinstance(cats, dict):
        raise AonetError(f"{source}: 'categories' must map category names or synsets to run folders")
    categories = {resolve_category(k): _path(v, base, f"{source}: categories.{k}") for k, v in cats.items()}
    router = _path(data["router"], base, f"{source}: router") if data.get("router") else None
    fallback = _path(data["fallback"], base, f"{source}: fallback") if data.get("fallback") else None
    spec = EnsembleManifest(
        categories=categories,
        router=router,
        fallback=fallback,
        threshold=_threshold(data, source),
        source=source,
    )
    _check_runs(spec)
    return spec


def write_manifest(
    path: str | os.PathLike,
    categories: dict[str, str | os.PathLike],
    *,
    router: str | os.PathLike | None = None,
    fallback: str | os.PathLike | None = None,
    threshold: float = 0.5,
) -> Path:
    """Write a manifest JSON atomically (paths stored as given)."""
    from aonet.fileio import atomic_write_json

    data: dict[str, Any] = {"categories": {k: str(v) for k, v in categories.items()}}
    if router is not None:
        data["router"] = str(router)
    if fallback is not None:
        data["fallback"] = str(fallback)
    data["threshold"] = threshold
    atomic_write_json(path, data)
    return Path(path)
