"""Lift + BEV pooling: sparse pooling vs a naive per-point loop, floor indexing, known pixel -> known cell, EAA."""

import math

import numpy as np
import pytest
import torch

from stp3.config import load_config
from stp3.geometry import egomotion, invert_pose, pose_matrix, yaw_quaternion
from stp3.models import lift as lift_module
from stp3.models.lift import (
    bev_pool,
    bev_pool_cumsum_baseline,
    bev_pool_naive,
    frustum_to_present_ego,
    make_frustum,
    point_cells,
)

# camera axes (x right, y down, z forward) -> ego axes (x forward, y left, z up), a camera looking along +x
CAM_TO_EGO_ROT = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _random_case(seed=0):
    g = torch.Generator().manual_seed(seed)
    B, R, N, C, He, We, D = 2, 2, 2, 3, 3, 4, 5
    X, Y = 6, 5
    f = torch.randn(B, R, N, C, He, We, dtype=torch.float64, generator=g)
    dp = torch.rand(B, R, N, D, He, We, dtype=torch.float64, generator=g)
    ix = torch.randint(-2, X + 2, (B, R, N, He, We, D), generator=g)  # some outside the grid on every side
    iy = torch.randint(-2, Y + 2, (B, R, N, He, We, D), generator=g)
    ix[..., 1] = ix[..., 0]  # force depth bins of one pixel sharing a cell (merged entries)
    iy[..., 1] = iy[..., 0]
    valid = (ix >= 0) & (ix < X) & (iy >= 0) & (iy < Y)
    frame = (torch.arange(B)[:, None] * R + torch.arange(R)).view(B, R, 1, 1, 1, 1)
    cell = (frame * X + ix) * Y + iy
    return f, dp, cell, valid, (X, Y)


def test_bev_pool_equals_naive_loop_forward_and_backward():
    f, dp, cell, valid, size = _random_case()
    assert (~valid).any() and valid.any()
    f1, dp1 = f.clone().requires_grad_(), dp.clone().requires_grad_()
    f2, dp2 = f.clone().requires_grad_(), dp.clone().requires_grad_()
    out = bev_pool(f1, dp1, cell, valid, size)
    ref = bev_pool_naive(f2, dp2, cell, valid, size)
    assert out.shape == (2, 2, 3, 6, 5)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)
    g = torch.randn_like(ref)
    ga = torch.autograd.grad((out * g).sum(), [f1, dp1])
    gb = torch.autograd.grad((ref * g).sum(), [f2, dp2])
    for a, b in zip(ga, gb):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    # points outside the grid get no gradient
    assert torch.all(ga[1].permute(0, 1, 2, 4, 5, 3)[~valid] == 0)


def test_cumsum_baseline_equals_naive_loop():
    f, dp, cell, valid, size = _random_case(1)
    torch.testing.assert_close(
        bev_pool_cumsum_baseline(f, dp, cell, valid, size),
        bev_pool_naive(f, dp, cell, valid, size),
        rtol=1e-10,
        atol=1e-10,
    )


def test_point_cells_floor_indexing():
    cfg = load_config("tiny")  # x, y in [-32, 32) at 1 m, z in [-10, 10)
    pts = torch.tensor(
        [
            [-32.01, 0.2, 0.0],
            [-31.99, 0.2, 0.0],
            [31.99, -32.0, 0.0],
            [32.0, 0.0, 0.0],
            [0.5, 0.5, 10.5],
            [0.5, -0.5, -9.9],
        ],
        dtype=torch.float64,
    ).view(1, 1, 1, 1, 1, 6, 3)
    cell, valid = point_cells(pts, cfg)
    assert valid.flatten().tolist() == [False, True, True, False, False, True]
    X, Y = cfg.bev_size
    # (0, 32), (63, 0), (32, 31)
    assert cell.flatten()[[1, 2, 5]].tolist() == [0 * Y + 32, 63 * Y + 0, 32 * Y + 31]


def _one_camera_batch(cfg, K, cam_to_ego, n_frames=1, egomotions=None):
    R = n_frames
    intr = torch.as_tensor(K, dtype=torch.float64).expand(1, R, 1, 3, 3)
    ext = torch.as_tensor(np.stack(cam_to_ego), dtype=torch.float64).view(1, R, 1, 4, 4)
    ego = (
        torch.eye(4, dtype=torch.float64).expand(1, R, 4, 4)
        if egomotions is None
        else torch.as_tensor(np.stack(egomotions), dtype=torch.float64)[None]
    )
    return intr, ext, ego


def _splat_one(cfg, intr, ext, ego, h, w, k, fused=False):
    """BEV (R, X, Y) of a unit feature at feature pixel (h, w), all its depth mass in bin k, every frame
    (``fused``: through lift_splat, whose cells come from the rays)."""
    R = intr.shape[1]
    He, We = cfg.feature_size
    D = cfg.depth_bins
    pts = frustum_to_present_ego(make_frustum(cfg, torch.float64), intr, ext, ego)
    cell, valid = point_cells(pts, cfg)
    feat = torch.zeros(1, R, 1, 1, He, We, dtype=torch.float64)
    feat[..., h, w] = 1.0
    prob = torch.zeros(1, R, 1, D, He, We, dtype=torch.float64)
    prob[:, :, :, k] = 1.0
    if fused:
        return lift_module.lift_splat(feat, prob, make_frustum(cfg, torch.float64), intr, ext, ego, cfg)[
            0, :, 0
        ]
    return bev_pool(feat, prob, cell, valid, cfg.bev_size)[0, :, 0]


@pytest.mark.parametrize("fused", [False, True])
def test_feature_at_known_pixel_and_depth_lands_in_expected_cell(fused):
    cfg = load_config("tiny")  # stride 8, depth bins [2, 34, 2], grid [-32, 32, 1]
    # feature pixel (h=4, w=10) is centred on image pixel (u, v) = (10*8 + 3.5, 4*8 + 3.5) = (83.5, 35.5);
    # depth bin 5 is centred on 2 + 5.5 * 2 = 13 m
    K = np.array([[40.0, 0.0, 63.5], [0.0, 40.0, 35.5], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = CAM_TO_EGO_ROT
    T[:3, 3] = [1.5, 0.0, 1.6]
    bev = _splat_one(cfg, *_one_camera_batch(cfg, K, [T]), h=4, w=10, k=5, fused=fused)
    # camera point: z = 13, x = 13 * (83.5 - 63.5) / 40 = 6.5 (right), y = 0 -> ego (1.5 + 13, -6.5, 1.6)
    # cell i = floor(14.5 + 32) = 46, j = floor(-6.5 + 32) = 25
    nz = torch.nonzero(bev[0]).tolist()
    assert nz == [[46, 25]]
    assert bev[0, 46, 25].item() == 1.0


@pytest.mark.parametrize("fused", [False, True])
def test_eaa_static_point_lands_in_same_present_cell_for_every_frame(fused):
    cfg = load_config("tiny")
    R = 3
    # ego poses (ego -> world) while driving forward and turning; the present is frame 2
    poses = [
        pose_matrix(yaw_quaternion(y), [x, yy, 0.0])
        for x, yy, y in [(100.0, 50.0, 0.3), (103.0, 51.2, 0.45), (106.0, 53.0, 0.6)]
    ]
    p_world = np.array([118.3, 58.6, 0.7, 1.0])
    d_k = 2 + 5.5 * 2  # bin 5 centre
    K = np.array([[40.0, 0.0, 83.5], [0.0, 40.0, 35.5], [0.0, 0.0, 1.0]])  # principal point = pixel (4, 10)
    cams = []
    for t in range(R):
        p_ego = (invert_pose(poses[t]) @ p_world)[:3]
        # a camera whose optical axis (yawed by 0.2 rad) passes through the point at exactly d_k metres
        rot = pose_matrix(yaw_quaternion(0.2 * t - 0.1), [0, 0, 0])[:3, :3] @ CAM_TO_EGO_ROT
        T = np.eye(4)
        T[:3, :3] = rot
        T[:3, 3] = p_ego - d_k * rot[:, 2]
        cams.append(T)
    egos = [egomotion(poses[t], poses[t + 1]) for t in range(R - 1)] + [np.eye(4)]
    bev = _splat_one(cfg, *_one_camera_batch(cfg, K, cams, R, egos), h=4, w=10, k=5, fused=fused)
    p_present = (invert_pose(poses[-1]) @ p_world)[:2]
    i, j = math.floor(p_present[0] + 32), math.floor(p_present[1] + 32)
    assert 0 <= i < 64 and 0 <= j < 64
    for t in range(R):
        assert torch.nonzero(bev[t]).tolist() == [[i, j]], f"frame {t}"


def test_bev_pool_backward_channel_chunks_equal_naive_loop():
    # more channels than one backward chunk, not a multiple of it
    g = torch.Generator().manual_seed(3)
    B, R, N, C, He, We, D, X, Y = 1, 2, 1, 37, 2, 3, 4, 4, 3
    f = torch.randn(B, R, N, C, He, We, dtype=torch.float64, generator=g)
    dp = torch.rand(B, R, N, D, He, We, dtype=torch.float64, generator=g)
    ix = torch.randint(-1, X + 1, (B, R, N, He, We, D), generator=g)
    iy = torch.randint(-1, Y + 1, (B, R, N, He, We, D), generator=g)
    valid = (ix >= 0) & (ix < X) & (iy >= 0) & (iy < Y)
    cell = (torch.arange(R).view(1, R, 1, 1, 1, 1) * X + ix) * Y + iy
    f1, dp1 = f.clone().requires_grad_(), dp.clone().requires_grad_()
    f2, dp2 = f.clone().requires_grad_(), dp.clone().requires_grad_()
    out, ref = bev_pool(f1, dp1, cell, valid, (X, Y)), bev_pool_naive(f2, dp2, cell, valid, (X, Y))
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)
    up = torch.randn_like(ref)
    for a, b in zip(
        torch.autograd.grad((out * up).sum(), [f1, dp1]), torch.autograd.grad((ref * up).sum(), [f2, dp2])
    ):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def _surround_rig(cfg, R=2, seed=0):
    """Six yawed cameras at random offsets and heights (no point exactly on a cell boundary, where the two
    geometries may round differently), driving and turning: points fall inside and outside the grid."""
    rng = np.random.default_rng(seed)
    K = torch.tensor([[40.0, 0.0, 63.5], [0.0, 40.0, 35.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    exts = []
    for yaw in [0.0, 60.0, 120.0, 180.0, 240.0, 300.0]:
        T = pose_matrix(
            yaw_quaternion(math.radians(yaw) + rng.normal(0, 0.05)),
            [rng.normal(1, 0.3), rng.normal(0, 0.3), rng.normal(1.6, 0.05)],
        )
        T[:3, :3] = T[:3, :3] @ CAM_TO_EGO_ROT
        exts.append(T)
    ext = torch.tensor(np.stack(exts), dtype=torch.float64).expand(1, R, 6, 4, 4).clone()
    ego = torch.tensor(
        np.stack([pose_matrix(yaw_quaternion(0.05 * (t + 1)), [2.0 + t, 0.3, 0.0]) for t in range(R)]),
        dtype=torch.float64,
    )[None]
    return K.expand(1, R, 6, 3, 3).clone(), ext, ego


def test_ray_cells_match_the_points_cells_inside_and_outside():
    cfg = load_config("tiny")
    intr, ext, ego = _surround_rig(cfg)
    frustum = make_frustum(cfg, torch.float64)
    cell, valid = point_cells(frustum_to_present_ego(frustum, intr, ext, ego), cfg)
    key = lift_module.ray_cells(frustum, intr, ext, ego, cfg)
    n_cells = 2 * cfg.bev_size[0] * cfg.bev_size[1]
    assert key.dtype == torch.int32 and key.shape == (1, 2, 6, cfg.depth_bins, *cfg.feature_size)
    ref = torch.where(valid, cell, n_cells).permute(0, 1, 2, 5, 3, 4)
    assert valid.any() and (~valid).any()
    assert torch.equal(key, ref.to(torch.int32))


def _index_add_reference(f, dp, cell, valid, bev_size):
    """The pooling sum written point by point with one vectorized index_add (autograd-cheap, unlike the loop)."""
    B, R, N, C = f.shape[:4]
    X, Y = bev_size
    lifted = (dp.unsqueeze(3) * f.unsqueeze(4)).permute(0, 1, 2, 5, 6, 4, 3)  # (B, R, N, H_e, W_e, D, C)
    out = f.new_zeros(B * R * X * Y, C).index_add(0, cell[valid].long(), lifted[valid])
    return out.view(B, R, X, Y, C).permute(0, 1, 4, 2, 3)


def test_lift_splat_equals_pointwise_sum_forward_and_backward():
    cfg = load_config("tiny", ["model.encoder.out_channels=5"])
    intr, ext, ego = _surround_rig(cfg, seed=1)
    frustum = make_frustum(cfg, torch.float64)
    g = torch.Generator().manual_seed(0)
    He, We = cfg.feature_size
    f = torch.randn(1, 2, 6, 5, He, We, dtype=torch.float64, generator=g)
    dp = torch.rand(1, 2, 6, cfg.depth_bins, He, We, dtype=torch.float64, generator=g)
    cell, valid = point_cells(frustum_to_present_ego(frustum, intr, ext, ego), cfg)
    assert valid.any() and (~valid).any()
    f1, dp1 = f.clone().requires_grad_(), dp.clone().requires_grad_()
    f2, dp2 = f.clone().requires_grad_(), dp.clone().requires_grad_()
    out = lift_module.lift_splat(f1, dp1, frustum, intr, ext, ego, cfg)
    ref = _index_add_reference(f2, dp2, cell, valid, cfg.bev_size)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)
    up = torch.randn_like(ref)
    for a, b in zip(
        torch.autograd.grad((out * up).sum(), [f1, dp1]), torch.autograd.grad((ref * up).sum(), [f2, dp2])
    ):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_ray_cells_match_the_points_cells_with_truncation():
    cfg = load_config("tiny", ["lift.cell_index=truncate", "lift.frustum=reference"])
    intr, ext, ego = _surround_rig(cfg)
    frustum = make_frustum(cfg, torch.float64)
    cell, valid = point_cells(frustum_to_present_ego(frustum, intr, ext, ego), cfg)
    key = lift_module.ray_cells(frustum, intr, ext, ego, cfg)
    n_cells = 2 * cfg.bev_size[0] * cfg.bev_size[1]
    assert torch.equal(key, torch.where(valid, cell, n_cells).permute(0, 1, 2, 5, 3, 4).to(torch.int32))


@pytest.mark.parametrize("mode", ["floor", "truncate"])
def test_cell_index_just_below_the_bounds(mode):
    # tiny grid: x, y in [-32, 32) at 1 m, z in [-10, 10) (one 20 m cell); X = Y = 64
    cfg = load_config("tiny", [f"lift.cell_index={mode}"])
    pts = torch.tensor(
        [
            [-32.4, 5.2, 0.0],  # 0.4 m below x_min: cell x -0.4 -> floor -1 (out), trunc 0 (in)
            [-33.2, 5.2, 0.0],  # 1.2 m below: out either way
            [3.5, -32.9, 0.0],  # 0.9 m below y_min: like the first
            [3.5, 5.2, -10.5],  # 0.5 m below z_min (1/40 of a z cell)
            [3.5, 5.2, 9.9],  # inside
            [31.99, 31.99, 0.0],
        ],
        dtype=torch.float64,
    ).view(1, 1, 1, 1, 1, 6, 3)
    cell, valid = point_cells(pts, cfg)
    truncate = mode == "truncate"
    assert valid.flatten().tolist() == [truncate, False, truncate, truncate, True, True]
    Y = cfg.bev_size[1]
    expected = [0 * Y + 37, None, 35 * Y + 0, 35 * Y + 37, 35 * Y + 37, 63 * Y + 63]
    for i, e in enumerate(expected):
        if valid.flatten()[i]:
            assert int(cell.flatten()[i]) == e, i


def test_reference_frustum_points():
    # 64 x 128 image, stride 8 -> 8 x 16 features; depths [2, 34, 2] -> 16 bins
    cfg = load_config("tiny", ["lift.frustum=reference"])
    f = make_frustum(cfg, torch.float64)
    assert f.shape == (8, 16, 16, 3)
    torch.testing.assert_close(
        f[0, :, 0, 0], torch.arange(16, dtype=torch.float64) * 127 / 15
    )  # linspace(0, 127, 16)
    torch.testing.assert_close(f[:, 0, 0, 1], torch.arange(8, dtype=torch.float64) * 63 / 7)
    torch.testing.assert_close(f[0, 0, :, 2], 2.0 + 2.0 * torch.arange(16, dtype=torch.float64))  # bin starts
    ours = make_frustum(load_config("tiny"), torch.float64)
    torch.testing.assert_close(
        ours[0, :, 0, 0], torch.arange(16, dtype=torch.float64) * 8 + 3.5
    )  # pixel centres
    torch.testing.assert_close(
        ours[0, 0, :, 2], 3.0 + 2.0 * torch.arange(16, dtype=torch.float64)
    )  # bin centres
