"""scripts/demo.py's summary.md: every evaluated weights folder labelled, pose with units, the montages the
depth evaluation picked, the trajectory plot."""

import importlib.util
import os

import numpy as np

from endoufm.evaluation.depth import FrameEvaluation, compute_depth_metrics
from endoufm.evaluation.figures import write_visualization_summary

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _demo():
    spec = importlib.util.spec_from_file_location("demo", os.path.join(ROOT, "scripts", "demo.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_demo_summary_tables_montages_and_trajectory(tmp_path):
    out = str(tmp_path)
    vis = os.path.join(out, "vis_weights_3")
    frames, montages = [], {}
    for i, err in enumerate([0.3, 0.1, 0.2]):
        gt = np.array([10.0, 20.0])
        frames.append(FrameEvaluation(i, f"ds1/kf1 {i} l", "ok", 2, compute_depth_metrics(gt, gt * (1 + err))))
        montages[i] = os.path.join(vis, f"{i:05d}_montage.png")
    summary = {k: 0.1 for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "abs_diff")}
    summary.update(num_images=3, ratio_median=None)
    md = write_visualization_summary(vis, summary, montages, frames, "test")
    text = open(md).read()
    # best / median / worst by Abs Rel: frames 1, 2, 0
    assert text.index("00001_montage.png") < text.index("00002_montage.png") < text.index("00000_montage.png")
    demo = _demo()
    depth = {name: dict(summary, abs_rel=v, a1=0.9) for name, v in
             (("weights_init", 0.2), ("weights_3", 0.08), ("weights_last", 0.09))}
    pose = {"ate_mean": 2.1, "ate_std": 0.5, "re_mean": 0.01, "trajectory_rmse": 1.5, "direction_cosine_median": 0.6}
    labels = {"weights_init": "untrained", "weights_3": "selected on val (weights_3)", "weights_last": "last"}
    path = demo.write_summary(out, list(depth), labels, depth, pose, "weights_3", os.path.join(out, "trajectory.png"),
                              450, 12.0)
    text = open(path).read()
    for label, value in (("untrained", "0.2000"), ("selected on val (weights_3)", "0.0800"), ("last", "0.0900")):
        assert f"| {label} | {value} |" in text
    assert "2.1000 ± 0.5000 mm" in text and "1.500 mm" in text and "![trajectory](trajectory.png)" in text
    assert "(vis_weights_3/00001_montage.png)" in text


def test_demo_verdict_compares_selected_and_last_with_the_median_scaled_zero_shot():
    import argparse

    demo = _demo()
    results = {"zero_shot_median": {"abs_rel": 0.30}, "zero_shot_lstsq": {"abs_rel": 0.08},
               "weights_2": {"abs_rel": 0.24}, "weights_last": {"abs_rel": 0.27}}
    v = demo.verdict(argparse.Namespace(recipe="standin"), results, "weights_2")
    assert v["ratio_last"] == round(0.27 / 0.30, 4) and v["ratio_selected"] == round(0.24 / 0.30, 4)
    assert not v["passed"]  # last 0.9 > 0.85 although selected 0.8 passes: both must
    results["weights_last"]["abs_rel"] = 0.25
    assert demo.verdict(argparse.Namespace(recipe="standin"), results, "weights_2")["passed"]
    # the random recipe: last vs the untrained weights, bar 0.8
    random = {"weights_init": {"abs_rel": 0.2}, "weights_5": {"abs_rel": 0.1}, "weights_last": {"abs_rel": 0.17}}
    assert not demo.verdict(argparse.Namespace(recipe="random"), random, "weights_5")["passed"]
    assert "FAILS" in demo.verdict_line(demo.verdict(argparse.Namespace(recipe="random"), random, "weights_5"))


def test_demo_trains_two_epochs_with_the_decay_after_the_first_and_the_photometric_selection(tmp_path, monkeypatch):
    """The demo's training command, as train.py parses it: the schedule and selection of docs/training.md ("The
    demo's schedule and selection"), and an explicit --lr_milestones / --steps replacing the recipe's."""
    from endoufm.options import parse_options

    demo = _demo()
    commands = []
    monkeypatch.setattr(demo, "run", lambda cmd, **kw: commands.append(cmd))

    def train_opts(argv):
        commands.clear()
        demo.train(demo.parse_args(argv), str(tmp_path), ["--config", "configs/tiny_standin.yaml"])
        (cmd,) = commands
        assert cmd[1] == "train.py"
        return parse_options(cmd[2:])

    opts = train_opts([])
    # 2 epochs of the demo data's 156 training frames at batch 4 (39 steps each), x0.1 after the first
    assert (opts.max_steps, opts.lr_milestones, opts.scheduler_gamma, opts.batch_size) == (78, [1], 0.1, 4)
    assert opts.selection_metric == "photometric" and opts.learning_rate == 1e-3
    opts = train_opts(["--steps", "20", "--lr_milestones", "3"])
    assert (opts.max_steps, opts.lr_milestones, opts.selection_metric) == (20, [3], "photometric")
