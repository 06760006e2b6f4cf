"""Device-dependent execution choices in one place: mixed precision, host-to-device copies, torch.compile and
the options a device cannot run.

- ``autocast(device, enabled)``: bf16 autocast for the networks with ``--amp``, on every device (CUDA and the
  CPU: bf16 matrix units where the CPU has them); the losses and the geometry switch it off again
  (``endoufm.training.step.compute_losses``) and run in fp32;
- ``pin_memory(device)`` / ``move_to(inputs, device)``: pinned DataLoader buffers and non-blocking copies only
  for a CUDA device (elsewhere they buy nothing);
- ``compile_networks(nets, opts)``: ``--compile`` (``torch.compile`` of every network, in place, so names,
  parameters and checkpoints stay those of the eager modules);
- ``check_execution_options(opts, device, training)``: one-line ``OptionsError`` for a combination the device
  cannot run (``--sam_attention flex`` where a backward is needed on the CPU).
"""

from __future__ import annotations

import argparse
import contextlib
import platform
from typing import Any, Dict

import torch
from torch import nn

from .options import OptionsError

__all__ = ["AMP_DTYPE", "autocast", "autocast_disabled", "pin_memory", "move_to", "compile_networks",
           "check_execution_options", "versions", "cpu_model"]

AMP_DTYPE = torch.bfloat16


def autocast(device: torch.device | str, enabled: bool):
    """``torch.autocast`` to bf16 on ``device``'s type when ``enabled`` (``--amp``), else a no-op context."""
    device_type = torch.device(device).type
    if not enabled or device_type == "meta":
        return contextlib.nullcontext()
    return torch.autocast(device_type, dtype=AMP_DTYPE, enabled=True)


def autocast_disabled(device: torch.device | str):
    """Autocast switched off on ``device``'s type (the fp32 losses and geometry inside an ``--amp`` step); a
    no-op context on the meta device, which has no autocast."""
    device_type = torch.device(device).type
    if device_type == "meta":
        return contextlib.nullcontext()
    return torch.autocast(device_type, enabled=False)


def pin_memory(device: torch.device | str) -> bool:
    """Whether DataLoader buffers should be pinned: only for a CUDA device."""
    return torch.device(device).type == "cuda"


def move_to(inputs: Dict[Any, Any], device: torch.device | str) -> Dict[Any, Any]:
    """Every tensor of a batch on ``device``; the copies are non-blocking only for a CUDA device (from the
    pinned buffers), plain copies elsewhere."""
    device = torch.device(device)
    non_blocking = device.type == "cuda"
    return {k: (v.to(device, non_blocking=non_blocking) if torch.is_tensor(v) else v) for k, v in inputs.items()}


def compile_networks(nets: Dict[str, nn.Module], opts: argparse.Namespace) -> None:
    """``--compile``: ``torch.compile`` every network in place (``nn.Module.compile``: the module keeps its
    parameters, attribute names and ``state_dict`` keys, so checkpoints are the same as without it), with the
    backend ``--compile_backend``. The blocked SAM attention (a hand-written autograd.Function) runs outside
    the compiled graphs (``torch.compiler.disable`` in ``sam_encoder``)."""
    if not getattr(opts, "compile", False):
        return
    for net in nets.values():
        net.compile(backend=opts.compile_backend, dynamic=False)


def check_execution_options(opts: argparse.Namespace, device: torch.device | str, training: bool = True) -> None:
    """Refuse, with one line naming the option, what ``device`` cannot run.

    ``--sam_attention flex`` needs FlexAttention's backward when the decomposition network trains; that
    backward exists only on CUDA, so training with it on the CPU is refused (its forward, as in evaluation
    or inference, runs on the CPU too).
    """
    device = torch.device(device)
    impl = getattr(opts, "sam_attention", "auto")
    if training and impl == "flex" and device.type == "cpu" and getattr(opts, "optimized", True):
        raise OptionsError("option --sam_attention flex: FlexAttention has no backward on the CPU, so it cannot "
                           "train there; use 'auto' (the blocked kernel on the CPU), 'blocked', 'fused' or 'plain'")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; ``platform.processor()`` elsewhere; "unknown")."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def versions(device: torch.device | str) -> Dict[str, Any]:
    """``device`` (its type), ``device_name``, ``torch_version`` and ``cuda_version`` (None without CUDA), for
    every benchmark JSON."""
    device = torch.device(device)
    if device.type == "cuda":
        name = torch.cuda.get_device_name(device)
    else:
        name = cpu_model()
    return {"device": device.type, "device_name": name, "torch_version": torch.__version__,
            "cuda_version": torch.version.cuda}
