"""Reading and resizing images, the one way every dataset, script and prediction does it.

- ``read_rgb(path)``: RGB float32 in [0, 1], ``H×W×3``, from an 8- or 16-bit file (``None`` if unreadable);
- ``read_rgb_uint8(path)``: RGB uint8 ``H×W×3`` (``None`` if unreadable), for the SAM / SLIC mask generators;
- ``resize_image(image, width, height)``: OpenCV ``INTER_AREA`` when shrinking, bilinear when enlarging (as the
  datasets resize frames), or one interpolation named by ``mode``;
- ``IMAGE_EXTENSIONS``: the extensions a folder of frames is listed by.
"""

from __future__ import annotations

from typing import Optional

import cv2
import numpy as np

__all__ = ["IMAGE_EXTENSIONS", "read_rgb", "read_rgb_uint8", "resize_image"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

_MODES = {"area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR}


def read_rgb(path: str) -> Optional[np.ndarray]:
    """Read an image as RGB float32 [0, 1] ``H×W×3`` (8- or 16-bit files); ``None`` if unreadable."""
    image = cv2.imread(path, cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)
    if image is None:
        return None
    scale = 65535.0 if image.dtype == np.uint16 else 255.0
    return np.ascontiguousarray(image[:, :, ::-1], dtype=np.float32) / np.float32(scale)


def read_rgb_uint8(path: str) -> Optional[np.ndarray]:
    """Read an image as RGB uint8 ``H×W×3`` (16-bit files reduced to 8 bits by OpenCV); ``None`` if unreadable."""
    image = cv2.imread(path, cv2.IMREAD_COLOR)
    if image is None:
        return None
    return np.ascontiguousarray(image[:, :, ::-1])


def resize_image(image: np.ndarray, width: int, height: int, mode: str = "auto") -> np.ndarray:
    """``image`` (``H×W`` or ``H×W×C``) at ``width × height``; unchanged when it has that size already.

    ``mode``: "auto" (``INTER_AREA`` when either side shrinks, bilinear otherwise), "area" or "linear".
    """
    if image.shape[1] == width and image.shape[0] == height:
        return image
    if mode == "auto":
        shrink = image.shape[1] > width or image.shape[0] > height
        interpolation = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    else:
        interpolation = _MODES[mode]
    return cv2.resize(image, (width, height), interpolation=interpolation)
