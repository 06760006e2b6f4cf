import json
import os
import re

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import evaluate_pose
from endoufm.evaluation import pose as P

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REF_PRED = os.path.join(ROOT, "tests", "data", "reference_predictions")


def _random_relative_poses(n, seed=0, t_scale=1.0):
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=0.05, size=(n, 3))).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(n, 3)) * t_scale + np.array([0.0, 0.0, 1.0])
    return poses


def test_snippet_ate_hand_computed():
    gt = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    # orthogonal prediction: LS scale 0, error = sqrt(1) / 2 poses
    assert P.snippet_ate(gt, np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]])) == pytest.approx(0.5)
    # offset and scaled: first-position alignment + scale 0.5 make it exact
    assert P.snippet_ate(gt, np.array([[5.0, 5.0, 5.0], [7.0, 5.0, 5.0]])) == pytest.approx(0.0, abs=1e-12)
    # 3 poses: g = (0,0,0),(1,0,0),(2,0,0); p = (0,0,0),(1,1,0),(2,0,0): s = 5/6,
    # residuals (0,0,0), (-1/6, 5/6, 0), (-1/3, 0, 0) -> sqrt(1/36 + 25/36 + 4/36) / 3
    gt3 = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    p3 = np.array([[0.0, 0, 0], [1, 1, 0], [2, 0, 0]])
    assert P.snippet_ate(gt3, p3) == pytest.approx(np.sqrt(30 / 36) / 3)


def test_rotation_angle_and_re():
    for angle in (0.0, 1e-4, 0.3, 2.0, np.pi - 1e-3):
        R = Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix()
        assert P.rotation_angle(R) == pytest.approx(angle, abs=1e-9)
    Ra = Rotation.from_rotvec([0.1, 0.2, 0.0]).as_matrix()
    Rb = Rotation.from_rotvec([0.1, 0.2, 0.05]).as_matrix()
    expected = (0.0 + np.linalg.norm((Rotation.from_matrix(Ra @ Rb.T)).as_rotvec())) / 2
    assert P.snippet_re(np.stack([np.eye(3), Ra]), np.stack([np.eye(3), Rb])) == pytest.approx(expected)


def test_accumulate_and_camera_centres():
    # camera moving forward (+z) by 1 per frame: camera-f points are at z-1 in camera f+1
    T = np.eye(4)
    T[2, 3] = -1.0
    rel = np.stack([T] * 3)
    np.testing.assert_allclose(P.camera_centres(rel)[:, 2], [0, 1, 2, 3])
    acc = P.accumulate_snippet(rel)
    assert acc.shape == (4, 4, 4)
    np.testing.assert_allclose(acc[:, 2, 3], [0, -1, -2, -3])   # SfMLearner's right-multiplied chain


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(30, 3))
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    dst = 2.5 * src @ R.T + np.array([1.0, -2.0, 3.0])
    s, R_est, t = P.umeyama_alignment(src, dst)
    assert s == pytest.approx(2.5)
    np.testing.assert_allclose(R_est, R, atol=1e-10)
    np.testing.assert_allclose(t, [1.0, -2.0, 3.0], atol=1e-10)


def test_self_and_scaled_copy_give_zero_errors():
    gt = _random_relative_poses(40)
    same = P.evaluate_relative_poses(gt, gt).metrics
    assert same.ate_mean == pytest.approx(0.0, abs=1e-12)
    assert same.re_mean == pytest.approx(0.0, abs=1e-7)
    assert same.trajectory_rmse == pytest.approx(0.0, abs=1e-9)
    assert same.direction_cosine_median == pytest.approx(1.0)
    assert same.num_snippets == 39
    scaled = gt.copy()
    scaled[:, :3, 3] *= 0.01       # monocular scale: 100× smaller translations
    m = P.evaluate_relative_poses(gt, scaled).metrics
    assert m.ate_mean == pytest.approx(0.0, abs=1e-10)
    assert m.trajectory_rmse == pytest.approx(0.0, abs=1e-8)
    assert m.direction_cosine_median == pytest.approx(1.0)


def test_inverted_convention_gives_negative_direction_cosine():
    gt = _random_relative_poses(60, seed=1, t_scale=0.2)
    inverted = np.linalg.inv(gt)
    m = P.evaluate_relative_poses(gt, inverted).metrics
    assert m.direction_cosine_median < -0.5


def test_shape_and_count_errors(tmp_path):
    gt = _random_relative_poses(10)
    with pytest.raises(P.PoseEvalError, match="pred.npz holds 9 poses but gt.npz holds 10"):
        P.evaluate_relative_poses(gt, gt[:9], gt_name="gt.npz", pred_name="pred.npz")
    with pytest.raises(P.PoseEvalError, match="N×4×4"):
        P.evaluate_relative_poses(gt, gt[:, :3], pred_name="p")
    bad = tmp_path / "bad.npz"
    np.savez(bad, poses=gt)
    with pytest.raises(P.PoseEvalError, match="no array 'data'"):
        P.load_relative_poses(str(bad))
    nan = gt.copy()
    nan[4, 0, 0] = np.nan
    with pytest.raises(P.PoseEvalError, match="pose 4 has non-finite"):
        P.evaluate_relative_poses(gt, nan)


def test_save_and_load_roundtrip(tmp_path):
    gt = _random_relative_poses(5)
    path = P.save_relative_poses(str(tmp_path / "p.npz"), gt)
    with np.load(path) as d:
        assert d.files == ["data"] and d["data"].shape == (5, 4, 4)
    np.testing.assert_allclose(P.load_relative_poses(path), gt, atol=1e-6)


@pytest.mark.parametrize("sequence,published", [(1, 0.078), (2, 0.049)])
def test_endodac_reference_predictions_reproduce_published_ate(tmp_path, sequence, published):
    """EndoDAC's published predictions vs the shipped GT give the published 5-frame ATE (paper §IV-E)."""
    out = tmp_path / "ate.json"
    plot = tmp_path / "traj.png"
    metrics = evaluate_pose.main([
        "--pred_poses_file", os.path.join(REF_PRED, f"pred_poses_sequence{sequence}.npz"),
        "--eval_split", f"sequence{sequence}", "--output_json", str(out), "--plot", str(plot)])
    assert abs(metrics["ate_mean"] - published) < 0.002
    assert metrics["num_snippets"] == {1: 409, 2: 832}[sequence]
    assert metrics["direction_cosine_median"] > 0.9      # AF convention, same as the GT
    with open(out) as f:
        saved = json.load(f)
    assert list(saved) == list(P.POSE_SUMMARY_KEYS)
    assert saved["ate_mean"] == pytest.approx(metrics["ate_mean"])
    assert cv2.imread(str(plot)) is not None
    # inverting every prediction: the ATE barely moves, the direction cosine flips
    inv = tmp_path / "inv.npz"
    P.save_relative_poses(str(inv), np.linalg.inv(P.load_relative_poses(
        os.path.join(REF_PRED, f"pred_poses_sequence{sequence}.npz"))))
    m_inv = evaluate_pose.main(["--pred_poses_file", str(inv), "--eval_split", f"sequence{sequence}"])
    assert abs(m_inv["ate_mean"] - metrics["ate_mean"]) < 0.002
    assert m_inv["direction_cosine_median"] < -0.9


def test_cli_errors(tmp_path):
    pred = os.path.join(REF_PRED, "pred_poses_sequence1.npz")
    with pytest.raises(P.PoseEvalError, match="exactly one of"):
        evaluate_pose.main(["--eval_split", "sequence1"])
    with pytest.raises(P.PoseEvalError, match="no GT poses"):
        evaluate_pose.main(["--pred_poses_file", pred])
    with pytest.raises(P.PoseEvalError, match=r"pred_poses_sequence1.npz holds 410 poses but .*gt_poses_sequence2.npz holds 833"):
        evaluate_pose.main(["--pred_poses_file", pred, "--eval_split", "sequence2"])
    with pytest.raises(P.PoseEvalError, match="needs the model path"):
        evaluate_pose.main(["--pred_poses_file", pred, "--eval_split", "sequence1", "--save_pred_poses"])


# ---------------------------------------------------------------------------------------------- model path


def test_model_path_reads_a_pose_split_of_any_name_without_depth_gt(tmp_path, tiny_opts):
    """A user's own pose split (not named test_files_sequence*) over frames that have no depth GT files."""
    from endoufm.checkpoints import build_seeded, save_networks

    weights = save_networks(str(tmp_path / "weights_0"), build_seeded(tiny_opts, ("pose",)), tiny_opts)
    frames_dir = tmp_path / "data" / "dataset2" / "keyframe1" / "image_02" / "data"
    frames_dir.mkdir(parents=True)
    rng = np.random.default_rng(3)
    for f in range(1, 8):
        cv2.imwrite(str(frames_dir / f"{f:010d}.png"), rng.integers(0, 256, (128, 160, 3)).astype(np.uint8))
    split = tmp_path / "my_clip.txt"
    split.write_text("".join(f"dataset2/keyframe1\t{f}\tl\n" for f in range(1, 7)))
    np.savez(tmp_path / "my_clip_poses.npz", data=_random_relative_poses(6, seed=4))
    metrics = evaluate_pose.main(["--load_weights_folder", weights, "--data_path", str(tmp_path / "data"),
                                  "--eval_split", str(split), "--gt_poses_file", str(tmp_path / "my_clip_poses.npz")])
    assert metrics["num_snippets"] == 5 and np.isfinite(metrics["ate_mean"])


def test_model_path_end_to_end(tmp_path, tiny_opts):
    import torch

    from endoufm.checkpoints import build_seeded, load_networks, save_networks
    from endoufm.datasets import build_dataset
    from endoufm.geometry import transformation_from_parameters

    weights = save_networks(str(tmp_path / "weights_0"), build_seeded(tiny_opts, ("pose",)), tiny_opts)
    rng = np.random.default_rng(5)
    frames_dir = tmp_path / "data" / "dataset5" / "keyframe4" / "image_02" / "data"
    frames_dir.mkdir(parents=True)
    for f in range(1, 7):   # lines 1..5 need frames f and f+1
        img = cv2.GaussianBlur(rng.integers(0, 256, (128, 160, 3)).astype(np.uint8), (0, 0), 3)
        cv2.imwrite(str(frames_dir / f"{f:010d}.png"), img)
    split = tmp_path / "test_files_sequence9.txt"
    split.write_bytes("".join(f"dataset5/keyframe4\t{f}\tl\r\n" for f in range(1, 6)).encode())
    gt = _random_relative_poses(5, seed=2)
    np.savez(tmp_path / "gt_poses_sequence9.npz", data=gt)     # found beside the split file
    saved = tmp_path / "pred.npz"
    out = tmp_path / "pose.json"
    metrics = evaluate_pose.main(["--load_weights_folder", weights, "--data_path", str(tmp_path / "data"),
                                  "--eval_split", str(split), "--save_pred_poses", str(saved),
                                  "--output_json", str(out), "--plot", str(tmp_path / "t.png"),
                                  "--batch_size", "2"])
    assert metrics["num_snippets"] == 4 and list(json.load(open(out))) == list(P.POSE_SUMMARY_KEYS)
    pred = P.load_relative_poses(str(saved))
    assert pred.shape == (5, 4, 4)
    # the saved poses are PoseNet([I_f, I_{f+1}]) without inversion
    opts, nets = load_networks(weights, ("pose",))
    opts.data_path, opts.eval_split = str(tmp_path / "data"), str(split)
    ds = build_dataset(opts, "test", is_train=False, frame_ids=[0, 1], check_depth=False)
    with torch.no_grad():
        a, t = nets["pose"](ds[3][("color", 0, 0)][None], ds[3][("color", 1, 0)][None])
        ref = transformation_from_parameters(a, t, invert=False)[0].double().numpy()
    np.testing.assert_allclose(pred[3], ref, rtol=1e-5, atol=1e-6)
    # evaluating the saved file gives the same figures
    again = evaluate_pose.main(["--pred_poses_file", str(saved), "--gt_poses_file",
                                str(tmp_path / "gt_poses_sequence9.npz")])
    assert again == pytest.approx(metrics)
    with pytest.raises(P.PoseEvalError, match=r"test_files_sequence9.txt has 5 lines but .*gt_poses_sequence9.npz holds 6 poses"):
        np.savez(tmp_path / "gt_poses_sequence9.npz", data=np.concatenate([gt, gt[:1]]))
        evaluate_pose.main(["--load_weights_folder", weights, "--data_path", str(tmp_path / "data"),
                            "--eval_split", str(split)])


def test_printed_pose_results_carry_units(capsys):
    """ATE and the trajectory RMSE are in the GT's units (mm for SCARED), RE in radians: the printout says so."""
    evaluate_pose.main(["--pred_poses_file", os.path.join(REF_PRED, "pred_poses_sequence1.npz"),
                        "--eval_split", "sequence1"])
    lines = capsys.readouterr().out.splitlines()
    ate = next(ln for ln in lines if "ATE" in ln)
    re_line = next(ln for ln in lines if ln.strip().startswith("RE"))
    rmse = next(ln for ln in lines if "trajectory RMSE" in ln)
    assert re.search(r"\d \S* ?± \d\S* mm\b", ate), ate
    assert re.search(r"\d rad\b", re_line) and "°" in re_line, re_line
    assert re.search(r"\d mm$", rmse), rmse
