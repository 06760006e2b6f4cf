#!/usr/bin/env python
"""The paper in miniature, end to end, on 2 CPU cores in about 4 minutes (docs/training.md, "The demo in the
paper's regime"):

1. render a small synthetic endoscopy dataset in SCARED's layout (``scripts/make_synthetic.py``), with its
   split files, depth GT (``gt_depths.npz``) and pose GT (``gt_poses_sequence1.npz``);
2. make label maps for the mask-guided smoothness (SLIC superpixels stand in for SAM automatic masks here,
   as no SAM checkpoint ships with the code; ``scripts/generate_masks.py --method slic``);
3. train ``configs/tiny_standin.yaml`` with ``train.py``: the paper's regime — the shipped stand-in foundation
   models of ``pretrained/`` (``scripts/pretrain_standin.py``, docs/standin.md: pretrained on a source domain
   unlike these frames) frozen; RVLoRA + Res-DSC + the disparity heads, the decomposition's adapters and
   heads and Φ_L training; the pose stand-in (``scripts/pretrain_pose_standin.py``) frozen, its translation
   alone the motion; the paper's losses with L_mes; two epochs of the data (78 steps), lr ×0.1 after the first;
4. evaluate depth (``evaluate_depth.py``) of the zero-shot Depth Anything stand-in (``--baseline
   depth_anything``; median scaling, and least-squares scale-and-shift), of the epoch the validation split
   selected (``models/best.json``, by the val frames' photometric error) and of the last weights, and pose
   (``evaluate_pose.py``) of the selected weights; print the numbers, each labelled, and the verdict (selected
   and last ≤ 0.85 × the zero-shot AbsRel with median scaling, the paper's protocol) beside the constant-depth
   level (a map with no relief: the stand-in's median-scaled zero-shot is above it, so read the check with
   it), and write ``<out>/summary.md`` (metrics tables, montages of a few frames, the trajectory plot): open
   it first.

``--recipe random`` runs the previous releases' demo instead: ``configs/tiny.yaml`` with random weights and
the whole depth network trained at lr 3e-4 (no pretrained features for adapters to adapt), compared with the
untrained weights (its learning check: last ≤ 0.8 × untrained).

    python scripts/demo.py [--steps N] [--out demo] [--fresh] [--num_threads 2] [--recipe standin|random]

Every step is the same command a user runs; they are printed as they run.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.io.atomic import write_json, write_text  # noqa: E402  (no torch: --help stays fast)
from endoufm.training.run_folder import best_weights_folder  # noqa: E402  (no torch either)

CONSTANT_LABEL = "constant depth (no relief: the no-learning level)"
STAGE_SECONDS: dict = {}
"""Wall-clock seconds of each stage of this demo run (``run(..., stage=...)``), in the order they ran."""


def run(cmd, quiet: bool = False, stage: str = "") -> None:
    print("$ " + " ".join(cmd), flush=True)
    started = time.time()
    out = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE if quiet else None,
                         stderr=subprocess.STDOUT if quiet else None, text=True)
    if out.returncode:
        if quiet and out.stdout:
            print(out.stdout[-4000:])
        raise SystemExit(f"demo: command failed ({out.returncode}): {' '.join(cmd)}")
    seconds = time.time() - started
    if stage:
        STAGE_SECONDS[stage] = round(STAGE_SECONDS.get(stage, 0.0) + seconds, 1)
    print(f"[demo] {stage or cmd[1]}: {seconds:.0f} s", flush=True)


RECIPES = {
    # the paper's regime on the shipped stand-ins (docs/standin.md), lr from the config; two epochs of the demo
    # data (39 steps each) with the paper's one x0.1 decay after the first, the epoch chosen by the val frames'
    # photometric error (docs/training.md, "The demo's schedule and selection": at a constant 1e-3 the depth
    # broke down by step 80, and the default criterion preferred the first epoch, on the data seeds they were
    # chosen on)
    # --baseline_size: the zero-shot stand-in's input, as it was pretrained (pretrained/standin.json)
    "standin": {"config": "configs/tiny_standin.yaml", "model": "tiny_standin", "steps": 78, "lr_milestones": [1],
                "selection_metric": "photometric", "extra": [], "baseline": ["--baseline_size", "112"]},
    # the previous releases' demo: random weights, so the whole depth network trains (docs/training.md)
    "random": {"config": "configs/tiny.yaml", "model": "tiny", "steps": 450, "lr_milestones": [7],
               "extra": ["--train_depth_encoder", "true", "--train_dpt", "true", "--learning_rate", "3e-4",
                         # reflection-padded disparity heads: no 1-3 px line along the image border
                         "--disp_head_padding", "reflect"]},
}
VERDICT_RATIO = {"standin": 0.85, "random": 0.8}
"""The learning check: standin: selected and last ≤ 0.85 × the zero-shot AbsRel (median scaling);
random: last ≤ 0.8 × the untrained weights' AbsRel."""


def parse_args(argv=None) -> argparse.Namespace:
    from endoufm.options import new_parser, unify_booleans

    p = new_parser(__doc__)
    p.add_argument("--out", default="demo", help="folder for the data and the run (under the repository)")
    p.add_argument("--recipe", default="standin", choices=sorted(RECIPES),
                   help="standin: configs/tiny_standin.yaml on the shipped stand-ins (the paper's regime); random: "
                        "configs/tiny.yaml, random weights, the whole depth network trained")
    p.add_argument("--steps", type=int, default=None, help="training steps (default: standin 78, random 450)")
    p.add_argument("--sequences", type=int, default=4, help="synthetic sequences (the last one is the test one)")
    p.add_argument("--frames", type=int, default=60, help="frames per synthetic sequence")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic data")
    p.add_argument("--fresh", action="store_true", help="delete an earlier demo folder first")
    p.add_argument("--summary_json", default=None, help="write the numbers to this JSON file")
    p.add_argument("--num_threads", type=int, default=0,
                   help="torch CPU threads of every step (train.py's --num_threads; 0 = torch's default)")
    p.add_argument("--lr_milestones", type=int, nargs="+", default=None,
                   help="train.py's --lr_milestones (default: 1 for standin, the decay after the first of its two "
                        "epochs; 7 for random, where at a constant 3e-4 the depth formed by epoch 6 and then "
                        "degraded, docs/training.md)")
    p.add_argument("--visualize_every", type=int, default=5,
                   help="pictures of every N-th test frame (evaluate_depth.py --visualize_every)")
    args = unify_booleans(p).parse_args(argv)
    recipe = RECIPES[args.recipe]
    args.steps = recipe["steps"] if args.steps is None else args.steps
    args.lr_milestones = recipe.get("lr_milestones") if args.lr_milestones is None else args.lr_milestones
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    out = os.path.abspath(os.path.join(ROOT, args.out) if not os.path.isabs(args.out) else args.out)
    if args.fresh and os.path.isdir(out):
        shutil.rmtree(out)
    start = time.time()
    data = make_data(args, out)
    threads = ["--num_threads", str(args.num_threads)] if args.num_threads > 0 else []
    recipe = RECIPES[args.recipe]
    split = os.path.join(data, "splits")
    common = ["--config", recipe["config"], "--data_path", data, "--split", split, "--eval_split", split,
              *recipe["extra"], *threads]
    run_dir, weights = train(args, out, common)
    selected = os.path.basename(best_weights_folder(run_dir))  # models/best.json: the val split's choice
    reference = ["zero_shot_median", "zero_shot_lstsq"] if args.recipe == "standin" else ["weights_init"]
    evaluated = reference + [selected] + (["weights_last"] if selected != "weights_last" else [])
    labels = {"weights_init": "untrained (seeded initialisation)",
              "zero_shot_median": "zero-shot Depth Anything stand-in (median scaling)",
              "zero_shot_lstsq": "zero-shot stand-in (scale and shift, least squares)",
              selected: f"selected on val ({selected}, models/best.json)", "weights_last": "last (after all steps)"}
    if selected == "weights_last":
        labels[selected] = "selected on val = last (weights_last)"
    results = {}
    for name in evaluated:
        if name.startswith("zero_shot_"):
            results[name] = evaluate_baseline(out, recipe["config"], data, name, threads)
        else:
            results[name] = evaluate_depth(args, out, weights.get(name, os.path.join(run_dir, "models", name)),
                                           name, threads)
    trajectory = os.path.join(out, "trajectory.png")
    pose = evaluate_pose(out, data, os.path.join(run_dir, "models", selected), selected, trajectory, threads)
    summary = summarize(args, results, pose, selected, start)
    from endoufm.evaluation.run_depth import constant_depth_abs_rel  # torch: after parsing

    summary["abs_rel_constant_depth"] = constant_depth_abs_rel(os.path.join(split, "gt_depths.npz"))
    md = write_summary(out, evaluated, labels, results, pose, selected, trajectory, args.steps, summary["seconds"],
                       recipe["config"], summary["verdict"], summary["abs_rel_constant_depth"])
    report(args, out, evaluated, labels, results, pose, selected, summary, md, trajectory)
    if args.summary_json:
        write_json(args.summary_json, summary, indent=2)
    return summary


def make_data(args: argparse.Namespace, out: str) -> str:
    """Stages 1 and 2: the synthetic dataset (unless already there) and its SLIC label maps; returns its folder."""
    data = os.path.join(out, "data")
    split = os.path.join(data, "splits")
    if not os.path.isfile(os.path.join(split, "gt_depths.npz")):
        run([sys.executable, "scripts/make_synthetic.py", "--out", data, "--num_sequences", str(args.sequences),
             "--frames", str(args.frames), "--seed", str(args.seed)], stage="1 synthetic data")
    run([sys.executable, "scripts/generate_masks.py", "--data_path", data, "--split", split, "--method", "slic",
         "--quiet"], stage="2 label maps")
    return data


def train(args: argparse.Namespace, out: str, common: list):
    """Stage 3: with ``--recipe random`` the untrained weights first (the Trainer's seeded initialisation, kept
    outside the run folder, which a rerun of the demo replaces); then ``train.py``. Returns (run folder,
    {"weights_init": its folder} or {})."""
    runs, model = os.path.join(out, "runs"), RECIPES[args.recipe]["model"]
    weights = {}
    if args.recipe == "random":
        # torch loads here, after the options are parsed (--help stays fast)
        from endoufm.checkpoints import NETWORK_NAMES, build_seeded, save_networks  # torch after parsing
        from endoufm.options import apply_num_threads, parse_options

        opts = parse_options(common + ["--log_dir", runs, "--model_name", model])
        apply_num_threads(opts)
        weights = {"weights_init": os.path.join(out, "weights_init")}
        save_networks(weights["weights_init"], build_seeded(opts, NETWORK_NAMES), opts)
    epochs = 1000  # --max_steps ends the run
    schedule = ["--lr_milestones", *map(str, args.lr_milestones)] if args.lr_milestones else []
    selection = RECIPES[args.recipe].get("selection_metric")
    schedule += ["--selection_metric", selection] if selection else []
    run([sys.executable, "train.py", *common, "--log_dir", runs, "--model_name", model, "--max_steps",
         str(args.steps), "--num_epochs", str(epochs), *schedule,
         "--overwrite"],  # a rerun starts afresh
        stage="3 training")
    return os.path.join(runs, model), weights


def evaluate_depth(args: argparse.Namespace, out: str, folder: str, name: str, threads: list) -> dict:
    """Stage 4 for one weights folder: ``evaluate_depth.py`` with pictures; returns its summary JSON."""
    js = os.path.join(out, f"depth_{name}.json")
    run([sys.executable, "evaluate_depth.py", "--load_weights_folder", folder, "--output_json", js,
         "--visualize_dir", os.path.join(out, f"vis_{name}"), "--visualize_every", str(args.visualize_every),
         *threads], quiet=name == "weights_init", stage="4 depth evaluation")
    with open(js) as f:
        return json.load(f)


def zero_shot_argv(config: str, data: str, split: str, alignment: str, threads: list,
                   output_json: str = "") -> list:
    """``evaluate_depth.py``'s options for the zero-shot Depth Anything stand-in of ``config`` (``--baseline
    depth_anything`` with the config's checkpoint and encoder, the stand-in's input size, ``alignment`` median |
    lstsq) on ``split``: the one owner of that command (the demo, ``benchmarks/learning_check.py`` and
    ``benchmarks/ablations_miniature.py`` run it)."""
    return ["--config", config, "--baseline", "depth_anything", *RECIPES["standin"]["baseline"],
            "--baseline_alignment", alignment, "--data_path", data, "--eval_split", split,
            *(["--output_json", output_json] if output_json else []), *threads]


def evaluate_baseline(out: str, config: str, data: str, name: str, threads: list) -> dict:
    """Stage 4 for the zero-shot stand-in (``zero_shot_argv``), aligned as ``name`` says (zero_shot_median |
    zero_shot_lstsq); returns its summary JSON."""
    js = os.path.join(out, f"depth_{name}.json")
    run([sys.executable, "evaluate_depth.py",
         *zero_shot_argv(config, data, os.path.join(data, "splits"), name.rsplit("_", 1)[1], threads, js)],
        quiet=True, stage="4 depth evaluation")
    with open(js) as f:
        return json.load(f)


def evaluate_pose(out: str, data: str, folder: str, selected: str, trajectory: str, threads: list) -> dict:
    """Stage 5: ``evaluate_pose.py`` of the selected weights on the test sequence, with the trajectory plot."""
    split = os.path.join(data, "splits")
    pose_js = os.path.join(out, f"pose_{selected}.json")
    run([sys.executable, "evaluate_pose.py", "--load_weights_folder", folder,
         "--eval_split", os.path.join(split, "test_files_sequence1.txt"),
         "--gt_poses_file", os.path.join(split, "gt_poses_sequence1.npz"), "--output_json", pose_js,
         "--plot", trajectory, *threads], stage="5 pose evaluation")
    with open(pose_js) as f:
        return json.load(f)


def verdict(args: argparse.Namespace, results: dict, selected: str) -> dict:
    """The learning check (``VERDICT_RATIO``): the ratios of the trained weights' AbsRel to the reference's."""
    bar = VERDICT_RATIO[args.recipe]
    reference = "zero_shot_median" if args.recipe == "standin" else "weights_init"
    ref = results[reference]["abs_rel"]
    ratios = {"last": results["weights_last"]["abs_rel"] / ref, "selected": results[selected]["abs_rel"] / ref}
    checked = ("last", "selected") if args.recipe == "standin" else ("last",)
    passed = all(ratios[k] <= bar for k in checked)
    return {"reference": reference, "bar": bar, "checked": list(checked),
            "ratio_last": round(ratios["last"], 4), "ratio_selected": round(ratios["selected"], 4),
            "passed": passed}


def summarize(args: argparse.Namespace, results: dict, pose: dict, selected: str, start: float) -> dict:
    """The demo's numbers (``--summary_json``)."""
    summary = {"recipe": args.recipe, "steps": args.steps, "selected_weights": selected}
    for name, key in (("weights_init", "untrained"), ("zero_shot_median", "zero_shot_median"),
                      ("zero_shot_lstsq", "zero_shot_lstsq"), (selected, "selected"), ("weights_last", "trained")):
        if name in results:
            summary[f"abs_rel_{key}"] = results[name]["abs_rel"]   # trained = the last weights
            summary[f"a1_{key}"] = results[name]["a1"]
    summary.update({
        "verdict": verdict(args, results, selected),
        "pose_weights": selected,
        "ate_mean_mm": pose["ate_mean"],
        "ate_mean": pose["ate_mean"],
        "trajectory_rmse_mm": pose["trajectory_rmse"],
        "direction_cosine_median": pose["direction_cosine_median"],
        "seconds": round(time.time() - start, 1),
        "stage_seconds": dict(STAGE_SECONDS),
    })
    return summary


def verdict_line(v: dict) -> str:
    what = " and ".join(v["checked"])
    ratios = ", ".join(f"{k} {v['ratio_' + k]:.2f}" for k in v["checked"])
    reference = "the zero-shot AbsRel (median scaling)" if v["reference"] == "zero_shot_median" else \
        "the untrained AbsRel"
    return (f"learning check ({what} ≤ {v['bar']} × {reference}): {ratios}: "
            f"{'passes' if v['passed'] else 'FAILS'}")


def report(args, out, evaluated, labels, results, pose, selected, summary, md, trajectory) -> None:
    """The numbers on the terminal, each labelled with the weights it belongs to, and where to look."""
    print(f"\n== EndoUFM demo (synthetic data, {RECIPES[args.recipe]['config']}) ==")
    print(f"AbsRel / delta<1.25 on the synthetic test split after {args.steps} steps:")
    for name in evaluated:
        print(f"  {labels[name]:52s} AbsRel {results[name]['abs_rel']:.4f}   delta<1.25 {results[name]['a1']:.3f}")
    print(f"  {CONSTANT_LABEL:52s} AbsRel {summary['abs_rel_constant_depth']:.4f}")
    print(verdict_line(summary["verdict"]))
    print(f"pose of the selected weights ({selected}): 5-frame ATE {pose['ate_mean']:.4f} mm, trajectory RMSE "
          f"{pose['trajectory_rmse']:.3f} mm, direction cosine {summary['direction_cosine_median']:.3f}")
    print("time per stage: " + ", ".join(f"{k[2:]} {v:.0f} s" for k, v in STAGE_SECONDS.items())
          + f"; {summary['seconds']:.0f} s in all")
    print(f"outputs in {out} ({summary['seconds']} s). Open {md} first (the tables, montages of the best / median "
          f"/ worst test frames, the trajectory); then {os.path.join(out, 'vis_' + selected)}/summary.md and its "
          f"NNNNN_montage.png per frame, and {trajectory}")


def write_summary(out: str, evaluated, labels, results, pose, selected: str, trajectory: str, steps: int,
                  seconds: float, config: str = "configs/tiny_standin.yaml", check: dict = None,
                  constant: float = None) -> str:
    """``<out>/summary.md``: the depth table of every evaluated weights folder (and the zero-shot stand-in), the
    learning check, the pose numbers (mm), the montages of the selected weights' best / median / worst
    visualised frames and the trajectory plot."""
    timing = ", ".join(f"{k[2:]} {v:.0f} s" for k, v in STAGE_SECONDS.items())
    lines = ["# EndoUFM demo", "", f"Synthetic data, `{config}`, {steps} training steps, {seconds} s "
             f"({timing}).",
             "", "## Depth (synthetic test split, median scaling unless said; RMSE in mm)", "",
             "| weights | Abs Rel | Sq Rel | RMSE | δ<1.25 | images |", "|---|---|---|---|---|---|"]
    for name in evaluated:
        r = results[name]
        lines.append(f"| {labels[name]} | {r['abs_rel']:.4f} | {r['sq_rel']:.4f} | {r['rmse']:.3f} | {r['a1']:.3f} "
                     f"| {r['num_images']} |")
    if constant is not None:
        lines.append(f"| {CONSTANT_LABEL} | {constant:.4f} | | | | |")
    if check:
        lines += ["", verdict_line(check) + "."]
    lines += ["", f"## Pose ({selected}, test sequence)", "",
              f"5-frame ATE {pose['ate_mean']:.4f} ± {pose['ate_std']:.4f} mm, RE {pose['re_mean']:.4f} rad, "
              f"trajectory RMSE (Sim(3)-aligned) {pose['trajectory_rmse']:.3f} mm, median translation-direction "
              f"cosine {pose['direction_cosine_median']:.3f}.", "",
              f"![trajectory]({os.path.relpath(trajectory, out)})", "",
              f"## Frames ({selected}): input | predicted depth | GT | Abs Rel (0–0.2)", ""]
    vis = os.path.join(out, f"vis_{selected}")
    picked = _picked_montages(vis)
    for title, path in picked:
        lines += [f"### {title}", "", f"![{title}]({os.path.relpath(path, out)})", ""]
    lines += ["Every visualised frame: `vis_<weights>/NNNNN_montage.png` (and `vis_<weights>/summary.md`)."]
    return write_text(os.path.join(out, "summary.md"), "\n".join(lines) + "\n")


def _picked_montages(vis: str):
    """(heading, montage path) of the frames ``evaluate_depth.py``'s summary.md shows (best / median / worst)."""
    md = os.path.join(vis, "summary.md")
    if not os.path.isfile(md):
        return []
    picked, heading = [], None
    with open(md) as f:
        for line in f:
            if line.startswith("## "):
                heading = line[3:].strip()
            elif line.startswith("![") and heading:
                picked.append((heading, os.path.join(vis, line.split("](", 1)[1].rstrip(")\n"))))
                heading = None
    return picked


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
