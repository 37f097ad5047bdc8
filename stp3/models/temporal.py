"""Temporal fusion of the aligned BEV features: the EAA accumulation and the 3D-convolution temporal model.

Accumulation (paper eq. 2): x~_1 = b_1, x~_t = b_t + sum_{i=1}^{t-1} alpha^i x~_{t-i}; being linear, it is one
(R x R) lower-triangular mixing matrix applied to the frames.

Temporal model: blocks of causal 3D convolutions over (time, x, y) with temporal kernels 2 and 1 (spatial 3x3),
plus a pyramid pooling branch (average over 2 frames and the whole grid, broadcast back), concatenated and
compressed by a 1x1x1 convolution, with a residual connection. The input carries the 6-DoF egomotion of each
frame as extra constant channels: for frame t the motion from t-1 into t (zeros at t = 0), i.e. only the past:
future_egomotion[:, R-1] is the motion into the *next* frame, which the network must not see.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stp3.config import Config
from stp3.geometry import matrix_to_pose_vec


def accumulation_matrix(R: int, alpha: float, dtype=torch.float32, device=None) -> torch.Tensor:
    """(R, R) lower-triangular W with x~_t = sum_s W[t, s] b_s for the EAA recursion."""
    W = torch.zeros(R, R, dtype=torch.float64)
    for t in range(R):  # R scalars rows: builds the coefficients, not a tensor hot path
        W[t, t] = 1.0
        for i in range(1, t + 1):
            W[t] += alpha ** i * W[t - i]
    return W.to(dtype=dtype, device=device)


def accumulate(bev: torch.Tensor, alpha: float) -> torch.Tensor:
    """EAA accumulation. bev (B, R, C, X, Y) present-frame BEV features b_t -> x~ (B, R, C, X, Y)."""
    W = accumulation_matrix(bev.shape[1], alpha, bev.dtype, bev.device)
    return torch.einsum("ts,bs...->bt...", W, bev)


def past_egomotion_channels(future_egomotion: torch.Tensor, receptive_field: int) -> torch.Tensor:
    """future_egomotion (B, S, 4, 4) -> (B, R, 6) 6-DoF motion from frame t-1 into frame t (zeros for t = 0)."""
    vec = matrix_to_pose_vec(future_egomotion[:, : receptive_field - 1])  # (B, R-1, 6): t -> t+1
    zeros = vec.new_zeros(vec.shape[0], 1, 6)
    return torch.cat([zeros, vec], 1)


class _CausalConv3d(nn.Module):
    """Conv3d over (T, X, Y) padded in time on the past side only, + BN + ReLU. (B, Cin, T, X, Y) -> (B, Cout, T, X, Y)."""

    def __init__(self, cin: int, cout: int, kernel: tuple[int, int, int]):
        super().__init__()
        kt, kx, ky = kernel
        self.pad = (ky // 2, ky // 2, kx // 2, kx // 2, kt - 1, 0)
        self.conv = nn.Conv3d(cin, cout, kernel, bias=False)
        self.bn = nn.BatchNorm3d(cout)

    def forward(self, x):
        return F.relu(self.bn(self.conv(F.pad(x, self.pad, mode="replicate" if self.pad[4] else "constant"))),
                      inplace=True)


class TemporalBlock(nn.Module):
    """Temporal kernels (2,3,3) and (1,3,3) + pyramid pooling (2, X, Y), concatenated, 1x1x1 compression,
    residual. (B, Cin, T, X, Y) -> (B, Cout, T, X, Y)."""

    def __init__(self, cin: int, cout: int, pyramid_pooling: bool = True):
        super().__init__()
        mid = max(cout // 2, 1)
        self.paths = nn.ModuleList([_CausalConv3d(cin, mid, (2, 3, 3)), _CausalConv3d(cin, mid, (1, 3, 3))])
        self.pyramid = pyramid_pooling
        n = 2 * mid
        if pyramid_pooling:
            self.pool_conv = nn.Sequential(nn.Conv3d(cin, mid, 1, bias=False), nn.BatchNorm3d(mid),
                                           nn.ReLU(inplace=True))
            n += mid
        self.compress = nn.Sequential(nn.Conv3d(n, cout, 1, bias=False), nn.BatchNorm3d(cout), nn.ReLU(inplace=True))
        self.project = nn.Conv3d(cin, cout, 1, bias=False) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, Cin, T, X, Y) -> (B, Cout, T, X, Y)."""
        outs = [p(x) for p in self.paths]
        if self.pyramid:
            T = x.shape[2]
            # mean over the whole grid, then over this frame and the previous one (causal, replicate at t = 0)
            g = x.mean(dim=(3, 4), keepdim=True)
            g = F.pad(g, (0, 0, 0, 0, 1, 0), mode="replicate") if T > 1 else g
            g = F.avg_pool3d(g, (min(2, T), 1, 1), stride=1)
            outs.append(self.pool_conv(g).expand(-1, -1, -1, x.shape[3], x.shape[4]))
        return self.compress(torch.cat(outs, 1)) + self.project(x)


class TemporalModel(nn.Module):
    """The temporal fusion network C(x~, m).

    forward(x (B, R, C_in, X, Y), egomotion6 (B, R, 6)) -> (B, R, C_out, X, Y), with C_in = BEV feature channels
    (``model.encoder.out_channels``), C_out = ``model.bev_channels``; the 6 egomotion channels are appended
    inside. Two blocks: C_in + 6 -> ``model.temporal.start_out_channels`` -> C_out.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        tcfg = cfg.model.temporal
        cin = cfg.model.encoder.out_channels + tcfg.extra_in_channels
        self.extra = tcfg.extra_in_channels
        self.blocks = nn.Sequential(TemporalBlock(cin, tcfg.start_out_channels, tcfg.pyramid_pooling),
                                    TemporalBlock(tcfg.start_out_channels, cfg.model.bev_channels,
                                                  tcfg.pyramid_pooling))

    def forward(self, x: torch.Tensor, egomotion6: torch.Tensor) -> torch.Tensor:
        """x (B, R, C_in, X, Y), egomotion6 (B, R, 6) -> (B, R, C_out, X, Y)."""
        B, R, _, X, Y = x.shape
        ego = egomotion6[..., : self.extra, None, None].to(x.dtype).expand(B, R, self.extra, X, Y)
        y = torch.cat([x, ego], 2).transpose(1, 2)  # (B, C, T, X, Y)
        return self.blocks(y).transpose(1, 2).contiguous()
