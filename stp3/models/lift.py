"""Lift image features to 3D and splat them to the present BEV frame (egocentric aligned accumulation, part 1).

Frustum: one point per (feature pixel, depth bin). Feature pixel (h, w) of stride s covers image pixels
[w s, (w+1) s) x [h s, (h+1) s); its centre is at u = w s + (s-1)/2, v = h s + (s-1)/2 in the intrinsics'
convention (pixel k centred at coordinate k). Depth bin k of ``lift.d_bound`` = [d_min, d_max, step] covers
[d_min + k step, d_min + (k+1) step) of depth along the optical axis (camera z); its point sits at the bin centre,
so a depth d lands in bin floor((d - d_min) / step), the same rule as the pseudo-depth labels.

Egocentric alignment: every frame's points are carried into the present ego frame (index R-1) by the chained
egomotion before pooling: T_{t -> R-1} = E_{R-2} ... E_{t}, with E_t = future_egomotion[:, t] mapping frame t into
t+1 (DESIGN.md). BEV maps are never warped.

BEV pooling (sum over the points of a cell, all heights) is the sparse product
``bev[cell] = sum_p depth_prob[p] * feature[pixel(p)]``: a (pixels x cells) CSR matrix holding the depth
probabilities (rows in the natural pixel order; only each pixel's D cells are sorted, and depth bins of one pixel
that share a cell are merged), transposed-times the (pixels x C) features.
This never materialises the C x D outer product (370 MB per sample at the paper's size); its backward is another
sparse product for the features and a sampled dense-dense product (``torch.sparse.sampled_addmm``) for the depth
probabilities. One call covers the whole batch, all frames and cameras: cells are flattened over (b, t, x, y).
"""

from __future__ import annotations

import warnings

import torch

from stp3.config import Config


def make_frustum(cfg: Config, dtype=torch.float32, device=None) -> torch.Tensor:
    """(H_e, W_e, D, 3) frustum points (u, v, d): pixel coordinates in the network image and depth (m)."""
    He, We = cfg.feature_size
    s = cfg.model.encoder.downsample
    d_min, _, step = cfg.lift.d_bound
    D = cfg.depth_bins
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


def frustum_to_present_ego(frustum: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor,
                           future_egomotion: torch.Tensor) -> torch.Tensor:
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
    below a lower bound gets index -1 and falls outside (truncation toward zero would put it in row 0).
    """
    B, R = points.shape[:2]
    X, Y = cfg.bev_size
    lo = torch.tensor([cfg.bev.x_bound[0], cfg.bev.y_bound[0], cfg.bev.z_bound[0]], dtype=points.dtype,
                      device=points.device)
    res = torch.tensor([cfg.bev.x_bound[2], cfg.bev.y_bound[2], cfg.bev.z_bound[2]], dtype=points.dtype,
                       device=points.device)
    nz = int(round((cfg.bev.z_bound[1] - cfg.bev.z_bound[0]) / cfg.bev.z_bound[2]))
    # one coordinate at a time, in int32: keeps the temporaries small at the paper's size (1.45 M points)
    ix, iy, iz = (torch.floor((points[..., a] - lo[a]) / res[a]).to(torch.int32) for a in range(3))
    valid = (ix >= 0) & (ix < X) & (iy >= 0) & (iy < Y) & (iz >= 0) & (iz < nz)
    del iz
    frame = (torch.arange(B, device=points.device)[:, None] * R + torch.arange(R, device=points.device)[None])
    cell = ix.add_(frame.view(B, R, 1, 1, 1, 1).to(torch.int32) * X).mul_(Y).add_(iy)
    return cell, valid


class _SparseSplat(torch.autograd.Function):
    """bev (n_cells, C) = M^T @ features (n_pixels, C); M (n_pixels x n_cells) CSR of depth probabilities
    (crow (n_pixels + 1,), col, values (nnz,)); gradients for features and values."""

    @staticmethod
    def forward(ctx, features, values, crow, col, n_cells):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
            m = torch.sparse_csr_tensor(crow, col, values, size=(features.shape[0], n_cells))
            out = m.t() @ features
        ctx.save_for_backward(features, values, crow, col)
        ctx.n_cells = n_cells
        return out

    @staticmethod
    def backward(ctx, grad_out):
        features, values, crow, col = ctx.saved_tensors
        grad_features = grad_values = None
        grad_out = grad_out.contiguous()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = torch.sparse_csr_tensor(crow, col, values, size=(features.shape[0], ctx.n_cells))
            if ctx.needs_input_grad[0]:
                grad_features = m @ grad_out
            if ctx.needs_input_grad[1]:
                # d out[c] / d value[p] = features[pixel(p)], so grad[p] = <grad_out[cell(p)], features[pixel(p)]>:
                # the product features @ grad_out^T sampled at M's pattern only
                grad_values = torch.sparse.sampled_addmm(m, features, grad_out.t(), beta=0.0).values()
        return grad_features, grad_values, None, None, None


def bev_pool(features: torch.Tensor, depth_prob: torch.Tensor, cell: torch.Tensor, valid: torch.Tensor,
             bev_size: tuple[int, int]) -> torch.Tensor:
    """Sum-pool depth-weighted features into BEV cells, in one sparse product for all samples, frames, cameras.

    features (B, R, N, C, H_e, W_e); depth_prob (B, R, N, D, H_e, W_e) (softmax over D); cell, valid
    (B, R, N, H_e, W_e, D) from :func:`point_cells` -> bev (B, R, C, X, Y) with
    bev[b, t, :, i, j] = sum over valid points p of frame (b, t) in cell (i, j) of depth_prob[p] * features[pixel(p)].
    """
    B, R, N, C, He, We = features.shape
    X, Y = bev_size
    n_pix = B * R * N * He * We
    n_cells = B * R * X * Y
    # sparse kernels: float32 or float64 (half inputs under autocast go through float32)
    dtype = features.dtype if features.dtype in (torch.float32, torch.float64) else torch.float32
    feats = features.permute(0, 1, 2, 4, 5, 3).reshape(n_pix, C).to(dtype)
    probs = depth_prob.permute(0, 1, 2, 4, 5, 3).reshape(n_pix, -1).to(dtype)  # points in (pixel, d) order
    # CSR needs sorted, distinct columns per row: sort each pixel's D cells (a small batched sort, invalid
    # points pushed to the end by a sentinel), then merge the depth bins of one pixel that share a cell
    idx = torch.int32 if n_cells < 2**31 - 1 and n_pix * probs.shape[1] < 2**31 - 1 else torch.int64
    key = torch.where(valid, cell.to(idx), torch.full((), n_cells, dtype=idx, device=cell.device))
    key, perm = torch.sort(key.reshape(n_pix, -1), dim=1)
    probs = probs.gather(1, perm)
    del perm
    keep = key < n_cells
    first = keep.clone()
    first[:, 1:] &= key[:, 1:] != key[:, :-1]
    run = torch.cumsum(first.reshape(-1), 0, dtype=idx) - 1  # index of each point's (pixel, cell) entry
    n_entries = int(run[-1]) + 1 if run.numel() else 0
    keep = keep.reshape(-1)
    values = probs.new_zeros(n_entries).index_add_(0, run[keep], probs.reshape(-1)[keep])
    del run, probs
    col = key[first]
    crow = torch.zeros(n_pix + 1, dtype=idx, device=features.device)
    crow[1:] = torch.cumsum(first.sum(1, dtype=idx), 0, dtype=idx)
    del key, first, keep
    bev = _SparseSplat.apply(feats, values, crow, col, n_cells)  # (B*R*X*Y, C)
    return bev.view(B, R, X, Y, C).permute(0, 1, 4, 2, 3).to(features.dtype)


def bev_pool_naive(features: torch.Tensor, depth_prob: torch.Tensor, cell: torch.Tensor, valid: torch.Tensor,
                   bev_size: tuple[int, int]) -> torch.Tensor:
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


def bev_pool_cumsum_baseline(features: torch.Tensor, depth_prob: torch.Tensor, cell: torch.Tensor,
                             valid: torch.Tensor, bev_size: tuple[int, int]) -> torch.Tensor:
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
