"""Key layouts of released checkpoints and their exact correspondence with EndoUFM's modules, both ways.

A layout is a list of rules ``(their template, our template)``: ``{b}`` matches one dotted component (a block
or layer index), ``{rest}`` the remainder of a key. The first rule that matches renames a key; our adapters keep
their wrapped linear under ``base.`` and their vectors as 1-D tensors (theirs: ``X.weight`` and ``r×1`` /
``out×1`` columns), which ``to_ours`` / ``to_theirs`` add and remove. Loading is strict: every key of a file maps
onto a tensor of our network and every tensor of our network is filled, with the same shape (BatchNorm's
``num_batches_tracked`` counters may be absent, as in files of older PyTorch releases); anything else is one
``CheckpointKeyError`` line naming the missing, left-over and mis-shaped keys. Keys a layout declares
unused (``dropped``: e.g. SAM's prompt encoder, torchvision's ``fc`` the pose net never uses) are reported,
not loaded.

Layouts (``../shared/data/checkpoint_keys/``): ``AUTHORS_DEPTH`` (the EndoUFM authors' ``depth_model.pth``),
``AUTHORS_DECOMPOSITION`` (their ``decompose_encoder.pth`` + ``decompose_decoder.pth``, keys kept as they are),
``AUTHORS_ADJUST`` (``adjust_net.pth``), ``MONODEPTH2_DEPTH`` (``encoder.pth`` + ``depth.pth`` of
monodepth2 / AF-SfMLearner / IID-SfMLearner), ``MONODEPTH2_POSE`` (``pose_encoder.pth`` + ``pose.pth``, also
the authors' pose files).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import torch
from torch import nn

from ..networks.pretrained.common import CheckpointKeyError

__all__ = ["Layout", "AUTHORS_DEPTH", "AUTHORS_DECOMPOSITION", "AUTHORS_ADJUST",
           "MONODEPTH2_DEPTH", "MONODEPTH2_POSE", "to_ours", "to_theirs", "load_layout", "export_layout"]

VECTOR_KEYS = {"lora_U": "vec_u", "lora_V": "vec_v"}  # their r×1 / out×1 columns ↔ our 1-D vectors


@dataclass(frozen=True)
class Layout:
    """``rules``: (their template, our template) pairs, first match wins; ``dropped``: prefixes of their keys
    that have no counterpart here and are unused by their forward (reported, not loaded)."""

    name: str
    rules: Tuple[Tuple[str, str], ...]
    dropped: Tuple[str, ...] = ()


def _regex(template: str) -> "re.Pattern[str]":
    out = ""
    for part in re.split(r"(\{\w+\})", template):
        if part == "{rest}":
            out += r"(?P<rest>.+)"
        elif part.startswith("{") and part.endswith("}"):
            out += rf"(?P<{part[1:-1]}>[^.]+)"
        else:
            out += re.escape(part)
    return re.compile(out + r"\Z")


def _rename(key: str, rules: Sequence[Tuple[str, str]], reverse: bool) -> Optional[str]:
    for theirs, ours in rules:
        src, dst = (ours, theirs) if reverse else (theirs, ours)
        m = _regex(src).match(key)
        if m:
            return dst.format(**m.groupdict())
    return None


def _line(keys: Sequence[str], limit: int = 8) -> str:
    keys = sorted(keys)
    return ", ".join(keys[:limit]) + (f", ... ({len(keys) - limit} more)" if len(keys) > limit else "")


def to_ours(state: Mapping[str, torch.Tensor], layout: Layout, own: Mapping[str, torch.Tensor],
            source: str) -> Tuple[Dict[str, torch.Tensor], List[str]]:
    """``(their state renamed and reshaped onto the keys of ``own`` (our state dict), their dropped keys)``;
    raises one-line ``CheckpointKeyError`` unless every key maps and every key of ``own`` is filled."""
    out: Dict[str, torch.Tensor] = {}
    dropped, extra = [], []
    for key, value in state.items():
        if not torch.is_tensor(value):
            extra.append(key)
            continue
        if layout.dropped and key.startswith(layout.dropped):
            dropped.append(key)
            continue
        name = _rename(key, layout.rules, reverse=False)
        if name is not None:
            head, _, leaf = name.rpartition(".")
            if leaf in VECTOR_KEYS:
                name, value = f"{head}.{VECTOR_KEYS[leaf]}", value.reshape(-1)
            elif name not in own and f"{head}.base.{leaf}" in own:  # the linear an adapter wraps
                name = f"{head}.base.{leaf}"
        if name is None or name not in own or name in out:
            extra.append(key)
            continue
        out[name] = value
    for k in own:  # BatchNorm step counters: absent from files of older PyTorch releases, unused by the forward
        if k not in out and k.endswith(".num_batches_tracked"):
            out[k] = own[k]
    missing = [k for k in own if k not in out]
    shapes = [f"{k} {tuple(v.shape)} vs {tuple(own[k].shape)}" for k, v in out.items()
              if tuple(v.shape) != tuple(own[k].shape)]
    if missing or extra or shapes:
        parts = [f"{source} does not fit the {layout.name} layout of this network:"]
        if missing:
            parts.append(f"missing keys ({len(missing)}): {_line(missing)}")
        if extra:
            parts.append(f"unexpected keys ({len(extra)}): {_line(extra)}")
        if shapes:
            parts.append(f"shape mismatches ({len(shapes)}): {_line(shapes, 4)}")
        raise CheckpointKeyError(" ".join(parts[:1]) + " " + "; ".join(parts[1:]))
    return out, dropped


def to_theirs(own: Mapping[str, torch.Tensor], layout: Layout, what: str) -> Dict[str, torch.Tensor]:
    """Our state dict in their layout (the inverse of ``to_ours``); a tensor without a counterpart is an error
    (e.g. VeRA, which their code does not have)."""
    out: Dict[str, torch.Tensor] = {}
    unmapped = []
    for key, value in own.items():
        head, _, leaf = key.rpartition(".")
        inverse = {v: k for k, v in VECTOR_KEYS.items()}
        if leaf in inverse:
            key, value = f"{head}.{inverse[leaf]}", value.reshape(-1, 1)
        key = key.replace(".base.", ".")
        name = _rename(key, layout.rules, reverse=True)
        if name is None:
            unmapped.append(key)
        else:
            out[name] = value
    if unmapped:
        raise CheckpointKeyError(f"{what}: no counterpart in the {layout.name} layout for "
                                 f"{len(unmapped)} tensor(s): {_line(unmapped)}")
    return out


def load_layout(module: nn.Module, state: Mapping[str, torch.Tensor], layout: Layout, source: str) -> List[str]:
    """Load ``state`` (their layout) into ``module`` strictly; returns their dropped keys."""
    mapped, dropped = to_ours(state, layout, module.state_dict(), source)
    module.load_state_dict(mapped, strict=True)
    return dropped


def export_layout(module: nn.Module, layout: Layout) -> Dict[str, torch.Tensor]:
    """``module``'s tensors in ``layout`` (copies on the CPU)."""
    return to_theirs({k: v.detach().cpu().clone() for k, v in module.state_dict().items()}, layout,
                     type(module).__name__)


_RES_DSC = (("conv1", "conv_reduce"), ("conv2", "conv_dw"), ("conv3", "conv_pw"), ("conv4", "conv_expand"),
            ("norm1", "norm1"), ("norm2", "norm2"), ("norm3", "norm3"), ("norm4", "norm4"))

AUTHORS_DEPTH = Layout("EndoUFM authors' depth_model", tuple(
    [(f"encoder.blocks.{{b}}.residual_.{a}.{{rest}}", f"res_dsc.{{b}}.{o}.{{rest}}") for a, o in _RES_DSC]
    + [("encoder.blocks.{b}.dual_attention_.ca.se.{i}.{rest}", "res_dsc.{b}.cbam.channel.mlp.{i}.{rest}"),
       ("encoder.blocks.{b}.dual_attention_.sa.conv.{rest}", "res_dsc.{b}.cbam.spatial.conv.{rest}")]
    + [(f"depth_head.conv_depth_{s + 1}.head.{i}.{{rest}}", f"disp_heads.{s}.conv{c}.{{rest}}")
       for s in range(4) for i, c in ((0, 1), (2, 2), (4, 3))]
    + [("encoder.{rest}", "encoder.{rest}"), ("depth_head.{rest}", "depth_head.{rest}")]))

# decompose_encoder.pth (medsam.image_encoder.*, plus SAM's prompt encoder and mask decoder, which their forward
# never runs) and decompose_decoder.pth (decompose_head.*) as one network
AUTHORS_DECOMPOSITION = Layout("EndoUFM authors' decompose_encoder + decompose_decoder", tuple(
    [("medsam.image_encoder.{rest}", "encoder.{rest}")]
    + [(f"decompose_head.{theirs}.{a}.{{rest}}", f"{ours}.{o}.{{rest}}")
       for theirs, ours in (("conv_albedo", "reflectance_head"), ("conv_light", "shading_head"))
       for a, o in (("conv1", "feature_conv"), ("conv2", "image_conv"), ("conv3", "out_conv"))]
    + [("decompose_head.{rest}", "decoder.{rest}")]), dropped=("medsam.prompt_encoder.", "medsam.mask_decoder."))

AUTHORS_ADJUST = Layout("EndoUFM authors' adjust_net", (
    ("decoder.0.conv.conv.{rest}", "layers.1.{rest}"), ("decoder.1.conv.conv.{rest}", "layers.4.{rest}"),
    ("decoder.2.conv.conv.{rest}", "layers.7.{rest}"), ("decoder.3.{rest}", "layers.9.{rest}")))

# encoder.pth's non-tensor entries (height, width, use_stereo) are read separately (convert.read_monodepth2_meta)
MONODEPTH2_DEPTH = Layout("monodepth2 encoder.pth + depth.pth", (
    ("encoder.{rest}", "encoder.encoder.{rest}"), ("decoder.{rest}", "decoder.decoder.{rest}")))

MONODEPTH2_POSE = Layout("monodepth2 pose_encoder.pth + pose.pth", (
    ("pose.net.0.{rest}", "decoder.squeeze.{rest}"), ("pose.net.1.{rest}", "decoder.pose_0.{rest}"),
    ("pose.net.2.{rest}", "decoder.pose_1.{rest}"), ("pose.net.3.{rest}", "decoder.pose_2.{rest}"),
    ("pose_encoder.encoder.{rest}", "encoder.{rest}")), dropped=("pose_encoder.encoder.fc.",))
