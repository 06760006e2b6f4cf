"""Assemble EndoUFM's networks from options (one place; segment-anything's build_sam style).

``build_networks(opts)`` returns ``{"depth", "decomposition", "pose", "adjust"}``, each with random weights
unless the option naming its pretrained checkpoint is set, adapters attached, and trainable tensors marked
through the networks' own ``trainable_parameters()`` (``freeze_for_training``).
"""

from __future__ import annotations

import argparse
from typing import Dict

from torch import nn


def freeze_for_training(net: nn.Module) -> nn.Module:
    """``requires_grad=False`` everywhere, then ``True`` exactly on ``net.trainable_parameters()``."""
    net.requires_grad_(False)
    for p in net.trainable_parameters():
        p.requires_grad_(True)
    net.set_step(0)
    return net


def build_depth_net(opts: argparse.Namespace) -> nn.Module:  # filled in by the depth-network work
    raise NotImplementedError


def build_decomposition_net(opts: argparse.Namespace) -> nn.Module:  # filled in by the SAM work
    raise NotImplementedError


def build_pose_net(opts: argparse.Namespace) -> nn.Module:  # filled in by the SAM/pose work
    raise NotImplementedError


def build_adjust_net(opts: argparse.Namespace) -> nn.Module:  # filled in by the SAM/pose work
    raise NotImplementedError


def build_networks(opts: argparse.Namespace, names=("depth", "decomposition", "pose", "adjust")
                   ) -> Dict[str, nn.Module]:
    builders = {"depth": build_depth_net, "decomposition": build_decomposition_net,
                "pose": build_pose_net, "adjust": build_adjust_net}
    return {name: builders[name](opts) for name in names}
