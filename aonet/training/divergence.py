"""The NaN guard: when the training loss stops being finite, say whether the data or the weights are the cause."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from aonet.config import Config
from aonet.errors import AonetError
from aonet.training.runlog import LATEST, latest_step

BATCH_KEYS = ("image", "points", "occupancies")


class TrainingDiverged(AonetError):
    """The training loss became NaN or infinite; the run stopped and kept its last good checkpoint."""


def batch_is_finite(batch: dict[str, torch.Tensor]) -> bool:
    """Whether the image, points and occupancies of a training batch are all finite."""
    return all(bool(torch.isfinite(batch[k]).all()) for k in BATCH_KEYS)


def divergence_message(
    loss_value: float,
    step: int,
    run_dir: Path,
    cfg: Config,
    batch: dict[str, torch.Tensor],
    keys: list[tuple[int, int]],
    train_ds: Any,
    model: nn.Module,
    bad_data: bool,
) -> str:
    """Why the loss of step `step + 1` is not finite -- bad training data or diverged weights -- and what is left.

    Args:
        keys: this rank's (epoch, index) keys of the batch (`StepBatchSampler.share(step)`).
        bad_data: whether any rank's batch held a NaN or inf.
    """
    at = latest_step(run_dir)
    if at is None:
        kept = (
            f"No checkpoint was saved before (the first is written at step {cfg.train.checkpoint_every}), "
            "so there is nothing to resume"
        )
    else:
        kept = f"The last good checkpoint is {run_dir / LATEST} (step {at})"
    if bad_data:
        where = _bad_shapes(batch, keys, train_ds) or "another process's share"
        return (
            f"training loss became {loss_value} at step {step + 1} because the training data is not finite: "
            f"NaN or inf in {where} of {cfg.data.root}; stopped. Fix or remove those shapes (the learning rate "
            f"is not the cause). {kept}"
        )
    weights_bad = [n for n, p in model.named_parameters() if not bool(torch.isfinite(p).all())]
    cause = (
        f"the weights are not finite ({', '.join(weights_bad[:3])}{' ...' if len(weights_bad) > 3 else ''}): "
        "training diverged"
        if weights_bad
        else "the network's output overflowed"
    )
    return (
        f"training loss became {loss_value} at step {step + 1}: {cause}; stopped. {kept}; try a lower "
        "train.lr or train.amp=none"
    )


def _bad_shapes(batch: dict[str, torch.Tensor], keys: list[tuple[int, int]], train_ds: Any) -> str:
    """ "synset/model (points, image), ..." for the items of this rank's batch with a non-finite field ("" if none)."""
    models = getattr(train_ds, "models", None)
    bad: dict[str, list[str]] = {}
    for field_name in BATCH_KEYS:
        rows = (~torch.isfinite(batch[field_name].flatten(1))).any(1).nonzero().flatten().tolist()
        for i in rows:
            idx = keys[i][1]
            name = "/".join(models[idx]) if models is not None else f"item {idx}"
            if field_name not in bad.setdefault(name, []):  # a shape can be in a batch more than once
                bad[name].append(field_name)
    return ", ".join(f"{name} ({', '.join(fields)})" for name, fields in bad.items())
