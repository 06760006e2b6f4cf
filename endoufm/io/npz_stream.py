"""Write and read big ``.npz`` arrays one frame at a time (never the whole array in memory).

``NpzStreamWriter`` writes an uncompressed ``.npz`` (a zip holding ``<key>.npy``: the ``np.lib.format``
header, then the rows) that ``np.load`` reads as usual. ``NpzStreamReader`` reads frame ``i`` of such a file
by seeking inside the stored zip member; a compressed ``.npz`` (``np.savez_compressed``) is read
sequentially instead (random access re-reads from the start; a warning says so). Plain ``.npy`` files are
read the same way as stored members. SCARED's test depth GT is 551×1024×1280 float32 = 2.9 GB.
"""

from __future__ import annotations

import os
import struct
import warnings
import zipfile
from typing import IO, Optional, Sequence, Tuple

import numpy as np

from ..errors import EndoUFMError
from .atomic import atomic_write

__all__ = ["NpzStreamWriter", "NpzStreamReader", "NpzStreamError"]

_LOCAL_HEADER = struct.Struct("<4s5H3L2H")  # zip local file header (30 bytes)
_COPY_CHUNK = 64 << 20


class NpzStreamError(EndoUFMError, ValueError):
    """A streamed ``.npz`` cannot be written or read as asked."""


def _header(shape: Tuple[int, ...], dtype: np.dtype) -> dict:
    return {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": tuple(shape)}


def _write_header(fp: IO[bytes], shape: Tuple[int, ...], dtype: np.dtype) -> None:
    d = _header(shape, dtype)
    try:
        np.lib.format.write_array_header_1_0(fp, d)
    except ValueError:  # header longer than 65535 bytes
        np.lib.format.write_array_header_2_0(fp, d)


class NpzStreamWriter:
    """Write frames of shape ``shape_tail`` into ``<path>`` as member ``<key>.npy`` (``N×shape_tail``).

    ``num_frames`` known up front: rows go straight into the zip member. Unknown: rows are staged in a
    temporary raw file next to ``path`` and copied into the zip on ``close()`` (disk, not memory).
    The ``.npz`` is written to an ``io.atomic.atomic_write`` temporary file and renamed onto ``path`` on
    ``close()``; leaving a ``with`` block by an exception removes the partial files.
    """

    def __init__(self, path: str, key: str = "data", shape_tail: Sequence[int] = (),
                 dtype: np.dtype = np.float32, num_frames: Optional[int] = None) -> None:
        self.path = path
        self.key = key
        self.shape_tail = tuple(int(s) for s in shape_tail)
        self.dtype = np.dtype(dtype)
        self.num_frames = None if num_frames is None else int(num_frames)
        self.count = 0
        self._closed = False
        folder = os.path.dirname(os.path.abspath(path))
        os.makedirs(folder, exist_ok=True)
        self._atomic = atomic_write(path)
        self._tmp = self._atomic.__enter__()
        self._rows_path: Optional[str] = None
        self._zip: Optional[zipfile.ZipFile] = None
        self._stream: Optional[IO[bytes]] = None
        if self.num_frames is not None:
            self._open_member(self.num_frames)
        else:
            self._rows_path = path + ".rows.tmp"
            self._stream = open(self._rows_path, "wb")

    def _open_member(self, n: int) -> None:
        self._zip = zipfile.ZipFile(self._tmp, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True)
        self._stream = self._zip.open(self.key + ".npy", mode="w", force_zip64=True)
        _write_header(self._stream, (n,) + self.shape_tail, self.dtype)

    def write(self, frame: np.ndarray) -> None:
        """Append one frame (shape ``shape_tail``; cast to ``dtype``)."""
        if self._closed:
            raise NpzStreamError(f"{self.path}: writer is closed")
        frame = np.asarray(frame)
        if tuple(frame.shape) != self.shape_tail:
            raise NpzStreamError(f"{self.path}: frame {self.count} has shape {tuple(frame.shape)}, "
                                 f"expected {self.shape_tail}")
        if self.num_frames is not None and self.count >= self.num_frames:
            raise NpzStreamError(f"{self.path}: more than the announced {self.num_frames} frames")
        self._stream.write(np.ascontiguousarray(frame, dtype=self.dtype).tobytes())
        self.count += 1

    def write_many(self, frames: np.ndarray) -> None:
        for frame in frames:
            self.write(frame)

    def close(self) -> str:
        """Finish the file; returns its path."""
        if self._closed:
            return self.path
        if self.num_frames is not None:
            if self.count != self.num_frames:
                self.abort()
                raise NpzStreamError(f"{self.path}: {self.count} frames written, {self.num_frames} announced")
            self._stream.close()
            self._zip.close()
        else:
            self._stream.close()
            self._open_member(self.count)
            with open(self._rows_path, "rb") as rows:
                while True:
                    chunk = rows.read(_COPY_CHUNK)
                    if not chunk:
                        break
                    self._stream.write(chunk)
            self._stream.close()
            self._zip.close()
            os.remove(self._rows_path)
        self._atomic.__exit__(None, None, None)  # the rename onto path
        self._closed = True
        return self.path

    def abort(self) -> None:
        """Drop everything written (no output file)."""
        for closer in (self._stream, self._zip):
            try:
                if closer is not None:
                    closer.close()
            except Exception:  # noqa: BLE001 - best-effort clean-up
                pass
        for p in (self._tmp, self._rows_path):
            if p and os.path.exists(p):
                os.remove(p)
        self._closed = True

    def __enter__(self) -> "NpzStreamWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class NpzStreamReader:
    """Frame-wise reader of ``<key>`` in an ``.npz`` (or a ``.npy`` file): ``len()``, ``shape``, ``dtype``,
    ``reader[i]`` → ``shape[1:]`` array, reading only that frame (stored members and ``.npy``)."""

    def __init__(self, path: str, key: str = "data") -> None:
        if not os.path.isfile(path):
            raise NpzStreamError(f"file not found: {path}")
        self.path = path
        self.key = key
        self.sequential = False
        self._file: Optional[IO[bytes]] = None
        self._zip: Optional[zipfile.ZipFile] = None
        self._member: Optional[IO[bytes]] = None
        self._next = 0
        if path.endswith(".npy"):
            self._file = open(path, "rb")
            self._read_header(self._file, 0)
            return
        try:
            self._zip = zipfile.ZipFile(path, "r")
        except zipfile.BadZipFile:
            raise NpzStreamError(f"{path}: not an .npz (zip) file") from None
        name = key + ".npy"
        try:
            info = self._zip.getinfo(name)
        except KeyError:
            members = [n[:-4] if n.endswith(".npy") else n for n in self._zip.namelist()]
            raise NpzStreamError(f"{path}: no array {key!r} (arrays: {members})") from None
        if info.compress_type == zipfile.ZIP_STORED:
            self._file = open(path, "rb")
            self._file.seek(info.header_offset)
            fields = _LOCAL_HEADER.unpack(self._file.read(_LOCAL_HEADER.size))
            if fields[0] != b"PK\x03\x04":
                raise NpzStreamError(f"{path}: corrupt zip local header for {name}")
            name_len, extra_len = fields[-2], fields[-1]
            self._read_header(self._file, info.header_offset + _LOCAL_HEADER.size + name_len + extra_len)
        else:
            self.sequential = True
            warnings.warn(f"{path} is a compressed .npz: frames are read sequentially (random access restarts "
                          f"from the first frame); write it with NpzStreamWriter / np.savez for random access",
                          stacklevel=2)
            self._info = info
            self._member = self._zip.open(info)
            self._read_header(self._member, None)

    def _read_header(self, fp: IO[bytes], start: Optional[int]) -> None:
        if start is not None:
            fp.seek(start)
        version = np.lib.format.read_magic(fp)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fp)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fp)
        if fortran and len(shape) > 1:
            raise NpzStreamError(f"{self.path}: {self.key} is stored in Fortran order; frames are not contiguous")
        if dtype.hasobject:
            raise NpzStreamError(f"{self.path}: {self.key} holds Python objects")
        if len(shape) == 0:
            raise NpzStreamError(f"{self.path}: {self.key} is a scalar, not a stack of frames")
        self.shape: Tuple[int, ...] = tuple(shape)
        self.dtype = dtype
        self._frame_bytes = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize
        self._data_start = fp.tell() if start is not None else None

    def __len__(self) -> int:
        return self.shape[0]

    def _read(self, fp: IO[bytes], index: int) -> np.ndarray:
        data = fp.read(self._frame_bytes)
        if len(data) != self._frame_bytes:
            raise NpzStreamError(f"{self.path}: truncated at frame {index}")
        return np.frombuffer(data, dtype=self.dtype).reshape(self.shape[1:]).copy()

    def __getitem__(self, index: int) -> np.ndarray:
        if not isinstance(index, (int, np.integer)):
            raise TypeError(f"NpzStreamReader indices are integers, got {type(index).__name__}")
        n = self.shape[0]
        i = int(index) + n if index < 0 else int(index)
        if not 0 <= i < n:
            raise IndexError(f"frame {index} out of range for {n} frames in {self.path}")
        if not self.sequential:
            self._file.seek(self._data_start + i * self._frame_bytes)
            return self._read(self._file, i)
        if i < self._next:
            self._member.close()
            self._member = self._zip.open(self._info)
            self._read_header(self._member, None)
            self._next = 0
        while self._next < i:
            self._read(self._member, self._next)
            self._next += 1
        frame = self._read(self._member, i)
        self._next = i + 1
        return frame

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def close(self) -> None:
        for h in (self._member, self._file, self._zip):
            if h is not None:
                h.close()

    def __enter__(self) -> "NpzStreamReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
