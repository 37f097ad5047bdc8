"""Label targets, vectorized: box rasterization on the BEV grid, the visibility filter, FIERY's centerness /
offset / flow, and depth-bin targets from sparse LiDAR points.

All BEV arrays are (..., X, Y) on a :class:`stp3.geometry.BEVGrid`; "cells" means grid index units
(axis -2 = x, axis -1 = y), as in DESIGN.md.
"""

from __future__ import annotations

import numpy as np

from stp3.geometry import BEVGrid


def box_corners_2d(center: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Footprint corners of boxes.

    center: (M, 2+) metres, size: (M, 2+) = (width, length, ...) nuScenes order, yaw: (M,) rad.
    Returns (M, 4, 2) corners (front-left, rear-left, rear-right, front-right) in metres.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = size[:, 1] / 2, size[:, 0] / 2
    local = np.stack([np.stack([hl, hw], -1), np.stack([-hl, hw], -1),
                      np.stack([-hl, -hw], -1), np.stack([hl, -hw], -1)], 1)  # (M, 4, 2)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (M, 2, 2)
    return np.einsum("mij,mkj->mki", rot, local) + center[:, None, :2]


def rasterize_boxes(grid: BEVGrid, center: np.ndarray, size: np.ndarray, yaw: np.ndarray,
                    values: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Paint boxes on the grid: a cell takes a box's value when the cell's centre lies inside the box's
    footprint (closed rectangle). Later boxes overwrite earlier ones.

    center: (M, 2+) metres, size: (M, 2+) (width, length), yaw: (M,), values: (M,) ints.
    out: optional (X, Y) array painted in place. Returns (X, Y) int64 (or out's dtype).
    """
    X, Y = grid.size
    if out is None:
        out = np.zeros((X, Y), dtype=np.int64)
    M = len(center)
    if M == 0:
        return out
    res = grid.resolution[:2]
    lo = grid.lower[:2]
    # candidate cells: the axis-aligned square around each centre that holds the whole footprint
    half_diag = 0.5 * np.hypot(size[:, 0], size[:, 1])
    r = int(np.ceil(half_diag.max() / res.min())) + 1
    ci = np.floor((center[:, :2] - lo) / res).astype(np.int64)  # (M, 2)
    off = np.arange(-r, r + 1)
    ii = ci[:, 0, None, None] + off[None, :, None]  # (M, K, 1)
    jj = ci[:, 1, None, None] + off[None, None, :]  # (M, 1, K)
    ii, jj = np.broadcast_arrays(ii, jj)  # (M, K, K)
    px = lo[0] + (ii + 0.5) * res[0] - center[:, 0, None, None]
    py = lo[1] + (jj + 0.5) * res[1] - center[:, 1, None, None]
    c, s = np.cos(yaw)[:, None, None], np.sin(yaw)[:, None, None]
    lx = c * px + s * py  # cell centre in the box frame
    ly = -s * px + c * py
    eps = 1e-9  # closed rectangle, robust to rounding of cell centres lying exactly on an edge
    inside = (np.abs(lx) <= size[:, 1, None, None] / 2 + eps) & (np.abs(ly) <= size[:, 0, None, None] / 2 + eps)
    inside &= (ii >= 0) & (ii < X) & (jj >= 0) & (jj < Y)
    m = np.nonzero(inside)
    # numpy fancy assignment writes in order, so later boxes win where they overlap
    out[ii[m], jj[m]] = np.asarray(values)[m[0]]
    return out


def visibility_keep(visibility: np.ndarray, frame: np.ndarray, instance: np.ndarray, receptive_field: int,
                    min_visibility: int = 2) -> np.ndarray:
    """FIERY / ST-P3's visibility filter over one window, vectorized.

    In past and present frames (t < R) a box is kept when its instance had visibility >= ``min_visibility``
    at this frame or an earlier one of the window; in future frames (t >= R) only instances kept in some past
    or present frame are kept (whatever their visibility then).

    visibility, frame, instance: (M,) ints (window frame index t in [0, S)). Returns (M,) bool.
    """
    M = len(visibility)
    if M == 0:
        return np.zeros(0, dtype=bool)
    uid, inv = np.unique(instance, return_inverse=True)
    S = int(frame.max()) + 1
    seen = np.zeros((len(uid), max(S, receptive_field)), dtype=bool)
    ok = (visibility >= min_visibility) & (frame < receptive_field)
    seen[inv[ok], frame[ok]] = True
    seen = np.logical_or.accumulate(seen, axis=1)
    seen[:, receptive_field:] = seen[:, receptive_field - 1:receptive_field]  # frozen after the present
    return seen[inv, frame]


def instance_centers(instance: np.ndarray, n_ids: int) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (in cells) of each instance's cells.

    instance: (X, Y) ints in [0, n_ids], 0 = background. Returns centers (n_ids + 1, 2) float64 (row 0 unused)
    and present (n_ids + 1,) bool.
    """
    X, Y = instance.shape
    flat = instance.ravel()
    ii, jj = np.divmod(np.arange(flat.size), Y)
    cnt = np.bincount(flat, minlength=n_ids + 1).astype(np.float64)
    sx = np.bincount(flat, weights=ii, minlength=n_ids + 1)
    sy = np.bincount(flat, weights=jj, minlength=n_ids + 1)
    present = cnt > 0
    present[0] = False
    with np.errstate(invalid="ignore", divide="ignore"):
        centers = np.stack([sx / cnt, sy / cnt], -1)
    centers[~present] = np.nan
    return centers, present


def instance_targets(instance: np.ndarray, sigma: float, ignore_index: float) -> dict[str, np.ndarray]:
    """FIERY's instance targets for a window whose frames share one ego frame.

    - centerness: max over instances of exp(-||p - c||^2 / sigma^2) (c = centroid of the instance's cells),
      evaluated within 4 sigma of each centre (beyond, exp(-16) < 1e-6 is stored as 0);
    - offset: c - p (cells) on the instance's cells, ``ignore_index`` elsewhere;
    - flow: c_{t+1} - c_t (cells) on the instance's cells at t when the instance also exists at t+1,
      ``ignore_index`` elsewhere and on the last frame.

    instance: (S, X, Y) ints, 0 = background, ids consistent across frames.
    Returns centerness (S, 1, X, Y), offset (S, 2, X, Y), flow (S, 2, X, Y), all float32.
    """
    S, X, Y = instance.shape
    n_ids = int(instance.max()) if instance.size else 0
    centers = np.full((S, n_ids + 1, 2), np.nan)
    present = np.zeros((S, n_ids + 1), dtype=bool)
    for t in range(S):  # S frames (<= ~10), everything inside is vectorized
        centers[t], present[t] = instance_centers(instance[t], n_ids)

    ii = np.arange(X, dtype=np.float64)[:, None]
    jj = np.arange(Y, dtype=np.float64)[None, :]
    offset = np.full((S, 2, X, Y), ignore_index, dtype=np.float32)
    flow = np.full((S, 2, X, Y), ignore_index, dtype=np.float32)
    centerness = np.zeros((S, 1, X, Y), dtype=np.float32)
    r = int(np.ceil(4 * sigma))
    d = np.arange(-r, r + 1)
    for t in range(S):
        inst = instance[t]
        fg = inst > 0
        c = centers[t][inst]  # (X, Y, 2); NaN on background, masked below
        offset[t, 0][fg] = (c[..., 0] - ii)[fg]
        offset[t, 1][fg] = (c[..., 1] - jj)[fg]
        if t + 1 < S:
            both = present[t] & present[t + 1]
            motion = centers[t + 1] - centers[t]  # (n_ids + 1, 2)
            has = fg & both[inst]
            flow[t, 0][has] = motion[inst[has], 0]
            flow[t, 1][has] = motion[inst[has], 1]
        ids = np.nonzero(present[t])[0]
        if len(ids):
            cc = centers[t][ids]  # (K, 2)
            base = np.round(cc).astype(np.int64)
            pi = base[:, 0, None, None] + d[None, :, None]  # (K, 2r+1, 1)
            pj = base[:, 1, None, None] + d[None, None, :]
            pi, pj = np.broadcast_arrays(pi, pj)
            g = np.exp(-((pi - cc[:, 0, None, None]) ** 2 + (pj - cc[:, 1, None, None]) ** 2) / sigma ** 2)
            ok = (pi >= 0) & (pi < X) & (pj >= 0) & (pj < Y)
            np.maximum.at(centerness[t, 0], (pi[ok], pj[ok]), g[ok].astype(np.float32))
    return {"centerness": centerness, "offset": offset, "flow": flow}


def depth_bin_targets(uvd: list[np.ndarray], scale: np.ndarray, crop: np.ndarray, final_hw: tuple[int, int],
                      feature_hw: tuple[int, int], d_bound, ignore_index: int) -> np.ndarray:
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
