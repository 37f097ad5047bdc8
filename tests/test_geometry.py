"""Geometry against hand-computed cases (docs/design.md frames)."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from stp3 import geometry as g
from stp3.config import load_config

angles = st.floats(-np.pi + 1e-3, np.pi - 1e-3)
small = st.floats(-1.2, 1.2)  # keeps pitch away from the Euler singularity
coords = st.floats(-100, 100)


def test_yaw_quaternion_rotates_x_to_y():
    R = g.quaternion_to_matrix(g.yaw_quaternion(np.pi / 2))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    assert g.quaternion_yaw(g.yaw_quaternion(0.3)) == pytest.approx(0.3)


def test_pose_matrix_hand_case():
    # ego at (10, 5) heading +90 deg: a point 2 m ahead in ego is at (10, 7) in world
    T = g.pose_matrix(g.yaw_quaternion(np.pi / 2), [10, 5, 0])
    np.testing.assert_allclose(g.transform_points(T, np.array([[2.0, 0, 0]])), [[10, 7, 0]], atol=1e-12)
    Tinv = g.pose_matrix(g.yaw_quaternion(np.pi / 2), [10, 5, 0], inverse=True)
    np.testing.assert_allclose(Tinv @ T, np.eye(4), atol=1e-12)


def test_flat_pose_drops_roll_and_pitch():
    # 10 deg pitch about y then a yaw of 30 deg: flattened keeps the yaw only
    pitch = np.array([np.cos(0.0873), 0, np.sin(0.0873), 0])
    from pyquaternion import Quaternion

    q = (Quaternion(g.yaw_quaternion(np.deg2rad(30))) * Quaternion(pitch)).elements
    F = g.flat_pose_matrix(q, [1, 2, 3])
    np.testing.assert_allclose(F[:3, :3], g.quaternion_to_matrix(g.yaw_quaternion(np.deg2rad(30))), atol=1e-9)
    np.testing.assert_allclose(F[:3, 3], [1, 2, 3])


@settings(max_examples=50, deadline=None)
@given(w=st.floats(-1, 1), x=st.floats(-1, 1), y=st.floats(-1, 1), z=st.floats(-1, 1))
def test_quaternion_matrix_round_trip(w, x, y, z):
    q = np.array([w, x, y, z])
    if np.linalg.norm(q) < 1e-2:
        return
    q = q / np.linalg.norm(q)
    q = q if q[0] >= 0 else -q
    back = g.matrix_to_quaternion(g.quaternion_to_matrix(q))
    if q[0] > 1e-6:  # w = 0 leaves the sign ambiguous
        np.testing.assert_allclose(back, q, atol=1e-6)
    np.testing.assert_allclose(g.quaternion_to_matrix(back), g.quaternion_to_matrix(q), atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(tx=coords, ty=coords, tz=coords, rx=angles, ry=small, rz=angles)
def test_pose_vec_round_trip_numpy_and_torch(tx, ty, tz, rx, ry, rz):
    v = np.array([tx, ty, tz, rx, ry, rz])
    T = g.pose_vec_to_matrix(v)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(g.matrix_to_pose_vec(T), v, atol=1e-7)
    Tt = g.pose_vec_to_matrix(torch.tensor(v)[None])
    np.testing.assert_allclose(Tt[0].numpy(), T, atol=1e-9)
    np.testing.assert_allclose(g.matrix_to_pose_vec(Tt)[0].numpy(), v, atol=1e-7)


def test_pose_vec_hand_case():
    # pure yaw of 90 deg and a translation
    T = g.pose_vec_to_matrix(np.array([1.0, 2.0, 0.0, 0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 0])


def test_egomotion_straight_drive():
    # ego moves 5 m forward along world x: a point 10 m ahead at t is 5 m ahead at t+1
    p0 = g.pose_matrix([1, 0, 0, 0], [100, 0, 0])
    p1 = g.pose_matrix([1, 0, 0, 0], [105, 0, 0])
    E = g.egomotion(p0, p1)
    np.testing.assert_allclose(g.transform_points(E, np.array([[10.0, 0, 0]])), [[5, 0, 0]], atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(coords, coords, angles), min_size=3, max_size=6))
def test_composed_egomotion_equals_pose_difference(poses):
    Ts = [g.pose_matrix(g.yaw_quaternion(yaw), [x, y, 0]) for x, y, yaw in poses]
    composed = np.eye(4)
    for a, b in zip(Ts[:-1], Ts[1:]):
        composed = g.egomotion(a, b) @ composed
    np.testing.assert_allclose(composed, np.linalg.inv(Ts[-1]) @ Ts[0], atol=1e-8)


def test_invert_pose_torch_batch():
    T = g.pose_vec_to_matrix(
        torch.tensor([[1.0, 2, 3, 0.1, 0.2, 0.3], [0, 0, 0, 0, 0, 1.0]], dtype=torch.float64)
    )
    I = g.invert_pose(T) @ T
    np.testing.assert_allclose(I.numpy(), np.broadcast_to(np.eye(4), (2, 4, 4)), atol=1e-12)


def test_sensor_to_world_chain():
    # a camera 1.5 m above the rear axle looking forward (nuScenes camera: z forward, x right, y down)
    R_cam = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)  # columns: camera axes in ego
    S = np.eye(4)
    S[:3, :3] = R_cam
    S[:3, 3] = [1.0, 0, 1.5]
    E = g.pose_matrix(g.yaw_quaternion(np.pi), [50, 20, 0])  # ego heading -x in world
    W = g.sensor_to_world(S, E)
    # 10 m along the optical axis -> 11 m ahead of the rear axle -> world (39, 20, 1.5)
    np.testing.assert_allclose(g.transform_points(W, np.array([[0, 0, 10.0]])), [[39, 20, 1.5]], atol=1e-9)
    same = g.sensor_to_present_ego(S, E, E)
    np.testing.assert_allclose(same, S, atol=1e-12)


def test_point_10m_ahead_3m_left_lands_in_expected_cell():
    grid = g.BEVGrid.from_config(load_config("paper").bev)
    assert grid.size == (200, 200)
    ij = grid.metric_to_cell(np.array([10.0, 3.0]))
    # i = floor((10 + 50) / 0.5) = 120, j = floor((3 + 50) / 0.5) = 106
    assert tuple(ij) == (120, 106)
    np.testing.assert_allclose(grid.cell_to_metric(ij), [10.25, 3.25])
    ij_t = grid.metric_to_cell(torch.tensor([[10.0, 3.0]]))
    assert ij_t.tolist() == [[120, 106]]


def test_floor_not_truncation_below_grid():
    grid = g.BEVGrid.from_config(load_config("paper").bev)
    ij = grid.metric_to_cell(np.array([[-50.2, 0.0], [-49.9, 49.99], [50.0, 0.0]]))
    assert ij[0, 0] == -1  # just below the lower bound: outside, not row 0
    assert tuple(ij[1]) == (0, 199)
    assert ij[2, 0] == 200
    np.testing.assert_array_equal(grid.in_grid(ij), [False, True, False])


def test_cell_centres():
    grid = g.BEVGrid((-2.0, 2.0, 1.0), (-1.0, 1.0, 0.5), (-10.0, 10.0, 20.0))
    c = grid.cell_centers()
    assert c.shape == (4, 4, 2)
    np.testing.assert_allclose(c[0, 0], [-1.5, -0.75])
    np.testing.assert_allclose(c[3, 3], [1.5, 0.75])


def test_paper_resize_crop_and_intrinsics():
    scale, top, left = g.resize_crop_params((900, 1600), (224, 480), 0.3, 46)
    assert (scale, top, left) == (0.3, 46, 0)
    K = np.array([[1266.0, 0, 816.0], [0, 1266.0, 491.0], [0, 0, 1]])
    K2 = g.intrinsics_after_resize_crop(K, scale, top, left)
    np.testing.assert_allclose(K2, [[379.8, 0, 244.8], [0, 379.8, 147.3 - 46], [0, 0, 1]])
    # a world point projects to the same place before and after, up to the transform
    p = np.array([[2.0, -1.0, 20.0]])
    uv, _ = g.project_points(p, K)
    uv2, _ = g.project_points(p, K2)
    np.testing.assert_allclose(uv2, uv * 0.3 - [0, 46], atol=1e-9)


def test_fit_width_resize_crop():
    scale, top, left = g.resize_crop_params((225, 400), (64, 128))
    assert scale == pytest.approx(0.32) and top == 8 and left == 0
    with pytest.raises(ValueError):
        g.resize_crop_params((100, 400), (64, 128))


@pytest.mark.parametrize(
    "y,cmd",
    [(2.0, g.LEFT), (5.0, g.LEFT), (1.99, g.FORWARD), (-1.99, g.FORWARD), (-2.0, g.RIGHT), (-7.0, g.RIGHT)],
)
def test_command_rule(y, cmd):
    assert g.command_from_trajectory(y) == cmd


def test_matrix_yaw_numpy_and_torch():
    T = np.stack([g.pose_matrix(g.yaw_quaternion(y), [1, 2, 0]) for y in (0.0, np.pi / 2, -2.5)])
    np.testing.assert_allclose(g.matrix_yaw(T), [0.0, np.pi / 2, -2.5], atol=1e-12)
    np.testing.assert_allclose(g.matrix_yaw(torch.tensor(T)).numpy(), [0.0, np.pi / 2, -2.5], atol=1e-12)
