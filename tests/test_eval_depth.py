import csv
import json
import os

import cv2
import numpy as np
import pytest
import torch

import evaluate_depth
from endoufm.evaluation import depth as D

# ---------------------------------------------------------------------------------------------- metrics


def test_metrics_against_hand_computation():
    gt = np.array([1.2, 1.5, 1.9, 2.5])
    pred = np.ones(4)
    m = D.compute_depth_metrics(gt, pred)
    assert m.abs_rel == pytest.approx((0.2 / 1.2 + 0.5 / 1.5 + 0.9 / 1.9 + 1.5 / 2.5) / 4)
    assert m.sq_rel == pytest.approx((0.04 / 1.2 + 0.25 / 1.5 + 0.81 / 1.9 + 2.25 / 2.5) / 4)
    assert m.rmse == pytest.approx(np.sqrt((0.04 + 0.25 + 0.81 + 2.25) / 4))
    logs = [np.log(1.2), np.log(1.5), np.log(1.9), np.log(2.5)]
    assert m.rmse_log == pytest.approx(np.sqrt(sum(v * v for v in logs) / 4))
    # thresholds max(g/p, p/g) = 1.2, 1.5, 1.9, 2.5 vs 1.25, 1.5625, 1.953125
    assert (m.a1, m.a2, m.a3) == (0.25, 0.5, 0.75)
    assert m.abs_diff == pytest.approx((0.2 + 0.5 + 0.9 + 1.5) / 4)
    assert list(m.as_dict()) == list(D.METRIC_NAMES)
    # symmetric thresholds: p/g counts too
    assert D.compute_depth_metrics(np.array([1.0]), np.array([1.2])).a1 == 1.0
    assert D.compute_depth_metrics(np.array([1.0]), np.array([1.3])).a1 == 0.0


def test_metric_errors_and_mean():
    with pytest.raises(D.DepthEvalError, match="no valid pixel"):
        D.compute_depth_metrics(np.array([]), np.array([]))
    with pytest.raises(D.DepthEvalError, match="> 0"):
        D.compute_depth_metrics(np.array([1.0]), np.array([0.0]))
    a = D.compute_depth_metrics(np.array([1.0, 2.0]), np.array([1.0, 2.0]))
    b = D.compute_depth_metrics(np.array([1.0]), np.array([2.0]))
    mean = D.DepthMetrics.mean([a, b])
    assert mean.abs_rel == pytest.approx(0.5) and mean.a1 == pytest.approx(0.5)   # mean over images


# ---------------------------------------------------------------------------------------------- protocol


def test_dataset_protocols_and_overrides():
    assert D.eval_protocol("scared") == D.EvalProtocol(1e-3, 150.0)
    assert D.eval_protocol("hamlyn") == D.EvalProtocol(1.0, 150.0)
    assert D.eval_protocol("servct") == D.EvalProtocol(1.0, 180.0)
    assert D.eval_protocol("endonerf").gt_rescale_max == 150.0
    assert D.eval_protocol("endonerf", gt_rescale_max=0).gt_rescale_max is None
    assert D.eval_protocol("hamlyn", max_depth=300) == D.EvalProtocol(1.0, 300.0)
    with pytest.raises(D.DepthEvalError, match="no evaluation protocol"):
        D.eval_protocol("kitti")
    with pytest.raises(D.DepthEvalError, match="0 < min < max"):
        D.EvalProtocol(10.0, 1.0)


def test_evaluate_frame_protocol_steps():
    gt = np.full((4, 4), 10.0, np.float32)
    gt[0, 0] = 0.0        # invalid
    gt[0, 1] = 200.0      # beyond 150: invalid
    disp = np.full((2, 2), 0.5, np.float32)   # depth 2 everywhere after the bilinear resize
    fr = D.evaluate_frame(disp, gt, D.eval_protocol("scared"), "median", keep_maps=True)
    assert fr.status == "ok" and fr.num_valid == 14
    assert fr.ratio == pytest.approx(5.0)
    assert fr.metrics.abs_rel == pytest.approx(0.0, abs=1e-7)
    assert np.isnan(fr.abs_rel_map[0, 0]) and fr.pred_depth.shape == (4, 4)
    # no scaling: depth 2 vs GT 10
    fr = D.evaluate_frame(disp, gt, D.eval_protocol("scared"), "none")
    assert fr.metrics.abs_rel == pytest.approx(0.8) and np.isnan(fr.ratio)
    # the clamp: a tiny disparity (depth 1e6) is clamped to max_depth 150
    fr = D.evaluate_frame(np.full((4, 4), 1e-6, np.float32), gt, D.eval_protocol("scared"), "none")
    assert fr.metrics.abs_diff == pytest.approx(140.0)


def _metrics_by_hand(g, p):
    """The eight metrics written out (the formulas of the paper's protocol), float64."""
    g, p = np.asarray(g, np.float64), np.asarray(p, np.float64)
    t = np.maximum(g / p, p / g)
    return {"abs_rel": np.mean(np.abs(g - p) / g), "sq_rel": np.mean((g - p) ** 2 / g),
            "rmse": np.sqrt(np.mean((g - p) ** 2)), "rmse_log": np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)),
            "a1": np.mean(t < 1.25), "a2": np.mean(t < 1.25 ** 2), "a3": np.mean(t < 1.25 ** 3),
            "abs_diff": np.mean(np.abs(g - p))}


def _zero_disp_case(seed=0, shape=(20, 30)):
    """GT 10-100 mm (a few invalid pixels) and a noisy disparity at the GT size with 7 exact zeros, 4 of them at
    valid GT pixels."""
    rng = np.random.default_rng(seed)
    gt = rng.uniform(10, 100, shape).astype(np.float32)
    gt[0, :5] = 0.0                                                  # invalid GT
    disp = (0.01 / gt.clip(1) * rng.uniform(0.8, 1.2, shape)).astype(np.float32)
    zeros = [(0, 0), (0, 1), (0, 2), (3, 4), (7, 7), (12, 20), (19, 29)]  # 3 at invalid GT, 4 at valid
    for r, c in zeros:
        disp[r, c] = 0.0
    return gt, disp


def test_zero_disparities_count_as_max_depth_after_median_scaling():
    gt, disp = _zero_disp_case()
    lo, hi = 1e-3, 150.0
    # by hand: the same prediction with the zero pixels at the clamped depth max_depth. Their depth is "larger
    # than any other" for the median (1e30 here) and max_depth after scaling and the clamp
    valid = (gt > lo) & (gt < hi)
    g, d = gt[valid].astype(np.float64), disp[valid].astype(np.float64)
    zero = d == 0
    depth = np.where(zero, 1e30, 1.0 / np.where(zero, 1.0, d))
    ratio = np.median(g) / np.median(depth)
    p = np.clip(depth * ratio, lo, hi)
    assert np.all(p[zero] == hi) and zero.sum() == 4
    expected = _metrics_by_hand(g, p)

    ev = D.DepthEvaluator(D.EvalProtocol(lo, hi), "median", allow_zero_disp=True)
    fr = ev.add(disp, gt, 0, "f0", keep_maps=True)
    assert fr.status == "ok" and (fr.num_zero_disp, fr.num_zero_valid) == (7, 4)
    assert fr.ratio == pytest.approx(ratio, rel=1e-9)
    for k, v in expected.items():
        assert getattr(fr.metrics, k) == pytest.approx(v, rel=1e-9, abs=1e-12), k
    assert fr.pred_depth[3, 4] == hi and fr.abs_rel_map[3, 4] == pytest.approx(abs(hi - gt[3, 4]) / gt[3, 4])
    ev.add(np.full((20, 30), 0.0005, np.float32), gt, 1, "f1")       # no zero
    summary = ev.finish().summary()
    assert (summary["zero_disp_frames"], summary["zero_disp_pixels"], summary["zero_disp_valid_pixels"]) == (1, 7, 4)
    # without scaling too: depth 1/0 = inf, clamped to max_depth
    fr = D.evaluate_frame(disp, gt, D.EvalProtocol(lo, hi), "none", allow_zero_disp=True)
    p_none = np.clip(np.where(zero, hi, 1.0 / np.where(zero, 1.0, d)), lo, hi)
    assert fr.metrics.abs_rel == pytest.approx(_metrics_by_hand(g, p_none)["abs_rel"], rel=1e-9)


def test_zero_disparities_stay_errors_where_the_prediction_is_broken():
    gt, disp = _zero_disp_case()
    protocol = D.eval_protocol("scared")
    # the checkpoint path (the default): its disparities are > 0 by construction, a zero is a fault
    with pytest.raises(D.DepthEvalError, match=r"frame 4 \(a b\): the predicted disparity has 7 non-positive"):
        D.evaluate_frame(disp, gt, protocol, "median", index=4, name="a b")
    cases = [(np.zeros_like(disp), r"frame 4 \(a b\): the predicted disparity is zero everywhere \(600 pixels\)"),
             (np.where(disp == 0, -1e-3, disp).astype(np.float32), r"frame 4 \(a b\): .* 7 negative value"),
             (np.where(np.arange(disp.size).reshape(disp.shape) % 2 == 0, 0, disp).astype(np.float32),
              r"frame 4 \(a b\): \d+ of the \d+ valid pixels have zero disparity \(half or more\)")]
    for alignment in ("median", "none"):
        for bad, message in cases[:2]:
            with pytest.raises(D.DepthEvalError, match=message):
                D.evaluate_frame(bad, gt, protocol, alignment, index=4, name="a b", allow_zero_disp=True)
    with pytest.raises(D.DepthEvalError, match=cases[2][1]):
        D.evaluate_frame(cases[2][0], gt, protocol, "median", index=4, name="a b", allow_zero_disp=True)
    nan = disp.copy()
    nan[5, 5] = np.nan
    with pytest.raises(D.DepthEvalError, match="frame 4 .*non-finite"):
        D.evaluate_frame(nan, gt, protocol, "median", index=4, name="a b", allow_zero_disp=True)


def test_resize_is_cv2_bilinear():
    disp = np.random.default_rng(0).random((8, 10)).astype(np.float32)
    np.testing.assert_array_equal(D.resize_disparity(disp, (16, 20)),
                                  cv2.resize(disp, (20, 16), interpolation=cv2.INTER_LINEAR))


def test_median_scaling_invariance():
    rng = np.random.default_rng(1)
    gt = rng.uniform(5, 100, (32, 40)).astype(np.float32)
    disp = (1.0 / gt * rng.uniform(0.8, 1.2, gt.shape)).astype(np.float32)
    base = D.evaluate_frame(disp, gt, D.eval_protocol("scared"))
    for k in (0.01, 3.0, 250.0):
        other = D.evaluate_frame(disp * np.float32(k), gt, D.eval_protocol("scared"))
        for name in D.METRIC_NAMES:
            assert getattr(other.metrics, name) == pytest.approx(getattr(base.metrics, name), rel=1e-5)
        assert other.ratio == pytest.approx(base.ratio * k, rel=1e-5)


def test_lstsq_alignment_recovers_affine_inverse_depth():
    rng = np.random.default_rng(2)
    gt = rng.uniform(5, 100, (16, 20))
    relative = 3.0 * (1.0 / gt) + 0.02            # affine in inverse depth (what Depth Anything predicts)
    s, t = D.fit_scale_shift_inverse_depth(relative, gt)
    assert s == pytest.approx(1 / 3.0) and t == pytest.approx(-0.02 / 3.0)
    fr = D.evaluate_frame(relative.astype(np.float32), gt.astype(np.float32), D.eval_protocol("scared"), "lstsq")
    assert fr.metrics.abs_rel < 1e-4 and fr.scale == pytest.approx(1 / 3.0, rel=1e-4)
    # median scaling cannot undo the shift
    assert D.evaluate_frame(relative.astype(np.float32), gt.astype(np.float32),
                            D.eval_protocol("scared"), "median").metrics.abs_rel > 0.05


def test_lstsq_counts_the_frames_it_fits_with_an_inverted_relief():
    """A negative scale fits near where the scene is far and can still score well: the summary counts such
    frames and the printed table names them (median scaling has no sign to flip: 0)."""
    gt = np.tile(np.linspace(40.0, 60.0, 20), (16, 1))
    inverted = -(1.0 / gt) + 0.1                  # a relief running the wrong way, affine in inverse depth
    right = 1.0 / gt
    for alignment, expected in (("lstsq", 1), ("median", 0)):
        ev = D.DepthEvaluator(D.eval_protocol("scared"), alignment)
        ev.add(inverted.astype(np.float32), gt.astype(np.float32), 0)
        ev.add(right.astype(np.float32), gt.astype(np.float32), 1)
        summary = ev.finish().summary()
        assert summary["negative_scale_frames"] == expected
        assert ("negative scale" in D.format_depth_table(summary)) == bool(expected)
    assert summary["abs_rel"] > 0.05  # median scaling does not hide the inversion
    lstsq = D.DepthEvaluator(D.eval_protocol("scared"), "lstsq")
    lstsq.add(inverted.astype(np.float32), gt.astype(np.float32), 0)
    assert lstsq.finish().summary()["abs_rel"] < 1e-4  # the scale-and-shift fit does: hence the count


def test_endonerf_gt_rescaled_per_frame():
    gt = np.array([[0.0, 1.0], [2.0, 4.0]], np.float32)        # unknown stereo scale, max 4 -> 150
    fr = D.evaluate_frame(np.full((2, 2), 1.0, np.float32), gt, D.eval_protocol("endonerf"), "median",
                          keep_maps=True)
    np.testing.assert_allclose(fr.gt_depth, gt * 150 / 4)
    assert fr.num_valid == 2    # 150 is not < 150; 0 invalid


def test_frames_without_gt_are_listed_not_dropped():
    ev = D.DepthEvaluator(D.eval_protocol("scared"))
    ev.add(np.ones((2, 2), np.float32), np.full((2, 2), 5.0), 0, "a")
    ev.add(np.ones((2, 2), np.float32), np.zeros((2, 2)), 1, "b")
    res = ev.finish()
    assert [f.name for f in res.frames_without_gt] == ["b"]
    assert res.summary()["num_images"] == 1
    empty = D.DepthEvaluator(D.eval_protocol("scared"))
    empty.add(np.ones((2, 2), np.float32), np.zeros((2, 2)), 0)
    with pytest.raises(D.DepthEvalError, match="no frame has valid GT"):
        empty.finish()
    with pytest.raises(D.DepthEvalError, match="frame 3 .x.: the predicted disparity has non-finite"):
        D.evaluate_frame(np.full((2, 2), np.nan), np.ones((2, 2)), D.eval_protocol("scared"), index=3, name="x")


# ---------------------------------------------------------------------------------------------- --ext_disp_to_eval

MOTORCYCLE_F, MOTORCYCLE_B, MOTORCYCLE_DOFFS = 3979.911, 193.001, 124.343   # Middlebury 2014 calib.txt


@pytest.fixture(scope="module")
def motorcycle_depth():
    """Middlebury motorcycle GT disparity → depth in mm (0 where the GT disparity is missing)."""
    from skimage.data import stereo_motorcycle

    _, _, disp = stereo_motorcycle()
    disp = disp.astype(np.float64)
    depth = np.zeros_like(disp)
    ok = np.isfinite(disp)
    depth[ok] = MOTORCYCLE_B * MOTORCYCLE_F / (disp[ok] + MOTORCYCLE_DOFFS)
    return depth.astype(np.float32)


def _write_split(folder, n):
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, "test_files.txt")
    with open(path, "w") as f:
        for i in range(n):
            f.write(f"scene1/keyframe1\t{i + 1}\tl\n")
    return path


def _reference_abs_rel(gt, disp, lo, hi):
    """Direct numpy computation of the protocol (paper §IV-A) on one full-resolution frame."""
    mask = (gt > lo) & (gt < hi)
    g = gt[mask].astype(np.float64)
    p = 1.0 / disp[mask].astype(np.float64)
    p *= np.median(g) / np.median(p)
    p = np.clip(p, lo, hi)
    return np.mean(np.abs(g - p) / g), np.median(g) / np.median(1.0 / disp[mask].astype(np.float64))


def test_ext_disp_motorcycle_end_to_end(tmp_path, motorcycle_depth):
    gt = motorcycle_depth
    valid = gt > 0
    assert valid.mean() > 0.5 and 1000 < np.median(gt[valid]) < 10000
    rng = np.random.default_rng(0)
    fill = np.where(valid, gt, np.median(gt[valid]))
    scaled = (0.37 / fill).astype(np.float32)                                  # 1/depth × 0.37
    noised = (1.0 / fill * rng.uniform(0.9, 1.1, gt.shape)).astype(np.float32)
    empty_gt = np.zeros_like(gt)
    split = _write_split(str(tmp_path), 3)
    np.savez(tmp_path / "gt_depths.npz", data=np.stack([gt, gt, empty_gt]))     # default: beside the split file
    disps = tmp_path / "disps.npy"
    np.save(disps, np.stack([scaled, noised, noised]))
    out = tmp_path / "res" / "scores.json"
    vis = tmp_path / "vis"
    summary = evaluate_depth.main([
        "--ext_disp_to_eval", str(disps), "--eval_split", split, "--eval_min_depth", "1", "--eval_max_depth",
        "10000", "--output_json", str(out), "--visualize_dir", str(vis)])
    expected, ratio = _reference_abs_rel(gt, noised, 1.0, 10000.0)
    per_image = list(csv.DictReader(open(tmp_path / "res" / "scores_per_image.csv")))
    assert [r["status"] for r in per_image] == ["ok", "ok", "no_valid_gt"]
    assert float(per_image[0]["abs_rel"]) == pytest.approx(0.0, abs=1e-6)       # scaled copy: invariant
    assert float(per_image[0]["a1"]) == 1.0
    assert float(per_image[0]["ratio"]) == pytest.approx(0.37, rel=1e-5)      # pred depth = depth / 0.37
    assert float(per_image[1]["abs_rel"]) == pytest.approx(expected, rel=1e-5)
    assert float(per_image[1]["ratio"]) == pytest.approx(ratio, rel=1e-5)
    assert int(per_image[1]["num_valid"]) == int(valid.sum())
    assert summary["num_images"] == 2
    assert summary["abs_rel"] == pytest.approx(expected / 2, rel=1e-5)
    saved = json.load(open(out))
    assert list(saved) == list(D.SUMMARY_KEYS)
    assert saved["ratio_median"] == pytest.approx(np.median([0.37, ratio]), rel=1e-5)
    for suffix in ("_depth.png", "_gt.png", "_abs_rel.png", "_montage.png"):
        assert cv2.imread(str(vis / f"00001{suffix}")) is not None
    # the raw arrays at GT size: the aligned prediction and its Abs Rel map |pred − gt| / gt (NaN without GT)
    pred_depth, abs_rel = np.load(vis / "00001_depth.npy"), np.load(vis / "00001_abs_rel.npy")
    assert pred_depth.shape == abs_rel.shape == gt.shape
    in_range = (gt > 1) & (gt < 10000)
    np.testing.assert_allclose(abs_rel[in_range], np.abs(pred_depth - gt)[in_range] / gt[in_range], rtol=1e-5)
    assert np.isnan(abs_rel[~in_range]).all()
    np.testing.assert_array_equal(np.load(vis / "00001_gt.npy"), gt)
    summary_md = (vis / "summary.md").read_text()
    assert "| abs_rel |" in summary_md and "00001_montage.png" in summary_md
    # the no-GT frame must be an error when asked
    with pytest.raises(D.DepthEvalError, match=r"1 of 3 frames have no valid GT .*2 \(scene1/keyframe1 3 l\)"):
        evaluate_depth.main(["--ext_disp_to_eval", str(disps), "--eval_split", split, "--eval_min_depth", "1",
                             "--eval_max_depth", "10000", "--on_missing_gt", "error"])


def test_ext_disp_without_median_scaling(tmp_path, motorcycle_depth):
    gt = motorcycle_depth
    fill = np.where(gt > 0, gt, 1000.0)
    split = _write_split(str(tmp_path), 1)
    gt_file = tmp_path / "other_gt.npz"
    np.savez(gt_file, data=gt[None])
    disps = tmp_path / "d.npy"
    np.save(disps, (2.0 / fill)[None].astype(np.float32))      # depth / 2
    s = evaluate_depth.main(["--ext_disp_to_eval", str(disps), "--gt_depths", str(gt_file), "--eval_split", split,
                             "--eval_min_depth", "1", "--eval_max_depth", "10000", "--disable_median_scaling"])
    assert s["abs_rel"] == pytest.approx(0.5, rel=1e-5)
    assert s["ratio_median"] is None and s["ratio_std"] is None


def test_ext_disp_with_zero_disparities_end_to_end(tmp_path):
    gt, disp = _zero_disp_case(1)
    split = _write_split(str(tmp_path), 2)
    np.savez(tmp_path / "gt_depths.npz", data=np.stack([gt, gt]))
    disps = tmp_path / "d.npy"
    clean = np.where(disp == 0, 0.0004, disp).astype(np.float32)
    np.save(disps, np.stack([disp, clean]))
    out = tmp_path / "scores.json"
    summary = evaluate_depth.main(["--ext_disp_to_eval", str(disps), "--eval_split", split,
                                   "--output_json", str(out)])
    valid = (gt > 1e-3) & (gt < 150)
    g, d = gt[valid].astype(np.float64), disp[valid].astype(np.float64)
    zero = d == 0
    depth = np.where(zero, 1e30, 1.0 / np.where(zero, 1.0, d))
    p = np.clip(depth * np.median(g) / np.median(depth), 1e-3, 150.0)
    rows = list(csv.DictReader(open(tmp_path / "scores_per_image.csv")))
    assert [(r["zero_disp"], r["zero_disp_valid"]) for r in rows] == [("7", "4"), ("0", "0")]
    assert float(rows[0]["abs_rel"]) == pytest.approx(_metrics_by_hand(g, p)["abs_rel"], rel=1e-9)
    saved = json.load(open(out))
    nested = ("ci95", "bootstrap")  # the bootstrap interval (issue #22): dictionaries
    assert list(saved) == list(D.SUMMARY_KEYS)
    assert {k: v for k, v in saved.items() if k not in nested} == pytest.approx(
        {k: v for k, v in summary.items() if k not in nested})
    assert saved["ci95"] == summary["ci95"]
    assert (saved["zero_disp_frames"], saved["zero_disp_pixels"], saved["zero_disp_valid_pixels"]) == (1, 7, 4)
    # a frame that is zero everywhere is refused, naming it, and the earlier outputs stay
    before = out.read_bytes()
    np.save(disps, np.stack([clean, np.zeros_like(disp)]))
    with pytest.raises(D.DepthEvalError, match=r"frame 1 \(scene1/keyframe1 2 l\): the predicted disparity is zero "
                                               r"everywhere"):
        evaluate_depth.main(["--ext_disp_to_eval", str(disps), "--eval_split", split, "--output_json", str(out)])
    assert out.read_bytes() == before


def test_ext_disp_count_and_size_errors(tmp_path):
    split = _write_split(str(tmp_path), 2)
    gt = np.full((2, 8, 10), 20.0, np.float32)
    np.savez(tmp_path / "gt_depths.npz", data=gt)
    three = tmp_path / "three.npy"
    np.save(three, np.ones((3, 8, 10), np.float32))
    with pytest.raises(D.DepthEvalError, match=r"three.npy holds 3 disparities but .*gt_depths.npz holds 2 GT"):
        evaluate_depth.main(["--ext_disp_to_eval", str(three), "--eval_split", split])
    transposed = tmp_path / "transposed.npy"
    np.save(transposed, np.ones((2, 10, 8), np.float32))
    with pytest.raises(D.DepthEvalError, match=r"frame 0 \(scene1/keyframe1 1 l\): disparity 10×8 from .*transposed"):
        evaluate_depth.main(["--ext_disp_to_eval", str(transposed), "--eval_split", split])
    s = evaluate_depth.main(["--ext_disp_to_eval", str(transposed), "--eval_split", split, "--allow_aspect_change"])
    assert s["num_images"] == 2
    flat = tmp_path / "flat.npy"
    np.save(flat, np.ones((2, 80), np.float32))
    with pytest.raises(D.DepthEvalError, match="expected disparities N×h×w"):
        evaluate_depth.main(["--ext_disp_to_eval", str(flat), "--eval_split", split])
    split3 = _write_split(str(tmp_path / "s3"), 3)
    with pytest.raises(D.DepthEvalError, match=r"gt_depths.npz holds 2 GT frames but the split .* has 3 lines"):
        evaluate_depth.main(["--ext_disp_to_eval", str(three), "--eval_split", split3,
                             "--gt_depths", str(tmp_path / "gt_depths.npz")])
    with pytest.raises(D.DepthEvalError, match="exactly one of"):
        evaluate_depth.main(["--eval_split", split])


# ---------------------------------------------------------------------------------------------- baseline model


def test_depth_anything_relative_loads_official_layout_strictly(tmp_path):
    import json as _json

    from endoufm.networks.depth_anything import DepthAnythingRelative, load_depth_anything_relative
    from endoufm.networks.pretrained.common import CheckpointKeyError

    keys_file = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "checkpoint_keys",
                             "depth_anything_v1_vitb14.json")
    official = _json.load(open(keys_file))  # every official key and shape, output_conv1/2 included
    with torch.device("meta"):     # shapes only, no weights allocated
        own = {k: list(v.shape) for k, v in DepthAnythingRelative("vitb", "v1").state_dict().items()}
    assert own == official
    net = DepthAnythingRelative("tiny", "v1")
    path = tmp_path / "da_tiny.pth"
    torch.save({("encoder." + k[len("pretrained."):] if k.startswith("pretrained.") else k): v
                for k, v in net.state_dict().items()}, path)           # the authors' re-keyed variant
    loaded = load_depth_anything_relative(str(path), "tiny", "v1")
    x = torch.randn(1, 3, 28, 42)
    torch.testing.assert_close(loaded(x), net.eval()(x))
    assert loaded(x).shape == (1, 1, 28, 42) and (loaded(x) >= 0).all()
    state = net.state_dict()
    state.pop("depth_head.scratch.output_conv2.2.weight")
    torch.save(state, path)
    with pytest.raises(CheckpointKeyError, match="output_conv2.2.weight"):
        load_depth_anything_relative(str(path), "tiny", "v1")


# ---------------------------------------------------------------------------------------------- model path


def _tiny_weights(folder, tiny_opts, res_dsc_blocks=None):
    from endoufm.checkpoints import build_seeded, save_networks

    opts = tiny_opts
    if res_dsc_blocks is not None:
        import copy

        opts = copy.copy(tiny_opts)
        opts.res_dsc_blocks = res_dsc_blocks
    nets = build_seeded(opts, ("depth", "pose"))
    return save_networks(str(folder), nets, opts)


def _tiny_scared(root, frames, size=(128, 160)):
    """SCARED in the 'af' layout: dataset1/keyframe1/image_02/data/{f:010d}.png, smooth random frames."""
    rng = np.random.default_rng(5)
    folder = os.path.join(root, "dataset1", "keyframe1", "image_02", "data")
    os.makedirs(folder, exist_ok=True)
    for f in frames:
        img = cv2.GaussianBlur(rng.integers(0, 256, (size[0], size[1], 3)).astype(np.uint8), (0, 0), 3)
        cv2.imwrite(os.path.join(folder, f"{f:010d}.png"), img)
    return root


def test_model_path_end_to_end(tmp_path, tiny_opts):
    from endoufm.checkpoints import load_networks
    from endoufm.datasets import build_dataset
    from endoufm.geometry import disp_to_depth
    from endoufm.networks.pretrained.common import CheckpointKeyError

    weights = _tiny_weights(tmp_path / "weights_0", tiny_opts)
    data = _tiny_scared(str(tmp_path / "data"), range(1, 4))
    split_dir = tmp_path / "split"
    split_dir.mkdir()
    split = split_dir / "test_files.txt"
    split.write_text("".join(f"dataset1/keyframe1\t{f}\tl\n" for f in range(1, 4)))
    rng = np.random.default_rng(0)
    gt = rng.uniform(10, 100, (3, 64, 80)).astype(np.float32)
    gt[2, :, :40] = 0.0
    np.savez(split_dir / "gt_depths.npz", data=gt)
    out = tmp_path / "eval" / "depth.json"
    disps = tmp_path / "disps.npy"
    vis = tmp_path / "vis"
    summary = evaluate_depth.main(["--load_weights_folder", str(weights), "--data_path", data, "--eval_split",
                                   str(split), "--output_json", str(out), "--save_pred_disps", str(disps),
                                   "--visualize_dir", str(vis), "--batch_size", "2"])
    assert summary["num_images"] == 3 and list(json.load(open(out))) == list(D.SUMMARY_KEYS)
    assert summary["zero_disp_pixels"] == 0  # scaled disparities are >= 1/max_depth: nothing to report
    saved = np.load(disps)
    assert saved.shape == (3, 128, 160) and saved.dtype == np.float32
    # the saved disparities are the checkpoint's scaled disparities of the dataset's frames
    opts, nets = load_networks(str(weights), ("depth",))
    opts.data_path, opts.eval_split, opts.frame_ids = data, str(split), [0]
    ds = build_dataset(opts, "test", is_train=False, check_depth=False)
    with torch.no_grad():
        ref = disp_to_depth(nets["depth"](ds[1][("color", 0, 0)][None])[("disp", 0)], opts.min_depth,
                            opts.max_depth)[0][0, 0].numpy()
    np.testing.assert_allclose(saved[1], ref, rtol=1e-5, atol=1e-6)
    assert 1 / opts.max_depth <= saved.min() and saved.max() <= 1 / opts.min_depth
    # the same numbers through --ext_disp_to_eval (no model, no images)
    again = evaluate_depth.main(["--ext_disp_to_eval", str(disps), "--eval_split", str(split)])
    for k in D.METRIC_NAMES:
        assert again[k] == pytest.approx(summary[k], rel=1e-6)
    assert cv2.imread(str(vis / "00002_input.png")).shape[:2] == (64, 80)  # the frame at the GT size
    for suffix in ("_depth.png", "_gt.png", "_abs_rel.png", "_montage.png"):  # figures with colour bars
        assert cv2.imread(str(vis / f"00002{suffix}")) is not None
    for suffix in ("_depth.npy", "_gt.npy", "_abs_rel.npy"):                  # the raw arrays at the GT size
        assert np.load(vis / f"00002{suffix}").shape == (64, 80)
    # a checkpoint of another architecture fails loudly, naming the file
    other = _tiny_weights(tmp_path / "weights_other", tiny_opts, res_dsc_blocks=[1])
    with open(os.path.join(other, "opts.json")) as f:
        stored = json.load(f)
    stored["res_dsc_blocks"] = [1, 3]
    with open(os.path.join(other, "opts.json"), "w") as f:
        json.dump(stored, f)
    with pytest.raises(CheckpointKeyError, match="depth.pth"):
        evaluate_depth.main(["--load_weights_folder", str(other), "--data_path", data, "--eval_split", str(split)])


def _zero_corner(out):
    """The baseline's output with its top-left 2×3 pixels set to 0."""
    out = out.clone()
    out[..., :2, :3] = 0.0
    return out


def test_baseline_path_end_to_end(tmp_path, monkeypatch):
    from endoufm.networks.depth_anything import DepthAnythingRelative

    data = _tiny_scared(str(tmp_path / "data"), range(1, 3))
    split = tmp_path / "test_files.txt"
    split.write_text("dataset1/keyframe1\t1\tl\ndataset1/keyframe1\t2\tl\n")
    np.savez(tmp_path / "gt_depths.npz", data=np.random.default_rng(0).uniform(10, 100, (2, 32, 40)).astype(np.float32))
    ckpt = tmp_path / "da.pth"
    torch.save(DepthAnythingRelative("tiny", "v1").state_dict(), ckpt)
    common = ["--baseline", "depth_anything", "--depth_anything_ckpt", str(ckpt), "--depth_encoder", "tiny",
              "--data_path", data, "--eval_split", str(split), "--baseline_size", "42", "--num_workers", "0"]
    med = evaluate_depth.main(common + ["--save_pred_disps", str(tmp_path / "da.npy")])
    assert med["num_images"] == 2 and med["ratio_median"] is not None
    assert np.load(tmp_path / "da.npy").shape == (2, 42, 56)      # Depth Anything's own input size
    assert med["zero_disp_pixels"] == 0
    lsq = evaluate_depth.main(common + ["--baseline_alignment", "lstsq"])
    assert lsq["ratio_median"] is None and lsq["num_images"] == 2
    # Depth Anything's head ends in a ReLU: exact zeros (here forced on 6 pixels of every frame, from outside)
    # follow the protocol (infinite depth, max_depth after the clamp) instead of stopping at frame 0
    import endoufm.evaluation.run_depth as R

    real = R.load_depth_anything_relative

    def with_zeros(*args, **kwargs):
        net = real(*args, **kwargs)
        net.register_forward_hook(lambda module, inputs, out: _zero_corner(out))
        return net
    monkeypatch.setattr(R, "load_depth_anything_relative", with_zeros)
    out = tmp_path / "zeros.json"
    zeros = evaluate_depth.main(common + ["--save_pred_disps", str(tmp_path / "z.npy"), "--output_json", str(out)])
    saved = np.load(tmp_path / "z.npy")
    assert (saved[:, :2, :3] == 0).all() and int((saved == 0).sum()) == 12
    assert zeros["zero_disp_pixels"] == 12 and zeros["zero_disp_frames"] == 2 and zeros["num_images"] == 2
    # the expected numbers by hand from the saved disparities: resize to the GT size, 1/d (inf at 0), median ratio,
    # clamp
    gt_all = np.load(tmp_path / "gt_depths.npz")["data"]
    abs_rels = []
    for k in range(2):
        d = cv2.resize(saved[k], (40, 32), interpolation=cv2.INTER_LINEAR).astype(np.float64)
        g = gt_all[k].astype(np.float64)
        depth = np.where(d == 0, 1e30, 1.0 / np.where(d == 0, 1.0, d))
        p = np.clip(depth * np.median(g) / np.median(depth), 1e-3, 150.0)
        abs_rels.append(_metrics_by_hand(g, p)["abs_rel"])
    assert zeros["abs_rel"] == pytest.approx(np.mean(abs_rels), rel=1e-6)
    with pytest.raises(D.DepthEvalError, match="needs --depth_anything_ckpt"):
        evaluate_depth.main([a for a in common if a not in ("--depth_anything_ckpt", str(ckpt))])
