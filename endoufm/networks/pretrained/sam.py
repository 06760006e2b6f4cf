"""SAM / MedSAM checkpoints (``sam_vit_b_*.pth``, ``medsam_vit_b.pth``) → ``SAMImageEncoder``, strictly.

The files are plain SAM state dicts: ``image_encoder.*`` (loaded, prefix removed), ``prompt_encoder.*`` and
``mask_decoder.*`` (ignored by name). Any other key, any missing encoder key and any shape mismatch is an
error listing them (``endoufm.networks.pretrained.common.load_strict``). The position embedding and the
relative-position tables are loaded at their pretraining sizes; the encoder resizes them on the fly.
An encoder that already carries adapters loads too: a checkpoint ``X.weight`` goes to the adapter's
``X.base.weight`` and the adapter's own tensors keep their initialisation.
"""

from __future__ import annotations

from typing import Dict, List, Mapping, Tuple, Union

import torch
from torch import nn

from ..adapters import Adapter
from .common import load_checkpoint_file, load_strict

__all__ = ["ENCODER_PREFIX", "IGNORED_PREFIXES", "split_sam_state", "load_sam_encoder"]

ENCODER_PREFIX = "image_encoder."
IGNORED_PREFIXES = ("prompt_encoder.", "mask_decoder.")


def split_sam_state(state: Mapping[str, torch.Tensor]) -> Tuple[Dict[str, torch.Tensor], List[str]]:
    """``(encoder state with the prefix removed, ignored prompt-encoder/mask-decoder keys)``.

    Keys with neither prefix are passed through under their own names, so that the strict load reports
    them as unexpected.
    """
    encoder: Dict[str, torch.Tensor] = {}
    ignored: List[str] = []
    for key, value in state.items():
        if key.startswith(ENCODER_PREFIX):
            encoder[key[len(ENCODER_PREFIX):]] = value
        elif key.startswith(IGNORED_PREFIXES):
            ignored.append(key)
        else:
            encoder[key] = value
    return encoder, ignored


def _adapter_remap(module: nn.Module, state: Dict[str, torch.Tensor]) -> Tuple[Dict[str, torch.Tensor], List[str]]:
    """Move ``X.weight``/``X.bias`` to ``X.base.*`` for every adapter ``X`` of ``module``; list the
    adapter-own keys (A, B, vectors, …) that the checkpoint cannot hold."""
    own = module.state_dict()
    remapped = dict(state)
    adapter_own: List[str] = []
    for name, sub in module.named_modules():
        if not isinstance(sub, Adapter):
            continue
        prefix = name + "."
        for suffix in ("weight", "bias"):
            if prefix + suffix in remapped:
                remapped[prefix + "base." + suffix] = remapped.pop(prefix + suffix)
        adapter_own += [k for k in own if k.startswith(prefix) and not k.startswith(prefix + "base.")]
    return remapped, adapter_own


def load_sam_encoder(encoder: nn.Module, checkpoint: Union[str, Mapping[str, torch.Tensor]],
                     source: str = "") -> List[str]:
    """Load a SAM/MedSAM checkpoint (file path or state dict) into a ``SAMImageEncoder``.

    Returns the ignored keys (prompt encoder, mask decoder). Raises ``CheckpointKeyError`` naming every
    missing, unexpected or mis-shaped key.
    """
    if isinstance(checkpoint, str):
        source = source or checkpoint
        checkpoint = load_checkpoint_file(checkpoint)
    source = source or "SAM state dict"
    encoder_state, ignored = split_sam_state(checkpoint)
    encoder_state, adapter_own = _adapter_remap(encoder, encoder_state)
    load_strict(encoder, encoder_state, source, ignore_missing=adapter_own)
    return ignored
