#!/usr/bin/env python
"""How far can a config's trainable set move the depth network when it is told the answer? A capacity probe.

The depth network of ``--config`` (the stand-in loaded and frozen, the adapters, Res-DSC and heads training as
the config says) is fitted to the GT depth of the test split's own frames with the scale-invariant log loss
(Eigen et al.: mean(d²) − mean(d)², d = log pred − log GT on the valid GT pixels, the prediction upsampled
bilinearly with ``align_corners=False``), and the same frames' median-scaled AbsRel is printed every
``--eval_every`` steps. No photometric loss, no pose: it bounds what the self-supervised fine-tune could reach
on these frames with this trainable set; it fits the frames it scores. ``--held_out N`` leaves the split's last
``N`` frames (the latest in a sequence-ordered split) out of the fit and scores them apart: what the fit carries
to frames it has not seen.
docs/training.md, "What holds the lit fine-tune at 0.10", reports the runs::

    python benchmarks/supervised_ceiling.py --data $S --steps 300 --held_out 4 -- --config configs/tiny_standin.yaml \\
        --num_threads 2 [--depth_anything_ckpt FILE]

Everything after ``--`` is ``train.py``'s options (``--data_path`` and ``--eval_split`` default to ``--data``
and ``--data/splits``).
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from typing import List, Optional, Tuple

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


def scale_invariant_log_loss(pred_depth, gt_depth, valid):
    """Eigen's scale-invariant log error (λ = 1) on the valid pixels: ``pred_depth``, ``gt_depth`` B×1×H×W."""
    d = (pred_depth.clamp_min(1e-6).log() - gt_depth.clamp_min(1e-6).log())[valid]
    return (d ** 2).mean() - d.mean() ** 2


def parse(argv: List[str]):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="a SCARED-layout folder with splits/test_files.txt and GT")
    p.add_argument("--steps", type=int, default=300, help="optimiser steps")
    p.add_argument("--batch_size", type=int, default=4, help="frames per step")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam's learning rate")
    p.add_argument("--eval_every", type=int, default=50, help="score every N steps")
    p.add_argument("--seed", type=int, default=0, help="seeds the network's new tensors and the frame draws")
    p.add_argument("--held_out", type=int, default=0, help="the split's last N frames are scored, not fitted")
    p.add_argument("train_options", nargs=argparse.REMAINDER, help="-- then train.py's options")
    args = p.parse_args(argv)
    extra = [a for a in args.train_options if a != "--"]
    return args, extra


def main(argv=None) -> List[Tuple[float, Optional[float]]]:
    """Fit, printing the AbsRel every ``--eval_every`` steps; returns them (step 0 first) as (fitted frames,
    held-out frames or None)."""
    args, extra = parse(sys.argv[1:] if argv is None else argv)
    import numpy as np
    import torch
    import torch.nn.functional as F

    from endoufm.datasets import build_dataset
    from endoufm.evaluation.depth import DepthEvaluator, eval_protocol
    from endoufm.geometry import disp_to_depth
    from endoufm.io.npz_stream import NpzStreamReader
    from endoufm.networks.build import build_depth_net
    from endoufm.options import apply_num_threads, parse_options

    gt_file = os.path.join(args.data, "splits", "gt_depths.npz")
    if not os.path.isfile(gt_file):
        raise SystemExit(f"supervised_ceiling: no GT depths at {gt_file} (scripts/export_gt_depth.py writes them)")
    opts = parse_options(["--data_path", args.data, "--eval_split", os.path.join(args.data, "splits"), *extra])
    apply_num_threads(opts)
    torch.manual_seed(args.seed)
    net = build_depth_net(opts)
    dataset = build_dataset(opts, "test", is_train=False, frame_ids=[0], check_depth=False)
    images = torch.stack([dataset[i][("color", 0, 0)] for i in range(len(dataset))])
    with warnings.catch_warnings():  # a compressed .npz reads in order, as here
        warnings.filterwarnings("ignore", message=".*compressed .npz")
        gt_np = NpzStreamReader(gt_file, key="data")
        gts = [np.asarray(gt_np[i], np.float32) for i in range(len(gt_np))]
    if len(gts) != len(images):
        raise SystemExit(f"supervised_ceiling: {gt_file} holds {len(gts)} GT frames, the test split {len(images)}")
    protocol = eval_protocol(opts.dataset)
    gt = torch.from_numpy(np.stack(gts))[:, None]
    valid = (gt > protocol.min_depth) & (gt < protocol.max_depth)

    if not 0 <= args.held_out < len(images):
        raise SystemExit(f"supervised_ceiling: --held_out {args.held_out}: the split has {len(images)} frames")
    fitted = torch.arange(len(images) - args.held_out)

    def disparity(x):  # the finest scaled disparity, B×1×h×w
        return disp_to_depth(net(x, scales=(0,))[("disp", 0)], opts.min_depth, opts.max_depth)[0]

    def frames_abs_rel(indices) -> float:
        evaluator = DepthEvaluator(protocol, "median")
        for i in indices:
            evaluator.add(disparity(images[i:i + 1])[0, 0].numpy(), gts[i], i)
        return float(evaluator.finish().summary()["abs_rel"])

    def abs_rel() -> Tuple[float, Optional[float]]:
        net.eval()
        with torch.no_grad():
            scores = (frames_abs_rel(range(len(fitted))),
                      frames_abs_rel(range(len(fitted), len(images))) if args.held_out else None)
        net.train()
        return scores

    def line(scores) -> str:
        return f"AbsRel {scores[0]:.4f}" + (f" (held out: {scores[1]:.4f})" if scores[1] is not None else "")

    params = list(net.trainable_parameters())
    optimiser = torch.optim.Adam(params, lr=args.lr)
    generator = torch.Generator().manual_seed(args.seed)
    scores = [abs_rel()]
    print(f"{sum(p.numel() for p in params):,} trainable; step 0: {line(scores[0])}", flush=True)
    for step in range(1, args.steps + 1):
        pick = fitted[torch.randperm(len(fitted), generator=generator)[:args.batch_size]]
        depth = F.interpolate(1.0 / disparity(images[pick]), size=gt.shape[-2:], mode="bilinear", align_corners=False)
        loss = scale_invariant_log_loss(depth, gt[pick], valid[pick])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if step % args.eval_every == 0 or step == args.steps:
            scores.append(abs_rel())
            print(f"step {step}: loss {loss.item():.5f}, {line(scores[-1])}", flush=True)
    return scores


if __name__ == "__main__":
    main()
