"""`xattn`: ONet's CBN decoder with cross-attention from each query point to image feature tokens.

The paper leaves attention in the decoder for future work (a "323 GB" tensor). Here each query point attends over
N image tokens instead of the other T points, through `scaled_dot_product_attention`, whose fused CPU / CUDA
kernels keep only (B, heads, T) softmax statistics for backward, never the (B, heads, T, N) weights. Choices:

- **Tokens**: the encoder's layer-3 and layer-4 maps by default (14x14 + 7x7 = 245 tokens at 224 px: mid-level
  parts and the semantic layer; layers 1-2 would add 3,920 low-level tokens for 17x the attention cost). Each map
  is projected to `token_dim`, given a fixed 2-D sinusoidal encoding of its pixel-centre position in [-1, 1]^2
  (resolution-free, so it works at 64 px as at 224 px, and no learnt table tied to one image size) plus a learnt
  per-layer embedding (which scale a token comes from), then layer-normalised. No camera is used: where a point
  falls in the image is for the attention to learn, as ONet's global code c does.
- **Queries**: from the residual stream after the first conditional block, once (not per block). That feature
  already carries c through CBN, i.e. the view and coarse shape a camera would otherwise supply, which a query
  from `fc_p(p)` (linear in p) cannot know; one attention instead of one per block keeps its cost one T x N pass.
- **Conditioning**: the attended feature a (B, T, token_dim) is added to the residual stream before every later
  block and before the output norm, `net += gate_i * W_i a + gate_i * b_i`, as a per-point input rather than
  inside CBN (per-point CBN affines would not fold into per-channel scales at extraction). The gates (n_blocks,)
  start at 0, so at initialisation the logits equal the plain decoder's exactly; they multiply the weights
  (`F.linear(a, gate_i * W_i, gate_i * b_i)`), so no per-block (B, T, hidden) product is kept for backward.

The shared part (fc_p, blocks, norm, fc_out) has `OccupancyDecoder`'s names and shapes: a plain run's decoder
weights load into it (`strict=False`). The code of an xattn network is one tensor, c followed by the flattened
tokens, (B, c_dim + N * token_dim) (`XAttnDecoder.code_from_features`), so every consumer of codes (ModelField,
generation, the trainer's validation) handles it unchanged; `split_code` undoes it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from aonet.errors import AonetError
from aonet.models.decoder import ConditionalNorm, ConditionalResnetBlock


def positional_encoding_2d(height: int, width: int, dim: int, *, device=None) -> torch.Tensor:
    """Fixed sinusoidal encoding of an H x W grid of pixel centres -> (H * W, dim), rows in row-major order.

    Pixel centres have coordinates (u, v) in (-1, 1) (u along the width). With K = dim // 4 frequencies
    w_k = (pi / 2) * max(H, W) ** (k / (K - 1)) (from a quarter cycle over the image up to the grid's Nyquist
    rate), the features are [sin(w u), cos(w u), sin(w v), cos(w v)] (K each), zero-padded to `dim`.
    """
    k = dim // 4
    out = torch.zeros(height * width, dim, device=device)
    if k == 0:
        return out
    v, u = torch.meshgrid(
        (torch.arange(height, device=device) + 0.5) / height * 2 - 1,
        (torch.arange(width, device=device) + 0.5) / width * 2 - 1,
        indexing="ij",
    )
    exponent = torch.arange(k, device=device) / max(k - 1, 1)
    freq = (math.pi / 2) * float(max(height, width)) ** exponent  # (K,)
    angle_u, angle_v = u.reshape(-1, 1) * freq, v.reshape(-1, 1) * freq  # (H*W, K)
    out[:, : 4 * k] = torch.cat([angle_u.sin(), angle_u.cos(), angle_v.sin(), angle_v.cos()], dim=1)
    return out


class ImageTokens(nn.Module):
    """Feature maps {layer: (B, C_l, H_l, W_l)} -> tokens (B, N, token_dim), N = sum of H_l * W_l.

    Per layer: a linear projection C_l -> token_dim, plus the fixed 2-D positional encoding and a learnt layer
    embedding (zero at init); the layers' tokens are concatenated in `layers` order and layer-normalised.

    Args:
        channels: {layer: C_l} of the attended maps (ResNet layer numbers 1..4).
        token_dim: width of a token.
    """

    def __init__(self, channels: Mapping[int, int], token_dim: int):
        super().__init__()
        self.layers = tuple(sorted(channels))
        self.token_dim = token_dim
        self.proj = nn.ModuleDict({str(i): nn.Linear(channels[i], token_dim) for i in self.layers})
        self.level = nn.Parameter(torch.zeros(len(self.layers), token_dim))
        self.norm = nn.LayerNorm(token_dim)

    def forward(self, maps: Mapping[int, torch.Tensor]) -> torch.Tensor:
        """maps {layer: (B, C_l, H_l, W_l)} (at least `layers`) -> (B, N, token_dim)."""
        tokens = []
        for j, i in enumerate(self.layers):
            x = maps[i]
            h, w = x.shape[-2:]
            t = self.proj[str(i)](x.flatten(2).transpose(1, 2))  # (B, H*W, token_dim)
            pe = positional_encoding_2d(h, w, self.token_dim, device=x.device).to(t.dtype)
            tokens.append(t + pe + self.level[j].to(t.dtype))
        return self.norm(torch.cat(tokens, dim=1))


class PointCrossAttention(nn.Module):
    """Multi-head attention of point features (queries) over image tokens (keys and values).

    a = concat_h softmax(Q_h K_h^T / sqrt(d)) V_h with Q = LayerNorm(x) W_q, K = tokens W_k, V = tokens W_v,
    d = token_dim / heads; computed by `scaled_dot_product_attention` (no (B, heads, T, N) tensor is kept for
    backward by its fused kernels).

    Args:
        query_dim: width of the point features x.
        token_dim: width of tokens and of the output a.
        heads: number of heads (must divide token_dim).
    """

    def __init__(self, query_dim: int, token_dim: int, heads: int):
        super().__init__()
        if heads < 1 or token_dim % heads:
            raise AonetError(f"xattn: heads = {heads} must divide the token width {token_dim}")
        self.heads, self.token_dim = heads, token_dim
        self.query_norm = nn.LayerNorm(query_dim)
        self.query = nn.Linear(query_dim, token_dim)
        self.key = nn.Linear(token_dim, token_dim)
        self.value = nn.Linear(token_dim, token_dim)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        return x.view(b, n, self.heads, -1).transpose(1, 2)  # (B, heads, n, d)

    def keys_values(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """tokens (B, N, token_dim) -> keys, values (B, heads, N, d) (once per image at extraction)."""
        return self._heads(self.key(tokens)), self._heads(self.value(tokens))

    def attend(self, x: torch.Tensor, keys: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """x (B, T, query_dim), keys / values from `keys_values` -> a (B, T, token_dim)."""
        q = self._heads(self.query(self.query_norm(x)))  # (B, heads, T, d)
        a = F.scaled_dot_product_attention(q, keys, values)  # (B, heads, T, d), scale 1/sqrt(d)
        return a.transpose(1, 2).reshape(x.shape[0], x.shape[1], self.token_dim)

    def forward(self, x: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """x (B, T, query_dim), tokens (B, N, token_dim) -> a (B, T, token_dim)."""
        return self.attend(x, *self.keys_values(tokens))


class XAttnDecoder(nn.Module):
    """ONet's CBN decoder with one cross-attention to image tokens (module docstring: the design).

    net = fc_p(p); net = block_0(net, c); a = attend(net, tokens);
    for i >= 1: net = block_i(net + gate_{i-1} (W_{i-1} a + b_{i-1}), c);
    logits = fc_out(relu(norm(net + gate_{n-1} (W_{n-1} a + b_{n-1}), c))).

    Args:
        dim, c_dim, hidden_size, n_blocks, norm, fused: as `OccupancyDecoder`.
        feature_channels: {ResNet layer: channels} of the encoder maps to attend over (`image_layers`).
        token_dim: width of image tokens and of the attended feature.
        heads: attention heads (divide token_dim).

    forward: points (B, T, dim), code (B, c_dim + N * token_dim) from `code_from_features` -> logits (B, T).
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
        feature_channels: Mapping[int, int] | None = None,
        token_dim: int = 128,
        heads: int = 4,
    ):
        super().__init__()
        feature_channels = dict(feature_channels or {3: 256, 4: 512})
        if not feature_channels or any(i not in (1, 2, 3, 4) for i in feature_channels):
            raise AonetError(
                f"xattn: attended layers must be a subset of 1..4, got {tuple(feature_channels)}"
            )
        self.c_dim = c_dim
        # the plain decoder's modules first, in its order (a seed gives them OccupancyDecoder's weights)
        self.fc_p = nn.Linear(dim, hidden_size)
        self.blocks = nn.ModuleList(
            ConditionalResnetBlock(c_dim, hidden_size, norm=norm, fused=fused) for _ in range(n_blocks)
        )
        self.norm = ConditionalNorm(c_dim, hidden_size, norm=norm, fused=fused)
        self.fc_out = nn.Linear(hidden_size, 1)
        self.tokens = ImageTokens(feature_channels, token_dim)
        self.cross = PointCrossAttention(hidden_size, token_dim, heads)
        self.inject = nn.ModuleList(nn.Linear(token_dim, hidden_size) for _ in range(n_blocks))
        self.gate = nn.Parameter(torch.zeros(n_blocks))

    @property
    def image_layers(self) -> tuple[int, ...]:
        """ResNet layers whose maps the decoder attends over (`OccupancyNetwork.encode` passes them)."""
        return self.tokens.layers

    def code_from_features(self, c: torch.Tensor, maps: Mapping[int, torch.Tensor]) -> torch.Tensor:
        """Global code c (B, c_dim) and encoder maps {layer: (B, C, H, W)} -> code (B, c_dim + N * token_dim)."""
        tokens = self.tokens(maps)  # (B, N, token_dim)
        return torch.cat([c, tokens.flatten(1).to(c.dtype)], dim=1)

    def split_code(self, code: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """code (B, c_dim + N * token_dim) -> c (B, c_dim), tokens (B, N, token_dim).

        Raises:
            AonetError: the code has no whole number of tokens after c (e.g. a plain model's code)."""
        extra = code.shape[1] - self.c_dim
        d = self.tokens.token_dim
        if extra < d or extra % d:
            raise AonetError(
                f"code: the xattn decoder expects (B, c_dim + N * {d}) = (B, {self.c_dim} + N * {d}) with "
                f"N >= 1 image tokens (from OccupancyNetwork.encode), got {tuple(code.shape)}"
            )
        return code[:, : self.c_dim], code[:, self.c_dim :].reshape(code.shape[0], -1, d)

    def injection(self, i: int, a: torch.Tensor) -> torch.Tensor:
        """The gated per-point input gate_i * (W_i a + b_i) (B, T, hidden) for injection point i (0: before
        block 1, ..., n_blocks - 1: before the output norm)."""
        layer, gate = self.inject[i], self.gate[i]
        return F.linear(a, gate * layer.weight, gate * layer.bias)

    def forward(self, points: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        """points (B, T, dim) in the object frame, code (B, c_dim + N * token_dim) -> logits (B, T)."""
        c, tokens = self.split_code(code)
        net = self.blocks[0](self.fc_p(points), c)  # (B, T, hidden)
        a = self.cross(net, tokens)  # (B, T, token_dim)
        for i, block in enumerate(self.blocks[1:]):
            net = block(net + self.injection(i, a), c)
        net = net + self.injection(len(self.blocks) - 1, a)
        return self.fc_out(self.norm(net, c, relu=True)).squeeze(-1)


def build_xattn_decoder(
    *,
    c_dim: int,
    hidden_size: int,
    n_blocks: int,
    norm: Literal["cbn", "adain"],
    encoder_width: int,
    layers: Sequence[int],
    token_dim: int,
    heads: int,
) -> XAttnDecoder:
    """An XAttnDecoder over ResNet layers `layers` of an encoder whose layer i has encoder_width * 2**(i-1)
    channels."""
    return XAttnDecoder(
        c_dim=c_dim,
        hidden_size=hidden_size,
        n_blocks=n_blocks,
        norm=norm,
        feature_channels={int(i): encoder_width * 2 ** (int(i) - 1) for i in layers},
        token_dim=token_dim,
        heads=heads,
    )
