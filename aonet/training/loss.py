"""The training objective and the autocast context shared by training and validation.

Loss (Mescheder et al., CVPR 2019; im2mesh `onet/training.py`, `Trainer.compute_loss`): binary cross-entropy on
the occupancy logits, summed over the T sampled points of a shape and averaged over the batch.
"""

from __future__ import annotations

import contextlib
from typing import Any

import torch
import torch.nn.functional as F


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


def autocast(device: torch.device, amp: str) -> Any:
    """The autocast context of `train.amp` ("none": no autocast; "bf16" / "fp16") on `device`."""
    if amp == "none":
        return contextlib.nullcontext()
    dtype = torch.bfloat16 if amp == "bf16" else torch.float16
    return torch.autocast(device_type=device.type, dtype=dtype)
