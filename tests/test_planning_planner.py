"""Planner end to end (selection, avoidance, gradients, contract) and the planning loss by hand."""

import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon, box

from stp3.config import load_config
from stp3.errors import UserError
from stp3.geometry import FORWARD, LEFT, BEVGrid, command_from_trajectory
from stp3.models.planning import Planner, planning_loss
from stp3.models.planning.refine import refined_yaw


@pytest.fixture(scope="module", params=["cells", "area"])
def cfg(request):
    # both cost formulations: cells (the reference's, the default) and area (the continuous one)
    return load_config("tiny", [f"planning.cost_style={request.param}"])


@pytest.fixture(scope="module")
def planner(cfg):
    torch.manual_seed(0)
    return Planner(cfg).eval()


def _inputs(cfg, B=1, speed=5.0, command=FORWARD):
    T = cfg.planning.horizon
    X, Y = cfg.bev_size
    H, W = cfg.feature_size
    return dict(
        occupancy=torch.zeros(B, T, X, Y),
        drivable=torch.ones(B, X, Y),
        lane_divider=torch.zeros(B, X, Y),
        cost_volume=torch.zeros(B, T, X, Y),
        speed=torch.full((B,), speed),
        curvature=torch.zeros(B),
        command=torch.full((B,), command, dtype=torch.long),
        front_feature=torch.randn(
            B, cfg.model.encoder.out_channels, H, W, generator=torch.Generator().manual_seed(1)
        ),
    )


BLOB = (10.0, 16.0, -2.0, 2.0)  # x0, x1, y0, y1 (m): an obstacle on the straight path


def _with_blob(cfg, inputs):
    grid = BEVGrid.from_config(cfg.bev)
    i0, j0 = grid.metric_to_cell(np.array([BLOB[0], BLOB[2]]))
    i1, j1 = grid.metric_to_cell(np.array([BLOB[1] - 1e-6, BLOB[3] - 1e-6]))
    inputs["occupancy"][:, :, i0 : i1 + 1, j0 : j1 + 1] = 1.0
    return inputs


def _footprints(cfg, traj):
    e = cfg.ego
    corners = np.array(
        [
            [e.rear_axle_to_center + sx * e.length / 2, sy * e.width / 2]
            for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))
        ]
    )
    for x, y, yaw in traj.tolist():
        R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        yield Polygon(corners @ R.T + [x, y])


def _overlap(cfg, traj):
    blob = box(BLOB[0], BLOB[2], BLOB[1], BLOB[3])
    return max(p.intersection(blob).area for p in _footprints(cfg, traj))


@pytest.mark.parametrize("command", [FORWARD, LEFT])
def test_selected_trajectory_avoids_an_obstacle_on_the_straight_path(cfg, planner, command):
    free = planner(**_inputs(cfg, command=command))
    assert _overlap(cfg, free["selected_trajectory"][0]) > 1.0, "without the blob the plan drives through it"
    out = planner(**_with_blob(cfg, _inputs(cfg, command=command)))
    sel = out["selected_trajectory"][0]
    assert _overlap(cfg, sel) == 0.0
    assert command_from_trajectory(float(sel[-1, 1])) == command
    assert float(sel[-1, 0]) > 1.0  # it still moves: brakes before the blob or turns away, not a stop at once


def test_selection_is_the_minimum_of_the_commands_group(cfg, planner):
    inputs = _with_blob(cfg, _inputs(cfg, B=3, speed=6.0))
    inputs["command"] = torch.tensor([0, 1, 2])
    inputs["speed"] = torch.tensor([6.0, 3.0, 9.0])
    out = planner(**inputs)
    K = cfg.planning.n_samples // 3
    T = cfg.planning.horizon
    assert out["trajectories"].shape == (3, K, T, 3)
    assert out["costs"].shape == (3, K) and out["selected_index"].shape == (3,)
    for term in out["cost_terms"].values():
        assert term.shape == (3, K)
    assert torch.allclose(sum(out["cost_terms"].values()), out["costs"], atol=1e-3)
    for b in range(3):
        assert out["costs"][b, out["selected_index"][b]] == out["costs"][b].min()
        assert torch.equal(out["selected_trajectory"][b], out["trajectories"][b, out["selected_index"][b]])
        finals = out["trajectories"][b, :, -1, 1].tolist()
        assert {command_from_trajectory(y) for y in finals} == {b}
    assert out["refined_trajectory"].shape == (3, T, 3)


def test_expert_cost_is_the_same_function(cfg, planner):
    inputs = _with_blob(cfg, _inputs(cfg, speed=4.0))
    first = planner(**inputs)
    k = 5
    gt = first["trajectories"][:, k].clone()
    out = planner(**inputs, gt_trajectory=gt, gt_mask=torch.ones(1, cfg.planning.horizon, dtype=torch.bool))
    assert out["expert_cost"].shape == (1,)
    assert out["expert_cost"][0].item() == pytest.approx(out["costs"][0, k].item(), rel=1e-5, abs=1e-4)
    mask = torch.tensor([[True, True, True, False, False, False]])
    out = planner(**inputs, gt_trajectory=gt, gt_mask=mask)
    # per-step terms over the valid steps only; per-trajectory terms (cells style: comfort, progress) of the
    # expert held at its last valid pose
    steps = out["cost_steps"][0, k, :3].sum().item() + out["expert_cost_trajectory"][0].item()
    assert out["expert_cost"][0].item() == pytest.approx(steps, rel=1e-5, abs=1e-4)


def test_gradients_reach_the_gru_and_the_cost_volume(cfg):
    torch.manual_seed(0)
    planner = Planner(cfg).train()
    inputs = _with_blob(cfg, _inputs(cfg, B=2, speed=4.0))
    inputs["cost_volume"] = torch.randn_like(inputs["cost_volume"]).requires_grad_(True)
    inputs["occupancy"] = (inputs["occupancy"] * 0.9).requires_grad_(True)
    inputs["front_feature"].requires_grad_(True)
    T = cfg.planning.horizon
    gt = torch.zeros(2, T, 3)
    gt[..., 0] = 4.0 * cfg.time.dt * torch.arange(1, T + 1)  # straight into the blob: the margin is active
    out = planner(**inputs, gt_trajectory=gt, gt_mask=torch.ones(2, T, dtype=torch.bool))
    losses = planning_loss(out, gt, torch.ones(2, T, dtype=torch.bool))
    assert losses["planning_margin"] > 0
    (losses["planning_margin"] + losses["planning_l1"]).backward()
    assert inputs["cost_volume"].grad.abs().sum() > 0
    assert inputs["occupancy"].grad.abs().sum() > 0
    assert inputs["front_feature"].grad.abs().sum() > 0
    for name, p in planner.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_eval_forward_is_deterministic(cfg, planner):
    a = planner(**_inputs(cfg, B=2))
    b = planner(**_inputs(cfg, B=2))
    for k in ("trajectories", "costs", "selected_trajectory", "refined_trajectory"):
        assert torch.equal(a[k], b[k]), k


def test_bad_inputs_raise_user_errors(cfg, planner):
    inputs = _inputs(cfg)
    inputs["occupancy"] = inputs["occupancy"][:, :3]
    with pytest.raises(UserError, match="occupancy"):
        planner(**inputs)
    inputs = _inputs(cfg)
    inputs["command"] = torch.tensor([3])
    with pytest.raises(UserError, match="command"):
        planner(**inputs)


def test_paper_size_shapes():
    cfg = load_config("paper")
    planner = Planner(cfg).eval()
    with torch.no_grad():
        out = planner(**_inputs(cfg, B=1, speed=8.0))
    assert out["trajectories"].shape == (1, 600, 6, 3)
    assert out["refined_trajectory"].shape == (1, 6, 3)


def test_refined_yaw_keeps_the_selected_poses_when_nothing_moves():
    sel = torch.tensor([[[1.0, 0.0, 0.1], [2.0, 0.2, 0.3], [2.0, 0.2, 0.3]]])
    assert torch.equal(refined_yaw(sel[..., :2], sel), sel[..., 2])
    shifted = sel[..., :2].clone()
    shifted[:, 1, 1] = 1.2  # the second step now points at atan2(1.2, 1) instead of atan2(0.2, 1)
    yaw = refined_yaw(shifted, sel)
    assert yaw[0, 1].item() == pytest.approx(0.3 + math.atan2(1.2, 1.0) - math.atan2(0.2, 1.0), rel=1e-6)
    assert yaw[0, 2].item() == pytest.approx(0.3)  # a standing step keeps the selected yaw


# ------------------------------------------------------------------------------------ loss by hand


def _loss_outputs(costs, expert, traj, refined):
    return {
        "trajectories": torch.tensor(traj),
        "costs": torch.tensor(costs),
        "expert_cost": torch.tensor(expert),
        "refined_trajectory": torch.tensor(refined),
    }


TRAJ = [[[[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], [[1.0, 1.0, 0.0], [2.0, 2.0, 0.0]]]]  # (1, 2, 2, 3)
GT = torch.tensor([[[1.0, 0.0, 0.0], [2.5, 0.0, 0.0]]])


def test_margin_is_zero_when_the_expert_is_much_cheaper():
    out = _loss_outputs([[50.0, 60.0]], [1.0], TRAJ, GT.tolist())
    loss = planning_loss(out, GT, torch.ones(1, 2, dtype=torch.bool))
    assert loss["planning_margin"].item() == 0.0
    assert loss["planning_l1"].item() == 0.0


def test_margin_and_l1_by_hand():
    # d(expert, tau_0) = |2.5 - 2| = 0.5; d(expert, tau_1) = (0 + 1) + (0.5 + 2) = 3.5
    # margins: relu(4 - 3 + 0.5) = 1.5 and relu(4 - 5 + 3.5) = 2.5 -> max 2.5
    refined = [[[1.0, 0.5, 0.0], [4.5, 0.0, 0.0]]]  # smooth L1 per step: 0.5 * 0.5^2 = 0.125; |2| - 0.5 = 1.5
    out = _loss_outputs([[3.0, 5.0]], [4.0], TRAJ, refined)
    loss = planning_loss(out, GT, torch.ones(1, 2, dtype=torch.bool))
    assert loss["planning_margin"].item() == pytest.approx(2.5)
    assert loss["planning_l1"].item() == pytest.approx((0.125 + 1.5) / 2)


def test_masked_steps_leave_the_loss():
    # per-step costs, only the first step valid: tau_0 = (1, 10), tau_1 = (2, 10), expert = (3, 0)
    out = _loss_outputs([[0.0, 0.0]], [0.0], TRAJ, [[[1.0, 0.5, 0.0], [9.0, 9.0, 0.0]]])
    out["cost_steps"] = torch.tensor([[[1.0, 10.0], [2.0, 10.0]]])
    out["expert_cost_steps"] = torch.tensor([[3.0, 0.0]])
    loss = planning_loss(out, GT, torch.tensor([[True, False]]))
    # first step: d(tau_0) = 0, d(tau_1) = |0 - 1| = 1: relu(3 - 1 + 0) = 2, relu(3 - 2 + 1) = 2
    # (both steps would give relu(3 - 11 + 0.5) = relu(3 - 12 + 3.5) = 0)
    assert loss["planning_margin"].item() == pytest.approx(2.0)
    assert loss["planning_l1"].item() == pytest.approx(0.125)  # only (1, 0.5) vs (1, 0)
    # a filler sample (valid False) never counts: tau_0 gives relu(1.5 - 1) = 0.5, tau_1 would give 2.5
    out["valid"] = torch.tensor([[True, False]])
    out["expert_cost_steps"] = torch.tensor([[1.5, 0.0]])
    out["cost_steps"] = torch.tensor([[[1.0, 10.0], [0.0, 10.0]]])
    assert planning_loss(out, GT, torch.tensor([[True, False]]))["planning_margin"].item() == pytest.approx(
        0.5
    )


def test_margin_is_a_batch_mean():
    traj = TRAJ * 2
    out = _loss_outputs([[3.0, 5.0], [50.0, 60.0]], [4.0, 1.0], traj, GT.repeat(2, 1, 1).tolist())
    loss = planning_loss(out, GT.repeat(2, 1, 1), torch.ones(2, 2, dtype=torch.bool))
    assert loss["planning_margin"].item() == pytest.approx((2.5 + 0.0) / 2)


def test_loss_without_expert_cost_says_what_to_do():
    out = _loss_outputs([[3.0, 5.0]], [4.0], TRAJ, GT.tolist())
    del out["expert_cost"]
    with pytest.raises(UserError, match="gt_trajectory"):
        planning_loss(out, GT, None)
