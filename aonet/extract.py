"""Mesh extraction from a model: one shape's code as an occupancy field (`ModelField`), and the options of
`aonet generate` / `aonet reconstruct` / the demo (`ExtractOptions`). The model-free algorithms (MISE, marching
cubes, simplification, refinement) are in `aonet.mise`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import trimesh

from aonet.device import fast_bf16
from aonet.mise import extract_mesh
from aonet.models.folded import FoldedDecoder, FoldedXAttnDecoder, can_fold, can_fold_xattn

ROW_MULTIPLE = 512
"""ModelField pads each decoder call to a multiple of this many points, so that the few distinct shapes keep
their oneDNN kernels cached (each new shape costs a kernel setup, in bf16 on the CPU notably)."""


def _pad_rows(x: torch.Tensor, multiple: int) -> torch.Tensor:
    """(N, ...) -> (ceil(N / multiple) * multiple, ...) by repeating the last row (N >= 1)."""
    extra = -len(x) % multiple
    if extra == 0 or len(x) == 0:
        return x
    return torch.cat([x, x[-1:].expand(extra, *x.shape[1:])])


class ModelField:
    """Wraps an occupancy network and one shape's code into a `Field`.

    Args:
        model: object with `decode(points (B, T, 3), code (B, c_dim)) -> logits (B, T)` (an OccupancyNetwork in
            eval mode).
        code: (c_dim,) or (1, c_dim) latent code of one shape, from `model.encode`.
        bf16: run the decoder's hidden x hidden matrix products in bfloat16 (fast on AMX CPUs and GPUs).
        check_bf16: with `bf16`, recompute in fp32 every point whose bf16 logit lies within a margin of the
            surface level (`level`, which `extract_mesh` sets): the margin is `margin_factor` (2) times the
            largest bf16 error on 4096 points spread over the first call (MISE's coarse lattice). Wherever the
            bf16 error stays under that margin, every inside/outside decision (so MISE's refinement and the mesh
            topology) is the fp32 one and vertices move by a fraction of a cell at most. Costs little for trained
            (steep) fields; on nearly flat fields (random weights) most points would be recomputed, so once more
            than half of the points so far needed it the field switches to plain fp32 for good (`bf16` becomes
            False).
        margin_factor: see `check_bf16`.
        compile: run the main decoding path (bf16 if `bf16`, else fp32) through torch.compile (see
            `aonet.models.folded.FoldedDecoder`; opt-in: the first call compiles, which needs a C++ compiler).

    Attributes:
        level: logit of the surface (None: no check). points_rechecked: points recomputed in fp32 so far.
    """

    def __init__(
        self,
        model: Any,
        code: torch.Tensor,
        *,
        bf16: bool = False,
        check_bf16: bool = True,
        margin_factor: float = 2.0,
        compile: bool = False,
    ) -> None:
        self.model = model
        self.margin_factor = margin_factor
        self.code = code.reshape(1, -1)
        self.device = self.code.device
        self.bf16 = bf16
        self.check_bf16 = check_bf16
        self.level: float | None = None
        self.margin: float | None = None
        self.points_checked = 0
        self.points_rechecked = 0
        # An eval-mode CBN decoder specialised to this code (aonet.models.folded.FoldedDecoder): same logits,
        # fewer passes. Other models go through model.decode (under autocast for bf16).
        self._folded: dict[bool, Any] = {}
        decoder = getattr(model, "decoder", None)
        folded = (
            FoldedDecoder if can_fold(decoder) else FoldedXAttnDecoder if can_fold_xattn(decoder) else None
        )
        if folded is not None:  # the xattn one folds its CBN blocks; its attention stays per point
            self._folded[False] = folded(decoder, self.code, compile=compile and not bf16)
            if bf16:
                self._folded[True] = folded(decoder, self.code, dtype=torch.bfloat16, compile=compile)

    def _decode(self, points: torch.Tensor, bf16: bool) -> torch.Tensor:
        n = len(points)
        padded = _pad_rows(points, ROW_MULTIPLE)
        if bf16 in self._folded:
            return self._folded[bf16](padded)[:n]
        if bf16:
            with torch.autocast(self.device.type, dtype=torch.bfloat16):
                return self.model.decode(padded[None], self.code)[0, :n].float()
        return self.model.decode(padded[None], self.code)[0, :n]

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        """(N, 3) points -> (N,) logits; differentiable in the points (fp32 `model.decode`) when they require grad."""
        if points.requires_grad and torch.is_grad_enabled():  # refinement: the folded decoder has no autograd
            return self.model.decode(points[None], self.code)[0]
        return self.evaluate(points, chunk=max(len(points), 1))

    def evaluate(self, points: torch.Tensor, *, chunk: int) -> torch.Tensor:
        """(N, 3) points on the field's device -> (N,) logits, decoding `chunk` points per call; with bf16 and a
        level set, the near-surface points of all chunks are re-checked in fp32 together (few, full calls)."""
        bf16 = self.bf16
        logits = torch.cat([self._decode(points[i : i + chunk], bf16) for i in range(0, len(points), chunk)])
        if not bf16 or not self.check_bf16 or self.level is None or len(points) == 0:
            return logits
        if self.margin is None:
            probe = torch.arange(0, len(points), max(1, len(points) // 4096), device=points.device)[:4096]
            error = (self._decode(points[probe], bf16=False) - logits[probe]).abs().max()
            self.margin = max(self.margin_factor * float(error), 1e-4)
        near = ((logits - self.level).abs() < self.margin).nonzero().squeeze(1)
        self.points_checked += len(points)
        self.points_rechecked += len(near)
        for i in range(0, len(near), chunk):
            index = near[i : i + chunk]
            logits[index] = self._decode(points[index], bf16=False).to(logits.dtype)
        if self.points_checked >= 8192 and 2 * self.points_rechecked > self.points_checked:
            self.bf16 = False  # a flat field: checking costs more than fp32
        return logits


@dataclass
class ExtractOptions:
    """How a model's meshes are extracted (`aonet generate`, `aonet reconstruct`, the demo); ONet's defaults."""

    resolution0: int = 32
    upsampling_steps: int = 2
    threshold: float | None = None
    """Occupancy probability of the surface; None = the run's `train.threshold` (0.2 in every preset)."""
    dense: int | None = None
    """Evaluate a full (dense+1)^3 grid instead of MISE."""
    simplify: int | None = None
    """Decimate to about this many faces."""
    refine_steps: int = 0
    bf16: bool | None = None
    """bfloat16 decoder matmuls with points near the surface re-checked in fp32 (see ModelField); None = where
    bf16 is fast (`aonet.device.fast_bf16`: AMX CPUs, CUDA GPUs), False = plain fp32."""
    chunk: int | None = None
    """Points per decoder call; None = 4096 on the CPU, 65536 on GPUs."""
    compile: bool = False
    """torch.compile the folded decoder (faster decoding after a slow first call; needs a C++ compiler)."""

    def extract(
        self, model: Any, code: torch.Tensor, *, tau: float = 0.2, device: torch.device | str | None = None
    ) -> tuple[trimesh.Trimesh, dict[str, Any]]:
        """Mesh of one code (c_dim,) of `model` (eval mode) -> (mesh, `extract_mesh` stats).

        `tau` is the surface probability used when `threshold` is None (the run's own)."""
        return extract_mesh(
            ModelField(
                model,
                code,
                bf16=fast_bf16(code.device) if self.bf16 is None else self.bf16,
                compile=self.compile,
            ),
            resolution0=self.resolution0,
            upsampling_steps=self.upsampling_steps,
            threshold=self.threshold if self.threshold is not None else tau,
            dense=self.dense,
            simplify=self.simplify,
            refine_steps=self.refine_steps,
            chunk=self.chunk,
            device=device,
        )
