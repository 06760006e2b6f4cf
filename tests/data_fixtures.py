"""Tiny dataset folders for the data tests (written into tmp_path), and the tiny config's options."""

from __future__ import annotations

import hashlib
import json
import os
from typing import Dict, Iterable, Optional, Sequence, Tuple

import cv2
import numpy as np

from endoufm.datasets.scared import LAYOUT_PRESETS, template_fields
from endoufm.datasets.splits import SplitLine
from endoufm.options import GROUPS, build_parser, load_config_file, options_from_dict

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def frame_colour(frame: int) -> Tuple[int, int, int]:
    """A colour that identifies a frame number (RGB)."""
    return (10 + (7 * frame) % 200, 40 + (13 * frame) % 180, 200 - (5 * frame) % 150)


def write_frame(path: str, height: int, width: int, frame: int, ext_ok: bool = True) -> None:
    """A frame whose left half is the frame's identifying colour and right half a gradient (BGR on disk)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    image = np.zeros((height, width, 3), np.uint8)
    image[:, : width // 2] = frame_colour(frame)
    image[:, width // 2:, 0] = np.linspace(0, 255, width - width // 2, dtype=np.uint8)[None, :]
    image[:, width // 2:, 1] = 128
    assert cv2.imwrite(path, image[:, :, ::-1])


def write_split(path: str, rows: Iterable[Tuple[str, int, str]], sep: str = "\t", eol: str = "\n") -> str:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
        f.write("".join(f"{a}{sep}{b}{sep}{c}{eol}" for a, b, c in rows).encode())
    return path


def make_scared(root: str, layout: str = "af", folders: Sequence[str] = ("dataset1/keyframe1",),
                frames: Iterable[int] = range(1, 6), size: Tuple[int, int] = (64, 80), ext: str = ".png",
                template: Optional[str] = None) -> Dict[Tuple[str, int], str]:
    """SCARED frames in a preset layout (or ``template``); returns {(folder, frame): path}."""
    template = template or LAYOUT_PRESETS[layout]
    out = {}
    frames = list(frames)
    for folder in folders:
        for f in frames:
            line = SplitLine(folder, f, "l", "<fixture>", 0)
            path = os.path.join(root, template.format(**template_fields(line, 0, ext)))
            write_frame(path, size[0], size[1], f)
            out[(folder, f)] = path
    return out


def write_scene_points(path: str, depth: np.ndarray, stacked: bool = True) -> None:
    """A SCARED scene_points TIFF: float32 X, Y, Z (Z = ``depth``), left view on top of a NaN right view."""
    h, w = depth.shape
    xyz = np.stack([np.full_like(depth, 1.0), np.full_like(depth, 2.0), depth], -1).astype(np.float32)
    if stacked:
        xyz = np.concatenate([xyz, np.full_like(xyz, np.nan)], 0)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    assert cv2.imwrite(path, np.ascontiguousarray(xyz[..., ::-1]))


def write_frame_data(path: str, pose: np.ndarray) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump({"camera-pose": np.asarray(pose).tolist(),
                   "camera-calibration": {"KL": np.eye(3).tolist(), "DL": [0] * 5}}, f)


def make_hamlyn(root: str, seq: int, frames: Iterable[int], size: Tuple[int, int] = (64, 80),
                nested: bool = False, depth: bool = True, intrinsics: Optional[np.ndarray] = None,
                intrinsics_place: str = "calibration") -> str:
    name = f"rectified{seq:02d}"
    base = os.path.join(root, name, name) if nested else os.path.join(root, name)
    for f in frames:
        write_frame(os.path.join(base, "image01", f"{f:010d}.jpg"), size[0], size[1], f)
        if depth:
            os.makedirs(os.path.join(base, "depth01"), exist_ok=True)
            d = np.full(size, 50 + f, np.uint16)
            d[0, 0] = 0
            assert cv2.imwrite(os.path.join(base, "depth01", f"{f:010d}.png"), d)
    if intrinsics is not None:
        folder = os.path.join(root, "calibration", name) if intrinsics_place == "calibration" else base
        os.makedirs(folder, exist_ok=True)
        np.savetxt(os.path.join(folder, "intrinsics.txt"), intrinsics)
    return name


def opts_for(**values):
    base = dict(height=64, width=96, lambda_mes=0.0, num_workers=0)
    base.update(values)
    return options_from_dict(base)


def tiny_options():
    """The options of configs/tiny.yaml (the test-size models of the paper's code paths), every other option at
    its default; a fresh namespace each call."""
    values = load_config_file(os.path.join(ROOT, "configs", "tiny.yaml"), build_parser(GROUPS.keys()))
    values.pop("__other__")
    return options_from_dict(values)


def sha256_file(path: str) -> str:
    """The file's SHA-256 (hex), computed here rather than by the code under test."""
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def digest(folder):
    """{relative path: sha1} of every file under ``folder`` (what 'unchanged' means here)."""
    out = {}
    for dirpath, _, files in os.walk(folder):
        for name in files:
            path = os.path.join(dirpath, name)
            with open(path, "rb") as f:
                out[os.path.relpath(path, folder)] = hashlib.sha1(f.read()).hexdigest()
    return out
