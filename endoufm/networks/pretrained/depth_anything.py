"""Official Depth Anything V1 / V2 checkpoints → ``DepthNet``, strictly.

An official file (V1 ``depth_anything_vit{s,b,l}14.pth``, V2 ``depth_anything_v2_vit{s,b,l}.pth``; one
key layout, 239 keys for S/B) holds ``pretrained.*`` (the DINOv2 ViT) and ``depth_head.*`` (DPT). The
authors' re-keyed variant spells ``pretrained.`` as ``encoder.``; both are accepted (not a mix of the two).

Mapping: ``pretrained.X`` / ``encoder.X`` → ``DepthNet.encoder.X``; ``depth_head.X`` → ``DepthNet.depth_head.X``.
``depth_head.scratch.output_conv1.*`` and ``depth_head.scratch.output_conv2.*`` (Depth Anything's relative head)
are ignored by name (the four new ``disp_heads`` replace them), or, with ``disp_heads_init="depth_anything"``,
copied into every one of the four heads, which have its shapes (``HEAD_KEYS``; docs/paper_vs_code.md). Res-DSC
(and the heads, by default) are new and keep their random init. Anything else missing, unexpected or mis-shaped
raises ``CheckpointKeyError`` listing the keys.

Adapters may be attached before or after loading. When a target linear is already wrapped, the official
``….fc1.weight`` goes to ``….fc1.base.weight`` and the adapter's own tensors (A, B, u, v, …) keep their
init; a missing base weight is then reported under its wrapped name (``….fc1.base.weight``).
"""

from __future__ import annotations

from typing import Dict, List, Mapping, Set, Tuple, Union

import torch
from torch import nn

from ..adapters import Adapter
from .common import CheckpointKeyError, load_checkpoint_file, load_strict

__all__ = ["IGNORED_PREFIXES", "HEAD_KEYS", "DISP_HEAD_INITS", "official_view", "relative_head_state",
           "load_depth_anything_state", "load_depth_anything_checkpoint"]

# the official head convolutions, replaced by DepthNet.disp_heads
IGNORED_PREFIXES = ("depth_head.scratch.output_conv1.", "depth_head.scratch.output_conv2.")
HEAD_KEYS = {"depth_head.scratch.output_conv1.": "conv1.", "depth_head.scratch.output_conv2.0.": "conv2.",
             "depth_head.scratch.output_conv2.2.": "conv3."}
"""The relative head's convolutions → ``DepthHead``'s: Conv3×3 F→F/2, Conv3×3 F/2→32, Conv1×1 32→1 (the official
head ends in ReLU where a disparity head ends in a sigmoid)."""
DISP_HEAD_INITS = ("random", "depth_anything")
"""``--disp_heads_init``: the heads new (the paper, the authors' code) or copies of the relative head."""


class _OfficialLayout(nn.Module):
    """Shares (does not copy) a DepthNet's ViT and DPT under the official names ``pretrained``/``depth_head``."""

    def __init__(self, encoder: nn.Module, depth_head: nn.Module) -> None:
        super().__init__()
        self.pretrained = encoder
        self.depth_head = depth_head


def official_view(net: nn.Module) -> nn.Module:
    """A module whose ``state_dict()`` keys are the official ones (``pretrained.*``, ``depth_head.*``),
    sharing ``net``'s tensors (adapters, if attached, appear with their wrapped names)."""
    return _OfficialLayout(net.encoder, net.depth_head)


def _adapter_renames(view: nn.Module) -> Tuple[Dict[str, str], Set[str]]:
    """(official name → wrapped name for adapted base tensors, names of adapter-own tensors)."""
    renames: Dict[str, str] = {}
    own: Set[str] = set()
    for name, mod in view.named_modules():
        if not isinstance(mod, Adapter):
            continue
        for key in mod.state_dict().keys():
            full = f"{name}.{key}"
            if key.startswith("base."):
                renames[f"{name}.{key[len('base.'):]}"] = full
            else:
                own.add(full)
    return renames, own


def _normalise_prefixes(state: Mapping[str, torch.Tensor], source: str) -> Dict[str, torch.Tensor]:
    has_pretrained = any(k.startswith("pretrained.") for k in state)
    encoder_keys = [k for k in state if k.startswith("encoder.")]
    if has_pretrained and encoder_keys:
        raise CheckpointKeyError(
            f"{source} mixes 'pretrained.*' and 'encoder.*' keys (two encoders?); "
            f"'encoder.*' keys: {', '.join(sorted(encoder_keys)[:10])}")
    if not encoder_keys:
        return dict(state)
    return {("pretrained." + k[len("encoder."):] if k.startswith("encoder.") else k): v for k, v in state.items()}


def relative_head_state(state: Mapping[str, torch.Tensor], source: str) -> Dict[str, torch.Tensor]:
    """The checkpoint's relative head (``IGNORED_PREFIXES`` keys) in one ``DepthHead``'s key names (``HEAD_KEYS``).
    A missing weight or bias, or a head key outside ``HEAD_KEYS``, raises ``CheckpointKeyError`` naming it."""
    head = {k: v for k, v in state.items() if k.startswith(IGNORED_PREFIXES)}
    out: Dict[str, torch.Tensor] = {}
    unmapped = []
    for key, value in head.items():
        prefix = next((p for p in HEAD_KEYS if key.startswith(p)), None)
        if prefix is None:
            unmapped.append(key)
        else:
            out[HEAD_KEYS[prefix] + key[len(prefix):]] = value
    missing = sorted(f"{p}{t}" for p in HEAD_KEYS for t in ("weight", "bias") if f"{p}{t}" not in head)
    if unmapped or missing:
        parts = [f"{source}: --disp_heads_init depth_anything needs the relative head's convolutions:"]
        if missing:
            parts.append(f"  missing keys ({len(missing)}): {', '.join(missing)}")
        if unmapped:
            parts.append(f"  keys no disparity head holds ({len(unmapped)}): {', '.join(sorted(unmapped)[:10])}")
        raise CheckpointKeyError("\n".join(parts))
    return out


def load_depth_anything_state(net: nn.Module, state: Mapping[str, torch.Tensor],
                              source: str = "Depth Anything state dict", disp_heads_init: str = "random"
                              ) -> List[str]:
    """Load an official (or ``encoder.``-re-keyed) Depth Anything state dict into ``net`` (a DepthNet); with
    ``disp_heads_init="depth_anything"`` every disparity head also starts as the checkpoint's relative head.

    Returns the checkpoint keys ignored by name (output_conv1/2; none when they went into the heads). Raises
    ``CheckpointKeyError`` otherwise, ``ValueError`` for an unknown ``disp_heads_init``.
    """
    if disp_heads_init not in DISP_HEAD_INITS:
        raise ValueError(f"option disp_heads_init: {disp_heads_init!r} is not one of {list(DISP_HEAD_INITS)}")
    state = _normalise_prefixes(state, source)
    ignored = sorted(k for k in state if k.startswith(IGNORED_PREFIXES))
    kept = {k: v for k, v in state.items() if not k.startswith(IGNORED_PREFIXES)}
    view = official_view(net)
    renames, adapter_own = _adapter_renames(view)
    kept = {renames.get(k, k): v for k, v in kept.items()}
    load_strict(view, kept, source, ignore_missing=adapter_own)
    if disp_heads_init == "random":
        return ignored
    head = relative_head_state(state, source)
    for scale, disp_head in enumerate(net.disp_heads):
        load_strict(disp_head, head, f"{source} (relative head → disp_heads.{scale})")
    return []


def load_depth_anything_checkpoint(net: nn.Module, path_or_state: Union[str, Mapping[str, torch.Tensor]],
                                   disp_heads_init: str = "random") -> List[str]:
    """Read an official Depth Anything ``.pth`` (or take a state dict) and load it into ``net`` strictly
    (``disp_heads_init``: :func:`load_depth_anything_state`)."""
    if isinstance(path_or_state, str):
        return load_depth_anything_state(net, load_checkpoint_file(path_or_state), path_or_state, disp_heads_init)
    return load_depth_anything_state(net, path_or_state, disp_heads_init=disp_heads_init)
