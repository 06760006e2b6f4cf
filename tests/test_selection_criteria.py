"""The GT-free val criterion depth_consistency (training.step.validation_depth_consistency, which the trainer and
benchmarks/selection_criteria.py use) on a known geometry, and the benchmark's helpers."""

import argparse
import importlib.util
import os

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("selection_criteria",
                                               os.path.join(ROOT, "benchmarks", "selection_criteria.py"))
sc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(sc)

MIN_D, MAX_D = 0.1, 100.0


def _disp_of(depth):  # the sigmoid disparity whose disp_to_depth is ``depth``
    return (1.0 / depth - 1.0 / MAX_D) / (1.0 / MIN_D - 1.0 / MAX_D)


def _case(depth_target, depth_source, tz):
    """A fronto-parallel plane; the camera moves ``tz`` towards it; the 'depth net' returns depth_source."""
    h, w = 12, 16
    K = torch.tensor([[[10.0, 0, 8, 0], [0, 10.0, 6, 0], [0, 0, 1, 0], [0, 0, 0, 1]]])
    T = torch.eye(4)[None].clone()
    T[0, 2, 3] = -tz  # target camera → source camera: points get closer by tz
    inputs = {("K", 0): K, ("inv_K", 0): torch.linalg.inv(K), ("color_aug", 0, 0): torch.zeros(1, 3, h, w),
              ("color_aug", 1, 0): torch.zeros(1, 3, h, w)}
    outputs = {("disp", 0): _disp_of(torch.full((1, 1, h, w), depth_target)), "poses": {1: T}}
    nets = {"depth": lambda image: {("disp", 0): _disp_of(torch.full((1, 1, h, w), depth_source))}}
    opts = argparse.Namespace(frame_ids=[0, 1], min_depth=MIN_D, max_depth=MAX_D)
    from endoufm.training.step import validation_depth_consistency

    return float(validation_depth_consistency(nets["depth"], inputs, outputs, opts))


def test_consistent_geometry_scores_zero():
    # plane at 5, camera 1 closer: the source sees the plane at 4 → consistent
    assert _case(5.0, 4.0, 1.0) < 1e-4


def test_inconsistent_depth_scores_the_normalised_difference():
    # the source's depth is 8 where the moved points are at 4: |4 − 8| / (4 + 8) = 1/3 (SC-SfMLearner's D_diff)
    assert abs(_case(5.0, 8.0, 1.0) - 1.0 / 3.0) < 1e-3
    # a depth that ignores the motion (4 vs 5) is penalised too: 1/9
    assert abs(_case(5.0, 5.0, 1.0) - 1.0 / 9.0) < 1e-3


def test_saturated_share_counts_disparities_pinned_at_either_end():
    disp = torch.tensor([0.0, 0.005, 0.011, 0.5, 0.989, 0.995, 1.0, 0.3])
    assert abs(sc.saturated_share(disp) - 4 / 8) < 1e-9  # 0, 0.005, 0.995, 1 (0.011 and 0.989 are not)
    assert sc.saturated_share(torch.full((1, 1, 4, 5), 0.5)) == 0.0


def test_translation_over_depth_is_the_motion_per_frame_over_the_mean_depth():
    T = torch.eye(4).repeat(2, 1, 1)
    T[0, :3, 3] = torch.tensor([3.0, 0.0, 4.0])  # |t| = 5 over a mean depth of 50: 0.1
    T[1, :3, 3] = torch.tensor([0.0, 1.0, 0.0])  # |t| = 1 over a mean depth of (10 + 30) / 2 = 20: 0.05
    depth = torch.stack([torch.full((1, 2, 2), 50.0), torch.tensor([[[10.0, 30.0], [10.0, 30.0]]])])
    assert abs(sc.translation_over_depth(T, depth) - 0.075) < 1e-6


def test_spearman_matches_the_rank_formula():
    assert abs(sc._spearman([1, 2, 3, 4], [10, 20, 30, 40]) - 1.0) < 1e-12
    assert abs(sc._spearman([1, 2, 3, 4], [4, 3, 2, 1]) + 1.0) < 1e-12
    # 1 − 6Σd²/(n(n²−1)) for distinct ranks: ranks (1,2,3,4) vs (2,1,4,3): Σd² = 4 → 1 − 24/60 = 0.6
    assert abs(sc._spearman([1, 2, 3, 4], [2, 1, 4, 3]) - 0.6) < 1e-12


def test_composed_poses_chain_the_adjacent_pairs():
    from endoufm.training.step import predict_poses

    torch.manual_seed(0)
    table = {}

    def pose_net(first, second):  # a fixed random pose per ordered pair of frames (frames tagged by value)
        key = (float(first.flatten()[0]), float(second.flatten()[0]))
        if key not in table:
            table[key] = (0.1 * torch.randn(1, 1, 3), torch.randn(1, 1, 3))
        return table[key]

    inputs = {("color_aug", f, 0): torch.full((1, 3, 4, 4), float(f)) for f in range(-2, 3)}
    one = sc.composed_poses(pose_net, inputs, 1)
    direct = predict_poses(pose_net, inputs, [0, -1, 1])
    for f in (-1, 1):
        assert torch.allclose(one[f], direct[f], atol=1e-6)
    two = sc.composed_poses(pose_net, inputs, 2)
    # T_{0→2} = T_{1→2} · T_{0→1}, with T_{1→2} the pose net's (I_1, I_2) pair; T_{0→−2} via the inverted pairs
    from endoufm.geometry import transformation_from_parameters as tfp
    T12 = tfp(*pose_net(inputs[("color_aug", 1, 0)], inputs[("color_aug", 2, 0)]))
    assert torch.allclose(two[2], T12 @ direct[1], atol=1e-5)
    Tm1m2 = tfp(*pose_net(inputs[("color_aug", -2, 0)], inputs[("color_aug", -1, 0)]), invert=True)
    assert torch.allclose(two[-2], Tm1m2 @ direct[-1], atol=1e-5)


def test_lines_without_wide_neighbours_keep_their_other_criteria(tmp_path, capfd):
    """A val line whose ±wide neighbours do not exist drops only the wide terms: the other criteria and the
    diagnostics still average over every val line, and the missing frames are not read (no decoder warning)."""
    import numpy as np
    from data_fixtures import tiny_options
    from test_trainer import small_opts

    from endoufm.datasets.synthetic import make_synthetic_dataset
    from endoufm.training.trainer import Trainer

    data = make_synthetic_dataset(str(tmp_path / "data"), num_sequences=1, frames_per_sequence=8, height=64,
                                  width=80, seed=5)
    opts = small_opts(tiny_options(), data, tmp_path, lambda_mes=0.0, num_epochs=1, batch_size=1, max_steps=2)
    Trainer(opts).train()
    folder = os.path.join(opts.log_dir, opts.model_name, "models", "weights_last")
    capfd.readouterr()
    near = sc.epoch_criteria(folder, data["data_path"], data["split_dir"], 1)  # ±1: every val line has them
    far = sc.epoch_criteria(folder, data["data_path"], data["split_dir"], 50)  # ±50: none has
    assert "imread" not in capfd.readouterr().err
    assert near["wide_lines"] > 0 and far["wide_lines"] == 0
    assert "photometric_wide" in near and "photometric_wide" not in far and "photometric_composed" not in far
    for key in ("val_loss", "photometric", "depth_consistency", "relief", "saturated", "disp_mean",
                "translation_over_depth"):
        assert np.isfinite(far[key]) and abs(far[key] - near[key]) < 1e-6, key
    # the sources ±1 with the directly predicted poses are the photometric criterion's own
    assert abs(near["photometric_wide"] - near["photometric"]) < 1e-5
    results = {"weights_0": dict(far, abs_rel=0.2), "weights_1": dict(far, abs_rel=0.1)}
    summary = sc.summarize(["weights_0", "weights_1"], results, 0)
    assert "photometric_wide" not in summary and summary["photometric"]["picks_epoch"] in (0, 1)
