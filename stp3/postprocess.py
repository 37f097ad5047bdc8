"""Instance segmentation from the network's centre / offset / flow heads, temporally consistent ids.

Per frame (FIERY's and ST-P3's post-processing, written for this toolkit's BEV layout, axis -2 = x, -1 = y):

1. centres: cells whose centerness exceeds ``threshold`` (0.1) and equals the max over a ``nms_kernel`` x
   ``nms_kernel`` (3) window (non-maximum suppression by max pooling); at most ``max_instances`` (100), the highest
   scores first;
2. grouping: every foreground cell (vehicle argmax) joins the centre nearest to (cell + predicted offset);
3. ids are renumbered 1..K (0 = background) in the order of their centre's score.

Over time (``make_temporally_consistent``): the ids of frame t are carried to t+1 by moving each instance's cells
by the predicted flow, taking the mean as its expected centre at t+1, and matching those to the mean cell positions
of the instances found at t+1 with the Hungarian algorithm on Euclidean distance (in cells); matches farther than
``matching_threshold`` (3 cells) are rejected, and unmatched instances of t+1 get fresh ids.
"""

from __future__ import annotations

from typing import Dict, List, Optional

import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from stp3.errors import UserError


def find_instance_centers(
    center: torch.Tensor, threshold: float = 0.1, nms_kernel: int = 3, max_instances: int = 100
) -> torch.Tensor:
    """Instance centres of one frame by thresholding + max-pool NMS.

    center: (X, Y) centerness in [0, 1]. Returns (K, 2) int64 cell indices (i along x, j along y), highest score
    first. Plateaus (equal neighbouring maxima) yield one centre per cell of the plateau."""
    if center.dim() != 2:
        raise UserError(f"find_instance_centers: expected (X, Y) centerness, got {tuple(center.shape)}")
    if nms_kernel % 2 != 1:
        raise UserError(f"find_instance_centers: nms_kernel must be odd, got {nms_kernel}")
    c = center.float()
    pooled = F.max_pool2d(c[None, None], kernel_size=nms_kernel, stride=1, padding=nms_kernel // 2)[0, 0]
    keep = (c > threshold) & (c == pooled)
    idx = keep.nonzero()
    if len(idx) > 0:
        order = torch.argsort(c[idx[:, 0], idx[:, 1]], descending=True, stable=True)
        idx = idx[order[:max_instances]]
    return idx.long()


def group_pixels(centers: torch.Tensor, offset: torch.Tensor, foreground: torch.Tensor) -> torch.Tensor:
    """Assign each foreground cell to the centre nearest to (cell + offset).

    centers: (K, 2) cell indices; offset: (2, X, Y) (dx, dy) in cells towards the centre; foreground: (X, Y) bool.
    Returns (X, Y) int64 ids: k + 1 for centre k, 0 for background (and everywhere when K == 0)."""
    X, Y = foreground.shape
    out = torch.zeros((X, Y), dtype=torch.int64, device=foreground.device)
    fg = foreground.bool()
    if len(centers) == 0 or not bool(fg.any()):
        return out
    cells = fg.nonzero().to(offset.dtype)  # (P, 2)
    votes = cells + offset[:, fg].T  # (P, 2) where each cell points to
    dist = torch.cdist(votes.float(), centers.float())  # (P, K)
    out[fg] = dist.argmin(dim=1) + 1
    return out


def unique_ids(ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sorted distinct values of a non-negative int64 tensor and each element's position among them.

    ids: (...) int64 >= 0. Returns (U,) values and (...) int64 inverse, as torch.unique(return_inverse=True), but
    by a bincount lookup table when the largest id is small (torch.unique sorts: much slower on BEV maps)."""
    flat = ids.reshape(-1)
    top = int(flat.max()) if flat.numel() else 0
    if top >= 1 << 16:
        u, inv = torch.unique(flat, return_inverse=True)
        return u, inv.reshape(ids.shape)
    present = torch.bincount(flat, minlength=top + 1) > 0
    u = torch.nonzero(present).reshape(-1)
    lut = torch.zeros(top + 1, dtype=torch.int64, device=ids.device)
    lut[u] = torch.arange(len(u), device=ids.device)
    return u, lut[ids]


def _consecutive(ids: torch.Tensor) -> torch.Tensor:
    """Renumber the nonzero ids of (X, Y) to 1..K keeping their order; 0 stays 0."""
    u, inv = unique_ids(ids)
    return inv + 1 if (len(u) == 0 or int(u[0]) != 0) else inv


def instance_segmentation(
    center: torch.Tensor,
    offset: torch.Tensor,
    foreground: torch.Tensor,
    threshold: float = 0.1,
    nms_kernel: int = 3,
    max_instances: int = 100,
) -> torch.Tensor:
    """Per-frame instance ids (not yet consistent over time).

    center: (B, S, 1, X, Y) centerness; offset: (B, S, 2, X, Y); foreground: (B, S, X, Y) bool.
    Returns (B, S, X, Y) int64, ids 1..K_bs per frame, 0 = background."""
    B, S = foreground.shape[:2]
    if center.shape[:2] != (B, S) or offset.shape[:2] != (B, S):
        raise UserError(
            f"instance_segmentation: center {tuple(center.shape)}, offset {tuple(offset.shape)} and "
            f"foreground {tuple(foreground.shape)} must share (B, S)"
        )
    out = torch.zeros(foreground.shape, dtype=torch.int64, device=foreground.device)
    for b in range(B):  # per frame: K is data-dependent
        for s in range(S):
            cen = find_instance_centers(center[b, s, 0], threshold, nms_kernel, max_instances)
            out[b, s] = _consecutive(group_pixels(cen, offset[b, s], foreground[b, s]))
    return out


def instance_means(ids: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean cell position of each id 1..n of one frame.

    ids: (X, Y) int64. Returns (n, 2) float64 means (NaN for absent ids) and (n,) cell counts."""
    X, Y = ids.shape
    ii, jj = torch.meshgrid(
        torch.arange(X, dtype=torch.float64, device=ids.device),
        torch.arange(Y, dtype=torch.float64, device=ids.device),
        indexing="ij",
    )
    return _weighted_means(ids.reshape(-1), torch.stack([ii.reshape(-1), jj.reshape(-1)], 1), n)


def _weighted_means(flat_ids: torch.Tensor, pos: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    count = torch.bincount(flat_ids, minlength=n + 1)[1 : n + 1].double()
    sums = torch.stack(
        [torch.bincount(flat_ids, weights=pos[:, k], minlength=n + 1)[1 : n + 1] for k in range(2)], 1
    )
    return sums / count[:, None], count


def make_temporally_consistent(
    instance: torch.Tensor, flow: torch.Tensor, matching_threshold: float = 3.0
) -> torch.Tensor:
    """Relabel per-frame ids so that one object keeps one id over the sequence, following the predicted flow.

    instance: (B, S, X, Y) int64 per-frame ids (0 = background); flow: (B, S, 2, X, Y) cells from the centre at t
    to the centre at t+1. Frame 0 keeps its ids. Returns (B, S, X, Y) int64."""
    B, S, X, Y = instance.shape
    if flow.shape != (B, S, 2, X, Y):
        raise UserError(f"make_temporally_consistent: flow shape {tuple(flow.shape)} != {(B, S, 2, X, Y)}")
    out = instance.clone()
    ii, jj = torch.meshgrid(
        torch.arange(X, dtype=torch.float64, device=instance.device),
        torch.arange(Y, dtype=torch.float64, device=instance.device),
        indexing="ij",
    )
    grid = torch.stack([ii, jj], 0)  # (2, X, Y)
    for b in range(B):
        largest = int(out[b, 0].max())
        for t in range(S - 1):
            prev = out[b, t]
            prev_ids = unique_ids(prev)[0]
            prev_ids = prev_ids[prev_ids > 0]
            nxt = instance[b, t + 1]
            n_next = int(nxt.max())
            if n_next == 0:
                continue
            if len(prev_ids) == 0:
                mapping = {k: 0 for k in range(1, n_next + 1)}
            else:
                moved = (grid + flow[b, t].double()).reshape(2, -1).T  # (X*Y, 2) where each cell goes
                # compact ids 1..P for the bincount means
                lut = torch.zeros(int(prev.max()) + 1, dtype=torch.int64, device=prev.device)
                lut[prev_ids] = torch.arange(1, len(prev_ids) + 1, device=prev.device)
                warped, _ = _weighted_means(lut[prev].reshape(-1), moved, len(prev_ids))
                actual, count = instance_means(nxt, n_next)
                valid_next = torch.nonzero(count > 0).reshape(-1)
                d = torch.cdist(warped, actual[valid_next]).cpu().numpy()
                rows, cols = linear_sum_assignment(d)
                mapping = {int(valid_next[c]) + 1: 0 for c in range(len(valid_next))}
                for r, c in zip(rows, cols):
                    if d[r, c] < matching_threshold:
                        mapping[int(valid_next[c]) + 1] = int(prev_ids[r])
            lut_next = torch.zeros(n_next + 1, dtype=torch.int64, device=nxt.device)
            for k in sorted(mapping):
                if mapping[k] == 0:
                    largest += 1
                    mapping[k] = largest
                lut_next[k] = mapping[k]
            out[b, t + 1] = lut_next[nxt]
    return out


def predict_instances(
    outputs: Dict[str, torch.Tensor],
    start: int = 0,
    stop: Optional[int] = None,
    threshold: float = 0.1,
    nms_kernel: int = 3,
    max_instances: int = 100,
    matching_threshold: float = 3.0,
    consistent: bool = True,
) -> torch.Tensor:
    """Temporally consistent vehicle instances of frames start..stop-1 of the model outputs.

    outputs: 'segmentation' (B, S', 2, X, Y) logits, 'instance_center' (B, S', 1, X, Y), 'instance_offset' and
    'instance_flow' (B, S', 2, X, Y). Foreground = vehicle argmax. Linking starts at frame ``start``.
    Returns (B, stop - start, X, Y) int64."""
    sl = slice(start, stop)
    foreground = outputs["segmentation"][:, sl].argmax(dim=2) == 1
    inst = instance_segmentation(
        outputs["instance_center"][:, sl],
        outputs["instance_offset"][:, sl],
        foreground,
        threshold,
        nms_kernel,
        max_instances,
    )
    if not consistent:
        return inst
    flow = outputs.get("instance_flow")
    flow = torch.zeros_like(outputs["instance_offset"]) if flow is None else flow
    return make_temporally_consistent(inst, flow[:, sl], matching_threshold)


def static_instances(present: torch.Tensor, n_frames: int) -> torch.Tensor:
    """The Static baseline: present instances (B, X, Y) copied into ``n_frames`` frames -> (B, n_frames, X, Y)."""
    return present[:, None].expand(-1, n_frames, -1, -1).clone()


__all__: List[str] = [
    "unique_ids",
    "find_instance_centers",
    "group_pixels",
    "instance_segmentation",
    "instance_means",
    "make_temporally_consistent",
    "predict_instances",
    "static_instances",
]
