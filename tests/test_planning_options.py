"""Planner options of the paper / paper-reference presets: loss formulations and weights, what the costs read in
training, the reference refiner's frame, the reference sampler's set, the checkpoint name map."""

import math

import pytest
import torch

from stp3.compat.planning_map import OUR_PREFIX, planning_reference_constants, planning_reference_map
from stp3.config import ConfigError, load_config
from stp3.models.planning import Planner, ReferenceRefiner, planning_loss
from stp3.models.planning.inputs import adjust_planner_inputs
from stp3.models.planning.planner import hold_last_valid
from stp3.models.planning.sampler import draw_reference_draws, reference_trajectory_set

TRAJ = torch.tensor(
    [[[[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], [[1.0, 1.0, 0.0], [2.0, 2.0, 0.0]]]]
)  # (1, 2, 2, 3)
GT = torch.tensor([[[1.0, 0.0, 0.0], [2.5, 0.0, 0.0]]])


def _outputs(refined):
    return {
        "trajectories": TRAJ,
        "refined_trajectory": torch.tensor(refined),
        "cost_steps": torch.tensor([[[1.0, 2.0], [0.5, 0.5]]]),
        "cost_trajectory": torch.tensor([[1.0, 3.0]]),
        "expert_cost_steps": torch.tensor([[2.0, 1.0]]),
        "expert_cost_trajectory": torch.tensor([2.0]),
    }


def test_loss_weights_scale_the_lateral_error():
    refined = [[[1.0, 0.5, 0.0], [2.5, 0.0, 0.0]]]  # lateral error 0.5 at step 1: smooth L1 0.125
    out = _outputs(refined)
    assert planning_loss(out, GT, None)["planning_l1"].item() == pytest.approx(0.125 / 2)
    assert planning_loss(out, GT, None, (1.0, 10.0))["planning_l1"].item() == pytest.approx(1.25 / 2)
    assert planning_loss(out, GT, None, (10.0, 1.0))["planning_l1"].item() == pytest.approx(0.125 / 2)


def test_reference_margin_by_hand():
    out = _outputs(GT.tolist())
    # tau_0: relu(2 - 1) + relu(1 - 2) = 1; f_c 2 - 1 = 1; mean squared L2 (0 + 0.25) / 2 -> 2.125
    # tau_1: relu(2 - 0.5) + relu(1 - 0.5) = 2; f_c 2 - 3 = -1; ((0 + 1) + (0.25 + 4)) / 2 = 2.625 -> 3.625
    loss = planning_loss(out, GT, None, (1.0, 10.0), "reference")
    assert loss["planning_margin"].item() == pytest.approx(0.5 * 3.625)
    assert loss["planning_l1"].item() == 0.0
    # the toolkit formulation on the same costs: relu(3 + 2 - (3 + 1) + 0.5) = 1.5, relu(5 - 4 + 3.5) = 4.5
    assert planning_loss(out, GT, None)["planning_margin"].item() == pytest.approx(4.5)
    # masked second step: tau_1: relu(2 - 0.5) + (2 - 3) + 1 / 1 = 1.5, tau_0: 1 + 1 + 0 = 2
    mask = torch.tensor([[True, False]])
    assert planning_loss(out, GT, mask, (1.0, 1.0), "reference")["planning_margin"].item() == pytest.approx(
        1.0
    )
    # reference smooth L1: mean over valid steps and over x, y
    out = _outputs([[[1.0, 0.5, 0.0], [2.5, 0.0, 0.0]]])
    assert planning_loss(out, GT, None, (1.0, 10.0), "reference")["planning_l1"].item() == pytest.approx(
        1.25 / 4
    )


def test_expert_is_held_at_its_last_valid_pose():
    gt = torch.tensor([[[1.0, 0.1, 0.2], [2.0, 0.3, 0.4], [0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]] * 3])
    mask = torch.tensor([[True, True, False], [False, False, False]])
    held = hold_last_valid(gt, mask)
    assert held[0, 2].tolist() == pytest.approx([2.0, 0.3, 0.4])
    assert torch.equal(held[0, :2], gt[0, :2]) and torch.equal(held[1], torch.zeros(3, 3))


def _net_outputs(cfg, B=1):
    R, T = cfg.time.receptive_field, cfg.planning.horizon
    X, Y = cfg.bev_size
    seg = torch.zeros(B, R + T, 2, X, Y)
    seg[:, R, 1, 3, 4] = 1.0  # vehicle at (3, 4) in the first future frame
    seg[:, R, 1, 5, 5] = 0.0  # a tie: argmax picks background, as torch's and the reference's argmax do
    ped = torch.zeros(B, R + T, 2, X, Y)
    ped[:, R + 1, 1, 7, 7] = 2.0
    return {"segmentation": seg, "pedestrian": ped}


def test_binary_occupancy_and_ground_truth_maps_in_training():
    cfg = load_config("tiny", ["planning.occupancy_input=binary"])
    R, T = cfg.time.receptive_field, cfg.planning.horizon
    X, Y = cfg.bev_size
    soft = {
        "occupancy": torch.full((1, T, X, Y), 0.3),
        "drivable": torch.full((1, X, Y), 0.7),
        "lane_divider": torch.full((1, X, Y), 0.2),
        "front_feature": torch.randn(1, 4, 2, 2, requires_grad=True),
    }
    out = _net_outputs(cfg)
    batch = {
        "segmentation": torch.zeros(1, R + T, X, Y, dtype=torch.long),
        "pedestrian": torch.zeros(1, R + T, X, Y, dtype=torch.long),
        "hdmap": torch.zeros(1, 2, X, Y, dtype=torch.long),
    }
    batch["segmentation"][0, R + 2, 9, 9] = 1
    batch["pedestrian"][0, R - 1, 1, 1] = 1  # the present frame: not a future frame the costs read
    batch["hdmap"][0, cfg.data.hdmap_layers.index("drivable_area"), :5] = 1
    ev = adjust_planner_inputs(soft, out, batch, cfg, training=False)
    assert (
        ev["occupancy"].sum() == 2 and ev["occupancy"][0, 0, 3, 4] == 1 and ev["occupancy"][0, 1, 7, 7] == 1
    )
    assert torch.equal(
        ev["drivable"], soft["drivable"]
    )  # the map stays a probability (the costs threshold it)
    gt = load_config("tiny", ["planning.occupancy_input=binary", "planning.train_costs_from=gt"])
    tr = adjust_planner_inputs(soft, out, batch, gt, training=True)
    assert tr["occupancy"].sum() == 1 and tr["occupancy"][0, 2, 9, 9] == 1
    assert tr["drivable"].sum() == 5 * Y and tr["lane_divider"].sum() == 0
    assert tr["front_feature"].requires_grad
    pred = load_config("tiny", ["planning.detach_front_feature=true"])  # train_costs_from: predicted (paper)
    tr = adjust_planner_inputs(soft, out, batch, pred, training=True)
    assert torch.equal(tr["occupancy"], soft["occupancy"]) and not tr["front_feature"].requires_grad
    assert torch.equal(
        adjust_planner_inputs(soft, out, batch, cfg, training=True)["occupancy"], ev["occupancy"]
    )


def test_reference_refiner_works_in_the_reference_axes():
    cfg = load_config("tiny", ["planning.refiner=reference", "planning.gru_hidden=4"])
    ref = ReferenceRefiner(cfg).eval()
    with torch.no_grad():
        ref.decoder[2].weight.zero_()
        ref.decoder[2].bias.copy_(torch.tensor([1.0, 2.0]))  # (1 m right, 2 m forward)
    T = cfg.planning.horizon
    sel = torch.zeros(2, T, 3)
    out = ref(torch.randn(2, 16, 8, 16), sel, torch.zeros(2, 2))
    assert out[..., :2].tolist() == [[[2.0, -1.0]] * T] * 2  # ours: 2 m forward, 1 m to the right
    # the GRU reads (previous point, selected point, target) in its axes: a target 3 m left is (-3, 0) there
    seen = []
    ref.gru.register_forward_hook(lambda m, i, o: seen.append(i[0]))
    ref(torch.randn(1, 16, 8, 16), sel[:1], torch.tensor([[0.0, 3.0]]))
    assert seen[0][0].tolist() == [0.0, 0.0, 0.0, 0.0, -3.0, 0.0]
    assert seen[1][0, :2].tolist() == [1.0, 2.0]  # the previous output, absolute


@pytest.mark.parametrize("kappa", [0.0, 0.05, -0.05])
def test_reference_sampler_set_is_ordered_and_grouped_in_thirds(kappa):
    draws = draw_reference_draws(300, torch.Generator().manual_seed(0))
    s = torch.from_numpy(reference_trajectory_set(5.0, kappa, draws, 6, 0.5))
    assert s.shape == (300, 6, 3)
    final_y = s[:, -1, 1]
    assert torch.all(final_y[:-1] >= final_y[1:])  # leftmost first
    # 60 straight lines (y = 0, yaw 0) with L = v t + a t^2 / 2 along x
    lines = (s[..., 1] == 0).all(-1) & (s[..., 2] == 0).all(-1)
    assert lines.sum() >= 60
    cfg = load_config("tiny", ["planning.sampler=reference"])
    p = Planner(cfg).eval()
    X, Y = cfg.bev_size
    H, W = cfg.feature_size
    out = p(
        torch.zeros(1, 6, X, Y),
        torch.ones(1, X, Y),
        torch.zeros(1, X, Y),
        torch.zeros(1, 6, X, Y),
        torch.tensor([5.0]),
        torch.tensor([kappa]),
        torch.tensor([2]),
        torch.zeros(1, 16, H, W),
    )
    k32 = float(torch.tensor(kappa))  # the batch's curvature is float32
    full = torch.from_numpy(reference_trajectory_set(5.0, k32, p.reference_draws, 6, 0.5)).float()
    assert torch.equal(out["trajectories"][0], full[200:])  # RIGHT = the last third


def test_planning_map_covers_our_parameters_and_the_reference_names():
    cfg = load_config("paper-reference")
    mapping = planning_reference_map(cfg)
    ours = {OUR_PREFIX + k for k in Planner(cfg).state_dict()}
    assert sorted(mapping.values()) == sorted(ours)  # every parameter and buffer set, each once
    # names as the reference's state dict spells them (Bottleneck: layers.* / projection.*, GRU, decoder)
    for name in (
        "planning.reduce_channel.0.layers.conv_down_project.weight",
        "planning.reduce_channel.0.layers.abn_down_project.0.running_var",
        "planning.reduce_channel.2.layers.conv.weight",
        "planning.reduce_channel.3.projection.conv_skip_proj.weight",
        "planning.reduce_channel.1.projection.bn_skip_proj.num_batches_tracked",
        "planning.GRU.weight_hh",
        "planning.decoder.2.bias",
    ):
        assert name in mapping, name
    assert len(mapping) == 4 * (3 + 3 * 5 + 1 + 5) + 4 + 4
    consts = planning_reference_constants(cfg)
    assert consts["planning.cost_function.rulecost.bx"].tolist() == [-49.75, -49.75]
    assert not set(consts) & set(mapping)
    with pytest.raises(ConfigError, match="planning.refiner"):
        planning_reference_map(load_config("paper"))


def test_paper_and_paper_reference_presets():
    paper, ref = load_config("paper"), load_config("paper-reference")
    assert paper.planning.cost_style == "cells" and paper.planning.train_costs_from == "predicted"
    assert ref.planning.train_costs_from == "gt"
    assert paper.planning.loss_weights == [1.0, 10.0]
    c = paper.planning.cell_cost
    assert (c.lane, c.drivable, c.learned, c.term_cap, c.comfort_deadbands) == (
        10.0,
        5.0,
        100.0,
        100.0,
        [3.0, 3.0, 1.0],
    )
    assert not (
        c.lambda_cells_as_metres or c.reference_box_lookup or c.reference_point_lookup or c.reference_target
    )
    rc = ref.planning.cell_cost
    assert (
        rc.lambda_cells_as_metres
        and rc.reference_box_lookup
        and rc.reference_point_lookup
        and rc.reference_target
    )
    assert (ref.planning.sampler, ref.planning.refiner, rc.box_offset) == ("reference", "reference", 0.5)
    assert math.isclose(ref.planning.gru_hidden, 256)


def test_configs_saved_before_the_cost_styles_keep_their_planner():
    from stp3.config import config_from_dict, config_to_dict

    data = config_to_dict(load_config("tiny"))
    for key in ("cost_style", "cell_cost", "train_costs_from", "loss_weights", "sampler", "refiner"):
        del data["planning"][key]
    old = config_from_dict(data)
    assert (old.planning.cost_style, old.planning.train_costs_from, old.planning.loss_weights) == (
        "area",
        "predicted",
        [1.0, 1.0],
    )
    assert config_from_dict(config_to_dict(load_config("tiny"))).planning.cost_style == "cells"
