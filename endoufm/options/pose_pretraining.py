"""The options of supervised pose training on source-domain pairs, shared by ``scripts/pretrain_pose_standin.py``
(the shipped pose stand-in) and ``benchmarks/pose_supervised.py`` (the same training at several learning rates):
defined once here, with the one check of their values (docs/standin.md, "The pose stand-in").
"""

from __future__ import annotations

import argparse

from .checks import OptionsError

__all__ = ["add_pose_pretraining_options", "check_pose_pretraining_options"]


def add_pose_pretraining_options(p: argparse.ArgumentParser, steps: int, loss: str, eval_every: int) -> None:
    """The pairs, the seeds, the pose net, the loss and its units; the learning rate(s) and the outputs are the
    command's own. ``steps``, ``loss`` and ``eval_every`` are the command's defaults."""
    p.add_argument("--pairs", type=int, default=2000, help="source-domain pairs rendered (held-out ones included)")
    p.add_argument("--val_fraction", type=float, default=0.1, help="share of the pairs held out (the logged scores)")
    p.add_argument("--data_seed", type=int, default=0, help="seed of the rendered pairs")
    p.add_argument("--seed", type=int, default=0, help="seed of the pose net's initialisation and the batches")
    p.add_argument("--steps", type=int, default=steps)
    p.add_argument("--batch_size", type=int, default=8)
    p.add_argument("--pose_encoder", default="tiny", help="PoseNet preset (configs/tiny_standin.yaml: tiny)")
    p.add_argument("--pose_output_scale", type=float, default=0.01,
                   help="the pose decoder's output factor (configs/tiny_standin.yaml: 0.01)")
    p.add_argument("--translation_scale", type=float, default=0.003,
                   help="the true translation and depth (mm) are taken times this (about the units of the stand-in "
                        "depth network's first depth)")
    p.add_argument("--loss", choices=["flow", "motion"], default=loss,
                   help="flow: the pixel motion the pose makes under the first view's true depth against the true "
                        "one's; motion: direction, length and axis-angle terms")
    p.add_argument("--rotation_weight", type=float, default=1.0, help="--loss motion: the rotation term's weight")
    p.add_argument("--flow_points", type=int, default=256, help="--loss flow: pixels per pair (valid depth)")
    p.add_argument("--eval_every", type=int, default=eval_every, help="held-out scores every N steps (the log)")
    p.add_argument("--num_threads", type=int, default=2, help="torch CPU threads")


def check_pose_pretraining_options(args: argparse.Namespace) -> None:
    """Raise ``OptionsError`` naming the first of these options whose value cannot run."""
    for option in ("pairs", "steps", "batch_size", "eval_every", "flow_points"):
        if getattr(args, option) < 1:
            raise OptionsError(f"option --{option}: expected a positive number, got {getattr(args, option)}")
    n_val = int(args.pairs * args.val_fraction)
    if n_val < 1 or args.pairs - n_val < 1:
        raise OptionsError(f"option --val_fraction: {args.val_fraction} of --pairs {args.pairs} leaves no held-out "
                           "or no training pair")
    if not args.translation_scale > 0:
        raise OptionsError(f"option --translation_scale: expected a positive number, got {args.translation_scale}")
