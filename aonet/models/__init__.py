"""Networks: SAGAN self-attention, ResNet-18 encoder, CBN/AdaIN occupancy decoder, OccupancyNetwork."""

from aonet.models.attention import SelfAttention2d
from aonet.models.decoder import ConditionalNorm, ConditionalResnetBlock, OccupancyDecoder
from aonet.models.encoder import ResNetEncoder
from aonet.models.onet import OccupancyNetwork, build_model

__all__ = [
    "ConditionalNorm",
    "ConditionalResnetBlock",
    "OccupancyDecoder",
    "OccupancyNetwork",
    "ResNetEncoder",
    "SelfAttention2d",
    "build_model",
]
