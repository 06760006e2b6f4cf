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
