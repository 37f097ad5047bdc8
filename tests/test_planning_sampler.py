"""Trajectory sampler: command groups, frame, kinematics against closed forms, reproducibility."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from stp3.config import load_config
from stp3.geometry import FORWARD, LEFT, RIGHT, command_from_trajectory
from stp3.models.planning import sample_trajectories


@pytest.fixture(scope="module")
def cfg():
    return load_config("tiny")


def _sample(cfg, v, k=0.0):
    return sample_trajectories(torch.tensor([float(v)]), torch.tensor([float(k)]), cfg)


@pytest.mark.parametrize("v", [0.0, 0.5, 3.0, 8.0, 15.0, 25.0])
@pytest.mark.parametrize("k", [-0.2, 0.0, 0.1])
def test_groups_follow_the_command_rule_and_are_full(cfg, v, k):
    traj, valid = _sample(cfg, v, k)
    n = cfg.planning.n_samples // 3
    assert traj.shape == (1, 3, n, cfg.planning.horizon, 3)
    assert valid.all(), "with the default limits every group has real members at any speed"
    final_y = traj[0, :, :, -1, 1].numpy()
    for group in (LEFT, FORWARD, RIGHT):
        got = {command_from_trajectory(float(y), cfg.planning.command_threshold) for y in final_y[group]}
        assert got == {group}


def test_standstill_without_reach_fills_side_groups_with_stops():
    # 0.1 m/s^2 for 3 s moves 0.45 m at most: no trajectory can reach |y| >= 2 m
    cfg = load_config("tiny", ["planning.max_acceleration=0.1"])
    traj, valid = _sample(cfg, 0.0)
    assert valid[0, FORWARD].all()
    assert not valid[0, LEFT].any() and not valid[0, RIGHT].any()
    assert torch.equal(traj[0, LEFT], torch.zeros_like(traj[0, LEFT]))
    assert torch.equal(traj[0, RIGHT], torch.zeros_like(traj[0, RIGHT]))


@pytest.mark.parametrize("v", [0.0, 4.0, 12.0])
def test_trajectories_start_at_the_rear_axle(cfg, v):
    traj, _ = _sample(cfg, v, 0.05)
    dt, a_max = cfg.time.dt, cfg.planning.max_acceleration
    reach = v * dt + 0.5 * a_max * dt**2  # longest first step from (0, 0) at speed v
    first = traj[0, :, :, 0]
    assert (first[..., :2].norm(dim=-1) <= reach + 1e-4).all()
    assert (first[..., 0] >= -1e-6).all()  # nothing starts behind the rear axle
    # heading after the first step: |yaw| <= max curvature x arc length
    assert (first[..., 2].abs() <= cfg.planning.max_curvature * reach + 1e-4).all()


@pytest.mark.parametrize("v", [2.0, 7.3])
def test_straight_constant_speed_sample_has_spacing_v_dt(cfg, v):
    traj, _ = _sample(cfg, v, 0.0)
    dt, T = cfg.time.dt, cfg.planning.horizon
    expected = torch.zeros(T, 3)
    expected[:, 0] = v * dt * torch.arange(1, T + 1)
    err = (traj[0, FORWARD] - expected).abs().amax(dim=(-1, -2))
    assert err.min() < 1e-4


def test_constant_curvature_sample_is_the_analytic_circle(cfg):
    v, k = 4.0, 0.1
    traj, _ = _sample(cfg, v, k)
    t = cfg.time.dt * np.arange(1, cfg.planning.horizon + 1)
    th = v * k * t
    expected = torch.tensor(np.stack([np.sin(th) / k, (1 - np.cos(th)) / k, th], -1), dtype=torch.float32)
    group = command_from_trajectory(float(expected[-1, 1]))
    err = (traj[0, group] - expected).abs().amax(dim=(-1, -2))
    assert err.min() < 2e-3


def test_full_brake_sample_stops_as_computed_by_hand(cfg):
    v, a = 5.0, cfg.planning.max_acceleration  # stops at t = 5/3 s after 25/6 m
    traj, _ = _sample(cfg, v, 0.0)
    t = cfg.time.dt * np.arange(1, cfg.planning.horizon + 1)
    t_stop = v / a
    x = np.where(t < t_stop, v * t - 0.5 * a * t**2, v * t_stop - 0.5 * a * t_stop**2)
    expected = torch.zeros(cfg.planning.horizon, 3)
    expected[:, 0] = torch.tensor(x, dtype=torch.float32)
    err = (traj[0, FORWARD] - expected).abs().amax(dim=(-1, -2))
    assert err.min() < 2e-3


def test_kinematics_respect_limits(cfg):
    v = 10.0
    traj, _ = _sample(cfg, v, 0.0)
    dt = cfg.time.dt
    xy = torch.cat([torch.zeros(1, 3, traj.shape[2], 1, 2), traj[..., :2]], -2)
    step = (xy[..., 1:, :] - xy[..., :-1, :]).norm(dim=-1)
    t = dt * torch.arange(1, cfg.planning.horizon + 1)
    v_max = v + cfg.planning.max_acceleration * t  # speed bound at the end of each step
    assert (step <= v_max * dt + 1e-3).all()


def test_reproducible_per_seed(cfg):
    speed, curv = torch.tensor([3.0, 9.0]), torch.tensor([0.0, -0.05])
    a, va = sample_trajectories(speed, curv, cfg)
    b, vb = sample_trajectories(speed, curv, cfg)
    assert torch.equal(a, b) and torch.equal(va, vb)
    g = torch.Generator().manual_seed(cfg.planning.seed)
    c, _ = sample_trajectories(speed, curv, cfg, generator=g)
    assert torch.equal(a, c)
    other = load_config("tiny", ["planning.seed=7"])
    d, _ = sample_trajectories(speed, curv, other)
    assert not torch.equal(a, d)


def test_batch_elements_are_independent(cfg):
    speed, curv = torch.tensor([3.0, 9.0]), torch.tensor([0.0, -0.05])
    both, _ = sample_trajectories(speed, curv, cfg)
    second, _ = sample_trajectories(speed[1:], curv[1:], cfg)
    assert torch.equal(both[1:], second)


def test_diverse_set(cfg):
    traj, _ = _sample(cfg, 6.0, 0.0)
    ends = traj[0, FORWARD, :, -1, :2]
    assert len(torch.unique(ends.round(decimals=2), dim=0)) > 0.5 * ends.shape[0]
    assert math.isclose(float(ends[:, 1].abs().max()), 2.0, abs_tol=0.5)  # FORWARD spans its whole band


_CFG = load_config("tiny")


@settings(max_examples=30, deadline=None)
@given(v=st.floats(0.0, 35.0), k=st.floats(-0.3, 0.3))
def test_every_group_is_full_and_follows_the_rule_for_any_state(v, k):
    traj, valid = _sample(_CFG, v, k)
    assert torch.isfinite(traj).all()
    for group in (LEFT, FORWARD, RIGHT):
        real = traj[0, group][valid[0, group]]
        assert len(real) > 0 or torch.equal(traj[0, group], torch.zeros_like(traj[0, group]))
        for y in real[:, -1, 1].tolist():
            assert command_from_trajectory(y, _CFG.planning.command_threshold) == group
    assert valid[0, FORWARD].all()  # the constant-speed straight line is always FORWARD
