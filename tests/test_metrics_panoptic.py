"""FIERY's video panoptic quality on hand-built instance maps, and the prediction metrics with a Static baseline."""

import pytest
import torch

from stp3.metrics import PanopticQuality, PredictionMetrics


def _frames():
    """One sample, 3 frames of 6 x 8 cells; ground truth A (id 1) and B (id 2), four cells each."""
    gt = torch.zeros(1, 3, 6, 8, dtype=torch.long)
    pred = torch.zeros_like(gt)
    for t in range(3):
        gt[0, t, 0, 0:4] = 1  # A: row 0, cols 0..3
        gt[0, t, 3, 0:4] = 2  # B: row 3, cols 0..3
    # frame 0: A vs pred 1 covers 3 of 4 -> IoU 3/4; B vs pred 2 covers 4 + 2 extra -> IoU 4/6
    pred[0, 0, 0, 0:3] = 1
    pred[0, 0, 3, 0:6] = 2
    # frame 1: A exact as pred 1 (IoU 1); B exact but as pred 3 -> B was matched to 2 before: id switch
    pred[0, 1, 0, 0:4] = 1
    pred[0, 1, 3, 0:4] = 3
    # frame 2: pred 1 covers 2 of A + 2 cells outside -> IoU 2/6 < 0.5: A is a FN, pred 1 a FP;
    # B exact as pred 3 again (consistent with its last match) -> TP; pred 4 overlaps nothing -> FP
    pred[0, 2, 0, 2:6] = 1
    pred[0, 2, 3, 0:4] = 3
    pred[0, 2, 5, 6:8] = 4
    return pred, gt


def test_video_pq_with_temporally_inconsistent_match():
    pred, gt = _frames()
    m = PanopticQuality()
    m.update(pred, gt)
    iou_sum = 0.75 + 4 / 6 + 1.0 + 1.0
    tp, fp, fn = 4, 3, 2  # fp: switch + pred 1 (frame 2) + pred 4; fn: switch + A (frame 2)
    assert float(m.counter("tp")) == tp and float(m.counter("fp")) == fp and float(m.counter("fn")) == fn
    res = m.compute()
    assert res["pq"] == pytest.approx(100 * iou_sum / (tp + fp / 2 + fn / 2))
    assert res["sq"] == pytest.approx(100 * iou_sum / tp)
    assert res["rq"] == pytest.approx(100 * tp / (tp + fp / 2 + fn / 2))


def test_without_temporal_rule_the_switch_is_a_true_positive():
    pred, gt = _frames()
    m = PanopticQuality(temporally_consistent=False)
    m.update(pred, gt)
    iou_sum = 0.75 + 4 / 6 + 1.0 + 1.0 + 1.0
    assert m.compute()["pq"] == pytest.approx(100 * iou_sum / (5 + 2 / 2 + 1 / 2))


def test_id_memory_is_per_sample():
    # the same ids in a second sample with a different pairing are not a switch
    gt = torch.zeros(2, 1, 2, 2, dtype=torch.long)
    gt[:, 0, 0, :] = 1
    pred = torch.zeros_like(gt)
    pred[0, 0, 0, :] = 5
    pred[1, 0, 0, :] = 6
    m = PanopticQuality()
    m.update(pred, gt)
    assert m.compute() == {"pq": 100.0, "sq": 100.0, "rq": 100.0}


def _moving_square_world(n_future=2, step=4, X=20, Y=12):
    """A 3x3 vehicle moving +step cells along x per frame; frames = present + n_future. Returns outputs of a
    perfect model (exact centre Gaussian, offsets, flow) and the batch."""
    S = 1 + n_future
    ii, jj = torch.meshgrid(torch.arange(X).float(), torch.arange(Y).float(), indexing="ij")
    seg = torch.zeros(1, S, X, Y, dtype=torch.long)
    center = torch.zeros(1, S, 1, X, Y)
    offset = torch.zeros(1, S, 2, X, Y)
    for t in range(S):
        ci, cj = 2 + step * t, 5
        seg[0, t, ci - 1 : ci + 2, cj - 1 : cj + 2] = 1
        center[0, t, 0] = torch.exp(-((ii - ci) ** 2 + (jj - cj) ** 2) / 4)
        offset[0, t, 0], offset[0, t, 1] = ci - ii, cj - jj
    flow = torch.zeros(1, S, 2, X, Y)
    flow[:, :, 0] = step
    logits = torch.stack([1 - seg.float(), seg.float()], dim=2)
    outputs = {
        "segmentation": logits,
        "instance_center": center,
        "instance_offset": offset,
        "instance_flow": flow,
    }
    batch = {"segmentation": seg, "instance": seg.clone()}
    return outputs, batch


def test_prediction_metrics_perfect_model_and_static_baseline():
    outputs, batch = _moving_square_world()
    m = PredictionMetrics(n_future=2, output_present=0)
    m.update(outputs, batch)
    res = m.compute()
    assert res["iou"] == pytest.approx(100.0)
    assert (res["pq"], res["sq"], res["rq"]) == pytest.approx((100.0, 100.0, 100.0))
    # Static: the present square in all 3 frames; the future squares do not overlap it
    assert res["static_iou"] == pytest.approx(100 * 9 / (9 + 18 + 18))
    # frame 0 TP (IoU 1); frames 1, 2: one FP and one FN each
    assert res["static_pq"] == pytest.approx(100 * 1 / (1 + 1 + 1))
    assert res["static_sq"] == pytest.approx(100.0)
    assert res["static_rq"] == pytest.approx(100 / 3)
