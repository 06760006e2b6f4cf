"""The plain Depth Anything model (V1 or V2), as released: ``evaluate_depth.py --baseline`` and the inference
benchmark's baseline.

``DepthAnythingRelative`` = DINOv2 ViT + DPT reassemble/fusion + the official head
(``scratch.output_conv1``: Conv3×3 F→F/2; bilinear resize to the input size, align_corners=True;
``scratch.output_conv2``: Conv3×3 F/2→32, ReLU, Conv1×1 32→1, ReLU), with the official key names
(``pretrained.*``, ``depth_head.*``: all 239 keys of an official file load strictly). Its output is *relative
inverse depth* (affine-invariant disparity, ≥ 0), so it is evaluated with median scaling of ``1/output`` or
with a least-squares scale-and-shift fit in inverse-depth space (``evaluation.depth``).

Preprocessing as Depth Anything's own: resize (bicubic, keep the aspect ratio) so that the shorter side is at
least ``size`` (518) with both sides multiples of 14 ("lower_bound"), ImageNet mean/std normalisation.
"""

from __future__ import annotations

import math
from typing import Mapping, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from .depth_net import IMAGENET_MEAN, IMAGENET_STD, depth_taps
from .dpt import DPT_PRESETS, DPTReassembleFusion
from .pretrained.common import CheckpointKeyError, load_checkpoint_file, load_strict
from .vit import VIT_PRESETS, DinoVisionTransformer

__all__ = ["DepthAnythingRelative", "depth_anything_input_size", "preprocess_for_depth_anything",
           "load_depth_anything_relative"]


class DepthAnythingRelative(nn.Module):
    """Depth Anything as released: ``forward(x: B×3×H×W normalised, H, W multiples of 14)`` → ``B×1×H×W``
    relative inverse depth (≥ 0). ``attention_impl``: the ViT's attention (``vit.ATTENTION_IMPLS``: "plain"
    as released, "fused" the same math through SDPA; ``benchmarks/bench_inference.py`` times both)."""

    def __init__(self, encoder: str = "vitb", version: str = "v1", attention_impl: str = "plain") -> None:
        super().__init__()
        if encoder not in VIT_PRESETS or encoder not in DPT_PRESETS:
            raise ValueError(f"depth_encoder must be one of {sorted(VIT_PRESETS)}, got {encoder!r}")
        cfg = VIT_PRESETS[encoder]
        features, out_channels = DPT_PRESETS[encoder]
        self.taps = depth_taps(encoder, version, cfg.depth)
        self.pretrained = DinoVisionTransformer(cfg, attention_impl=attention_impl)
        self.depth_head = DPTReassembleFusion(cfg.dim, features, out_channels)
        self.depth_head.scratch.output_conv1 = nn.Conv2d(features, features // 2, kernel_size=3, stride=1, padding=1)
        self.depth_head.scratch.output_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, 32, kernel_size=3, stride=1, padding=1), nn.ReLU(True),
            nn.Conv2d(32, 1, kernel_size=1, stride=1, padding=0), nn.ReLU(True), nn.Identity())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, _, H, W = x.shape
        feats, grid = self.pretrained.get_intermediate_layers(x, self.taps)
        maps = [f.transpose(1, 2).reshape(B, f.shape[-1], grid[0], grid[1]) for f in feats]
        path_1 = self.depth_head(maps)[0]
        s = self.depth_head.scratch
        out = s.output_conv1(path_1)
        patch = self.pretrained.patch_size
        out = F.interpolate(out, size=(grid[0] * patch, grid[1] * patch), mode="bilinear", align_corners=True)
        out = s.output_conv2(out)
        if tuple(out.shape[-2:]) != (H, W):
            out = F.interpolate(out, size=(H, W), mode="bilinear", align_corners=True)
        return F.relu(out)


def depth_anything_input_size(height: int, width: int, size: int = 518, multiple: int = 14) -> Tuple[int, int]:
    """Depth Anything's "lower_bound" resize: scale so both sides reach ``size``, round to ``multiple``
    (up if rounding would go below ``size``)."""
    scale = max(size / height, size / width)

    def fit(x: float) -> int:
        y = int(round(x / multiple) * multiple)
        return int(math.ceil(x / multiple) * multiple) if y < size else y

    return fit(scale * height), fit(scale * width)


def preprocess_for_depth_anything(images: torch.Tensor, size: int = 518) -> torch.Tensor:
    """``B×3×H×W`` RGB in [0, 1] → resized (bicubic, align_corners=False) and ImageNet-normalised input."""
    h, w = depth_anything_input_size(images.shape[-2], images.shape[-1], size)
    x = F.interpolate(images, size=(h, w), mode="bicubic", align_corners=False).clamp(0.0, 1.0)
    mean = torch.tensor(IMAGENET_MEAN, device=x.device, dtype=x.dtype).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device, dtype=x.dtype).view(1, 3, 1, 1)
    return (x - mean) / std


def _official_keys(state: Mapping[str, torch.Tensor], source: str) -> dict:
    """Accept the official ``pretrained.*`` names or the ``encoder.*`` re-keyed variant (not a mix)."""
    pre = any(k.startswith("pretrained.") for k in state)
    enc = any(k.startswith("encoder.") for k in state)
    if pre and enc:
        raise CheckpointKeyError(f"{source} mixes 'pretrained.*' and 'encoder.*' keys")
    if not enc:
        return dict(state)
    return {("pretrained." + k[len("encoder."):] if k.startswith("encoder.") else k): v for k, v in state.items()}


def load_depth_anything_relative(path: str, encoder: str = "vitb", version: str = "v1") -> DepthAnythingRelative:
    """Build ``DepthAnythingRelative`` and load an official Depth Anything checkpoint into it strictly
    (every key, the output convolutions included; a mismatch lists the keys)."""
    net = DepthAnythingRelative(encoder, version)
    load_strict(net, _official_keys(load_checkpoint_file(path), path), path)
    return net.eval()
