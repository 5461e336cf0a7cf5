"""OccupancyNetwork: image encoder + occupancy decoder, with ONet's encode-once / query-many split.

Frames: points are in the normalised object frame of ONet's data (bounding-box centre at the origin, longest
side 1; queries live in the padded box [-0.55, 0.55]^3). Logits are log-odds of occupancy; ONet's surface is
at probability tau = 0.2.
"""

from __future__ import annotations

import torch
from torch import nn

from aonet.config import ModelConfig
from aonet.errors import AonetError
from aonet.models.decoder import OccupancyDecoder
from aonet.models.encoder import ResNetEncoder


def _check_images(images: object) -> None:
    if not isinstance(images, torch.Tensor) or images.ndim != 4 or images.shape[1] != 3:
        got = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images).__name__
        raise AonetError(f"images: expected a (B, 3, H, W) float tensor in [0, 1], got {got}")
    if not images.is_floating_point():
        raise AonetError(f"images: expected a floating-point tensor in [0, 1], got dtype {images.dtype}")


def _check_points(points: object, c: torch.Tensor) -> None:
    if not isinstance(points, torch.Tensor) or points.ndim != 3 or points.shape[-1] != 3:
        got = tuple(points.shape) if isinstance(points, torch.Tensor) else type(points).__name__
        raise AonetError(f"points: expected a (B, T, 3) float tensor, got {got}")
    if not points.is_floating_point():
        raise AonetError(f"points: expected a floating-point tensor, got dtype {points.dtype}")
    if c.ndim != 2 or c.shape[0] != points.shape[0]:
        raise AonetError(f"code: expected (B={points.shape[0]}, c_dim), got {tuple(c.shape)}")


class OccupancyNetwork(nn.Module):
    """ONet for single images, optionally with self-attention in the encoder.

    Args:
        encoder: maps images (B, 3, H, W) in [0, 1] to codes (B, c_dim).
        decoder: maps points (B, T, 3) and codes to logits (B, T).
        config: the ModelConfig this network was built from (saved with the weights).
    """

    def __init__(self, encoder: ResNetEncoder, decoder: OccupancyDecoder, config: ModelConfig | None = None):
        super().__init__()
        self.encoder, self.decoder = encoder, decoder
        self.config = config

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W) float in [0, 1] -> code c (B, c_dim)."""
        _check_images(images)
        return self.encoder(images)

    def decode(self, points: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """points (B, T, 3) in the object frame, code c (B, c_dim) -> occupancy logits (B, T)."""
        _check_points(points, c)
        return self.decoder(points, c)

    def forward(self, points: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        """points (B, T, 3), images (B, 3, H, W) -> logits (B, T)."""
        return self.decode(points, self.encode(images))

    def parameter_counts(self) -> list[tuple[str, int]]:
        """(part, parameter count) for the encoder backbone, each attention block, the encoder fc and the
        decoder's layers, in forward order (what `aonet info` prints)."""

        def count(module: nn.Module) -> int:
            return sum(p.numel() for p in module.parameters())

        enc, dec = self.encoder, self.decoder
        rows = [("encoder.features (ResNet)", count(enc.features))]
        rows += [(f"encoder.attention[{name}]", count(block)) for name, block in enc.attention.items()]
        rows += [("encoder.fc", count(enc.fc)), ("decoder.fc_p", count(dec.fc_p))]
        rows += [(f"decoder.blocks[{i}]", count(block)) for i, block in enumerate(dec.blocks)]
        return rows + [("decoder.norm", count(dec.norm)), ("decoder.fc_out", count(dec.fc_out))]


def build_model(preset_or_config: str | ModelConfig | object = "onet") -> OccupancyNetwork:
    """Build an OccupancyNetwork from a preset name ("onet", "attn12", "tiny+attn34", ...), a ModelConfig, or
    a full Config. Weights are randomly initialised, except the backbone when `pretrained` is set."""
    from aonet.config import Config, get_config, validate_config

    if isinstance(preset_or_config, str):
        cfg = get_config(preset_or_config).model
    elif isinstance(preset_or_config, Config):
        cfg = preset_or_config.model
    elif isinstance(preset_or_config, ModelConfig):
        cfg = preset_or_config
    else:
        raise AonetError(f"build_model: expected a preset name or a config, got {type(preset_or_config).__name__}")
    validate_config(cfg)
    encoder = ResNetEncoder(
        c_dim=cfg.c_dim,
        attention_layers=cfg.attention_layers,
        attention_form=cfg.attention_form,
        attention_reduction=cfg.attention_reduction,
        width=cfg.encoder_width,
        blocks=cfg.encoder_blocks,
    )
    if cfg.pretrained:
        encoder.load_backbone(cfg.pretrained)
    decoder = OccupancyDecoder(c_dim=cfg.c_dim, hidden_size=cfg.hidden_size, n_blocks=cfg.n_blocks, norm=cfg.decoder_norm)
    return OccupancyNetwork(encoder, decoder, config=cfg)
