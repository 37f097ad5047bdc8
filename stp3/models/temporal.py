"""Temporal fusion of the aligned BEV features: the EAA accumulation and the 3D-convolution temporal model.

Accumulation (paper eq. 2): x~_1 = b_1, x~_t = b_t + sum_{i=1}^{t-1} alpha^i x~_{t-i}; being linear, it is one
(R x R) lower-triangular mixing matrix applied to the frames.

Temporal model: blocks of causal 3D convolutions over (time, x, y) with temporal kernels 2 and 1 (spatial 3x3),
plus a pyramid pooling branch (average over 2 frames and the whole grid, broadcast back), concatenated and
compressed by a 1x1x1 convolution, with a residual connection. The input carries the 6-DoF egomotion of each
frame as extra constant channels: for frame t the motion from t-1 into t (zeros at t = 0), i.e. only the past:
future_egomotion[:, R-1] is the motion into the *next* frame, which the network must not see.

Reference-compatible options (OpenDriveLab/ST-P3 ``models/stp3.py``, ``models/temporal_model.py``,
``layers/temporal.py``): ``model.temporal.accumulation=recursive`` (x~_t = b_t + alpha x~_{t-1}),
``model.temporal.egomotion_euler=xyz`` (its Euler convention for the 6 channels), ``model.temporal.block=
reference`` (:class:`ReferenceTemporalBlock`, R-1 of them) and ``model.temporal.final_head`` (a per-frame ASPP
head, hidden 128).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stp3.config import Config
from stp3.geometry import matrix_to_pose_vec
from stp3.models.layers import ASPPHead


def accumulation_matrix(
    R: int, alpha: float, dtype=torch.float32, device=None, mode: str = "paper"
) -> torch.Tensor:
    """(R, R) lower-triangular W with x~_t = sum_s W[t, s] b_s.

    mode "paper": x~_t = b_t + sum_{i=1}^{t} alpha^i x~_{t-i} (eq. 2); "recursive": x~_t = b_t + alpha x~_{t-1}.
    """
    W = torch.zeros(R, R, dtype=torch.float64)
    for t in range(R):  # R scalars rows: builds the coefficients, not a tensor hot path
        W[t, t] = 1.0
        if mode == "recursive":
            if t > 0:
                W[t] += alpha * W[t - 1]
            continue
        for i in range(1, t + 1):
            W[t] += alpha**i * W[t - i]
    return W.to(dtype=dtype, device=device)


def accumulate(bev: torch.Tensor, alpha: float, mode: str = "paper") -> torch.Tensor:
    """EAA accumulation. bev (B, R, C, X, Y) present-frame BEV features b_t -> x~ (B, R, C, X, Y); ``mode`` as
    :func:`accumulation_matrix`."""
    W = accumulation_matrix(bev.shape[1], alpha, bev.dtype, bev.device, mode)
    return torch.einsum("ts,bs...->bt...", W, bev)


def matrix_to_pose_vec_xyz(T: torch.Tensor) -> torch.Tensor:
    """Rigid (..., 4, 4) -> (..., 6) (tx, ty, tz, rx, ry, rz) with R = Rx(rx) Ry(ry) Rz(rz): the reference's
    convention (its utils/geometry.py ``mat2pose_vec``); the same as ours for a pure yaw."""
    R = T[..., :3, :3]
    rx = torch.atan2(-R[..., 1, 2], R[..., 2, 2])
    ry = torch.atan2(R[..., 0, 2], torch.sqrt(R[..., 1, 2] ** 2 + R[..., 2, 2] ** 2))
    rz = torch.atan2(-R[..., 0, 1], R[..., 0, 0])
    return torch.cat([T[..., :3, 3], torch.stack([rx, ry, rz], -1)], -1)


def past_egomotion_channels(
    future_egomotion: torch.Tensor, receptive_field: int, euler: str = "zyx"
) -> torch.Tensor:
    """future_egomotion (B, S, 4, 4) -> (B, R, 6) 6-DoF motion from frame t-1 into frame t (zeros for t = 0);
    ``euler`` "zyx" (R = Rz Ry Rx, ours) or "xyz" (R = Rx Ry Rz, the reference's)."""
    to_vec = matrix_to_pose_vec_xyz if euler == "xyz" else matrix_to_pose_vec
    vec = to_vec(future_egomotion[:, : receptive_field - 1])  # (B, R-1, 6): t -> t+1
    zeros = vec.new_zeros(vec.shape[0], 1, 6)
    return torch.cat([zeros, vec], 1)


class _Conv3d(nn.Conv3d):
    """nn.Conv3d that computes in fp32 under CPU autocast (the parameters and state-dict keys are nn.Conv3d's):
    torch 2.14's oneDNN bf16 backward of 3D convolutions crashes the process (segmentation fault) at the paper's
    200x200 BEV, e.g. a 1x1x1 kernel with 48-64 input channels on (1, 64, 3, 200, 200); 100x100 runs.
    (B, Cin, T, X, Y) -> (B, Cout, T', X', Y')."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
            with torch.autocast("cpu", enabled=False):
                return super().forward(x.float())
        return super().forward(x)


class _CausalConv3d(nn.Module):
    """Conv3d over (T, X, Y) padded in time on the past side only (kt - 1 frames, so frame t sees t and earlier)
    and spatially to the same size, + BN + ReLU. (B, Cin, T, X, Y) -> (B, Cout, T, X, Y).

    ``padding``: "replicate" (ours) repeats the edge values, in time and space, when the kernel spans time (a
    kernel of one frame pads zeros); "zeros" pads zeros everywhere (the reference's)."""

    def __init__(self, cin: int, cout: int, kernel: tuple[int, int, int], padding: str = "replicate"):
        super().__init__()
        if padding not in ("replicate", "zeros"):
            raise ValueError(f"padding must be replicate or zeros, got {padding!r}")
        kt, kx, ky = kernel
        self.pad = (ky // 2, ky // 2, kx // 2, kx // 2, kt - 1, 0)
        self.mode = "replicate" if padding == "replicate" and kt > 1 else "constant"
        self.conv = _Conv3d(cin, cout, kernel, bias=False)
        self.bn = nn.BatchNorm3d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, Cin, T, X, Y) -> (B, Cout, T, X, Y)."""
        return F.relu(self.bn(self.conv(F.pad(x, self.pad, mode=self.mode))), inplace=True)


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
            self.pool_conv = nn.Sequential(
                _Conv3d(cin, mid, 1, bias=False), nn.BatchNorm3d(mid), nn.ReLU(inplace=True)
            )
            n += mid
        self.compress = nn.Sequential(
            _Conv3d(n, cout, 1, bias=False), nn.BatchNorm3d(cout), nn.ReLU(inplace=True)
        )
        self.project = _Conv3d(cin, cout, 1, bias=False) if cin != cout else nn.Identity()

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


def _conv1_bn_relu(cin: int, cout: int) -> nn.Sequential:
    """1x1x1 Conv3d (no bias) + BN + ReLU: (B, cin, T, X, Y) -> (B, cout, T, X, Y)."""
    return nn.Sequential(_Conv3d(cin, cout, 1, bias=False), nn.BatchNorm3d(cout), nn.ReLU(inplace=True))


class ReferenceTemporalBlock(nn.Module):
    """The reference's temporal block (layers/temporal.py ``TemporalBlock``). (B, Cin, T, X, Y) -> (B, Cout, T, X, Y).

    Paths on h = Cin // 2 channels: [1x1x1 -> causal (2,3,3)], [1x1x1 -> causal (1,3,3)], [1x1x1]; with pyramid
    pooling also a Cin // 3 channel branch on the mean over the whole grid and over this and the previous frame
    (the present only at t = 0); concatenated, 1x1x1 conv-BN-ReLU to Cout, plus the input (1x1x1 conv-BN when
    Cin != Cout).
    """

    def __init__(self, cin: int, cout: int, pyramid_pooling: bool = True):
        super().__init__()
        half = cin // 2
        self.paths = nn.ModuleList(
            [
                nn.Sequential(_conv1_bn_relu(cin, half), _CausalConv3d(half, half, (2, 3, 3), "zeros")),
                nn.Sequential(_conv1_bn_relu(cin, half), _CausalConv3d(half, half, (1, 3, 3), "zeros")),
                _conv1_bn_relu(cin, half),
            ]
        )
        n = 3 * half
        self.pool_conv = None
        if pyramid_pooling:
            self.pool_conv = _conv1_bn_relu(cin, cin // 3)
            n += cin // 3
        self.aggregate = _conv1_bn_relu(n, cout)
        self.project = (
            nn.Sequential(_Conv3d(cin, cout, 1, bias=False), nn.BatchNorm3d(cout))
            if cin != cout
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, Cin, T, X, Y) -> (B, Cout, T, X, Y)."""
        outs = [p(x) for p in self.paths]
        if self.pool_conv is not None:
            g = x.mean(dim=(3, 4), keepdim=True)  # (B, Cin, T, 1, 1)
            if x.shape[2] > 1:  # mean of frames t-1 and t; the average ignores the padding at t = 0
                g = torch.cat([g[:, :, :1], 0.5 * (g[:, :, 1:] + g[:, :, :-1])], 2)
            outs.append(self.pool_conv(g).expand(-1, -1, -1, x.shape[3], x.shape[4]))
        return self.project(x) + self.aggregate(torch.cat(outs, 1))


class TemporalModel(nn.Module):
    """The temporal fusion network C(x~, m).

    forward(x (B, R, C_in, X, Y), egomotion6 (B, R, 6)) -> (B, R, C_out, X, Y), with C_in = BEV feature channels
    (``model.encoder.out_channels``), C_out = ``model.bev_channels``; the 6 egomotion channels are appended
    inside. ``model.temporal.block=ours``: two blocks, C_in + 6 -> ``model.temporal.start_out_channels`` ->
    C_out; ``reference``: R-1 blocks, C_in + 6 -> C_out -> ... -> C_out. ``model.temporal.final_head``: then an
    ASPP head (hidden 128) on every frame.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        tcfg = cfg.model.temporal
        cin = cfg.model.encoder.out_channels + tcfg.extra_in_channels
        cout = cfg.model.bev_channels
        self.extra = tcfg.extra_in_channels
        if tcfg.block == "reference":
            n_blocks = cfg.time.receptive_field - 1
            self.blocks = nn.Sequential(
                *[
                    ReferenceTemporalBlock(cin if i == 0 else cout, cout, tcfg.pyramid_pooling)
                    for i in range(n_blocks)
                ]
            )
        else:
            self.blocks = nn.Sequential(
                TemporalBlock(cin, tcfg.start_out_channels, tcfg.pyramid_pooling),
                TemporalBlock(tcfg.start_out_channels, cout, tcfg.pyramid_pooling),
            )
        self.final_head = ASPPHead(cout, cout, 128) if tcfg.final_head else None

    def forward(self, x: torch.Tensor, egomotion6: torch.Tensor) -> torch.Tensor:
        """x (B, R, C_in, X, Y), egomotion6 (B, R, 6) -> (B, R, C_out, X, Y)."""
        B, R, _, X, Y = x.shape
        ego = egomotion6[..., : self.extra, None, None].to(x.dtype).expand(B, R, self.extra, X, Y)
        y = torch.cat([x, ego], 2).transpose(1, 2)  # (B, C, T, X, Y)
        y = self.blocks(y).transpose(1, 2).contiguous()
        if self.final_head is not None:
            y = self.final_head(y.flatten(0, 1)).view(B, R, -1, X, Y)
        return y
