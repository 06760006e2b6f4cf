"""Strict state-dict loading shared by every official-checkpoint loader."""

from __future__ import annotations

import os
from typing import Dict, Iterable, Mapping, Optional

import torch
from torch import nn

from ...errors import CheckpointError, CheckpointNotFoundError


class CheckpointKeyError(CheckpointError):
    """A checkpoint does not fit a module: lists missing, unexpected and mis-shaped keys."""


def _preview(keys: Iterable[str], limit: int = 20) -> str:
    keys = sorted(keys)
    head = ", ".join(keys[:limit])
    return head + (f", ... ({len(keys) - limit} more)" if len(keys) > limit else "")


def load_checkpoint_file(path: str) -> Dict[str, torch.Tensor]:
    """Read a ``.pth``/``.pt`` file on the CPU and return its state dict.

    Accepts a bare state dict or one wrapped under ``"model"``/``"state_dict"`` (common release formats).
    """
    if not os.path.isfile(path):
        raise CheckpointNotFoundError(f"checkpoint not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - re-raised with the file name (never torch's weights_only advice)
        kind = "empty or truncated" if isinstance(exc, EOFError) or "central directory" in str(exc) \
            else "not a PyTorch state dict of tensors"
        raise CheckpointKeyError(f"{path}: cannot be read as a PyTorch checkpoint ({kind}; "
                                 f"{type(exc).__name__})") from None
    if isinstance(obj, Mapping):
        for wrapper in ("model", "state_dict"):
            if wrapper in obj and isinstance(obj[wrapper], Mapping) and not any(
                    isinstance(v, torch.Tensor) for v in obj.values()):
                obj = obj[wrapper]
                break
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise CheckpointKeyError(f"{path}: expected a state dict of tensors")
    return dict(obj)


def load_strict(module: nn.Module, state: Mapping[str, torch.Tensor], source: str,
                ignore_missing: Optional[Iterable[str]] = None) -> None:
    """``module.load_state_dict(state)`` that fails with every missing, unexpected and mis-shaped key.

    ``ignore_missing``: exact parameter names of ``module`` that a checkpoint is known not to hold (for
    instance newly added heads); anything else missing is an error. ``source`` names the file in messages.
    """
    own = module.state_dict()
    ignore = set(ignore_missing or ())
    missing = [k for k in own if k not in state and k not in ignore]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
              for k in state if k in own and tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or shapes:
        parts = [f"{source} does not fit {type(module).__name__}:"]
        if missing:
            parts.append(f"  missing keys ({len(missing)}): {_preview(missing)}")
        if unexpected:
            parts.append(f"  unexpected keys ({len(unexpected)}): {_preview(unexpected)}")
        if shapes:
            parts.append(f"  shape mismatches ({len(shapes)}): " + "; ".join(shapes[:10]))
        raise CheckpointKeyError("\n".join(parts))
    result = module.load_state_dict(dict(state), strict=False)
    # everything was checked above; what remains missing is exactly the ignored set
    assert not result.unexpected_keys and set(result.missing_keys) <= ignore
