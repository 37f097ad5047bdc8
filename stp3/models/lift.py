"""Lift image features to 3D and splat them to the present BEV frame (egocentric aligned accumulation, part 1).

Frustum: one point per (feature pixel, depth bin). Feature pixel (h, w) of stride s covers image pixels
[w s, (w+1) s) x [h s, (h+1) s); its centre is at u = w s + (s-1)/2, v = h s + (s-1)/2 in the intrinsics'
convention (pixel k centred at coordinate k). Depth bin k of ``lift.d_bound`` = [d_min, d_max, step] covers
[d_min + k step, d_min + (k+1) step) of depth along the optical axis (camera z); its point sits at the bin centre,
so a depth d lands in bin floor((d - d_min) / step), the same rule as the pseudo-depth labels.
``lift.frustum=reference`` places them as OpenDriveLab/ST-P3 does (models/stp3.py ``create_frustum``): pixel
columns at linspace(0, W-1, W_e), rows at linspace(0, H-1, H_e), depths at the bin starts d_min + k step.

BEV cells: floor((p - min) / res) per axis; ``lift.cell_index=truncate`` rounds toward zero instead (the
reference's ``.long()``): points up to one cell below a lower bound (x, y or z) then land in cell 0.

Egocentric alignment: every frame's points are carried into the present ego frame (index R-1) by the chained
egomotion before pooling: T_{t -> R-1} = E_{R-2} ... E_{t}, with E_t = future_egomotion[:, t] mapping frame t into
t+1 (docs/design.md). BEV maps are never warped.

BEV pooling (sum over the points of a cell, all heights) is the sparse product
``bev[cell] = sum_p depth_prob[p] * feature[pixel(p)]`` with a (cells x pixels) CSR matrix of depth
probabilities, built by one global sort of the points' cell keys and multiplied in place into the zeroed output
(``addmm_``). It never materialises the C x D outer product (370 MB per sample at the paper's size). The backward
recomputes the keys (nothing of the point count is kept between forward and backward), sorts them per pixel into
the transposed (pixels x cells) CSR (depth bins of one pixel that share a cell merged) and gets the feature
gradient from a sparse product and the probability gradient from a sampled product (``torch.sparse.sampled_addmm``),
16 channels of the upstream gradient at a time. One call covers the whole batch, all frames and cameras: cells are
flattened over (b, t, x, y). :func:`lift_splat` (what the model runs) computes the keys straight from the rays
(:func:`ray_cells`), one coordinate at a time, never the (..., 3) points.

Memory at the paper's size (B=1, R=3, N=6, C=64, D=48, 28x60 features, 200x200 grid; 1.45 M points, 88 % inside):
forward peak = output 31 MB + (pixels, C) features 7.7 MB + CSR (pixel indices + values, int32/float32) 10 MB +
depth softmax 5.8 MB; the backward adds the upstream gradient chunk (7.7 MB), the feature gradient (7.7 MB), the
per-pixel CSR (10 MB) and the probability gradient (5.8 MB), while the 31 MB output is still held by the caller.
"""

from __future__ import annotations

import warnings

import torch

from stp3.config import Config
from stp3.geometry import BEVGrid


def make_frustum(cfg: Config, dtype=torch.float32, device=None) -> torch.Tensor:
    """(H_e, W_e, D, 3) frustum points (u, v, d): pixel coordinates in the network image and depth (m)."""
    He, We = cfg.feature_size
    s = cfg.model.encoder.downsample
    d_min, _, step = cfg.lift.d_bound
    D = cfg.depth_bins
    if cfg.lift.frustum == "reference":
        H, W = cfg.image.final_dim
        u = torch.linspace(0, W - 1, We, dtype=dtype, device=device)
        v = torch.linspace(0, H - 1, He, dtype=dtype, device=device)
        d = d_min + torch.arange(D, dtype=dtype, device=device) * step
    else:
        u = torch.arange(We, dtype=dtype, device=device) * s + (s - 1) / 2
        v = torch.arange(He, dtype=dtype, device=device) * s + (s - 1) / 2
        d = d_min + (torch.arange(D, dtype=dtype, device=device) + 0.5) * step
    vv, uu, dd = torch.meshgrid(v, u, d, indexing="ij")
    return torch.stack([uu, vv, dd], -1)


def frames_to_present(future_egomotion: torch.Tensor, receptive_field: int) -> torch.Tensor:
    """Chained egomotion: (B, S, 4, 4) frame t -> t+1 matrices -> (B, R, 4, 4) maps frame t -> frame R-1."""
    B = future_egomotion.shape[0]
    R = receptive_field
    eye = torch.eye(4, dtype=future_egomotion.dtype, device=future_egomotion.device).expand(B, 4, 4)
    mats = [eye]
    # R is the number of past frames (3): a recursion over a handful of 4x4 matrices, not a hot path
    for t in range(R - 2, -1, -1):
        mats.append(mats[-1] @ future_egomotion[:, t])
    return torch.stack(mats[::-1], 1)


def frustum_to_present_ego(
    frustum: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor, future_egomotion: torch.Tensor
) -> torch.Tensor:
    """Frustum points in the present ego frame.

    frustum (H_e, W_e, D, 3) (u, v, d); intrinsics (B, R, N, 3, 3); extrinsics (B, R, N, 4, 4) camera -> frame-t
    ego; future_egomotion (B, S, 4, 4) with S >= R - 1 -> points (B, R, N, H_e, W_e, D, 3) metres (x, y, z).
    """
    B, R, N = intrinsics.shape[:3]
    to_present = frames_to_present(future_egomotion.to(extrinsics.dtype), R)  # (B, R, 4, 4)
    cam_to_present = to_present[:, :, None] @ extrinsics  # (B, R, N, 4, 4)
    rot = cam_to_present[..., :3, :3] @ torch.linalg.inv(intrinsics)  # pixel*depth -> present ego
    trans = cam_to_present[..., :3, 3]
    # (u d, v d, d): the homogeneous pixel scaled by the depth along the optical axis
    uvd = torch.cat([frustum[..., :2] * frustum[..., 2:], frustum[..., 2:]], -1)  # (H_e, W_e, D, 3)
    pts = torch.einsum("brnij,hwdj->brnhwdi", rot, uvd.to(rot.dtype))
    return pts.add_(trans[:, :, :, None, None, None, :])


def point_cells(points: torch.Tensor, cfg: Config) -> tuple[torch.Tensor, torch.Tensor]:
    """Flattened BEV cell of every point and its validity.

    points (B, R, N, H_e, W_e, D, 3) -> cell (B, R, N, H_e, W_e, D) int32 index into (B, R, X, Y) flattened,
    valid (same shape) bool: inside the x, y and z bounds. Indices are floor((p - min) / res), so a point just
    below a lower bound gets index -1 and falls outside (truncation toward zero, ``lift.cell_index=truncate``,
    puts it in row 0).
    """
    B, R = points.shape[:2]
    X, Y = cfg.bev_size
    grid = BEVGrid.from_config(cfg.bev)
    lo = torch.as_tensor(grid.lower, dtype=points.dtype, device=points.device)
    res = torch.as_tensor(grid.resolution, dtype=points.dtype, device=points.device)
    nz = grid.shape[2]
    # one coordinate at a time, in int32: keeps the temporaries small at the paper's size (1.45 M points)
    rounding = torch.trunc if cfg.lift.cell_index == "truncate" else torch.floor
    ix, iy, iz = (rounding((points[..., a] - lo[a]) / res[a]).to(torch.int32) for a in range(3))
    valid = (ix >= 0) & (ix < X) & (iy >= 0) & (iy < Y) & (iz >= 0) & (iz < nz)
    del iz
    frame = torch.arange(B, device=points.device)[:, None] * R + torch.arange(R, device=points.device)[None]
    cell = ix.add_(frame.view(B, R, 1, 1, 1, 1).to(torch.int32) * X).mul_(Y).add_(iy)
    return cell, valid


def ray_cells(
    frustum: torch.Tensor,
    intrinsics: torch.Tensor,
    extrinsics: torch.Tensor,
    future_egomotion: torch.Tensor,
    cfg: Config,
) -> torch.Tensor:
    """BEV cell key of every frustum point, straight from the rays (never builds the 3-D points).

    frustum (H_e, W_e, D, 3) from :func:`make_frustum`; intrinsics (B, R, N, 3, 3); extrinsics (B, R, N, 4, 4);
    future_egomotion (B, S, 4, 4), S >= R - 1 -> key (B, R, N, D, H_e, W_e) int32 (the layout of the depth
    probabilities): the index into (B, R, X, Y) flattened, or B*R*X*Y for points outside the x, y, z bounds.
    Same cells as ``point_cells(frustum_to_present_ego(...))`` up to rounding at a cell boundary: a point is
    depth * ray + origin, with ray = cam_to_present_rot @ K^-1 @ (u, v, 1) per pixel, so only one (B, R, N, D,
    H_e, W_e) coordinate lives at a time (5.8 MB at the paper's size) instead of the (..., 3) points and their
    einsum temporaries.
    """
    B, R, N = intrinsics.shape[:3]
    He, We, D = frustum.shape[:3]
    X, Y = cfg.bev_size
    n_cells = B * R * X * Y
    to_present = frames_to_present(future_egomotion.to(extrinsics.dtype), R)  # (B, R, 4, 4)
    cam_to_present = to_present[:, :, None] @ extrinsics  # (B, R, N, 4, 4)
    rot = cam_to_present[..., :3, :3] @ torch.linalg.inv(intrinsics)  # pixel (u, v, 1) * depth -> present ego
    origin = cam_to_present[..., :3, 3].reshape(B * R * N, 3, 1)
    uv1 = torch.cat([frustum[:, :, 0, :2], torch.ones_like(frustum[:, :, 0, :1])], -1).to(rot.dtype)
    rays = torch.einsum("brnij,hwj->brnihw", rot, uv1).reshape(B * R * N, 3, He * We)
    depth = frustum[0, 0, :, 2].to(rot.dtype).view(1, D, 1)
    # float keys are exact integers while the grid index fits the mantissa; float64 beyond that
    kdtype = rot.dtype if n_cells < 2 ** (24 if rot.dtype == torch.float32 else 53) else torch.float64
    bounds = (cfg.bev.x_bound, cfg.bev.y_bound, cfg.bev.z_bound)
    sizes = (X, Y, int(round((bounds[2][1] - bounds[2][0]) / bounds[2][2])))
    fkey = coord = None
    valid = None
    truncate = cfg.lift.cell_index == "truncate"
    for a in range(3):  # the three coordinates, one at a time
        coord = torch.addcmul(
            origin[:, a : a + 1], depth, rays[:, a : a + 1], out=coord
        )  # (B R N, D, H_e W_e)
        coord.sub_(bounds[a][0]).div_(bounds[a][2])
        # floor((p - min) / res): -1 just below min; the reference's truncation puts (-1, 0) in cell 0
        coord.trunc_() if truncate else coord.floor_()
        inside = (coord >= 0) & (coord < sizes[a])
        valid = inside if valid is None else valid.logical_and_(inside)
        del inside
        if a == 0:
            fkey = coord.to(kdtype, copy=True)
        elif a == 1:
            fkey.mul_(Y).add_(coord)
    del coord
    frame = torch.arange(B * R, device=fkey.device, dtype=kdtype).repeat_interleave(N).view(B * R * N, 1, 1)
    fkey.add_(frame * (X * Y))
    key = fkey.to(torch.int32 if n_cells < 2**31 - 1 else torch.int64)
    del fkey
    key.masked_fill_(~valid, n_cells)
    return key.view(B, R, N, D, He, We)


# channels per chunk of the backward: the upstream gradient is transposed into (cells, chunk) rows one chunk at a
# time (7.7 MB at the paper's size for 16 channels instead of 31 MB for all 64)
_BACKWARD_CHANNELS = 16


def _csr(crow, col, values, size):
    """Sparse CSR matrix of ``size`` (rows, cols): crow (rows + 1,), col and values (nnz,)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
        return torch.sparse_csr_tensor(crow, col, values, size=size)


class _Splat(torch.autograd.Function):
    """bev (B, R, C, X, Y) from features (B, R, N, C, H_e, W_e), probs (B, R, N, D, H_e, W_e) and
    ``make_keys() -> (B, R, N, D, H_e, W_e)`` int cell keys (n_cells = B*R*X*Y for points outside).

    Forward: one global sort of the keys gives the (cells x pixels) CSR matrix of depth probabilities (rows =
    cells, so it multiplies the (pixels x C) features in place into a zeroed output: ``addmm_``, no temporary of
    the output's size). Backward: the keys are recomputed (cheap) and sorted per pixel into the transposed
    (pixels x cells) CSR (depth bins of one pixel that share a cell merged), which gives the feature gradient
    (sparse product) and the probability gradient (``sampled_addmm``: <grad_bev[cell(p)], feature[pixel(p)]>).
    Nothing of the point count is kept between forward and backward.
    """

    @staticmethod
    def forward(ctx, features, probs, make_keys, bev_shape):
        B, R, N, C, He, We = features.shape
        D = probs.shape[3]
        X, Y = bev_shape
        n_pix, HW, n_cells = B * R * N * He * We, He * We, B * R * X * Y
        dtype = features.dtype if features.dtype in (torch.float32, torch.float64) else torch.float32
        key = make_keys().reshape(-1)  # point q = ((b r n) D + d) HW + hw: the layout of probs
        idx = key.dtype
        sorted_key, order = torch.sort(key)
        del key
        n_valid = int(
            torch.searchsorted(sorted_key, torch.tensor([n_cells], dtype=idx, device=sorted_key.device))
        )
        sorted_key = sorted_key[:n_valid]
        crow = torch.searchsorted(
            sorted_key,
            torch.arange(n_cells + 1, dtype=idx, device=sorted_key.device),
            out_int32=idx == torch.int32,
        )
        del sorted_key
        order = order[:n_valid]
        values = probs.reshape(-1).index_select(0, order).to(dtype)
        order = order.to(idx)
        pix = (
            torch.div(order, D * HW, rounding_mode="floor").mul_(HW).add_(order.remainder_(HW))
        )  # pixel of q
        del order
        feats = features.permute(0, 1, 2, 4, 5, 3).reshape(n_pix, C).to(dtype)  # (pixels, C) rows
        bev = feats.new_zeros(n_cells, C)
        bev.addmm_(_csr(crow, pix, values, (n_cells, n_pix)), feats)
        del feats, crow, pix, values
        ctx.save_for_backward(features, probs)
        ctx.make_keys, ctx.bev_shape = make_keys, bev_shape
        return bev.view(B, R, X, Y, C).permute(0, 1, 4, 2, 3)

    @staticmethod
    def backward(ctx, grad_bev):
        features, probs = ctx.saved_tensors
        need_f, need_p = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        B, R, N, C, He, We = features.shape
        D = probs.shape[3]
        X, Y = ctx.bev_shape
        BRN, HW = B * R * N, He * We
        n_pix, n_cells = BRN * HW, B * R * X * Y
        dtype = features.dtype if features.dtype in (torch.float32, torch.float64) else torch.float32
        with torch.no_grad():
            key = ctx.make_keys().reshape(BRN, D, HW).transpose(1, 2)  # (pixels, D) rows
            skey, perm = torch.sort(key, dim=2)
            del key
            skey = skey.reshape(n_pix, D)
            p_sorted = probs.reshape(BRN, D, HW).transpose(1, 2).gather(2, perm).reshape(n_pix, D).to(dtype)
            perm = perm.to(torch.int16 if D <= 2**15 else torch.int64)  # kept until the end: small
            keep = skey < n_cells
            first = keep.clone()  # first point of each (pixel, cell) entry
            first[:, 1:] &= skey[:, 1:] != skey[:, :-1]
            idx = skey.dtype
            run = torch.cumsum(first.reshape(-1), 0, dtype=idx).sub_(1)  # entry of each point
            n_entries = int(run[-1]) + 1 if run.numel() else 0
            # points outside (sorted after the row's entries) add zero to the entry before them: no masked copies
            values = p_sorted.new_zeros(max(n_entries, 1)).index_add_(
                0, run.clamp_(min=0), p_sorted.masked_fill_(~keep, 0).reshape(-1)
            )[:n_entries]
            del run, p_sorted
            col = skey[first]
            del skey
            crow = torch.zeros(n_pix + 1, dtype=idx, device=features.device)
            torch.cumsum(first.sum(1, dtype=idx), 0, dtype=idx, out=crow[1:])
            m = _csr(crow, col, values, (n_pix, n_cells))
            grad_f = features.new_zeros(features.shape) if need_f else None
            grad_v = values.new_zeros(n_entries) if need_p else None
            for c0 in range(0, C, _BACKWARD_CHANNELS):
                c1 = min(c0 + _BACKWARD_CHANNELS, C)
                g = grad_bev[:, :, c0:c1].permute(0, 1, 3, 4, 2).reshape(n_cells, c1 - c0).to(dtype)
                if need_f:
                    out = g.new_zeros(n_pix, c1 - c0)
                    out.addmm_(m, g)
                    grad_f[:, :, :, c0:c1].copy_(out.view(B, R, N, He, We, c1 - c0).permute(0, 1, 2, 5, 3, 4))
                    del out
                if need_p and n_entries:
                    f = features[:, :, :, c0:c1].permute(0, 1, 2, 4, 5, 3).reshape(n_pix, c1 - c0).to(dtype)
                    grad_v += torch.sparse.sampled_addmm(m, f, g.t(), beta=0.0).values()
                    del f
                del g
            del m, col, values, crow
            grad_p = None
            if need_p:
                grad_p = probs.new_zeros(probs.shape)
                if n_entries:
                    run = torch.cumsum(first.reshape(-1), 0, dtype=idx).sub_(1).clamp_(min=0)
                    g_sorted = grad_v.index_select(0, run).masked_fill_(~keep.reshape(-1), 0).to(probs.dtype)
                    del run, grad_v
                    grad_p.view(BRN, D, HW).transpose(1, 2).scatter_(
                        2, perm.view(BRN, HW, D).long(), g_sorted.view(BRN, HW, D)
                    )
        return grad_f, grad_p, None, None


def _splat(features, depth_prob, make_keys, bev_size):
    """:class:`_Splat` in the features' dtype: features (B, R, N, C, H_e, W_e), depth_prob (B, R, N, D, H_e, W_e),
    make_keys() -> (B, R, N, D, H_e, W_e) cell keys -> bev (B, R, C, X, Y)."""
    out = _Splat.apply(features, depth_prob, make_keys, tuple(bev_size))
    return out.to(features.dtype)


def bev_pool(
    features: torch.Tensor,
    depth_prob: torch.Tensor,
    cell: torch.Tensor,
    valid: torch.Tensor,
    bev_size: tuple[int, int],
) -> torch.Tensor:
    """Sum-pool depth-weighted features into BEV cells, in one sparse product for all samples, frames, cameras.

    features (B, R, N, C, H_e, W_e); depth_prob (B, R, N, D, H_e, W_e) (softmax over D); cell, valid
    (B, R, N, H_e, W_e, D) from :func:`point_cells` -> bev (B, R, C, X, Y) with
    bev[b, t, :, i, j] = sum over valid points p of frame (b, t) in cell (i, j) of depth_prob[p] * features[pixel(p)].
    """
    B, R = features.shape[:2]
    X, Y = bev_size
    n_cells = B * R * X * Y
    idx = torch.int32 if n_cells < 2**31 - 1 and cell.numel() < 2**31 - 1 else torch.int64

    def make_keys():  # (B, R, N, D, H_e, W_e), n_cells outside
        return torch.where(
            valid, cell.to(idx), torch.full((), n_cells, dtype=idx, device=cell.device)
        ).permute(0, 1, 2, 5, 3, 4)

    return _splat(features, depth_prob, make_keys, bev_size)


def lift_splat(
    features: torch.Tensor,
    depth_prob: torch.Tensor,
    frustum: torch.Tensor,
    intrinsics: torch.Tensor,
    extrinsics: torch.Tensor,
    future_egomotion: torch.Tensor,
    cfg: Config,
) -> torch.Tensor:
    """Lift + egocentric alignment + BEV pooling in one call: :func:`bev_pool` with the cells of
    :func:`ray_cells`, which are computed inside (and again in the backward) instead of being kept.

    features (B, R, N, C, H_e, W_e); depth_prob (B, R, N, D, H_e, W_e); frustum (H_e, W_e, D, 3);
    intrinsics (B, R, N, 3, 3); extrinsics (B, R, N, 4, 4); future_egomotion (B, S, 4, 4) -> bev (B, R, C, X, Y).
    """
    geometry = (frustum.detach(), intrinsics.detach(), extrinsics.detach(), future_egomotion.detach())

    def make_keys():  # full precision even under autocast (a half-precision point lands in the wrong cell)
        with torch.no_grad(), torch.autocast(frustum.device.type, enabled=False):
            return ray_cells(*geometry, cfg)

    return _splat(features, depth_prob, make_keys, cfg.bev_size)


def bev_pool_naive(
    features: torch.Tensor,
    depth_prob: torch.Tensor,
    cell: torch.Tensor,
    valid: torch.Tensor,
    bev_size: tuple[int, int],
) -> torch.Tensor:
    """Reference for tests: the same sum as :func:`bev_pool`, adding the points one by one in Python.
    Shapes as :func:`bev_pool`. Only for tiny inputs."""
    B, R, N, C, He, We = features.shape
    X, Y = bev_size
    D = depth_prob.shape[3]
    out = torch.zeros(B * R * X * Y, C, dtype=features.dtype)
    for b in range(B):
        for t in range(R):
            for n in range(N):
                for h in range(He):
                    for w in range(We):
                        for d in range(D):
                            if valid[b, t, n, h, w, d]:
                                c = int(cell[b, t, n, h, w, d])
                                out[c] += depth_prob[b, t, n, d, h, w] * features[b, t, n, :, h, w]
    return out.view(B, R, X, Y, C).permute(0, 1, 4, 2, 3)


def bev_pool_cumsum_baseline(
    features: torch.Tensor,
    depth_prob: torch.Tensor,
    cell: torch.Tensor,
    valid: torch.Tensor,
    bev_size: tuple[int, int],
) -> torch.Tensor:
    """The Lift-Splat baseline for benchmarks: outer product materialised, then per sample and per frame sort the
    points by cell, cumulative sum, keep the last of each run. Shapes as :func:`bev_pool`."""
    B, R, N, C, He, We = features.shape
    X, Y = bev_size
    lifted = depth_prob.unsqueeze(3) * features.unsqueeze(4)  # (B, R, N, C, D, He, We): the outer product
    lifted = lifted.permute(0, 1, 2, 5, 6, 4, 3)  # (B, R, N, He, We, D, C), the points' order
    out = features.new_zeros(B, R, X * Y, C)
    frames = []
    for b in range(B):
        for t in range(R):
            x = lifted[b, t].reshape(-1, C)
            m = valid[b, t].reshape(-1)
            c = cell[b, t].reshape(-1)[m].long() - (b * R + t) * X * Y
            x = x[m]
            order = torch.argsort(c)
            c, x = c[order], x[order]
            x = torch.cumsum(x, 0)
            last = torch.ones_like(c, dtype=torch.bool)
            last[:-1] = c[1:] != c[:-1]
            x, c = x[last], c[last]
            x = torch.cat([x[:1], x[1:] - x[:-1]])
            frames.append(out[b, t].index_copy(0, c, x))
    out = torch.stack(frames).view(B, R, X, Y, C)
    return out.permute(0, 1, 4, 2, 3)
