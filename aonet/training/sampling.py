"""Data order and the datasets the training loop reads: a pure function of (seed, step).

Step s takes items [s*B, (s+1)*B) of an endless stream of per-epoch permutations drawn from
`np.random.default_rng([seed, epoch])`, and every item is loaded with `ds.set_epoch(epoch)` (the dataset seeds its
own sampling from (seed, epoch, index)). So a resumed run rebuilds exactly the batches an uninterrupted run would
see, for any number of workers. `train.batch_size` is the *global* batch: under DDP each of W ranks loads a
contiguous 1/W of it.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from aonet.config import Config
from aonet.errors import AonetError


def step_indices(n: int, batch_size: int, seed: int, step: int) -> list[tuple[int, int]]:
    """The (epoch, index) pairs of global batch `step`: items [step*B, (step+1)*B) of the stream of
    per-epoch permutations of range(n), permutation e drawn from `default_rng([seed, e])`. Pure function."""
    out = []
    start = step * batch_size
    for pos in range(start, start + batch_size):
        epoch, offset = divmod(pos, n)
        out.append((epoch, int(_permutation(n, seed, epoch)[offset])))
    return out


_PERM_CACHE: dict[tuple[int, int, int], np.ndarray] = {}
"""The last few permutations drawn, by (n, seed, epoch): a batch rarely spans more than two epochs."""


def _permutation(n: int, seed: int, epoch: int) -> np.ndarray:
    key = (n, seed, epoch)
    if key not in _PERM_CACHE:
        if len(_PERM_CACHE) > 8:
            _PERM_CACHE.clear()
        _PERM_CACHE[key] = np.random.default_rng([seed, epoch]).permutation(n)
    return _PERM_CACHE[key]


class StepBatchSampler(Sampler[list[tuple[int, int]]]):
    """Yields this rank's share of the global batches of steps [start, stop) (see `step_indices`).

    Rank r of W takes the contiguous slice [r*B/W, (r+1)*B/W) of each global batch of B items.
    """

    def __init__(
        self, n: int, batch_size: int, seed: int, start: int, stop: int, rank: int = 0, world: int = 1
    ):
        if batch_size % world:
            raise AonetError(f"train.batch_size={batch_size} is not divisible by the world size {world}")
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.start, self.stop, self.rank, self.world = start, stop, rank, world

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        for step in range(self.start, self.stop):
            yield self.share(step)

    def share(self, step: int) -> list[tuple[int, int]]:
        """This rank's (epoch, index) keys of global batch `step`."""
        share = self.batch_size // self.world
        return step_indices(self.n, self.batch_size, self.seed, step)[
            self.rank * share : (self.rank + 1) * share
        ]

    def __len__(self) -> int:
        return max(0, self.stop - self.start)


class TrainItems(Dataset):
    """Maps an (epoch, index) key to the wrapped dataset's item at that epoch; keeps the training keys only
    (image (3, H, W), points (T, 3), occupancies (T,))."""

    def __init__(self, ds: Any):
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, key: tuple[int, int]) -> dict[str, torch.Tensor]:
        epoch, idx = key
        self.ds.set_epoch(epoch)
        item = self.ds[idx]
        return {k: item[k] for k in ("image", "points", "occupancies")}


class ValItems(Dataset):
    """Validation items (epoch 0 always) with points_iou subsampled to `n_iou` points without replacement
    (a fixed choice per shape from `default_rng([seed, index])`; None = all)."""

    def __init__(self, ds: Any, n_iou: int | None, seed: int, indices: Sequence[int] | None = None):
        self.ds, self.n_iou, self.seed = ds, n_iou, seed
        self.indices = list(range(len(ds))) if indices is None else list(indices)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        idx = self.indices[i]
        if hasattr(self.ds, "set_epoch"):
            self.ds.set_epoch(0)
        item = self.ds[idx]
        pts, occ = item["points_iou"], item["occupancies_iou"]
        if self.n_iou is not None and self.n_iou < len(pts):
            choice = np.sort(
                np.random.default_rng([self.seed, idx]).choice(len(pts), self.n_iou, replace=False)
            )
            pts, occ = pts[choice], occ[choice]
        return {
            "image": item["image"],
            "points": item["points"],
            "occupancies": item["occupancies"],
            "points_iou": pts,
            "occupancies_iou": occ,
        }


def default_datasets(cfg: Config) -> tuple[Any, Any]:
    """The train split (random view per item) and val split (view 0, with points_iou) of `cfg.data.root`.

    Raises:
        FileNotFoundError: no dataset folder at `cfg.data.root`.
    """
    from aonet.data import ShapeNetDataset

    root = Path(cfg.data.root)
    if not root.is_dir():
        raise FileNotFoundError(
            f"data.root {root}: no such dataset folder (build one with `aonet build-data`)"
        )
    cats = list(cfg.data.categories) or None
    common = dict(
        categories=cats, img_size=cfg.data.img_size, n_points=cfg.data.n_points, seed=cfg.train.seed,
        cache_mb=cfg.data.cache_mb,
    )  # fmt: skip
    train_ds = ShapeNetDataset(root, cfg.data.train_split, random_view=True, **common)
    val_ds = ShapeNetDataset(root, cfg.data.val_split, random_view=False, with_points_iou=True, **common)
    return train_ds, val_ds
