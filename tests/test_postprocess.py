"""Instances from centre NMS + offsets, linked over time by the flow, on synthetic blobs with exact offsets."""

import torch

from stp3.postprocess import (
    find_instance_centers,
    instance_segmentation,
    make_temporally_consistent,
    predict_instances,
)

X, Y = 24, 20


def _frame(objects):
    """objects: list of (ci, cj, half_i, half_j, peak). Returns centerness (1, X, Y), offset (2, X, Y),
    foreground (X, Y) and the list of boolean masks, one per object."""
    ii, jj = torch.meshgrid(torch.arange(X).float(), torch.arange(Y).float(), indexing="ij")
    center = torch.zeros(X, Y)
    offset = torch.zeros(2, X, Y)
    masks = []
    for ci, cj, hi, hj, peak in objects:
        m = ((ii - ci).abs() <= hi) & ((jj - cj).abs() <= hj)
        center = torch.maximum(center, peak * torch.exp(-((ii - ci) ** 2 + (jj - cj) ** 2) / 9))
        offset[0][m] = ci - ii[m]
        offset[1][m] = cj - jj[m]
        masks.append(m)
    fg = torch.stack(masks).any(0)
    return center[None], offset, fg, masks


def test_centres_by_nms_highest_score_first():
    center, _, _, _ = _frame([(5, 5, 2, 2, 0.8), (15, 12, 3, 2, 1.0)])
    assert find_instance_centers(center[0]).tolist() == [[15, 12], [5, 5]]
    assert find_instance_centers(center[0], threshold=0.9).tolist() == [[15, 12]]


def test_two_blobs_with_exact_offsets_give_their_pixels():
    center, offset, fg, (a, b) = _frame([(5, 5, 2, 2, 0.8), (15, 12, 3, 2, 1.0)])
    inst = instance_segmentation(center[None, None], offset[None, None], fg[None, None])[0, 0]
    assert torch.equal(inst == 1, b)  # the higher peak is id 1
    assert torch.equal(inst == 2, a)
    assert int(inst.max()) == 2


def test_linked_across_frames_by_exact_flow():
    move_a, move_b = (2, 1), (-1, 2)
    f0 = _frame([(5, 5, 2, 2, 1.0), (15, 12, 3, 2, 0.8)])  # frame 0: A is id 1, B id 2
    # frame 1: both moved; B now has the higher peak so per-frame ids are swapped; C appears
    f1 = _frame(
        [
            (5 + move_a[0], 5 + move_a[1], 2, 2, 0.7),
            (15 + move_b[0], 12 + move_b[1], 3, 2, 0.9),
            (20, 3, 1, 1, 0.5),
        ]
    )
    center = torch.stack([f0[0], f1[0]])[None]
    offset = torch.stack([f0[1], f1[1]])[None]
    fg = torch.stack([f0[2], f1[2]])[None]
    flow = torch.zeros(1, 2, 2, X, Y)
    a0, b0 = f0[3]
    flow[0, 0, 0][a0], flow[0, 0, 1][a0] = move_a
    flow[0, 0, 0][b0], flow[0, 0, 1][b0] = move_b
    per_frame = instance_segmentation(center, offset, fg)
    a1, b1, c1 = f1[3]
    assert torch.equal(per_frame[0, 1] == 1, b1)  # not consistent yet
    linked = make_temporally_consistent(per_frame, flow)
    assert torch.equal(linked[0, 0] == 1, a0) and torch.equal(linked[0, 0] == 2, b0)
    assert torch.equal(linked[0, 1] == 1, a1)
    assert torch.equal(linked[0, 1] == 2, b1)
    assert torch.equal(linked[0, 1] == 3, c1)  # unmatched: a fresh id
    # a flow that sends A to (1, 5), sqrt(37) cells from its new centre (threshold 3), breaks A's match only
    bad = flow.clone()
    bad[0, 0, 0][a0] = -4.0
    relinked = make_temporally_consistent(per_frame, bad)
    assert torch.equal(relinked[0, 1] == 2, b1)
    assert not bool((relinked[0, 1][a1] == 1).any())


def test_predict_instances_from_model_outputs():
    f0 = _frame([(5, 5, 2, 2, 1.0)])
    f1 = _frame([(7, 6, 2, 2, 1.0)])
    seg = torch.stack([f0[2], f1[2]]).float()
    outputs = {
        "segmentation": torch.stack([1 - seg, seg], dim=1)[None],  # (1, 2, 2, X, Y)
        "instance_center": torch.stack([f0[0], f1[0]])[None],
        "instance_offset": torch.stack([f0[1], f1[1]])[None],
        "instance_flow": torch.zeros(1, 2, 2, X, Y),
    }
    inst = predict_instances(outputs)
    assert inst.shape == (1, 2, X, Y)
    assert torch.equal(inst[0, 0] == 1, f0[3][0]) and torch.equal(inst[0, 1] == 1, f1[3][0])
    assert predict_instances(outputs, start=1).shape == (1, 1, X, Y)
