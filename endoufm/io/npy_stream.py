"""Write and read ``N×h×w`` float32 frame stacks one frame at a time (never the whole array in memory).

- ``NpyStreamWriter``: an ``.npy`` of known shape written frame by frame into a temporary file
  (``io.atomic.atomic_write``), renamed into place by ``close()``; an error or a kill leaves any earlier file of
  that name as it was (``evaluate_depth.py --save_pred_disps``).
- ``NpyFrames``: frame ``i`` of such a stack on disk, a ``.npy`` memory-mapped or an ``.npz`` (key ``data``)
  streamed by ``npz_stream.NpzStreamReader`` (``evaluate_depth.py --ext_disp_to_eval``); ``N×1×h×w`` stacks
  are read as ``N×h×w``.
"""

from __future__ import annotations

import os
from typing import Tuple

import numpy as np

from ..errors import disk_error
from .atomic import atomic_write
from .npz_stream import NpzStreamError, NpzStreamReader

__all__ = ["NpyStreamWriter", "NpyFrames"]


class NpyStreamWriter:
    """An ``.npy`` of float32 frames, ``shape = (N, ...)`` known up front, written frame by frame to a temporary
    file and renamed onto ``path`` by ``close()``; ``discard()`` drops it (``path`` stays as it was)."""

    def __init__(self, path: str, shape: Tuple[int, ...]) -> None:
        self.path, self.shape, self.count = path, tuple(int(s) for s in shape), 0
        self._atomic = atomic_write(path)
        self.tmp = self._atomic.__enter__()
        self._file = open(self.tmp, "wb")
        try:
            np.lib.format.write_array_header_1_0(self._file, {"descr": np.lib.format.dtype_to_descr(
                np.dtype(np.float32)), "fortran_order": False, "shape": self.shape})
        except OSError as exc:
            self._abort(exc)

    def discard(self) -> None:
        """Remove the temporary file (an earlier file at ``path`` stays as it was)."""
        try:
            self._file.close()
        except OSError:
            pass
        if os.path.exists(self.tmp):
            os.remove(self.tmp)

    def _abort(self, exc: BaseException) -> None:
        self.discard()
        raise disk_error(self.path, exc) from exc

    def write(self, frame: np.ndarray) -> None:
        try:
            self._file.write(np.ascontiguousarray(frame, dtype=np.float32).tobytes())
        except OSError as exc:
            self._abort(exc)
        self.count += 1

    def close(self) -> None:
        """Rename the complete file onto ``path``; fewer or more frames than announced is an error."""
        if self.count != self.shape[0]:
            raise NpzStreamError(f"{self.path}: {self.count} frames written, {self.shape[0]} expected")
        try:
            self._file.close()
        except OSError as exc:
            self._abort(exc)
        self._atomic.__exit__(None, None, None)


class NpyFrames:
    """Frames of an ``N×h×w`` array on disk (.npy memory-mapped, or .npz key ``data`` streamed).

    ``label`` (the option that named the file) and ``what`` (what the frames are) go into the error messages,
    which raise ``error`` (default ``NpzStreamError``; a command passes its own error type).
    """

    def __init__(self, path: str, label: str = "", what: str = "frames", error: type = NpzStreamError) -> None:
        prefix = f"{label} " if label else ""
        if not os.path.isfile(path):
            raise error(f"{label or 'frames'}: file not found: {path}")
        self.path = path
        if path.endswith(".npz"):
            self._arr = NpzStreamReader(path, key="data")
            shape = tuple(self._arr.shape)
        else:
            try:
                self._arr = np.load(path, mmap_mode="r")
            except ValueError as exc:
                raise error(f"{prefix}{path}: not a .npy array ({exc})") from None
            shape = self._arr.shape
        if len(shape) == 4 and shape[1] == 1:
            self._squeeze = True
            shape = (shape[0],) + tuple(shape[2:])
        else:
            self._squeeze = False
        if len(shape) != 3:
            raise error(f"{prefix}{path}: expected {what} N×h×w, got shape {shape}")
        self.shape = shape

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, i: int) -> np.ndarray:
        frame = np.asarray(self._arr[i], dtype=np.float32)
        return frame[0] if self._squeeze else frame
