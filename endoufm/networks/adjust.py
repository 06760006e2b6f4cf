"""ShadingAdjustNet Φ_L (IID-SfMLearner's adjust_net): the shading correction ΔS of the synthesis."""

from __future__ import annotations

from typing import List

import torch
from torch import nn

__all__ = ["ShadingAdjustNet"]


class ShadingAdjustNet(nn.Module):
    """3× [ReflectionPad(1), Conv3×3, ELU] (3→32→32→32), Conv1×1(32→1), tanh.

    ``forward(x: B×3×H×W) -> B×1×H×W`` in (−1, 1). Input: the masked photometric residual
    ``|I_t − warp(I_s)| ⊙ M_s``. Every parameter trains (19,425 at width 32).
    """

    def __init__(self, in_channels: int = 3, width: int = 32) -> None:
        super().__init__()
        layers: List[nn.Module] = []
        c = in_channels
        for _ in range(3):
            layers += [nn.ReflectionPad2d(1), nn.Conv2d(c, width, 3), nn.ELU(inplace=True)]
            c = width
        layers += [nn.Conv2d(width, 1, 1), nn.Tanh()]
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.layers[1].in_channels:
            raise ValueError(f"ShadingAdjustNet expects B×{self.layers[1].in_channels}×H×W, got {tuple(x.shape)}")
        return self.layers(x)

    def trainable_parameters(self) -> List[nn.Parameter]:
        return list(self.parameters())

    def pretrained_tensors(self) -> List[nn.Parameter]:
        """None: Φ_L has no pretrained file."""
        return []

    def set_step(self, step: int) -> None:
        """No phase-dependent tensors."""
