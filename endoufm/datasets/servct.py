"""SERV-CT (test only): rectified stereo frames with CT-derived depth.

Layout under ``--data_path``::

    Experiment_1/Left_rectified/001.png ... 008.png     (Experiment_2: 009 ... 016; Right_rectified = right)
    Experiment_N/Rectified_calibration/NNN.json         P1, P2 (3×4 projections), Q
    Experiment_N/Ground_truth_CT/DepthL/NNN.png         uint16, depth = value / 256 mm (DepthR = right)
    Experiment_N/Ground_truth_CT/OcclusionL/NNN.png     blue = no GT (OcclusionR = right)

``Reference_CT`` (older copies) is accepted in place of ``Ground_truth_CT``. Split lines:
``Experiment_1<TAB>1<TAB>l``; ``--eval_split all`` lists every frame. Depth GT is 0 where the occlusion map
is blue (B > 127 and R, G ≤ 127) and where the depth file holds 0.
"""

from __future__ import annotations

import json
import os
from typing import Any, List, Optional, Tuple

import cv2
import numpy as np

from .base import MonoDataset
from .splits import DatasetError, SplitLine, frame_lines_in_folders

__all__ = ["SERVCTDataset", "GT_FOLDERS", "read_servct_projection", "servct_occluded"]

GT_FOLDERS = ("Ground_truth_CT", "Reference_CT")
SERVCT_ASPECT = 720 / 576


def _find_matrix(data: Any, key: str) -> Optional[Any]:
    if isinstance(data, dict):
        if key in data:
            value = data[key]
            if isinstance(value, dict) and "data" in value:
                return value["data"]
            return value
        for v in data.values():
            found = _find_matrix(v, key)
            if found is not None:
                return found
    return None


def read_servct_projection(path: str, side: str) -> np.ndarray:
    """3×3 intrinsics (pixels) from ``P1`` (left) or ``P2`` (right) of a ``Rectified_calibration`` JSON."""
    if not os.path.isfile(path):
        raise DatasetError(f"SERV-CT calibration file not found: {path}")
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc})") from None
    key = "P1" if side == "l" else "P2"
    value = _find_matrix(data, key)
    if value is None:
        raise DatasetError(f"{path}: no {key} projection matrix")
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.size not in (9, 12):
        raise DatasetError(f"{path}: {key} must hold 9 or 12 numbers, got {arr.size}")
    return arr.reshape(3, -1)[:, :3]


def servct_occluded(occlusion_bgr: np.ndarray) -> np.ndarray:
    """Boolean map of the blue (no-GT) pixels of a SERV-CT occlusion image (OpenCV BGR)."""
    if occlusion_bgr.ndim == 2:
        return np.zeros(occlusion_bgr.shape, bool)
    b, g, r = occlusion_bgr[..., 0], occlusion_bgr[..., 1], occlusion_bgr[..., 2]
    return (b > 127) & (g <= 127) & (r <= 127)


class SERVCTDataset(MonoDataset):
    """SERV-CT frames (test only) with per-frame rectified intrinsics and CT depth."""

    name = "servct"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if self.frame_ids != [0]:
            raise DatasetError(f"SERV-CT frames are single stereo pairs: frame_ids must be [0], got "
                               f"{self.frame_ids}")

    def frame_path(self, line: SplitLine, offset: int) -> str:
        view = "Left_rectified" if line.side == "l" else "Right_rectified"
        return os.path.join(self.data_path, line.folder, view, f"{line.frame + offset:03d}{self.img_ext}")

    def _gt_folder(self, line: SplitLine) -> str:
        for name in GT_FOLDERS:
            path = os.path.join(self.data_path, line.folder, name)
            if os.path.isdir(path):
                return path
        return os.path.join(self.data_path, line.folder, GT_FOLDERS[0])

    def depth_path(self, line: SplitLine) -> Optional[str]:
        view = "DepthL" if line.side == "l" else "DepthR"
        return os.path.join(self._gt_folder(line), view, f"{line.frame:03d}.png")

    def occlusion_path(self, line: SplitLine) -> str:
        view = "OcclusionL" if line.side == "l" else "OcclusionR"
        return os.path.join(self._gt_folder(line), view, f"{line.frame:03d}.png")

    def depth_companions(self, line: SplitLine) -> List[str]:
        return [self.occlusion_path(line)]

    def expected_depth_note(self) -> str:
        return f" ({' or '.join(GT_FOLDERS)}/DepthL/NNN.png)"

    def read_depth(self, path: str, line: SplitLine) -> np.ndarray:
        raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise DatasetError(f"{line.where()}: cannot read SERV-CT depth {path}")
        if raw.ndim == 3:
            raw = raw[..., 0]
        if raw.dtype != np.uint16:
            raise DatasetError(f"{path}: SERV-CT depth must be uint16 (value / 256 = mm), got {raw.dtype}")
        depth = raw.astype(np.float32) / 256.0
        occ_path = self.occlusion_path(line)
        occlusion = cv2.imread(occ_path, cv2.IMREAD_COLOR)
        if occlusion is None:
            raise DatasetError(f"{line.where()}: cannot read SERV-CT occlusion map {occ_path}")
        if occlusion.shape[:2] != depth.shape:
            raise DatasetError(f"{occ_path}: size {occlusion.shape[:2]} differs from depth {depth.shape}")
        depth[servct_occluded(occlusion)] = 0.0
        return depth

    def intrinsics_key(self, line: SplitLine) -> Tuple[Any, ...]:
        return (line.folder, line.frame, line.side)

    def intrinsics(self, line: SplitLine) -> np.ndarray:
        path = os.path.join(self.data_path, line.folder, "Rectified_calibration", f"{line.frame:03d}.json")
        K = read_servct_projection(path, line.side)
        frame = self.frame_path(line, 0)
        image = cv2.imread(frame, cv2.IMREAD_COLOR)
        if image is None:
            raise DatasetError(f"{line.where()}: cannot read {frame} (needed for the image size)")
        height, width = image.shape[:2]
        out = np.eye(3, dtype=np.float32)
        out[0] = K[0] / width
        out[1] = K[1] / height
        out[2] = (0.0, 0.0, 1.0)
        return out

    def image_size_problem(self, width: int, height: int) -> Optional[str]:
        if abs(width / height - SERVCT_ASPECT) > 0.02:
            return "SERV-CT rectified frames are 720×576"
        return None

    def layout_description(self) -> str:
        return f"servct (Experiment_N/Left_rectified/NNN{self.img_ext})"

    @classmethod
    def list_all_lines(cls, data_path: str) -> List[SplitLine]:
        return frame_lines_in_folders(data_path, "SERV-CT", "Left_rectified", r"(\d+)\.png",
                                      "Experiment_N/Left_rectified/NNN.png")
