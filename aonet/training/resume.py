"""Which config a run continues with, and what may change when it is resumed.

A resumed run continues one optimisation: the weights, optimizer state and data order were made with the run's
config, so every field that changes what is computed must stay as it was. Only RUNTIME_FIELDS may differ.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from aonet.checkpoint import TrainingCheckpoint, load_checkpoint, read_config
from aonet.config import Config, apply_overrides, config_to_dict, get_config
from aonet.errors import AonetError
from aonet.training.distributed import DistEnv
from aonet.training.runlog import LATEST, TRAIN_CONFIG_FILE, read_train_config

log = logging.getLogger("aonet.training")

RUNTIME_FIELDS = (
    "train.max_steps",
    "train.max_time",
    "data.root",
    "data.workers",
    "train.device",
    "train.tensorboard",
    "train.n_render",
    "train.keep_freed_memory",
)
"""Config fields that may differ between a run and its resumption: the step and time budget, where the data
lives and how many processes load it (the data order does not depend on it), the device (a requeued job may land
elsewhere), and what is written beside the run or how memory is allocated (TensorBoard, its prediction grid,
glibc's malloc setting), none of which changes a number of the optimisation. Not among them, because they change
the arithmetic: `train.channels_last` (other convolution kernels), `train.sync_bn` (other BatchNorm statistics
under DDP), `train.compile`, `train.amp`, and the schedule and clipping fields."""


def diff_configs(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    """ "field: run has A, requested B" for every field of config dicts `a` (the run) and `b` that differs,
    RUNTIME_FIELDS and the name excepted."""
    out = []
    for key in sorted(set(a) | set(b)):
        name = f"{prefix}{key}"
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += diff_configs(va, vb, f"{name}.")
        elif va != vb and name not in RUNTIME_FIELDS and name != "name":
            out.append(f"{name}: run has {va!r}, requested {vb!r}")
    return out


def copy_config(cfg: Config) -> Config:
    """A copy of `cfg` whose sections can be changed without touching the original."""
    return replace(cfg, model=replace(cfg.model), data=replace(cfg.data), train=replace(cfg.train))


def check_run_folder(run_dir: Path, cfg: Config, resume: bool) -> TrainingCheckpoint | None:
    """What `train(cfg, run_dir, resume=...)` continues from: the latest checkpoint (whose config must equal
    `cfg` but for RUNTIME_FIELDS; `cfg.name` takes the run's), or None for a new run or one stopped before its
    first checkpoint (whose train_config.json must equal `cfg` likewise).

    Raises:
        AonetError: a run without `resume`, or a config that differs from the run's (fields named).
    """
    latest_path = run_dir / LATEST
    if latest_path.is_file():
        if not resume:
            raise AonetError(
                f"{run_dir} already holds a training run; pass resume (--resume) or choose another --out"
            )
        ckpt = load_checkpoint(latest_path)
        diffs = diff_configs(config_to_dict(ckpt.config), config_to_dict(cfg))
        if diffs:
            raise AonetError(f"{run_dir}: cannot resume with a different config: " + "; ".join(diffs))
        cfg.name = ckpt.config.name
        return ckpt
    started = read_train_config(run_dir)
    if started is not None:  # a run stopped before its first checkpoint
        diffs = diff_configs(config_to_dict(started), config_to_dict(cfg))
        if diffs:
            raise AonetError(
                f"{run_dir} holds a run started with a different config ({'; '.join(diffs)}); continue it with "
                f"`aonet train --out {run_dir} --resume`, or choose another --out"
            )
    return None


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
    Explicit settings are checked against it: `data_root`, `device` and overrides of RUNTIME_FIELDS are applied,
    and `train` records them in train_config.json; any other difference, from `preset` or `overrides`, is refused
    naming the fields, because a resumed run continues one optimisation and a changed config would make it
    neither the old run nor a new one. With `preset` given and nothing to resume, the preset's config is
    returned (a new run: job scripts may always pass --resume).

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
    is_main = DistEnv.from_environ().is_main
    base = _run_config(run_dir, is_main)
    if base is None:
        if preset is None:
            what = "is empty" if run_dir.is_dir() else "does not exist"
            raise AonetError(
                f"{run_dir}: nothing to resume: the folder {what} (no {TRAIN_CONFIG_FILE}, no {LATEST}); "
                "start a new run with --preset and --data, without --resume"
            )
        cfg = with_settings(get_config(preset), data_root, device, overrides)
        if is_main:
            log.info(f"{run_dir}: nothing to resume; starting a new run ({cfg.name})")
        return cfg
    requested = [("--set", with_settings(copy_config(base), data_root, device, overrides))]
    if preset is not None:
        requested.append(
            (f"--preset {preset}", with_settings(get_config(preset), data_root, device, overrides))
        )
    for label, cfg in requested:
        diffs = diff_configs(config_to_dict(base), config_to_dict(cfg))
        if diffs:
            raise AonetError(
                f"{run_dir}: --resume continues the run's own config, but {label} differs from it: "
                + "; ".join(diffs)
                + " (drop those options, or start a new run with another --out)"
            )
    cfg = requested[0][1]
    if not (run_dir / LATEST).is_file() and is_main:
        log.info(
            f"{run_dir}: no checkpoint yet (the first is written at step {cfg.train.checkpoint_every}); "
            f"starting the run's own config ({cfg.name}, from {TRAIN_CONFIG_FILE}) from step 0"
        )
    return cfg


def command_config(
    run_dir: str | os.PathLike,
    *,
    resume: bool,
    preset: str | None = None,
    data_root: str | None = None,
    device: str | None = None,
    overrides: Sequence[str] = (),
) -> Config:
    """The config of `aonet train`: with `resume`, `resolve_resume_config`; else `preset` (default "onet") with
    `data_root`, `device` and `overrides` applied.

    Raises:
        AonetError: see `resolve_resume_config`; an unknown preset or a bad override.
    """
    if resume:
        return resolve_resume_config(
            run_dir, preset=preset, data_root=data_root, device=device, overrides=overrides
        )
    return with_settings(get_config(preset or "onet"), data_root, device, overrides)


def _run_config(run_dir: Path, is_main: bool) -> Config | None:
    """The run's own config: the latest checkpoint's if there is one (warning when train_config.json disagrees
    or is unreadable), else train_config.json's, else None."""
    latest = run_dir / LATEST
    from_checkpoint = read_config(latest) if latest.is_file() else None
    try:
        from_file = read_train_config(run_dir)
    except AonetError as exc:
        if from_checkpoint is None:
            raise
        from_file = None  # the checkpoint's config is the run's; train() rewrites the file from it
        if is_main:
            log.warning(f"{exc}; resuming with the config in {latest}")
    if from_checkpoint is not None and from_file is not None and is_main:
        stale = diff_configs(config_to_dict(from_checkpoint), config_to_dict(from_file))
        if stale:
            log.warning(
                f"{run_dir / TRAIN_CONFIG_FILE} differs from the config in {latest} "
                f"({'; '.join(stale)}); resuming with the checkpoint's"
            )
    return from_checkpoint if from_checkpoint is not None else from_file


def with_settings(cfg: Config, data_root: str | None, device: str | None, overrides: Sequence[str]) -> Config:
    """`cfg` with the command line's --data, --device and --set applied (in place; returned)."""
    if data_root is not None:
        cfg.data.root = data_root
    if device is not None:
        cfg.train.device = device
    return apply_overrides(cfg, overrides)
