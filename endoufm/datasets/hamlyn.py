"""Hamlyn, the rectified release of Recasens et al. (Endo-Depth-and-Motion).

Layout under ``--data_path``::

    rectifiedXX/image01/{i:010d}.jpg     left frames (image02 = right), 0-based i = the split frame
    rectifiedXX/depth01/{i:010d}.png     uint16 depth in mm, 0 = invalid (depth02 = right)
    rectifiedXX/rectifiedXX/...          (some downloads nest the folder once more: accepted)
    calibration/rectifiedXX/intrinsics.txt   3×3 intrinsics in pixels (other places: INTRINSICS_TEMPLATES)

Split lines: ``rectifiedXX<TAB>i<TAB>l``. Frames are ``.jpg``: use ``--img_ext .jpg``.

Crop (``crop``): ``auto`` (default, as EndoDAC) keeps columns 180:590 of the 720-pixel-wide frames of
sequences numbered above 13 (their black rectification borders), for frames, label maps, depth GT and the
principal point alike; ``none`` keeps whole frames; ``"x0:x1"`` crops those columns of every sequence.
Intrinsics (``intrinsics``): ``file`` (default) = the sequence's ``intrinsics.txt``; ``ref`` = the authors'
fixed normalised K for 288×256, ``[[1.45, 0, 0.55], [0, 1.63, 0.55]]``, for every sequence.
"""

from __future__ import annotations

import os
import re
from typing import Any, Dict, List, Optional, Tuple

import cv2
import numpy as np

from .base import MonoDataset
from .splits import DatasetError, SplitLine

__all__ = ["HamlynDataset", "HAMLYN_REF_K", "INTRINSICS_TEMPLATES", "CROP_COLUMNS", "sequence_number",
           "read_intrinsics_txt", "find_sequences", "sequence_root"]

HAMLYN_REF_K = np.array([[1.45, 0.0, 0.55], [0.0, 1.63, 0.55], [0.0, 0.0, 1.0]], np.float32)
CROP_COLUMNS = (180, 590)
CROP_REFERENCE_WIDTH = 720
CROP_ABOVE_SEQUENCE = 13
INTRINSICS_TEMPLATES = (
    "calibration/{folder}/intrinsics.txt",
    "calibration/{num:02d}/intrinsics.txt",
    "calibration/{folder}.txt",
    "calibration/{folder}_intrinsics.txt",
    "{root}/intrinsics.txt",
    "{folder}/intrinsics.txt",
)
_NUMBER = re.compile(r"(\d+)\s*$")


def sequence_number(folder: str) -> Optional[int]:
    """The number at the end of a sequence folder name (``rectified14`` → 14), or ``None``."""
    m = _NUMBER.search(os.path.basename(folder.rstrip("/")))
    return int(m.group(1)) if m else None


def sequence_root(data_path: str, folder: str) -> str:
    """``data_path/folder``, or ``data_path/folder/<name>`` for the nested downloads."""
    root = os.path.join(data_path, folder)
    nested = os.path.join(root, os.path.basename(folder))
    if not os.path.isdir(os.path.join(root, "image01")) and os.path.isdir(nested):
        return nested
    return root


def read_intrinsics_txt(path: str) -> np.ndarray:
    """A 3×3 (or 3×4 projection) matrix in a text file, any separators → 3×3 float64 pixels."""
    with open(path) as f:
        numbers = [float(x) for x in re.findall(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?", f.read())]
    if len(numbers) == 9:
        return np.array(numbers, np.float64).reshape(3, 3)
    if len(numbers) == 12:
        return np.array(numbers, np.float64).reshape(3, 4)[:, :3]
    raise DatasetError(f"{path}: expected a 3×3 intrinsics matrix (9 numbers), found {len(numbers)} numbers")


def find_sequences(data_path: str) -> List[str]:
    """Sequence folders (``rectifiedXX``) under ``data_path`` holding an ``image01`` folder, sorted by number."""
    if not os.path.isdir(data_path):
        raise DatasetError(f"Hamlyn --data_path {data_path} is not a folder")
    out = []
    for name in os.listdir(data_path):
        if os.path.isdir(os.path.join(sequence_root(data_path, name), "image01")):
            out.append(name)
    return sorted(out, key=lambda n: (sequence_number(n) is None, sequence_number(n) or 0, n))


class HamlynDataset(MonoDataset):
    """Hamlyn rectified sequences; per-sequence intrinsics; EndoDAC's crop of sequences > 13."""

    name = "hamlyn"

    def __init__(self, *args: Any, crop: str = "auto", intrinsics: str = "file", **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.crop_mode = str(crop)
        self._crop_fixed: Optional[Tuple[int, int]] = None
        if self.crop_mode not in ("auto", "none"):
            m = re.fullmatch(r"\s*(\d+)\s*:\s*(\d+)\s*", self.crop_mode)
            if not m or int(m.group(1)) >= int(m.group(2)):
                raise DatasetError(f"Hamlyn crop must be 'auto', 'none' or 'x0:x1' columns, got {crop!r}")
            self._crop_fixed = (int(m.group(1)), int(m.group(2)))
        if intrinsics not in ("file", "ref"):
            raise DatasetError(f"Hamlyn intrinsics must be 'file' or 'ref', got {intrinsics!r}")
        self.intrinsics_source = intrinsics
        self._roots: Dict[str, str] = {}
        self._native: Dict[Tuple[str, str], Tuple[int, int]] = {}

    def _root(self, folder: str) -> str:
        if folder not in self._roots:
            self._roots[folder] = sequence_root(self.data_path, folder)
        return self._roots[folder]

    def frame_path(self, line: SplitLine, offset: int) -> str:
        view = "image01" if line.side == "l" else "image02"
        return os.path.join(self._root(line.folder), view, f"{line.frame + offset:010d}{self.img_ext}")

    def depth_path(self, line: SplitLine) -> Optional[str]:
        view = "depth01" if line.side == "l" else "depth02"
        return os.path.join(self._root(line.folder), view, f"{line.frame:010d}.png")

    def crop_columns(self, line: SplitLine, width: int) -> Optional[Tuple[int, int]]:
        if self._crop_fixed is not None:
            cols = self._crop_fixed
        elif self.crop_mode == "auto":
            num = sequence_number(line.folder)
            if num is None or num <= CROP_ABOVE_SEQUENCE:
                return None
            cols = CROP_COLUMNS
        else:
            return None
        x0 = int(round(cols[0] * width / CROP_REFERENCE_WIDTH)) if self._crop_fixed is None else cols[0]
        x1 = int(round(cols[1] * width / CROP_REFERENCE_WIDTH)) if self._crop_fixed is None else cols[1]
        if x1 > width:
            raise DatasetError(f"Hamlyn {line.folder}: crop columns {x0}:{x1} exceed the frame width {width}")
        return x0, x1

    def read_depth(self, path: str, line: SplitLine) -> np.ndarray:
        depth = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if depth is None:
            raise DatasetError(f"{line.where()}: cannot read depth PNG {path}")
        if depth.dtype != np.uint16 or depth.ndim != 2:
            raise DatasetError(f"{path}: Hamlyn depth must be a single-channel uint16 PNG in mm, got "
                               f"{depth.dtype} {depth.shape}")
        return self.crop(depth, line).astype(np.float32)

    def _native_size(self, line: SplitLine) -> Tuple[int, int]:
        key = (line.folder, line.side)
        if key not in self._native:
            path = self.frame_path(line, 0)
            image = cv2.imread(path, cv2.IMREAD_COLOR)
            if image is None:
                raise DatasetError(f"{line.where()}: cannot read {path} (needed for the image size)")
            self._native[key] = (image.shape[1], image.shape[0])
        return self._native[key]

    def intrinsics_candidates(self, line: SplitLine) -> List[str]:
        num = sequence_number(line.folder)
        fields = {"folder": line.folder, "num": num if num is not None else -1,
                  "root": os.path.relpath(self._root(line.folder), self.data_path)}
        return list(dict.fromkeys(os.path.join(self.data_path, t.format(**fields)) for t in INTRINSICS_TEMPLATES))

    def intrinsics(self, line: SplitLine) -> np.ndarray:
        if self.intrinsics_source == "ref":
            return HAMLYN_REF_K
        candidates = self.intrinsics_candidates(line)
        path = next((c for c in candidates if os.path.isfile(c)), None)
        if path is None:
            raise DatasetError(f"no intrinsics.txt for Hamlyn sequence {line.folder}; looked for "
                               + ", ".join(candidates)
                               + " (or use the authors' fixed K: intrinsics='ref')")
        K = read_intrinsics_txt(path)
        width, height = self._native_size(line)
        cols = self.crop_columns(line, width)
        K = K.copy()
        if cols is not None:
            K[0, 2] -= cols[0]
            width = cols[1] - cols[0]
        out = np.eye(3, dtype=np.float32)
        out[0, :3] = K[0] / width
        out[1, :3] = K[1] / height
        return out

    def layout_description(self) -> str:
        return f"hamlyn (rectifiedXX/image01/{{i:010d}}{self.img_ext})"

    def layout_alternatives(self, line: SplitLine) -> List[Tuple[str, str]]:
        out = []
        flat = os.path.join(self.data_path, line.folder)
        nested = os.path.join(flat, os.path.basename(line.folder))
        for ext in dict.fromkeys([self.img_ext, ".jpg", ".png"]):
            for name, root in (("rectifiedXX/", flat), ("nested rectifiedXX/rectifiedXX/", nested)):
                label = f"{name} --img_ext {ext}"
                out.append((label, os.path.join(root, "image01", f"{line.frame:010d}{ext}")))
        return out
