"""ResNet-18 image encoder (ONet's `Resnet18`) with self-attention after any subset of layers 1-4.

Input: (B, 3, H, W) RGB float in [0, 1]; ImageNet normalisation happens inside. Output: code c (B, c_dim).
The backbone (fc removed) is stored as `features` with torchvision's ResNet module names and parameter shapes, so
ONet and torchvision state dicts load under their own key names; with `width=64, blocks=(2, 2, 2, 2)` it is exactly
torchvision's resnet18, built and initialised in the same order (same weights for the same seed). It is defined
here rather than imported: importing torchvision slows every cold start (it pulls in torch._dynamo).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from torch import nn

from aonet.errors import AonetError
from aonet.models.attention import SelfAttention2d

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class BasicBlock(nn.Module):
    """torchvision's ResNet BasicBlock: relu(bn2(conv2(relu(bn1(conv1(x))))) + shortcut(x)), 3x3 convolutions."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, kernel_size=3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, kernel_size=3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, inplanes, H, W) -> (B, planes, H / stride, W / stride)."""
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """torchvision's ResNet with BasicBlocks (stem conv 7x7/2 + max-pool, four layers, average pool), its fc
    replaced by the identity. Layer i has `width * 2**(i-1)` channels; features are (B, 8 * width).

    Construction and initialisation follow torchvision's order (its throw-away 1000-way fc included), so a seeded
    build gives torchvision's weights; under `torch.device("meta")` nothing is initialised at all.
    """

    def __init__(self, blocks: Sequence[int] = (2, 2, 2, 2), width: int = 64):
        super().__init__()
        self.inplanes = width
        self.conv1 = nn.Conv2d(3, width, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(width, blocks[0])
        self.layer2 = self._make_layer(width * 2, blocks[1], stride=2)
        self.layer3 = self._make_layer(width * 4, blocks[2], stride=2)
        self.layer4 = self._make_layer(width * 8, blocks[3], stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc: nn.Module = nn.Linear(width * 8, 1000)  # as torchvision (same random stream), then dropped
        self.init_weights()
        self.fc = nn.Identity()

    def init_weights(self) -> None:
        """torchvision's initialisation: Kaiming-normal convolutions (fan out), BatchNorm weight 1 and bias 0.
        Skipped on the meta device (nothing to initialise; its normal_ would import torch._dynamo)."""
        if self.conv1.weight.is_meta:
            return
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)

    def _make_layer(self, planes: int, n_blocks: int, stride: int = 1) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes:
            downsample = nn.Sequential(
                nn.Conv2d(self.inplanes, planes, kernel_size=1, stride=stride, bias=False),
                nn.BatchNorm2d(planes),
            )
        layers = [BasicBlock(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes
        layers += [BasicBlock(planes, planes) for _ in range(1, n_blocks)]
        return nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) normalised images -> (B, 8 * width) features."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(torch.flatten(self.avgpool(x), 1))


def _backbone(width: int, blocks: Sequence[int]) -> ResNet:
    """ResNet with BasicBlocks; (64, (2,2,2,2)) is torchvision's resnet18 (fc removed). Other widths are rebuilt
    from a 64-wide one, as aonet always built them, so that a seed gives the same weights as before."""
    net = ResNet(tuple(blocks), 64)
    if width != 64:
        net.inplanes = width
        net.conv1 = nn.Conv2d(3, width, kernel_size=7, stride=2, padding=3, bias=False)
        net.bn1 = nn.BatchNorm2d(width)
        for i in range(4):
            setattr(net, f"layer{i + 1}", net._make_layer(width * 2**i, blocks[i], stride=1 if i == 0 else 2))
        net.init_weights()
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
                str(i): SelfAttention2d(
                    width * 2 ** (i - 1), reduction=attention_reduction, form=attention_form
                )
                for i in layers
            }
        )
        self.register_buffer("mean", torch.empty(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.empty(1, 3, 1, 1), persistent=False)
        self.reset_constants()

    def reset_constants(self) -> None:
        """(Re)write the non-persistent ImageNet mean/std buffers (not in state dicts: after a meta-device build
        and `load_state_dict(assign=True)` they must be recreated on a real device)."""
        device = self.mean.device if self.mean.device.type != "meta" else torch.device("cpu")
        self.mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)
        self.std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1)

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

    def code_and_maps(self, images: torch.Tensor) -> tuple[torch.Tensor, dict[int, torch.Tensor]]:
        """images (B, 3, H, W) in [0, 1] -> (code (B, c_dim), `feature_maps(images)`) from one pass (for a
        decoder that attends over the maps; the code is `forward`'s)."""
        maps = self.feature_maps(images)
        return self.fc(torch.flatten(self.features.avgpool(maps[4]), 1)), maps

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
            raise AonetError(
                f"{source}: does not match the backbone (missing {missing}, unexpected {unexpected})"
            )
