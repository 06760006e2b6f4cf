"""Fast start-up checks of image and label-map files: size and readability from the header, no full decode.

``image_header(path)`` reads a frame's header with PIL (``Image.open`` parses the header only; the pixels are
decoded lazily, never here) and, for PNG and JPEG, checks that the file ends as a complete file does (the
``IEND`` chunk, the ``FFD9`` end-of-image marker): a 0-byte, truncated or non-image file is found in about
0.1 ms. ``label_map_header(path)`` does the same for a label map (a single-channel PNG or an ``.npy`` whose
header ``np.load(mmap_mode="r")`` reads).
"""

from __future__ import annotations

import os
from typing import Tuple

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

__all__ = ["HeaderProblem", "image_header", "label_map_header"]

_FRAME_MODES = {"1", "L", "LA", "P", "RGB", "RGBA", "RGBX", "I;16", "I;16B", "I;16L", "I;16N", "I", "CMYK",
                "YCbCr"}
_LABEL_MODES = {"L", "I;16", "I;16B", "I;16L", "I;16N", "I"}


class HeaderProblem(ValueError):
    """What is wrong with a file, as a short phrase (the caller adds the path and the split line)."""


def _tail_problem(path: str, fmt: str) -> None:
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        f.seek(max(0, size - 1024))
        tail = f.read()
    if fmt == "PNG" and b"IEND" not in tail:
        raise HeaderProblem("truncated PNG (no IEND chunk at its end)")
    if fmt == "JPEG" and b"\xff\xd9" not in tail:
        raise HeaderProblem("truncated JPEG (no end-of-image marker)")


def _decode_fallback(path: str):
    """A file PIL does not know (e.g. a multi-channel float TIFF): decoded once with OpenCV, as the loader would."""
    image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise HeaderProblem("not an image file (unrecognised content)")
    if image.dtype not in (np.uint8, np.uint16):
        raise HeaderProblem(f"a floating-point or unusual image ({image.dtype}): frames must be 8- or 16-bit")
    mode = "L" if image.ndim == 2 else "RGB"
    return "OpenCV", mode, (image.shape[1], image.shape[0])


def _open(path: str):
    if not os.path.isfile(path):
        raise HeaderProblem("missing")
    if os.path.getsize(path) == 0:
        raise HeaderProblem("empty file (0 bytes)")
    try:
        with Image.open(path) as im:
            fmt, mode, size = im.format, im.mode, im.size
    except UnidentifiedImageError:
        return _decode_fallback(path)
    except (OSError, SyntaxError, ValueError) as exc:
        raise HeaderProblem(f"unreadable image header ({exc})") from None
    _tail_problem(path, fmt)
    return fmt, mode, size


def image_header(path: str) -> Tuple[int, int]:
    """``(width, height)`` of a frame from its header; ``HeaderProblem`` if it is missing, empty, truncated,
    not an image, or a float image (frames are 8- or 16-bit)."""
    fmt, mode, size = _open(path)
    if mode not in _FRAME_MODES or fmt == "TIFF" and mode in ("I", "F"):
        raise HeaderProblem(f"a {fmt} image of mode {mode} (floating-point or unusual pixels): frames must be "
                            f"8- or 16-bit images")
    ext = os.path.splitext(path)[1].lower()
    expected = {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG"}.get(ext)
    if expected is not None and fmt != expected:
        raise HeaderProblem(f"its content is a {fmt} image, not {expected} as its name says")
    return int(size[0]), int(size[1])


def label_map_header(path: str) -> Tuple[int, int]:
    """``(width, height)`` of a label map (``.png`` single-channel 8/16-bit, or ``.npy`` 2-D integers)."""
    if path.endswith(".npy"):
        if not os.path.isfile(path):
            raise HeaderProblem("missing")
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:
            raise HeaderProblem(f"unreadable .npy label map ({exc})") from None
        if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.integer):
            raise HeaderProblem(f"a label map must be a 2-D integer array, got {arr.dtype} {arr.shape}")
        return int(arr.shape[1]), int(arr.shape[0])
    fmt, mode, size = _open(path)
    if fmt != "PNG" or mode not in _LABEL_MODES:
        raise HeaderProblem(f"a label map must be a single-channel 8/16-bit PNG, got a {fmt} image of mode "
                            f"{mode} (an RGB visualisation instead of a label map?)")
    return int(size[0]), int(size[1])
