"""Validation during training: loss and IoU of the network on the val split, and the TensorBoard prediction grid.

IoU follows `aonet.metrics.iou` (one definition, as evaluation): a shape whose prediction and ground truth are
both empty has no IoU (NaN, ONet's convention) and is left out of the mean. When no shape has one, the mean
IoU is NaN; the trainer never picks such a validation as the best (see `aonet.training.trainer`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from aonet import threads
from aonet.training.loss import autocast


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
    "points_iou", in eval mode. Sums over shapes (kept as sums for DDP reduction); `mean_metrics` divides.

    Args:
        model: an OccupancyNetwork (unwrapped).
        loader: iterable of collated batches with image (B,3,H,W), points (B,T,3), occupancies (B,T),
            points_iou (B,N,3), occupancies_iou (B,N).
        threshold: occupancy probability tau in (0, 1); a point is predicted inside where p >= tau.
        chunk_points: decode at most about this many points per call (B * chunk), to bound memory.

    Returns:
        {"loss_sum", "iou_sum", "iou_n", "n"}: per-shape loss (summed over its T points) summed over the n
        shapes; `aonet.metrics.iou` per shape summed over the iou_n shapes where it is defined (not NaN).
    """
    from aonet.geometry import probability_to_logit
    from aonet.metrics import iou

    device = torch.device(device)
    was_training = model.training
    model.eval()
    logit_tau = probability_to_logit(threshold)
    loss_sum = iou_sum = 0.0
    n = iou_n = 0
    for batch in loader:
        threads.adapt()  # per batch, as the training steps (aonet.threads)
        images = batch["image"].to(device)
        with autocast(device, amp):
            c = model.encode(images)
            logits = model.decode(batch["points"].to(device), c)
        bce = F.binary_cross_entropy_with_logits(
            logits.float(), batch["occupancies"].to(device).float(), reduction="none"
        )
        loss_sum += float(bce.sum())
        pred = _predict_inside(model, batch["points_iou"].to(device), c, logit_tau, device, amp, chunk_points)
        gt = (batch["occupancies_iou"] >= 0.5).numpy()
        for shape_iou in (iou(p, g) for p, g in zip(pred, gt, strict=True)):
            if not math.isnan(shape_iou):
                iou_sum += shape_iou
                iou_n += 1
        n += images.shape[0]
    model.train(was_training)
    return {"loss_sum": loss_sum, "iou_sum": iou_sum, "iou_n": iou_n, "n": n}


def _predict_inside(
    model: nn.Module,
    points: torch.Tensor,
    c: Any,
    logit_tau: float,
    device: torch.device,
    amp: str,
    chunk_points: int,
) -> np.ndarray:
    """(B, N) bool: logit >= logit(tau) at `points` (B, N, 3), decoded in chunks of about `chunk_points` points."""
    step = max(1, chunk_points // points.shape[0])
    chunks = []
    for s in range(0, points.shape[1], step):
        with autocast(device, amp):
            chunks.append((model.decode(points[:, s : s + step], c).float() >= logit_tau).cpu())
    return torch.cat(chunks, 1).numpy() if chunks else np.zeros(points.shape[:2], dtype=bool)


def mean_metrics(sums: dict[str, float]) -> dict[str, float]:
    """{"loss", "iou"}: the means of `validate`'s sums (possibly all-reduced over ranks). loss: per shape over n
    shapes; iou: over the shapes where it is defined, NaN when there are none (or no shapes at all)."""
    return {
        "loss": sums["loss_sum"] / max(sums["n"], 1),
        "iou": sums["iou_sum"] / sums["iou_n"] if sums["iou_n"] > 0 else math.nan,
    }


@torch.no_grad()
def render_predictions(
    model: nn.Module,
    items: Sequence[dict[str, Any]],
    *,
    device: torch.device | str = "cpu",
    resolution: int = 64,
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
        tiles += [
            F.interpolate(image.cpu(), size=(r, r), mode="bilinear", align_corners=False)[0].clamp(0, 1),
            prob.expand(3, r, r),
            _ground_truth_slice(item, r).expand(3, r, r),
        ]
    model.train(was_training)
    return make_grid(tiles, nrow=3, padding=2, pad_value=1.0)


def _ground_truth_slice(item: dict[str, Any], r: int) -> torch.Tensor:
    """(r, r) occupancy of the item's points_iou within half a cell of z = 0 (0.5 where no point falls)."""
    gt = torch.full((r, r), 0.5)
    pts, occ = item["points_iou"], item["occupancies_iou"].float()
    near = pts[:, 2].abs() < 0.55 / r
    cols = ((pts[near, 0] + 0.55) / 1.1 * r).long().clamp(0, r - 1)
    rows = ((0.55 - pts[near, 1]) / 1.1 * r).long().clamp(0, r - 1)
    gt[rows, cols] = occ[near]
    return gt
