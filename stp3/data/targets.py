"""Label targets, vectorized: box rasterization on the BEV grid, the visibility filter, FIERY's centerness /
offset / flow, and depth-bin targets from sparse LiDAR points.

All BEV arrays are (..., X, Y) on a :class:`stp3.geometry.BEVGrid`; "cells" means grid index units
(axis -2 = x, axis -1 = y), as in docs/design.md.
"""

from __future__ import annotations

import cv2
import numpy as np

from stp3.geometry import BEVGrid


def box_corners_2d(center: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Footprint corners of boxes.

    center: (M, 2+) metres, size: (M, 2+) = (width, length, ...) nuScenes order, yaw: (M,) rad.
    Returns (M, 4, 2) corners (front-left, rear-left, rear-right, front-right) in metres.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = size[:, 1] / 2, size[:, 0] / 2
    local = np.stack(
        [np.stack([hl, hw], -1), np.stack([-hl, hw], -1), np.stack([-hl, -hw], -1), np.stack([hl, -hw], -1)],
        1,
    )  # (M, 4, 2)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (M, 2, 2)
    return np.einsum("mij,mkj->mki", rot, local) + center[:, None, :2]


def _rasterize_reference(
    grid: BEVGrid,
    center: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
    values: np.ndarray,
    out: np.ndarray,
    frame: np.ndarray,
) -> np.ndarray:
    """ST-P3's box rasterization (``NuscenesData._get_poly_region_in_image`` + ``cv2.fillPoly``): the corners are
    rounded to the nearest grid point, point i standing for x_min + i res (so cell i "samples" x_min + i res, half
    a cell before its centre), and the integer quadrilateral is filled by OpenCV, which also sets the cells its
    edges pass through. Shapes as :func:`rasterize_boxes`; out (S, X, Y) painted in place."""
    res = grid.resolution[:2]
    start = grid.lower[:2] + res / 2  # the reference's bev_start_position; same arithmetic, same rounding
    corners = box_corners_2d(center, size, yaw)  # (M, 4, 2) metres
    pts = np.round((corners - start + res / 2) / res).astype(np.int32)[
        ..., ::-1
    ]  # (M, 4, 2) as (col j, row i)
    pts = np.ascontiguousarray(pts)
    planes = out.astype(np.int32)  # OpenCV paints 32-bit integer images; copied back below
    for m in range(
        len(center)
    ):  # one polygon call per box: OpenCV's fill rule is the point of this convention
        cv2.fillPoly(planes[frame[m]], [pts[m]], int(values[m]))
    out[...] = planes
    return out


def rasterize_boxes(
    grid: BEVGrid,
    center: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
    values: np.ndarray,
    out: np.ndarray | None = None,
    frame: np.ndarray | None = None,
    convention: str = "centre",
) -> np.ndarray:
    """Paint boxes on the grid. Later boxes overwrite earlier ones (of the same frame).

    convention (``data.label_convention``): "centre": a cell takes a box's value when the cell's centre lies inside
    the box's footprint (closed rectangle); "reference": ST-P3's rasterization (:func:`_rasterize_reference`).
    center: (M, 2+) metres, size: (M, 2+) (width, length), yaw: (M,), values: (M,) ints.
    frame: optional (M,) ints, the index t of the raster ``out[t]`` each box is painted on (all frames at once).
    out: optional (X, Y) array, or (S, X, Y) with ``frame``, painted in place.
    Returns (X, Y) int64 (or out, whatever its dtype).
    """
    X, Y = grid.size
    if out is None:
        out = np.zeros(
            (X, Y) if frame is None else (int(np.max(frame, initial=-1)) + 1, X, Y), dtype=np.int64
        )
    M = len(center)
    if M == 0:
        return out
    frame = np.zeros(M, np.int64) if frame is None else np.asarray(frame, np.int64)
    if convention == "reference":
        _rasterize_reference(grid, center, size, yaw, values, out if out.ndim == 3 else out[None], frame)
        return out
    if convention != "centre":
        raise ValueError(f"unknown label convention '{convention}' (centre or reference)")
    res = grid.resolution[:2]
    lo = grid.lower[:2]
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = size[:, 1] / 2, size[:, 0] / 2
    # candidate cells: each box's own axis-aligned bounding rectangle (in cells, with a margin of one cell);
    # boxes go in buckets of similar window size so that a bus does not make every car's window large
    ext = np.stack([np.abs(c) * hl + np.abs(s) * hw, np.abs(s) * hl + np.abs(c) * hw], -1)  # (M, 2) metres
    first = np.floor((center[:, :2] - ext - lo) / res - 0.5).astype(np.int64) - 1  # (M, 2)
    span = np.ceil(2 * ext / res).astype(np.int64) + 3  # (M, 2) cells
    bucket = np.ceil(np.log2(np.maximum(span.max(1), 4))).astype(np.int64)
    cells, box_idx = [], []
    for k in np.unique(bucket):  # a handful of window sizes, each fully vectorized
        m = np.nonzero(bucket == k)[0]
        off = np.arange(int(span[m].max()))
        ii = first[m, 0, None, None] + off[None, :, None]  # (m, K, 1)
        jj = first[m, 1, None, None] + off[None, None, :]  # (m, 1, K)
        ii, jj = np.broadcast_arrays(ii, jj)  # (m, K, K)
        px = lo[0] + (ii + 0.5) * res[0] - center[m, 0, None, None]
        py = lo[1] + (jj + 0.5) * res[1] - center[m, 1, None, None]
        cm, sm = c[m, None, None], s[m, None, None]
        lx = cm * px + sm * py  # cell centre in the box frame
        ly = -sm * px + cm * py
        eps = 1e-9  # closed rectangle, robust to rounding of cell centres lying exactly on an edge
        inside = (np.abs(lx) <= hl[m, None, None] + eps) & (np.abs(ly) <= hw[m, None, None] + eps)
        inside &= (ii >= 0) & (ii < X) & (jj >= 0) & (jj < Y)
        q = np.nonzero(inside)
        cells.append(np.stack([frame[m][q[0]], ii[q], jj[q]]))
        box_idx.append(m[q[0]])
    box_idx = np.concatenate(box_idx)
    # box order restored (stable), and numpy fancy assignment writes in order: later boxes win where they overlap
    order = np.argsort(box_idx, kind="stable")
    t, i, j = np.concatenate(cells, 1)[:, order]
    out[(i, j) if out.ndim == 2 else (t, i, j)] = np.asarray(values)[box_idx[order]]
    return out


def visibility_keep(
    visibility: np.ndarray,
    frame: np.ndarray,
    instance: np.ndarray,
    receptive_field: int,
    min_visibility: int = 2,
) -> np.ndarray:
    """FIERY / ST-P3's visibility filter over one window, vectorized.

    In past and present frames (t < R) a box is kept when its own visibility is >= ``min_visibility`` (a level-1
    box is dropped in that frame even when its instance was visible earlier in the window); in future frames
    (t >= R) a box is kept when its instance was kept in some past or present frame, whatever its visibility then.
    This is the reference's rule: ST-P3 ``NuscenesData.get_birds_eye_view_label`` skips visibility 1 outside the
    prediction frames and, in them, every instance not yet in ``instance_map`` (FIERY ``data.py`` likewise).

    visibility, frame, instance: (M,) ints (window frame index t in [0, S)). Returns (M,) bool.
    """
    M = len(visibility)
    if M == 0:
        return np.zeros(0, dtype=bool)
    past = frame < receptive_field
    keep = past & (visibility >= min_visibility)
    seen = np.unique(instance[keep])  # instances kept in some past / present frame
    return keep | (~past & np.isin(instance, seen))


def _foreground(instance: np.ndarray):
    """instance (S, X, Y) -> (t, i, j, id) of its foreground cells, each (P,) int64, in raster order."""
    S, X, Y = instance.shape
    fg = np.flatnonzero(instance)
    t, rem = np.divmod(fg, X * Y)
    ii, jj = np.divmod(rem, Y)
    return t, ii, jj, instance.reshape(-1)[fg].astype(np.int64)


def _centroids(t, ii, jj, ids, S: int, n_ids: int) -> tuple[np.ndarray, np.ndarray]:
    """Foreground cells (P,) -> centers (S, n_ids + 1, 2) float64 (NaN where absent), present (S, n_ids + 1)."""
    key = t * (n_ids + 1) + ids
    n = S * (n_ids + 1)
    # bincount adds each instance's cells in raster order (deterministic sums)
    cnt = np.bincount(key, minlength=n).astype(np.float64)
    sx = np.bincount(key, weights=ii, minlength=n)
    sy = np.bincount(key, weights=jj, minlength=n)
    present = (cnt > 0).reshape(S, n_ids + 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        centers = np.stack([sx / cnt, sy / cnt], -1).reshape(S, n_ids + 1, 2)
    centers[~present] = np.nan
    return centers, present


def instance_centers(instance: np.ndarray, n_ids: int) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (in cells) of each instance's cells, per frame.

    instance: (X, Y) or (S, X, Y) ints in [0, n_ids], 0 = background. Returns centers (..., n_ids + 1, 2) float64
    (row 0 and absent ids NaN) and present (..., n_ids + 1) bool, with the leading S axis when given.
    """
    single = instance.ndim == 2
    inst = instance[None] if single else instance
    centers, present = _centroids(*_foreground(inst), inst.shape[0], n_ids)
    return (centers[0], present[0]) if single else (centers, present)


def instance_targets(instance: np.ndarray, sigma: float, ignore_index: float) -> dict[str, np.ndarray]:
    """FIERY's instance targets for a window whose frames share one ego frame.

    - centerness: max over instances of exp(-||p - c||^2 / sigma^2) (c = centroid of the instance's cells),
      evaluated on the (2r+1)^2 cells around round(c), r = ceil(4 sigma) (beyond, exp(-16) < 1e-6 is stored as 0);
    - offset: c - p (cells) on the instance's cells, ``ignore_index`` elsewhere;
    - flow: c_{t+1} - c_t (cells) on the instance's cells at t when the instance also exists at t+1,
      ``ignore_index`` elsewhere and on the last frame.

    Vectorized over all frames: the work is proportional to the foreground cells and the Gaussian windows,
    not to the grid. instance: (S, X, Y) ints, 0 = background, ids consistent across frames.
    Returns centerness (S, 1, X, Y), offset (S, 2, X, Y), flow (S, 2, X, Y), all float32.
    """
    S, X, Y = instance.shape
    n_ids = int(instance.max()) if instance.size else 0
    t, ii, jj, ids = _foreground(instance)  # (P,) each
    centers, present = _centroids(t, ii, jj, ids, S, n_ids)  # (S, n_ids + 1, 2), (S, n_ids + 1)
    offset = np.full((S, 2, X, Y), ignore_index, dtype=np.float32)
    flow = np.full((S, 2, X, Y), ignore_index, dtype=np.float32)
    centerness = np.zeros((S, 1, X, Y), dtype=np.float32)

    c = centers[t, ids]  # (P, 2)
    plane = X * Y
    base = t * (2 * plane) + ii * Y + jj  # flat index of channel 0 of (S, 2, X, Y) at each foreground cell
    off_flat = offset.reshape(-1)
    off_flat[base] = c[:, 0] - ii
    off_flat[base + plane] = c[:, 1] - jj
    # flow where the instance exists at t and t + 1
    both = np.zeros_like(present)
    both[:-1] = present[:-1] & present[1:]
    motion = np.zeros_like(centers)
    motion[:-1] = centers[1:] - centers[:-1]
    has = both[t, ids]
    mv = motion[t[has], ids[has]]  # (P', 2)
    flow_flat = flow.reshape(-1)
    flow_flat[base[has]] = mv[:, 0]
    flow_flat[base[has] + plane] = mv[:, 1]

    tk, kk = np.nonzero(present)  # every (frame, instance) with cells
    if len(tk):
        r = int(np.ceil(4 * sigma))
        d = np.arange(-r, r + 1)
        cc = centers[tk, kk]  # (K, 2)
        base = np.round(cc).astype(np.int64)
        pi = base[:, 0, None, None] + d[None, :, None]  # (K, 2r+1, 1)
        pj = base[:, 1, None, None] + d[None, None, :]
        pi, pj = np.broadcast_arrays(pi, pj)
        g = np.exp(-((pi - cc[:, 0, None, None]) ** 2 + (pj - cc[:, 1, None, None]) ** 2) / sigma**2)
        ok = (pi >= 0) & (pi < X) & (pj >= 0) & (pj < Y)
        tt = np.broadcast_to(tk[:, None, None], pi.shape)
        np.maximum.at(centerness.reshape(-1), (tt[ok] * X + pi[ok]) * Y + pj[ok], g[ok].astype(np.float32))
    return {"centerness": centerness, "offset": offset, "flow": flow}


def depth_bin_targets(
    uvd: list[np.ndarray],
    scale: np.ndarray,
    crop: np.ndarray,
    final_hw: tuple[int, int],
    feature_hw: tuple[int, int],
    d_bound,
    ignore_index: int,
) -> np.ndarray:
    """Depth-bin targets at the encoder feature resolution from sparse LiDAR points.

    uvd: list of C arrays (P_c, 3): (u, v) original pixel coordinates, d metres (camera z).
    scale: (C,) resize factor per image, crop: (C, 2) (crop_top, crop_left) pixels after resizing.
    Each feature cell takes the bin of the NEAREST point falling in it: floor((d - d_min) / step), valid in
    [0, D); cells without a point, or whose nearest point is outside [d_min, d_max), get ``ignore_index``.
    Returns (C, H_e, W_e) int64.
    """
    C = len(uvd)
    He, We = feature_hw
    h, w = final_hw
    lo, hi, step = d_bound
    D = int(round((hi - lo) / step))
    best = np.full(C * He * We, np.inf)
    if C:
        counts = np.array([len(p) for p in uvd])
        pts = np.concatenate(uvd, 0) if counts.sum() else np.zeros((0, 3), np.float32)
        cam = np.repeat(np.arange(C), counts)
        u = pts[:, 0] * scale[cam] - crop[cam, 1]
        v = pts[:, 1] * scale[cam] - crop[cam, 0]
        ok = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (pts[:, 2] > 0)
        cu = np.floor(u[ok] * We / w).astype(np.int64)
        cv = np.floor(v[ok] * He / h).astype(np.int64)
        np.minimum.at(best, (cam[ok] * He + cv) * We + cu, pts[ok, 2].astype(np.float64))
    idx = np.floor((best - lo) / step)
    good = np.isfinite(best) & (idx >= 0) & (idx < D)
    out = np.full(best.shape, ignore_index, dtype=np.int64)
    out[good] = idx[good].astype(np.int64)
    return out.reshape(C, He, We)
