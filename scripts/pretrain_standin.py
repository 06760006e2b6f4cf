#!/usr/bin/env python
"""Pretrain the stand-in foundation models shipped in ``pretrained/`` (docs/standin.md).

Renders source-domain views (``endoufm.datasets.source_domain``: a distant light or, in half the views, a lamp
beside the camera, hue-rotated textures, broad hills, cameras rolled any way, other focal lengths — unlike the
target scenes) and pretrains, seeded:

- ``standin_depth_anything_vit_standin.pth``: a Depth-Anything-shaped net (DINOv2 ViT + DPT + relative head)
  on GT disparity with Depth Anything's scale-and-shift-invariant loss (median / mean absolute deviation), in
  the official Depth Anything layout;
- ``standin_medsam_vit_standin.pth``: a MedSAM-shaped SAM ViT encoder (official SAM key names), pretrained
  under a decomposition decoder on the views' reflectance and shading;

and writes ``standin.json`` beside them (settings, source domain, log, seconds, SHA-256 of each file).

    python scripts/pretrain_standin.py --out pretrained --overwrite   # the shipped files (the defaults, 2 threads)
    python scripts/pretrain_standin.py --out /tmp/s --views 32 --depth_steps 5 --sam_steps 5   # a smoke run
"""

from __future__ import annotations

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

STANDIN_FILES = {"depth_anything": "standin_depth_anything_vit_standin.pth",
                 "medsam": "standin_medsam_vit_standin.pth"}


def parse_args(argv=None):
    from endoufm.options import new_parser

    p = new_parser(__doc__)
    p.add_argument("--out", required=True, help="folder for the two .pth files and standin.json")
    p.add_argument("--views", type=int, default=1000, help="source-domain training views")
    p.add_argument("--val_views", type=int, default=96, help="held-out source views (the logged val loss)")
    p.add_argument("--depth_steps", type=int, default=2700, help="steps of the Depth Anything stand-in")
    p.add_argument("--sam_steps", type=int, default=500, help="steps of the MedSAM stand-in")
    p.add_argument("--batch_size", type=int, default=8)
    p.add_argument("--learning_rate", type=float, default=5e-4, help="Adam, 5%% warm-up then cosine decay")
    p.add_argument("--depth_encoder", default="standin", help="ViT preset of the Depth Anything stand-in")
    p.add_argument("--sam_encoder", default="standin", help="SAM encoder preset of the MedSAM stand-in")
    p.add_argument("--baseline_size", type=int, default=112,
                   help="Depth Anything preprocessing's shorter side (evaluate_depth.py --baseline_size)")
    p.add_argument("--shift_free_weight", type=float, default=0.0,
                   help="weight of the zero-point term (disparity proportional to 1/depth: 0 = infinitely far, as "
                        "Depth Anything's sky makes it); 0 (the shipped files) = the depth loss alone "
                        "(docs/standin.md)")
    p.add_argument("--depth_loss", default="median_mad", choices=["least_squares", "median_mad"],
                   help="the Depth Anything stand-in's disparity loss: median_mad (the shipped files; Depth "
                        "Anything's eq. 1: prediction and GT each normalised by median and mean absolute "
                        "deviation) or least_squares (the previous release's: the prediction's least-squares "
                        "scale and shift, whose sign is free; docs/standin.md)")
    p.add_argument("--tilt_deg", type=float, nargs=2, default=[0.0, 55.0], metavar=("LOW", "HIGH"),
                   help="source cameras' tilt range, degrees (image top farther)")
    p.add_argument("--roll_deg", type=float, nargs=2, default=[-180.0, 180.0], metavar=("LOW", "HIGH"),
                   help="source cameras' roll about the optical axis, degrees (-180 180, the shipped files: the "
                        "tilt runs any way in the image; 0 0: image top always farther)")
    p.add_argument("--point_light_fraction", type=float, default=0.5,
                   help="share of source views lit by a lamp 5-30 mm beside the camera (inverse-square falloff, "
                        "no highlights) instead of a distant light; the shipped files: 0.5 (docs/standin.md)")
    p.add_argument("--depth_head_bias", default="pytorch", choices=["pytorch", "positive"],
                   help="how the last conv before the depth head's final ReLU starts: pytorch (PyTorch's draw; the "
                        "shipped files, seed 0) or positive (the same draw, its bias made non-negative). With "
                        "pytorch the output starts at 0 on nearly every pixel for most seeds and the build dies "
                        "(seeds 1 and 2: docs/standin.md, \"A head that starts dead\")")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num_threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--overwrite", action="store_true", help="replace existing stand-in files in --out")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    from endoufm.datasets.source_domain import SourceDomain
    from endoufm.errors import EndoUFMError  # torch after parsing: --help stays fast
    from endoufm.training.standin import StandinSettings, pretrain_standins

    existing = [n for n in STANDIN_FILES.values() if os.path.exists(os.path.join(args.out, n))]
    if existing and not args.overwrite:
        raise EndoUFMError(f"{args.out} already holds {', '.join(existing)}: give --overwrite to replace them")
    for name, value in (("--views", args.views), ("--val_views", args.val_views), ("--batch_size", args.batch_size)):
        if value < 1:
            raise EndoUFMError(f"option {name}: expected a positive number, got {value}")
    if args.shift_free_weight < 0:
        raise EndoUFMError(f"option --shift_free_weight: expected a weight >= 0, got {args.shift_free_weight}")
    if not 0.0 <= args.point_light_fraction <= 1.0:
        raise EndoUFMError(f"option --point_light_fraction: expected a share in [0, 1], got {args.point_light_fraction}")
    for name, (low, high) in (("--tilt_deg", args.tilt_deg), ("--roll_deg", args.roll_deg)):
        if low > high:
            raise EndoUFMError(f"option {name}: expected LOW <= HIGH, got {low} {high}")
    if not (0.0 <= args.tilt_deg[0] and args.tilt_deg[1] < 80.0):
        raise EndoUFMError(f"option --tilt_deg: expected a range within [0, 80), got {args.tilt_deg}")
    if args.views < args.batch_size:
        raise EndoUFMError(f"option --views: {args.views} views are fewer than --batch_size {args.batch_size}")
    settings = StandinSettings(
        depth_encoder=args.depth_encoder, sam_encoder=args.sam_encoder, views=args.views, val_views=args.val_views,
        depth_steps=args.depth_steps, sam_steps=args.sam_steps, batch_size=args.batch_size,
        learning_rate=args.learning_rate, baseline_size=args.baseline_size,
        shift_free_weight=args.shift_free_weight, depth_loss=args.depth_loss, seed=args.seed,
        num_threads=args.num_threads, depth_head_bias=args.depth_head_bias,
        domain=SourceDomain(tilt_deg=tuple(args.tilt_deg), roll_deg=tuple(args.roll_deg),
                            point_light_fraction=args.point_light_fraction))
    manifest = pretrain_standins(args.out, settings, STANDIN_FILES)
    for key, info in manifest["files"].items():
        print(f"{key}: {os.path.join(args.out, info['file'])} ({info['bytes'] / 1e6:.1f} MB, sha256 {info['sha256']})")
    print(f"done in {manifest['seconds']['total']:.0f} s; manifest {os.path.join(args.out, 'standin.json')}")
    return manifest


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
