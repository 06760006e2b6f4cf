"""Depth Anything's DPT reassemble + fusion layers (its key names) and the four new disparity heads.

Key names of ``DPTReassembleFusion`` = the ``depth_head.*`` part of an official Depth Anything checkpoint
without ``scratch.output_conv1`` / ``scratch.output_conv2`` (replaced by ``DepthHead``):
``projects.{0..3}`` (1×1 conv), ``resize_layers.{0,1,3}`` (ConvTranspose k4s4, ConvTranspose k2s2, —,
Conv3×3 s2; index 2 is an Identity), ``scratch.layer{1..4}_rn`` (3×3, no bias),
``scratch.refinenet{1..4}.{resConfUnit1, resConfUnit2, out_conv}``. ``refinenet4.resConfUnit1`` exists (the
checkpoint holds it) but Depth Anything's forward never uses it: refinenet4 receives a single input.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ..devices import autocast_disabled

__all__ = ["DPT_PRESETS", "HEAD_PADDINGS", "ResidualConvUnit", "FeatureFusionBlock", "Scratch", "DPTReassembleFusion",
           "DepthHead"]

# encoder -> (features, out_channels)
DPT_PRESETS: Dict[str, Tuple[int, Tuple[int, int, int, int]]] = {
    "vits": (64, (48, 96, 192, 384)),
    "vitb": (128, (96, 192, 384, 768)),
    "vitl": (256, (256, 512, 1024, 1024)),
    "tiny": (16, (8, 16, 32, 64)),
    "standin": (32, (32, 64, 128, 128)),
}


class ResidualConvUnit(nn.Module):
    """x + conv2(relu(conv1(relu(x)))); 3×3 convs with bias, no BN (Depth Anything, use_bn=False)."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, kernel_size=3, stride=1, padding=1, bias=True)
        self.conv2 = nn.Conv2d(features, features, kernel_size=3, stride=1, padding=1, bias=True)
        self.activation = nn.ReLU(inplace=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv1(self.activation(x))
        out = self.conv2(self.activation(out))
        return out + x


class FeatureFusionBlock(nn.Module):
    """DPT fusion: [x0 + resConfUnit1(x1)] → resConfUnit2 → bilinear resize (align_corners=True) → out_conv.

    The resize goes to ``size`` when given, else ×2.
    """

    def __init__(self, features: int) -> None:
        super().__init__()
        self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, kernel_size=1, stride=1, padding=0, bias=True)

    def forward(self, x: torch.Tensor, skip: Optional[torch.Tensor] = None,
                size: Optional[Tuple[int, int]] = None) -> torch.Tensor:
        out = x
        if skip is not None:
            out = out + self.resConfUnit1(skip)
        out = self.resConfUnit2(out)
        if size is None:
            out = F.interpolate(out, scale_factor=2.0, mode="bilinear", align_corners=True)
        else:
            out = F.interpolate(out, size=tuple(size), mode="bilinear", align_corners=True)
        return self.out_conv(out)


class Scratch(nn.Module):
    """Holds ``layer{1..4}_rn`` and ``refinenet{1..4}`` under Depth Anything's ``scratch`` names."""

    def __init__(self, features: int, out_channels: Sequence[int]) -> None:
        super().__init__()
        self.layer1_rn = nn.Conv2d(out_channels[0], features, kernel_size=3, stride=1, padding=1, bias=False)
        self.layer2_rn = nn.Conv2d(out_channels[1], features, kernel_size=3, stride=1, padding=1, bias=False)
        self.layer3_rn = nn.Conv2d(out_channels[2], features, kernel_size=3, stride=1, padding=1, bias=False)
        self.layer4_rn = nn.Conv2d(out_channels[3], features, kernel_size=3, stride=1, padding=1, bias=False)
        self.refinenet1 = FeatureFusionBlock(features)
        self.refinenet2 = FeatureFusionBlock(features)
        self.refinenet3 = FeatureFusionBlock(features)
        self.refinenet4 = FeatureFusionBlock(features)


class DPTReassembleFusion(nn.Module):
    """Reassemble (projects, resize_layers, layerN_rn) + four fusion blocks, as Depth Anything's DPTHead.

    forward(maps: 4 tensors B×in_dim×h×w, shallow tap first) → [path_1 B×F×8h×8w, path_2 4h×4w,
    path_3 2h×2w, path_4 h×w] (F = ``features``; for odd grids the sizes follow the reassembled maps).
    """

    def __init__(self, in_dim: int, features: int, out_channels: Sequence[int]) -> None:
        super().__init__()
        if len(out_channels) != 4:
            raise ValueError(f"DPTReassembleFusion: out_channels needs 4 values, got {list(out_channels)}")
        self.in_dim = in_dim
        self.features = features
        self.out_channels = tuple(out_channels)
        self.projects = nn.ModuleList(
            nn.Conv2d(in_dim, c, kernel_size=1, stride=1, padding=0) for c in out_channels)
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(out_channels[0], out_channels[0], kernel_size=4, stride=4, padding=0),
            nn.ConvTranspose2d(out_channels[1], out_channels[1], kernel_size=2, stride=2, padding=0),
            nn.Identity(),
            nn.Conv2d(out_channels[3], out_channels[3], kernel_size=3, stride=2, padding=1),
        ])
        self.scratch = Scratch(features, out_channels)

    def forward(self, maps: Sequence[torch.Tensor]) -> List[torch.Tensor]:
        if len(maps) != 4:
            raise ValueError(f"DPTReassembleFusion expects 4 feature maps, got {len(maps)}")
        layers = [self.resize_layers[i](self.projects[i](m)) for i, m in enumerate(maps)]
        s = self.scratch
        l1, l2, l3, l4 = s.layer1_rn(layers[0]), s.layer2_rn(layers[1]), s.layer3_rn(layers[2]), s.layer4_rn(layers[3])
        path_4 = s.refinenet4(l4, size=l3.shape[-2:])
        path_3 = s.refinenet3(path_4, l3, size=l2.shape[-2:])
        path_2 = s.refinenet2(path_3, l2, size=l1.shape[-2:])
        path_1 = s.refinenet1(path_2, l1)
        return [path_1, path_2, path_3, path_4]


HEAD_PADDINGS = ("zeros", "reflect")


class DepthHead(nn.Module):
    """One disparity head (paper §III-A; docs/paper_vs_code.md): Conv3×3(F→F/2) → bilinear ×2 (align_corners=True) →
    Conv3×3(F/2→32) → ReLU → Conv1×1(32→1) → sigmoid. B×F×h×w → B×1×2h×2w in (0, 1).

    ``padding_mode`` of the two 3×3 convs: "zeros" (the authors' heads, as Depth Anything's output convs) or
    "reflect" (monodepth2's decoder convs). Zero padding shows the convs a black frame around the map, which
    untrained or briefly trained heads turn into a 1–3 px bright/dark line along the image border
    (docs/training.md); "reflect" has none. The parameters are the same either way."""

    def __init__(self, features: int, hidden: int = 32, padding_mode: str = "zeros") -> None:
        super().__init__()
        if padding_mode not in HEAD_PADDINGS:
            raise ValueError(f"DepthHead padding_mode must be one of {HEAD_PADDINGS}, got {padding_mode!r}")
        self.conv1 = nn.Conv2d(features, features // 2, kernel_size=3, stride=1, padding=1,
                               padding_mode=padding_mode)
        self.conv2 = nn.Conv2d(features // 2, hidden, kernel_size=3, stride=1, padding=1, padding_mode=padding_mode)
        self.conv3 = nn.Conv2d(hidden, 1, kernel_size=1, stride=1, padding=0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv1(x)
        x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)
        x = F.relu(self.conv2(x))
        # the disparity itself in fp32 under --amp: in bf16 (3 significant digits) its rounding would swamp
        # the differences of neighbouring disparities that the smoothness loss L_mes measures
        with autocast_disabled(x.device):
            return torch.sigmoid(self.conv3(x.float() if x.dtype in (torch.float16, torch.bfloat16) else x))
