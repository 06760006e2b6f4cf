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
