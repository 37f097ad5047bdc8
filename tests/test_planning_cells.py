"""The cell-count cost (planning.cost_style: cells) by hand: footprint cells, rotation, the reference's look-ups and
bugs under their options, the lane distance, clipping, caps, comfort dead-bands, progress."""

import math

import pytest
import torch

from stp3.config import ConfigError, load_config
from stp3.models.planning import CellCost

GRID = [
    "bev.x_bound=[-16.0,16.0,0.5]",
    "bev.y_bound=[-16.0,16.0,0.5]",
]  # 64 x 64 cells, centres at +-0.25 + k/2


def _cost(*over):
    return CellCost(load_config("tiny", GRID + [f"planning.cell_cost.{o}" for o in over]))


def _maps(B=1, T=6, occ=0.0):
    return dict(
        occupancy=torch.full((B, T, 64, 64), occ),
        drivable=torch.ones(B, 64, 64),
        lane_divider=torch.zeros(B, 64, 64),
        cost_volume=torch.zeros(B, T, 64, 64),
    )


def _pose(x=0.0, y=0.0, yaw=0.0, T=6):
    return torch.tensor([x, y, yaw]).expand(1, 1, T, 3).clone()


def _cell(x, y):
    return int(math.floor((x + 16) / 0.5)), int(math.floor((y + 16) / 0.5))


def _run(cost, traj, maps, target=None):
    return cost(traj, speed=torch.zeros(traj.shape[0]), target=target, **maps)


def test_footprint_counts_cells_whose_centres_lie_inside():
    # footprint centred 1.44 m ahead: x in [-0.602, 3.482] -> centres -0.25..3.25 (8), y in +-0.925 -> 4: 32 cells;
    # grown by 1 m: centres -1.25..4.25 (12) x +-0.25..+-1.75 (8) = 96 cells; standing still v = 0
    out = _run(_cost("term_cap=0"), _pose(), _maps(occ=1.0))
    assert out["safety"][0, 0].tolist() == [32.0] * 6
    # moving 1 m per 0.5 s (v = 2 m/s) along x: 32 + 2 * 96 at every step
    traj = torch.zeros(1, 1, 6, 3)
    traj[..., 0] = torch.arange(1, 7).float()
    out = _run(_cost("term_cap=0"), traj, _maps(occ=1.0))
    assert out["safety"][0, 0].tolist() == [32.0 + 2 * 96.0] * 6
    assert _run(_cost(), traj, _maps(occ=1.0))["safety"][0, 0].tolist() == [100.0] * 6  # the per-term cap


def test_the_footprint_turns_with_the_pose():
    maps = _maps()
    # occupied: the cells the footprint covers when it points along +y (x centres +-0.25, +-0.75; y 0.75..3.25
    # plus -0.25, 0.25), i.e. the rectangle x in [-0.925, 0.925], y in [-0.602, 3.482]
    (i0, j0), (i1, j1) = _cell(-0.9, -0.4), _cell(0.9, 3.4)
    maps["occupancy"][:, :, i0 : i1 + 1, j0 : j1 + 1] = 1.0
    turned = _run(_cost(), _pose(yaw=math.pi / 2), maps)["safety"][0, 0, 0].item()
    straight = _run(_cost(), _pose(), maps)["safety"][0, 0, 0].item()
    assert turned == 32.0
    # unrotated, the footprint only meets the 3 x 3 centres with x in {-0.25, 0.25, 0.75}, y in {-0.25, 0.25, 0.75}
    assert straight == 9.0
    # the reference never rotates the box
    assert (
        _run(_cost("reference_box_lookup=true", "box_offset=1.44"), _pose(yaw=math.pi / 2), maps)["safety"][
            0, 0, 0
        ].item()
        == 9.0
    )


def test_reference_box_lookup_shifts_by_whole_cells_behind():
    maps = _maps()
    i, _ = _cell(3.75, 0.0)
    maps["occupancy"][:, :, i, :] = 1.0  # a row of occupied cells with centres at x = 3.75
    # (step 2: standing, v = 0) at x = 0.4 the footprint reaches 3.882 m: the four cells of the row with centres in +-0.925 lie inside
    assert _run(_cost(), _pose(x=0.4), maps)["safety"][0, 0, 1].item() == 4.0
    # the reference shifts the box at the origin by trunc(0.4 / 0.5) = 0 cells: it ends at 3.482 m
    assert _run(_cost("reference_box_lookup=true"), _pose(x=0.4), maps)["safety"][0, 0, 1].item() == 0.0
    assert _run(_cost("reference_box_lookup=true"), _pose(x=0.5), maps)["safety"][0, 0, 1].item() == 4.0


def test_lambda_bug_grows_the_box_by_two_metres_at_half_metre_cells():
    traj = torch.zeros(1, 1, 6, 3)
    traj[..., 0] = 0.5 * torch.arange(1, 7).float()  # v = 1 m/s
    fixed = _run(_cost("term_cap=0"), traj, _maps(occ=1.0))["safety"][0, 0, 0].item()
    bug = _run(_cost("term_cap=0", "lambda_cells_as_metres=true"), traj, _maps(occ=1.0))["safety"][
        0, 0, 0
    ].item()
    assert fixed == 32.0 + 96.0
    # int(1 m / 0.5 m) = 2 used as metres: x in [-2.602, 5.482] -> 16 centres, y in +-2.925 -> 12
    assert bug == 32.0 + 16 * 12


def test_headway_reads_occupied_drivable_cells_ten_metres_ahead_along_the_heading():
    maps = _maps()
    i, j = _cell(11.6, 0.1)  # inside the footprint moved 10 m forward (x in [9.398, 13.482])
    maps["occupancy"][:, :, i, j] = 1.0
    assert _run(_cost(), _pose(), maps)["headway"][0, 0, 0].item() == 1.0
    maps["drivable"][:, i, j] = 0.4  # below 0.5: not drivable, not a leading vehicle
    assert _run(_cost(), _pose(), maps)["headway"][0, 0, 0].item() == 0.0
    maps["drivable"][:, i, j] = 1.0
    # pointing along +y the box moves along +y, the reference's stays on the x axis
    assert _run(_cost(), _pose(yaw=math.pi / 2), maps)["headway"][0, 0, 0].item() == 0.0
    ref = _cost("reference_box_lookup=true", "box_offset=1.44")
    assert _run(ref, _pose(yaw=math.pi / 2), maps)["headway"][0, 0, 0].item() == 1.0


def test_lane_cost_is_one_minus_distance_squared_within_a_metre():
    maps = _maps()
    _, j = _cell(0.0, 0.75)
    maps["lane_divider"][:, :, j] = 0.9  # a divider along x through y = 0.75
    # the origin's cell has its centre at (0.25, 0.25): d = 0.5 -> 10 * (1 - 0.5)^2
    assert _run(_cost(), _pose(), maps)["lane"][0, 0, 0].item() == pytest.approx(2.5)
    assert _run(_cost(), _pose(y=-1.0), maps)["lane"][0, 0, 0].item() == 0.0  # 1.5 m away
    # the reference indexes from the cell centre: (0, 0) -> cell with centre (-0.25, -0.25), d = 1 m -> 0
    assert _run(_cost("reference_point_lookup=true"), _pose(), maps)["lane"][0, 0, 0].item() == 0.0
    maps["lane_divider"][:, :, j] = 0.5  # the reference's rule: a divider only above 0.5
    assert _run(_cost(), _pose(), maps)["lane"][0, 0, 0].item() == 0.0


def test_learned_cost_is_clipped_scaled_and_capped():
    maps = _maps()
    i, j = _cell(0.0, 0.0)
    for value, expected in ((0.5, 50.0), (-2.0, 0.0), (3.0, 100.0)):
        maps["cost_volume"][:, :, i, j] = value
        assert _run(_cost(), _pose(), maps)["learned"][0, 0, 0].item() == pytest.approx(expected)
    assert _run(_cost("term_cap=0", "learned_clip=2.0"), _pose(), maps)["learned"][0, 0, 0].item() == 200.0


def test_drivable_rule_counts_footprint_cells_below_one_half():
    maps = _maps()
    maps["drivable"][:] = 0.4
    assert _run(_cost("term_cap=0"), _pose(), maps)["drivable"][0, 0, 0].item() == 5 * 32.0
    maps["drivable"][:] = 0.5
    assert _run(_cost(), _pose(), maps)["drivable"][0, 0, 0].item() == 0.0


def test_off_the_grid_is_unknown_but_the_reference_reads_the_edge():
    maps = _maps(occ=1.0)
    maps["drivable"][:] = 0.0
    maps["cost_volume"][:] = 1.0
    far = _pose(x=40.0)
    out = _run(_cost(), far, maps)
    for k in ("safety", "drivable", "learned", "headway"):
        assert out[k][0, 0, 0].item() == 0.0, k
    ref = _run(_cost("reference_box_lookup=true", "reference_point_lookup=true"), far, maps)
    assert ref["learned"][0, 0, 0].item() == 100.0
    # step 2 stands still (v = 0): the 32 box cells all read the occupied edge row
    assert ref["safety"][0, 0, 1].item() == 32.0 and ref["drivable"][0, 0, 1].item() == 100.0


def test_comfort_by_hand():
    traj = torch.zeros(1, 1, 6, 3)
    traj[..., 0] = 2.0 * torch.arange(1, 7).float()  # 4 m/s along x
    traj[0, 0, 3:, 1] = 1.0  # a 1 m sidestep at step 4
    out = _run(_cost(), traj, _maps())
    # y velocity 0, 0, 0, 2, 0, 0 -> y acceleration up to 4 m/s^2 (dead-band 3); x acceleration 0;
    # speed 4, 4, 4, 2 sqrt(5), 4, 4 -> acceleration a = 4 sqrt(5) - 8 and -a -> jerk up to 2a / 0.5
    a = 4 * math.sqrt(5) - 8
    expected = 0.1 * ((4 - 3) ** 2 + (4 * a - 1) ** 2)
    assert out["comfort"].shape == (1, 1)
    assert out["comfort"].item() == pytest.approx(expected, rel=1e-5)
    # the first step is never penalised (the reference's accelerations start at the second step)
    jump = torch.zeros(1, 1, 6, 3)
    jump[..., 0] = 10.0 * torch.arange(1, 7).float()
    assert _run(_cost(), jump, _maps())["comfort"].item() == 0.0


def test_progress_rewards_the_furthest_x_and_the_target():
    traj = torch.zeros(1, 1, 6, 3)
    traj[..., 0] = torch.tensor([1.0, 2.0, 3.0, 4.0, 3.0, 2.5])
    traj[0, 0, -1, 1] = 1.0  # the end: (2.5, 1)
    assert _run(_cost(), traj, _maps())["progress"].item() == pytest.approx(-0.5 * 4.0)
    right, left = torch.tensor([[2.5, -3.0]]), torch.tensor([[2.5, 3.0]])
    # |end - target|^2 - max x: (0 + 4^2) - 4 and (0 + 2^2) - 4
    assert _run(_cost(), traj, _maps(), right)["progress"].item() == pytest.approx(0.5 * (16.0 - 4.0))
    assert _run(_cost(), traj, _maps(), left)["progress"].item() == pytest.approx(0.0)
    ref = _cost("reference_target=true")
    # the reference compares (y, x) of the end with (right, forward) = (3, 2.5) of the target: (1 - 3)^2 ...
    assert _run(ref, traj, _maps(), right)["progress"].item() == pytest.approx(0.5 * (4.0 - 4.0))
    # ... and only when the batch's reference coordinates sum to >= 0.5: (-3, 2.5) sums to -0.5
    assert _run(ref, traj, _maps(), left)["progress"].item() == pytest.approx(-2.0)


def test_options_are_validated():
    with pytest.raises(ConfigError, match="planning.cost_style"):
        load_config("tiny", ["planning.cost_style=grid"])
    with pytest.raises(ConfigError, match="planning.n_samples"):
        load_config("tiny", ["planning.sampler=reference", "planning.n_samples=301"])
    with pytest.raises(ConfigError, match="planning.gru_hidden.*must be 4"):
        load_config("tiny", ["planning.refiner=reference"])  # 16 channels / 8 x 1 x 2 flattened cells
    with pytest.raises(ConfigError, match="planning.loss_weights"):
        load_config("tiny", ["planning.loss_weights=[1.0]"])
