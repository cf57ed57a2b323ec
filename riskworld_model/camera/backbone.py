"""ResNet-18 / ResNet-50 image backbones, module for module torchvision's ``resnet18`` /
``resnet50`` without ``avgpool`` and ``fc``.

torchvision itself does not install beside this project's CPU torch, so the network is written
out here with torchvision's module and parameter names (``conv1``, ``bn1``, ``layer1`` ...
``layer4``, each block ``conv1``/``bn1``/``conv2``/``bn2`` (/``conv3``/``bn3``) and
``downsample.0``/``downsample.1``), its initialization, and the v1.5 bottleneck (stride on the
3x3 convolution). A torchvision ImageNet checkpoint (for example ``resnet50-0676ba61.pth`` or
``resnet18-f37072fd.pth``, downloaded by whoever runs training; nothing here downloads) loads with
`load_backbone_weights`. The forward pass returns the stride-8, -16 and -32 maps of ``layer2``,
``layer3`` and ``layer4``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

from torch import Tensor, nn

from riskprep.errors import CheckpointError
from riskworld_model.weights import load_weights_only

__all__ = ["BACKBONES", "BasicBlock", "Bottleneck", "ResNet", "load_backbone_weights"]


def _conv3x3(c_in: int, c_out: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)


def _conv1x1(c_in: int, c_out: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """torchvision's ResNet-18/34 block: two 3x3 convolutions and the identity (or 1x1
    ``downsample``) shortcut."""

    expansion = 1

    def __init__(
        self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None
    ) -> None:
        super().__init__()
        self.conv1 = _conv3x3(inplanes, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """torchvision's ResNet-50 block (v1.5: the stride sits on the 3x3 convolution): 1x1, 3x3,
    1x1 to ``4 * planes`` channels, and the shortcut."""

    expansion = 4

    def __init__(
        self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None
    ) -> None:
        super().__init__()
        self.conv1 = _conv1x1(inplanes, planes)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = _conv1x1(planes, planes * self.expansion)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """torchvision's ResNet trunk without ``avgpool`` and ``fc``: (N, 3, H, W) normalized images
    -> the ``layer2``, ``layer3``, ``layer4`` maps at strides 8, 16, 32 (``out_channels``
    channels; H and W multiples of 32 give exactly H/8 x W/8, H/16 x W/16, H/32 x W/32)."""

    def __init__(self, block: type[BasicBlock | Bottleneck], layers: tuple[int, ...]) -> None:
        super().__init__()
        self.inplanes = 64
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(block, 64, layers[0])
        self.layer2 = self._make_layer(block, 128, layers[1], stride=2)
        self.layer3 = self._make_layer(block, 256, layers[2], stride=2)
        self.layer4 = self._make_layer(block, 512, layers[3], stride=2)
        self.out_channels = tuple(c * block.expansion for c in (128, 256, 512))
        for m in self.modules():  # torchvision's initialization
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _make_layer(
        self, block: type[BasicBlock | Bottleneck], planes: int, blocks: int, stride: int = 1
    ) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            downsample = nn.Sequential(
                _conv1x1(self.inplanes, planes * block.expansion, stride),
                nn.BatchNorm2d(planes * block.expansion),
            )
        layers = [block(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes * block.expansion
        layers += [block(self.inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        c8 = self.layer2(self.layer1(x))
        c16 = self.layer3(c8)
        return c8, c16, self.layer4(c16)


def resnet18() -> ResNet:
    """torchvision's ``resnet18`` trunk (11,176,512 parameters: 11,689,512 less the fc)."""
    return ResNet(BasicBlock, (2, 2, 2, 2))


def resnet50() -> ResNet:
    """torchvision's ``resnet50`` trunk (23,508,032 parameters: 25,557,032 less the fc)."""
    return ResNet(Bottleneck, (3, 4, 6, 3))


BACKBONES = {"resnet18": resnet18, "resnet50": resnet50}
"""Backbone name -> constructor of a randomly initialized `ResNet`."""


def load_backbone_weights(module: ResNet, path: str | os.PathLike) -> None:
    """Load a torchvision ResNet state dict (``torch.save`` of ``model.state_dict()``) into
    ``module``, in place: ``fc.*`` entries are dropped, everything else must match exactly
    (BatchNorm ``num_batches_tracked``, absent from old torchvision files, may be missing).

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: naming the file, when torch cannot load it weights-only, it is not a
            state dict, or a key is missing or unexpected or a tensor has another shape (the first
            such key is named).
    """
    state = load_weights_only(path, "backbone checkpoint (weights-only torch file)")
    if not isinstance(state, Mapping) or not all(isinstance(k, str) for k in state):
        raise CheckpointError(f"{path}: not a state dict (a {type(state).__name__})")
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    expected = module.state_dict()
    for key, value in expected.items():
        if key.endswith("num_batches_tracked"):
            state.setdefault(key, value)
    missing = [k for k in expected if k not in state]
    if missing:
        raise CheckpointError(
            f"{path}: the backbone's '{missing[0]}' is missing ({len(missing)} keys missing; "
            "not a torchvision ResNet of this depth?)"
        )
    unexpected = [k for k in state if k not in expected]
    if unexpected:
        raise CheckpointError(
            f"{path}: unexpected key '{unexpected[0]}' ({len(unexpected)} unexpected; not a "
            "torchvision ResNet of this depth?)"
        )
    for key, value in state.items():
        if not isinstance(value, Tensor) or value.shape != expected[key].shape:
            got = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
            raise CheckpointError(
                f"{path}: '{key}' has shape {got}, the backbone's has {tuple(expected[key].shape)}"
            )
    try:
        module.load_state_dict(state, strict=True)
    except (RuntimeError, TypeError) as exc:  # not reached after the checks above
        raise CheckpointError(f"{path}: {exc}") from None
