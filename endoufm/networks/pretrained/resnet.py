"""torchvision ImageNet ResNet-18 (``resnet18-*.pth``) → the 6-channel pose encoder or the ResNet-18 depth net, strictly.

``conv1.weight`` (64×3×7×7) is duplicated along the input channels and halved (64×6×7×7), so that the
encoder on ``[x, x]`` equals the ImageNet trunk on ``x``. ``fc.*`` is ignored by name; ``*.num_batches_tracked``
may be absent (torchvision's older releases lack them; the module keeps its own). Everything else must fit
exactly (``endoufm.networks.pretrained.common.load_strict``).
"""

from __future__ import annotations

from typing import Dict, List, Mapping, Union

import torch
from torch import nn

from .common import load_checkpoint_file, load_strict

__all__ = ["IGNORED_PREFIXES", "expand_conv1", "load_resnet_pose_encoder", "load_resnet_depth_encoder",
           "is_whole_pose_state", "load_pose_checkpoint"]

IGNORED_PREFIXES = ("fc.",)


def expand_conv1(weight: torch.Tensor, num_frames: int) -> torch.Tensor:
    """``O×3×k×k`` → ``O×3n×k×k``: the RGB filters repeated ``n`` times and divided by ``n``."""
    return torch.cat([weight] * num_frames, dim=1) / num_frames


def load_resnet_pose_encoder(pose: nn.Module, checkpoint: Union[str, Mapping[str, torch.Tensor]],
                             source: str = "") -> List[str]:
    """Load a torchvision ResNet state dict (file or dict) into a ``PoseNet`` (its ``.encoder``) or a
    ``ResNetPairEncoder``. Returns the ignored keys (``fc.*``). Raises ``CheckpointKeyError`` otherwise."""
    encoder = getattr(pose, "encoder", pose)
    if isinstance(checkpoint, str):
        source = source or checkpoint
        checkpoint = load_checkpoint_file(checkpoint)
    source = source or "ResNet state dict"
    state: Dict[str, torch.Tensor] = {}
    ignored: List[str] = []
    for key, value in checkpoint.items():
        if key.startswith(IGNORED_PREFIXES):
            ignored.append(key)
        else:
            state[key] = value
    want = encoder.conv1.weight
    w = state.get("conv1.weight")
    if w is not None and w.dim() == 4 and w.shape[1] == 3 and want.shape[1] % 3 == 0 and want.shape[1] != 3:
        state["conv1.weight"] = expand_conv1(w, want.shape[1] // 3)
    own = encoder.state_dict()
    absent_counters = [k for k in own if k.endswith(".num_batches_tracked") and k not in state]
    load_strict(encoder, state, source, ignore_missing=absent_counters)
    return ignored


def is_whole_pose_state(state: Mapping[str, torch.Tensor]) -> bool:
    """Whether a state dict is a whole ``PoseNet`` (``encoder.*`` and ``decoder.*`` keys: ``weights_N/pose.pth``,
    the pose stand-in) rather than a torchvision ResNet (``conv1.*``, ``layer1.*`` …)."""
    return bool(state) and all(k.startswith(("encoder.", "decoder.")) for k in state) and \
        any(k.startswith("decoder.") for k in state)


def load_pose_checkpoint(pose: nn.Module, checkpoint: Union[str, Mapping[str, torch.Tensor]]) -> str:
    """``--pose_ckpt``: a torchvision ResNet file into the encoder (:func:`load_resnet_pose_encoder`) or a whole
    pose network (the ``weights_N/pose.pth`` layout, e.g. ``pretrained/standin_pose_tiny.pth``) into encoder and
    decoder, strictly either way (``*.num_batches_tracked`` may be absent). Returns ``"resnet"`` or ``"whole"``
    and sets ``pose.whole_pretrained``."""
    source = checkpoint if isinstance(checkpoint, str) else "pose state dict"
    state = load_checkpoint_file(checkpoint) if isinstance(checkpoint, str) else checkpoint
    if not is_whole_pose_state(state):
        load_resnet_pose_encoder(pose, state, source)
        pose.whole_pretrained = False
        return "resnet"
    absent_counters = [k for k in pose.state_dict() if k.endswith(".num_batches_tracked") and k not in state]
    load_strict(pose, state, source, ignore_missing=absent_counters)
    pose.whole_pretrained = True
    return "whole"


def load_resnet_depth_encoder(depth: nn.Module, checkpoint: Union[str, Mapping[str, torch.Tensor]],
                              source: str = "") -> None:
    """Load a torchvision ResNet-18 state dict (file or dict) into a ``ResNetDepthNet``'s encoder (the
    torchvision module itself, ``fc`` included), strictly; ``*.num_batches_tracked`` may be absent."""
    resnet = depth.encoder.encoder
    if isinstance(checkpoint, str):
        source = source or checkpoint
        checkpoint = load_checkpoint_file(checkpoint)
    absent_counters = [k for k in resnet.state_dict() if k.endswith(".num_batches_tracked") and k not in checkpoint]
    load_strict(resnet, checkpoint, source or "ResNet state dict", ignore_missing=absent_counters)
