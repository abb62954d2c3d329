"""Networks of the two SSM-VO systems, with the parameter names of their published checkpoints.

* :class:`ResNet` - a ResNet-18 with torchvision's parameter names (``conv1``, ``bn1``, ``layer1.0.conv1``,
  ..., ``layer2.0.downsample.0``/``.1``, ``fc``) and a configurable number of input channels.
* :class:`ResnetEncoder` - holds it as ``encoder`` (keys ``encoder.conv1.weight`` ...), normalises its input
  as ``(x - 0.45) / 0.225`` and returns the features at strides 2, 4, 8, 16, 32 (channels 64, 64, 128, 256,
  512). ``fc`` is present (checkpoint compatibility) but unused.
* :class:`DepthDecoder` - MonoDepth2's decoder (keys ``decoder.0`` ... ``decoder.13``: the ten conv blocks
  ``decoder.N.conv.conv.*`` from the deepest level up, then the disparity heads of scales 0-3
  ``decoder.10..13.conv.*``). Heads: ``disp_scale * sigmoid + disp_offset`` (MonoDepth2: 1, 0;
  SC-Depth: 10, 0.01).
* :class:`PoseDecoder` - keys ``net.0`` (1x1 squeeze 512 -> 256), ``net.1``, ``net.2`` (3x3, 256),
  ``net.3`` (1x1 to ``6 * frames``); spatial mean, times 0.01.
* :class:`DispResNet`, :class:`PoseResNet` - SC-Depth's wrappers (``encoder.encoder.*``,
  ``decoder.decoder.*`` / ``decoder.net.*``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import torch
from torch import nn

from motionhint.ssmvo.layers import Conv3x3, ConvBlock, normalise_image, upsample_nearest

__all__ = [
    "BasicBlock", "ResNet", "ResnetEncoder", "DepthDecoder", "PoseDecoder", "DispResNet", "PoseResNet",
    "ENCODER_CHANNELS", "DECODER_CHANNELS", "adapt_imagenet_state", "depth_decoder_index",
]

ENCODER_CHANNELS = (64, 64, 128, 256, 512)
DECODER_CHANNELS = (16, 32, 64, 128, 256)
NUM_SCALES = 4


class BasicBlock(nn.Module):
    """torchvision's two-conv residual block (``conv1``, ``bn1``, ``conv2``, ``bn2``, optional ``downsample``)."""

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample: nn.Module | None = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(nn.Conv2d(inplanes, planes, 1, stride, bias=False),
                                            nn.BatchNorm2d(planes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """ResNet-18 in torchvision's layout; ``in_channels = 3 * number of stacked images``."""

    def __init__(self, in_channels: int = 3, num_layers: int = 18, num_classes: int = 1000):
        super().__init__()
        if num_layers != 18:
            raise ValueError(f"only ResNet-18 is implemented, got num_layers={num_layers}")
        self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(64, 64), BasicBlock(64, 64))
        self.layer2 = nn.Sequential(BasicBlock(64, 128, 2), BasicBlock(128, 128))
        self.layer3 = nn.Sequential(BasicBlock(128, 256, 2), BasicBlock(256, 256))
        self.layer4 = nn.Sequential(BasicBlock(256, 512, 2), BasicBlock(512, 512))
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(512, num_classes)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def features(self, x: torch.Tensor) -> list[torch.Tensor]:
        """The five feature maps at strides 2, 4, 8, 16, 32."""
        f1 = self.relu(self.bn1(self.conv1(x)))
        f2 = self.layer1(self.maxpool(f1))
        f3 = self.layer2(f2)
        f4 = self.layer3(f3)
        f5 = self.layer4(f4)
        return [f1, f2, f3, f4, f5]

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # the classifier (unused by the systems)
        return self.fc(torch.flatten(self.avgpool(self.features(x)[-1]), 1))


def adapt_imagenet_state(state: Mapping[str, torch.Tensor], num_input_images: int) -> dict[str, torch.Tensor]:
    """A torchvision ImageNet ResNet state dict for ``num_input_images`` stacked frames.

    ``conv1.weight`` is repeated along the input channels and divided by the number of images (so the
    response to identical frames is unchanged), as MonoDepth2 initialises its pose encoder.
    """
    out = {k: v for k, v in state.items()}
    if num_input_images > 1 and "conv1.weight" in out:
        w = out["conv1.weight"]
        out["conv1.weight"] = torch.cat([w] * num_input_images, 1) / num_input_images
    return out


class ResnetEncoder(nn.Module):
    """A ResNet-18 feature extractor held as ``encoder``; normalises its ``[0, 1]`` input inside."""

    def __init__(self, num_layers: int = 18, num_input_images: int = 1):
        super().__init__()
        self.num_input_images = num_input_images
        self.num_ch_enc = ENCODER_CHANNELS
        self.encoder = ResNet(3 * num_input_images, num_layers)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        if x.shape[1] != 3 * self.num_input_images:
            raise ValueError(f"ResnetEncoder: expected {3 * self.num_input_images} input channels, "
                             f"got {x.shape[1]}")
        return self.encoder.features(normalise_image(x))


def depth_decoder_index(kind: str, level: int, j: int = 0) -> int:
    """Position in ``decoder`` of ``("upconv", level, j)`` (level 4 first) or ``("dispconv", scale)``."""
    if kind == "upconv":
        return 2 * (4 - level) + j
    if kind == "dispconv":
        return 10 + level
    raise ValueError(kind)


class DepthDecoder(nn.Module):
    """MonoDepth2's U-Net decoder: per level 4..0 a conv block, nearest x2 upsampling, the skip
    connection, a second conv block; disparity heads at scales 0-3 (``decoder.10`` is scale 0)."""

    def __init__(self, num_ch_enc: Iterable[int] = ENCODER_CHANNELS, num_output_channels: int = 1,
                 disp_scale: float = 1.0, disp_offset: float = 0.0):
        super().__init__()
        enc = list(num_ch_enc)
        dec = DECODER_CHANNELS
        self.disp_scale = float(disp_scale)
        self.disp_offset = float(disp_offset)
        blocks: list[nn.Module] = []
        for i in range(4, -1, -1):
            blocks.append(ConvBlock(enc[-1] if i == 4 else dec[i + 1], dec[i]))
            blocks.append(ConvBlock(dec[i] + (enc[i - 1] if i > 0 else 0), dec[i]))
        for s in range(NUM_SCALES):
            blocks.append(Conv3x3(dec[s], num_output_channels))
        self.decoder = nn.ModuleList(blocks)

    def forward(self, features: list[torch.Tensor], scales: Iterable[int] = (0, 1, 2, 3)) -> dict[int, torch.Tensor]:
        """Disparities ``{scale: (B, C, H / 2^scale, W / 2^scale)}`` for the requested scales only."""
        wanted = set(scales)
        if not wanted <= set(range(NUM_SCALES)):
            raise ValueError(f"DepthDecoder: scales must be within 0..3, got {sorted(wanted)}")
        out: dict[int, torch.Tensor] = {}
        x = features[-1]
        for i in range(4, -1, -1):
            x = self.decoder[depth_decoder_index("upconv", i, 0)](x)
            x = upsample_nearest(x)
            if i > 0:
                x = torch.cat([x, features[i - 1]], 1)
            x = self.decoder[depth_decoder_index("upconv", i, 1)](x)
            if i in wanted:
                head = self.decoder[depth_decoder_index("dispconv", i)](x)
                out[i] = self.disp_scale * torch.sigmoid(head) + self.disp_offset
            if i <= min(wanted):
                break
        return out


class PoseDecoder(nn.Module):
    """Pose head over the deepest features: ``(B, frames, 6)`` raw 6-vectors (already times 0.01)."""

    def __init__(self, num_ch_enc: Iterable[int] = ENCODER_CHANNELS, num_input_features: int = 1,
                 num_frames_to_predict_for: int = 2):
        super().__init__()
        self.num_input_features = num_input_features
        self.num_frames = num_frames_to_predict_for
        last = list(num_ch_enc)[-1]
        self.net = nn.ModuleList([
            nn.Conv2d(last, 256, 1),
            nn.Conv2d(num_input_features * 256, 256, 3, 1, 1),
            nn.Conv2d(256, 256, 3, 1, 1),
            nn.Conv2d(256, 6 * num_frames_to_predict_for, 1),
        ])
        self.relu = nn.ReLU()

    def forward(self, features_per_input: list[list[torch.Tensor]]) -> torch.Tensor:
        x = torch.cat([self.relu(self.net[0](f[-1])) for f in features_per_input], 1)
        x = self.relu(self.net[1](x))
        x = self.relu(self.net[2](x))
        x = self.net[3](x)
        return 0.01 * x.mean(dim=(2, 3)).reshape(-1, self.num_frames, 6)


class DispResNet(nn.Module):
    """SC-Depth's depth network: ResNet-18 encoder + decoder with heads ``10 * sigmoid + 0.01``."""

    def __init__(self, num_layers: int = 18):
        super().__init__()
        self.encoder = ResnetEncoder(num_layers, 1)
        self.decoder = DepthDecoder(self.encoder.num_ch_enc, disp_scale=10.0, disp_offset=0.01)

    def forward(self, x: torch.Tensor, scales: Iterable[int] = (0,)) -> dict[int, torch.Tensor]:
        return self.decoder(self.encoder(x), scales)


class PoseResNet(nn.Module):
    """SC-Depth's pose network: ``0.01 * [t, euler]`` of the transform taking ``img1``-frame points to ``img2``."""

    def __init__(self, num_layers: int = 18):
        super().__init__()
        self.encoder = ResnetEncoder(num_layers, 2)
        self.decoder = PoseDecoder(self.encoder.num_ch_enc, 1, 1)

    def forward(self, img1: torch.Tensor, img2: torch.Tensor) -> torch.Tensor:
        return self.decoder([self.encoder(torch.cat([img1, img2], 1))])[:, 0]
