"""SAGAN-style self-attention over a 2D feature map (Zhang et al. 2019; Salvi et al. 2020, Eq. 2-4).

For z of shape (B, C, H, W) and N = H*W positions: q = W_q z, k = W_k z (C/k channels), v = W_v z,
a_i = sum_j softmax_j(q_i . k_j) v_j, y = gamma * a + z with gamma a learnt scalar initialised to 0, so an
untrained block is exactly the identity. The softmax is *unscaled* (no 1/sqrt(d)), as in the paper and the
authors' code. The product is computed by `scaled_dot_product_attention(..., scale=1.0)`, which on CPU and CUDA
uses fused kernels that never hold the (N, N) matrix for the whole batch at once.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from aonet.errors import AonetError


class SelfAttention2d(nn.Module):
    """Self-attention block with a residual connection scaled by a learnt gamma.

    Args:
        channels: C, channels of the input feature map.
        reduction: k; query and key use C // k channels (8 in SAGAN and the paper).
        form: "sagan" (value C -> C, the authors' code and SAGAN's `Self_Attn`) or "paper" (value C -> C/k
            followed by an output projection W_v: C/k -> C, the paper's Eq. 3).
    """

    def __init__(self, channels: int, *, reduction: int = 8, form: Literal["sagan", "paper"] = "sagan"):
        super().__init__()
        if form not in ("sagan", "paper"):
            raise AonetError(f"attention form must be 'sagan' or 'paper', got {form!r}")
        inner = max(channels // reduction, 1)
        self.channels, self.form = channels, form
        self.query = nn.Conv2d(channels, inner, 1)
        self.key = nn.Conv2d(channels, inner, 1)
        self.value = nn.Conv2d(channels, channels if form == "sagan" else inner, 1)
        self.out = nn.Conv2d(inner, channels, 1) if form == "paper" else None
        self.gamma = nn.Parameter(torch.zeros(1))

    def attend(self, z: torch.Tensor) -> torch.Tensor:
        """The attention output a (B, C, H, W), before the gamma-scaled residual."""
        b, _, h, w = z.shape
        # SDPA's fused (flash) kernel needs contiguous (B, N, C) inputs of equal head size; otherwise it falls
        # back to a path that materialises (B, N, N) and is several times slower. Zero-padding q and k to the
        # value width leaves every dot product unchanged.
        q = self.query(z).flatten(2).transpose(1, 2)  # (B, N, C/k)
        k = self.key(z).flatten(2).transpose(1, 2)  # (B, N, C/k)
        v = self.value(z).flatten(2).transpose(1, 2).contiguous()  # (B, N, Cv)
        pad = (0, v.shape[-1] - q.shape[-1])
        q, k = F.pad(q, pad).contiguous(), F.pad(k, pad).contiguous()
        a = F.scaled_dot_product_attention(q[:, None], k[:, None], v[:, None], scale=1.0)[:, 0]  # (B, N, Cv)
        # back to (B, Cv, H, W) in z's memory format, so gamma = 0 reproduces z bit for bit downstream
        fmt = (
            torch.channels_last
            if z.is_contiguous(memory_format=torch.channels_last) and not z.is_contiguous()
            else torch.contiguous_format
        )
        a = a.transpose(1, 2).reshape(b, -1, h, w).contiguous(memory_format=fmt)
        return self.out(a) if self.out is not None else a

    def attention_map(self, z: torch.Tensor) -> torch.Tensor:
        """Softmax attention weights (B, N, N): row i is where position i attends. Materialises N x N."""
        q = self.query(z).flatten(2).transpose(1, 2)
        k = self.key(z).flatten(2)
        return torch.softmax(q @ k, dim=-1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """y = gamma * attend(z) + z, same shape as z (B, C, H, W)."""
        return self.gamma * self.attend(z) + z

    def extra_repr(self) -> str:
        return f"channels={self.channels}, form={self.form!r}"
