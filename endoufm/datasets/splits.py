"""Split files: robust parsing and resolution of ``--split`` / ``--eval_split`` values.

A split file has one sample per line: ``folder frame [side]`` separated by tabs and/or spaces
(``dataset3/keyframe4<TAB>390<TAB>l``). CRLF endings and blank lines are accepted; anything else is a
``DatasetError`` naming the file and the 1-based line number. ``side`` defaults to ``l``.

Split values (``opts.split`` for train/val, ``opts.eval_split`` for test):

- a name under the repository's ``splits/`` folder (``endovis``, ``hamlyn``),
- a path to a folder holding ``train_files.txt`` / ``val_files.txt`` / ``test_files.txt``,
- for test only: a path to a split file, a file name relative to ``splits/``
  (``endovis/test_files_sequence1.txt``), ``sequence1`` / ``sequence2`` (the SCARED pose sequences
  ``splits/endovis/test_files_sequence{1,2}.txt``), or ``all`` (every frame of a test-only dataset folder,
  SERV-CT and EndoNeRF).
"""

from __future__ import annotations

import hashlib
import os
import re
import zipfile
from dataclasses import dataclass
from typing import List, Optional

from ..errors import EndoUFMError
from ..io.atomic import write_text
from ..io.checksum import sha256_of, sha256_of_stream

__all__ = [
    "DatasetError",
    "SplitLine",
    "SPLITS_ROOT",
    "SIDES",
    "read_split_file",
    "write_split_file",
    "resolve_split_folder",
    "split_file_path",
    "split_folder_fingerprint",
]

SPLITS_ROOT = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "splits"))
"""The repository's ``splits/`` folder (split names are looked up here)."""

SIDES = ("l", "r")
_SIDE_ALIASES = {"l": "l", "r": "r", "2": "l", "3": "r", "left": "l", "right": "r"}
_FILE_OF = {"train": "train_files.txt", "val": "val_files.txt", "test": "test_files.txt"}
_SEQUENCE_NAME = re.compile(r"^sequence(\d+)$")


class DatasetError(EndoUFMError, ValueError):
    """Bad dataset input: a split line, a missing or unreadable file, a layout that matches nothing."""


@dataclass(frozen=True)
class SplitLine:
    """One sample of a split file: ``folder`` (relative), ``frame`` (as written), ``side`` ('l' or 'r')."""

    folder: str
    frame: int
    side: str
    file: str
    line_no: int

    def text(self) -> str:
        return f"{self.folder} {self.frame} {self.side}"

    def where(self) -> str:
        return f"{self.file}:{self.line_no}"


def read_split_file(path: str) -> List[SplitLine]:
    """Parse a split file into ``SplitLine`` s (tabs/spaces/CRLF/blank lines accepted).

    Raises ``DatasetError`` for a missing file, an empty file, or a malformed line (naming file and line).
    """
    if not os.path.isfile(path):
        raise DatasetError(f"split file not found: {path}")
    with open(path, "rb") as f:
        raw = f.read()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path}: not a text file ({exc})") from None
    lines: List[SplitLine] = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) not in (2, 3):
            raise DatasetError(f"{path}:{line_no}: expected 'folder frame [side]' separated by tabs or spaces, "
                               f"got {len(fields)} fields: {line.strip()!r}")
        folder, frame_text = fields[0], fields[1]
        side_text = fields[2] if len(fields) == 3 else "l"
        try:
            frame = int(frame_text)
        except ValueError:
            raise DatasetError(f"{path}:{line_no}: frame number must be an integer, got {frame_text!r} "
                               f"in {line.strip()!r}") from None
        if frame < 0:
            raise DatasetError(f"{path}:{line_no}: frame number must be >= 0, got {frame} in {line.strip()!r}")
        side = _SIDE_ALIASES.get(side_text.lower())
        if side is None:
            raise DatasetError(f"{path}:{line_no}: side must be one of l, r (or 2, 3), got {side_text!r} "
                               f"in {line.strip()!r}")
        if os.path.isabs(folder) or ".." in folder.replace("\\", "/").split("/"):
            raise DatasetError(f"{path}:{line_no}: folder must be relative to --data_path, got {folder!r}")
        lines.append(SplitLine(folder.replace("\\", "/").strip("/"), frame, side, path, line_no))
    if not lines:
        raise DatasetError(f"split file {path} holds no lines")
    return lines


def write_split_file(path: str, lines) -> None:
    """Write ``(folder, frame, side)`` tuples (or ``SplitLine`` s) tab-separated, LF endings, atomically."""
    rows = []
    for item in lines:
        folder, frame, side = (item.folder, item.frame, item.side) if isinstance(item, SplitLine) else item
        rows.append(f"{folder}\t{int(frame)}\t{side}\n")
    write_text(path, "".join(rows), newline="\n")


def resolve_split_folder(value: str, splits_root: str = SPLITS_ROOT) -> str:
    """A split name under ``splits_root`` or a folder path → the folder path (``DatasetError`` if neither)."""
    if value is None or str(value).strip() == "":
        raise DatasetError("no split given (--split / --eval_split)")
    if os.path.isdir(value):
        return os.path.abspath(value)
    named = os.path.join(splits_root, value)
    if os.path.isdir(named):
        return named
    raise DatasetError(f"split {value!r} is neither a folder nor a name under {splits_root} "
                       f"(names there: {', '.join(sorted(_names(splits_root))) or 'none'})")


def _names(root: str) -> List[str]:
    if not os.path.isdir(root):
        return []
    return [n for n in os.listdir(root) if os.path.isdir(os.path.join(root, n))]


def split_file_path(value: str, split: str, splits_root: str = SPLITS_ROOT) -> Optional[str]:
    """The split file for ``split`` ∈ {train, val, test} given a ``--split``/``--eval_split`` value.

    Returns ``None`` for the test value ``all`` (the dataset lists its own frames).
    """
    if split not in _FILE_OF:
        raise DatasetError(f"split must be one of train, val, test; got {split!r}")
    if split == "test":
        if value == "all":
            return None
        m = _SEQUENCE_NAME.match(str(value))
        if m and not os.path.exists(value):
            path = os.path.join(splits_root, "endovis", f"test_files_sequence{m.group(1)}.txt")
            if not os.path.isfile(path):
                raise DatasetError(f"--eval_split {value}: pose sequence file {path} not found")
            return path
        if os.path.isfile(value):
            return os.path.abspath(value)
        named_file = os.path.join(splits_root, value)
        if os.path.isfile(named_file):
            return named_file
    folder = resolve_split_folder(value, splits_root)
    path = os.path.join(folder, _FILE_OF[split])
    if not os.path.isfile(path):
        option = "--eval_split" if split == "test" else "--split"
        raise DatasetError(f"{option} {value!r}: {folder} holds no {_FILE_OF[split]}")
    return path


def frame_lines_in_folders(data_path: str, dataset: str, subfolder: str, pattern: str, example: str) -> List[SplitLine]:
    """Split lines (``--eval_split all``) for every frame of every ``<data_path>/<folder>/<subfolder>/`` file whose
    name fully matches ``pattern`` (its first group is the frame number), folders and files in sorted order.

    ``dataset`` and ``example`` (the layout, e.g. ``Experiment_N/Left_rectified/NNN.png``) name what was expected
    in the error when ``data_path`` is not a folder or holds no such frame.
    """
    if not os.path.isdir(data_path):
        raise DatasetError(f"{dataset} --data_path {data_path} is not a folder")
    lines: List[SplitLine] = []
    for folder in sorted(os.listdir(data_path)):
        frames = os.path.join(data_path, folder, subfolder)
        if not os.path.isdir(frames):
            continue
        for name in sorted(os.listdir(frames)):
            m = re.fullmatch(pattern, name)
            if m:
                lines.append(SplitLine(folder, int(m.group(1)), "l", f"<{data_path} all>", len(lines) + 1))
    if not lines:
        raise DatasetError(f"no {dataset} frames ({example}) under {data_path}")
    return lines


def split_folder_fingerprint(folder: str) -> str:
    """Hex SHA-256 of what a split folder holds: the names and bytes of its files, and for ``.npz`` files (the GT
    depths and poses) the names and bytes of their ``.npy`` members (each array's header and data), not the
    archive's bytes (which carry write times and the compression). Streamed: no array is loaded. Subfolders and
    the images the splits name are not read: it tells datasets with other frames or GT apart (another
    ``scripts/make_synthetic.py --seed``), not two folders whose images differ behind the same GT."""
    h = hashlib.sha256()
    for name in sorted(os.listdir(folder)):
        path = os.path.join(folder, name)
        if not os.path.isfile(path):
            continue
        h.update(name.encode() + b"\0")
        if name.endswith(".npz"):
            with zipfile.ZipFile(path) as archive:
                for member in sorted(archive.namelist()):
                    with archive.open(member) as f:
                        h.update(member.encode() + b"\0" + sha256_of_stream(f).encode())
        else:
            h.update(sha256_of(path).encode())
    return h.hexdigest()
