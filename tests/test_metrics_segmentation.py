"""IoU and perception metrics against hand-computed counts."""

import math

import pytest
import torch

from stp3.errors import UserError
from stp3.metrics import BinaryIoU, PerceptionMetrics


def test_binary_iou_accumulates_pixels_over_batches():
    m = BinaryIoU()
    pred = torch.tensor([[1, 1, 0], [1, 0, 0]])
    target = torch.tensor([[1, 0, 0], [1, 1, 0]])
    m.update(pred, target)  # tp 2, fp 1, fn 1
    assert m.compute()["iou"] == pytest.approx(50.0)
    m.update(torch.tensor([1, 0, 0]), torch.tensor([1, 1, 1]))  # tp 1, fp 0, fn 2
    # dataset-level: (2 + 1) / (3 + 1 + 3), not the mean of the per-batch IoUs (50 and 33.3)
    assert m.compute()["iou"] == pytest.approx(100 * 3 / 7)


def test_binary_iou_valid_mask_and_undefined():
    m = BinaryIoU()
    assert math.isnan(m.compute()["iou"])
    pred = torch.tensor([1, 1, 0, 0])
    target = torch.tensor([1, 0, 1, 0])
    m.update(pred, target, valid=torch.tensor([True, False, True, True]))  # tp 1, fn 1, the fp is masked
    assert m.compute()["iou"] == pytest.approx(50.0)
    with pytest.raises(UserError):
        m.update(pred, target[:3])


def _logits(mask):
    """(..., X, Y) {0,1} -> (..., 2, X, Y) logits whose argmax is the mask."""
    m = mask.float()
    return torch.stack([1 - m, m], dim=-3)


def test_perception_metrics_present_frame_and_mean():
    X, Y = 2, 4
    B, S, R = 1, 3, 2  # present index 1
    veh_gt = torch.zeros(B, S, X, Y, dtype=torch.long)
    veh_gt[0, 1, 0, :2] = 1  # 2 cells
    veh_pred = torch.zeros(B, S, X, Y, dtype=torch.long)
    veh_pred[0, 1, 0, 1:3] = 1  # tp 1, fp 1, fn 1 -> 33.3 %
    veh_pred[0, 0] = 1  # past frame: must be ignored
    ped_gt = torch.zeros(B, S, X, Y, dtype=torch.long)
    ped_gt[0, 1, 1, 3] = 1
    ped_pred = ped_gt.clone()  # 100 %
    # layers in config order: lane_divider, drivable_area
    hd_gt = torch.zeros(B, 2, X, Y, dtype=torch.long)
    hd_gt[0, 0, 1, :] = 1  # lane: 4 cells
    hd_gt[0, 1] = 1  # drivable: 8 cells
    hd_pred = torch.zeros(B, 2, X, Y, dtype=torch.long)
    hd_pred[0, 0, 1, :2] = 1  # lane tp 2, fn 2 -> 50 %
    hd_pred[0, 1, 0, :] = 1  # drivable tp 4, fn 4 -> 50 %
    outputs = {
        "segmentation": _logits(veh_pred),
        "pedestrian": _logits(ped_pred),
        "hdmap": torch.cat([_logits(hd_pred[:, 0]), _logits(hd_pred[:, 1])], dim=1),
    }
    batch = {"segmentation": veh_gt, "pedestrian": ped_gt, "hdmap": hd_gt}
    m = PerceptionMetrics(["lane_divider", "drivable_area"], output_present=R - 1)
    m.update(outputs, batch)
    res = m.compute()
    assert res["vehicle"] == pytest.approx(100 / 3)
    assert res["pedestrian"] == pytest.approx(100.0)
    assert res["lane_divider"] == pytest.approx(50.0)
    assert res["drivable_area"] == pytest.approx(50.0)
    assert res["mean"] == pytest.approx((100 / 3 + 100 + 50 + 50) / 4)


def test_state_merge_and_load_equal_one_pass():
    a, b = BinaryIoU(), BinaryIoU()
    a.update(torch.tensor([1, 1]), torch.tensor([1, 0]))  # tp 1 fp 1
    b.update(torch.tensor([0, 1]), torch.tensor([1, 1]))  # tp 1 fn 1
    a.merge(b)
    assert a.compute()["iou"] == pytest.approx(100 * 2 / 4)
    c = BinaryIoU()
    c.load_state({k: v.clone() for k, v in a.state().items()})
    assert c.compute()["iou"] == pytest.approx(50.0)
    with pytest.raises(ValueError):
        c.load_state({"tp": torch.tensor(1.0)})
