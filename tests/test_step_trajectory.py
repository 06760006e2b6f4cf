"""train.py --snapshot_every_steps keeps models/step_<S> (the state after step S, loadable as any weights
folder), and benchmarks/step_trajectory.py reports, for each, what evaluate_depth.py / evaluate_pose.py report
for that folder, plus the predicted translations' direction spread (1 − |mean unit vector|)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from data_fixtures import tiny_options
from test_trainer import small_opts

from benchmarks import step_trajectory as st
from endoufm.checkpoints import NETWORK_NAMES
from endoufm.training.run_folder import step_folders
from endoufm.training.trainer import Trainer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from endoufm.datasets.synthetic import make_synthetic_dataset

    out = tmp_path_factory.mktemp("trajectory_synthetic")
    return make_synthetic_dataset(str(out), num_sequences=1, frames_per_sequence=8, height=64, width=80, seed=5)


def _tensors(folder):
    return {n: torch.load(os.path.join(folder, f"{n}.pth"), weights_only=True) for n in NETWORK_NAMES}


def _same(a, b) -> bool:
    return all(torch.equal(a[n][k], b[n][k]) for n in a for k in a[n])


def _run_opts(synthetic, folder):
    return small_opts(tiny_options(), synthetic, folder, lambda_mes=0.0, num_epochs=1, batch_size=1, max_steps=4,
                      snapshot_every_steps=2)


@pytest.fixture(scope="module")
def run(synthetic, tmp_path_factory):
    opts = _run_opts(synthetic, tmp_path_factory.mktemp("trajectory_run"))
    Trainer(opts).train()
    return os.path.join(opts.log_dir, opts.model_name)


def test_snapshots_are_the_state_after_their_step(run, synthetic, tmp_path):
    models = os.path.join(run, "models")
    assert step_folders(models) == ["step_0", "step_2", "step_4"]
    last, four, two, zero = (_tensors(os.path.join(models, n)) for n in ("weights_last", "step_4", "step_2",
                                                                           "step_0"))
    assert _same(four, last)  # the run stopped after step 4: weights_last is that state
    assert not _same(two, four)  # two more steps changed it
    assert not _same(zero, two)
    # step_0 is the state before any step: that of a trainer built with the same options, not trained
    fresh = Trainer(_run_opts(synthetic, tmp_path))
    for name in NETWORK_NAMES:
        state = fresh.nets[name].state_dict()
        assert all(torch.equal(zero[name][k], state[k].cpu()) for k in zero[name])


def _cli(script, *args):
    out = subprocess.run([sys.executable, os.path.join(ROOT, script), *args], cwd=ROOT, capture_output=True,
                         text=True)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    return out


def test_the_trajectory_reports_what_the_evaluation_scripts_report(run, synthetic, tmp_path):
    split = synthetic["split_dir"]
    pose_split = os.path.join(split, "test_files_sequence1.txt")
    summary = str(tmp_path / "trajectory.json")
    assert st.main(["--run", run, "--pose_split", pose_split, "--output_json", summary]) == 0
    rows = json.load(open(summary))["steps"]
    assert list(rows) == ["step_0", "step_2", "step_4"]
    for name in rows:
        folder = os.path.join(run, "models", name)
        depth_json, pose_json, pred = (str(tmp_path / f"{name}_{k}") for k in ("depth.json", "pose.json", "pred.npz"))
        _cli("evaluate_depth.py", "--load_weights_folder", folder, "--output_json", depth_json, "--num_threads", "1")
        _cli("evaluate_pose.py", "--load_weights_folder", folder, "--eval_split", pose_split, "--output_json",
             pose_json, "--save_pred_poses", pred, "--num_threads", "1")
        depth, pose = json.load(open(depth_json)), json.load(open(pose_json))
        assert rows[name]["abs_rel"] == pytest.approx(depth["abs_rel"], rel=1e-6)
        assert rows[name]["a1"] == pytest.approx(depth["a1"], rel=1e-6)
        assert rows[name]["ate_mean"] == pytest.approx(pose["ate_mean"], rel=1e-6)
        assert rows[name]["direction_cosine_median"] == pytest.approx(pose["direction_cosine_median"], abs=1e-6)
        t = np.load(pred)["data"][:, :3, 3].astype(np.float64)
        unit = t / np.linalg.norm(t, axis=1, keepdims=True)
        assert rows[name]["direction_spread"] == pytest.approx(1 - np.linalg.norm(unit.mean(0)), abs=1e-6)


def test_direction_spread_is_zero_for_one_direction_and_one_for_opposite_ones():
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, :3, 3] = [[1, 2, 2], [2, 4, 4], [0.5, 1, 1], [3, 6, 6]]  # one direction, other lengths
    assert st.direction_spread(poses) == pytest.approx(0.0, abs=1e-12)
    poses[:, :3, 3] = [[1, 0, 0], [-1, 0, 0], [0, 2, 0], [0, -2, 0]]
    assert st.direction_spread(poses) == pytest.approx(1.0, abs=1e-12)


def test_a_run_without_snapshots_is_one_clear_error(tmp_path):
    (tmp_path / "models").mkdir()
    out = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "step_trajectory.py"), "--run",
                          str(tmp_path)], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode != 0
    assert "holds no step_<S> folders" in out.stderr and "Traceback" not in out.stderr
