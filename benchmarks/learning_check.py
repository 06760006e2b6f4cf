#!/usr/bin/env python
"""Does the tiny EndoUFM measurably learn, and does it keep what it learned? A pass/fail benchmark.

Two recipes (``--recipe``): ``standin`` (default; the paper's regime: ``configs/tiny_standin.yaml`` on the shipped
stand-in foundation models, docs/standin.md) and ``random`` (``configs/tiny.yaml`` with the whole random tiny
ViT trained at lr 3e-4, the previous releases' demo). Two modes:

- no ``--data``: the README's demo (``scripts/demo.py --recipe R``: render the synthetic data → training →
  ``evaluate_depth.py``);
- ``--data PATH``: train the recipe on an existing SCARED-layout dataset with its splits (``PATH/splits`` or
  ``--splits DIR``: ``train_files.txt``, ``val_files.txt``, ``test_files.txt`` and ``gt_depths.npz``), e.g.
  ``../shared/data/scenes/lit_seed11``.

Both save ``weights_N`` after every epoch and evaluate every one of them (median-scaled AbsRel on the test
split), so a run that learns and then degrades shows it; with ``--data`` also the run's start (its depth network
before the first step, ``start_depth_net``; ``abs_rel_start``, not part of the verdict). Options after ``--`` go
to ``train.py`` (e.g. ``-- --loss_variant monodepth2`` for the photometric control, ``--learning_rate 1e-4``)::

    python benchmarks/learning_check.py [--steps 450] [--max_ratio 0.8] [--output_json FILE]
    python benchmarks/learning_check.py --data ../shared/data/scenes/lit_seed11 --steps 500 -- --lambda_mes 0
    # the recipe that keeps its depth there (docs/training.md, "Learning that lasts"):
    python benchmarks/learning_check.py --data ../shared/data/scenes/lit_seed11 --steps 800 -- --lambda_mes 0 \\
        --lr_milestones 20 --lambda_gc 0.1 --gc_start_epoch 20
    python benchmarks/learning_check.py --eval_run runs/NAME --data ../shared/data/scenes/lit_seed11  # no training

Verdict: with ``--data``, the last epoch's AbsRel ≤ ``max_ratio`` × the reference AbsRel and ≤ (1 + ``max_drop``) ×
the best epoch's, the reference being the zero-shot stand-in's (median scaling; ``standin``, max_ratio 0.85 by
default, and the zero-shot itself ≤ ``zero_shot_ratio`` × the constant-depth AbsRel) or a constant depth map's
(``random``, 0.8); in the demo mode, the demo's own verdict. Exit status 1 on failure. Heavy (minutes to an
hour on 2 CPU cores): a benchmark, not a unit test.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from typing import Dict, List, Optional

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.io.atomic import write_json  # noqa: E402
from endoufm.options import (  # noqa: E402
    EVAL_DEPTH_GROUPS,
    add_evaluate_depth_options,
    load_options,
    new_parser,
    parse_options,
    unify_booleans,
)
from endoufm.training.run_folder import WEIGHTS_LAST, RunFolder, epoch_folders, weights_folders  # noqa: E402

RECIPES = {
    # the paper's regime on the shipped stand-ins (docs/standin.md)
    "standin": ["--config", "configs/tiny_standin.yaml"],
    # the random-weight tiny ViT, trained whole (scripts/demo.py --recipe random, docs/training.md)
    "random": ["--config", "configs/tiny.yaml", "--train_depth_encoder", "true", "--train_dpt", "true",
               "--learning_rate", "3e-4"],
}
DEFAULT_MAX_RATIO = {"standin": 0.85, "random": 0.8}


def evaluate_folders(models_dir: str, data_path: Optional[str], eval_split: Optional[str],
                     names: Optional[List[str]] = None) -> Dict[str, Dict[str, float]]:
    """Median-scaled depth metrics of each weights folder (``evaluate_depth.py`` in-process)."""
    from endoufm.evaluation.run_depth import run_depth_evaluation  # --help: no torch

    results = {}
    for name in names or weights_folders(models_dir):
        argv = ["--load_weights_folder", os.path.join(models_dir, name), "--num_threads", "1"]
        if data_path:
            argv += ["--data_path", data_path]
        if eval_split:
            argv += ["--eval_split", eval_split]
        cli = parse_options(argv, groups=EVAL_DEPTH_GROUPS, extra=add_evaluate_depth_options)
        with contextlib.redirect_stdout(io.StringIO()):
            results[name] = run_depth_evaluation(cli)
        print(f"  {name}: AbsRel {results[name]['abs_rel']:.4f}", flush=True)
    return results


def run_depth_anything_ckpt(run_dir: str) -> Optional[str]:
    """The Depth Anything checkpoint the run was trained from (its ``opts.json``), or None (none recorded):
    the zero-shot reference of a run with ``-- --depth_anything_ckpt FILE`` is that file's, not the config's."""
    if not os.path.isfile(RunFolder(run_dir).opts_json):
        return None
    return load_options(run_dir).depth_anything_ckpt or None


def start_depth_net(run_dir: str):
    """The run's depth network before its first step: ``starting_networks`` of its ``opts.json``, as the
    Trainer starts (the depth net is the first it draws; ``--load_weights_folder``'s depth.pth when the run
    started from one)."""
    from endoufm.checkpoints import initial_networks, starting_networks  # --help: no torch

    opts = load_options(run_dir)
    return opts, starting_networks(opts, ("depth",), initial_networks(opts, report=False))["depth"]


def start_abs_rel(run_dir: str, data_path: str, eval_split: str) -> Dict[str, float]:
    """The depth metrics of ``start_depth_net``, written to a temporary ``weights_init`` and evaluated as the
    epochs are. With ``--disp_heads_init depth_anything`` this is the stand-in's reading through the fine-tune's
    own depth path; with new heads, what the untrained heads give."""
    import tempfile

    from endoufm.checkpoints import save_networks  # --help: no torch
    from endoufm.training.run_folder import WEIGHTS_INIT

    opts, net = start_depth_net(run_dir)
    with tempfile.TemporaryDirectory() as tmp:
        save_networks(os.path.join(tmp, WEIGHTS_INIT), {"depth": net}, opts)
        return evaluate_folders(tmp, data_path, eval_split, [WEIGHTS_INIT])[WEIGHTS_INIT]


def zero_shot_options(config: str, data_path: str, eval_split: str, alignment: str,
                      checkpoint: Optional[str] = None):
    """``evaluate_depth.py``'s options for the zero-shot stand-in of ``config`` (``demo.zero_shot_argv``), with
    ``checkpoint`` in place of the config's Depth Anything file when given."""
    from scripts import demo  # the zero-shot stand-in's command (demo.zero_shot_argv)

    extra = ["--num_threads", "1"] + (["--depth_anything_ckpt", checkpoint] if checkpoint else [])
    argv = demo.zero_shot_argv(config, data_path, eval_split, alignment, extra)
    return parse_options(argv, groups=EVAL_DEPTH_GROUPS, extra=add_evaluate_depth_options)


def zero_shot(config: str, data_path: str, eval_split: str, alignment: str,
              checkpoint: Optional[str] = None) -> Dict[str, float]:
    """The zero-shot Depth Anything stand-in (``zero_shot_options``; ``evaluate_depth.py --baseline
    depth_anything``, in-process) on the test split."""
    from endoufm.evaluation.run_depth import run_depth_evaluation  # --help: no torch

    cli = zero_shot_options(config, data_path, eval_split, alignment, checkpoint)
    with contextlib.redirect_stdout(io.StringIO()):
        return run_depth_evaluation(cli)


def epoch_table(results: Dict[str, Dict[str, float]]) -> str:
    """A markdown table epoch → AbsRel (weights_init as 'init', weights_last as 'last')."""
    heads = [n.replace("weights_", "") for n in results]
    cells = [f"{r['abs_rel']:.3f}" for r in results.values()]
    return "| epoch | " + " | ".join(heads) + " |\n|" + "---|" * (len(heads) + 1) + "\n| AbsRel | " + \
        " | ".join(cells) + " |"


def parse_args(argv):
    """(parser, args, the options after ``--`` for train.py)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    train_extra: List[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, train_extra = argv[:cut], argv[cut + 1:]
    p = new_parser(__doc__)
    p.add_argument("--recipe", default="standin", choices=sorted(RECIPES),
                   help="standin: configs/tiny_standin.yaml on the shipped stand-ins; random: configs/tiny.yaml, "
                        "the whole random depth network trained")
    p.add_argument("--steps", type=int, default=None, help="training steps (default: the demo's)")
    p.add_argument("--max_ratio", type=float, default=None,
                   help="--data: pass when the last AbsRel <= max_ratio x the reference: the zero-shot stand-in "
                        "(standin, default 0.85) or a constant depth map (random, default 0.8)")
    p.add_argument("--zero_shot_ratio", type=float, default=0.8,
                   help="--data, standin: the zero-shot AbsRel must also be <= this x the constant-depth AbsRel")
    p.add_argument("--max_drop", type=float, default=0.1,
                   help="--data: pass only when the last AbsRel <= (1 + max_drop) x the best epoch's")
    p.add_argument("--data", default=None,
                   help="train and evaluate on this SCARED-layout dataset (AF layout) instead of the demo's data")
    p.add_argument("--splits", default=None, help="--data: split folder (default DATA/splits)")
    p.add_argument("--model_name", default="learning_check", help="--data: run folder name under OUT/runs")
    p.add_argument("--eval_run", default=None,
                   help="--data: evaluate the weights_N of this existing run folder; no training")
    p.add_argument("--out", default="demo", help="folder for the data (demo mode) and the runs")
    p.add_argument("--fresh", action="store_true", help="demo: re-render the data and retrain from scratch")
    p.add_argument("--output_json", default=None, help="write the numbers and the verdict here")
    args = unify_booleans(p).parse_args(argv)
    if args.max_ratio is None:
        args.max_ratio = DEFAULT_MAX_RATIO[args.recipe]
    return p, args, train_extra


def check_demo(p, args, train_extra: List[str]) -> dict:
    """The demo mode: run ``scripts/demo.py``, evaluate every epoch, trained vs untrained AbsRel."""
    if args.eval_run:
        p.error("--eval_run needs --data")
    from scripts import demo  # the demo (it loads torch): not at --help

    demo_args = ["--recipe", args.recipe, "--out", args.out] + (["--fresh"] if args.fresh else []) + \
        (["--steps", str(args.steps)] if args.steps else [])
    if train_extra:
        p.error("options after -- are for --data mode (the demo trains its own recipe)")
    summary = demo.main(demo_args)
    models = RunFolder(os.path.join(ROOT, args.out, "runs", demo.RECIPES[args.recipe]["model"])).models_dir
    per_epoch = evaluate_folders(models, None, None)
    verdict = summary["verdict"]
    summary.update(passed=bool(verdict["passed"]), abs_rel_per_epoch={k: v["abs_rel"] for k, v in per_epoch.items()})
    print(epoch_table(per_epoch))
    print(demo.verdict_line(verdict))
    return summary


def train_on_data(args, data: str, splits: str, train_extra: List[str]) -> str:
    """The run folder: ``--eval_run``, else a fresh ``train.py`` run of the recipe on ``data``."""
    if args.eval_run:
        return os.path.abspath(args.eval_run)
    runs = os.path.abspath(os.path.join(ROOT, args.out, "runs"))
    cmd = [sys.executable, "train.py", *RECIPES[args.recipe], "--dataset", "scared", "--layout", "af", "--data_path", data,
           "--split", splits, "--eval_split", splits, "--log_dir", runs, "--model_name", args.model_name,
           "--max_steps", str(args.steps or 450), "--num_epochs", "100000", *(
               ["--lr_milestones"] if args.recipe == "random" else []),
           "--save_frequency", "1", *train_extra]
    print("$ " + " ".join(cmd), flush=True)
    if subprocess.run(cmd, cwd=ROOT).returncode:
        raise SystemExit("learning_check: training failed")
    return os.path.join(runs, args.model_name)


def check_data(args, train_extra: List[str]) -> dict:
    """The ``--data`` mode: train (or ``--eval_run``), evaluate every epoch, last vs constant depth and best."""
    data = os.path.abspath(args.data)
    splits = os.path.abspath(args.splits or os.path.join(data, "splits"))
    gt_file = os.path.join(splits, "gt_depths.npz")
    for need in ("train_files.txt", "val_files.txt", "test_files.txt", "gt_depths.npz"):
        if not os.path.isfile(os.path.join(splits, need)):
            raise SystemExit(f"learning_check: {os.path.join(splits, need)} not found (--data needs a split "
                             "folder with train/val/test_files.txt and gt_depths.npz)")
    run_dir = train_on_data(args, data, splits, train_extra)
    from endoufm.evaluation.run_depth import constant_depth_abs_rel  # --help: no torch

    constant = constant_depth_abs_rel(gt_file)
    print(f"constant depth: AbsRel {constant:.4f}; evaluating {run_dir}/models/weights_*", flush=True)
    reference, zero_shots, checkpoint = constant, {}, None
    if args.recipe == "standin":
        config = RECIPES["standin"][1]
        checkpoint = run_depth_anything_ckpt(run_dir)  # the stand-in the run was trained from
        zero_shots = {a: zero_shot(config, data, splits, a, checkpoint)["abs_rel"] for a in ("median", "lstsq")}
        reference = zero_shots["median"]
        which = checkpoint or "the config's file"
        print(f"zero-shot stand-in ({which}): AbsRel {zero_shots['median']:.4f} (median), {zero_shots['lstsq']:.4f} "
              f"(lstsq); {zero_shots['median'] / constant:.3f} x constant depth", flush=True)
    run = RunFolder(run_dir)
    print("the run's start (its depth network before the first step):", flush=True)
    start = start_abs_rel(run_dir, data, splits)["abs_rel"]
    per_epoch = evaluate_folders(run.models_dir, data, splits)
    epoch_names = [n for n in epoch_folders(run.models_dir) if n in per_epoch]  # in epoch order
    epochs = {k: per_epoch[k]["abs_rel"] for k in epoch_names}
    if not epochs:
        raise SystemExit(f"learning_check: no weights_N folder in {run_dir}/models (no epoch completed)")
    last = per_epoch.get(WEIGHTS_LAST, per_epoch[epoch_names[-1]])["abs_rel"]
    best_name = min(epochs, key=epochs.get)
    best = epochs[best_name]
    passed = last <= args.max_ratio * reference and last <= (1 + args.max_drop) * best
    if zero_shots:
        passed = passed and zero_shots["median"] <= args.zero_shot_ratio * constant
    summary = {"data": data, "run": run_dir, "recipe": args.recipe, "train_args": train_extra,
               "abs_rel_constant": constant, "abs_rel_zero_shot": zero_shots, "zero_shot_checkpoint": checkpoint,
               "abs_rel_reference": reference, "abs_rel_start": start,
               "abs_rel_per_epoch": {k: v["abs_rel"] for k, v in per_epoch.items()}, "abs_rel_last": last,
               "best_epoch": best_name, "abs_rel_best": best, "max_ratio": args.max_ratio,
               "max_drop": args.max_drop, "passed": bool(passed)}
    if os.path.isfile(run.best_json):
        with open(run.best_json) as f:
            summary["selected"] = json.load(f)
    print(epoch_table(per_epoch))
    what = "the zero-shot stand-in" if zero_shots else "constant depth"
    print(f"learning check: last AbsRel {last:.4f} vs {what} {reference:.4f} (ratio "
          f"{last / reference:.3f}, threshold {args.max_ratio}) and best epoch {best_name} {best:.4f} "
          f"(last/best {last / best:.3f}, threshold {1 + args.max_drop:.2f}): {'PASS' if passed else 'FAIL'}")
    return summary


def main(argv=None) -> int:
    p, args, train_extra = parse_args(argv)
    summary = check_demo(p, args, train_extra) if args.data is None else check_data(args, train_extra)
    if args.output_json:
        write_json(args.output_json, summary, indent=2)
    return 0 if summary["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
