#!/usr/bin/env python
"""The main job end to end on an embedded default, on 2 CPU cores in 13–15 min (measured: 919 s from a fresh
clone, training 721–848 s of it; see the README):

1. render a small synthetic endoscopy dataset in SCARED's layout (``scripts/make_synthetic.py``), with its
   split files, depth GT (``gt_depths.npz``) and pose GT (``gt_poses_sequence1.npz``);
2. make label maps for the mask-guided smoothness (SLIC superpixels stand in for SAM automatic masks here,
   as no SAM checkpoint ships with the code; ``scripts/generate_masks.py --method slic``);
3. train the tiny configuration (``configs/tiny.yaml``: the paper's code paths at test size) with ``train.py``,
   with the whole depth network trainable (``--train_depth_encoder true --train_dpt true``) at lr 3e-4
   (×0.1 after epoch 7, ``--lr_milestones``): the
   tiny ViT has random weights, so there are no pretrained features for the adapters alone to adapt (with
   the frozen random ViT the depth stays at the constant-depth level after 300 steps, docs/training.md), and
   with reflection-padded disparity heads (``--disp_head_padding reflect``: no line along the image border);
4. evaluate depth (``evaluate_depth.py``) of the untrained weights, of the epoch the validation split selected
   (``models/best.json``) and of the last weights, and pose (``evaluate_pose.py``) of the selected weights;
   print the numbers, each labelled with the weights it belongs to, and write ``<out>/summary.md`` (metrics
   tables, montages of a few frames, the trajectory plot): open it first.

    python scripts/demo.py [--steps 450] [--out demo] [--fresh] [--num_threads 2]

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


def parse_args(argv=None) -> argparse.Namespace:
    from endoufm.options import new_parser, unify_booleans

    p = new_parser(__doc__)
    p.add_argument("--out", default="demo", help="folder for the data and the run (under the repository)")
    p.add_argument("--steps", type=int, default=450, help="training steps")
    p.add_argument("--sequences", type=int, default=4, help="synthetic sequences (the last one is the test one)")
    p.add_argument("--frames", type=int, default=60, help="frames per synthetic sequence")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic data")
    p.add_argument("--fresh", action="store_true", help="delete an earlier demo folder first")
    p.add_argument("--summary_json", default=None, help="write the numbers to this JSON file")
    p.add_argument("--num_threads", type=int, default=0,
                   help="torch CPU threads of every step (train.py's --num_threads; 0 = torch's default)")
    p.add_argument("--lr_milestones", type=int, nargs="+", default=[7],
                   help="train.py's --lr_milestones: the learning rate is multiplied by 0.1 after each of these "
                        "epochs (39 steps each): at a constant 3e-4 the depth formed by epoch 6 and then degraded "
                        "(docs/training.md)")
    p.add_argument("--visualize_every", type=int, default=5,
                   help="pictures of every N-th test frame (evaluate_depth.py --visualize_every)")
    return unify_booleans(p).parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    out = os.path.abspath(os.path.join(ROOT, args.out) if not os.path.isabs(args.out) else args.out)
    if args.fresh and os.path.isdir(out):
        shutil.rmtree(out)
    start = time.time()
    data = make_data(args, out)
    threads = ["--num_threads", str(args.num_threads)] if args.num_threads > 0 else []
    common = ["--config", "configs/tiny.yaml", "--data_path", data, "--split", os.path.join(data, "splits"),
              "--eval_split", os.path.join(data, "splits"),
              # random-weight tiny ViT: train it whole (the paper configs keep the pretrained ViT frozen)
              "--train_depth_encoder", "true", "--train_dpt", "true", "--learning_rate", "3e-4",
              # reflection-padded disparity heads: no 1-3 px line along the image border (docs/training.md)
              "--disp_head_padding", "reflect", *threads]
    run_dir, weights = train(args, out, common)
    selected = os.path.basename(best_weights_folder(run_dir))  # models/best.json: the val split's choice
    evaluated = ["weights_init", selected] + (["weights_last"] if selected != "weights_last" else [])
    labels = {"weights_init": "untrained (seeded initialisation)",
              selected: f"selected on val ({selected}, models/best.json)", "weights_last": "last (after all steps)"}
    if selected == "weights_last":
        labels[selected] = "selected on val = last (weights_last)"
    results = {name: evaluate_depth(args, out, weights.get(name, os.path.join(run_dir, "models", name)), name,
                                    threads) for name in evaluated}
    trajectory = os.path.join(out, "trajectory.png")
    pose = evaluate_pose(out, data, os.path.join(run_dir, "models", selected), selected, trajectory, threads)
    summary = summarize(args, results, pose, selected, start)
    md = write_summary(out, evaluated, labels, results, pose, selected, trajectory, args.steps, summary["seconds"])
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
    """Stage 3: the untrained weights (the Trainer's seeded initialisation, kept outside the run folder, which a
    rerun of the demo replaces), then ``train.py``. Returns (run folder, {"weights_init": its folder})."""
    runs, model = os.path.join(out, "runs"), "tiny"
    # torch loads here, after the options are parsed (--help stays fast)
    from endoufm.checkpoints import NETWORK_NAMES, build_seeded, save_networks  # torch after parsing
    from endoufm.options import apply_num_threads, parse_options

    opts = parse_options(common + ["--log_dir", runs, "--model_name", model])
    apply_num_threads(opts)
    weights = {"weights_init": os.path.join(out, "weights_init")}
    save_networks(weights["weights_init"], build_seeded(opts, NETWORK_NAMES), opts)
    epochs = 1000  # --max_steps ends the run
    run([sys.executable, "train.py", *common, "--log_dir", runs, "--model_name", model, "--max_steps",
         str(args.steps), "--num_epochs", str(epochs), "--lr_milestones", *map(str, args.lr_milestones),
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


def summarize(args: argparse.Namespace, results: dict, pose: dict, selected: str, start: float) -> dict:
    """The demo's numbers (``--summary_json``)."""
    return {
        "steps": args.steps,
        "selected_weights": selected,
        "abs_rel_untrained": results["weights_init"]["abs_rel"],
        "abs_rel_selected": results[selected]["abs_rel"],
        "abs_rel_trained": results["weights_last"]["abs_rel"],   # the last weights (the learning check's number)
        "a1_untrained": results["weights_init"]["a1"],
        "a1_selected": results[selected]["a1"],
        "a1_trained": results["weights_last"]["a1"],
        "pose_weights": selected,
        "ate_mean_mm": pose["ate_mean"],
        "ate_mean": pose["ate_mean"],
        "trajectory_rmse_mm": pose["trajectory_rmse"],
        "direction_cosine_median": pose["direction_cosine_median"],
        "seconds": round(time.time() - start, 1),
        "stage_seconds": dict(STAGE_SECONDS),
    }


def report(args, out, evaluated, labels, results, pose, selected, summary, md, trajectory) -> None:
    """The numbers on the terminal, each labelled with the weights it belongs to, and where to look."""
    print("\n== EndoUFM demo (synthetic data, configs/tiny.yaml) ==")
    print(f"median-scaled AbsRel / delta<1.25 on the synthetic test split after {args.steps} steps:")
    for name in evaluated:
        print(f"  {labels[name]:48s} AbsRel {results[name]['abs_rel']:.4f}   delta<1.25 {results[name]['a1']:.3f}")
    print(f"pose of the selected weights ({selected}): 5-frame ATE {pose['ate_mean']:.4f} mm, trajectory RMSE "
          f"{pose['trajectory_rmse']:.3f} mm, direction cosine {summary['direction_cosine_median']:.3f}")
    print("time per stage: " + ", ".join(f"{k[2:]} {v:.0f} s" for k, v in STAGE_SECONDS.items())
          + f"; {summary['seconds']:.0f} s in all")
    print(f"outputs in {out} ({summary['seconds']} s). Open {md} first (the tables, montages of the best / median "
          f"/ worst test frames, the trajectory); then {os.path.join(out, 'vis_' + selected)}/summary.md and its "
          f"NNNNN_montage.png per frame, and {trajectory}")


def write_summary(out: str, evaluated, labels, results, pose, selected: str, trajectory: str, steps: int,
                  seconds: float) -> str:
    """``<out>/summary.md``: the depth table of every evaluated weights folder, the pose numbers (mm), the
    montages of the selected weights' best / median / worst visualised frames and the trajectory plot."""
    timing = ", ".join(f"{k[2:]} {v:.0f} s" for k, v in STAGE_SECONDS.items())
    lines = ["# EndoUFM demo", "", f"Synthetic data, `configs/tiny.yaml`, {steps} training steps, {seconds} s "
             f"({timing}).",
             "", "## Depth (synthetic test split, median scaling; RMSE in mm)", "",
             "| weights | Abs Rel | Sq Rel | RMSE | δ<1.25 | images |", "|---|---|---|---|---|---|"]
    for name in evaluated:
        r = results[name]
        lines.append(f"| {labels[name]} | {r['abs_rel']:.4f} | {r['sq_rel']:.4f} | {r['rmse']:.3f} | {r['a1']:.3f} "
                     f"| {r['num_images']} |")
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
    lines += ["Every visualised frame: `vis_<weights>/NNNNN_montage.png` (and `vis_<weights>/summary.md`); the "
              "untrained model's for comparison in `vis_weights_init/`."]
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
