"""Res-DSC: residual depthwise-separable convolution block with CBAM (paper §III-A.2, as the authors code it).

y = DSC(x) = LN(Conv1×1(GELU(LN(Conv1×1(GELU(LN(DWConv3×3(GELU(LN(Conv1×1(x)))))))))))  (dim→b→b→b→dim)
CBAM(y) = y + y·CA(y)·SA(y·CA(y))   (the authors' CBAM: out = y·CA(y); out = out·SA(out); return out + y)
ResDSC(x) = x + CBAM(y) = x + y + y·CA(y)·SA(y·CA(y))
All convolutions bias-free except CBAM's 7×7. The four DSC convolutions get MSRA init (kaiming-normal,
fan_out); CBAM's three convolutions keep PyTorch's default init (the authors never call CBAM's own init).
The last LayerNorm's weight and bias start at zero (y = 0), so the block is the identity at init.
LN = channels-first LayerNorm, eps 1e-6.
Parameters for dim 768, bottleneck 96: 159,648 (DSC) + 73,827 (CBAM).
"""

from __future__ import annotations

from typing import Tuple

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["LayerNorm2d", "ChannelAttention", "SpatialAttention", "CBAM", "ResDSC"]


class LayerNorm2d(nn.Module):
    """LayerNorm over the channels of B×C×H×W (ConvNeXt's channels_first LayerNorm)."""

    def __init__(self, channels: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.permute(0, 2, 3, 1)
        x = F.layer_norm(x, (x.shape[-1],), self.weight, self.bias, self.eps)
        return x.permute(0, 3, 1, 2)


class ChannelAttention(nn.Module):
    """sigmoid(mlp(avgpool x) + mlp(maxpool x)), shared bias-free MLP C→C/r→C; returns B×C×1×1."""

    def __init__(self, channels: int, reduction: int = 16) -> None:
        super().__init__()
        hidden = max(1, channels // reduction)
        self.mlp = nn.Sequential(
            nn.Conv2d(channels, hidden, kernel_size=1, bias=False),
            nn.ReLU(inplace=False),
            nn.Conv2d(hidden, channels, kernel_size=1, bias=False),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        avg = self.mlp(F.adaptive_avg_pool2d(x, 1))
        mx = self.mlp(F.adaptive_max_pool2d(x, 1))
        return torch.sigmoid(avg + mx)


class SpatialAttention(nn.Module):
    """sigmoid(Conv7×7([max_c x, mean_c x])); returns B×1×H×W."""

    def __init__(self, kernel_size: int = 7) -> None:
        super().__init__()
        self.conv = nn.Conv2d(2, 1, kernel_size=kernel_size, padding=kernel_size // 2, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mx = x.amax(dim=1, keepdim=True)
        mean = x.mean(dim=1, keepdim=True)
        return torch.sigmoid(self.conv(torch.cat([mx, mean], dim=1)))


class CBAM(nn.Module):
    """out = x · CA(x); out = out · SA(out); return out + x (CBAM's own residual, as the authors code it)."""

    def __init__(self, channels: int, reduction: int = 16, kernel_size: int = 7) -> None:
        super().__init__()
        self.channel = ChannelAttention(channels, reduction)
        self.spatial = SpatialAttention(kernel_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = x * self.channel(x)
        return out * self.spatial(out) + x


class ResDSC(nn.Module):
    """Res-DSC block. forward: B×dim×h×w → B×dim×h×w, x + CBAM(DSC(x)) (identity at init)."""

    def __init__(self, dim: int, bottleneck: int, cbam_reduction: int = 16) -> None:
        super().__init__()
        self.dim = dim
        self.bottleneck = bottleneck
        self.conv_reduce = nn.Conv2d(dim, bottleneck, kernel_size=1, bias=False)
        self.norm1 = LayerNorm2d(bottleneck)
        self.conv_dw = nn.Conv2d(bottleneck, bottleneck, kernel_size=3, padding=1, groups=bottleneck, bias=False)
        self.norm2 = LayerNorm2d(bottleneck)
        self.conv_pw = nn.Conv2d(bottleneck, bottleneck, kernel_size=1, bias=False)
        self.norm3 = LayerNorm2d(bottleneck)
        self.conv_expand = nn.Conv2d(bottleneck, dim, kernel_size=1, bias=False)
        self.norm4 = LayerNorm2d(dim)
        self.act = nn.GELU()
        self.cbam = CBAM(dim, reduction=cbam_reduction)
        self.reset_parameters()

    def dsc_convs(self) -> Tuple[nn.Conv2d, ...]:
        """The four convolutions of the DSC branch (MSRA init; CBAM's are not among them)."""
        return self.conv_reduce, self.conv_dw, self.conv_pw, self.conv_expand

    def reset_parameters(self) -> None:
        """MSRA (kaiming-normal, fan_out) on the four DSC convolutions, LayerNorms 1/0 (norm4 0/0); CBAM's
        convolutions stay at PyTorch's default initialisation, as in the authors' code."""
        for conv in self.dsc_convs():
            nn.init.kaiming_normal_(conv.weight, mode="fan_out", nonlinearity="relu")
        for norm in (self.norm1, self.norm2, self.norm3, self.norm4):
            nn.init.ones_(norm.weight)
            nn.init.zeros_(norm.bias)
        nn.init.zeros_(self.norm4.weight)
        nn.init.zeros_(self.norm4.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.dim:
            raise ValueError(f"ResDSC({self.dim}) expects B×{self.dim}×h×w, got {tuple(x.shape)}")
        y = self.act(self.norm1(self.conv_reduce(x)))
        y = self.act(self.norm2(self.conv_dw(y)))
        y = self.act(self.norm3(self.conv_pw(y)))
        y = self.norm4(self.conv_expand(y))
        return self.cbam(y) + x  # x + y + y·CA(y)·SA(y·CA(y))

    def forward_channels_last(self, x: torch.Tensor) -> torch.Tensor:
        """The same block on channels-last features: B×h×w×dim → B×h×w×dim (what ViT tokens already are).

        Identical math to ``forward`` (1×1 convolutions as linear maps, LayerNorms over the last axis, CBAM's
        pools over the pixels), without the channels-first copies: the 1×1 convolutions and LayerNorms of
        a ViT-B Res-DSC run on a 16×20 grid of 768 channels, where those copies cost more than the maths.
        """
        if x.dim() != 4 or x.shape[-1] != self.dim:
            raise ValueError(f"ResDSC({self.dim}).forward_channels_last expects B×h×w×{self.dim}, "
                             f"got {tuple(x.shape)}")
        b = self.bottleneck

        def ln(t: torch.Tensor, norm: LayerNorm2d) -> torch.Tensor:
            return F.layer_norm(t, (t.shape[-1],), norm.weight, norm.bias, norm.eps)

        y = self.act(ln(F.linear(x, self.conv_reduce.weight.view(b, self.dim)), self.norm1))
        y = self.conv_dw(y.permute(0, 3, 1, 2)).permute(0, 2, 3, 1)
        y = self.act(ln(y, self.norm2))
        y = self.act(ln(F.linear(y, self.conv_pw.weight.view(b, b)), self.norm3))
        y = ln(F.linear(y, self.conv_expand.weight.view(self.dim, b)), self.norm4)
        mlp = self.cbam.channel.mlp
        w1 = mlp[0].weight.flatten(1)
        w2 = mlp[2].weight.flatten(1)
        pooled = torch.stack((y.mean(dim=(1, 2)), y.amax(dim=(1, 2))), 0)  # 2×B×dim
        attn = F.linear(torch.relu(F.linear(pooled, w1)), w2)
        z = y * torch.sigmoid(attn[0] + attn[1])[:, None, None, :]  # y·CA(y)
        maps = torch.stack((z.amax(dim=-1), z.mean(dim=-1)), 1)  # B×2×h×w
        z = z * torch.sigmoid(self.cbam.spatial.conv(maps)).permute(0, 2, 3, 1)
        return z + y + x  # CBAM's own residual (y), then the block's (x), in the order of forward()
