"""Dataset over ONet's preprocessed ShapeNet layout (the public release, or what `aonet build-data` writes).

Layout (ONet's released data, as im2mesh's `data/core.py` `Shapes3dDataset` and `data/fields.py` read it):
``<root>/<synset>/<model>/{points.npz, pointcloud.npz, img_choy2016/}`` with split lists
``<root>/<synset>/{train,val,test}.lst``. Per-item randomness (view, point subsample, float16 jitter) comes from
``np.random.default_rng([seed, epoch, idx])``, so an item depends only on (seed, epoch, idx), never on the
DataLoader's worker count or order; call `set_epoch` once per epoch.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from aonet.data.categories import NAMES, SYNSETS, resolve_category
from aonet.data.render import IMAGE_DIR, normalized_world_mat
from aonet.data.splits import read_split_list
from aonet.errors import AonetError
from aonet.images import to_tensor

__all__ = ["SYNSETS", "ShapeNetDataset", "load_sample_dir", "resolve_category"]

#: standard deviation of the jitter added to float16 points (ONet's PointsField)
F16_JITTER = 1e-4
_IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png")


def _load_npz(path: Path, keys: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Read `keys` (and those of `optional` that exist) from an .npz file; errors name the file and the problem."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing")
    try:
        with np.load(path) as data:
            missing = [k for k in keys if k not in data.files]
            if missing:
                raise AonetError(f"{path}: corrupt (no {', '.join(missing)}; has {', '.join(data.files)})")
            return {k: data[k] for k in keys + optional if k in data.files}
    except AonetError:
        raise
    except Exception as exc:  # zipfile.BadZipFile, ValueError, EOFError, OSError ...
        raise AonetError(f"{path}: corrupt ({type(exc).__name__}: {exc})") from exc


def _unpack_occupancies(occ: np.ndarray, n: int, path: Path) -> np.ndarray:
    """(n,) bool from ONet's packbits uint8 (ceil(n/8),) or from an unpacked array of n values."""
    if occ.dtype == np.uint8 and occ.shape == ((n + 7) // 8,) and n > 1:
        return np.unpackbits(occ)[:n].astype(bool)
    if occ.shape == (n,):
        return occ.astype(bool)
    raise AonetError(f"{path}: corrupt (occupancies of shape {occ.shape} for {n} points)")


def _load_points(model_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """points (N,3) as stored (float16 in the release), occupancies (N,) bool, loc (3,), scale ()."""
    path = model_dir / "points.npz"
    data = _load_npz(path, ("points", "occupancies"), optional=("loc", "scale"))
    points = data["points"]
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise AonetError(f"{path}: corrupt (points of shape {points.shape}, expected (N, 3))")
    occ = _unpack_occupancies(data["occupancies"], len(points), path)
    loc = np.asarray(data.get("loc", np.zeros(3)), dtype=np.float64).reshape(3)
    scale = np.asarray(data.get("scale", 1.0), dtype=np.float64).reshape(())
    return points, occ, loc, scale


def _load_pointcloud(model_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """Surface points (M,3) and normals (M,3) as float32."""
    path = model_dir / "pointcloud.npz"
    data = _load_npz(path, ("points", "normals"))
    if (
        data["points"].shape != data["normals"].shape
        or data["points"].ndim != 2
        or data["points"].shape[1] != 3
    ):
        raise AonetError(f"{path}: corrupt (points {data['points'].shape}, normals {data['normals'].shape})")
    return data["points"].astype(np.float32), data["normals"].astype(np.float32)


def load_sample_dir(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Load one model folder (no split, no randomness) for evaluation.

    Args:
        path: ``<root>/<synset>/<model>`` folder.

    Returns:
        dict of numpy arrays, all in the normalised object frame: "points" (N, 3) float32 (no jitter),
        "occupancies" (N,) bool, "pointcloud" (M, 3) float32, "normals" (M, 3) float32, "loc" (3,) float32 and
        "scale" () float32 (input frame = normalised * scale + loc).

    Raises:
        FileNotFoundError / AonetError naming the missing or corrupt file.
    """
    model_dir = Path(path)
    if not model_dir.is_dir():
        raise FileNotFoundError(f"{model_dir}: no such model folder")
    points, occ, loc, scale = _load_points(model_dir)
    surface, normals = _load_pointcloud(model_dir)
    return {
        "points": points.astype(np.float32),
        "occupancies": occ,
        "pointcloud": surface,
        "normals": normals,
        "loc": loc.astype(np.float32),
        "scale": scale.astype(np.float32),
    }


def _load_image(path: Path, size: int) -> torch.Tensor:
    """(3, size, size) float32 in [0, 1], bilinearly resized, RGB (alpha composited on white)."""
    from PIL import Image

    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing")
    try:
        with Image.open(path) as img:
            if img.mode in ("RGBA", "LA") or (img.mode == "P" and "transparency" in img.info):
                img = img.convert("RGBA")
                white = Image.new("RGBA", img.size, (255, 255, 255, 255))
                img = Image.alpha_composite(white, img)
            img = img.convert("RGB")
            if img.size != (size, size):
                img = img.resize((size, size), Image.BILINEAR)
            return to_tensor(img)
    except OSError as exc:
        raise AonetError(f"{path}: corrupt image ({exc})") from exc


def _list_views(image_dir: Path) -> list[str]:
    """The image files of a model's view folder, sorted (FileNotFoundError when there is none)."""
    views = (
        sorted(p.name for p in image_dir.iterdir() if p.suffix.lower() in _IMAGE_EXTENSIONS)
        if image_dir.is_dir()
        else []
    )
    if not views:
        raise FileNotFoundError(f"{image_dir}: no images")
    return views


class ShapeNetDataset(Dataset):
    """ONet's ShapeNet samples: an image, subsampled occupancy points, and optionally evaluation fields.

    Args:
        root: dataset root (contains metadata.yaml and one folder per category).
        split: "train", "val", "test" (any name with ``<synset>/<split>.lst`` files).
        categories: synset ids or names ("chair", "03001627", or a name from metadata.yaml / a folder name),
            or one comma-separated string; None: the categories of metadata.yaml that have a folder, or every
            folder of `root` when none does.
        img_size: the image is resized to img_size x img_size.
        n_points: occupancy points per item, drawn uniformly with replacement from the stored 100k.
        random_view: pick one of the views at random (ONet's training); default: split == "train". Otherwise view
            0 ("000.jpg").
        with_points_iou: add all stored points / occupancies (no jitter) for IoU.
        with_pointcloud: add the surface point cloud and normals.
        with_camera: add the chosen view's K and [R | t], with [R | t] for the normalised frame of the points
            (ONet's ``fix_Rt_camera`` applied to the stored input-frame matrix with loc/scale).
        skip_bad: models with a missing file are dropped at construction and models with an unreadable file are
            replaced by the next good one at load time, each with a warning; `bad` lists them. If False (the
            default) a missing or corrupt file raises an error naming it.
        seed: seed of the per-item randomness.
        cache_mb: keep what is read from the files (the view list, points.npz, point clouds, decoded and resized
            images) in memory, up to this many MiB per process (0: none). Items are the same with or without it
            (each call still draws its own view and subsample); a set that fits is read from disk only once, which
            makes a small set's epochs several times cheaper (`aonet quickstart`). When the budget is spent,
            further files are read each time, as without a cache.

    Items (torch tensors unless noted), all points in the normalised object frame ([-0.55, 0.55]^3 box):
        "image" (3, img_size, img_size) float32 in [0, 1]; "points" (n_points, 3) float32 (float16 data get
        N(0, 1e-4) jitter); "occupancies" (n_points,) float32 in {0, 1}; optional "points_iou" (N, 3) and
        "occupancies_iou" (N,) float32; "pointcloud" and "normals" (M, 3) float32; "camera_mat" (3, 3) and
        "world_mat" (3, 4) float32; "category" str synset, "category_index" int into `categories`, "model" str,
        "view" int.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str,
        categories: list[str] | tuple[str, ...] | str | None = None,
        *,
        img_size: int = 224,
        n_points: int = 2048,
        random_view: bool | None = None,
        with_points_iou: bool = False,
        with_pointcloud: bool = False,
        with_camera: bool = False,
        skip_bad: bool = False,
        seed: int = 0,
        cache_mb: float = 0.0,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: no such dataset folder")
        self.split = split
        self.img_size = int(img_size)
        self.n_points = int(n_points)
        self.random_view = (split == "train") if random_view is None else bool(random_view)
        self.with_points_iou = with_points_iou
        self.with_pointcloud = with_pointcloud
        self.with_camera = with_camera
        self.skip_bad = skip_bad
        self.seed = int(seed)
        self.epoch = 0
        self.cache_mb = float(cache_mb)
        self._cache: dict[tuple, Any] = {}
        self._cache_left = int(self.cache_mb * 2**20)
        #: (synset, model id, reason) of each model skipped so far (in this process: DataLoader workers keep
        #: their own copies)
        self.bad: list[tuple[str, str, str]] = []

        metadata = self._read_metadata()
        self.categories: list[str] = sorted(self._resolve_categories(categories, metadata))
        self.category_names: dict[str, str] = {
            c: NAMES.get(c) or str(metadata.get(c, {}).get("name", c)).split(",")[0] for c in self.categories
        }
        self._category_index = {c: i for i, c in enumerate(self.categories)}
        self.models: list[tuple[str, str]] = []
        for cat in self.categories:
            list_path = self.root / cat / f"{split}.lst"
            if not list_path.is_file():
                raise FileNotFoundError(
                    f"{list_path}: missing split list for category {cat} ({self.category_names[cat]})"
                )
            self.models += [(cat, m) for m in read_split_list(list_path)]
        if skip_bad:
            self._drop_incomplete()

    # ------------------------------------------------------------------------------------------ setup
    def _read_metadata(self) -> dict[str, Any]:
        path = self.root / "metadata.yaml"
        if not path.is_file():
            return {}
        import yaml

        try:
            meta = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise AonetError(f"{path}: corrupt ({exc})") from exc
        if not isinstance(meta, dict):
            raise AonetError(f"{path}: corrupt (expected a mapping of category ids)")
        return {str(k): (v if isinstance(v, dict) else {}) for k, v in meta.items()}

    def _resolve_categories(self, categories, metadata: dict[str, Any]) -> list[str]:
        if categories is None:
            # metadata.yaml of the release lists all 13 classes; users often download a subset
            folders = [p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith(".")]
            found = [c for c in metadata if c in folders] or folders
            if not found:
                raise AonetError(f"{self.root}: no category folders")
            return found
        if isinstance(categories, str):
            categories = [c for c in categories.split(",") if c.strip()]
        resolved = []
        for name in categories:
            name = str(name).strip()
            if (self.root / name).is_dir():
                resolved.append(name)
                continue
            by_meta = [
                k for k, v in metadata.items() if name.lower() in str(v.get("name", "")).lower().split(",")
            ]
            if by_meta:
                resolved.append(by_meta[0])
                continue
            synset = resolve_category(name)  # raises for unknown names
            if not (self.root / synset).is_dir():
                raise FileNotFoundError(f"{self.root / synset}: missing category folder for {name!r}")
            resolved.append(synset)
        return list(dict.fromkeys(resolved))

    def _required_files(self, model_dir: Path) -> list[Path]:
        files = [model_dir / "points.npz", model_dir / IMAGE_DIR]
        if self.with_pointcloud:
            files.append(model_dir / "pointcloud.npz")
        if self.with_camera:
            files.append(model_dir / IMAGE_DIR / "cameras.npz")
        return files

    def _drop_incomplete(self) -> None:
        kept = []
        for cat, model in self.models:
            missing = [f for f in self._required_files(self.root / cat / model) if not f.exists()]
            if missing:
                self.bad.append((cat, model, f"{missing[0]}: missing"))
            else:
                kept.append((cat, model))
        if len(kept) < len(self.models):
            n = len(self.models) - len(kept)
            examples = "; ".join(reason for _, _, reason in self.bad[:3])
            warnings.warn(
                f"ShapeNetDataset: skipped {n} of {len(self.models)} models with missing files ({examples})",
                stacklevel=3,
            )
        if not kept:
            raise AonetError(f"{self.root}: no usable models in split {self.split!r}")
        self.models = kept

    # ------------------------------------------------------------------------------------------ cache
    def _cached(self, key: tuple, load, nbytes=lambda value: sum(np.asarray(v).nbytes for v in value)):
        """`load()`, kept under `key` while the cache budget lasts (a failed load is not kept)."""
        if key in self._cache:
            return self._cache[key]
        value = load()
        size = nbytes(value) + 256  # + the key and containers, roughly
        if size <= self._cache_left:
            self._cache[key], self._cache_left = value, self._cache_left - size
        return value

    def __getstate__(self) -> dict[str, Any]:
        """Pickled (DataLoader workers under spawn) without the cache: each process fills its own."""
        state = dict(self.__dict__)
        state["_cache"], state["_cache_left"] = {}, int(self.cache_mb * 2**20)
        return state

    # ------------------------------------------------------------------------------------------ items
    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose random views / subsamples items use (seeded by (seed, epoch, idx))."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.models)

    def first_per_category(self, limit: int | None) -> list[int]:
        """Indices of the first `limit` shapes of each category, in dataset order (all indices if None)."""
        if limit is None:
            return list(range(len(self.models)))
        taken: dict[str, int] = {}
        kept = []
        for i, (synset, _) in enumerate(self.models):
            if taken.get(synset, 0) < limit:
                taken[synset] = taken.get(synset, 0) + 1
                kept.append(i)
        return kept

    def __getitem__(self, idx: int) -> dict[str, Any]:
        if not 0 <= idx < len(self.models):
            raise IndexError(f"index {idx} out of range for {len(self.models)} models")
        if not self.skip_bad:
            return self._load(idx)
        for attempt in range(len(self.models)):
            j = (idx + attempt) % len(self.models)
            try:
                return self._load(j)
            except (AonetError, FileNotFoundError) as exc:
                cat, model = self.models[j]
                if (cat, model) not in {(c, m) for c, m, _ in self.bad}:  # warn once per model
                    self.bad.append((cat, model, str(exc)))
                    warnings.warn(f"ShapeNetDataset: skipping {cat}/{model}: {exc}", stacklevel=2)
        raise AonetError(f"{self.root}: every model of split {self.split!r} failed to load")

    def _load(self, idx: int) -> dict[str, Any]:
        cat, model = self.models[idx]
        model_dir = self.root / cat / model
        rng = np.random.default_rng([self.seed, self.epoch, idx])

        image_dir = model_dir / IMAGE_DIR
        views = self._cached(("views", idx), lambda: _list_views(image_dir), lambda v: 64 * len(v))
        view = int(rng.integers(len(views))) if self.random_view else 0
        image = self._cached(
            ("image", idx, view),
            lambda: _load_image(image_dir / views[view], self.img_size),
            lambda t: t.numel() * t.element_size(),
        )
        item: dict[str, Any] = {
            "image": image.clone() if self.cache_mb > 0 else image,  # a caller may change its item in place
            "category": cat,
            "category_index": self._category_index[cat],
            "model": model,
            "view": view,
        }

        points, occ, loc, scale = self._cached(("points", idx), lambda: _load_points(model_dir))
        choice = rng.integers(len(points), size=self.n_points)
        sub = points[choice].astype(np.float32)
        if points.dtype == np.float16:
            sub += (F16_JITTER * rng.standard_normal(sub.shape)).astype(np.float32)
        item["points"] = torch.from_numpy(sub)
        item["occupancies"] = torch.from_numpy(occ[choice].astype(np.float32))
        if self.with_points_iou:
            item["points_iou"] = torch.from_numpy(points.astype(np.float32))
            item["occupancies_iou"] = torch.from_numpy(occ.astype(np.float32))
        if self.with_pointcloud:
            surface, normals = self._cached(("pointcloud", idx), lambda: _load_pointcloud(model_dir))
            item["pointcloud"] = torch.from_numpy(surface.copy() if self.cache_mb > 0 else surface)
            item["normals"] = torch.from_numpy(normals.copy() if self.cache_mb > 0 else normals)
        if self.with_camera:
            path = image_dir / "cameras.npz"
            index = int(Path(views[view]).stem) if Path(views[view]).stem.isdigit() else view
            cams = _load_npz(path, (f"camera_mat_{index}", f"world_mat_{index}"))
            world_mat = normalized_world_mat(
                cams[f"world_mat_{index}"].astype(np.float64)[:3, :4], loc, float(scale)
            )
            item["camera_mat"] = torch.from_numpy(cams[f"camera_mat_{index}"].astype(np.float32)[:3, :3])
            item["world_mat"] = torch.from_numpy(world_mat.astype(np.float32))
        return item
