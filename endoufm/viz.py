"""Pictures and 3-D outputs: colour maps, error maps, decomposition panels, trajectory plots, PLY clouds.

Images are ``H×W×3`` uint8 RGB arrays (``save_png`` writes them with OpenCV, converting to BGR). Matplotlib is
used with the Agg backend only (no display needed).

Figures meant to be looked at (``depth_figure``, ``abs_rel_figure``, ``depth_montage``,
``decomposition_figure``, ``plot_trajectories``) carry a title and, for every colour-mapped panel, a colour
bar with units: depth in mm (near = bright, ``magma_r``), Abs Rel on the paper's fixed 0–0.2 scale
(``jet``, larger errors saturate), pixels without GT grey. ``save_figure`` writes one atomically.
"""

from __future__ import annotations

import os
from typing import Optional, Sequence, Tuple

import numpy as np

__all__ = [
    "to_uint8_image",
    "colorize",
    "colorize_disparity",
    "colorize_depth",
    "error_map",
    "decomposition_panel",
    "save_png",
    "ABS_REL_MAX",
    "depth_display_range",
    "depth_figure",
    "abs_rel_figure",
    "depth_montage",
    "disparity_figure",
    "decomposition_figure",
    "save_figure",
    "plot_trajectories",
    "intrinsics_matrix",
    "depth_to_points",
    "write_ply",
    "read_ply",
]


def _colormap(name: str):
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib import colormaps

    if name not in colormaps:
        raise ValueError(f"unknown matplotlib colour map {name!r}")
    return colormaps[name]


def to_uint8_image(image: np.ndarray) -> np.ndarray:
    """``H×W×3`` (or ``3×H×W``, or ``H×W``) float in [0, 1] or uint8 → ``H×W×3`` uint8 RGB."""
    img = image.detach().cpu().numpy() if hasattr(image, "detach") else np.asarray(image)  # torch or numpy
    if img.ndim == 3 and img.shape[0] in (1, 3) and img.shape[-1] not in (1, 3):
        img = np.transpose(img, (1, 2, 0))
    if img.ndim == 2:
        img = img[..., None]
    if img.shape[-1] == 1:
        img = np.repeat(img, 3, axis=-1)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"expected an H×W×3 image, got shape {tuple(image.shape)}")
    if img.dtype == np.uint8:
        return img
    return (np.clip(img.astype(np.float64), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def colorize(values: np.ndarray, cmap: str = "magma", vmin: Optional[float] = None,
             vmax: Optional[float] = None, mask: Optional[np.ndarray] = None,
             invalid_color: Sequence[int] = (0, 0, 0)) -> np.ndarray:
    """``H×W`` values → ``H×W×3`` uint8 through a matplotlib colour map on ``[vmin, vmax]``.

    ``vmin`` / ``vmax`` default to the min / max of the valid values; pixels outside ``mask`` (or non-finite)
    get ``invalid_color``.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2:
        raise ValueError(f"colorize: expected an H×W map, got shape {v.shape}")
    valid = np.isfinite(v) if mask is None else (np.asarray(mask, dtype=bool) & np.isfinite(v))
    finite = v[valid]
    lo = float(finite.min()) if vmin is None and finite.size else (0.0 if vmin is None else float(vmin))
    hi = float(finite.max()) if vmax is None and finite.size else (1.0 if vmax is None else float(vmax))
    if hi <= lo:
        hi = lo + 1e-12
    norm = np.clip((np.where(valid, v, lo) - lo) / (hi - lo), 0.0, 1.0)
    rgb = (_colormap(cmap)(norm)[..., :3] * 255.0 + 0.5).astype(np.uint8)
    rgb[~valid] = np.asarray(invalid_color, dtype=np.uint8)
    return rgb


def colorize_disparity(disp: np.ndarray, percentile: float = 95.0, cmap: str = "magma",
                       mask: Optional[np.ndarray] = None) -> np.ndarray:
    """Disparity (near = large) → colours, ``[min, percentile]`` normalisation (monodepth2's pictures)."""
    d = np.asarray(disp, dtype=np.float64)
    valid = np.isfinite(d) if mask is None else (np.asarray(mask, dtype=bool) & np.isfinite(d))
    if not valid.any():
        return colorize(d, cmap, 0.0, 1.0, mask=valid)
    return colorize(d, cmap, float(d[valid].min()), float(np.percentile(d[valid], percentile)), mask=valid)


def colorize_depth(depth: np.ndarray, percentile: float = 95.0, cmap: str = "magma",
                   mask: Optional[np.ndarray] = None) -> np.ndarray:
    """Depth → colours of its inverse (near bright, as the disparity pictures); ``depth <= 0`` is invalid."""
    d = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(valid, 1.0 / np.where(valid, d, 1.0), np.nan)
    return colorize_disparity(inv, percentile, cmap, mask=valid)


def error_map(error: np.ndarray, vmax: float = 0.2, vmin: float = 0.0, cmap: str = "jet",
              mask: Optional[np.ndarray] = None) -> np.ndarray:
    """An error map (e.g. Abs Rel per pixel) on a FIXED scale ``[vmin, vmax]`` (0–0.2 as the paper's figures),
    so that pictures of different images and methods compare; pixels without GT (NaN or outside ``mask``) black."""
    return colorize(error, cmap, vmin, vmax, mask=mask)


def decomposition_panel(image: np.ndarray, reflectance: np.ndarray, shading: np.ndarray,
                        reconstruction: bool = True) -> np.ndarray:
    """Side-by-side ``[input | reflectance R | shading S | R·S]`` (each ``H×W×3``/``3×H×W`` in [0, 1])."""
    img = to_uint8_image(image)
    refl = np.asarray(to_uint8_image(reflectance), dtype=np.float64) / 255.0
    shad = np.asarray(to_uint8_image(shading), dtype=np.float64) / 255.0
    if not (img.shape == refl.shape == shad.shape):
        raise ValueError(f"decomposition_panel: shapes differ: image {img.shape}, R {refl.shape}, S {shad.shape}")
    tiles = [img, to_uint8_image(refl), to_uint8_image(shad)]
    if reconstruction:
        tiles.append(to_uint8_image(refl * shad))
    return np.concatenate(tiles, axis=1)


def save_png(path: str, rgb: np.ndarray) -> str:
    """Write an ``H×W×3`` uint8 RGB (or ``H×W``) image as PNG; creates the folder."""
    import cv2

    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    from .io.atomic import atomic_write

    img = np.asarray(rgb)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    with atomic_write(path) as tmp:
        if not cv2.imwrite(tmp, img):
            raise OSError(f"could not write {path}")
    return path


# --------------------------------------------------------------------------------------------------
# figures with colour bars
# --------------------------------------------------------------------------------------------------

ABS_REL_MAX = 0.2
"""Upper end of the Abs Rel colour scale (the paper's figures): the same error has the same colour in every
picture, errors above it saturate."""

DEPTH_CMAP = "magma_r"   # depth: near (small) bright, far dark, as the disparity pictures
ERROR_CMAP = "jet"
NO_GT_COLOR = "0.55"     # grey: pixels without valid GT


def _new_figure(ncols: int, aspect: float, panel_width: float = 3.6, extra_height: float = 0.7):
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    return Figure(figsize=(panel_width * ncols, panel_width * aspect + extra_height), dpi=100)


def _panel(fig, ax, data: np.ndarray, title: str, cmap: Optional[str] = None, vmin: Optional[float] = None,
           vmax: Optional[float] = None, label: Optional[str] = None, extend: str = "neither") -> None:
    """One panel: an RGB image (``cmap`` None) or an ``H×W`` map (NaN = grey) with a colour bar ``label``."""
    from matplotlib import colormaps

    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    if cmap is None:
        ax.imshow(to_uint8_image(data), interpolation="nearest")
        return
    colors = colormaps[cmap].with_extremes(bad=NO_GT_COLOR)
    values = np.ma.masked_invalid(np.asarray(data, dtype=np.float64))
    im = ax.imshow(values, cmap=colors, vmin=vmin, vmax=vmax, interpolation="nearest")
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02, extend=extend)
    bar.set_label(label or "", fontsize=8)
    bar.ax.tick_params(labelsize=7)


def depth_display_range(gt_depth: np.ndarray, low: float = 2.0, high: float = 98.0) -> Tuple[float, float]:
    """``(vmin, vmax)`` of the depth colour bar: the ``low``–``high`` percentiles of the valid (finite, > 0)
    GT depths, shared by the prediction and the GT pictures of a frame."""
    d = np.asarray(gt_depth, dtype=np.float64)
    v = d[np.isfinite(d) & (d > 0)]
    if v.size == 0:
        return 0.0, 1.0
    lo, hi = float(np.percentile(v, low)), float(np.percentile(v, high))
    return (lo, hi) if hi > lo else (lo, lo + 1e-6)


def _valid_depth(depth: np.ndarray) -> np.ndarray:
    d = np.asarray(depth, dtype=np.float64)
    return np.where(np.isfinite(d) & (d > 0), d, np.nan)


def depth_figure(depth: np.ndarray, title: str, vmin: float, vmax: float, units: str = "mm",
                 cmap: str = DEPTH_CMAP):
    """A depth map (``H×W``, ``units``; ≤ 0 / NaN grey) with a colour bar ``depth (units)``; returns the
    matplotlib Figure (``save_figure`` writes it)."""
    d = _valid_depth(depth)
    fig = _new_figure(1, d.shape[0] / d.shape[1])
    _panel(fig, fig.add_subplot(1, 1, 1), d, title, cmap, vmin, vmax, f"depth ({units})", "both")
    fig.tight_layout()
    return fig


def abs_rel_figure(abs_rel: np.ndarray, title: str, vmax: float = ABS_REL_MAX):
    """A per-pixel Abs Rel map ``|pred − gt| / gt`` (``H×W``, NaN = no GT, grey) on the fixed 0–``vmax``
    scale with its colour bar; returns the Figure."""
    e = np.asarray(abs_rel, dtype=np.float64)
    fig = _new_figure(1, e.shape[0] / e.shape[1])
    _panel(fig, fig.add_subplot(1, 1, 1), e, title, ERROR_CMAP, 0.0, vmax,
           f"Abs Rel |pred − GT| / GT (0–{vmax:g}, no GT grey)", "max")
    fig.tight_layout()
    return fig


def depth_montage(image: Optional[np.ndarray], pred_depth: np.ndarray, gt_depth: np.ndarray,
                  abs_rel: np.ndarray, title: str, units: str = "mm", vmax: float = ABS_REL_MAX,
                  depth_range: Optional[Tuple[float, float]] = None):
    """The paper's view of one frame: ``input | predicted depth | GT depth | Abs Rel`` in one row, the two
    depth panels on one colour scale (``depth_range``, default from the GT), Abs Rel on 0–``vmax``. Each map
    has its colour bar. ``image`` (``H×W×3`` / ``3×H×W``, [0, 1] or uint8; resized to the GT size) may be None
    (no input panel). Returns the Figure."""
    import cv2

    gt = _valid_depth(gt_depth)
    h, w = gt.shape
    lo, hi = depth_range if depth_range is not None else depth_display_range(gt)
    panels = []
    if image is not None:
        img = to_uint8_image(image)
        if img.shape[:2] != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
        panels.append((img, "input", None, None, None, None, "neither"))
    panels += [(_valid_depth(pred_depth), "predicted depth", DEPTH_CMAP, lo, hi, f"depth ({units})", "both"),
               (gt, "GT depth", DEPTH_CMAP, lo, hi, f"depth ({units})", "both"),
               (np.asarray(abs_rel, dtype=np.float64), f"Abs Rel (0–{vmax:g})", ERROR_CMAP, 0.0, vmax,
                "|pred − GT| / GT", "max")]
    fig = _new_figure(len(panels), h / w, extra_height=0.9)
    for k, (data, name, cmap, a, b, label, extend) in enumerate(panels):
        _panel(fig, fig.add_subplot(1, len(panels), k + 1), data, name, cmap, a, b, label, extend)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def disparity_figure(depth: np.ndarray, title: str, units: str, percentile: float = 95.0,
                     cmap: str = DEPTH_CMAP):
    """A predicted depth map without GT: colour bar ``depth (units)`` over the depths of the
    ``100 − percentile`` … ``percentile`` range (near bright with ``magma_r``). Returns the Figure."""
    d = _valid_depth(depth)
    v = d[np.isfinite(d)]
    lo, hi = (float(np.percentile(v, 100 - percentile)), float(np.percentile(v, percentile))) if v.size else (0, 1)
    return depth_figure(d, title, lo, hi if hi > lo else lo + 1e-6, units, cmap)


def decomposition_figure(image: np.ndarray, reflectance: np.ndarray, shading: np.ndarray, title: str = ""):
    """``input | reflectance R | shading S | R·S`` with titles; S (one channel, 0–1) with a colour bar.
    Inputs ``H×W×3`` / ``3×H×W`` in [0, 1] (S ``H×W``, ``1×H×W`` or ``H×W×1``). Returns the Figure."""
    img = to_uint8_image(image)
    refl = to_uint8_image(reflectance).astype(np.float64) / 255.0
    shad = np.asarray(shading.detach().cpu().numpy() if hasattr(shading, "detach") else shading, np.float64)
    shad = np.squeeze(shad)
    if shad.ndim == 3:  # a 3-channel shading: its mean
        shad = shad.mean(axis=0 if shad.shape[0] == 3 else -1)
    if not (img.shape[:2] == refl.shape[:2] == shad.shape):
        raise ValueError(f"decomposition_figure: sizes differ: image {img.shape}, R {refl.shape}, S {shad.shape}")
    fig = _new_figure(4, img.shape[0] / img.shape[1], extra_height=0.9)
    _panel(fig, fig.add_subplot(1, 4, 1), img, "input")
    _panel(fig, fig.add_subplot(1, 4, 2), refl, "reflectance R (RGB, 0–1)")
    _panel(fig, fig.add_subplot(1, 4, 3), shad, "shading S", "gray", 0.0, 1.0, "S (0–1)")
    _panel(fig, fig.add_subplot(1, 4, 4), np.clip(refl * shad[..., None], 0.0, 1.0), "reconstruction R·S")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def save_figure(fig, path: str, dpi: int = 100) -> str:
    """Write a matplotlib Figure as PNG atomically (temporary file, then rename); creates the folder."""
    from .io.atomic import atomic_write

    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    return path


def plot_trajectories(gt_xyz: np.ndarray, pred_xyz: np.ndarray, path: str, title: str = "",
                      units: str = "mm") -> str:
    """Plot the GT and (aligned) predicted camera centres ``N×3``: a 3-D view and the x–z, x–y projections."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    gt_xyz = np.asarray(gt_xyz, dtype=np.float64)
    pred_xyz = np.asarray(pred_xyz, dtype=np.float64)
    fig = Figure(figsize=(15, 5), dpi=100)
    ax3 = fig.add_subplot(1, 3, 1, projection="3d")
    ax3.plot(*gt_xyz.T, color="tab:blue", label="ground truth")
    ax3.plot(*pred_xyz.T, color="tab:orange", label="prediction (aligned)")
    ax3.scatter(*gt_xyz[0], color="black", s=20, label="start")
    ax3.set_xlabel(f"x ({units})")
    ax3.set_ylabel(f"y ({units})")
    ax3.set_zlabel(f"z ({units})")
    ax3.legend(loc="upper left", fontsize=8)
    for k, (a, b) in enumerate([(0, 2), (0, 1)]):
        ax = fig.add_subplot(1, 3, k + 2)
        ax.plot(gt_xyz[:, a], gt_xyz[:, b], color="tab:blue", label="ground truth")
        ax.plot(pred_xyz[:, a], pred_xyz[:, b], color="tab:orange", label="prediction (aligned)")
        ax.scatter(gt_xyz[0, a], gt_xyz[0, b], color="black", s=20)
        ax.set_xlabel(f"{'xyz'[a]} ({units})")
        ax.set_ylabel(f"{'xyz'[b]} ({units})")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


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
    from .io.atomic import atomic_write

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
