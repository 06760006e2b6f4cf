#!/usr/bin/env python
"""The main job end to end on an embedded default, on 2 CPU cores in a few minutes:

1. render a small synthetic endoscopy dataset in SCARED's layout (``scripts/make_synthetic.py``), with its
   split files, depth GT (``gt_depths.npz``) and pose GT (``gt_poses_sequence1.npz``);
2. make label maps for the mask-guided smoothness (SLIC superpixels stand in for SAM automatic masks here,
   as no SAM checkpoint ships with the code; ``scripts/generate_masks.py --method slic``);
3. train the tiny configuration (``configs/tiny.yaml``: the paper's code paths at test size) with ``train.py``,
   with the whole depth network trainable (``--train_depth_encoder true --train_dpt true``) at lr 3e-4: the
   tiny ViT has random weights, so there are no pretrained features for the adapters alone to adapt (with
   the frozen random ViT the depth stays at the constant-depth level after 300 steps, docs/training.md);
4. evaluate depth (``evaluate_depth.py``) of the untrained and the trained model, and pose
   (``evaluate_pose.py``) of the trained one, and print the numbers.

    python scripts/demo.py [--steps 450] [--out demo] [--fresh]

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


def run(cmd, quiet: bool = False) -> None:
    print("$ " + " ".join(cmd), flush=True)
    out = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE if quiet else None,
                         stderr=subprocess.STDOUT if quiet else None, text=True)
    if out.returncode:
        if quiet and out.stdout:
            print(out.stdout[-4000:])
        raise SystemExit(f"demo: command failed ({out.returncode}): {' '.join(cmd)}")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="demo", help="folder for the data and the run (under the repository)")
    p.add_argument("--steps", type=int, default=450, help="training steps")
    p.add_argument("--sequences", type=int, default=4, help="synthetic sequences (the last one is the test one)")
    p.add_argument("--frames", type=int, default=60, help="frames per synthetic sequence")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic data")
    p.add_argument("--fresh", action="store_true", help="delete an earlier demo folder first")
    p.add_argument("--summary_json", default=None, help="write the numbers to this JSON file")
    return p.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    py = sys.executable
    out = os.path.abspath(os.path.join(ROOT, args.out) if not os.path.isabs(args.out) else args.out)
    data, runs = os.path.join(out, "data"), os.path.join(out, "runs")
    if args.fresh and os.path.isdir(out):
        shutil.rmtree(out)
    start = time.time()
    split = os.path.join(data, "splits")
    if not os.path.isfile(os.path.join(split, "gt_depths.npz")):
        run([py, "scripts/make_synthetic.py", "--out", data, "--num_sequences", str(args.sequences),
             "--frames", str(args.frames), "--seed", str(args.seed)])
    run([py, "scripts/generate_masks.py", "--data_path", data, "--split", split, "--method", "slic",
         "--quiet"])

    common = ["--config", "configs/tiny.yaml", "--data_path", data, "--split", split, "--eval_split", split,
              # random-weight tiny ViT: train it whole (the paper configs keep the pretrained ViT frozen)
              "--train_depth_encoder", "true", "--train_dpt", "true", "--learning_rate", "3e-4"]
    model = "tiny"
    models = os.path.join(runs, model, "models")
    # the untrained weights: the same seeded initialisation the Trainer starts from (outside the run folder,
    # which a rerun of the demo replaces)
    from endoufm.checkpoints import NETWORK_NAMES, build_seeded, save_networks
    from endoufm.options import parse_options

    opts = parse_options(common + ["--log_dir", runs, "--model_name", model])
    weights = {"weights_init": os.path.join(out, "weights_init"), "weights_last": os.path.join(models, "weights_last")}
    save_networks(weights["weights_init"], build_seeded(opts, NETWORK_NAMES), opts)

    epochs = 1000  # --max_steps ends the run
    run([py, "train.py", *common, "--log_dir", runs, "--model_name", model, "--max_steps", str(args.steps),
         "--num_epochs", str(epochs), "--lr_milestones", "--overwrite"])  # constant rate; a rerun starts afresh

    results = {}
    for name in ("weights_init", "weights_last"):
        js = os.path.join(out, f"depth_{name}.json")
        run([py, "evaluate_depth.py", "--load_weights_folder", weights[name], "--output_json", js,
             "--visualize_dir", os.path.join(out, f"vis_{name}")], quiet=name == "weights_init")
        results[name] = json.load(open(js))
    pose_js = os.path.join(out, "pose_weights_last.json")
    run([py, "evaluate_pose.py", "--load_weights_folder", os.path.join(models, "weights_last"),
         "--eval_split", os.path.join(split, "test_files_sequence1.txt"),
         "--gt_poses_file", os.path.join(split, "gt_poses_sequence1.npz"), "--output_json", pose_js,
         "--plot", os.path.join(out, "trajectory.png")])
    pose = json.load(open(pose_js))
    summary = {
        "steps": args.steps,
        "abs_rel_untrained": results["weights_init"]["abs_rel"],
        "abs_rel_trained": results["weights_last"]["abs_rel"],
        "a1_untrained": results["weights_init"]["a1"],
        "a1_trained": results["weights_last"]["a1"],
        "ate_mean": pose["ate_mean"],
        "direction_cosine_median": pose["direction_cosine_median"],
        "seconds": round(time.time() - start, 1),
    }
    print("\n== EndoUFM demo (synthetic data, configs/tiny.yaml) ==")
    print(f"median-scaled AbsRel on the synthetic test split: untrained {summary['abs_rel_untrained']:.4f} -> "
          f"trained {summary['abs_rel_trained']:.4f} after {args.steps} steps")
    print(f"delta<1.25: {summary['a1_untrained']:.3f} -> {summary['a1_trained']:.3f}; pose ATE "
          f"{summary['ate_mean']:.4f}, direction cosine {summary['direction_cosine_median']:.3f}")
    print(f"outputs in {out} ({summary['seconds']} s)")
    if args.summary_json:
        with open(args.summary_json, "w") as f:
            json.dump(summary, f, indent=2)
    return summary


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
