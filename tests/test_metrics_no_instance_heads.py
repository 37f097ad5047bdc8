"""A model without instance heads (the released ST-P3 planning checkpoint has none) is scored on IoU; its PQ is
undefined with the reason, instead of a KeyError."""

import math

import torch

from stp3.metrics.panoptic import PredictionMetrics


def test_prediction_metrics_without_instance_heads():
    n, X, Y = 2, 8, 8
    m = PredictionMetrics(n, 0, 0, True, use_pedestrian=False)
    gt = torch.zeros(1, 1 + n, X, Y, dtype=torch.long)
    gt[0, :, 2:4, 2:4] = 1  # one 2x2 vehicle in every frame
    logits = torch.zeros(1, 1 + n, 2, X, Y)
    logits[0, :, 1, 2:4, 2:4] = 5.0  # predicted exactly there
    m.update({"segmentation": logits}, {"segmentation": gt, "instance": gt.clone()})
    res = m.compute()
    assert res["iou"] == 100.0  # hand count: 4 cells of 4 in each of the 3 frames
    assert math.isnan(res["pq"]) and math.isnan(res["static_pq"])
    assert m.undefined_reasons()["pq"] == "the model has no instance heads"
