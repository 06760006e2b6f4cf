#!/usr/bin/env python
"""Can the pose net learn to read the motion at all, and at which learning rate? Supervised, on source-domain pairs.

The demo's pose net is trained from scratch and predicts one translation for every pair (docs/training.md, "No
pose signal at the start"). This removes the self-supervision from the question: the pose net (``PoseNet``, the
config's preset and output factor) is trained on rendered source-domain view pairs with their true relative
motion (``endoufm.datasets.source_pairs``: other surfaces, textures, light and cameras than the demo's), one
run per learning rate from the same initialisation and the same batches, Adam as ``train.py``. A diagnostic, not
a test (docs/training.md, "The pose net at the demo's learning rate")::

    python benchmarks/pose_supervised.py --pairs 2000 --steps 2000 --learning_rates 1e-3 1e-4 \\
        --output_json pose_supervised.json --save_dir pose_supervised

The losses (``--loss motion``: direction, log length and axis-angle terms; ``--loss flow``: the pixel motion
under the first view's true depth), the units (``--translation_scale``) and the augmentation are
``endoufm.training.pose_standin``'s, which also makes the shipped pose stand-in
(``scripts/pretrain_pose_standin.py``: this training at one learning rate). Reported every ``--eval_every`` steps on the
held-out pairs (the first ``--val_fraction``), in evaluation mode: the median cosine of the predicted and the
true translation directions, the median rotation error (degrees) beside that of predicting no rotation, the
median flow error (pixels) beside that of predicting no motion, and the training loss. ``--pairs_cache F.npz``
keeps the rendered pairs for the next run; ``--save_dir`` keeps each learning rate's last pose net
(``pose_lr<LR>.pth``, ``PoseNet`` state dict).
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Dict, List

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.io.atomic import write_json  # noqa: E402


def parse_args(argv) -> argparse.Namespace:
    from endoufm.options import (
        OptionsError,
        add_pose_pretraining_options,
        check_pose_pretraining_options,
        new_parser,
    )

    p = new_parser(__doc__)
    add_pose_pretraining_options(p, steps=2000, loss="motion", eval_every=200)
    p.add_argument("--learning_rates", type=float, nargs="+", default=[1e-3, 1e-4])
    p.add_argument("--pairs_cache", default=None,
                   help="an .npz of the rendered pairs: read if it exists (same --pairs and --data_seed), else written")
    p.add_argument("--save_dir", default=None, help="keep each learning rate's last pose net here")
    p.add_argument("--output_json", default=None)
    args = p.parse_args(argv)
    try:
        check_pose_pretraining_options(args)
    except OptionsError as exc:
        p.error(str(exc))
    if min(args.learning_rates) <= 0:
        p.error("option --learning_rates: every value must be positive")
    return args


def train_one(args, lr: float, data: Dict) -> List[Dict[str, float]]:
    """One learning rate: the seeded pose net trained ``--steps`` steps (``train_pose_on_pairs``); the rows."""
    from endoufm.training.pose_standin import scores_line, train_pose_on_pairs
    from endoufm.training.standin import save_state

    net, rows = train_pose_on_pairs(data, args.steps, lr, args.batch_size, args.seed, args.pose_encoder,
                                    args.pose_output_scale, args.loss, args.rotation_weight, args.eval_every,
                                    lambda row: print(scores_line(row), flush=True))
    if args.save_dir:
        save_state(net.state_dict(), os.path.join(args.save_dir, f"pose_lr{lr:g}.pth"))
    return rows


def rendered_pairs(args):
    """The pairs of ``--pairs`` / ``--data_seed``: rendered (``source_pairs``), or read from ``--pairs_cache``."""
    import numpy as np

    from endoufm.datasets.source_domain import SourceDomain
    from endoufm.datasets.source_pairs import SourceMotion, SourcePairs, render_source_pairs

    cache = args.pairs_cache
    if cache and os.path.isfile(cache):
        z = np.load(cache)
        if [int(v) for v in z["meta"]] != [args.pairs, args.data_seed]:
            raise SystemExit(f"pose_supervised: {cache} holds pairs of --pairs {int(z['meta'][0])} --data_seed "
                             f"{int(z['meta'][1])}, not {args.pairs} / {args.data_seed} (remove it or name another)")
        return SourcePairs(z["first"], z["second"], z["motion"], z["K"], z["depth"], float(z["seconds"]))
    pairs = render_source_pairs(SourceDomain(), SourceMotion(), args.pairs, args.data_seed)
    print(f"rendered {len(pairs)} source-domain pairs in {pairs.seconds:.0f} s", flush=True)
    if cache:
        from endoufm.io.atomic import atomic_write

        with atomic_write(cache) as tmp:
            np.savez(tmp, first=pairs.first, second=pairs.second, motion=pairs.motion, K=pairs.K, depth=pairs.depth,
                     seconds=pairs.seconds, meta=np.array([args.pairs, args.data_seed]))
    return pairs


def load_pairs(args) -> Dict:
    """The pairs as tensors in the pose net's layout and the loss's units (``pose_standin.pairs_as_tensors``)."""
    from endoufm.training.pose_standin import pairs_as_tensors

    try:
        return pairs_as_tensors(rendered_pairs(args), args.flow_points, args.data_seed, args.translation_scale,
                                int(args.pairs * args.val_fraction))
    except ValueError as exc:
        raise SystemExit(f"pose_supervised: {exc}") from None


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import torch

    torch.set_num_threads(args.num_threads)
    data = load_pairs(args)
    rows = [row for lr in args.learning_rates for row in train_one(args, lr, data)]
    print("\n| learning rate | step | held-out direction cosine | rotation error (°) | no rotation (°) | "
          "flow error (px) | no motion (px) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['learning_rate']:g} | {r['step']} | {r['direction_cosine']:+.3f} | "
              f"{r['rotation_error_deg']:.2f} | {r['no_rotation_error_deg']:.2f} | {r['flow_error_px']:.2f} | "
              f"{r['no_motion_flow_px']:.2f} |")
    if args.output_json:
        settings = {k: v for k, v in vars(args).items() if k not in ("output_json", "save_dir", "pairs_cache")}
        write_json(args.output_json, {"settings": settings, "render_seconds": data["seconds"], "rows": rows},
                   indent=2)
    return 0


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
