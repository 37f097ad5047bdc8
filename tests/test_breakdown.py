"""Planning breakdown by scenario and command (stp3/metrics/breakdown.py) on hand-made windows."""

from types import SimpleNamespace

import pytest
import torch

from stp3.geometry import BEVGrid
from stp3.metrics.breakdown import PlanningBreakdown, format_breakdown, parse_description, scenario_label
from stp3.metrics.planning import PlanningMetrics

GRID = BEVGrid((-10.0, 10.0, 1.0), (-10.0, 10.0, 1.0), (-10.0, 10.0, 20.0))
T = 2  # 0.5 s steps: the protocols' "1s" is step 2


def make_metric(protocol):
    return PlanningMetrics(GRID, T, 0.5, protocol)


def batch_of(windows):
    """windows: (scene, command, lateral offset of the plan (m), forward offset (m)). GT drives straight at 2 m/s
    along y = 0; every cell whose centre has y > 2 m is occupied by a vehicle at every step, so a plan 3 m to the
    left collides at every step and a plan on y = 0 never does (nor does the GT)."""
    B = len(windows)
    gt = torch.zeros(B, T, 3)
    gt[:, :, 0] = torch.tensor([1.0, 2.0])
    pred = gt.clone()
    for b, (_, _, dy, dx) in enumerate(windows):
        pred[b, :, 1] += dy
        pred[b, :, 0] += dx
    occ = torch.zeros(B, 1 + T, *GRID.size)
    ys = -10 + 0.5 + torch.arange(GRID.size[1])
    occ[..., ys > 2.0] = 1
    batch = {
        "scene": [w[0] for w in windows],
        "command": torch.tensor([w[1] for w in windows]),
        "gt_trajectory": gt,
        "gt_trajectory_mask": torch.ones(B, T, dtype=torch.bool),
        "segmentation": occ,
        "pedestrian": torch.zeros_like(occ),
    }
    return {"model": pred}, batch


def test_parse_description():
    assert parse_description("scenario=cut_in; event_t=8.50; synthetic cut_in drive, boston-seaport") == {
        "scenario": "cut_in",
        "event_t": "8.50",
    }
    assert scenario_label("Night, big street, bus stop, high speed") is None  # a real nuScenes description
    assert scenario_label("") is None and scenario_label(None) is None
    assert scenario_label("wait at intersection, peds; scenario=intersection_yield") == "intersection_yield"


@pytest.mark.parametrize("protocol", ["stp3", "uniad"])
def test_groups_by_scenario_and_command(protocol):
    labels = {"a": "lead_brake", "b": "lead_brake", "c": "random"}  # scene d has no label
    bd = PlanningBreakdown(make_metric, [protocol], ["model"], labels)
    # two batches: the groups accumulate across them
    for part in ([("a", 1, 3.0, 0.0), ("c", 0, 0.0, 0.0)], [("b", 1, 0.0, 1.0), ("d", 2, 3.0, 0.0)]):
        trajs, batch = batch_of(part)
        bd.update(trajs, batch, 0)
    res = bd.compute()
    expect = {  # group -> (windows, L2 at 1 s, box collision % at 1 s), by hand from the windows above
        ("scenario", "lead_brake"): (2, (3.0 + 1.0) / 2, 50.0),
        ("scenario", "random"): (1, 0.0, 0.0),
        ("scenario", "unlabelled"): (1, 3.0, 100.0),
        ("command", "FORWARD"): (2, 2.0, 50.0),
        ("command", "LEFT"): (1, 0.0, 0.0),
        ("command", "RIGHT"): (1, 3.0, 100.0),
    }
    assert {(k, n) for k, g in res.items() for n in g} == set(expect)
    for (kind, name), (n, l2, col) in expect.items():
        g = res[kind][name]
        r = g["planning"][protocol]["model"]
        assert g["windows"] == n and r["samples"] == n
        assert r["l2_1s"] == pytest.approx(l2)
        assert r["collision_box_1s"] == pytest.approx(col)
        assert r["gt_collision_box_steps"] == 0
    md = format_breakdown(res, {"model": "My model"})
    assert (
        f"### Planning by scenario, protocol `{protocol}`" in md
        and "| lead_brake | 2 | My model | 2.00 |" in md
    )
    assert "| RIGHT | 1 | My model | 3.00 | 100.00 |" in md


def test_no_labels_no_breakdown():
    ds = SimpleNamespace(
        scenes=[SimpleNamespace(attrs={"scene_name": "scene-0001", "description": "Rain, parked"})]
    )
    assert PlanningBreakdown.from_dataset(ds, make_metric, ["stp3"], ["model"]) is None
    assert format_breakdown(None) == ""
    ds.scenes.append(SimpleNamespace(attrs={"scene_name": "scene-0002", "scenario": "cut_in"}))
    bd = PlanningBreakdown.from_dataset(ds, make_metric, ["stp3"], ["model"])
    assert bd.scene_scenarios == {"scene-0002": "cut_in"}
