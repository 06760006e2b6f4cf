"""The start-up check of a dataset's split: every file the split needs exists and is readable, before any
training step (``MonoDataset.check`` runs ``check_split``).

Walks every line: all ``frame_ids`` frames and their label maps (if masks are enabled) — each read from its
header (``endoufm.io.image_headers``: readable, not truncated, not a float image, the size of the other files
of its folder, a size the dataset's ``image_size_problem`` accepts; no full decode), the depth GT (if asked),
the intrinsics; then decodes the first frame and checks its size. One ``DatasetError`` lists up to
``MAX_LISTED_PROBLEMS`` problems (split file and line number, the missing path, the layout expected) and their
count. If no target frame exists at all, it says which layouts were tried and what path each gives for the
first line.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any, Dict, List, Optional, Tuple

from tqdm import tqdm

from ..io.image_headers import HeaderProblem, image_header, label_map_header
from ..io.images import read_rgb
from ..masks import mask_stem
from .splits import DatasetError, SplitLine

if TYPE_CHECKING:
    from .base import MonoDataset

__all__ = ["check_split", "MAX_LISTED_PROBLEMS", "PROGRESS_MIN_FILES"]

MAX_LISTED_PROBLEMS = 10
PROGRESS_MIN_FILES = 3000  # a progress bar from this many frame files on


class _Problems:
    """What the walk over a split found: the problems listed (at most ``MAX_LISTED_PROBLEMS``), their count,
    the lines affected, with cached file existence and image headers."""

    def __init__(self, ds: "MonoDataset") -> None:
        self.ds = ds
        self.exists: Dict[str, bool] = {}
        self.listed: List[str] = []
        self.count = 0
        self.reported: Dict[str, None] = {}
        self.affected: Dict[int, str] = {}
        self.headers: Dict[str, Any] = {}  # path -> (width, height) or the problem's text
        self.folder_sizes: Dict[Tuple[str, str], Tuple[Tuple[int, int], str]] = {}  # (kind, folder) -> size, first
        self.sizes_checked: Dict[Tuple[int, int], Optional[str]] = {}

    def isfile(self, path: str) -> bool:
        if path not in self.exists:
            self.exists[path] = os.path.isfile(path)
        return self.exists[path]

    def report(self, line: SplitLine, what: str, path: Optional[str] = None) -> None:
        self.affected[line.line_no] = line.folder
        if path is not None:  # a missing file shared by several lines counts once
            if path in self.reported:
                return
            self.reported[path] = None
        self.count += 1
        if len(self.listed) < MAX_LISTED_PROBLEMS:
            self.listed.append(f"  line {line.line_no} ('{line.text()}'): {what}")

    def header(self, path: str, kind: str) -> Any:
        if path not in self.headers:
            try:
                self.headers[path] = (image_header if kind == "frame" else label_map_header)(path)
            except HeaderProblem as exc:
                self.headers[path] = str(exc)
        return self.headers[path]

    def check_header(self, line: SplitLine, path: str, kind: str, what: str) -> None:
        """Readable header, the folder's common size, and (frames) a size the dataset accepts."""
        size = self.header(path, kind)
        if isinstance(size, str):
            self.report(line, f"{what} {path}: {size}", path)
            return
        key = (kind, line.folder)
        if key not in self.folder_sizes:
            self.folder_sizes[key] = (size, path)
        expected, first = self.folder_sizes[key]
        if size != expected:
            self.report(line, f"{what} {path} is {size[0]}×{size[1]} pixels, expected {expected[0]}×{expected[1]} "
                              f"(the size of {first}, the first of folder {line.folder})", path)
            return
        if kind == "frame":
            if size not in self.sizes_checked:
                self.sizes_checked[size] = self.ds.image_size_problem(*size)
            if self.sizes_checked[size]:
                self.report(line, f"{what} {path} is {size[0]}×{size[1]} pixels: {self.sizes_checked[size]}", path)

    def check_frames(self, line: SplitLine) -> int:
        """The line's frames and their label maps; returns 1 when its target frame exists."""
        ds, target = self.ds, 0
        for f in ds.frame_ids:
            path = ds.frame_path(line, f)
            what = "frame" if f == 0 else f"neighbour frame {f:+d}"
            if self.isfile(path):
                if f == 0:
                    target = 1
            else:
                self.report(line, f"{what} missing: {path}", path)
                continue
            self.check_header(line, path, "frame", what)
            if ds.use_masks:
                mask = ds.mask_path(path)
                if mask is None:
                    stem = mask_stem(ds.mask_dir, ds.data_path, path)
                    self.report(line, f"label map of frame {f:+d} missing: {stem}.png (or .npy)", stem)
                else:
                    self.check_header(line, mask, "label map", f"label map of frame {f:+d}")
        return target

    def check_depth(self, line: SplitLine) -> None:
        depth = self.ds.depth_path(line)
        if depth is None or not self.isfile(depth):
            self.report(line, f"depth GT missing: {depth}{self.ds.expected_depth_note()}", depth)
        for companion in self.ds.depth_companions(line):
            if not self.isfile(companion):
                self.report(line, f"depth GT companion file missing: {companion}", companion)

    def error(self) -> DatasetError:
        """The one error listing the problems, their count, and hints (mask folder, lines per folder)."""
        ds, problems, n_problems = self.ds, self.listed, self.count
        more = f"\n  ... and {n_problems - len(problems)} more" if n_problems > len(problems) else ""
        hints = []
        if ds.use_masks and any("label map" in p for p in problems):
            hints.append(f"label maps are read from --mask_dir {ds.mask_dir} (make them with "
                         f"scripts/generate_masks.py, or disable L_mes with --lambda_mes 0)")
        per_folder: Dict[str, int] = {}
        for folder in self.affected.values():
            per_folder[folder] = per_folder.get(folder, 0) + 1
        if len(per_folder) > 1:
            top = sorted(per_folder.items(), key=lambda kv: -kv[1])[:8]
            hints.append("lines affected per folder: " + ", ".join(f"{k} {v}" for k, v in top)
                         + (f", ... ({len(per_folder) - len(top)} more folders)" if len(per_folder) > 8 else ""))
        hint = ("\n" + "\n".join(hints)) if hints else ""
        return DatasetError(
            f"split file {ds.split_file}: {n_problems} missing or bad file(s), needed by {len(self.affected)} of "
            f"its {len(ds.lines)} lines "
            f"(data_path {ds.data_path}, layout {ds.layout_description()}):\n"
            + "\n".join(problems) + more + hint)


def check_split(ds: "MonoDataset", check_depth: bool) -> None:
    """Verify every file ``ds``'s split needs (see the module docstring); raises one ``DatasetError``."""
    found = _Problems(ds)
    targets_found = 0
    intrinsics_seen: Dict[Tuple[Any, ...], None] = {}
    lines = ds.lines
    if len(ds.lines) * len(ds.frame_ids) >= PROGRESS_MIN_FILES:
        lines = tqdm(ds.lines, desc=f"checking {os.path.basename(ds.split_file)}", unit="line", leave=False)
    for line in lines:
        targets_found += found.check_frames(line)
        if check_depth:
            found.check_depth(line)
        key = ds.intrinsics_key(line)
        if key not in intrinsics_seen:
            intrinsics_seen[key] = None
            try:
                ds.K_normalised(line)
            except DatasetError as exc:
                found.report(line, f"intrinsics: {exc}")
    if targets_found == 0:
        raise DatasetError(layout_message(ds))
    if found.count:
        raise found.error()
    check_first_image(ds)


def check_first_image(ds: "MonoDataset") -> None:
    """Decode the first line's target frame and check its size."""
    line = ds.lines[0]
    path = ds.frame_path(line, 0)
    image = read_rgb(path)  # decoded as the loader decodes it
    if image is None:
        raise DatasetError(f"{line.where()} ('{line.text()}'): cannot decode image {path} "
                           f"(expected a {ds.img_ext} frame of the {ds.layout_description()} layout)")
    problem = ds.image_size_problem(image.shape[1], image.shape[0])
    if problem:
        raise DatasetError(f"{line.where()} ('{line.text()}'): {path} is {image.shape[1]}×{image.shape[0]} "
                           f"pixels: {problem}")


def layout_message(ds: "MonoDataset") -> str:
    """No target frame exists: which layouts were tried and what path each gives for the first line."""
    line = ds.lines[0]
    rows = [f"  {ds.layout_description()}: {ds.frame_path(line, 0)} (missing)"]
    matches = []
    for name, path in ds.layout_alternatives(line):
        ok = os.path.isfile(path)
        rows.append(f"  {name}: {path} ({'exists' if ok else 'missing'})")
        if ok:
            matches.append(name)
    suggestion = ""
    if matches:
        suggestion = "\nthe frames are found with: " + " or ".join(matches)
        if len(matches) > 1:
            suggestion += " (they number frames differently: check which numbering your files use)"
    return (f"split file {ds.split_file}: no target frame of its {len(ds.lines)} lines exists under "
            f"--data_path {ds.data_path} with layout {ds.layout_description()}.\n"
            f"First line {line.where()} ('{line.text()}') gives, per layout tried:\n"
            + "\n".join(rows) + suggestion)
