"""Planning L2 / collision under the stp3 and uniad protocols on hand-built trajectories and occupancy.

Grid: x, y in [-10, 10) at 1 m (20 x 20 cells); the reference's cell-centre origin is bx = -9.5, so the reference
point index is trunc(x + 9.5) and the reference box (x in [-1.542, 2.542], y in [-0.925, 0.925] about the point)
covers cells i = 8..12, j = 9..10 at the origin.
"""

import math

import pytest
import torch

from stp3.geometry import BEVGrid
from stp3.metrics import (
    PlanningMetrics,
    PlanningProtocol,
    constant_motion_trajectory,
    constant_velocity_trajectory,
)
from stp3.metrics.planning import (
    box_collision_reference,
    footprint_cells,
    footprint_collision,
    point_collision_reference,
    reference_footprint_cells,
    speed_from_egomotion,
)

GRID = BEVGrid((-10.0, 10.0, 1.0), (-10.0, 10.0, 1.0), (-10.0, 10.0, 20.0))
T = 6


def _traj(xs, ys, yaw=0.0):
    xs, ys = torch.as_tensor(xs, dtype=torch.float32), torch.as_tensor(ys, dtype=torch.float32)
    return torch.stack([xs, ys, torch.full_like(xs, yaw)], -1)


def test_reference_footprint_cells_at_origin():
    cells = reference_footprint_cells(GRID, 4.084, 1.85)
    expected = {(i, j) for i in range(8, 13) for j in (9, 10)}
    assert {tuple(c) for c in cells.tolist()} == expected


def _two_sample_world(orientation="stp3"):
    """Sample A crosses a vehicle cell at step 4, sample B a pedestrian cell at step 6; the GT does not collide.
    The cells are the ones the reference point lookup reads in the protocol's BEV layout."""
    x = torch.arange(1, T + 1, dtype=torch.float32)
    t = torch.arange(1, T + 1, dtype=torch.float32)
    pred = torch.stack([_traj(x, torch.full((T,), 0.3)), _traj(x, torch.full((T,), 3.3))])
    gt = torch.stack([_traj(x, 0.3 - t), _traj(x, 3.3 - 2 * t)])  # L2: t for A, 2t for B
    veh = torch.zeros(2, T, 20, 20, dtype=torch.long)
    ped = torch.zeros_like(veh)
    if orientation == "stp3":
        veh[0, 3, 13, 9] = 1  # step 4: A's point (4, 0.3) -> index (trunc 13.5, trunc 9.8) = (13, 9)
        ped[1, 5, 15, 12] = 1  # step 6: B's point (6, 3.3) -> (15, 12)
    else:  # UniAD's layout: lateral -y, column c = our Y - 1 - c
        veh[0, 3, 13, 10] = 1  # -0.3 -> trunc(9.2) = 9 -> our column 10
        ped[1, 5, 15, 13] = 1  # -3.3 -> trunc(6.2) = 6 -> our column 13
    return pred, gt, veh, ped


def test_point_and_box_collision_per_step():
    pred, gt, veh, ped = _two_sample_world()
    occ = (veh | ped).bool()
    point = point_collision_reference(pred, occ, GRID)
    assert point.nonzero().tolist() == [[0, 3], [1, 5]]
    # the point (4, 0.3) lies geometrically in cell (14, 10) of the grid: the reference's half-cell shift
    assert GRID.metric_to_cell(torch.tensor([4.0, 0.3], dtype=torch.float64)).tolist() == [14, 10]
    box = box_collision_reference(pred, occ, reference_footprint_cells(GRID, 4.084, 1.85), GRID)
    assert box.nonzero().tolist() == [[0, 3], [1, 5]]
    assert not box_collision_reference(gt, occ, reference_footprint_cells(GRID, 4.084, 1.85), GRID).any()


def test_stp3_protocol_averages_over_steps_up_to_t():
    pred, gt, veh, ped = _two_sample_world()
    m = PlanningMetrics(GRID, T, 0.5, "stp3")
    m.update(pred, gt, None, veh, ped)
    res = m.compute()
    l2 = [1.5 * t for t in range(1, 7)]  # per-step mean over the two samples
    assert res["l2_1s"] == pytest.approx(sum(l2[:2]) / 2)
    assert res["l2_2s"] == pytest.approx(sum(l2[:4]) / 4)
    assert res["l2_3s"] == pytest.approx(sum(l2) / 6)
    for kind in ("point", "box"):
        # per-step rates: 50 % at step 4 (vehicle) and 50 % at step 6 (pedestrian)
        assert res[f"collision_{kind}_1s"] == pytest.approx(0.0)
        assert res[f"collision_{kind}_2s"] == pytest.approx(50 / 4)
        assert res[f"collision_{kind}_3s"] == pytest.approx(100 / 6)
    assert res["samples"] == 2 and res["gt_collision_box_steps"] == 0


def test_uniad_protocol_value_at_step_vehicles_only():
    pred, gt, veh, ped = _two_sample_world("uniad")
    m = PlanningMetrics(GRID, T, 0.5, "uniad")
    m.update(pred, gt, None, veh, ped)
    res = m.compute()
    assert (res["l2_1s"], res["l2_2s"], res["l2_3s"]) == pytest.approx((3.0, 6.0, 9.0))
    for kind in ("point", "box"):
        assert res[f"collision_{kind}_1s"] == pytest.approx(0.0)
        assert res[f"collision_{kind}_2s"] == pytest.approx(50.0)
        assert res[f"collision_{kind}_3s"] == pytest.approx(0.0)  # the pedestrian does not count


def test_gt_collision_steps_are_excluded_but_still_counted():
    x = torch.arange(1, T + 1, dtype=torch.float32)
    gt = _traj(x, torch.tensor([-5.0, 0.6, -5.0, -5.0, -5.0, -5.0]))[None]
    pred = _traj(x, torch.full((T,), 0.6))[None]
    veh = torch.zeros(1, T, 20, 20, dtype=torch.long)
    # uniad: UniAD's layout, so at y = 0.6 the box covers our columns 10..11 and the point reads column 11
    veh[0, 1, 11, 10] = 1  # step 2: hit by the GT box (cells 10..14 x 10..11) and by the planned box
    veh[0, 2, 12, 11] = (
        1  # step 3: hit by the plan only (point (trunc 12.5, 19 - trunc 8.9) = (12, 11), and box)
    )
    m = PlanningMetrics(GRID, T, 0.5, "uniad")
    m.update(pred, gt, None, veh)
    steps = m.per_step()
    assert steps["box"] == pytest.approx([0, 0, 100, 0, 0, 0])
    assert steps["point"] == pytest.approx([0, 0, 100, 0, 0, 0])
    assert steps["gt_box"] == pytest.approx([0, 100, 0, 0, 0, 0])
    assert m.compute()["gt_collision_box_steps"] == 1
    # the same step counts once the exclusion is off
    keep = PlanningMetrics(
        GRID,
        T,
        0.5,
        PlanningProtocol("raw", False, ("vehicle",), exclude_gt_collisions=False, orientation="uniad"),
    )
    keep.update(pred, gt, None, veh)
    assert keep.per_step()["box"] == pytest.approx([0, 100, 100, 0, 0, 0])
    # excluded steps stay in the denominator (as in both reference codes): two samples, one excluded
    two = PlanningMetrics(GRID, T, 0.5, "uniad")
    two.update(torch.cat([pred, pred]), torch.cat([gt, pred]), None, torch.cat([veh, veh]))
    assert two.per_step()["box"][1] == pytest.approx(0.0)  # sample 2's GT = its plan: also excluded
    assert two.per_step()["box"][2] == pytest.approx(50.0)  # sample 1 counts, sample 2's GT collides: 1 / 2


def test_gt_mask_removes_steps_from_numerator_and_denominator():
    pred, gt, veh, ped = _two_sample_world("uniad")
    mask = torch.ones(2, T, dtype=torch.bool)
    mask[1, 3:] = False  # sample B ends after step 3
    m = PlanningMetrics(GRID, T, 0.5, "uniad")
    m.update(pred, gt, mask, veh, ped)
    steps = m.per_step()
    assert steps["l2"] == pytest.approx([1.5, 3.0, 4.5, 4.0, 5.0, 6.0])  # (t + 2t) / 2, then A alone
    assert steps["box"][3] == pytest.approx(100.0)  # only sample A counts at step 4


def test_heading_aware_footprint_at_90_degrees():
    pose = torch.tensor([[0.0, 0.0, math.pi / 2]])
    cells, inside = footprint_cells(pose, GRID, 4.084, 1.85, 1.44)
    got = {tuple(c) for c in cells[0][inside[0]].tolist()}
    # centre (0, 1.44); x in [-0.925, 0.925] -> centres -0.5, 0.5; y in [-0.602, 3.482] -> -0.5 .. 2.5
    assert got == {(i, j) for i in (9, 10) for j in (9, 10, 11, 12)}
    cells0, inside0 = footprint_cells(torch.tensor([[0.0, 0.0, 0.0]]), GRID, 4.084, 1.85, 1.44)
    assert {tuple(c) for c in cells0[0][inside0[0]].tolist()} == {
        (i, j) for i in (9, 10, 11, 12) for j in (9, 10)
    }
    # a vehicle at cell (10, 12) = centre (0.5, 2.5) is hit when turned 90 degrees, by neither the straight
    # footprint nor the reference's axis-aligned box
    occ = torch.zeros(1, 1, 20, 20, dtype=torch.bool)
    occ[0, 0, 10, 12] = True
    assert footprint_collision(pose[None], occ, GRID, 4.084, 1.85, 1.44).item()
    assert not footprint_collision(torch.zeros(1, 1, 3), occ, GRID, 4.084, 1.85, 1.44).item()
    assert not box_collision_reference(
        pose[None], occ, reference_footprint_cells(GRID, 4.084, 1.85), GRID
    ).item()


def test_footprint_metric_reported_beside_the_reference_ones():
    traj = torch.zeros(1, T, 3)
    traj[0, :, 2] = math.pi / 2
    veh = torch.zeros(1, T, 20, 20, dtype=torch.long)
    veh[0, 4, 10, 12] = 1  # step 5
    gt = torch.zeros(1, T, 3)
    gt[0, :, 1] = -8.0  # far right: no GT collision
    m = PlanningMetrics(GRID, T, 0.5, "uniad")
    m.update(traj, gt, None, veh)
    steps = m.per_step()
    assert steps["footprint"] == pytest.approx([0, 0, 0, 0, 100, 0])
    assert steps["box"] == pytest.approx([0] * 6)


def test_constant_velocity_and_constant_motion_baselines():
    E = torch.eye(4)[None]
    E[0, 0, 3] = -5.0  # points move 5 m back: the car drove 5 m forward in 0.5 s
    v = speed_from_egomotion(E, 0.5)
    assert v.tolist() == pytest.approx([10.0])
    cv = constant_velocity_trajectory(v, 3, 0.5)
    assert cv[0].reshape(-1).tolist() == pytest.approx([5, 0, 0, 10, 0, 0, 15, 0, 0])
    # 1 m forward and a 90-degree left turn per step: the poses go round a unit square
    M = torch.tensor([[0.0, -1, 0, 1], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])  # pose of t+1 in t
    traj = constant_motion_trajectory(torch.linalg.inv(M)[None], 4)[0]
    assert traj[:, :2].reshape(-1).tolist() == pytest.approx([1, 0, 1, 1, 0, 1, 0, 0], abs=1e-6)
    yaws = traj[:, 2].tolist()
    expected = [math.pi / 2, math.pi, -math.pi / 2, 0.0]
    assert all(abs(math.remainder(y - e, 2 * math.pi)) < 1e-6 for y, e in zip(yaws, expected))


def test_reference_footprint_on_the_paper_grid_has_the_references_32_cells():
    grid = BEVGrid((-50.0, 50.0, 0.5), (-50.0, 50.0, 0.5), (-10.0, 10.0, 20.0))
    cells = reference_footprint_cells(grid, 4.084, 1.85)
    # bx = -49.75: forward (-1.542 + 49.75) / 0.5 = 96.4 .. 104.6, sideways 97.65 .. 101.35
    assert {tuple(c) for c in cells.tolist()} == {(i, j) for i in range(97, 105) for j in range(98, 102)}


def test_bad_input_is_a_user_error():
    from stp3.errors import UserError

    with pytest.raises(UserError, match="protocol"):
        PlanningMetrics(GRID, T, 0.5, "vad")
    m = PlanningMetrics(GRID, T, 0.5, "stp3")
    with pytest.raises(UserError, match="trajectories"):
        m.update(torch.zeros(1, T, 2), torch.zeros(1, T, 2), None, torch.zeros(1, T, 20, 20))
    with pytest.raises(UserError, match="occupancy"):
        m.update(torch.zeros(1, T, 3), torch.zeros(1, T, 3), None, torch.zeros(1, T, 10, 10))
    with pytest.raises(UserError, match="pedestrian"):
        m.update(torch.zeros(1, T, 3), torch.zeros(1, T, 3), None, torch.zeros(1, T, 20, 20))
