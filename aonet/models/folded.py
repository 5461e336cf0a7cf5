"""Inference speed path of the CBN decoder: `OccupancyDecoder` specialised to one code c (`FoldedDecoder`).

Mesh extraction decodes ~10^5-10^6 points of one shape; with c fixed, every conditional batch norm in eval mode
is a per-channel scale and shift, which folds into the neighbouring matmuls. Optional: bf16 matmuls (with an
int16 bit-trick ReLU) and torch.compile of the whole computation, cached once per process
(`reset_compile_cache`). Same logits as the eval-mode decoder up to rounding (float32) or bf16 error.
"""

from __future__ import annotations

import logging
from typing import Any

import torch

from aonet.models.decoder import ConditionalNorm, OccupancyDecoder

log = logging.getLogger(__name__)


def can_fold(decoder: object) -> bool:
    """Whether `decoder` is an eval-mode batch-norm `OccupancyDecoder` (what `FoldedDecoder` accepts)."""
    return isinstance(decoder, OccupancyDecoder) and not decoder.training and decoder.norm.bn is not None


def _relu_bits_(x: torch.Tensor) -> torch.Tensor:
    """In-place ReLU of a bfloat16/float16 tensor through its int16 bits: a negative value (sign bit set) is a
    negative int16 and clamps to 0 (= +0.0); a non-negative one is unchanged. Bit-identical to `relu_` for every
    non-NaN value (-0.0 gives +0.0), and faster on CPUs, where PyTorch's half-precision element-wise kernels
    convert through float32."""
    x.view(torch.int16).clamp_min_(0)
    return x


def _folded_logits(
    points: torch.Tensor,
    w_p: torch.Tensor,
    blocks: tuple,
    s: torch.Tensor,
    t: torch.Tensor,
    w_out: torch.Tensor,
    b_out: torch.Tensor,
) -> torch.Tensor:
    """FoldedDecoder's computation in plain operations, for torch.compile to fuse (`FoldedDecoder(compile=True)`)."""
    net = points.float() @ w_p
    for s0, t0, w0, b0, w1 in blocks:
        h = torch.relu(torch.addcmul(t0, net, s0)).to(w0.dtype)
        h = torch.relu(torch.addmm(b0, h, w0))
        net = net + (h @ w1).float()
    return torch.addmm(b_out, torch.relu(torch.addcmul(t, net, s)), w_out).squeeze(-1)


_COMPILED: dict[str, Any] = {}
"""Process-wide torch.compile of `_folded_logits` ("fn"), or the reason it failed ("failed")."""


def reset_compile_cache() -> None:
    """Forget the process-wide torch.compile of the folded decoder, and any earlier failure to compile it: the
    next `FoldedDecoder(compile=True)` call compiles again (e.g. after installing a C++ compiler)."""
    _COMPILED.clear()


def _compiled_logits(*args: Any) -> torch.Tensor | None:
    """`_folded_logits` through torch.compile (built on first use, dynamic shapes: one compilation for every
    chunk size); None once compiling has failed (no C++ compiler, unsupported backend), after one warning."""
    if "failed" in _COMPILED:
        return None
    try:
        if "fn" not in _COMPILED:
            log.info("compiling the folded decoder with torch.compile (first call only; takes seconds)")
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

    With `dtype=torch.bfloat16` the two hidden x hidden matmuls of each block run in bf16 (AMX on recent x86
    CPUs, tensor cores on GPUs) while the point coordinates, the residual stream, the scale/shifts and the output
    layer stay float32: rounding the coordinates or the stream to bf16 (8-bit mantissa; 0.002 in coordinates is
    a quarter of a 128^3 cell) doubled the logit error for little gain in time.
    With `compile`, calls go through torch.compile of the same computation in plain operations (the compiler
    fuses the element-wise passes between the matmuls; the first call compiles, which needs a C++ compiler, and
    a failure falls back to eager with one warning per process; see `reset_compile_cache`).

    Args:
        decoder: an eval-mode `OccupancyDecoder` with batch-norm CBN (`can_fold`).
        c: one code (c_dim,) or (1, c_dim).
        dtype: float32, or bfloat16 for the block matmuls.
        compile: decode through torch.compile.

    Raises:
        ValueError: the decoder is in training mode or uses AdaIN.

    Call it with points (N, 3) in the object frame -> logits (N,) float32, on the decoder's device.
    """

    @torch.no_grad()
    def __init__(
        self,
        decoder: OccupancyDecoder,
        c: torch.Tensor,
        dtype: torch.dtype = torch.float32,
        compile: bool = False,
    ):
        if decoder.training:
            raise ValueError("FoldedDecoder needs the decoder in eval mode (BatchNorm running statistics)")
        if decoder.norm.bn is None:
            raise ValueError("FoldedDecoder needs CBN: AdaIN's statistics depend on the queried points")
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
        return self.head(self.run_blocks(net, self.blocks))

    def run_blocks(self, net: torch.Tensor, blocks: tuple) -> torch.Tensor:
        """The folded `blocks` (a slice of `self.blocks`) on the bias-free residual stream net (N, hidden)."""
        if self.dtype == torch.float32:
            for s0, t0, w0, b0, w1 in blocks:
                h = torch.addcmul(t0, net, s0).relu_()
                h = torch.addmm(b0, h, w0).relu_()
                net = torch.addmm(net, h, w1)  # residual add fused into the matmul
        else:
            for s0, t0, w0, b0, w1 in blocks:
                h = _relu_bits_(torch.addcmul(t0, net, s0).to(self.dtype))
                h = _relu_bits_(torch.addmm(b0, h, w0))
                net += h @ w1
        return net

    def head(self, net: torch.Tensor) -> torch.Tensor:
        """The folded output norm + ReLU + fc_out: bias-free stream (N, hidden) -> logits (N,) float32."""
        h = torch.addcmul(self.t, net, self.s).relu_()
        return torch.addmm(self.b_out, h, self.w_out).squeeze(-1)


def can_fold_xattn(decoder: object) -> bool:
    """Whether `decoder` is an eval-mode batch-norm `XAttnDecoder` (what `FoldedXAttnDecoder` accepts)."""
    from aonet.models.xattn import XAttnDecoder

    return isinstance(decoder, XAttnDecoder) and not decoder.training and decoder.norm.bn is not None


class FoldedXAttnDecoder:
    """The eval-mode xattn decoder (`aonet.models.xattn`) specialised to one code: inference only.

    What depends on the image only is computed once: the CBN blocks are folded as in `FoldedDecoder` (per-image
    scale/shift from c), the keys and values of the image tokens, and the gated injection weights
    gate_i * W_i. What depends on the point stays per point: the query (LayerNorm of the stream after block 0),
    the attention (fused `scaled_dot_product_attention`, float32) and the injections. With bf16, the block
    matmuls and the injection matmuls run in bf16 (the stream stays float32, as `FoldedDecoder`). `compile` is
    not applied (the attention runs eagerly; one info line).

    Args:
        decoder: an eval-mode batch-norm `XAttnDecoder` (`can_fold_xattn`).
        code: one code (c_dim + N * token_dim,) or (1, ...) from `OccupancyNetwork.encode`.
        dtype: float32, or bfloat16 for the matmuls of the blocks and injections.
        compile: ignored (logged).

    Call it with points (N, 3) in the object frame -> logits (N,) float32.
    """

    @torch.no_grad()
    def __init__(
        self, decoder: Any, code: torch.Tensor, dtype: torch.dtype = torch.float32, compile: bool = False
    ):
        if compile:
            log.info("torch.compile is not applied to the xattn decoder (its attention runs eagerly)")
        c, tokens = decoder.split_code(code.reshape(1, -1).float())
        self.plain = FoldedDecoder(decoder, c, dtype=dtype)
        self.cross = decoder.cross
        self.keys, self.values = (
            t.contiguous() for t in decoder.cross.keys_values(tokens)
        )  # (1, heads, N, d)
        # the true stream after block 0 is the folded (bias-free) one plus the biases added to it so far
        self.query_offset = (decoder.fc_p.bias + decoder.blocks[0].fc_1.bias).detach().float()
        self.dtype = dtype
        self.inject = tuple(
            (
                (gate * layer.weight).t().detach().to(dtype).contiguous(),  # (token_dim, hidden)
                (gate * layer.bias).detach().float(),
            )
            for layer, gate in zip(decoder.inject, decoder.gate, strict=True)
        )

    @torch.no_grad()
    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        """points (N, 3) -> logits (N,) float32."""
        f = self.plain
        net = f.run_blocks(points.float() @ f.w_p, f.blocks[:1])  # (N, hidden), bias-free stream
        a = self.cross.attend((net + self.query_offset)[None], self.keys, self.values)[0].to(self.dtype)
        for i, (w, b) in enumerate(self.inject):
            net += a @ w
            net += b
            net = f.run_blocks(net, f.blocks[i + 1 : i + 2])  # the last injection is before the output norm
        return f.head(net)
