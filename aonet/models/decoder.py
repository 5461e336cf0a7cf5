"""ONet's occupancy decoder: points p (B, T, 3) conditioned on a code c (B, c_dim) -> logits (B, T).

net = fc_p(p); 5 x [net += fc_1(relu(norm_1(fc_0(relu(norm_0(net, c))), c)))]; logits = fc_out(relu(norm(net, c)))
with conditional normalisation norm(x, c) = gamma(c) * N(x) + beta(c). N is BatchNorm over batch x points
("cbn", ONet's `DecoderCBatchNorm`, Mescheder et al. CVPR 2019) or per-sample statistics over the T points
("adain", the normalisation ablation of Salvi et al. IJCNN 2020). Layers are Linear on (B, T, C) (ONet uses
Conv1d(k=1) on (B, C, T); same weights without the trailing 1). Speed paths live apart: `fused.py` (training,
switched by the `fused` flag) and `folded.py` (inference for one code).
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from aonet.errors import AonetError
from aonet.models.fused import cbn_relu_train


class ConditionalNorm(nn.Module):
    """Conditional normalisation of features x (B, T, F) by a code c (B, c_dim).

    Args:
        c_dim: code size; f_dim: feature size.
        norm: "cbn" — affine-free BatchNorm1d over all B*T points (running statistics in eval mode);
            "adain" — each sample normalised over its own T points (no running statistics). Note that
            with "adain" a point's output depends on the other points queried with it.
        eps: added to the variance.
        fused: with "cbn", compute relu(norm(x, c)) in training mode as one autograd node
            (`aonet.models.fused`): the same function, fewer passes over the activations, results equal up to
            rounding (not bit for bit) to the op-by-op path. Off by default; switched by whoever trains
            (`aonet.models.fused.set_fused`). Eval mode and calls without `relu` are the same either way.

    gamma(c) starts at 1 and beta(c) at 0 (weights zero, as ONet), so the layer starts as plain BN.
    """

    def __init__(
        self,
        c_dim: int,
        f_dim: int,
        *,
        norm: Literal["cbn", "adain"] = "cbn",
        eps: float = 1e-5,
        fused: bool = False,
    ):
        super().__init__()
        if norm not in ("cbn", "adain"):
            raise AonetError(f"norm must be 'cbn' or 'adain', got {norm!r}")
        if fused and norm != "cbn":
            raise AonetError("fused=True needs norm='cbn' (the fused node is batch norm + ReLU)")
        self.norm, self.eps, self.fused = norm, eps, fused
        self.gamma = nn.Linear(c_dim, f_dim)
        self.beta = nn.Linear(c_dim, f_dim)
        self.bn = nn.BatchNorm1d(f_dim, affine=False, eps=eps) if norm == "cbn" else None
        nn.init.zeros_(self.gamma.weight)
        nn.init.ones_(self.gamma.bias)
        nn.init.zeros_(self.beta.weight)
        nn.init.zeros_(self.beta.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor, *, relu: bool = False) -> torch.Tensor:
        """x (B, T, F), c (B, c_dim) -> (B, T, F); with `relu`, relu(norm(x, c)) (every use in the decoder)."""
        gamma = self.gamma(c)  # (B, F)
        beta = self.beta(c)
        if relu and self.fused and self.training:
            return cbn_relu_train(self.bn, x, gamma, beta, self.eps)
        gamma, beta = gamma[:, None], beta[:, None]  # (B, 1, F)
        if self.bn is None:  # AdaIN: biased variance over the points of each sample
            var, mean = torch.var_mean(x, dim=1, keepdim=True, correction=0)
            out = gamma * (x - mean) * torch.rsqrt(var + self.eps) + beta
        elif (
            self.training or not self.bn.track_running_stats
        ):  # also SyncBatchNorm / GlobalBatchNorm under DDP
            out = gamma * self.bn(x.reshape(-1, x.shape[-1])).view_as(x) + beta
        else:
            scale = gamma * torch.rsqrt(
                self.bn.running_var + self.eps
            )  # eval: BN + affine as one scale/shift
            shift = beta - self.bn.running_mean * scale
            out = torch.addcmul(shift, x, scale)
        return torch.relu(out) if relu else out

    def extra_repr(self) -> str:
        return f"norm={self.norm!r}, fused={self.fused}"


class ConditionalResnetBlock(nn.Module):
    """Pre-activation ResNet block with conditional normalisation, on features x (B, T, size); the identity at
    initialisation.

    ONet zero-initialises fc_1's weight; we zero its bias too, so the block is exactly the identity at
    initialisation (ONet's adds a constant of at most 1/16 per channel). `norm`, `fused`: see ConditionalNorm.
    """

    def __init__(self, c_dim: int, size: int, *, norm: Literal["cbn", "adain"] = "cbn", fused: bool = False):
        super().__init__()
        self.norm_0 = ConditionalNorm(c_dim, size, norm=norm, fused=fused)
        self.norm_1 = ConditionalNorm(c_dim, size, norm=norm, fused=fused)
        self.fc_0 = nn.Linear(size, size)
        self.fc_1 = nn.Linear(size, size)
        nn.init.zeros_(self.fc_1.weight)
        nn.init.zeros_(self.fc_1.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """x (B, T, size), c (B, c_dim) -> x + residual (B, T, size)."""
        h = self.fc_0(self.norm_0(x, c, relu=True))
        return x + self.fc_1(self.norm_1(h, c, relu=True))


class OccupancyDecoder(nn.Module):
    """Occupancy decoder f(p, c) -> logit (ONet `DecoderCBatchNorm` with z_dim = 0).

    Args:
        dim: point dimension (3).
        c_dim: code size.
        hidden_size: block width.
        n_blocks: number of conditional ResNet blocks.
        norm: "cbn" or "adain".
        fused: the fused CBN+ReLU training node in every norm (needs "cbn"; see ConditionalNorm).

    For fast mesh extraction of one code, see `aonet.models.folded.FoldedDecoder`.
    """

    def __init__(
        self,
        *,
        dim: int = 3,
        c_dim: int = 256,
        hidden_size: int = 256,
        n_blocks: int = 5,
        norm: Literal["cbn", "adain"] = "cbn",
        fused: bool = False,
    ):
        super().__init__()
        self.fc_p = nn.Linear(dim, hidden_size)
        self.blocks = nn.ModuleList(
            ConditionalResnetBlock(c_dim, hidden_size, norm=norm, fused=fused) for _ in range(n_blocks)
        )
        self.norm = ConditionalNorm(c_dim, hidden_size, norm=norm, fused=fused)
        self.fc_out = nn.Linear(hidden_size, 1)

    def forward(self, points: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """points (B, T, dim) in the object frame, c (B, c_dim) -> logits (B, T) (log-odds of occupancy)."""
        net = self.fc_p(points)  # (B, T, hidden)
        for block in self.blocks:
            net = block(net, c)
        return self.fc_out(self.norm(net, c, relu=True)).squeeze(-1)
