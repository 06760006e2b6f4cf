"""The benchmarks' inputs: a seeded random training batch and random values for all-zero parameters.

- ``random_batch``: a training batch keyed as docs/architecture.md (random frames, SCARED intrinsics, a
  blocky label map), reproducible from a seed;
- ``perturb_zero_init_``: random values for every all-zero parameter (SAM's relative-position tables, LoRA B,
  Res-DSC's last LayerNorm, ...): at initialisation these are zero and would hide a wrong fast path.
"""

from __future__ import annotations

import argparse
from typing import Any, Dict, List

import torch
import torch.nn.functional as F
from torch import nn

from endoufm.datasets.scared import SCARED_K

__all__ = ["random_batch", "perturb_zero_init_"]


def random_batch(opts: argparse.Namespace, batch_size: int, device: torch.device | str = "cpu",
                 seed: int = 0, num_labels: int = 24) -> Dict[Any, torch.Tensor]:
    """A training batch for ``endoufm.training.step.process_batch`` at ``opts.height × opts.width``.

    ``("color_aug", f, 0)`` and ``("color", f, 0)`` ``B×3×H×W`` uniform in [0, 1] for f in ``opts.frame_ids``;
    ``("K", 0)``/``("inv_K", 0)`` ``B×4×4`` (SCARED intrinsics in pixels); ``("mask", 0)`` ``B×H×W`` int64
    when ``opts.lambda_mes > 0``: labels 0..num_labels-1 on an 8×10 grid of blocks (nearest upsampling).
    """
    g = torch.Generator().manual_seed(int(seed))
    H, W = int(opts.height), int(opts.width)
    batch: Dict[Any, torch.Tensor] = {}
    for f in opts.frame_ids:
        img = torch.rand(batch_size, 3, H, W, generator=g)
        batch[("color_aug", f, 0)] = img
        batch[("color", f, 0)] = img
    K = torch.tensor(SCARED_K, dtype=torch.float32)
    K[0] *= W
    K[1] *= H
    batch[("K", 0)] = K.expand(batch_size, 4, 4).clone()
    batch[("inv_K", 0)] = torch.linalg.inv(K).expand(batch_size, 4, 4).clone()
    if opts.lambda_mes > 0:
        coarse = torch.randint(0, num_labels, (batch_size, 1, 8, 10), generator=g).float()
        batch[("mask", 0)] = F.interpolate(coarse, size=(H, W), mode="nearest")[:, 0].long()
    return {k: v.to(device) for k, v in batch.items()}


@torch.no_grad()
def perturb_zero_init_(nets: Dict[str, nn.Module] | nn.Module, seed: int = 0, std: float = 0.05) -> List[str]:
    """Set every floating-point parameter that is exactly zero everywhere to ``N(0, std²)`` (seeded).

    Covers SAM's relative-position tables, LoRA/RVLoRA/DV-LoRA ``lora_B``, VeRA ``vec_b``, Res-DSC's
    zero-initialised last LayerNorm and zero biases. Returns the names changed (``net.param``), in order.
    """
    items = nets.items() if isinstance(nets, dict) else [("", nets)]
    g = torch.Generator().manual_seed(int(seed))
    changed: List[str] = []
    for net_name, net in items:
        for name, p in net.named_parameters():
            if p.is_floating_point() and p.numel() > 0 and not bool(p.detach().ne(0).any()):
                p.copy_((torch.randn(p.shape, generator=g) * std).to(p.dtype))
                changed.append(f"{net_name}.{name}" if net_name else name)
    return changed
