"""Strict-JSON reports (undefined metrics are null plus a reason) and ST-P3 evaluate.py's IoU rows, on hand-made
cases."""

import json
import math

import pytest
import torch

from stp3.metrics import (
    PerceptionMetrics,
    PlanningMetrics,
    PredictionMetrics,
    SequenceIoU,
    dumps_strict,
    json_safe,
    null_undefined,
)


def strict_loads(text: str):
    """json.loads that rejects NaN / Infinity / -Infinity, as strict parsers (RFC 8259) do."""

    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def test_strict_parser_rejects_what_python_writes_by_default():
    with pytest.raises(ValueError, match="NaN"):
        strict_loads(json.dumps({"x": float("nan")}))
    assert strict_loads(
        dumps_strict({"x": float("nan"), "y": [1.0, float("inf")], "z": {"w": -float("inf")}})
    ) == {"x": None, "y": [1.0, None], "z": {"w": None}}


def test_undefined_metrics_are_null_with_the_metrics_reason():
    # nothing scored at all: every IoU is 0 / 0
    perc = PerceptionMetrics(["drivable_area", "lane_divider"], output_present=0)
    undefined = {}
    vals = null_undefined(perc.compute(), perc.undefined_reasons(), "perception", undefined)
    assert vals == {
        "drivable_area": None,
        "lane_divider": None,
        "vehicle": None,
        "pedestrian": None,
        "mean": None,
    }
    assert set(undefined) == {f"perception.{k}" for k in vals}
    assert "IoU = 0 / 0" in undefined["perception.vehicle"] and "reports 0" in undefined["perception.vehicle"]
    assert "reports 1" in undefined["perception.lane_divider"]
    # a defined value passes unchanged and gets no reason
    perc.child("vehicle").update(torch.tensor([True, False]), torch.tensor([True, True]))
    undefined = {}
    vals = null_undefined(perc.compute(), perc.undefined_reasons(), "perception", undefined)
    assert vals["vehicle"] == pytest.approx(50.0) and vals["mean"] == pytest.approx(50.0)
    assert "perception.vehicle" not in undefined and "perception.pedestrian" in undefined


def test_write_report_is_strict_json(tmp_path):
    """metrics.json of a report with undefined planning steps (the scene ended) parses with a strict parser; every
    null has a reason."""
    from stp3.evaluation import format_report, write_report
    from stp3.geometry import BEVGrid

    grid = BEVGrid((-10.0, 10.0, 1.0), (-10.0, 10.0, 1.0), (-10.0, 10.0, 20.0))
    m = PlanningMetrics(grid, 6, 0.5, "uniad")
    mask = torch.zeros(1, 6, dtype=torch.bool)
    mask[0, :2] = True  # only steps 1, 2 are valid: 2 s and 3 s are undefined
    m.update(torch.zeros(1, 6, 3), torch.zeros(1, 6, 3), mask, torch.zeros(1, 6, 20, 20))
    undefined = {}
    plan = null_undefined(
        m.compute() | {"per_step": m.per_step()}, m.undefined_reasons(), "planning.uniad.cv", undefined
    )
    perc = PerceptionMetrics([], output_present=0, use_pedestrian=False)
    report = {
        "split": "val",
        "cache": "c",
        "protocols": ["uniad"],
        "checkpoint": {"path": "x.pt", "stage": "planning", "step": 1, "config_hash": "h", "preset": "tiny"},
        "ego_mlp_checkpoint": None,
        "samples": {"evaluated": 1, "skipped": 0, "skipped_reasons": {}},
        "perception": null_undefined(perc.compute(), perc.undefined_reasons(), "perception", undefined),
        "prediction": None,
        "evaluate_py": {"vehicle_iou": float("nan"), "frames": 7.0},
        "planning": {"uniad": {"cv": plan}},
        "undefined": undefined,
    }
    path = write_report(report, tmp_path / "eval")
    data = strict_loads(path.read_text())
    assert data["planning"]["uniad"]["cv"]["l2_1s"] == 0.0
    assert (
        data["planning"]["uniad"]["cv"]["l2_2s"] is None and data["planning"]["uniad"]["cv"]["l2_3s"] is None
    )
    assert data["planning"]["uniad"]["cv"]["per_step"]["l2"] == [0.0, 0.0, None, None, None, None]
    why = data["undefined"]
    assert why["planning.uniad.cv.l2_3s"] == "no sample has a valid ground-truth step at 3 s"
    assert "steps without any valid ground-truth step" in why["planning.uniad.cv.per_step"]
    assert data["perception"]["vehicle"] is None and "perception.vehicle" in why
    # a NaN nobody explained is still written as null, with the generic reason
    assert (
        data["evaluate_py"]["vehicle_iou"] is None and why["evaluate_py.vehicle_iou"] == "not a finite number"
    )
    nulls = []  # every null in the file (list entries by the list's path) is explained by a reason on its path

    def walk(x, path):
        if isinstance(x, dict):
            for k, v in x.items():
                walk(v, f"{path}.{k}" if path else k)
        elif isinstance(x, list):
            nulls.extend([path] if any(v is None for v in x) else [])
        elif x is None:
            nulls.append(path)

    walk({k: v for k, v in data.items() if k not in ("prediction", "ego_mlp_checkpoint")}, "")
    assert nulls and all(any(n == k or n.startswith(k + ".") for k in why) for n in nulls), nulls
    md = (tmp_path / "eval" / "metrics.md").read_text()
    assert "Undefined" in md and "no sample has a valid ground-truth step at 3 s" in md
    assert format_report(data)  # the parsed report (None values) formats too


def test_json_safe_records_paths_of_unexplained_values():
    undefined = {"a.b": "known"}
    out = json_safe({"a": {"b": float("nan"), "c": 1.0}, "d": [float("nan")]}, undefined)
    assert out == {"a": {"b": None, "c": 1.0}, "d": [None]}
    assert undefined == {"a.b": "known", "d": "not a finite number"}


def _logits(mask):
    m = mask.float()
    return torch.stack([1 - m, m], dim=2)


def test_evaluate_py_iou_counts_present_and_every_output_future_frame():
    """ST-P3 evaluate.py: IoU over output frames n_present - 1 .. end against the labels, TP / FP / FN summed over
    frames and samples. Outputs: R = 2 (present = 1) + 2 future frames of 1 x 4 cells; labels have 2 frames more
    (the dataset's window is longer): those are not scored."""
    veh_gt = torch.zeros(1, 6, 1, 4, dtype=torch.long)
    veh_pred = torch.zeros(1, 4, 1, 4, dtype=torch.long)
    veh_gt[0, 0, 0, :] = 1  # a past frame: never scored
    veh_pred[0, 1, 0, :2] = 1
    veh_gt[0, 1, 0, :1] = 1  # present: TP 1, FP 1
    veh_pred[0, 2, 0, :1] = 1
    veh_gt[0, 2, 0, 1:3] = 1  # future 1: FP 1, FN 2
    veh_pred[0, 3, 0, :] = 1
    veh_gt[0, 3, 0, :] = 1  # future 2: TP 4
    veh_gt[0, 4:, 0, :] = 1  # beyond the outputs: not scored
    ped_gt = torch.zeros_like(veh_gt)
    ped_pred = torch.zeros_like(veh_pred)
    ped_gt[0, 3, 0, 0] = 1  # future 2: FN 1 -> IoU 0
    outputs = {"segmentation": _logits(veh_pred), "pedestrian": _logits(ped_pred)}
    batch = {"segmentation": veh_gt, "pedestrian": ped_gt}
    m = SequenceIoU(output_present=1)
    m.update(outputs, batch)
    res = m.compute()
    assert res["vehicle_iou"] == pytest.approx(100 * 5 / (5 + 2 + 2))
    assert res["pedestrian_iou"] == 0.0
    assert res["frames"] == 3.0  # present + 2 future
    # a perception checkpoint (outputs end at the present): the present frame only, as evaluate.py with
    # N_FUTURE_FRAMES = 0
    p = SequenceIoU(output_present=1)
    p.update({k: v[:, :2] for k, v in outputs.items()}, batch)
    assert p.compute()["vehicle_iou"] == pytest.approx(50.0) and p.compute()["frames"] == 1.0


def test_future_pedestrian_iou_on_the_prediction_frames():
    """PredictionMetrics' pedestrian IoU: the present and n_future frames after it (the frames of its vehicle
    IoU), pixels summed."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_metrics_panoptic import _moving_square_world

    outputs, batch = _moving_square_world()  # present + 2 future frames, 20 x 12
    ped = torch.zeros(1, 3, 20, 12, dtype=torch.long)
    ped[0, :, 10, 10] = 1  # one pedestrian cell per frame
    pred = ped.clone()
    pred[0, 2, 10, 11] = 1  # frame 2: one false positive
    pred[0, 1, 10, 10] = 0  # frame 1: one miss
    outputs["pedestrian"] = _logits(pred)
    batch["pedestrian"] = ped
    m = PredictionMetrics(n_future=2, output_present=0, use_pedestrian=True)
    m.update(outputs, batch)
    res = m.compute()
    assert res["pedestrian_iou"] == pytest.approx(100 * 2 / (2 + 1 + 1))
    assert res["iou"] == pytest.approx(100.0)
    assert "pedestrian_iou" not in PredictionMetrics(n_future=2, output_present=0).compute()
    assert math.isnan(
        PredictionMetrics(n_future=2, output_present=0, use_pedestrian=True).compute()["pedestrian_iou"]
    )
