#!/usr/bin/env python
"""The official SCARED release → the ``af`` layout EndoUFM (and AF-SfMLearner, EndoDAC's GT scripts) read.

For every ``dataset_N/keyframe_M`` found under ``--release`` (at any depth, e.g. under ``train/`` and
``test/``; ``datasetN/keyframeM`` without underscores too):

- ``data/rgb.mp4`` (1280×2048, left view on top) → ``<out>/datasetN/keyframeM/image_02/data/{f:010d}.png``,
  f = video frame + 1 (1-based, as ffmpeg's ``%10d.png``), rows 0:1024 (the top half) kept; decoded with
  OpenCV (no ffmpeg binary needed). A keyframe without a video gets its ``Left_Image.png`` as frame 1.
- ``data/scene_points.tar.gz`` → ``<out>/datasetN/keyframeM/data/scene_points/scene_pointsNNNNNN.tiff``
- ``data/frame_data.tar.gz``   → ``<out>/datasetN/keyframeM/data/frame_data/frame_dataNNNNNN.json``
  (members are taken by file name; nothing is extracted outside these folders)
- ``endoscope_calibration.yaml`` is copied beside ``image_02``.
- Keyframes are renumbered 0–4 → 1–5 in every dataset that has a ``keyframe_0`` (datasets 8 and 9).

Finished files are kept (re-running resumes) unless ``--overwrite``. Finally every line of the split
(``--split``, default ``endovis``: train/val need frames f−1, f, f+1; test lines also the depth TIFF; the pose
sequences frames f, f+1 and their frame_data) is checked to resolve; the exit code is 1 if any does not.
"""

from __future__ import annotations

import os
import re
import shutil
import sys
import tarfile
from typing import Dict, List, Optional, Sequence, Tuple

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import cv2  # noqa: E402

from endoufm.io.atomic import atomic_write  # noqa: E402
from endoufm.options import new_parser, unify_booleans  # noqa: E402

# the repository's splits/ folder (endoufm.datasets.splits.SPLITS_ROOT; the datasets, which load torch, are
# imported only when used, so that --help is fast)
SPLITS_ROOT = os.path.join(ROOT, "splits")


def _dataset_error(message: str) -> Exception:
    from endoufm.datasets.splits import DatasetError

    return DatasetError(message)

_DATASET = re.compile(r"^dataset_?(\d+)$")
_KEYFRAME = re.compile(r"^keyframe_?(\d+)$")
_MEMBER = {"scene_points": re.compile(r"^scene_points\d+\.tiff?$"),
           "frame_data": re.compile(r"^frame_data\d+\.json$")}


def find_keyframes(release: str, max_depth: int = 4) -> List[Tuple[int, int, str]]:
    """``(dataset, keyframe, folder)`` of every keyframe folder under ``release`` (sorted)."""
    found = []
    release = os.path.abspath(release)
    for root, dirs, _ in os.walk(release):
        if root[len(release):].count(os.sep) >= max_depth:
            dirs[:] = []
            continue
        m = _DATASET.match(os.path.basename(root))
        if not m:
            continue
        for d in sorted(dirs):
            k = _KEYFRAME.match(d)
            if k:
                found.append((int(m.group(1)), int(k.group(1)), os.path.join(root, d)))
        dirs[:] = [d for d in dirs if not _KEYFRAME.match(d)]
    seen: Dict[Tuple[int, int], str] = {}
    for ds, kf, folder in found:
        if (ds, kf) in seen:
            raise _dataset_error(f"keyframe {ds}/{kf} found twice: {seen[(ds, kf)]} and {folder}")
        seen[(ds, kf)] = folder
    return sorted(found)


def renumbered(keyframes: Sequence[Tuple[int, int, str]]) -> List[Tuple[int, int, str]]:
    """Shift keyframes 0..4 → 1..5 in datasets that have a keyframe 0."""
    with_zero = {ds for ds, kf, _ in keyframes if kf == 0}
    return [(ds, kf + 1 if ds in with_zero else kf, folder) for ds, kf, folder in keyframes]


def extract_video(video: str, out_dir: str, overwrite: bool, progress: bool = False) -> int:
    """Decode ``video`` and write the top half of every frame as ``{i+1:010d}.png``; returns the count."""
    os.makedirs(out_dir, exist_ok=True)
    cap = cv2.VideoCapture(video)
    if not cap.isOpened():
        raise _dataset_error(f"cannot open video {video} (OpenCV without FFMPEG support?)")
    count = 0
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            count += 1
            path = os.path.join(out_dir, f"{count:010d}.png")
            if not overwrite and os.path.isfile(path):
                continue
            left = frame[: frame.shape[0] // 2]
            with atomic_write(path) as tmp:
                if not cv2.imwrite(tmp, left):
                    raise OSError(f"could not write {path}")
            if progress and count % 200 == 0:
                print(f"    {count} frames", flush=True)
    finally:
        cap.release()
    if count == 0:
        raise _dataset_error(f"{video}: no frame could be decoded")
    return count


def extract_members(archive: str, out_dir: str, kind: str, overwrite: bool) -> int:
    """Extract the ``kind`` files (by file name) of a ``.tar.gz`` flat into ``out_dir``; returns the count."""
    os.makedirs(out_dir, exist_ok=True)
    pattern = _MEMBER[kind]
    count = 0
    try:
        with tarfile.open(archive, "r:*") as tar:
            for member in tar:
                name = os.path.basename(member.name)
                if not member.isfile() or not pattern.match(name):
                    continue
                count += 1
                target = os.path.join(out_dir, name)
                if not overwrite and os.path.isfile(target):
                    continue
                src = tar.extractfile(member)
                with atomic_write(target) as tmp, open(tmp, "wb") as dst:
                    shutil.copyfileobj(src, dst, 16 << 20)
    except tarfile.TarError as exc:
        raise _dataset_error(f"{archive}: not a readable tar archive ({exc})") from None
    return count


def prepare_keyframe(src: str, dst: str, overwrite: bool, progress: bool) -> Dict[str, int]:
    data = os.path.join(src, "data")
    counts = {"frames": 0, "scene_points": 0, "frame_data": 0}
    frames_dir = os.path.join(dst, "image_02", "data")
    video = os.path.join(data, "rgb.mp4")
    if os.path.isfile(video):
        counts["frames"] = extract_video(video, frames_dir, overwrite, progress)
    else:
        still = os.path.join(src, "Left_Image.png")
        if os.path.isfile(still):
            os.makedirs(frames_dir, exist_ok=True)
            target = os.path.join(frames_dir, f"{1:010d}.png")
            if overwrite or not os.path.isfile(target):
                shutil.copyfile(still, target)
            counts["frames"] = 1
    for kind in ("scene_points", "frame_data"):
        archive = next((os.path.join(data, n) for n in (f"{kind}.tar.gz", f"{kind}.tgz", f"{kind}.tar")
                        if os.path.isfile(os.path.join(data, n))), None)
        if archive is not None:
            counts[kind] = extract_members(archive, os.path.join(dst, "data", kind), kind, overwrite)
        else:
            loose = os.path.join(data, kind)
            if os.path.isdir(loose):  # already extracted in the release copy
                os.makedirs(os.path.join(dst, "data", kind), exist_ok=True)
                for name in sorted(os.listdir(loose)):
                    if _MEMBER[kind].match(name):
                        target = os.path.join(dst, "data", kind, name)
                        if overwrite or not os.path.isfile(target):
                            shutil.copyfile(os.path.join(loose, name), target)
                        counts[kind] += 1
    calib = os.path.join(src, "endoscope_calibration.yaml")
    if os.path.isfile(calib):
        shutil.copyfile(calib, os.path.join(dst, "endoscope_calibration.yaml"))
    return counts


def check_split(out: str, split: str, img_ext: str = ".png") -> List[str]:
    """Check that every line of the split's files resolves in ``out``; returns the problem reports."""
    from endoufm.datasets.scared import SCAREDDataset
    from endoufm.datasets.splits import DatasetError, read_split_file, resolve_split_folder

    folder = resolve_split_folder(split)
    reports = []
    for name in sorted(os.listdir(folder)):
        if not name.endswith(".txt"):
            continue
        path = os.path.join(folder, name)
        lines = read_split_file(path)
        pose = name.startswith("test_files_sequence")
        frame_ids = [0, 1] if pose else ([0] if name == "test_files.txt" else [0, -1, 1])
        ds = SCAREDDataset(out, lines, path, 32, 32, frame_ids, False, img_ext=img_ext, layout="af",
                           check_depth=name == "test_files.txt")
        try:
            ds.check()
            if pose:
                missing = [(ln, o, ds.frame_data_path(ln, o)) for ln in lines for o in (0, 1)
                           if not os.path.isfile(ds.frame_data_path(ln, o))]
                if missing:
                    rows = [f"  line {ln.line_no} ('{ln.text()}'): frame_data missing: {p}"
                            for ln, _, p in missing[:10]]
                    raise DatasetError(f"split file {path}: {len(missing)} frame_data file(s) missing:\n"
                                       + "\n".join(rows))
            print(f"  {name}: {len(lines)} lines resolve")
        except DatasetError as exc:
            reports.append(str(exc))
    return reports


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = new_parser(__doc__)
    p.add_argument("--release", required=True, help="folder of the official SCARED release (dataset_N/...)")
    p.add_argument("--out", required=True, help="output folder (the --data_path for training)")
    p.add_argument("--split", default="endovis",
                   help="split checked at the end: a name under splits/ or a folder of split files "
                        f"(names under {SPLITS_ROOT}); 'none' skips the check")
    p.add_argument("--datasets", type=int, nargs="*", default=None, help="only these dataset numbers")
    p.add_argument("--overwrite", action="store_true", help="rewrite files that exist")
    p.add_argument("--check_only", action="store_true", help="only run the final split check on --out")
    p.add_argument("--quiet", action="store_true", help="no per-keyframe report and progress bars")
    args = unify_booleans(p).parse_args(argv)

    if not args.check_only:
        keyframes = find_keyframes(args.release)
        if not keyframes:
            print(f"error: no dataset_N/keyframe_M folders under {args.release}", file=sys.stderr)
            return 1
        renamed = renumbered(keyframes)
        for (ds, kf_old, src), (_, kf, _) in zip(keyframes, renamed):
            if args.datasets and ds not in args.datasets:
                continue
            dst = os.path.join(args.out, f"dataset{ds}", f"keyframe{kf}")
            note = f" (renamed from keyframe {kf_old})" if kf != kf_old else ""
            if not args.quiet:
                print(f"dataset{ds}/keyframe{kf}{note} <- {src}", flush=True)
            counts = prepare_keyframe(src, dst, args.overwrite, not args.quiet)
            if not args.quiet:
                print(f"  {counts['frames']} frames, {counts['scene_points']} scene_points, "
                      f"{counts['frame_data']} frame_data", flush=True)
            if counts["scene_points"] and counts["frames"] != counts["scene_points"]:
                print(f"  WARNING: dataset{ds}/keyframe{kf}: {counts['frames']} video frames but "
                      f"{counts['scene_points']} scene_points files", flush=True)
    if args.split == "none":
        return 0
    print(f"checking split {args.split} against {args.out}", flush=True)
    reports = check_split(args.out, args.split)
    for r in reports:
        print(r, file=sys.stderr)
    if reports:
        print(f"error: {len(reports)} split file(s) do not resolve in {args.out}", file=sys.stderr)
        return 1
    print("every split line resolves")
    return 0


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
