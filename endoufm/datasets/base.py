"""Multi-frame samples (monodepth2 style): frame pyramid, shared colour jitter, flip, K per scale, masks;
``MonoDataset.check`` runs the start-up check over a whole split (``datasets.checks``).

A subclass says where things are (``frame_path``, ``intrinsics``, ``depth_path``, ``read_depth``) and what
a frame looks like (``image_size_problem``); everything else lives here.

Sample keys (``docs/architecture.md``): ``("color", f, s)`` and ``("color_aug", f, s)`` float32 ``3×H/2^s×W/2^s``
in [0, 1] for f in ``frame_ids`` and s = 0..3; ``("K", s)``, ``("inv_K", s)`` float32 4×4 (pixels of scale s);
``("mask", f)`` int64 ``H×W`` label maps (only with masks); ``"index"``; ``"do_flip"`` (bool: the sample was
mirrored left–right, its frames, masks and principal point alike).
"""

from __future__ import annotations

import os
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import cv2
import numpy as np
import torch
import torchvision.transforms.functional as TF
from torch.utils.data import Dataset
from torchvision.transforms import ColorJitter

from ..io.image_headers import HeaderProblem, image_header
from ..io.images import read_rgb, resize_image
from ..masks import MaskError, find_label_map, load_label_map, mask_stem
from ..options import NUM_OUTPUT_SCALES
from .checks import check_split
from .splits import DatasetError, SplitLine

__all__ = ["MonoDataset", "DatasetError", "JITTER", "normalised_K_to_scale"]


JITTER = {"brightness": (0.8, 1.2), "contrast": (0.8, 1.2), "saturation": (0.8, 1.2), "hue": (-0.1, 0.1)}
JITTER_PROB = 0.5
FLIP_PROB = 0.5
"""The start-up check shows a progress bar on splits with at least this many frame files."""


def normalised_K_to_scale(K: np.ndarray, width: int, height: int, scale: int) -> np.ndarray:
    """Normalised 4×4 K → pixels of scale ``scale``: row 0 × W/2^s, row 1 × H/2^s (float32)."""
    out = np.array(K, dtype=np.float32, copy=True)
    out[0, :] *= width // (2 ** scale)
    out[1, :] *= height // (2 ** scale)
    return out


def _to_4x4(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float32)
    out = np.eye(4, dtype=np.float32)
    if K.shape == (3, 3):
        out[:3, :3] = K
    elif K.shape == (4, 4):
        out[:] = K
    else:
        raise ValueError(f"intrinsics must be 3×3 or 4×4, got {K.shape}")
    return out


class MonoDataset(Dataset):
    """Base of every dataset: samples of ``frame_ids`` around each split line.

    ``lines``: the split's ``SplitLine`` s; ``split_file``: where they came from (for messages).
    ``height``/``width``: network input size (scale 0). ``use_masks``: load ``("mask", f)`` for every frame
    from ``mask_dir`` (default ``<data_path>/sam_masks``). ``check_depth``: the start-up check also requires
    every line's depth GT file.
    """

    name = "dataset"
    flip_cx = True  # mirror cx on a horizontal flip (--flip_cx; the authors' loaders leave K unchanged)
    num_scales = NUM_OUTPUT_SCALES  # every sample carries all 4, whatever --scales says (the loss is at full size)

    def __init__(self, data_path: str, lines: Sequence[SplitLine], split_file: Optional[str], height: int,
                 width: int, frame_ids: Sequence[int], is_train: bool, img_ext: str = ".png",
                 use_masks: bool = False, mask_dir: Optional[str] = None, check_depth: bool = False) -> None:
        super().__init__()
        if data_path is None:
            raise DatasetError(f"{self.name}: --data_path is not set")
        if not os.path.isdir(data_path):
            raise DatasetError(f"{self.name}: --data_path {data_path} is not a folder")
        if height % 16 or width % 16:
            raise DatasetError(f"--height and --width must be multiples of 16 (the depth net's token grid is "
                               f"H/16 x W/16), got {height}x{width}")
        frame_ids = [int(f) for f in frame_ids]
        if not frame_ids or frame_ids[0] != 0:
            raise DatasetError(f"--frame_ids must start with the target frame 0, got {frame_ids}")
        if len(set(frame_ids)) != len(frame_ids):
            raise DatasetError(f"--frame_ids holds duplicates: {frame_ids}")
        self.data_path = os.path.abspath(data_path)
        self.lines = list(lines)
        self.split_file = split_file or "<generated>"
        self.height, self.width = int(height), int(width)
        self.frame_ids = frame_ids
        self.is_train = bool(is_train)
        self.img_ext = img_ext if img_ext.startswith(".") else "." + img_ext
        self.use_masks = bool(use_masks)
        self.mask_dir = os.path.abspath(mask_dir) if mask_dir else os.path.join(self.data_path, "sam_masks")
        self.check_depth = bool(check_depth)
        self._K_cache: Dict[Tuple[Any, ...], np.ndarray] = {}

    # ------------------------------------------------------------------ hooks for subclasses

    def frame_path(self, line: SplitLine, offset: int) -> str:
        """Image file of frame ``line.frame + offset``."""
        raise NotImplementedError

    def intrinsics(self, line: SplitLine) -> np.ndarray:
        """Normalised intrinsics (3×3 or 4×4; row 0 divided by the image width, row 1 by its height)
        of the image as the network sees it (after any crop)."""
        raise NotImplementedError

    def depth_path(self, line: SplitLine) -> Optional[str]:
        """Depth GT file of the line (``None`` if the dataset has none)."""
        return None

    def read_depth(self, path: str, line: SplitLine) -> np.ndarray:
        """Depth GT ``h×w`` float32 in mm (0 = invalid)."""
        raise DatasetError(f"{self.name} has no depth ground truth")

    def image_size_problem(self, width: int, height: int) -> Optional[str]:
        """``None`` if a frame of ``width×height`` pixels fits the dataset, else what is expected."""
        return None

    def crop_columns(self, line: SplitLine, width: int) -> Optional[Tuple[int, int]]:
        """Columns ``(x0, x1)`` kept of a ``width``-pixel-wide frame (or label map) of ``line`` before
        resizing; ``None`` = no crop (the default)."""
        return None

    def crop(self, array: np.ndarray, line: SplitLine) -> np.ndarray:
        cols = self.crop_columns(line, array.shape[1])
        return array if cols is None else array[:, cols[0]:cols[1]]

    def layout_description(self) -> str:
        """How frame paths are built (for error messages)."""
        return self.name

    def layout_alternatives(self, line: SplitLine) -> List[Tuple[str, str]]:
        """``(options, path)`` of the target frame of ``line`` under other known layouts, ``options`` being
        what to pass to get that layout (error messages)."""
        return []

    def expected_depth_note(self) -> str:
        return ""

    def depth_companions(self, line: SplitLine) -> List[str]:
        """Other files the depth GT of ``line`` needs (e.g. an occlusion mask), checked with it."""
        return []

    def intrinsics_key(self, line: SplitLine) -> Tuple[Any, ...]:
        """Lines with the same key share intrinsics (default: one K per folder and side)."""
        return (line.folder, line.side)

    @classmethod
    def list_all_lines(cls, data_path: str) -> List[SplitLine]:
        """Every frame of a dataset folder as split lines (``--eval_split all``); test-only datasets."""
        raise DatasetError(f"--eval_split all is not available for {cls.name}: give a split name, folder or file")

    # ------------------------------------------------------------------ public helpers

    def __len__(self) -> int:
        return len(self.lines)

    def frame_paths(self, index: int) -> Dict[int, str]:
        line = self.lines[index]
        return {f: self.frame_path(line, f) for f in self.frame_ids}

    def mask_path(self, frame_file: str) -> Optional[str]:
        return find_label_map(mask_stem(self.mask_dir, self.data_path, frame_file))

    def get_depth(self, index: int) -> np.ndarray:
        """Depth GT of line ``index``: ``h×w`` float32 mm, 0 = invalid (GT resolution)."""
        line = self.lines[index]
        path = self.depth_path(line)
        if path is None or not os.path.isfile(path):
            raise DatasetError(f"{line.where()} ('{line.text()}'): depth GT file missing: {path}"
                               f"{self.expected_depth_note()}")
        return self.read_depth(path, line)

    def source_size(self, index: int) -> Tuple[int, int]:
        """``(height, width)`` of line ``index``'s target frame after any column crop (what the network input is
        resized from), read from the file's header."""
        line = self.lines[index]
        path = self.frame_path(line, 0)
        try:
            width, height = image_header(path)
        except HeaderProblem as exc:
            raise DatasetError(f"{line.where()} ('{line.text()}'): {path}: {exc}") from None
        cols = self.crop_columns(line, width)
        return height, (width if cols is None else cols[1] - cols[0])

    def K_normalised(self, line: SplitLine) -> np.ndarray:
        key = self.intrinsics_key(line)
        if key not in self._K_cache:
            self._K_cache[key] = _to_4x4(self.intrinsics(line))
        return self._K_cache[key]

    # ------------------------------------------------------------------ loading

    def _load_frame(self, line: SplitLine, offset: int) -> np.ndarray:
        path = self.frame_path(line, offset)
        image = read_rgb(path)
        if image is None:
            state = "missing" if not os.path.exists(path) else "unreadable (corrupt or truncated)"
            raise DatasetError(f"{line.where()} ('{line.text()}'), frame {offset:+d}: {state} image {path}")
        if not np.isfinite(image).all():
            raise DatasetError(f"{line.where()} ('{line.text()}'), frame {offset:+d}: {path} holds non-finite "
                               "pixel values (NaN or inf; a floating-point image?): frames must be 8- or 16-bit")
        image = self.crop(image, line)
        return resize_image(image, self.width, self.height)

    def _load_mask(self, line: SplitLine, offset: int) -> np.ndarray:
        frame = self.frame_path(line, offset)
        path = self.mask_path(frame)
        if path is None:
            raise DatasetError(f"{line.where()} ('{line.text()}'), frame {offset:+d}: no label map "
                               f"{mask_stem(self.mask_dir, self.data_path, frame)}.png|.npy "
                               f"(scripts/generate_masks.py, or --lambda_mes 0)")
        try:
            labels = load_label_map(path)
        except MaskError as exc:
            raise DatasetError(f"{line.where()}: {exc}") from None
        labels = self.crop(labels, line)
        if labels.shape != (self.height, self.width):
            labels = cv2.resize(labels.astype(np.int32), (self.width, self.height),
                                interpolation=cv2.INTER_NEAREST_EXACT)
        return labels.astype(np.int64)

    @staticmethod
    def _jitter_fn() -> Callable[[torch.Tensor], torch.Tensor]:
        """One ColorJitter parameter draw, returned as a function applied to every frame and scale."""
        order, b, c, s, h = ColorJitter.get_params(list(JITTER["brightness"]), list(JITTER["contrast"]),
                                                   list(JITTER["saturation"]), list(JITTER["hue"]))

        def apply(image: torch.Tensor) -> torch.Tensor:
            for fn in order.tolist():
                if fn == 0:
                    image = TF.adjust_brightness(image, b)
                elif fn == 1:
                    image = TF.adjust_contrast(image, c)
                elif fn == 2:
                    image = TF.adjust_saturation(image, s)
                else:
                    image = TF.adjust_hue(image, h)
            return image.clamp_(0.0, 1.0)

        return apply

    def __getitem__(self, index: int) -> Dict[Any, Any]:
        line = self.lines[index]
        do_jitter = self.is_train and torch.rand(()).item() < JITTER_PROB
        do_flip = self.is_train and torch.rand(()).item() < FLIP_PROB
        jitter = self._jitter_fn() if do_jitter else None
        sample: Dict[Any, Any] = {"index": int(index), "do_flip": bool(do_flip)}
        for f in self.frame_ids:
            image = self._load_frame(line, f)
            if do_flip:
                image = image[:, ::-1]
            for s in range(self.num_scales):
                if s > 0:
                    image = cv2.resize(image, (self.width // 2 ** s, self.height // 2 ** s),
                                       interpolation=cv2.INTER_AREA)
                tensor = torch.from_numpy(np.ascontiguousarray(image).transpose(2, 0, 1).copy())
                sample[("color", f, s)] = tensor
                sample[("color_aug", f, s)] = jitter(tensor.clone()) if jitter is not None else tensor
            if self.use_masks:
                labels = self._load_mask(line, f)
                if do_flip:
                    labels = labels[:, ::-1]
                sample[("mask", f)] = torch.from_numpy(np.ascontiguousarray(labels))
        K = self.K_normalised(line).copy()
        if do_flip and self.flip_cx:
            K[0, 2] = 1.0 - K[0, 2]
        for s in range(self.num_scales):
            K_s = normalised_K_to_scale(K, self.width, self.height, s)
            sample[("K", s)] = torch.from_numpy(K_s)
            sample[("inv_K", s)] = torch.from_numpy(np.linalg.pinv(K_s).astype(np.float32))
        return sample

    # ------------------------------------------------------------------ start-up check

    def check(self, check_depth: Optional[bool] = None) -> None:
        """Verify, before any training step, that every file the split needs exists and is readable
        (``datasets.checks.check_split``; ``check_depth`` default: the dataset's). Raises one ``DatasetError``."""
        check_split(self, self.check_depth if check_depth is None else check_depth)

    # ------------------------------------------------------------------ construction helper

    @staticmethod
    def unique(paths: Iterable[str]) -> List[str]:
        return list(dict.fromkeys(paths))
