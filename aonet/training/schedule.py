"""Learning-rate schedules (`train.lr_schedule`), a pure function of the step so that a resumed run continues the
same curve. The default (`constant`, no warmup) is ONet's and Salvi et al.'s training: Adam at a fixed `lr`."""

from __future__ import annotations

import math

from aonet.config import TrainConfig


def lr_factor(tc: TrainConfig, step: int) -> float:
    """The factor of `tc.lr` used by the optimizer step that takes the model from step `step` to `step + 1`.

    warmup: (step + 1) / lr_warmup_steps for step < lr_warmup_steps; then, with s = step - lr_warmup_steps and
    D = lr_decay_steps, d = lr_decay: constant 1; cosine d + (1 - d) (1 + cos(pi min(s, D) / D)) / 2 (1 at s = 0,
    d from s = D on); step d ** floor(s / D).

    Args:
        tc: the training config (lr_schedule, lr_warmup_steps, lr_decay_steps, lr_decay).
        step: optimizer steps taken so far, >= 0.

    Returns:
        a factor in (0, 1] (0 possible only with lr_decay = 0).
    """
    if step < tc.lr_warmup_steps:
        return (step + 1) / tc.lr_warmup_steps
    s = step - tc.lr_warmup_steps
    if tc.lr_schedule == "cosine":
        progress = min(s, tc.lr_decay_steps) / tc.lr_decay_steps
        return tc.lr_decay + (1.0 - tc.lr_decay) * 0.5 * (1.0 + math.cos(math.pi * progress))
    if tc.lr_schedule == "step":
        return tc.lr_decay ** (s // tc.lr_decay_steps)
    return 1.0


def is_scheduled(tc: TrainConfig) -> bool:
    """Whether the learning rate ever differs from `tc.lr` (False for the default: the optimizer is left alone)."""
    return tc.lr_schedule != "constant" or tc.lr_warmup_steps > 0
