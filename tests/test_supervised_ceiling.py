"""benchmarks/supervised_ceiling.py: the depth network's trainable set fitted to GT depth with Eigen's
scale-invariant log loss, the fit scored by the project's median-scaled AbsRel, held-out frames left unfitted."""

import importlib.util
import os

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("supervised_ceiling",
                                               os.path.join(ROOT, "benchmarks", "supervised_ceiling.py"))
ceiling = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ceiling)


def test_the_loss_is_eigens_scale_invariant_log_error():
    """mean(d²) − mean(d)², d = log pred − log GT over the valid pixels (Eigen et al. 2014, λ = 1), written here."""
    rng = np.random.default_rng(0)
    pred, gt = rng.uniform(0.5, 2.0, (2, 1, 4, 5)), rng.uniform(0.5, 2.0, (2, 1, 4, 5))
    valid = rng.uniform(size=(2, 1, 4, 5)) > 0.3
    d = np.log(pred[valid]) - np.log(gt[valid])
    expected = np.mean(d ** 2) - np.mean(d) ** 2
    t = [torch.from_numpy(a) for a in (pred, gt, valid)]
    assert ceiling.scale_invariant_log_loss(*t).item() == pytest.approx(expected, rel=1e-9)
    assert ceiling.scale_invariant_log_loss(t[0] * 7.5, t[1], t[2]).item() == pytest.approx(expected, rel=1e-9)
    assert ceiling.scale_invariant_log_loss(t[1] * 0.3, t[1], t[2]).item() == pytest.approx(0.0, abs=1e-12)
    everywhere = torch.ones_like(t[2])
    assert ceiling.scale_invariant_log_loss(t[0], t[1], everywhere).item() != pytest.approx(expected, rel=1e-3)


def test_the_fit_lowers_the_fitted_frames_abs_rel_and_scores_held_out_frames_apart(synthetic_small):
    data = synthetic_small["data_path"]
    argv = ["--data", data, "--steps", "30", "--eval_every", "15", "--lr", "3e-3", "--held_out", "2", "--",
            "--config", os.path.join(ROOT, "configs", "tiny.yaml"), "--height", "64", "--width", "80",
            "--num_threads", "1"]
    scores = ceiling.main(argv)
    assert len(scores) == 3 and all(held is not None for _, held in scores)
    assert scores[-1][0] < 0.9 * scores[0][0]  # the supervised fit moves the trainable set
    assert scores[-1][1] != scores[-1][0]  # the held-out frames are scored on their own


def test_held_out_must_leave_frames_to_fit(synthetic_small):
    with pytest.raises(SystemExit, match=r"--held_out 99: the split has \d+ frames"):
        ceiling.main(["--data", synthetic_small["data_path"], "--held_out", "99", "--",
                      "--config", os.path.join(ROOT, "configs", "tiny.yaml"), "--height", "64", "--width", "80"])


def test_missing_gt_is_one_line_before_any_network_is_built(tmp_path, monkeypatch):
    import endoufm.networks.build as build

    monkeypatch.setattr(build, "build_depth_net", lambda opts: (_ for _ in ()).throw(AssertionError("built")))
    (tmp_path / "splits").mkdir()
    with pytest.raises(SystemExit, match=r"no GT depths at .*splits/gt_depths.npz \(scripts/export_gt_depth.py"):
        ceiling.main(["--data", str(tmp_path), "--", "--config", os.path.join(ROOT, "configs", "tiny.yaml")])
