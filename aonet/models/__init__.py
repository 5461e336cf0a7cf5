"""Networks: SAGAN self-attention, ResNet-18 encoder, CBN/AdaIN occupancy decoder, OccupancyNetwork.

Speed paths of the decoder live in `fused` (training) and `folded` (inference); decoders are built by name from
`DECODERS`.
"""

from aonet.models.attention import SelfAttention2d
from aonet.models.decoder import ConditionalNorm, ConditionalResnetBlock, OccupancyDecoder
from aonet.models.encoder import ResNetEncoder
from aonet.models.onet import DECODERS, OccupancyNetwork, build_model

__all__ = [
    "DECODERS",
    "ConditionalNorm",
    "ConditionalResnetBlock",
    "OccupancyDecoder",
    "OccupancyNetwork",
    "ResNetEncoder",
    "SelfAttention2d",
    "build_model",
]
