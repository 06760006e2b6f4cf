"""Point clouds of predicted depth: the pinhole intrinsics matrix, back-projection of a depth map to coloured
points, and PLY files (``x y z`` float32, ``red green blue`` uint8; binary little-endian or ASCII) written by
``scripts/predict.py --ply`` and read back by ``read_ply`` (docs/evaluation.md).
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from ..evaluation.figures import to_uint8_image
from ..io.atomic import atomic_write

__all__ = ["intrinsics_matrix", "depth_to_points", "write_ply", "read_ply"]


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                      normalized: bool = False) -> np.ndarray:
    """3×3 pinhole matrix in pixels of a ``width×height`` image; ``normalized``: fx, cx are fractions of the
    width and fy, cy of the height (monodepth2's / SCARED's normalised K)."""
    if normalized:
        fx, cx = fx * width, cx * width
        fy, cy = fy * height, cy * height
    if fx <= 0 or fy <= 0:
        raise ValueError(f"focal lengths must be > 0, got fx={fx}, fy={fy}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def depth_to_points(depth: np.ndarray, K: np.ndarray, image: Optional[np.ndarray] = None,
                    mask: Optional[np.ndarray] = None, stride: int = 1) -> Tuple[np.ndarray, np.ndarray]:
    """Back-project an ``H×W`` depth map with the 3×3 pixel intrinsics ``K``.

    Pixel (u, v) (integer coordinates, pixel centres at integers as in ``geometry.backproject``) →
    ``depth · K⁻¹ (u, v, 1)``. Returns points ``M×3`` (float32, depth units) and colours ``M×3`` uint8 (from
    ``image`` ``H×W×3``, grey if none). Invalid depths (≤ 0, non-finite) and pixels outside ``mask`` are skipped.
    """
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth_to_points: expected an H×W depth map, got shape {d.shape}")
    h, w = d.shape
    vs, us = np.mgrid[0:h:stride, 0:w:stride]
    z = d[vs, us]
    valid = np.isfinite(z) & (z > 0)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)[vs, us]
    K = np.asarray(K, dtype=np.float64)
    pix = np.stack([us[valid], vs[valid], np.ones(int(valid.sum()))]).astype(np.float64)
    pts = (np.linalg.inv(K) @ pix) * z[valid][None, :]
    if image is not None:
        img = to_uint8_image(image)
        if img.shape[:2] != (h, w):
            raise ValueError(f"depth_to_points: image {img.shape[:2]} and depth {(h, w)} sizes differ")
        cols = img[vs, us][valid]
    else:
        cols = np.full((pts.shape[1], 3), 200, dtype=np.uint8)
    return pts.T.astype(np.float32), cols.astype(np.uint8)


def write_ply(path: str, points: np.ndarray, colors: Optional[np.ndarray] = None, binary: bool = True) -> str:
    """PLY point cloud with ``x y z`` (float32) and ``red green blue`` (uint8); binary little-endian or ASCII."""
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"write_ply: expected points N×3, got shape {pts.shape}")
    cols = np.full((pts.shape[0], 3), 200, np.uint8) if colors is None else np.asarray(colors, dtype=np.uint8)
    if cols.shape != pts.shape:
        raise ValueError(f"write_ply: colours {cols.shape} do not match points {pts.shape}")
    header = "\n".join([
        "ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0", "comment written by endoufm",
        f"element vertex {pts.shape[0]}", "property float x", "property float y", "property float z",
        "property uchar red", "property uchar green", "property uchar blue", "end_header"]) + "\n"
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        f.write(header.encode("ascii"))
        if binary:
            rec = np.empty(pts.shape[0], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                                ("r", "u1"), ("g", "u1"), ("b", "u1")])
            rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
            rec["r"], rec["g"], rec["b"] = cols[:, 0], cols[:, 1], cols[:, 2]
            f.write(rec.tobytes())
        else:
            for p, c in zip(pts, cols):
                f.write(f"{p[0]:.6g} {p[1]:.6g} {p[2]:.6g} {c[0]} {c[1]} {c[2]}\n".encode("ascii"))
    return path


def read_ply(path: str) -> Tuple[np.ndarray, np.ndarray]:
    """Read a PLY written by ``write_ply`` → (points N×3 float32, colours N×3 uint8)."""
    with open(path, "rb") as f:
        lines = []
        while True:
            line = f.readline()
            if not line:
                raise ValueError(f"{path}: no end_header")
            line = line.decode("ascii").strip()
            lines.append(line)
            if line == "end_header":
                break
        count = next(int(t.split()[2]) for t in lines if t.startswith("element vertex"))
        fmt = next(t.split()[1] for t in lines if t.startswith("format"))
        if fmt == "binary_little_endian":
            rec = np.frombuffer(f.read(), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                                 ("r", "u1"), ("g", "u1"), ("b", "u1")], count=count)
            pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
            cols = np.stack([rec["r"], rec["g"], rec["b"]], axis=1)
        elif fmt == "ascii":
            data = np.loadtxt(f, ndmin=2, max_rows=count)
            pts, cols = data[:, :3].astype(np.float32), data[:, 3:6].astype(np.uint8)
        else:
            raise ValueError(f"{path}: unsupported PLY format {fmt!r}")
    return pts.astype(np.float32), cols.astype(np.uint8)
