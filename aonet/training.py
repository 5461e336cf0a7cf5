"""Training loop: `train(cfg, out_dir) -> run_dir`, resumable bit for bit, single process or DDP (`torchrun`).

Loss (REFERENCE §2): binary cross-entropy on the occupancy logits, summed over the T sampled points of a shape
and averaged over the batch. Data order and sampling are a pure function of (seed, step): step s takes items
[s*B, (s+1)*B) of an endless stream of per-epoch permutations drawn from `np.random.default_rng([seed, epoch])`,
and every item is loaded with `ds.set_epoch(epoch)` (the dataset seeds its own sampling from (seed, epoch, index)).
So a resumed run rebuilds exactly the batches an uninterrupted run would see, for any number of workers, and
`train.batch_size` is the *global* batch: under DDP each of W ranks loads a contiguous 1/W of it, gradients
are averaged, and BatchNorm statistics are synchronised over the ranks (`sync_bn`), so a W-process run follows
the single-process curve up to floating-point summation order.

A run directory holds:
    config.json, model.safetensors   best model by `train.select_metric` (written by `aonet.checkpoint.save_model`)
    checkpoints/latest.safetensors   resumable state every `train.checkpoint_every` steps and at the end
    log.jsonl                        one JSON object per train log / validation event
    summary.json                     final step, best step and metric, stop reason, timing
    tb/                              TensorBoard scalars and rendered predictions
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import random
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader, Dataset, Sampler

from aonet import threads
from aonet.checkpoint import (
    CONFIG_FILE,
    MODEL_FILE,
    atomic_write_json,
    load_checkpoint,
    read_config,
    save_checkpoint,
    save_model,
    set_rng_state,
)
from aonet.config import Config, apply_overrides, config_from_dict, config_to_dict, get_config
from aonet.device import keep_freed_memory, select_device
from aonet.errors import EXIT_REQUEUE, EXIT_SIGTERM, AonetError, Interrupted
from aonet.fileio import atomic_write_text

log = logging.getLogger("aonet.training")

LATEST = Path("checkpoints") / "latest.safetensors"
LOG_FILE = "log.jsonl"
SUMMARY_FILE = "summary.json"
TRAIN_CONFIG_FILE = "train_config.json"
#: config fields that may differ between a run and its resumption (they do not change the result)
RUNTIME_FIELDS = ("train.max_steps", "train.max_time", "data.root", "data.workers", "train.device")


class TrainingDiverged(AonetError):
    """The training loss became NaN or infinite; the run stopped and kept its last good checkpoint."""


# ------------------------------------------------------------------------------------------------ basics


def occupancy_loss(logits: torch.Tensor, occupancies: torch.Tensor) -> torch.Tensor:
    """ONet's loss: BCE with logits, summed over points, mean over the batch.

    Args:
        logits: (B, T) occupancy log-odds (any float dtype; computed in float32).
        occupancies: (B, T) targets in {0, 1}.

    Returns:
        scalar float32 tensor.
    """
    bce = F.binary_cross_entropy_with_logits(logits.float(), occupancies.float(), reduction="none")
    return bce.sum(-1).mean()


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

    def __init__(self, n: int, batch_size: int, seed: int, start: int, stop: int, rank: int = 0, world: int = 1):
        if batch_size % world:
            raise AonetError(f"train.batch_size={batch_size} is not divisible by the world size {world}")
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.start, self.stop, self.rank, self.world = start, stop, rank, world

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        share = self.batch_size // self.world
        for step in range(self.start, self.stop):
            yield step_indices(self.n, self.batch_size, self.seed, step)[self.rank * share : (self.rank + 1) * share]

    def __len__(self) -> int:
        return max(0, self.stop - self.start)


class _TrainItems(Dataset):
    """Maps an (epoch, index) key to the wrapped dataset's item at that epoch; keeps the training keys only."""

    def __init__(self, ds: Any):
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, key: tuple[int, int]) -> dict[str, torch.Tensor]:
        epoch, idx = key
        self.ds.set_epoch(epoch)
        item = self.ds[idx]
        return {k: item[k] for k in ("image", "points", "occupancies")}


class _ValItems(Dataset):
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
            choice = np.sort(np.random.default_rng([self.seed, idx]).choice(len(pts), self.n_iou, replace=False))
            pts, occ = pts[choice], occ[choice]
        return {"image": item["image"], "points": item["points"], "occupancies": item["occupancies"],
                "points_iou": pts, "occupancies_iou": occ}


def _autocast(device: torch.device, amp: str):
    if amp == "none":
        return contextlib.nullcontext()
    dtype = torch.bfloat16 if amp == "bf16" else torch.float16
    return torch.autocast(device_type=device.type, dtype=dtype)


# ------------------------------------------------------------------------------------------------ validation


@torch.no_grad()
def validate(
    model: nn.Module,
    loader: Any,
    *,
    threshold: float = 0.2,
    device: torch.device | str = "cpu",
    amp: str = "none",
    chunk_points: int = 400_000,
) -> dict[str, float]:
    """Validation loss (on the sampled "points") and IoU of the network at probability `threshold` on
    "points_iou", in eval mode. Sums over shapes; divide by "n" for means (kept as sums for DDP reduction).

    Args:
        model: an OccupancyNetwork (unwrapped).
        loader: iterable of collated batches with image (B,3,H,W), points (B,T,3), occupancies (B,T),
            points_iou (B,N,3), occupancies_iou (B,N).
        chunk_points: decode at most about this many points per call (B * chunk), to bound memory.

    Returns:
        {"loss_sum", "iou_sum", "n"}: per-shape loss (summed over its T points) and IoU, summed over shapes.
        A shape whose prediction and ground truth are both empty counts IoU 1.
    """
    device = torch.device(device)
    was_training = model.training
    model.eval()
    logit_tau = math.log(threshold) - math.log1p(-threshold)
    loss_sum = iou_sum = 0.0
    n = 0
    for batch in loader:
        images = batch["image"].to(device)
        b = images.shape[0]
        with _autocast(device, amp):
            c = model.encode(images)
            logits = model.decode(batch["points"].to(device), c)
        bce = F.binary_cross_entropy_with_logits(logits.float(), batch["occupancies"].to(device).float(), reduction="none")
        loss_sum += float(bce.sum())
        pts_iou = batch["points_iou"].to(device)
        occ_iou = batch["occupancies_iou"].to(device) >= 0.5
        step = max(1, chunk_points // b)
        inter = torch.zeros(b, device=device)
        union = torch.zeros(b, device=device)
        for s in range(0, pts_iou.shape[1], step):
            with _autocast(device, amp):
                pred = model.decode(pts_iou[:, s : s + step], c).float() >= logit_tau
            gt = occ_iou[:, s : s + step]
            inter += (pred & gt).sum(1)
            union += (pred | gt).sum(1)
        iou = torch.where(union > 0, inter / union.clamp_min(1), torch.ones_like(union))
        iou_sum += float(iou.sum())
        n += b
    model.train(was_training)
    return {"loss_sum": loss_sum, "iou_sum": iou_sum, "n": n}


@torch.no_grad()
def render_predictions(
    model: nn.Module, items: Sequence[dict[str, Any]], *, device: torch.device | str = "cpu", resolution: int = 64
) -> torch.Tensor:
    """A cheap picture of what the network predicts: one row per shape of
    [input image | predicted occupancy probability on the z = 0 slice | ground truth near that slice].

    The slice spans [-0.55, 0.55]^2 of the object frame's x (columns, rightwards) and y (rows, upwards).
    Ground truth shows points_iou within half a cell of z = 0: white inside, black outside, grey where no
    sample falls.

    Returns:
        (3, rows * resolution + pad, 3 * resolution + pad) float tensor in [0, 1].
    """
    from torchvision.utils import make_grid

    device = torch.device(device)
    was_training = model.training
    model.eval()
    r = resolution
    axis = torch.linspace(-0.55, 0.55, r)
    gy, gx = torch.meshgrid(-axis, axis, indexing="ij")  # row 0 at y = +0.55
    plane = torch.stack([gx, gy, torch.zeros_like(gx)], -1).reshape(1, -1, 3).to(device)
    tiles = []
    for item in items:
        image = item["image"][None].float().to(device)
        prob = torch.sigmoid(model.decode(plane, model.encode(image)).float()).reshape(r, r).cpu()
        gt = torch.full((r, r), 0.5)
        pts, occ = item["points_iou"], item["occupancies_iou"].float()
        near = pts[:, 2].abs() < 0.55 / r
        cols = ((pts[near, 0] + 0.55) / 1.1 * r).long().clamp(0, r - 1)
        rows = ((0.55 - pts[near, 1]) / 1.1 * r).long().clamp(0, r - 1)
        gt[rows, cols] = occ[near]
        tiles += [F.interpolate(image.cpu(), size=(r, r), mode="bilinear", align_corners=False)[0].clamp(0, 1),
                  prob.expand(3, r, r), gt.expand(3, r, r)]
    model.train(was_training)
    return make_grid(tiles, nrow=3, padding=2, pad_value=1.0)


# ------------------------------------------------------------------------------------------------ DDP helpers


class GlobalBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm whose training statistics are taken over the samples of *all* ranks (any backend, incl. gloo
    on CPU, where `torch.nn.SyncBatchNorm` is unsupported). Two differentiable all-reduces per call (mean,
    then the centred second moment); the gradient flows through them. Eval mode is ordinary BatchNorm. The
    state dict is that of the module it replaces."""

    def _check_input_dim(self, x: torch.Tensor) -> None:
        if x.dim() < 2:
            raise ValueError(f"expected at least 2D input, got {x.dim()}D")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        import torch.distributed as dist
        from torch.distributed.nn.functional import all_reduce

        if not self.training or not (dist.is_available() and dist.is_initialized()):
            return super().forward(x)
        dims = [0, *range(2, x.dim())]
        shape = [1, -1] + [1] * (x.dim() - 2)
        count = torch.tensor([x.numel() / x.shape[1]], dtype=torch.float64, device=x.device)
        dist.all_reduce(count)
        n = float(count)
        xf = x.float()
        mean = all_reduce(xf.sum(dims)) / n
        centred = xf - mean.view(shape)
        var = all_reduce((centred * centred).sum(dims)) / n
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked += 1
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(var.detach() * (n / max(n - 1, 1)), alpha=m)
        y = centred * torch.rsqrt(var + self.eps).view(shape)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        return y.to(x.dtype)


def convert_batchnorm(module: nn.Module, device: torch.device) -> nn.Module:
    """Replace every BatchNorm by a cross-rank one: `torch.nn.SyncBatchNorm` on CUDA, `GlobalBatchNorm`
    elsewhere. Parameters and buffers are shared with the originals (same state-dict keys)."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    for name, child in list(module.named_children()):
        if isinstance(child, nn.modules.batchnorm._BatchNorm) and not isinstance(child, GlobalBatchNorm):
            new = GlobalBatchNorm(child.num_features, child.eps, child.momentum, child.affine, child.track_running_stats)
            new.load_state_dict(child.state_dict())
            if child.affine:
                new.weight, new.bias = child.weight, child.bias
            new.train(child.training)
            setattr(module, name, new)
        else:
            convert_batchnorm(child, device)
    return module


def _dist_env() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment; (0, 1, 0) when not launched by it."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


# ------------------------------------------------------------------------------------------------ checks


def check_config(cfg: Config) -> None:
    """Reject settings that cannot train, with a message naming the field.

    Raises:
        AonetError
    """
    t, d = cfg.train, cfg.data
    positive = {
        "train.batch_size": t.batch_size, "train.validate_every": t.validate_every,
        "train.checkpoint_every": t.checkpoint_every, "train.log_every": t.log_every,
        "train.val_batch_size": t.val_batch_size, "train.val_points": t.val_points,
        "data.n_points": d.n_points, "data.img_size": d.img_size,
    }
    for key, value in positive.items():
        if not isinstance(value, int) or value < 1:
            raise AonetError(f"{key} must be a positive integer, got {value!r}")
    if t.max_steps < 0:
        raise AonetError(f"train.max_steps must be >= 0, got {t.max_steps}")
    if t.max_time < 0:
        raise AonetError(f"train.max_time must be >= 0 seconds (0 = no limit), got {t.max_time}")
    if not (t.lr > 0 and math.isfinite(t.lr)):
        raise AonetError(f"train.lr must be a positive number, got {t.lr}")
    if t.weight_decay < 0:
        raise AonetError(f"train.weight_decay must be >= 0, got {t.weight_decay}")
    if not all(0 <= b < 1 for b in t.betas):
        raise AonetError(f"train.betas must lie in [0, 1), got {t.betas}")
    if not 0 < t.threshold < 1:
        raise AonetError(f"train.threshold must lie in (0, 1), got {t.threshold}")
    if t.select_metric not in ("iou", "loss"):
        raise AonetError(f"train.select_metric must be 'iou' or 'loss', got {t.select_metric!r}")
    if t.amp not in ("none", "bf16", "fp16"):
        raise AonetError(f"train.amp must be none, bf16 or fp16, got {t.amp!r}")
    if d.workers < 0:
        raise AonetError(f"data.workers must be >= 0, got {d.workers}")


def _diff_configs(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(a) | set(b)):
        name = f"{prefix}{key}"
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _diff_configs(va, vb, f"{name}.")
        elif va != vb and name not in RUNTIME_FIELDS and name != "name":
            out.append(f"{name}: run has {va!r}, requested {vb!r}")
    return out


def _read_train_config(run_dir: Path) -> Config | None:
    """The config a run was started with (`run_dir/train_config.json`, written before the first step), or None."""
    path = run_dir / TRAIN_CONFIG_FILE
    if not path.is_file():
        return None
    try:
        return config_from_dict(json.loads(path.read_text()))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise AonetError(f"{path}: not valid JSON ({exc})") from None
    except AonetError as exc:
        raise AonetError(f"{path}: {exc}") from None


def resolve_resume_config(
    run_dir: str | os.PathLike,
    *,
    preset: str | None = None,
    data_root: str | None = None,
    device: str | None = None,
    overrides: Sequence[str] = (),
) -> Config:
    """The config to resume `run_dir` with: the run's own, never a default.

    The run's config is the one embedded in `checkpoints/latest.safetensors` when there is a checkpoint (the
    weights and optimizer state were made with it), else `train_config.json` (written before the first step, so
    a run killed before its first checkpoint still has it; `train` then starts that config from step 0).
    Explicit settings are checked against it: `data_root`, `device` and overrides of RUNTIME_FIELDS (where the
    data lives, the device, the step or time budget) are applied, and `train` records them in train_config.json;
    any other difference, from `preset` or `overrides`, is refused naming the fields, because a resumed run
    continues one optimisation and a changed config would make it neither the old run nor a new one. With
    `preset` given and nothing to resume, the preset's config is returned (a new run: job scripts may always
    pass --resume).

    Args:
        run_dir: the run folder (`aonet train --out`).
        preset, data_root, device, overrides: what the command line gave (--preset, --data, --device, --set).

    Returns:
        the Config to pass to `train(cfg, run_dir, resume=True)`.

    Raises:
        AonetError: nothing to resume and no preset, an unreadable run config, or settings that differ from the
            run's (each field named with both values).
    """
    run_dir = Path(run_dir)
    latest = run_dir / LATEST
    from_checkpoint = read_config(latest) if latest.is_file() else None
    is_main = _dist_env()[0] == 0
    try:
        from_file = _read_train_config(run_dir)
    except AonetError as exc:
        if from_checkpoint is None:
            raise
        from_file = None  # the checkpoint's config is the run's; train() rewrites the file from it
        if is_main:
            log.warning(f"{exc}; resuming with the config in {latest}")
    if from_checkpoint is None and from_file is None:
        if preset is None:
            what = "is empty" if run_dir.is_dir() else "does not exist"
            raise AonetError(
                f"{run_dir}: nothing to resume: the folder {what} (no {TRAIN_CONFIG_FILE}, no {LATEST}); "
                "start a new run with --preset and --data, without --resume"
            )
        cfg = get_config(preset)
        if data_root is not None:
            cfg.data.root = data_root
        if device is not None:
            cfg.train.device = device
        apply_overrides(cfg, overrides)
        if is_main:
            log.info(f"{run_dir}: nothing to resume; starting a new run ({cfg.name})")
        return cfg
    base = from_checkpoint if from_checkpoint is not None else from_file
    if from_checkpoint is not None and from_file is not None and is_main:
        stale = _diff_configs(config_to_dict(from_checkpoint), config_to_dict(from_file))
        if stale:
            log.warning(f"{run_dir / TRAIN_CONFIG_FILE} differs from the config in {latest} "
                        f"({'; '.join(stale)}); resuming with the checkpoint's")
    requested = [("--set", _with_settings(_copy_config(base), data_root, device, overrides))]
    if preset is not None:
        requested.append((f"--preset {preset}", _with_settings(get_config(preset), data_root, device, overrides)))
    for label, cfg in requested:
        diffs = _diff_configs(config_to_dict(base), config_to_dict(cfg))
        if diffs:
            raise AonetError(
                f"{run_dir}: --resume continues the run's own config, but {label} differs from it: "
                + "; ".join(diffs) + " (drop those options, or start a new run with another --out)"
            )
    cfg = requested[0][1]
    if from_checkpoint is None and is_main:
        log.info(f"{run_dir}: no checkpoint yet (the first is written at step {cfg.train.checkpoint_every}); "
                 f"starting the run's own config ({cfg.name}, from {TRAIN_CONFIG_FILE}) from step 0")
    return cfg


def _copy_config(cfg: Config) -> Config:
    """A copy of `cfg` whose sections can be changed without touching the original."""
    return replace(cfg, model=replace(cfg.model), data=replace(cfg.data), train=replace(cfg.train))


def _with_settings(cfg: Config, data_root: str | None, device: str | None, overrides: Sequence[str]) -> Config:
    if data_root is not None:
        cfg.data.root = data_root
    if device is not None:
        cfg.train.device = device
    return apply_overrides(cfg, overrides)


def _default_datasets(cfg: Config) -> tuple[Any, Any]:
    from aonet.data import ShapeNetDataset

    root = Path(cfg.data.root)
    if not root.is_dir():
        raise FileNotFoundError(f"data.root {root}: no such dataset folder (build one with `aonet build-data`)")
    cats = list(cfg.data.categories) or None
    common = dict(categories=cats, img_size=cfg.data.img_size, n_points=cfg.data.n_points, seed=cfg.train.seed)
    train_ds = ShapeNetDataset(root, cfg.data.train_split, random_view=True, **common)
    val_ds = ShapeNetDataset(root, cfg.data.val_split, random_view=False, with_points_iou=True, **common)
    return train_ds, val_ds


# ------------------------------------------------------------------------------------------------ train


def train(
    cfg: Config,
    out_dir: str | os.PathLike,
    *,
    resume: bool = False,
    max_steps: int | None = None,
    max_time: float | None = None,
    train_dataset: Any | None = None,
    val_dataset: Any | None = None,
    progress: bool = True,
    sync_bn: bool = True,
    channels_last: bool = False,
    tensorboard: bool = True,
    n_render: int = 4,
    on_step: Callable[[int, float], None] | None = None,
) -> Path:
    """Train an OccupancyNetwork and return its run directory (layout in the module docstring).

    Args:
        cfg: the full Config (model, data, train). `train.batch_size` is the global batch.
        out_dir: the run directory. Without `resume` it must not already hold a checkpoint.
        resume: continue from `out_dir/checkpoints/latest.safetensors` if it exists (otherwise start from step
            0). The run's stored config is used; `cfg` may differ only in RUNTIME_FIELDS (e.g. max_steps).
            `resolve_resume_config(out_dir)` gives the run's own config. A folder holding only a
            train_config.json (a run stopped before its first checkpoint) is restarted from step 0, with or
            without `resume`, but only with the same config.
        max_steps, max_time: override `cfg.train.max_steps` / `cfg.train.max_time` (seconds of this call).
        train_dataset, val_dataset: datasets with ShapeNetDataset's item keys and `set_epoch`; by default
            built from `cfg.data` (val with points_iou).
        progress: show a tqdm bar (rank 0).
        sync_bn: under DDP, take BatchNorm statistics over the global batch (see `convert_batchnorm`).
        channels_last: run the encoder in channels-last memory format (faster with bf16 on CPU).
        tensorboard: write TensorBoard events to `out_dir/tb` (rank 0).
        n_render: validation shapes drawn into the TensorBoard prediction grid (0 = none).
        on_step: called on rank 0 as on_step(step, loss) after every optimizer step (e.g. for tests).

    Signals: while training (in the main thread), SIGTERM and SIGUSR1 stop the run after the current step
    (under DDP every rank stops at the same step: the flag is all-reduced with the loss), save
    checkpoints/latest.safetensors and raise Interrupted with exit code EXIT_SIGTERM (143) or EXIT_REQUEUE
    (75); SIGINT (KeyboardInterrupt) saves it too and is re-raised. The previous handlers are restored after.

    Raises:
        AonetError: a bad config, fp16 without CUDA, a config mismatch on resume, an existing run without
            `resume`; TrainingDiverged when the loss becomes NaN/inf (the last good checkpoint is kept; the
            message says whether the training data or the weights were not finite).
        Interrupted: SIGTERM or SIGUSR1 (after saving latest).
        FileNotFoundError: no dataset at `cfg.data.root`.
    """
    run_dir = Path(out_dir)
    latest_path = run_dir / LATEST
    cfg = replace(cfg, model=replace(cfg.model), data=replace(cfg.data), train=replace(cfg.train))
    if max_steps is not None:
        cfg.train.max_steps = int(max_steps)
    if max_time is not None:
        cfg.train.max_time = float(max_time)

    ckpt = None
    if latest_path.is_file():
        if not resume:
            raise AonetError(f"{run_dir} already holds a training run; pass resume (--resume) or choose another --out")
        ckpt = load_checkpoint(latest_path)
        diffs = _diff_configs(config_to_dict(ckpt.config), config_to_dict(cfg))
        if diffs:
            raise AonetError(f"{run_dir}: cannot resume with a different config: " + "; ".join(diffs))
        name = ckpt.config.name
        cfg.name = name
    elif (started := _read_train_config(run_dir)) is not None:  # a run stopped before its first checkpoint
        diffs = _diff_configs(config_to_dict(started), config_to_dict(cfg))
        if diffs:
            raise AonetError(
                f"{run_dir} holds a run started with a different config ({'; '.join(diffs)}); continue it with "
                f"`aonet train --out {run_dir} --resume`, or choose another --out"
            )
    check_config(cfg)
    tc = cfg.train

    # ---- processes and device
    rank, world, local_rank = _dist_env()
    distributed = world > 1
    device = select_device(tc.device)
    if distributed and device.type == "cuda":
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    if tc.amp == "fp16" and device.type != "cuda":
        raise AonetError(f"train.amp=fp16 needs CUDA (device is {device.type}); use train.amp=bf16 or none")
    if device.type == "cpu":
        threads.split_cores(int(os.environ.get("LOCAL_WORLD_SIZE", "1")))  # DDP ranks on one machine share it
    if device.type == "cpu" and keep_freed_memory():  # large activations reuse heap pages (see its docstring)
        log.debug("aonet: glibc malloc tuned to keep freed memory")
    own_group = False
    if distributed:
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
            own_group = True
    is_main = rank == 0
    try:
        return _train(cfg, run_dir, ckpt, device, rank, world, is_main, train_dataset, val_dataset,
                      progress=progress, sync_bn=sync_bn, channels_last=channels_last, tensorboard=tensorboard,
                      n_render=n_render, on_step=on_step)
    finally:
        if own_group:
            import torch.distributed as dist

            dist.destroy_process_group()


def _train(cfg, run_dir, ckpt, device, rank, world, is_main, train_ds, val_ds, *, progress, sync_bn,
           channels_last, tensorboard, n_render, on_step) -> Path:
    from aonet.models import build_model
    from aonet.models.fused import set_fused

    tc = cfg.train
    distributed = world > 1
    if train_ds is None or val_ds is None:
        default_train, default_val = _default_datasets(cfg)
        train_ds = train_ds if train_ds is not None else default_train
        val_ds = val_ds if val_ds is not None else default_val
    if len(train_ds) == 0:
        raise AonetError(f"training split {cfg.data.train_split!r} of {cfg.data.root} is empty")
    if tc.batch_size % world:
        raise AonetError(f"train.batch_size={tc.batch_size} must be divisible by the number of processes ({world})")

    # ---- model and optimizer (seeded: identical on every rank)
    random.seed(tc.seed)
    np.random.seed(tc.seed % 2**32)
    torch.manual_seed(tc.seed)
    model = build_model(cfg.model).to(device)
    set_fused(model, not (distributed and sync_bn))  # the fused CBN+ReLU node takes per-process statistics
    optimizer = torch.optim.Adam(model.parameters(), lr=tc.lr, betas=tuple(tc.betas), weight_decay=tc.weight_decay)
    scaler = torch.amp.GradScaler("cuda", enabled=tc.amp == "fp16")
    state: dict[str, Any] = {"step": 0, "best": None, "best_step": None, "elapsed": 0.0}
    if ckpt is not None:
        model.load_state_dict(ckpt.model_state)
        if ckpt.optimizer_state is not None:
            optimizer.load_state_dict(ckpt.optimizer_state)
        if ckpt.scaler_state is not None:
            scaler.load_state_dict(ckpt.scaler_state)
        if ckpt.rng_state is not None:
            set_rng_state(ckpt.rng_state)
        state.update(ckpt.train_state)
    start_step = int(state["step"])
    if channels_last:
        model.encoder.to(memory_format=torch.channels_last)
    model.train()
    raw_model = model
    fwd_model: nn.Module = model
    if distributed:
        from torch.nn.parallel import DistributedDataParallel

        if sync_bn:
            convert_batchnorm(model, device)
        fwd_model = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    if tc.compile:
        fwd_model = torch.compile(fwd_model)

    # ---- data
    workers = cfg.data.workers
    loader_kw: dict[str, Any] = dict(num_workers=workers, pin_memory=device.type == "cuda")
    if workers > 0:
        loader_kw.update(prefetch_factor=4, worker_init_fn=threads.worker_init)  # one thread per worker
    sampler = StepBatchSampler(len(train_ds), tc.batch_size, tc.seed, start_step, tc.max_steps, rank, world)
    loader = DataLoader(_TrainItems(train_ds), batch_sampler=sampler, **loader_kw)
    val_indices = list(range(rank, len(val_ds), world))
    val_loader = DataLoader(_ValItems(val_ds, tc.val_points, tc.seed, val_indices),
                            batch_size=tc.val_batch_size, shuffle=False, **loader_kw)
    render_items = []
    if is_main and tensorboard and n_render > 0:
        all_points = _ValItems(val_ds, None, tc.seed)
        render_items = [all_points[i] for i in range(min(n_render, len(val_ds)))]

    # ---- outputs (rank 0 only)
    writer = None
    if is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(run_dir / TRAIN_CONFIG_FILE, config_to_dict(cfg))
        _truncate_log(run_dir / LOG_FILE, start_step)
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(run_dir / "tb"), purge_step=start_step if start_step else None)
        n_params = sum(p.numel() for p in raw_model.parameters())
        log.info(
            f"aonet train: {cfg.name} -> {run_dir} | device {device} ({torch.get_num_threads()} threads), "
            f"{world} process(es), amp {tc.amp}, compile {tc.compile} | {len(train_ds)} train / {len(val_ds)} val "
            f"shapes, global batch {tc.batch_size}, {n_params:,} parameters | "
            + (f"resuming at step {start_step}" if ckpt is not None else "from scratch")
        )

    def write_event(event: dict[str, Any]) -> None:
        with open(run_dir / LOG_FILE, "a") as f:
            f.write(json.dumps(event) + "\n")

    def save_latest(step: int) -> None:
        if is_main:
            state["step"] = step
            save_checkpoint(run_dir / LATEST, model=raw_model, config=cfg, optimizer=optimizer, scaler=scaler,
                            train_state=dict(state))

    def run_validation(step: int) -> dict[str, float]:
        sums = validate(raw_model, val_loader, threshold=tc.threshold, device=device, amp=tc.amp)
        if distributed:
            import torch.distributed as dist

            t = torch.tensor([sums["loss_sum"], sums["iou_sum"], sums["n"]], dtype=torch.float64, device=device)
            dist.all_reduce(t)
            sums = {"loss_sum": float(t[0]), "iou_sum": float(t[1]), "n": float(t[2])}
        n = max(sums["n"], 1)
        result = {"loss": sums["loss_sum"] / n, "iou": sums["iou_sum"] / n}
        if not is_main:
            return result
        value = result[tc.select_metric]
        best = state["best"]
        better = math.isfinite(value) and (
            best is None or (value > best if tc.select_metric == "iou" else value < best)
        )
        if better:
            state["best"], state["best_step"] = value, step
            save_model(raw_model, run_dir, config=cfg)
        write_event({"event": "val", "step": step, "val_loss": result["loss"], "val_iou": result["iou"],
                     "best": state["best"], "best_step": state["best_step"]})
        if writer is not None:
            writer.add_scalar("val/loss", result["loss"], step)
            writer.add_scalar("val/iou", result["iou"], step)
            if render_items:
                writer.add_image("val/predictions", render_predictions(raw_model, render_items, device=device), step)
        log.info(f"step {step}: val loss {result['loss']:.3f}, val IoU {result['iou']:.4f}"
                 + (" (best)" if better else f" (best {state['best']:.4f} at {state['best_step']})"))
        return result

    # ---- loop
    bar = None
    if is_main and progress:
        from tqdm import tqdm

        bar = tqdm(total=tc.max_steps, initial=start_step, desc="train", unit="step", dynamic_ncols=True)
    step = start_step
    t_start = time.monotonic()
    elapsed_before = float(state.get("elapsed", 0.0))
    window: list[float] = []
    stop_reason = "max_steps"
    last_val_step: int | None = None
    stop_signals = _StopSignals()
    stop_signals.install()
    try:
        for batch in loader:
            if device.type == "cpu":
                threads.adapt()  # per step: threads for the cores other processes leave free (aonet.threads)
            images = batch["image"].to(device, non_blocking=True)
            if channels_last:
                images = images.contiguous(memory_format=torch.channels_last)
            points = batch["points"].to(device, non_blocking=True)
            occupancies = batch["occupancies"].to(device, non_blocking=True)
            with _autocast(device, tc.amp):
                logits = fwd_model(points, images)
            loss = occupancy_loss(logits, occupancies)
            local_loss = float(loss.detach())
            bad_data = not math.isfinite(local_loss) and not _batch_is_finite(batch)
            over_time = tc.max_time > 0 and time.monotonic() - t_start >= tc.max_time
            # one all-reduce per step: mean loss, and whether any rank ran out of time, saw bad data or a signal
            flags = torch.tensor([local_loss, float(over_time), float(bad_data), *stop_signals.flags()],
                                 dtype=torch.float64, device=device)
            if distributed:
                import torch.distributed as dist

                dist.all_reduce(flags)
                flags[0] /= world
            loss_value = float(flags[0])
            if not math.isfinite(loss_value):
                raise TrainingDiverged(_divergence_message(
                    loss_value, step, run_dir, cfg, batch, train_ds, rank, world, raw_model, bool(flags[2] > 0)
                ))
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(optimizer)
            scaler.update()
            step += 1
            window.append(loss_value)
            if is_main:
                if on_step is not None:
                    on_step(step, loss_value)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{loss_value:.2f}", refresh=False)
                if step % tc.log_every == 0 or step == tc.max_steps:
                    mean = sum(window) / len(window)
                    write_event({"event": "train", "step": step, "loss": mean, "lr": optimizer.param_groups[0]["lr"]})
                    if writer is not None:
                        writer.add_scalar("train/loss", mean, step)
                        writer.add_scalar("train/lr", optimizer.param_groups[0]["lr"], step)
                        if bar is not None and bar.format_dict.get("rate"):
                            writer.add_scalar("train/steps_per_s", bar.format_dict["rate"], step)
                    window.clear()
            if step % tc.validate_every == 0 and len(val_ds):
                run_validation(step)
                last_val_step = step
            if step % tc.checkpoint_every == 0:
                state["elapsed"] = elapsed_before + time.monotonic() - t_start
                save_latest(step)
            if (flags[3] > 0 or flags[4] > 0) and step < tc.max_steps:  # a signal on any rank: all stop here
                stop_reason = "SIGTERM" if flags[3] > 0 else "SIGUSR1"
                break
            if flags[1] > 0:
                stop_reason = "max_time"
                break
        if stop_reason in ("SIGTERM", "SIGUSR1"):
            state["elapsed"] = elapsed_before + time.monotonic() - t_start
            save_latest(step)
            if distributed:
                import torch.distributed as dist

                dist.barrier()  # no rank exits before rank 0 has saved
            code = EXIT_SIGTERM if stop_reason == "SIGTERM" else EXIT_REQUEUE
            raise Interrupted(f"stopped by {stop_reason} at step {step}; saved {run_dir / LATEST} "
                              f"(resume with: aonet train --out {run_dir} --resume)", code)
        if len(val_ds) and last_val_step != step and (step > start_step or state["best"] is None):
            run_validation(step)  # the final weights are always validated (and may be the best)
        elif not len(val_ds) and is_main:
            log.warning(f"validation split {cfg.data.val_split!r} is empty: {MODEL_FILE} holds the final weights")
            save_model(raw_model, run_dir, config=cfg)
        state["elapsed"] = elapsed_before + time.monotonic() - t_start
        save_latest(step)
    except KeyboardInterrupt:
        if is_main:
            state["elapsed"] = elapsed_before + time.monotonic() - t_start
            save_latest(step)
            log.info(f"interrupted at step {step}; saved {run_dir / LATEST} (resume with --resume)")
        raise
    finally:
        stop_signals.restore()
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()

    if is_main:
        summary = {
            "step": step, "max_steps": tc.max_steps, "stopped": stop_reason, "metric": tc.select_metric,
            "best": state["best"], "best_step": state["best_step"], "elapsed_s": state["elapsed"],
            "device": str(device), "world_size": world, "model": str(run_dir / MODEL_FILE),
            "config": str(run_dir / CONFIG_FILE),
        }
        atomic_write_json(run_dir / SUMMARY_FILE, summary)
        log.info(f"done: step {step} ({stop_reason}); best val {tc.select_metric} {state['best']} at step "
                 f"{state['best_step']} -> {run_dir / MODEL_FILE}")
    return run_dir


class _StopSignals:
    """Turns SIGTERM and SIGUSR1 into flags the training loop checks after every step (instead of dying there).

    `install` replaces the handlers only in the main thread (Python allows no other) and `restore` puts the
    previous ones back. DataLoader workers forked meanwhile inherit the flag-setting handler, so a signal sent
    to the whole process group (`timeout`, SLURM) does not kill them mid-batch.
    """

    NAMES = ("SIGTERM", "SIGUSR1")

    def __init__(self) -> None:
        self.received: dict[str, bool] = dict.fromkeys(self.NAMES, False)
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        self.received[signal.Signals(signum).name] = True

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for name in self.NAMES:
            sig = getattr(signal, name, None)  # no SIGUSR1 on Windows
            if sig is not None:
                self._previous[sig] = signal.signal(sig, self._handle)

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
        self._previous.clear()

    def flags(self) -> list[float]:
        """[SIGTERM received, SIGUSR1 received] as 0.0 / 1.0."""
        return [float(self.received[name]) for name in self.NAMES]


def _batch_is_finite(batch: dict[str, torch.Tensor]) -> bool:
    return all(bool(torch.isfinite(batch[k]).all()) for k in ("image", "points", "occupancies"))


def _divergence_message(loss_value: float, step: int, run_dir: Path, cfg: Config, batch: dict[str, torch.Tensor],
                        train_ds: Any, rank: int, world: int, model: nn.Module, bad_data: bool) -> str:
    """Why the loss of step `step + 1` is not finite -- bad training data or diverged weights -- and what is left."""
    latest_step = _latest_step(run_dir)
    if latest_step is None:
        kept = (f"No checkpoint was saved before (the first is written at step {cfg.train.checkpoint_every}), "
                "so there is nothing to resume")
    else:
        kept = f"The last good checkpoint is {run_dir / LATEST} (step {latest_step})"
    if bad_data:
        share = cfg.train.batch_size // world
        keys = step_indices(len(train_ds), cfg.train.batch_size, cfg.train.seed, step)[rank * share : (rank + 1) * share]
        models = getattr(train_ds, "models", None)
        bad: dict[str, list[str]] = {}
        for field_name in ("image", "points", "occupancies"):
            rows = (~torch.isfinite(batch[field_name].flatten(1))).any(1).nonzero().flatten().tolist()
            for i in rows:
                idx = keys[i][1]
                name = "/".join(models[idx]) if models is not None else f"item {idx}"
                if field_name not in bad.setdefault(name, []):  # a shape can be in a batch more than once
                    bad[name].append(field_name)
        where = ", ".join(f"{name} ({', '.join(fields)})" for name, fields in bad.items()) or "another process's share"
        return (f"training loss became {loss_value} at step {step + 1} because the training data is not finite: "
                f"NaN or inf in {where} of {cfg.data.root}; stopped. Fix or remove those shapes (the learning rate "
                f"is not the cause). {kept}")
    weights_bad = [n for n, p in model.named_parameters() if not bool(torch.isfinite(p).all())]
    cause = (f"the weights are not finite ({', '.join(weights_bad[:3])}{' ...' if len(weights_bad) > 3 else ''}): "
             "training diverged" if weights_bad else "the network's output overflowed")
    return (f"training loss became {loss_value} at step {step + 1}: {cause}; stopped. {kept}; try a lower "
            "train.lr or train.amp=none")


def _latest_step(run_dir: Path) -> int | None:
    path = run_dir / LATEST
    if not path.is_file():
        return None
    try:
        return int(load_checkpoint(path).train_state.get("step", 0))
    except AonetError:
        return None


def _truncate_log(path: Path, step: int) -> None:
    """Drop log events after `step` (they are redone by a resumed run)."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                keep.append(line)
        except json.JSONDecodeError:
            continue
    atomic_write_text(path, "".join(k + "\n" for k in keep))


def read_log(run_dir: str | os.PathLike, event: str | None = None) -> list[dict[str, Any]]:
    """The events of `run_dir/log.jsonl` (optionally only "train" or "val" ones), in order."""
    path = Path(run_dir) / LOG_FILE
    if not path.is_file():
        return []
    events = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [e for e in events if event is None or e.get("event") == event]
