"""The training loop: `train(cfg, out_dir) -> run_dir`, resumable bit for bit, single process or DDP (`torchrun`).

`train` checks the run folder and the config, picks the device and hands over to a `Trainer`: `setup` builds the
datasets, model, optimizer and loaders (and, on rank 0, the run directory's outputs), `train_step` takes one
optimizer step, `validate` scores the network and keeps the best weights, `save` writes the resumable checkpoint,
and `run` drives them until max_steps, max_time or a signal. Data order: `aonet.training.sampling`; files:
`aonet.training.runlog`; what a resume may change: `aonet.training.resume`.
"""

from __future__ import annotations

import logging
import math
import os
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from aonet import threads
from aonet.checkpoint import (
    CONFIG_FILE,
    MODEL_FILE,
    TrainingCheckpoint,
    atomic_write_json,
    save_checkpoint,
    save_model,
    set_rng_state,
)
from aonet.config import Config, TrainConfig, config_to_dict, validate_config
from aonet.device import keep_freed_memory, select_device
from aonet.errors import AonetError, Interrupted
from aonet.training.distributed import DistEnv, all_reduce_sum, convert_batchnorm, process_group
from aonet.training.divergence import TrainingDiverged, batch_is_finite, divergence_message
from aonet.training.loss import autocast, occupancy_loss
from aonet.training.resume import check_run_folder, copy_config
from aonet.training.runlog import LATEST, SUMMARY_FILE, TRAIN_CONFIG_FILE, truncate_log, write_event
from aonet.training.sampling import StepBatchSampler, TrainItems, ValItems, default_datasets
from aonet.training.schedule import is_scheduled, lr_factor
from aonet.training.signals import StopSignals
from aonet.training.validation import mean_metrics, render_predictions, validate

log = logging.getLogger("aonet.training")


@dataclass(frozen=True)
class StepResult:
    """What one optimizer step reports: the loss (averaged over ranks), whether any rank ran out of time, and
    the stop signal any rank received (None if none)."""

    loss: float
    over_time: bool
    signal: str | None


class Trainer:
    """One training run (one process of it under DDP). Build with `train`'s checks done, then `setup()`, `run()`.

    Attributes after `setup`: model (the unwrapped network), fwd_model (DDP / compiled wrapper used for the
    training forward pass), optimizer, scaler, loader, val_loader, state {"step", "best", "best_step",
    "elapsed"} (saved in the checkpoint), step (optimizer steps taken).
    """

    def __init__(
        self,
        cfg: Config,
        run_dir: Path,
        *,
        device: torch.device,
        env: DistEnv,
        ckpt: TrainingCheckpoint | None = None,
        progress: bool = True,
        on_step: Callable[[int, float], None] | None = None,
        allocator_tuned: bool = False,
    ):
        self.cfg, self.tc, self.run_dir = cfg, cfg.train, run_dir
        self.device, self.env, self.ckpt = device, env, ckpt
        self.progress, self.on_step, self.allocator_tuned = progress, on_step, allocator_tuned
        self.state: dict[str, Any] = {"step": 0, "best": None, "best_step": None, "elapsed": 0.0}
        self.step = self.start_step = 0
        self.writer: Any = None
        self.bar: Any = None
        self.render_items: list[dict[str, Any]] = []
        self.signals = StopSignals()
        self.window: list[float] = []
        self.last_val_step: int | None = None
        self.t_start = time.monotonic()
        self.elapsed_before = 0.0

    # ---------------------------------------------------------------------------------------------- setup

    def setup(self, train_dataset: Any | None = None, val_dataset: Any | None = None) -> None:
        """Datasets (default: from cfg.data), the seeded model and optimizer (restored from the checkpoint),
        the DDP / compile wrappers, the loaders, and on rank 0 the run directory's outputs."""
        self._setup_datasets(train_dataset, val_dataset)
        self._setup_model()
        self._setup_loaders()
        if self.env.is_main:
            self._open_outputs()

    def _setup_datasets(self, train_ds: Any | None, val_ds: Any | None) -> None:
        if train_ds is None or val_ds is None:
            default_train, default_val = default_datasets(self.cfg)
            train_ds = train_ds if train_ds is not None else default_train
            val_ds = val_ds if val_ds is not None else default_val
        if len(train_ds) == 0:
            raise AonetError(f"training split {self.cfg.data.train_split!r} of {self.cfg.data.root} is empty")
        if self.tc.batch_size % self.env.world:
            raise AonetError(
                f"train.batch_size={self.tc.batch_size} must be divisible by the number of processes "
                f"({self.env.world})"
            )
        self.train_ds, self.val_ds = train_ds, val_ds

    def _setup_model(self) -> None:
        from aonet.models import build_model
        from aonet.models.fused import set_fused

        tc, device = self.tc, self.device
        random.seed(tc.seed)  # seeded: identical on every rank
        np.random.seed(tc.seed % 2**32)
        torch.manual_seed(tc.seed)
        self.model = build_model(self.cfg.model).to(device)
        # the fused CBN + ReLU node computes per-process batch statistics: off when DDP synchronises them
        set_fused(self.model, not (self.env.distributed and tc.sync_bn))
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=tc.lr, betas=tuple(tc.betas), weight_decay=tc.weight_decay
        )
        self.scaler = torch.amp.GradScaler("cuda", enabled=tc.amp == "fp16")
        if self.ckpt is not None:
            self._restore(self.ckpt)
        self.step = self.start_step = int(self.state["step"])
        if tc.channels_last:
            self.model.encoder.to(memory_format=torch.channels_last)
        self.model.train()
        self.fwd_model: nn.Module = self.model
        if self.env.distributed:
            from torch.nn.parallel import DistributedDataParallel

            if tc.sync_bn:
                convert_batchnorm(self.model, device)
            self.fwd_model = DistributedDataParallel(
                self.model, device_ids=[device.index] if device.type == "cuda" else None
            )
        if tc.compile:
            self.fwd_model = torch.compile(self.fwd_model)

    def _restore(self, ckpt: TrainingCheckpoint) -> None:
        self.model.load_state_dict(ckpt.model_state)
        if ckpt.optimizer_state is not None:
            self.optimizer.load_state_dict(ckpt.optimizer_state)
        if ckpt.scaler_state is not None:
            self.scaler.load_state_dict(ckpt.scaler_state)
        if ckpt.rng_state is not None:
            set_rng_state(ckpt.rng_state)
        self.state.update(ckpt.train_state)

    def _setup_loaders(self) -> None:
        tc, env, workers = self.tc, self.env, self.cfg.data.workers
        loader_kw: dict[str, Any] = dict(num_workers=workers, pin_memory=self.device.type == "cuda")
        if workers > 0:
            loader_kw.update(prefetch_factor=4, worker_init_fn=threads.worker_init)  # one thread per worker
        self.sampler = StepBatchSampler(
            len(self.train_ds), tc.batch_size, tc.seed, self.start_step, tc.max_steps, env.rank, env.world
        )
        self.loader = DataLoader(TrainItems(self.train_ds), batch_sampler=self.sampler, **loader_kw)
        val_indices = list(range(env.rank, len(self.val_ds), env.world))
        self.val_loader = DataLoader(
            ValItems(self.val_ds, tc.val_points, tc.seed, val_indices),
            batch_size=tc.val_batch_size,
            shuffle=False,
            **loader_kw,
        )
        if env.is_main and tc.tensorboard and tc.n_render > 0:
            all_points = ValItems(self.val_ds, None, tc.seed)
            self.render_items = [all_points[i] for i in range(min(tc.n_render, len(self.val_ds)))]

    def _open_outputs(self) -> None:
        """Rank 0: the run directory, train_config.json, the log cut back to the start step, TensorBoard."""
        cfg, tc, run_dir = self.cfg, self.tc, self.run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(run_dir / TRAIN_CONFIG_FILE, config_to_dict(cfg))
        truncate_log(run_dir, self.start_step)
        if tc.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(
                str(run_dir / "tb"), purge_step=self.start_step if self.start_step else None
            )
        n_params = sum(p.numel() for p in self.model.parameters())
        log.info(
            f"aonet train: {cfg.name} -> {run_dir} | device {self.device} ({torch.get_num_threads()} threads), "
            f"{self.env.world} process(es), amp {tc.amp}, compile {tc.compile} | {len(self.train_ds)} train / "
            f"{len(self.val_ds)} val shapes, global batch {tc.batch_size}, {n_params:,} parameters | "
            + (f"resuming at step {self.start_step}" if self.ckpt is not None else "from scratch")
        )

    # ---------------------------------------------------------------------------------------------- steps

    def train_step(self, batch: dict[str, torch.Tensor]) -> StepResult:
        """One optimizer step on this rank's share of a global batch: forward, loss, one all-reduce of
        [loss, out of time, bad data, SIGTERM, SIGUSR1], the NaN guard, backward, (clip,) step.

        Raises:
            TrainingDiverged: the loss (on any rank) is not finite; nothing was changed.
        """
        tc, device = self.tc, self.device
        images = batch["image"].to(device, non_blocking=True)
        if tc.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        points = batch["points"].to(device, non_blocking=True)
        occupancies = batch["occupancies"].to(device, non_blocking=True)
        with autocast(device, tc.amp):
            logits = self.fwd_model(points, images)
        loss = occupancy_loss(logits, occupancies)
        local_loss = float(loss.detach())
        bad_data = not math.isfinite(local_loss) and not batch_is_finite(batch)
        over_time = tc.max_time > 0 and time.monotonic() - self.t_start >= tc.max_time
        flags = torch.tensor(
            [local_loss, float(over_time), float(bad_data), *self.signals.flags()],
            dtype=torch.float64,
            device=device,
        )
        if self.env.distributed:
            import torch.distributed as dist

            dist.all_reduce(flags)
            flags[0] /= self.env.world
        loss_value = float(flags[0])
        if not math.isfinite(loss_value):
            raise TrainingDiverged(
                divergence_message(
                    loss_value,
                    self.step,
                    self.run_dir,
                    self.cfg,
                    batch,
                    self.sampler.share(self.step),
                    self.train_ds,
                    self.model,
                    bool(flags[2] > 0),
                )
            )
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self._optimizer_step()
        self.step += 1
        received = [name for name, flag in zip(StopSignals.NAMES, flags[3:5], strict=True) if flag > 0]
        return StepResult(loss_value, bool(flags[1] > 0), received[0] if received else None)

    def _optimizer_step(self) -> None:
        """The learning rate of this step (`aonet.training.schedule`), gradient clipping, the (scaled) step."""
        tc = self.tc
        if is_scheduled(tc):
            for group in self.optimizer.param_groups:
                group["lr"] = tc.lr * lr_factor(tc, self.step)
        if tc.grad_clip > 0:
            self.scaler.unscale_(self.optimizer)  # clip the true gradient, not the fp16-scaled one
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), tc.grad_clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()

    def _after_step(self, loss_value: float) -> None:
        """Rank 0: the step callback, the progress bar, and every log_every steps a train event."""
        if not self.env.is_main:
            return
        self.window.append(loss_value)
        if self.on_step is not None:
            self.on_step(self.step, loss_value)
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(loss=f"{loss_value:.2f}", refresh=False)
        if self.step % self.tc.log_every == 0 or self.step == self.tc.max_steps:
            mean = sum(self.window) / len(self.window)
            lr = self.optimizer.param_groups[0]["lr"]
            write_event(self.run_dir, {"event": "train", "step": self.step, "loss": mean, "lr": lr})
            if self.writer is not None:
                self.writer.add_scalar("train/loss", mean, self.step)
                self.writer.add_scalar("train/lr", lr, self.step)
                if self.bar is not None and self.bar.format_dict.get("rate"):
                    self.writer.add_scalar("train/steps_per_s", self.bar.format_dict["rate"], self.step)
            self.window.clear()

    # ---------------------------------------------------------------------------------------------- validation

    def validate(self) -> dict[str, float]:
        """Validation loss and IoU at the current step (summed over ranks); rank 0 keeps the weights as
        model.safetensors if the selected metric is finite and the best so far, and logs the event.

        Returns:
            {"loss", "iou"} (iou NaN when no validation shape has one: see `aonet.training.validation`).
        """
        sums = validate(
            self.model, self.val_loader, threshold=self.tc.threshold, device=self.device, amp=self.tc.amp
        )
        if self.env.distributed:
            keys = ("loss_sum", "iou_sum", "iou_n", "n")
            sums = dict(zip(keys, all_reduce_sum([sums[k] for k in keys], self.device), strict=True))
        result = mean_metrics(sums)
        if not self.env.is_main:
            return result
        better = self._is_better(result[self.tc.select_metric])
        if better:
            self.state["best"], self.state["best_step"] = result[self.tc.select_metric], self.step
            save_model(self.model, self.run_dir, config=self.cfg)
        write_event(
            self.run_dir,
            {
                "event": "val",
                "step": self.step,
                "val_loss": result["loss"],
                "val_iou": result["iou"],
                "best": self.state["best"],
                "best_step": self.state["best_step"],
            },
        )
        if self.writer is not None:
            self.writer.add_scalar("val/loss", result["loss"], self.step)
            self.writer.add_scalar("val/iou", result["iou"], self.step)
            if self.render_items:
                self.writer.add_image(
                    "val/predictions",
                    render_predictions(self.model, self.render_items, device=self.device),
                    self.step,
                )
        best = (
            "no best yet"
            if self.state["best"] is None
            else f"best {self.state['best']:.4f} at {self.state['best_step']}"
        )
        log.info(
            f"step {self.step}: val loss {result['loss']:.3f}, val IoU {result['iou']:.4f}"
            + (" (best)" if better else f" ({best})")
        )
        return result

    def _is_better(self, value: float) -> bool:
        """A finite metric better than the best so far (higher IoU / lower loss); NaN or inf never is."""
        best = self.state["best"]
        if not math.isfinite(value):
            return False
        return best is None or (value > best if self.tc.select_metric == "iou" else value < best)

    # ---------------------------------------------------------------------------------------------- save / run

    def save(self) -> None:
        """Record the elapsed time and (rank 0) write checkpoints/latest.safetensors at the current step."""
        self.state["elapsed"] = self.elapsed_before + time.monotonic() - self.t_start
        if self.env.is_main:
            self.state["step"] = self.step
            save_checkpoint(
                self.run_dir / LATEST,
                model=self.model,
                config=self.cfg,
                optimizer=self.optimizer,
                scaler=self.scaler,
                train_state=dict(self.state),
            )

    def run(self) -> Path:
        """Train from the start step to max_steps (or max_time, or a signal), validate the final weights, save
        latest and (rank 0) summary.json. Returns the run directory.

        Raises:
            Interrupted: SIGTERM or SIGUSR1 (after saving latest); KeyboardInterrupt (after saving latest).
            TrainingDiverged: see `train_step`.
        """
        if self.env.is_main and self.progress:
            from tqdm import tqdm

            self.bar = tqdm(
                total=self.tc.max_steps,
                initial=self.start_step,
                desc="train",
                unit="step",
                dynamic_ncols=True,
            )
        self.t_start = time.monotonic()
        self.elapsed_before = float(self.state.get("elapsed", 0.0))
        self.signals.install()
        try:
            stop_reason = self._loop()
            if stop_reason in StopSignals.NAMES:
                self._stop_for_signal(stop_reason)
            self._finish()
        except KeyboardInterrupt:
            if self.env.is_main:
                self.save()
                log.info(
                    f"interrupted at step {self.step}; saved {self.run_dir / LATEST} (resume with --resume)"
                )
            raise
        finally:
            self._close()
        if self.env.is_main:
            self._write_summary(stop_reason)
        return self.run_dir

    def _loop(self) -> str:
        """Steps until the sampler ends ("max_steps"), time runs out ("max_time") or a signal arrives (its name)."""
        for batch in self.loader:
            if self.device.type == "cpu":
                threads.adapt()  # per step: threads for the cores other processes leave free (aonet.threads)
            result = self.train_step(batch)
            self._after_step(result.loss)
            if self.step % self.tc.validate_every == 0 and len(self.val_ds):
                self.validate()
                self.last_val_step = self.step
            if self.step % self.tc.checkpoint_every == 0:
                self.save()
            if (
                result.signal is not None and self.step < self.tc.max_steps
            ):  # a signal on any rank: all stop here
                return result.signal
            if result.over_time:
                return "max_time"
        return "max_steps"

    def _stop_for_signal(self, name: str) -> None:
        self.save()
        if self.env.distributed:
            import torch.distributed as dist

            dist.barrier()  # no rank exits before rank 0 has saved
        raise Interrupted(
            f"stopped by {name} at step {self.step}; saved {self.run_dir / LATEST} "
            f"(resume with: aonet train --out {self.run_dir} --resume)",
            StopSignals.EXIT_CODES[name],
        )

    def _finish(self) -> None:
        """Validate the final weights (they may be the best) unless just done, make sure model.safetensors
        exists, and save latest."""
        has_val = len(self.val_ds) > 0
        if (
            has_val
            and self.last_val_step != self.step
            and (self.step > self.start_step or self.state["best"] is None)
        ):
            self.validate()
        if self.env.is_main and (not has_val or self.state["best"] is None):
            why = (
                f"validation split {self.cfg.data.val_split!r} is empty"
                if not has_val
                else f"no validation gave a finite val {self.tc.select_metric}"
            )
            log.warning(f"{why}: {MODEL_FILE} holds the final weights")
            save_model(self.model, self.run_dir, config=self.cfg)
        self.save()

    def _close(self) -> None:
        self.signals.restore()
        if self.bar is not None:
            self.bar.close()
        if self.writer is not None:
            self.writer.close()

    def _write_summary(self, stop_reason: str) -> None:
        tc, state = self.tc, self.state
        summary = {
            "step": self.step,
            "max_steps": tc.max_steps,
            "stopped": stop_reason,
            "metric": tc.select_metric,
            "best": state["best"],
            "best_step": state["best_step"],
            "elapsed_s": state["elapsed"],
            "device": str(self.device),
            "world_size": self.env.world,
            "model": str(self.run_dir / MODEL_FILE),
            "config": str(self.run_dir / CONFIG_FILE),
            "allocator_tuned": self.allocator_tuned,
        }
        atomic_write_json(self.run_dir / SUMMARY_FILE, summary)
        log.info(
            f"done: step {self.step} ({stop_reason}); best val {tc.select_metric} {state['best']} at step "
            f"{state['best_step']} -> {self.run_dir / MODEL_FILE}"
        )


# ------------------------------------------------------------------------------------------------ entry point


def prepare_device(tc: TrainConfig, env: DistEnv) -> torch.device:
    """The device of this process (rank `local_rank`'s GPU under DDP), with the CPU cores split between the
    ranks of one machine.

    Raises:
        AonetError: an unavailable device, or fp16 without CUDA.
    """
    device = select_device(tc.device)
    if env.distributed and device.type == "cuda":
        device = torch.device("cuda", env.local_rank)
        torch.cuda.set_device(device)
    if tc.amp == "fp16" and device.type != "cuda":
        raise AonetError(f"train.amp=fp16 needs CUDA (device is {device.type}); use train.amp=bf16 or none")
    if device.type == "cpu":
        threads.split_cores(int(os.environ.get("LOCAL_WORLD_SIZE", "1")))  # DDP ranks on one machine share it
    return device


def tune_allocator(tc: TrainConfig, device: torch.device) -> bool:
    """Apply `train.keep_freed_memory` on a CPU device (`aonet.device.keep_freed_memory`: process-wide, kept after
    training). Returns whether glibc's malloc was set (False on GPUs, off glibc, or when opted out)."""
    if device.type != "cpu" or not tc.keep_freed_memory or not keep_freed_memory():
        return False
    log.debug("aonet: glibc malloc tuned to keep freed memory (train.keep_freed_memory)")
    return True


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
    on_step: Callable[[int, float], None] | None = None,
) -> Path:
    """Train an OccupancyNetwork and return its run directory (layout in `aonet.training.runlog`).

    Every setting that shapes the run is a field of `cfg` and recorded in train_config.json (memory format,
    BatchNorm synchronisation, TensorBoard, the allocator setting, LR schedule, gradient clipping).

    Best checkpoint: model.safetensors holds the weights of the validation with the best finite
    `train.select_metric`. A validation whose metric is undefined (val IoU NaN: every shape's prediction and
    ground truth empty) or not finite is logged but never the best; if no validation of the run was usable (or
    the val split is empty), model.safetensors holds the final weights and summary.json's "best" is None.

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
    cfg = copy_config(cfg)
    if max_steps is not None:
        cfg.train.max_steps = int(max_steps)
    if max_time is not None:
        cfg.train.max_time = float(max_time)
    ckpt = check_run_folder(run_dir, cfg, resume)
    validate_config(cfg)
    env = DistEnv.from_environ()
    device = prepare_device(cfg.train, env)
    trainer = Trainer(
        cfg,
        run_dir,
        device=device,
        env=env,
        ckpt=ckpt,
        progress=progress,
        on_step=on_step,
        allocator_tuned=tune_allocator(cfg.train, device),
    )
    with process_group(env, device):
        trainer.setup(train_dataset, val_dataset)
        return trainer.run()
