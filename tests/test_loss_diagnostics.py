"""benchmarks/loss_diagnostics.py: a run folder without any weights folder is one clear error line, not an empty
report (it used to print nothing and exit 0 on a run that kept only ``weights_last``); the network's motion
against the true one on hand-made poses."""

import importlib.util
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("loss_diagnostics",
                                               os.path.join(ROOT, "benchmarks", "loss_diagnostics.py"))
ld = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ld)


def test_a_run_without_weights_folders_is_one_error_line(tmp_path, capsys):
    run = tmp_path / "runs" / "empty"
    (run / "models").mkdir(parents=True)
    (run / "models" / "notes").mkdir()  # not a weights folder
    data = tmp_path / "data"
    (data / "splits").mkdir(parents=True)
    assert ld.main(["--run", str(run), "--data", str(data)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no weights folders" in err[0] and str(run / "models") in err[0]


def test_epochs_that_the_run_did_not_save_are_named(tmp_path, capsys):
    run = tmp_path / "run"
    (run / "models" / "weights_last").mkdir(parents=True)
    assert ld.main(["--run", str(run), "--data", str(tmp_path), "--epochs", "3", "4"]) == 2
    assert "--epochs 3 4" in capsys.readouterr().err


def _pose(axis, degrees, t):
    """4×4 of a rotation by ``degrees`` about the unit ``axis`` (Rodrigues) and translation ``t``."""
    import numpy as np
    import torch

    k = np.asarray(axis, float)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = np.radians(degrees)
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K
    T[:3, 3] = t
    return torch.from_numpy(T).float()[None]


def test_pose_statistics_compare_the_network_motion_with_the_true_one():
    import numpy as np
    import torch

    ld._import_heavy_modules()
    pred = {-1: _pose([0, 1, 0], 2.0, [0.0, 0.0, 0.001]), 1: _pose([0, 1, 0], 3.0, [0.0, 0.0, -0.002])}
    true = {-1: _pose([1, 0, 0], 0.5, [3.0, 0.0, 4.0]), 1: _pose([1, 0, 0], 1.5, [-3.0, 0.0, -4.0])}
    pred_depth = torch.full((1, 1, 4, 5), 0.5)
    gt_depth = np.array([[0.0, 40.0], [60.0, 50.0]])  # 0 = no GT: the mean of the valid pixels is 50
    stats = ld.pose_statistics(pred, true, pred_depth, gt_depth)
    assert abs(stats["pose/rot_deg"] - 2.5) < 1e-4 and abs(stats["gt_pose/rot_deg"] - 1.0) < 1e-4
    assert abs(stats["pose/t_over_d"] - (0.001 + 0.002) / 2 / 0.5) < 1e-6
    assert abs(stats["gt_pose/t_over_d"] - 5.0 / 50.0) < 1e-6
    assert abs(stats["pose/t_cos"] - 0.8) < 1e-5  # (0, 0, ±1) against (±3, 0, ±4) / 5: both frames 0.8


def test_true_motion_rows_put_the_network_depth_and_a_flat_map_under_the_true_poses(monkeypatch):
    """``--true_motion_rows``: ``true_motion`` = the network's disparity with the true poses, ``flat_true_motion``
    = the disparity of a constant depth (the valid GT's mean × scale) with the true poses; off: neither row."""
    import argparse
    from types import SimpleNamespace

    import numpy as np
    import torch

    ld._import_heavy_modules()
    opts = argparse.Namespace(min_depth=0.1, max_depth=100.0, scales=[0, 1], frame_ids=[0, -1, 1], height=4, width=5)
    net_disp = torch.full((1, 1, 4, 5), 0.3)
    net_poses = {f: torch.eye(4)[None] for f in (-1, 1)}
    true_poses = {f: _pose([0, 1, 0], 1.0 * f, [2.0 * f, 0.0, 0.0]) for f in (-1, 1)}
    gt = np.array([[[0.0] + [50.0] * 4] + [[40.0, 60.0, 50.0, 50.0, 50.0]] * 3])  # valid mean 50
    lines = [SimpleNamespace(folder="dataset1/keyframe1", frame=2)]
    monkeypatch.setattr(ld, "build_dataset", lambda *a, **k: _OneSample(lines))
    monkeypatch.setattr(ld, "forward_networks", lambda nets, inputs, o: {("disp", 0): net_disp, ("disp", 1): net_disp,
                                                                          "poses": dict(net_poses)})
    monkeypatch.setattr(ld, "gt_geometry", lambda *a: (torch.full((1, 1, 4, 5), 0.7), true_poses))
    seen = {}
    monkeypatch.setattr(ld, "_add_terms", lambda rec, prefix, nets, inputs, outputs, o: seen.setdefault(prefix, outputs))
    for rows in (False, True):
        seen.clear()
        ld.records_on_test_split({}, {}, opts, gt, "data", gt_scale=0.5, true_motion_rows=rows)
        assert ("true_motion" in seen) == rows and ("flat_true_motion" in seen) == rows
    moved, flat = seen["true_motion"], seen["flat_true_motion"]
    assert moved["poses"] is true_poses and torch.equal(moved[("disp", 0)], net_disp)
    flat_depth = 50.0 * 0.5
    expected = (1 / flat_depth - 1 / 100.0) / (1 / 0.1 - 1 / 100.0)
    assert flat["poses"] is true_poses
    for s in (0, 1):
        torch.testing.assert_close(flat[("disp", s)], torch.full((1, 1, 4, 5), expected))


class _OneSample:
    """One test sample (its image only: the networks are replaced)."""

    def __init__(self, lines):
        self.lines = lines

    def __len__(self):
        return 1

    def __getitem__(self, i):
        import torch

        return {("color", 0, 0): torch.zeros(3, 4, 5)}


def test_snapshots_need_step_folders_and_exclude_epochs(tmp_path, capsys):
    run = tmp_path / "run"
    (run / "models" / "weights_0").mkdir(parents=True)
    assert ld.main(["--run", str(run), "--data", str(tmp_path), "--snapshots"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no step_S folders" in err[0] and "--snapshot_every_steps" in err[0]
    (run / "models" / "step_0").mkdir()
    assert ld.main(["--run", str(run), "--data", str(tmp_path), "--snapshots", "--epochs", "0"]) == 2
    assert "not both" in capsys.readouterr().err


def test_snapshots_report_the_pose_signal_from_the_initialisation(tmp_path):
    import json

    from data_fixtures import tiny_options
    from test_trainer import small_opts

    from endoufm.datasets.synthetic import make_synthetic_dataset
    from endoufm.training.trainer import Trainer

    synthetic = make_synthetic_dataset(str(tmp_path / "data"), num_sequences=1, frames_per_sequence=8, height=64,
                                       width=80, seed=5)
    opts = small_opts(tiny_options(), synthetic, tmp_path, lambda_mes=0.0, num_epochs=1, batch_size=1,
                      max_steps=2, snapshot_every_steps=1)
    Trainer(opts).train()
    out = tmp_path / "diag.json"
    assert ld.main(["--run", os.path.join(opts.log_dir, opts.model_name), "--data", synthetic["data_path"], "--splits",
                    synthetic["split_dir"], "--snapshots",
                    "--true_motion_rows", "--grad_batches", "1", "--output_json", str(out)]) == 0
    rows = json.load(open(out))
    assert list(rows) == ["step_0", "step_1", "step_2"]
    for row in rows.values():
        assert abs(row["pose_signal"] - (row["static/total"] - row["true_motion/total"])) < 1e-12
    assert rows["step_0"]["pred/total"] != rows["step_2"]["pred/total"]  # the steps changed the networks
