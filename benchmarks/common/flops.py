"""FLOPs: of one call (``count_flops``) and of one whole training step (``step_flops``), on the meta device.

Counted with ``torch.utils.flop_counter.FlopCounterMode``: matmuls, convolutions and attention, 2 per
multiply-add; elementwise ops, norms and pooling are not counted.
"""

from __future__ import annotations

import argparse
from typing import Any, Callable, Dict, Tuple

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from endoufm.networks.build import build_networks

__all__ = ["count_flops", "step_flops"]


def count_flops(fn: Callable[[], Any]) -> int:
    """FLOPs of the matmul/convolution/attention ops ``fn()`` dispatches (FlopCounterMode's registry: 2 per
    multiply-add; elementwise ops, norms and pooling are not counted). Works on meta tensors."""
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return int(counter.get_total_flops())


def _first_graph_block(encoder: nn.Module) -> int:
    """Index of the first SAM block with a parameter that requires grad (len(blocks) when none)."""
    for i, blk in enumerate(encoder.blocks):
        if any(p.requires_grad for p in blk.parameters()):
            return i
    return len(encoder.blocks)


def _forward_backward_flops(run: Callable[[], Any]) -> Tuple[int, int]:
    """(forward FLOPs, backward FLOPs) of ``run()`` and the backward of the sum of its outputs."""
    fwd = count_flops(run)

    def both() -> None:
        out = run()
        tensors = out.values() if isinstance(out, dict) else out
        sum(t.float().sum() for t in tensors).backward()

    return fwd, count_flops(both) - fwd


def step_flops(opts: argparse.Namespace, batch_size: int) -> Dict[str, Any]:
    """FLOPs of one training step of ``batch_size`` samples, counted on the meta device (no compute).

    Per sample a step runs the depth net once, the decomposition net on every frame, the pose net once per
    source frame and Φ_L once per source and scale (at full resolution); each network's forward and
    forward+backward FLOPs are counted at batch 1 with the inputs' ``requires_grad`` as in training
    (only Φ_L's input needs a gradient) and scaled (every network is linear in the batch). The losses'
    own ops (SSIM pooling, grid_sample, ...) are not matmuls/convolutions and are not counted.
    Also returned: the forward FLOPs of SAM's leading blocks that run outside the autograd graph.
    """
    nets = build_networks(opts)
    for net in nets.values():
        net.to("meta")
    H, W = int(opts.height), int(opts.width)
    image = torch.empty(1, 3, H, W, device="meta")
    fwd_bwd = _forward_backward_flops
    per_call = {
        "depth": fwd_bwd(lambda: nets["depth"](image)),
        "decomposition": fwd_bwd(lambda: nets["decomposition"](image)),
        "pose": fwd_bwd(lambda: nets["pose"](image, image)),
        "adjust": fwd_bwd(lambda: (nets["adjust"](torch.empty(1, 3, H, W, device="meta", requires_grad=True)),)),
    }
    n_frames, n_sources, n_scales = len(opts.frame_ids), len(opts.frame_ids) - 1, len(opts.scales)
    calls = {"depth": 1, "decomposition": n_frames, "pose": n_sources, "adjust": n_sources * n_scales}
    decomp = nets["decomposition"]
    first = _first_graph_block(decomp.encoder)
    frozen_prefix = 0
    if first > 0:
        sam_in = decomp.sam_input(image)
        with torch.no_grad():
            frozen_prefix = count_flops(lambda: decomp.encoder(sam_in, block_indices=[first - 1]))
    forward = sum(per_call[k][0] * calls[k] for k in calls) * batch_size
    backward = sum(per_call[k][1] * calls[k] for k in calls) * batch_size
    frozen = frozen_prefix * n_frames * batch_size
    return {
        "batch_size": batch_size,
        "per_call_forward_flops": {k: v[0] for k, v in per_call.items()},
        "per_call_backward_flops": {k: v[1] for k, v in per_call.items()},
        "calls_per_sample": calls,
        "forward_flops": forward,
        "backward_flops": backward,
        "step_flops": forward + backward,
        "sam_frozen_prefix_blocks": first,
        "sam_frozen_prefix_forward_flops": frozen,
        # rule of thumb: backward ≈ 2 × forward for everything on the gradient path, 0 for the frozen prefix
        "step_flops_rule_of_thumb": forward + 2 * (forward - frozen),
    }
