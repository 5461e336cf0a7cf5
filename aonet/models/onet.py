"""OccupancyNetwork: image encoder + occupancy decoder, with ONet's encode-once / query-many split.

Frames: points are in the normalised object frame of ONet's data (bounding-box centre at the origin, longest
side 1; queries live in the padded box [-0.55, 0.55]^3). Logits are log-odds of occupancy; ONet's surface is
at probability tau = 0.2. `build_model` builds one from a config; the decoder is picked by name from `DECODERS`.
"""

from __future__ import annotations

from collections.abc import Callable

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
        decoder: maps points (B, T, 3) and codes (B, c_dim) to logits (B, T) (`OccupancyDecoder`, or any
            decoder registered in `DECODERS`).
        config: the ModelConfig this network was built from (saved with the weights).
    """

    def __init__(self, encoder: ResNetEncoder, decoder: nn.Module, config: ModelConfig | None = None):
        super().__init__()
        self.encoder, self.decoder = encoder, decoder
        self.config = config

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W) float in [0, 1] -> code c (B, c_dim); for a decoder that attends over the
        encoder's feature maps (one with `code_from_features`, e.g. xattn), its code built from c and those maps
        (B, c_dim + ...)."""
        _check_images(images)
        pack = getattr(self.decoder, "code_from_features", None)
        if pack is None:
            return self.encoder(images)
        c, maps = self.encoder.code_and_maps(images)
        return pack(c, maps)

    def decode(self, points: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """points (B, T, 3) in the object frame, code c (B, c_dim) -> occupancy logits (B, T)."""
        _check_points(points, c)
        return self.decoder(points, c)

    def forward(self, points: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        """points (B, T, 3), images (B, 3, H, W) -> logits (B, T)."""
        return self.decode(points, self.encode(images))

    def parameter_counts(self) -> list[tuple[str, int]]:
        """(part, parameter count) for the encoder backbone, each attention block, the encoder fc and the
        decoder's layers (each child module; each item of a ModuleList), in forward order (what `aonet info`
        prints)."""

        def count(module: nn.Module) -> int:
            return sum(p.numel() for p in module.parameters())

        enc = self.encoder
        rows = [("encoder.features (ResNet)", count(enc.features))]
        rows += [(f"encoder.attention[{name}]", count(block)) for name, block in enc.attention.items()]
        rows.append(("encoder.fc", count(enc.fc)))
        own = sum(p.numel() for p in self.decoder.parameters(recurse=False))
        if own:  # parameters held by the decoder module itself, outside its children
            rows.append(("decoder (own parameters)", own))
        for name, child in self.decoder.named_children():
            if isinstance(child, nn.ModuleList):
                rows += [(f"decoder.{name}[{i}]", count(item)) for i, item in enumerate(child)]
            else:
                rows.append((f"decoder.{name}", count(child)))
        return rows


DecoderBuilder = Callable[[ModelConfig], nn.Module]
"""Builds a decoder from a ModelConfig (reading the fields it needs, at least c_dim): a module whose forward maps
points (B, T, 3) in the object frame and codes (B, c_dim) to occupancy logits (B, T)."""


def _onet_decoder(cfg: ModelConfig) -> OccupancyDecoder:
    """ONet's conditional ResNet decoder (`DecoderCBatchNorm`), with CBN or AdaIN as `cfg.decoder_norm`."""
    return OccupancyDecoder(
        c_dim=cfg.c_dim, hidden_size=cfg.hidden_size, n_blocks=cfg.n_blocks, norm=cfg.decoder_norm
    )


def _xattn_decoder(cfg: ModelConfig) -> nn.Module:
    """ONet's decoder with cross-attention to the encoder's `xattn_layers` maps (`aonet.models.xattn`)."""
    from aonet.models.xattn import build_xattn_decoder

    if cfg.xattn_dim % cfg.xattn_heads:
        raise AonetError(
            f"model.xattn_heads = {cfg.xattn_heads}: must divide model.xattn_dim = {cfg.xattn_dim}"
        )
    return build_xattn_decoder(
        c_dim=cfg.c_dim,
        hidden_size=cfg.hidden_size,
        n_blocks=cfg.n_blocks,
        norm=cfg.decoder_norm,
        encoder_width=cfg.encoder_width,
        layers=cfg.xattn_layers,
        token_dim=cfg.xattn_dim,
        heads=cfg.xattn_heads,
    )


DECODERS: dict[str, DecoderBuilder] = {"onet": _onet_decoder, "xattn": _xattn_decoder}
"""Decoder builders by name (`ModelConfig.decoder`). A new decoder is one entry: `DECODERS["mine"] = build_mine`
(registered before the config is built or a run using it is loaded)."""


def _model_config(preset_or_config: str | ModelConfig | object) -> ModelConfig:
    """The ModelConfig of a preset name, a ModelConfig or a full Config."""
    from aonet.config import Config, get_config

    if isinstance(preset_or_config, str):
        return get_config(preset_or_config).model
    if isinstance(preset_or_config, Config):
        return preset_or_config.model
    if isinstance(preset_or_config, ModelConfig):
        return preset_or_config
    raise AonetError(
        f"build_model: expected a preset name or a config, got {type(preset_or_config).__name__}"
    )


def build_model(preset_or_config: str | ModelConfig | object = "onet") -> OccupancyNetwork:
    """Build an OccupancyNetwork from a preset name ("onet", "attn12", "tiny+attn34", ...), a ModelConfig, or
    a full Config. Weights are randomly initialised (encoder first, then decoder), except the backbone when
    `pretrained` is set. The decoder comes from `DECODERS[cfg.decoder]`.

    Raises:
        AonetError: a field out of range, or a decoder name that is not registered.
    """
    from aonet.config import validate_config

    cfg = _model_config(preset_or_config)
    validate_config(cfg)
    if cfg.decoder not in DECODERS:
        raise AonetError(
            f"model.decoder = {cfg.decoder!r}: no such decoder; registered: {', '.join(DECODERS)}"
        )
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
    decoder = DECODERS[cfg.decoder](cfg)
    return OccupancyNetwork(encoder, decoder, config=cfg)
