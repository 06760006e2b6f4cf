"""ResNetDepthNet: monodepth2's ResnetEncoder(18) + DepthDecoder (the AF-SfMLearner / IID-SfMLearner depth net).

``--depth_net resnet18``. The parameters have monodepth2's key layout, so that a monodepth2-layout
``encoder.pth`` / ``depth.pth`` pair (``../shared/data/checkpoint_keys/monodepth2_layout.json``) loads as it is:

- ``encoder.encoder.*``: torchvision's ResNet-18 (``conv1``, ``bn1``, ``layer1..4``, and its ``fc``, which
  monodepth2 keeps in the state dict and never uses; it never trains here either);
- ``decoder.decoder.N``: the 14 convolutions of monodepth2's ``DepthDecoder`` in its order (its ``convs`` dict
  stored as a ModuleList): for i = 4..0 ``upconv(i, 0)``, ``upconv(i, 1)`` (each a reflection-padded 3×3 conv
  + ELU, ``N.conv.conv``), then ``dispconv(0..3)`` (reflection-padded 3×3 convs, ``N.conv``).

forward(x: B×3×H×W in [0, 1], H and W multiples of 32) → ``{("disp", s): B×1×H/2^s×W/2^s}`` for s = 0..3,
sigmoid disparities: the encoder's five feature maps (H/2 … H/32; 64, 64, 128, 256, 512 channels); for i = 4..0
``x = upconv(i,0)(x)``, nearest ×2, concatenated with feature i−1 (skip, i > 0), ``x = upconv(i,1)(x)``, and at
i ≤ 3 ``disp_i = sigmoid(dispconv(i)(x))``. ``input_norm="monodepth2"`` applies monodepth2's
``(x − 0.45) / 0.225`` first; ``"none"`` feeds [0, 1].
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import nn
from torchvision import models as tv_models

from ..options import NUM_OUTPUT_SCALES

__all__ = ["INPUT_NORMS", "NUM_CH_ENC", "NUM_CH_DEC", "ResnetEncoder", "DepthDecoder", "ResNetDepthNet",
           "decoder_index"]

INPUT_NORMS = ("monodepth2", "none")
NUM_CH_ENC = (64, 64, 128, 256, 512)
NUM_CH_DEC = (16, 32, 64, 128, 256)
MONODEPTH2_MEAN, MONODEPTH2_STD = 0.45, 0.225


def normalise_input(x: torch.Tensor, input_norm: str) -> torch.Tensor:
    """monodepth2's ResnetEncoder input: ``(x − 0.45) / 0.225`` for ``"monodepth2"``, ``x`` for ``"none"``."""
    if input_norm == "monodepth2":
        return (x - MONODEPTH2_MEAN) / MONODEPTH2_STD
    if input_norm != "none":
        raise ValueError(f"input_norm must be one of {INPUT_NORMS}, got {input_norm!r}")
    return x


class Conv3x3(nn.Module):
    """Reflection-padded 3×3 convolution (monodepth2's ``Conv3x3``: keys ``conv.*``)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(in_channels, out_channels, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    """``Conv3x3`` + ELU (monodepth2's ``ConvBlock``: keys ``conv.conv.*``)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = Conv3x3(in_channels, out_channels)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.nonlin(self.conv(x))


class ResnetEncoder(nn.Module):
    """torchvision ResNet-18 under ``encoder`` (monodepth2's ResnetEncoder with ``num_input_images=1``);
    ``forward`` returns the five feature maps (conv1 … layer4)."""

    def __init__(self, input_norm: str = "monodepth2") -> None:
        super().__init__()
        normalise_input(torch.zeros(1), input_norm)  # checks the value
        self.input_norm = input_norm
        self.num_ch_enc = list(NUM_CH_ENC)
        self.encoder = tv_models.resnet18(weights=None)

    def forward(self, x: torch.Tensor) -> List[torch.Tensor]:
        e = self.encoder
        f0 = e.relu(e.bn1(e.conv1(normalise_input(x, self.input_norm))))
        f1 = e.layer1(e.maxpool(f0))
        f2 = e.layer2(f1)
        f3 = e.layer3(f2)
        return [f0, f1, f2, f3, e.layer4(f3)]


def decoder_index(kind: str, i: int, j: int = 0) -> int:
    """Position in monodepth2's ``decoder`` ModuleList of ``("upconv", i, j)`` or ``("dispconv", i)``."""
    if kind == "upconv":
        return 2 * (4 - i) + j
    if kind == "dispconv":
        return 10 + i
    raise ValueError(f"unknown decoder conv kind {kind!r}")


class DepthDecoder(nn.Module):
    """monodepth2's DepthDecoder (scales 0..3, skip connections, nearest ×2 upsampling)."""

    def __init__(self, num_ch_enc: Sequence[int] = NUM_CH_ENC) -> None:
        super().__init__()
        convs: List[nn.Module] = []
        for i in range(4, -1, -1):
            in0 = num_ch_enc[-1] if i == 4 else NUM_CH_DEC[i + 1]
            convs.append(ConvBlock(in0, NUM_CH_DEC[i]))
            in1 = NUM_CH_DEC[i] + (num_ch_enc[i - 1] if i > 0 else 0)
            convs.append(ConvBlock(in1, NUM_CH_DEC[i]))
        for s in range(NUM_OUTPUT_SCALES):
            convs.append(Conv3x3(NUM_CH_DEC[s], 1))
        self.decoder = nn.ModuleList(convs)

    def forward(self, features: Sequence[torch.Tensor], scales: Sequence[int]) -> Dict[Tuple[str, int], torch.Tensor]:
        out: Dict[Tuple[str, int], torch.Tensor] = {}
        x = features[-1]
        for i in range(4, -1, -1):
            x = self.decoder[decoder_index("upconv", i, 0)](x)
            x = [F.interpolate(x, scale_factor=2.0, mode="nearest")]
            if i > 0:
                x.append(features[i - 1])
            x = self.decoder[decoder_index("upconv", i, 1)](torch.cat(x, 1))
            if i in scales:
                out[("disp", i)] = torch.sigmoid(self.decoder[decoder_index("dispconv", i)](x))
        return out


class ResNetDepthNet(nn.Module):
    """``ResNetDepthNet(x)`` → ``{("disp", s)}`` for s = 0..3 (see the module docstring). Every parameter trains
    except the encoder's unused ``fc``."""

    def __init__(self, input_norm: str = "monodepth2") -> None:
        super().__init__()
        self.encoder = ResnetEncoder(input_norm)
        self.decoder = DepthDecoder(self.encoder.num_ch_enc)

    def forward(self, x: torch.Tensor, scales: Optional[Sequence[int]] = None) -> Dict[Tuple[str, int], torch.Tensor]:
        wanted = tuple(range(NUM_OUTPUT_SCALES)) if scales is None else tuple(int(s) for s in scales)
        bad = [s for s in wanted if not 0 <= s < NUM_OUTPUT_SCALES]
        if bad or not wanted:
            raise ValueError(f"ResNetDepthNet: scales must be a non-empty subset of 0..{NUM_OUTPUT_SCALES - 1}, "
                             f"got {list(wanted)}")
        if x.dim() != 4 or x.shape[1] != 3 or x.shape[-2] % 32 or x.shape[-1] % 32:
            raise ValueError(f"ResNetDepthNet expects B×3×H×W images with H, W multiples of 32, got "
                             f"{tuple(x.shape)}")
        return self.decoder(self.encoder(x), wanted)

    def trainable_parameters(self) -> List[nn.Parameter]:
        fc = {id(p) for p in self.encoder.encoder.fc.parameters()}
        return [p for p in self.parameters() if id(p) not in fc]

    def pretrained_tensors(self) -> List[torch.Tensor]:
        """What a torchvision ImageNet file provides: the encoder's parameters (its ``fc`` included; the
        BatchNorm statistics change in training, so a checkpoint keeps them)."""
        return list(self.encoder.parameters())

    def set_step(self, step: int) -> None:
        """No phase-dependent tensors."""

    def adapters(self) -> dict:
        """No adapters."""
        return {}

    def for_inference(self, channels_last: bool = True) -> "ResNetDepthNet":
        """Eval mode, no gradients (nothing to merge); in place."""
        self.eval()
        self.requires_grad_(False)
        return self
