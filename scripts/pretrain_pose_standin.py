#!/usr/bin/env python
"""Pretrain the pose stand-in shipped in ``pretrained/`` (docs/standin.md, "The pose stand-in").

Renders source-domain view pairs (``endoufm.datasets.source_pairs``: the stand-ins' surfaces, textures, light and
cameras, unlike the targets; the second camera moved 1-4 mm and turned 0-2.5 degrees) and trains the whole pose
network (``PoseNet``, the config's preset and output factor) with supervision on their true relative motion,
seeded (``endoufm.training.pose_standin``: by default the pixel motion it makes under the first view's true
depth). Writes ``standin_pose_<preset>.pth`` in the ``weights_N/pose.pth`` layout, which ``--pose_ckpt`` loads
strictly, and ``standin_pose.json`` beside it (settings, held-out log, seconds, SHA-256)::

    python scripts/pretrain_pose_standin.py --out pretrained --overwrite     # the shipped file (defaults, 2 threads)
    python scripts/pretrain_pose_standin.py --out /tmp/p --pairs 16 --steps 5 --eval_every 5   # a smoke run
"""

from __future__ import annotations

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


def parse_args(argv=None):
    from endoufm.options import new_parser

    p = new_parser(__doc__)
    p.add_argument("--out", required=True, help="folder for the .pth file and standin_pose.json")
    p.add_argument("--pairs", type=int, default=2000, help="source-domain pairs rendered (held-out ones included)")
    p.add_argument("--val_fraction", type=float, default=0.1, help="share of the pairs held out (the logged scores)")
    p.add_argument("--data_seed", type=int, default=0, help="seed of the rendered pairs")
    p.add_argument("--seed", type=int, default=0, help="seed of the pose net's initialisation and the batches")
    p.add_argument("--steps", type=int, default=6000)
    p.add_argument("--batch_size", type=int, default=8)
    p.add_argument("--learning_rate", type=float, default=1e-4, help="Adam, constant")
    p.add_argument("--pose_encoder", default="tiny", help="PoseNet preset (configs/tiny_standin.yaml: tiny)")
    p.add_argument("--pose_output_scale", type=float, default=0.01,
                   help="the pose decoder's output factor (configs/tiny_standin.yaml: 0.01)")
    p.add_argument("--translation_scale", type=float, default=0.003,
                   help="the true translation and depth (mm) are taken times this (about the units of the stand-in "
                        "depth network's first depth)")
    p.add_argument("--loss", choices=["flow", "motion"], default="flow",
                   help="flow: the pixel motion the pose makes under the first view's true depth against the true "
                        "one's; motion: direction, length and axis-angle terms")
    p.add_argument("--rotation_weight", type=float, default=1.0, help="--loss motion: the rotation term's weight")
    p.add_argument("--flow_points", type=int, default=256, help="--loss flow: pixels per pair (valid depth)")
    p.add_argument("--eval_every", type=int, default=1000, help="held-out scores every N steps (the log)")
    p.add_argument("--num_threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--overwrite", action="store_true", help="replace an existing pose stand-in in --out")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    from endoufm.errors import EndoUFMError  # torch after parsing: --help stays fast

    name = f"standin_pose_{args.pose_encoder}.pth"
    if os.path.exists(os.path.join(args.out, name)) and not args.overwrite:
        raise EndoUFMError(f"{args.out} already holds {name}: give --overwrite to replace it")
    for option, value in (("--pairs", args.pairs), ("--steps", args.steps), ("--batch_size", args.batch_size),
                          ("--eval_every", args.eval_every), ("--flow_points", args.flow_points)):
        if value < 1:
            raise EndoUFMError(f"option {option}: expected a positive number, got {value}")
    n_val = int(args.pairs * args.val_fraction)
    if n_val < 1 or args.pairs - n_val < 1:
        raise EndoUFMError(f"option --val_fraction: {args.val_fraction} of --pairs {args.pairs} leaves no held-out "
                           "or no training pair")
    if not args.learning_rate > 0 or not args.translation_scale > 0:
        raise EndoUFMError("options --learning_rate and --translation_scale: expected positive numbers")
    from endoufm.networks.pose import POSE_PRESETS

    if args.pose_encoder not in POSE_PRESETS:
        raise EndoUFMError(f"option --pose_encoder: {args.pose_encoder!r} is not one of {sorted(POSE_PRESETS)}")

    from endoufm.datasets.source_domain import SourceDomain
    from endoufm.datasets.source_pairs import SourceMotion, render_source_pairs
    from endoufm.training.pose_standin import PoseStandinSettings, pretrain_pose_standin, scores_line

    settings = PoseStandinSettings(**{k: v for k, v in vars(args).items() if k not in ("out", "overwrite")})
    pairs = render_source_pairs(SourceDomain(), SourceMotion(), args.pairs, args.data_seed)
    print(f"rendered {len(pairs)} source-domain pairs in {pairs.seconds:.0f} s", flush=True)
    manifest = pretrain_pose_standin(args.out, name, settings, pairs,
                                     lambda row: print(scores_line(row), flush=True))
    info = manifest["file"]
    print(f"pose: {os.path.join(args.out, info['file'])} ({info['bytes'] / 1e6:.2f} MB, sha256 {info['sha256']})")
    print(f"done in {manifest['seconds']['render'] + manifest['seconds']['train']:.0f} s; manifest "
          f"{os.path.join(args.out, 'standin_pose.json')}")
    return manifest


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
