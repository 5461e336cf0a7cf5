"""ONet's occupancy decoder: points p (B, T, 3) conditioned on a code c (B, c_dim) -> logits (B, T).

net = fc_p(p); 5 x [net += fc_1(relu(norm_1(fc_0(relu(norm_0(net, c))), c)))]; logits = fc_out(relu(norm(net, c)))
with conditional normalisation norm(x, c) = gamma(c) * N(x) + beta(c). N is BatchNorm over batch x points
("cbn", ONet's `DecoderCBatchNorm`) or per-sample statistics over the T points ("adain", the paper's ablation).
Layers are Linear on (B, T, C) (ONet uses Conv1d(k=1) on (B, C, T); same weights without the trailing 1).
In eval mode CBN is folded into one per-sample scale and shift (a single fused multiply-add).
"""

from __future__ import annotations

import logging
from typing import Any, Literal

import torch
from torch import nn

from aonet.errors import AonetError

log = logging.getLogger(__name__)


class ConditionalNorm(nn.Module):
    """Conditional normalisation of features x (B, T, F) by a code c (B, c_dim).

    Args:
        c_dim: code size; f_dim: feature size.
        norm: "cbn" — affine-free BatchNorm1d over all B*T points (running statistics in eval mode);
            "adain" — each sample normalised over its own T points (no running statistics). Note that
            with "adain" a point's output depends on the other points queried with it.

    gamma(c) starts at 1 and beta(c) at 0 (weights zero, as ONet), so the layer starts as plain BN.
    """

    def __init__(self, c_dim: int, f_dim: int, *, norm: Literal["cbn", "adain"] = "cbn", eps: float = 1e-5):
        super().__init__()
        if norm not in ("cbn", "adain"):
            raise AonetError(f"norm must be 'cbn' or 'adain', got {norm!r}")
        self.norm, self.eps = norm, eps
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
        if relu and self.training and type(self.bn) is nn.BatchNorm1d and self.bn.track_running_stats:
            return self._train_cbn_relu(x, gamma, beta)
        gamma, beta = gamma[:, None], beta[:, None]  # (B, 1, F)
        if self.bn is None:  # AdaIN: biased variance over the points of each sample
            var, mean = torch.var_mean(x, dim=1, keepdim=True, correction=0)
            out = gamma * (x - mean) * torch.rsqrt(var + self.eps) + beta
        elif self.training or not self.bn.track_running_stats:  # also SyncBatchNorm / GlobalBatchNorm under DDP
            out = gamma * self.bn(x.reshape(-1, x.shape[-1])).view_as(x) + beta
        else:
            scale = gamma * torch.rsqrt(self.bn.running_var + self.eps)  # eval: fold BN + affine into scale/shift
            shift = beta - self.bn.running_mean * scale
            out = torch.addcmul(shift, x, scale)
        return torch.relu(out) if relu else out

    def _train_cbn_relu(self, x: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
        """Training-mode CBN + ReLU as one autograd node (`_CBNReLU`); updates the BN running statistics."""
        bn = self.bn
        bn.num_batches_tracked.add_(1)
        momentum = bn.momentum if bn.momentum is not None else 1.0 / float(bn.num_batches_tracked)
        return _CBNReLU.apply(x, gamma, beta, bn.running_mean, bn.running_var, momentum, self.eps)


class _CBNReLU(torch.autograd.Function):
    """y = relu(gamma_b * (x - mean) / sqrt(var + eps) + beta_b), statistics over all B*T points of x (B, T, F).

    The same function and gradients as BatchNorm1d(affine=False) -> per-sample affine -> ReLU, with fewer passes
    over the (B, T, F) activations, where the decoder's training time goes on the CPU: ATen's batch-norm kernels
    (float32 statistics for bf16 activations; they also update the running statistics in place), one
    multiply-add and an in-place ReLU forward; backward, the ReLU mask, the two per-sample sums (d beta_b,
    d gamma_b) and batch-norm's own backward applied to gamma_b * g. Activations keep x's dtype.
    """

    @staticmethod
    def forward(ctx, x, gamma, beta, running_mean, running_var, momentum: float, eps: float):
        f = x.shape[-1]
        xhat, mean, invstd = torch.native_batch_norm(
            x.reshape(-1, f), None, None, running_mean, running_var, True, momentum, eps)
        xhat = xhat.view_as(x)
        scale, shift = gamma.to(x.dtype)[:, None], beta.to(x.dtype)[:, None]  # (B, 1, F)
        y = torch.addcmul(shift, xhat, scale).relu_()
        ctx.save_for_backward(x, xhat, y, scale, mean, invstd)
        ctx.eps, ctx.dtypes = eps, (gamma.dtype, beta.dtype)
        return y

    @staticmethod
    def backward(ctx, dy):
        x, xhat, y, scale, mean, invstd = ctx.saved_tensors
        f = x.shape[-1]
        g = torch.ops.aten.threshold_backward(dy, y, 0)  # gradient at the ReLU's input
        dbeta = g.sum(dim=1)  # (B, F)
        dgamma = (g * xhat).sum(dim=1)
        dx = torch.ops.aten.native_batch_norm_backward(
            (g * scale).reshape(-1, f), x.reshape(-1, f), None, None, None, mean, invstd, True, ctx.eps,
            [True, False, False])[0]
        return dx.view_as(x), dgamma.to(ctx.dtypes[0]), dbeta.to(ctx.dtypes[1]), None, None, None, None


class ConditionalResnetBlock(nn.Module):
    """Pre-activation ResNet block with conditional normalisation; the identity at initialisation.

    ONet zero-initialises fc_1's weight; we zero its bias too, so the block is exactly the identity at
    initialisation (ONet's adds a constant of at most 1/16 per channel).
    """

    def __init__(self, c_dim: int, size: int, *, norm: Literal["cbn", "adain"] = "cbn"):
        super().__init__()
        self.norm_0 = ConditionalNorm(c_dim, size, norm=norm)
        self.norm_1 = ConditionalNorm(c_dim, size, norm=norm)
        self.fc_0 = nn.Linear(size, size)
        self.fc_1 = nn.Linear(size, size)
        nn.init.zeros_(self.fc_1.weight)
        nn.init.zeros_(self.fc_1.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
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
    """

    def __init__(
        self,
        *,
        dim: int = 3,
        c_dim: int = 256,
        hidden_size: int = 256,
        n_blocks: int = 5,
        norm: Literal["cbn", "adain"] = "cbn",
    ):
        super().__init__()
        self.fc_p = nn.Linear(dim, hidden_size)
        self.blocks = nn.ModuleList(ConditionalResnetBlock(c_dim, hidden_size, norm=norm) for _ in range(n_blocks))
        self.norm = ConditionalNorm(c_dim, hidden_size, norm=norm)
        self.fc_out = nn.Linear(hidden_size, 1)

    def forward(self, points: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """points (B, T, dim) in the object frame, c (B, c_dim) -> logits (B, T)."""
        net = self.fc_p(points)  # (B, T, hidden)
        for block in self.blocks:
            net = block(net, c)
        return self.fc_out(self.norm(net, c, relu=True)).squeeze(-1)

    def fold(self, c: torch.Tensor, dtype: torch.dtype = torch.float32, *, compile: bool = False) -> FoldedDecoder:
        """Specialise this eval-mode CBN decoder to one code c (c_dim,) or (1, c_dim): a callable mapping points
        (N, 3) -> logits (N,), for fast mesh extraction. See FoldedDecoder."""
        return FoldedDecoder(self, c, dtype=dtype, compile=compile)


def _relu_bits_(x: torch.Tensor) -> torch.Tensor:
    """In-place ReLU of a bfloat16/float16 tensor through its int16 bits: a negative value (sign bit set) is a
    negative int16 and clamps to 0 (= +0.0); a non-negative one is unchanged. Bit-identical to `relu_` for every
    non-NaN value (-0.0 gives +0.0), ~5x faster on CPUs, where PyTorch's half-precision element-wise kernels
    convert through float32."""
    x.view(torch.int16).clamp_min_(0)
    return x


def _folded_logits(points: torch.Tensor, w_p: torch.Tensor, blocks: tuple, s: torch.Tensor, t: torch.Tensor,
                   w_out: torch.Tensor, b_out: torch.Tensor) -> torch.Tensor:
    """FoldedDecoder's computation in plain operations, for torch.compile to fuse (`FoldedDecoder(compile=True)`)."""
    net = points.float() @ w_p
    for s0, t0, w0, b0, w1 in blocks:
        h = torch.relu(torch.addcmul(t0, net, s0)).to(w0.dtype)
        h = torch.relu(torch.addmm(b0, h, w0))
        net = net + (h @ w1).float()
    return torch.addmm(b_out, torch.relu(torch.addcmul(t, net, s)), w_out).squeeze(-1)


_COMPILED: dict[str, Any] = {}
"""Process-wide torch.compile of `_folded_logits` ("fn"), or the reason it failed ("failed")."""


def _compiled_logits(*args: Any) -> torch.Tensor | None:
    """`_folded_logits` through torch.compile (built on first use, dynamic shapes: one compilation for every
    chunk size); None once compiling has failed (no C++ compiler, unsupported backend), after one warning."""
    if "failed" in _COMPILED:
        return None
    try:
        if "fn" not in _COMPILED:
            log.info("compiling the folded decoder with torch.compile (first call only, ~10 s on a CPU)")
            _COMPILED["fn"] = torch.compile(_folded_logits, dynamic=True)
        return _COMPILED["fn"](*args)
    except Exception as exc:  # an optional accelerator: say why, then decode without it
        _COMPILED["failed"] = f"{type(exc).__name__}: {exc}"
        first_line = (str(exc).splitlines() or [type(exc).__name__])[0][:200]
        log.warning("torch.compile of the decoder failed, decoding without it (%s)", first_line)
        return None


class FoldedDecoder:
    """The eval-mode CBN decoder specialised to one code c: inference only, same logits up to rounding.

    Every CBN becomes a per-channel scale/shift computed once from c; the CBN after each block's fc_0 is folded
    into fc_0's weights (no ReLU between them); the biases added to the residual stream (fc_p's, each fc_1's)
    are carried as one offset folded into the next shift, and the residual add is fused into fc_1's matmul.
    Per block that leaves one multiply-add, two matmuls and two in-place ReLUs (on the int16 bits in bf16).

    With `dtype=torch.bfloat16` the two 256x256 matmuls of each block run in bf16 (AMX on recent x86 CPUs,
    tensor cores on GPUs) while the point coordinates, the residual stream, the scale/shifts and the output layer
    stay float32: rounding the coordinates or the stream to bf16 (8-bit mantissa; 0.002 in coordinates is a
    quarter of a 128^3 cell) doubled the logit error for ~10% of the time.
    Built by `OccupancyDecoder.fold(c)` on the decoder's device; call it with points (N, 3) -> logits (N,).
    With `compile`, calls go through torch.compile of the same computation in plain operations (the compiler
    fuses the element-wise passes between the matmuls: ~1.25-1.45x faster bf16 decoding on a 2-core AMX CPU; the
    first call compiles for ~10 s and needs a C++ compiler, and a failure falls back to eager with a warning).
    """

    @torch.no_grad()
    def __init__(
        self, decoder: OccupancyDecoder, c: torch.Tensor, dtype: torch.dtype = torch.float32, compile: bool = False
    ):
        if decoder.training:
            raise ValueError("fold() needs the decoder in eval mode (BatchNorm running statistics)")
        if decoder.norm.bn is None:
            raise ValueError("fold() needs CBN: AdaIN's statistics depend on the queried points")
        c = c.reshape(1, -1).float()

        def affine(norm: ConditionalNorm) -> tuple[torch.Tensor, torch.Tensor]:
            scale = norm.gamma(c)[0] * torch.rsqrt(norm.bn.running_var + norm.eps)
            return scale, norm.beta(c)[0] - norm.bn.running_mean * scale

        def tensor(t: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
            return t.detach().to(dtype).contiguous()

        self.dtype = dtype
        self.compile = compile
        self.w_p = tensor(decoder.fc_p.weight.t())  # (3, hidden); its bias travels in `offset`
        offset = decoder.fc_p.bias  # what the residual stream is missing: sum of the biases added to it
        blocks = []  # per block: (s0, t0, w0, b0, w1), plain tensors (no module lookups per call)
        for block in decoder.blocks:
            s0, t0 = affine(block.norm_0)
            s1, t1 = affine(block.norm_1)
            blocks.append((
                tensor(s0), tensor(t0 + s0 * offset),
                tensor((block.fc_0.weight * s1[:, None]).t(), dtype),  # (in, out) for x @ w
                tensor(block.fc_0.bias * s1 + t1, dtype),
                tensor(block.fc_1.weight.t(), dtype),
            ))  # fmt: skip
            offset = offset + block.fc_1.bias
        self.blocks = tuple(blocks)
        s, t = affine(decoder.norm)
        self.s, self.t = tensor(s), tensor(t + s * offset)
        self.w_out, self.b_out = tensor(decoder.fc_out.weight.t()), tensor(decoder.fc_out.bias)

    @torch.no_grad()
    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        """points (N, 3) -> logits (N,) float32."""
        if self.compile:
            logits = _compiled_logits(points, self.w_p, self.blocks, self.s, self.t, self.w_out, self.b_out)
            if logits is not None:
                return logits
        net = points.float() @ self.w_p  # (N, hidden) float32 residual stream, without its biases
        if self.dtype == torch.float32:
            for s0, t0, w0, b0, w1 in self.blocks:
                h = torch.addcmul(t0, net, s0).relu_()
                h = torch.addmm(b0, h, w0).relu_()
                net = torch.addmm(net, h, w1)  # residual add fused into the matmul
        else:
            for s0, t0, w0, b0, w1 in self.blocks:
                h = _relu_bits_(torch.addcmul(t0, net, s0).to(self.dtype))
                h = _relu_bits_(torch.addmm(b0, h, w0))
                net += h @ w1
        h = torch.addcmul(self.t, net, self.s).relu_()
        return torch.addmm(self.b_out, h, self.w_out).squeeze(-1)
