"""Planning cost terms: hand-computed values, signs, monotonicity (hypothesis), frame conventions."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.ndimage import distance_transform_edt
from shapely.geometry import Polygon, box
from shapely.ops import unary_union

from stp3.config import load_config
from stp3.geometry import BEVGrid
from stp3.models.planning import TERMS, TrajectoryCost, sample_trajectories


@pytest.fixture(scope="module")
def cfg():
    return load_config("tiny")


@pytest.fixture(scope="module")
def cost(cfg):
    return TrajectoryCost(cfg)


def _maps(cfg, B=1):
    T = cfg.planning.horizon
    X, Y = cfg.bev_size
    return dict(
        occupancy=torch.zeros(B, T, X, Y),
        drivable=torch.ones(B, X, Y),
        lane_divider=torch.zeros(B, X, Y),
        cost_volume=torch.zeros(B, T, X, Y),
    )


def _straight(cfg, v, a=0.0):
    t = cfg.time.dt * torch.arange(1, cfg.planning.horizon + 1)
    traj = torch.zeros(1, 1, len(t), 3)
    traj[..., 0] = v * t + 0.5 * a * t**2
    return traj


def _run(cost, traj, maps, v):
    return cost(traj, speed=torch.tensor([float(v)]), **maps)


def test_every_term_is_returned_per_step(cfg, cost):
    out = _run(cost, _straight(cfg, 3.0), _maps(cfg), 3.0)
    assert set(out) == set(TERMS)
    for k in TERMS:
        assert out[k].shape == (1, 1, cfg.planning.horizon)


def test_empty_world_constant_speed_costs_only_progress(cfg, cost):
    v = 4.0
    out = _run(cost, _straight(cfg, v), _maps(cfg), v)
    for k in TERMS:
        if k != "progress":
            assert torch.allclose(out[k], torch.zeros_like(out[k]), atol=1e-5), k
    # -w * x_T = -0.5 * 4 m/s * 3 s
    assert out["progress"].sum().item() == pytest.approx(-cfg.planning.cost.progress * v * 3.0, rel=1e-5)


def test_full_occupancy_at_one_step_gives_both_footprint_areas(cfg, cost):
    v = 4.0
    maps = _maps(cfg)
    maps["occupancy"][:, 1] = 1.0  # frame 2 fully occupied
    out = _run(cost, _straight(cfg, v), maps, v)
    e, lam, w = cfg.ego, cfg.planning.cost.safety_lambda, cfg.planning.cost.safety
    expected = w * (e.length * e.width + v * (e.length + 2 * lam) * (e.width + 2 * lam))
    assert out["safety"][0, 0, 1].item() == pytest.approx(expected, rel=1e-5)
    assert torch.count_nonzero(out["safety"][0, 0]) == 1
    # the headway box: occupied and drivable over L = max(5, 4 * 1.5) = 6 m x ego width
    L = max(cfg.planning.cost.headway_min, v * cfg.planning.cost.headway_time)
    assert out["headway"][0, 0, 1].item() == pytest.approx(cfg.planning.cost.headway * L * e.width, rel=1e-5)
    maps["drivable"].zero_()
    out = _run(cost, _straight(cfg, v), maps, v)
    assert out["headway"].abs().max() < 1e-6  # occupancy off the drivable area is no leading vehicle


@pytest.mark.parametrize("pose", [(6.3, -2.1, 0.6), (8.0, 6.5, -2.2), (11.2, 3.7, math.pi / 2)])
def test_safety_area_matches_polygon_overlap(cfg, cost, pose):
    """The footprint sampling against shapely's exact overlap of the rotated rectangle with occupied cells."""
    grid = BEVGrid.from_config(cfg.bev)
    maps = _maps(cfg)
    cells = [(i, j) for i in range(36, 46) for j in range(27, 40) if (i * 7 + j * 3) % 4 != 0]
    for i, j in cells:
        maps["occupancy"][0, 1, i, j] = 1.0  # frame 2: the pose is held, so the step speed there is 0
    lo, res = grid.lower, grid.resolution
    occupied = unary_union(
        [
            box(lo[0] + i * res[0], lo[1] + j * res[1], lo[0] + (i + 1) * res[0], lo[1] + (j + 1) * res[1])
            for i, j in cells
        ]
    )
    x, y, yaw = pose
    e = cfg.ego
    corners = np.array(
        [
            [e.rear_axle_to_center + sx * e.length / 2, sy * e.width / 2]
            for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))
        ]
    )
    R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    exact = Polygon(corners @ R.T + [x, y]).intersection(occupied).area
    traj = torch.tensor(pose, dtype=torch.float32).expand(1, 1, cfg.planning.horizon, 3).clone()
    area = _run(cost, traj, maps, 0.0)["safety"][0, 0, 1].item() / cfg.planning.cost.safety
    assert exact > 1.0
    assert area == pytest.approx(exact, abs=0.08 * e.length * e.width)


def test_drivable_rule_charges_the_area_outside(cfg, cost):
    maps = _maps(cfg)
    out = _run(cost, _straight(cfg, 2.0), maps, 2.0)
    assert out["drivable"].abs().max() < 1e-6
    maps["drivable"].zero_()
    out = _run(cost, _straight(cfg, 2.0), maps, 2.0)
    area = cfg.ego.length * cfg.ego.width
    assert torch.allclose(
        out["drivable"], torch.full_like(out["drivable"], cfg.planning.cost.drivable * area)
    )


def test_lane_map_is_exp_of_the_exact_distance_transform(cfg, cost):
    g = torch.Generator().manual_seed(3)
    X, Y = cfg.bev_size
    div = (torch.rand(2, X, Y, generator=g) > 0.985).float()
    got = cost.lane_cost_map(div).numpy()
    res = BEVGrid.from_config(cfg.bev).resolution[:2]
    sigma = cfg.planning.cost.lane_sigma
    for b in range(2):
        d = distance_transform_edt(div[b].numpy() == 0, sampling=res)
        near = d <= 3 * sigma
        np.testing.assert_allclose(got[b][near], np.exp(-d[near] / sigma), rtol=1e-5, atol=1e-6)
        assert (got[b][~near] <= math.exp(-3.0) + 1e-6).all()


def test_lane_cost_is_highest_on_the_divider(cfg, cost):
    maps = _maps(cfg)
    grid = BEVGrid.from_config(cfg.bev)
    j_div = int(grid.metric_to_cell(np.array([0.0, 3.0]))[1])  # a divider along x at y = 3 m
    maps["lane_divider"][0, :, j_div] = 1.0
    costs = []
    for y in (3.0, 1.5, 0.0, -3.0):
        traj = _straight(cfg, 2.0)
        traj[..., 1] = y
        costs.append(_run(cost, traj, maps, 2.0)["lane"].sum().item())
    assert costs[0] > costs[1] > costs[2] > costs[3] >= 0.0


def test_learned_cost_volume_is_clipped(cfg, cost):
    clip, w = cfg.planning.cost.learned_clip, cfg.planning.cost.learned
    for value, expected in ((2.0, 2.0), (100.0, clip), (-3.0, 0.0)):
        maps = _maps(cfg)
        maps["cost_volume"].fill_(value)
        out = _run(cost, _straight(cfg, 2.0), maps, 2.0)
        assert torch.allclose(out["learned"], torch.full_like(out["learned"], w * expected))


def test_comfort_on_a_circle_by_hand(cfg, cost):
    v, k, dt, T = 4.0, 0.1, cfg.time.dt, cfg.planning.horizon
    th = v * k * dt * np.arange(1, T + 1)
    traj = torch.tensor(np.stack([np.sin(th) / k, (1 - np.cos(th)) / k, th], -1), dtype=torch.float32)[
        None, None
    ]
    out = _run(cost, traj, _maps(cfg), v)
    w = cfg.planning.cost
    chord = 2 / k * math.sin(v * k * dt / 2)  # step length on the circle
    a_lat = chord / dt * v * k
    a_first = (chord / dt - v) / (dt / 2)
    np.testing.assert_allclose(out["lateral_acc"][0, 0].numpy(), w.lateral_acc * a_lat**2, rtol=1e-4)
    lon = np.zeros(T)
    lon[0] = w.longitudinal_acc * a_first**2
    np.testing.assert_allclose(out["longitudinal_acc"][0, 0].numpy(), lon, atol=1e-5)
    jerk = np.zeros(T)
    jerk[1] = w.jerk * (a_first / dt) ** 2
    np.testing.assert_allclose(out["jerk"][0, 0].numpy(), jerk, atol=1e-4)


def test_constant_acceleration_has_no_jerk(cfg, cost):
    out = _run(cost, _straight(cfg, 2.0, a=1.5), _maps(cfg), 2.0)
    w = cfg.planning.cost
    np.testing.assert_allclose(out["longitudinal_acc"][0, 0].numpy(), w.longitudinal_acc * 1.5**2, rtol=1e-4)
    assert out["jerk"].abs().max() < 1e-4
    assert out["lateral_acc"].abs().max() < 1e-8


def test_progress_rewards_forward_motion(cfg, cost):
    maps = _maps(cfg)
    slow = _run(cost, _straight(cfg, 1.0), maps, 1.0)["progress"].sum()
    fast = _run(cost, _straight(cfg, 5.0), maps, 5.0)["progress"].sum()
    stop = _run(cost, torch.zeros(1, 1, cfg.planning.horizon, 3), maps, 0.0)["progress"].sum()
    assert fast < slow < 0 and stop.item() == 0.0


def test_outside_the_grid_is_unknown(cfg, cost):
    maps = _maps(cfg)
    maps["occupancy"].fill_(1.0)
    maps["cost_volume"].fill_(3.0)
    maps["drivable"].zero_()
    traj = _straight(cfg, 0.0)
    traj[..., 0] = 100.0  # far outside the 64 m grid
    out = _run(cost, traj, maps, 0.0)
    for k in ("safety", "headway", "lane", "drivable", "learned"):
        assert out[k].abs().max() < 1e-6, k


# ------------------------------------------------------------------------------------ properties

MONOTONE = {  # map changed -> terms that must not decrease (+1) or not increase (-1) when it grows
    "occupancy": {"safety": 1, "headway": 1},
    "lane_divider": {"lane": 1},
    "drivable": {"drivable": -1},
    "cost_volume": {"learned": 1},
}


_SMALL_CFG = load_config("tiny", ["planning.n_samples=60"])
_SMALL = (_SMALL_CFG, TrajectoryCost(_SMALL_CFG))


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    speed=st.floats(0.0, 12.0),
    which=st.sampled_from(sorted(MONOTONE)),
    scale=st.floats(0.05, 1.0),
)
def test_terms_are_monotone_and_signed(seed, speed, which, scale):
    cfg, cost = _SMALL
    g = torch.Generator().manual_seed(seed)
    traj, _ = sample_trajectories(torch.tensor([speed]), torch.tensor([0.0]), cfg)
    traj = traj.reshape(1, -1, cfg.planning.horizon, 3)
    maps = {k: torch.rand(v.shape, generator=g) * (v.dtype.is_floating_point) for k, v in _maps(cfg).items()}
    maps["occupancy"] = maps["occupancy"] * (torch.rand(maps["occupancy"].shape, generator=g) > 0.8)
    maps["cost_volume"] = maps["cost_volume"] * 8 - 2  # raw head output: some below 0, some above the clip
    grown = dict(maps)
    inc = torch.rand(maps[which].shape, generator=g) * scale
    grown[which] = maps[which] + inc
    if which in ("occupancy", "lane_divider", "drivable"):
        grown[which] = grown[which].clamp(max=1.0)
    v = torch.tensor([speed])
    before, after = cost(traj, speed=v, **maps), cost(traj, speed=v, **grown)
    for term, sign in MONOTONE[which].items():
        assert (sign * (after[term] - before[term]) >= -1e-4).all(), term
    for term in TERMS:
        if term != "progress":
            assert (before[term] >= -1e-6).all(), term


def test_cost_is_exact_under_autocast_and_half_inputs(cfg, cost):
    g = torch.Generator().manual_seed(5)
    maps = {k: torch.rand(v.shape, generator=g) for k, v in _maps(cfg).items()}
    traj, _ = sample_trajectories(torch.tensor([7.0]), torch.tensor([0.02]), cfg)
    traj = traj[:, 1]
    ref = cost(traj, speed=torch.tensor([7.0]), **maps)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        amp = cost(traj, speed=torch.tensor([7.0]), **maps)
    half = cost(traj, speed=torch.tensor([7.0]), **{k: v.half() for k, v in maps.items()})
    for k in TERMS:
        assert amp[k].dtype == torch.float32
        torch.testing.assert_close(amp[k], ref[k])
        torch.testing.assert_close(half[k], ref[k], rtol=1e-2, atol=1e-2)
