"""SCARED (endovis) in the frame layouts found in the wild, its depth GT (``scene_points`` TIFFs) and its
pose GT (``frame_data`` JSON).

Layout templates (``--layout``): a preset name or a Python format string relative to ``--data_path`` with
these placeholders (split line ``datasetN/keyframeM<TAB>f<TAB>l``, f 1-based):

=================  ===============================================================
``{folder}``       the line's folder, ``datasetN/keyframeM``
``{frame}``        the split frame number f (+ the neighbour offset)
``{frame0}``       f − 1 (0-based, as the release's ``scene_points``/``frame_data`` files)
``{side}``         ``l`` or ``r``
``{side_num}``     2 (left) or 3 (right), KITTI style (``image_02``)
``{side_name}``    ``left`` or ``right``
``{ext}``          ``--img_ext`` (``.png``)
``{dataset}``      N;  ``{keyframe}``: M
``{release_split}`` ``train`` for datasets 1–7, ``test`` for 8–9 (the release's folders)
=================  ===============================================================

Presets: ``af`` (AF-SfMLearner, ``scripts/prepare_scared.py``), ``iid`` (IID-SfMLearner), ``endoufm``
(the authors' code), ``endodac`` (EndoDAC); see ``LAYOUT_PRESETS``.
"""

from __future__ import annotations

import json
import os
import re
import string
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from ..io.atomic import atomic_write
from .base import MonoDataset
from .splits import DatasetError, SplitLine

__all__ = [
    "LAYOUT_PRESETS",
    "DEPTH_TEMPLATES",
    "FRAME_DATA_TEMPLATES",
    "SCARED_K",
    "SCAREDDataset",
    "resolve_layout",
    "template_fields",
    "read_scene_points_depth",
    "read_frame_pose",
    "find_frame_data",
    "read_frame_calibration",
    "relative_gt_pose",
    "gt_poses_for_lines",
    "export_gt_poses",
]

LAYOUT_PRESETS: Dict[str, str] = {
    "af": "{folder}/image_0{side_num}/data/{frame:010d}{ext}",
    "iid": "{folder}/{side_name}_img/{frame:06d}{ext}",
    "endoufm": "{folder}/{side_name}_img/{frame0:06d}{ext}",
    "endodac": "{release_split}/{folder}/data/{side_name}/frame_data{frame0:06d}{ext}",
}

DEPTH_TEMPLATES: Tuple[str, ...] = (
    "{folder}/data/scene_points/scene_points{frame0:06d}.tiff",
    "{release_split}/{folder}/data/scene_points/scene_points{frame0:06d}.tiff",
)
"""Where a frame's ``scene_points`` TIFF is looked for, in order (the first is what prepare_scared writes)."""

FRAME_DATA_TEMPLATES: Tuple[str, ...] = (
    "{folder}/data/frame_data/frame_data{frame0:06d}.json",
    "{release_split}/{folder}/data/frame_data/frame_data{frame0:06d}.json",
    "{folder}/image_0{side_num}/data/frame_data/frame_data{frame0:06d}.json",
)
"""Where a frame's ``frame_data`` JSON is looked for, in order: prepare_scared's folder, the release's, and
beside the frames of an AF-layout copy (as the rendered lit scene of docs/training.md ships them)."""

SCARED_K = np.array([[0.82, 0.0, 0.5, 0.0],
                     [0.0, 1.02, 0.5, 0.0],
                     [0.0, 0.0, 1.0, 0.0],
                     [0.0, 0.0, 0.0, 1.0]], dtype=np.float32)
"""Normalised intrinsics used for all of SCARED (paper §IV-A; docs/datasets.md)."""

TEMPLATE_FIELDS = ("folder", "frame", "frame0", "side", "side_num", "side_name", "ext", "dataset", "keyframe",
                   "release_split")
_FOLDER = re.compile(r"dataset_?(\d+)/keyframe_?(\d+)$")
SCARED_ASPECT = 1280 / 1024


def template_fields(line: SplitLine, offset: int, ext: str) -> Dict[str, Any]:
    """The placeholder values of a split line (frame + ``offset``)."""
    m = _FOLDER.search(line.folder)
    dataset = int(m.group(1)) if m else -1
    keyframe = int(m.group(2)) if m else -1
    frame = line.frame + offset
    return {
        "folder": line.folder,
        "frame": frame,
        "frame0": frame - 1,
        "side": line.side,
        "side_num": 2 if line.side == "l" else 3,
        "side_name": "left" if line.side == "l" else "right",
        "ext": ext,
        "dataset": dataset,
        "keyframe": keyframe,
        "release_split": "test" if dataset in (8, 9) else "train",
    }


def resolve_layout(layout: str) -> Tuple[str, str]:
    """``--layout`` value → ``(name, template)``; a template is validated (placeholders, a frame field)."""
    if layout in LAYOUT_PRESETS:
        return layout, LAYOUT_PRESETS[layout]
    if "{" not in layout:
        raise DatasetError(f"--layout {layout!r} is neither a preset ({', '.join(LAYOUT_PRESETS)}) nor a "
                           f"path template with placeholders {{{'}, {'.join(TEMPLATE_FIELDS)}}}")
    try:
        names = {f[1].split(".")[0].split("[")[0] for f in string.Formatter().parse(layout) if f[1] is not None}
    except ValueError as exc:
        raise DatasetError(f"--layout {layout!r} is not a valid format string: {exc}") from None
    unknown = sorted(n for n in names if n not in TEMPLATE_FIELDS)
    if unknown:
        raise DatasetError(f"--layout {layout!r}: unknown placeholder(s) {unknown}; valid: "
                           f"{', '.join(TEMPLATE_FIELDS)}")
    if not names & {"frame", "frame0"}:
        raise DatasetError(f"--layout {layout!r} has no {{frame}} or {{frame0}} placeholder")
    probe = SplitLine("dataset1/keyframe1", 2, "l", "<probe>", 0)
    try:
        layout.format(**template_fields(probe, 0, ".png"))
    except (ValueError, KeyError, IndexError) as exc:
        raise DatasetError(f"--layout {layout!r} cannot be formatted: {exc}") from None
    return "custom", layout


# --------------------------------------------------------------------------------------------------
# GT readers
# --------------------------------------------------------------------------------------------------


def read_scene_points_depth(path: str) -> np.ndarray:
    """Z channel (mm) of a SCARED ``scene_points`` TIFF, left view, float32 ``h×w``; NaN/≤0/inf → 0.

    Read with OpenCV (IMREAD_COLOR | IMREAD_ANYDEPTH, channels reversed: channel 0 = Z). A TIFF taller
    than wide is the stacked left/right pair (SCARED's 2048×1280): its top half (rows 0:1024) is kept;
    otherwise it is taken as the left view already.
    """
    points = cv2.imread(path, cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)
    if points is None:
        raise DatasetError(f"cannot read scene_points TIFF {path}")
    if points.ndim != 3 or points.shape[2] != 3 or points.dtype != np.float32:
        raise DatasetError(f"{path}: expected a 3-channel float32 XYZ TIFF, got {points.dtype} "
                           f"{points.shape}")
    h = points.shape[0]
    if h > points.shape[1]:
        h //= 2
    depth = np.array(points[:h, :, 0], dtype=np.float32)
    depth[~np.isfinite(depth) | (depth <= 0)] = 0.0
    return depth


def _matrix(value: Any, shape: Tuple[int, int], where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: not a numeric matrix") from None
    if arr.size != shape[0] * shape[1]:
        raise DatasetError(f"{where}: expected {shape[0]}×{shape[1]} values, got shape {arr.shape}")
    return arr.reshape(shape)


def _read_json(path: str) -> Dict[str, Any]:
    if not os.path.isfile(path):
        raise DatasetError(f"frame_data file not found: {path}")
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc})") from None


def read_frame_pose(path: str) -> np.ndarray:
    """``camera-pose`` of a SCARED ``frame_data`` JSON: 4×4 float64, world-to-camera, mm."""
    data = _read_json(path)
    if "camera-pose" not in data:
        raise DatasetError(f"{path}: no 'camera-pose' entry (keys: {sorted(data)})")
    return _matrix(data["camera-pose"], (4, 4), f"{path} 'camera-pose'")


def read_frame_calibration(path: str) -> Dict[str, np.ndarray]:
    """``camera-calibration`` of a ``frame_data`` JSON as arrays (KL, DL, KR, DR, R, T)."""
    data = _read_json(path)
    calib = data.get("camera-calibration")
    if not isinstance(calib, dict):
        raise DatasetError(f"{path}: no 'camera-calibration' entry")
    return {k: np.asarray(v, dtype=np.float64) for k, v in calib.items()}


def relative_gt_pose(pose_prev: np.ndarray, pose_next: np.ndarray) -> np.ndarray:
    """T = P(next) · pinv(P(prev)) with P world-to-camera: maps camera points of the earlier frame into the
    later one (docs/datasets.md; the AF / EndoDAC ``gt_poses`` convention)."""
    return (np.asarray(pose_next, np.float64) @ np.linalg.pinv(np.asarray(pose_prev, np.float64)))


def gt_poses_for_lines(lines: Sequence[SplitLine], frame_data_path: Callable[[SplitLine, int], str]
                       ) -> np.ndarray:
    """GT relative poses of a pose-sequence split: line with split frame f → T = P(f)·pinv(P(f−1)) with
    P(k) from ``frame_data{k:06d}.json`` (k 0-based = split frame k+1), i.e. the motion from split frame f
    to f+1. ``frame_data_path(line, offset)`` gives the JSON of split frame ``line.frame + offset``.
    Returns ``N×4×4`` float32 (mm)."""
    out = np.zeros((len(lines), 4, 4), np.float32)
    for i, line in enumerate(lines):
        prev = read_frame_pose(frame_data_path(line, 0))
        nxt = read_frame_pose(frame_data_path(line, 1))
        out[i] = relative_gt_pose(prev, nxt)
    return out


def find_frame_data(data_path: str, line: SplitLine, offset: int = 0,
                    templates: Sequence[str] = FRAME_DATA_TEMPLATES) -> str:
    """The ``frame_data`` JSON of split frame ``line.frame + offset``: the first of ``templates`` that exists
    under ``data_path`` (else the first candidate, which ``read_frame_pose`` reports as not found)."""
    return _first_existing(templates, template_fields(line, offset, ".png"), data_path)[0]


def _first_existing(templates: Sequence[str], fields: Dict[str, Any], root: str) -> Tuple[str, bool]:
    candidates = [os.path.join(root, t.format(**fields)) for t in templates]
    for c in candidates:
        if os.path.isfile(c):
            return c, True
    return candidates[0], False


# --------------------------------------------------------------------------------------------------
# dataset
# --------------------------------------------------------------------------------------------------


class SCAREDDataset(MonoDataset):
    """SCARED frames in any ``--layout``; the normalised K of docs/datasets.md for every frame.

    ``depth_templates`` / ``frame_data_templates``: where GT files are looked for (first existing wins).
    ``intrinsics_K``: override the normalised K (4×4 or 3×3), e.g. for a custom dataset in this layout.
    """

    name = "scared"

    def __init__(self, *args: Any, layout: str = "af", depth_templates: Sequence[str] = DEPTH_TEMPLATES,
                 frame_data_templates: Sequence[str] = FRAME_DATA_TEMPLATES,
                 intrinsics_K: Optional[np.ndarray] = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.layout_name, self.layout = resolve_layout(layout)
        # the endodac layout keeps the release's train/test folders: look for GT there first
        if self.layout_name == "endodac":
            depth_templates = tuple(reversed(tuple(depth_templates)))
            frame_data_templates = tuple(reversed(tuple(frame_data_templates)))
        self.depth_templates = tuple(depth_templates)
        self.frame_data_templates = tuple(frame_data_templates)
        self._K = SCARED_K.copy() if intrinsics_K is None else np.asarray(intrinsics_K, np.float32)

    def _fields(self, line: SplitLine, offset: int) -> Dict[str, Any]:
        return template_fields(line, offset, self.img_ext)

    def frame_path(self, line: SplitLine, offset: int) -> str:
        return os.path.join(self.data_path, self.layout.format(**self._fields(line, offset)))

    def intrinsics(self, line: SplitLine) -> np.ndarray:
        return self._K

    def depth_path(self, line: SplitLine) -> Optional[str]:
        return _first_existing(self.depth_templates, self._fields(line, 0), self.data_path)[0]

    def frame_data_path(self, line: SplitLine, offset: int = 0) -> str:
        return find_frame_data(self.data_path, line, offset, self.frame_data_templates)

    def read_depth(self, path: str, line: SplitLine) -> np.ndarray:
        return read_scene_points_depth(path)

    def expected_depth_note(self) -> str:
        return f" (looked for {' or '.join(self.depth_templates)})"

    def image_size_problem(self, width: int, height: int) -> Optional[str]:
        if abs(width / height - SCARED_ASPECT) > 0.02:
            stacked = " — a stacked left/right video frame? Keep rows 0:1024 (scripts/prepare_scared.py)" \
                if height > width else ""
            return f"SCARED frames are the left view, 1280×1024 (aspect 5:4) or a 5:4 resize{stacked}"
        return None

    def layout_description(self) -> str:
        return f"{self.layout_name!r} ({self.layout})"

    def layout_alternatives(self, line: SplitLine) -> List[Tuple[str, str]]:
        out = []
        exts = [self.img_ext] + [e for e in (".png", ".jpg") if e != self.img_ext]
        for ext in exts:
            for name, template in LAYOUT_PRESETS.items():
                if name == self.layout_name and ext == self.img_ext:
                    continue
                label = f"--layout {name}" + ("" if ext == self.img_ext else f" --img_ext {ext}")
                out.append((label, os.path.join(self.data_path,
                                                template.format(**template_fields(line, 0, ext)))))
        return out

    def gt_poses(self) -> np.ndarray:
        """``N×4×4`` GT relative poses of this split's lines (see ``gt_poses_for_lines``)."""
        return gt_poses_for_lines(self.lines, self.frame_data_path)


def export_gt_poses(dataset: SCAREDDataset, out_path: str) -> str:
    """Write the GT relative poses of a pose-sequence split (``N×4×4`` float32, key ``data``, mm) as
    ``np.savez`` does, atomically; returns the path (``scripts/export_gt_pose.py``)."""
    poses = dataset.gt_poses()
    with atomic_write(out_path) as tmp, open(tmp, "wb") as f:
        np.savez(f, data=poses)
    return out_path
