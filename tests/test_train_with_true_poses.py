"""benchmarks/train_with_true_poses.py: each sample carries the true motion P(f)·P(0)⁻¹ (P world-to-camera, the
warp's convention), mirrored in x for a flipped sample, and the step's poses are those, not the pose net's."""

import importlib.util
import os

import cv2
import numpy as np
import torch
from data_fixtures import make_scared, opts_for, write_frame_data, write_split

from endoufm.datasets import base as base_mod
from endoufm.datasets import build_dataset

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("train_with_true_poses",
                                               os.path.join(ROOT, "benchmarks", "train_with_true_poses.py"))
twp = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(twp)
FOLDER = "dataset1/keyframe1"


def _world_to_camera(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    P = np.eye(4)
    P[:3, :3] = q * np.sign(np.linalg.det(q))
    P[:3, 3] = rng.normal(scale=20.0, size=3)
    return P


def _dataset(tmp_path, monkeypatch, flip: bool):
    rng = np.random.default_rng(0)
    data = str(tmp_path / "data")
    paths = make_scared(data, "af", (FOLDER,), range(1, 5))
    poses = {}
    for frame, path in sorted((f, p) for (_, f), p in paths.items()):
        cv2.imwrite(path, rng.integers(0, 255, size=(64, 80, 3), dtype=np.uint8))  # textured frames
        poses[frame] = _world_to_camera(rng)
        write_frame_data(os.path.join(data, FOLDER, "image_02", "data", "frame_data",
                                      f"frame_data{frame - 1:06d}.json"), poses[frame])
    split = tmp_path / "split"
    for name in ("train", "val", "test"):
        write_split(str(split / f"{name}_files.txt"), [(FOLDER, 2, "l")])
    monkeypatch.setattr(base_mod, "JITTER_PROB", -1.0)
    monkeypatch.setattr(base_mod, "FLIP_PROB", 1.1 if flip else -1.0)
    ds = build_dataset(opts_for(data_path=data, split=str(split)), "train", is_train=True)
    return twp.WithTrueMotion(ds, data, scale=0.5), poses


def _expected(poses, f, mirror: bool) -> np.ndarray:
    T = poses[2 + f] @ np.linalg.inv(poses[2])  # frame-0 camera → frame-f camera
    T[:3, 3] *= 0.5
    if mirror:
        F = np.diag([-1.0, 1.0, 1.0, 1.0])
        T = F @ T @ F
    return T


def test_samples_carry_the_true_motion(tmp_path, monkeypatch):
    ds, poses = _dataset(tmp_path, monkeypatch, flip=False)
    sample = ds[0]
    for f in (-1, 1):
        np.testing.assert_allclose(sample[("true_pose", f)].numpy(), _expected(poses, f, False), atol=1e-4)


def test_a_flipped_sample_carries_the_mirrored_motion(tmp_path, monkeypatch):
    ds, poses = _dataset(tmp_path, monkeypatch, flip=True)
    sample = ds[0]
    for f in (-1, 1):
        got = sample[("true_pose", f)].numpy()
        np.testing.assert_allclose(got, _expected(poses, f, True), atol=1e-4)
        assert not np.allclose(got, _expected(poses, f, False), atol=1e-3)


def test_the_step_uses_the_batch_motion_not_the_pose_net():
    T = torch.eye(4)[None].repeat(2, 1, 1)
    T[:, 0, 3] = 3.0

    def pose_net(*_):
        raise AssertionError("the pose net was called")

    poses = twp.true_poses(pose_net, {("true_pose", -1): T, ("true_pose", 1): -T}, [0, -1, 1])
    assert set(poses) == {-1, 1} and torch.equal(poses[-1], T) and torch.equal(poses[1], -T)


def test_a_bad_true_pose_scale_is_one_error_line():
    import pytest

    for bad in (["--true_pose_scale"], ["--true_pose_scale", "zero"], ["--true_pose_scale", "0"]):
        with pytest.raises(SystemExit, match="--true_pose_scale needs a positive number"):
            twp.main(bad)


# --true_motion_form: the true motion without its rotation, or the translation-only motion fitted to its pixel motion


def _rotation(axis, degrees) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = np.deg2rad(degrees)
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def _scene(tmp_path, frames=range(1, 5)):
    """A SCARED-layout folder whose frames see a tilted plane: frame_data (pose, KL in pixels) and scene_points."""
    from endoufm.datasets.synthetic import _write_tiff_points

    data = str(tmp_path / "scene")
    h, w = 48, 64
    K = np.array([[52.0, 0, 32.0], [0, 50.0, 24.0], [0, 0, 1.0]])
    v, u = np.mgrid[0:h, 0:w].astype(float)
    depth = 40.0 + 0.4 * v + 0.1 * u  # a plane, farther towards the bottom and right
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    for k in frames:
        pose = np.eye(4)
        pose[:3, :3] = _rotation([0.3, 1.0, 0.2], 1.5 * k)
        pose[:3, 3] = [2.0 * k, -0.5 * k, 0.3 * k]
        folder = os.path.join(data, FOLDER, "data")
        os.makedirs(os.path.join(folder, "frame_data"), exist_ok=True)
        with open(os.path.join(folder, "frame_data", f"frame_data{k - 1:06d}.json"), "w") as f:
            import json

            json.dump({"camera-pose": pose.tolist(), "camera-calibration": {"KL": K.tolist(), "DL": [0] * 5}}, f)
        _write_tiff_points(os.path.join(folder, "scene_points", f"scene_points{k - 1:06d}.tiff"),
                           (rays * depth[..., None]).astype(np.float32))
    return data, K, rays * depth[..., None]


def _pixels(T, X, K):
    q = (X @ T[:3, :3].T + T[:3, 3]) @ K.T
    return q[..., :2] / q[..., 2:]


def test_no_rotation_keeps_the_translation_and_drops_the_rotation():
    from benchmarks.common.motion import motion_in_form

    T = np.eye(4)
    T[:3, :3] = _rotation([1, 0, 0], 2.0)
    T[:3, 3] = [1.0, 2.0, 3.0]
    got = motion_in_form(T, "no_rotation")
    np.testing.assert_array_equal(got[:3, :3], np.eye(3))
    np.testing.assert_array_equal(got[:3, 3], T[:3, 3])
    assert motion_in_form(T, "full") is T


def test_translation_fit_is_the_least_squares_translation_of_the_pixel_motion(tmp_path):
    from benchmarks.common.motion import frame_points, translation_fit

    data, K, X = _scene(tmp_path)
    points, K_read = frame_points(data, FOLDER, 2, stride=1)
    np.testing.assert_allclose(K_read, K)
    np.testing.assert_allclose(points.T.reshape(X.shape), X, rtol=1e-5)  # every pixel, the plane's points
    T = np.eye(4)
    T[:3, :3] = _rotation([0.2, 1.0, 0.0], 1.5)
    T[:3, 3] = [1.5, -0.4, 0.8]
    fit = translation_fit(T, points, K)
    np.testing.assert_array_equal(fit[:3, :3], np.eye(3))

    def mse(t):
        M = np.eye(4)
        M[:3, 3] = t
        return float(((_pixels(M, X, K) - _pixels(T, X, K)) ** 2).sum(-1).mean())

    best = mse(fit[:3, 3])
    for step in np.eye(3):  # a minimum: every nudge of the translation moves the pixels farther
        for sign in (-1.0, 1.0):
            assert mse(fit[:3, 3] + sign * 1e-3 * step) > best
    assert best < mse(T[:3, 3])  # better than keeping the true translation without its rotation
    pure = np.eye(4)
    pure[:3, 3] = [0.7, 0.2, -0.5]
    np.testing.assert_allclose(translation_fit(pure, points, K), pure, atol=1e-6)  # no rotation: the truth


def test_samples_carry_the_motion_in_the_form_and_a_missing_depth_is_one_error_line(tmp_path, monkeypatch):
    import pytest

    from benchmarks.common.motion import frame_points, motion_in_form, true_motion

    data, K, _ = _scene(tmp_path)
    ds, _ = _dataset(tmp_path, monkeypatch, flip=False)
    for form in ("no_rotation", "translation_fit"):
        formed = twp.WithTrueMotion(ds.dataset, data, scale=0.5, form=form)
        formed.prepare()
        assert len(formed.fit_errors) == 2 and all(e >= 0 for e in formed.fit_errors)
        assert all(e < n for e, n in zip(formed.fit_errors, formed.no_motion_errors))
        for f in (-1, 1):
            want = motion_in_form(true_motion(data, FOLDER, 2, [f])[f], form, *frame_points(data, FOLDER, 2))
            want[:3, 3] *= 0.5
            np.testing.assert_allclose(formed.motion(FOLDER, 2)[f], want, atol=1e-9)
    os.remove(os.path.join(data, FOLDER, "data", "scene_points", "scene_points000001.tiff"))
    formed = twp.WithTrueMotion(ds.dataset, data, scale=0.5, form="translation_fit")
    with pytest.raises(SystemExit, match=r"no scene_points TIFF for dataset1/keyframe1 frame 2 .*translation_fit"):
        formed.prepare()


def test_a_bad_true_motion_form_is_one_error_line():
    import pytest

    for bad in (["--true_motion_form"], ["--true_motion_form", "half"]):
        with pytest.raises(SystemExit, match="--true_motion_form needs one of full, no_rotation, translation_fit"):
            twp.main(bad)
