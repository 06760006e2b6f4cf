"""EndoNeRF (test only): ``pulling_soft_tissues`` (63 frames) and ``cutting_tissues_twice`` (156).

Layout under ``--data_path``::

    <sequence>/images/frame-{i:06d}.color.png      640×512 frames
    <sequence>/depth/frame-{i:06d}.depth.png       STTR-light stereo depth, relative (undocumented scale)
    <sequence>/masks/frame-{i:06d}.mask.png        255 = surgical tool
    <sequence>/poses_bounds.npy                    LLFF N×17: H, W, focal; principal point at the centre

Split lines: ``pulling_soft_tissues<TAB>i<TAB>l``; ``--eval_split all`` lists every frame.
Depth GT (``depth_scaling``): ``max150`` (default, as the authors' code) rescales each frame so its largest
value is 150 (evaluation median-scales anyway); ``raw`` returns the file's values. ``mask_tools`` (default
False, as the authors' code) sets tool pixels to 0 (invalid).
"""

from __future__ import annotations

import os
from typing import Any, List, Optional

import cv2
import numpy as np

from .base import MonoDataset
from .splits import DatasetError, SplitLine, frame_lines_in_folders

__all__ = ["EndoNeRFDataset", "read_llff_intrinsics"]

ENDONERF_ASPECT = 640 / 512


def read_llff_intrinsics(path: str) -> np.ndarray:
    """Normalised 3×3 K from an LLFF ``poses_bounds.npy`` (focal of row 0, principal point at the centre)."""
    if not os.path.isfile(path):
        raise DatasetError(f"EndoNeRF poses_bounds.npy not found: {path}")
    arr = np.load(path, allow_pickle=False)
    if arr.ndim != 2 or arr.shape[1] != 17:
        raise DatasetError(f"{path}: expected an N×17 LLFF array, got shape {arr.shape}")
    height, width, focal = arr[0, :15].reshape(3, 5)[:, 4]
    if height <= 0 or width <= 0 or focal <= 0:
        raise DatasetError(f"{path}: invalid H, W, focal = {height}, {width}, {focal}")
    return np.array([[focal / width, 0.0, 0.5], [0.0, focal / height, 0.5], [0.0, 0.0, 1.0]], np.float32)


class EndoNeRFDataset(MonoDataset):
    """EndoNeRF sequences (test only): relative stereo depth, LLFF intrinsics."""

    name = "endonerf"

    def __init__(self, *args: Any, depth_scaling: str = "max150", mask_tools: bool = False,
                 **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if depth_scaling not in ("max150", "raw"):
            raise DatasetError(f"EndoNeRF depth_scaling must be 'max150' or 'raw', got {depth_scaling!r}")
        self.depth_scaling = depth_scaling
        self.mask_tools = bool(mask_tools)

    def frame_path(self, line: SplitLine, offset: int) -> str:
        return os.path.join(self.data_path, line.folder, "images",
                            f"frame-{line.frame + offset:06d}.color{self.img_ext}")

    def depth_path(self, line: SplitLine) -> Optional[str]:
        return os.path.join(self.data_path, line.folder, "depth", f"frame-{line.frame:06d}.depth.png")

    def tool_mask_path(self, line: SplitLine) -> str:
        return os.path.join(self.data_path, line.folder, "masks", f"frame-{line.frame:06d}.mask.png")

    def depth_companions(self, line: SplitLine) -> List[str]:
        return [self.tool_mask_path(line)] if self.mask_tools else []

    def read_depth(self, path: str, line: SplitLine) -> np.ndarray:
        raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise DatasetError(f"{line.where()}: cannot read EndoNeRF depth {path}")
        if raw.ndim == 3:
            raw = raw[..., 0]
        depth = raw.astype(np.float32)
        depth[~np.isfinite(depth) | (depth < 0)] = 0.0
        if self.mask_tools:
            tool = cv2.imread(self.tool_mask_path(line), cv2.IMREAD_GRAYSCALE)
            if tool is None:
                raise DatasetError(f"{line.where()}: cannot read tool mask {self.tool_mask_path(line)}")
            depth[tool > 127] = 0.0
        if self.depth_scaling == "max150":
            peak = float(depth.max())
            if peak > 0:
                depth *= 150.0 / peak
        return depth

    def intrinsics(self, line: SplitLine) -> np.ndarray:
        return read_llff_intrinsics(os.path.join(self.data_path, line.folder, "poses_bounds.npy"))

    def image_size_problem(self, width: int, height: int) -> Optional[str]:
        if abs(width / height - ENDONERF_ASPECT) > 0.02:
            return "EndoNeRF frames are 640×512"
        return None

    def layout_description(self) -> str:
        return f"endonerf (<sequence>/images/frame-NNNNNN.color{self.img_ext})"

    @classmethod
    def list_all_lines(cls, data_path: str) -> List[SplitLine]:
        return frame_lines_in_folders(data_path, "EndoNeRF", "images", r"frame-(\d+)\.color\.\w+",
                                      "<sequence>/images/frame-NNNNNN.color.png")
