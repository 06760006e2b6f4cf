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
    from endoufm.options import add_pose_pretraining_options, new_parser

    p = new_parser(__doc__)
    p.add_argument("--out", required=True, help="folder for the .pth file and standin_pose.json")
    add_pose_pretraining_options(p, steps=6000, loss="flow", eval_every=1000)
    p.add_argument("--learning_rate", type=float, default=1e-4, help="Adam, constant")
    p.add_argument("--overwrite", action="store_true", help="replace an existing pose stand-in in --out")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    from endoufm.errors import EndoUFMError  # torch after parsing: --help stays fast
    from endoufm.options import check_pose_pretraining_options

    name = f"standin_pose_{args.pose_encoder}.pth"
    if os.path.exists(os.path.join(args.out, name)) and not args.overwrite:
        raise EndoUFMError(f"{args.out} already holds {name}: give --overwrite to replace it")
    check_pose_pretraining_options(args)
    if not args.learning_rate > 0:
        raise EndoUFMError(f"option --learning_rate: expected a positive number, got {args.learning_rate}")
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
