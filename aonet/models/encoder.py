"""ResNet-18 image encoder (ONet's `Resnet18`) with self-attention after any subset of layers 1-4.

Input: (B, 3, H, W) RGB float in [0, 1]; ImageNet normalisation happens inside. Output: code c (B, c_dim).
The backbone is torchvision's ResNet (fc removed), stored as `features` so ONet and torchvision state dicts
load under their own key names. With `width=64, blocks=(2, 2, 2, 2)` it is exactly ResNet-18.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from torch import nn
from torchvision.models.resnet import BasicBlock, ResNet, resnet18

from aonet.errors import AonetError
from aonet.models.attention import SelfAttention2d

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _backbone(width: int, blocks: Sequence[int]) -> ResNet:
    """torchvision ResNet with BasicBlocks; (64, (2,2,2,2)) is torchvision's resnet18 itself."""
    if width == 64 and tuple(blocks) == (2, 2, 2, 2):
        net = resnet18(weights=None)
    else:
        net = ResNet(BasicBlock, list(blocks))
        net.inplanes = width
        net.conv1 = nn.Conv2d(3, width, kernel_size=7, stride=2, padding=3, bias=False)
        net.bn1 = nn.BatchNorm2d(width)
        for i in range(4):
            stride = 1 if i == 0 else 2
            setattr(net, f"layer{i + 1}", net._make_layer(BasicBlock, width * 2**i, blocks[i], stride=stride))
        for m in net.modules():  # torchvision's initialisation, re-applied to the rebuilt layers
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
    net.fc = nn.Identity()
    return net


class ResNetEncoder(nn.Module):
    """ResNet image encoder with optional SAGAN self-attention after chosen ResNet layers.

    Args:
        c_dim: size of the output code.
        attention_layers: subset of {1, 2, 3, 4}; a self-attention block follows each listed layer.
        attention_form, attention_reduction: see `SelfAttention2d`.
        width: channels of layer1 (64 for ResNet-18); layer i has width * 2**(i-1).
        blocks: BasicBlocks per layer ((2, 2, 2, 2) for ResNet-18).
    """

    def __init__(
        self,
        *,
        c_dim: int = 256,
        attention_layers: Sequence[int] = (),
        attention_form: Literal["sagan", "paper"] = "sagan",
        attention_reduction: int = 8,
        width: int = 64,
        blocks: Sequence[int] = (2, 2, 2, 2),
    ):
        super().__init__()
        layers = sorted(set(int(i) for i in attention_layers))
        if any(i not in (1, 2, 3, 4) for i in layers):
            raise AonetError(f"attention_layers must be a subset of 1..4, got {tuple(attention_layers)}")
        self.features = _backbone(width, blocks)
        self.fc = nn.Linear(width * 8, c_dim)
        self.attention = nn.ModuleDict(
            {
                str(i): SelfAttention2d(width * 2 ** (i - 1), reduction=attention_reduction, form=attention_form)
                for i in layers
            }
        )
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @property
    def attention_layers(self) -> tuple[int, ...]:
        return tuple(int(k) for k in self.attention)

    def feature_maps(self, images: torch.Tensor) -> dict[int, torch.Tensor]:
        """Feature maps after each ResNet layer (after its attention block, if any): {i: (B, C_i, H_i, W_i)}."""
        f = self.features
        x = (images - self.mean) / self.std
        x = f.maxpool(f.relu(f.bn1(f.conv1(x))))
        maps = {}
        for i in range(1, 5):
            x = getattr(f, f"layer{i}")(x)
            if str(i) in self.attention:
                x = self.attention[str(i)](x)
            maps[i] = x
        return maps

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W) float in [0, 1] -> code (B, c_dim)."""
        x = self.feature_maps(images)[4]
        return self.fc(torch.flatten(self.features.avgpool(x), 1))

    def load_backbone(self, source: str) -> None:
        """Initialise the ResNet from torchvision weights: "imagenet" (torchvision cache or download) or a
        local state-dict file (loaded with `weights_only=True`)."""
        if source == "imagenet":
            from torchvision.models import ResNet18_Weights

            state = ResNet18_Weights.IMAGENET1K_V1.get_state_dict(progress=True)
        else:
            try:
                state = torch.load(source, map_location="cpu", weights_only=True)
            except FileNotFoundError:
                raise
            except Exception as exc:
                raise AonetError(f"{source}: not a loadable ResNet-18 state dict ({exc})") from None
            if isinstance(state, dict) and "state_dict" in state:
                state = state["state_dict"]
        state = {k: v for k, v in state.items() if not k.startswith("fc.")}
        missing, unexpected = self.features.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise AonetError(f"{source}: does not match the backbone (missing {missing}, unexpected {unexpected})")
