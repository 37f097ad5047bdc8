"""Loss terms on hand-made cases: top-k CE, class weights, discount, ignore index, depth, uncertainty total."""

import math

import pytest
import torch

from stp3.config import load_config
from stp3.losses import (
    STP3Loss,
    depth_cross_entropy,
    frame_weights,
    masked_l1,
    topk_cross_entropy,
    weighted_l2,
)

LN2 = math.log(2.0)


def test_topk_cross_entropy_hand_computed():
    # 4 pixels, logits 0 everywhere -> per-pixel CE ln2 times the class weight of the target
    logits = torch.zeros(1, 1, 2, 2, 2)
    target = torch.tensor([[[[1, 0], [0, 0]]]])
    # weights [1, 2]: losses 2 ln2, ln2, ln2, ln2; top 50 % = 2 pixels: (2 ln2 + ln2) / 2
    loss = topk_cross_entropy(logits, target, torch.tensor([1.0, 2.0]), 0.5)
    assert math.isclose(loss.item(), 1.5 * LN2, rel_tol=1e-6)
    # a confident correct pixel drops out of the top k: p = sigmoid(4) for the target class
    logits2 = torch.zeros(1, 1, 2, 2, 2)
    logits2[0, 0, 1, 0, 0] = 4.0
    loss2 = topk_cross_entropy(logits2, target, torch.tensor([1.0, 2.0]), 0.5)
    assert math.isclose(loss2.item(), LN2, rel_tol=1e-6)
    # top 25 % of 4 pixels = the single worst one
    assert math.isclose(
        topk_cross_entropy(logits, target, torch.tensor([1.0, 2.0]), 0.25).item(), 2 * LN2, rel_tol=1e-6
    )


def test_topk_future_discount():
    # R = 3 (present index 2), 2 future frames: weights 1, 1, 1, .95, .95^2; every pixel loses ln2
    w = frame_weights(5, 2, 0.95)
    assert torch.allclose(w, torch.tensor([1, 1, 1, 0.95, 0.9025]))
    logits = torch.zeros(2, 5, 2, 4, 4)
    target = torch.zeros(2, 5, 4, 4, dtype=torch.long)
    loss = topk_cross_entropy(logits, target, None, 0.25, w)
    assert math.isclose(loss.item(), LN2 * (3 + 0.95 + 0.9025) / 5, rel_tol=1e-6)


def test_masked_l1_ignores_ignore_index_and_discounts():
    pred = torch.zeros(1, 4, 2, 2, 2)
    target = torch.full((1, 4, 2, 2, 2), 255.0)
    target[0, 0, :, 0, 0] = 3.0  # 2 valid elements at a present-or-past frame, error 3
    target[0, 3, 0, 1, 1] = -1.0  # 1 valid element in the first future frame (weight .5), error 1
    w = frame_weights(4, 2, 0.5)
    loss = masked_l1(pred, target, 255.0, w)
    assert math.isclose(loss.item(), (3 + 3 + 0.5 * 1) / 3, rel_tol=1e-6)
    assert masked_l1(pred, torch.full_like(target, 255.0), 255.0, w).item() == 0.0


def test_weighted_l2():
    pred = torch.full((1, 2, 1, 2, 2), 0.5)
    target = torch.zeros(1, 2, 1, 2, 2)
    w = torch.tensor([1.0, 0.5])
    assert math.isclose(weighted_l2(pred, target, w).item(), 0.25 * 0.75, rel_tol=1e-6)


def test_depth_cross_entropy_ignores_pixels_without_depth():
    D = 8
    logits = torch.zeros(1, 1, 1, D, 2, 2)
    logits[0, 0, 0, 3, 0, 0] = 10.0
    target = torch.full((1, 1, 1, 2, 2), 255, dtype=torch.long)
    assert depth_cross_entropy(logits, target, 255).item() == 0.0
    target[0, 0, 0, 1, 1] = 2  # uniform logits there: ln D
    target[0, 0, 0, 0, 0] = 3  # confident and right: ~0
    expected = (math.log(D) + (-torch.log_softmax(logits[0, 0, 0, :, 0, 0], 0)[3]).item()) / 2
    assert math.isclose(depth_cross_entropy(logits, target, 255).item(), expected, rel_tol=1e-5)


def _outputs_and_batch(cfg, S, B=1, X=8, Y=8):
    L = len(cfg.data.hdmap_layers)
    outputs = {
        "segmentation": torch.zeros(B, S, 2, X, Y),
        "pedestrian": torch.zeros(B, S, 2, X, Y),
        "hdmap": torch.zeros(B, 2 * L, X, Y),
        "instance_center": torch.full((B, S, 1, X, Y), 0.5),
        "instance_offset": torch.zeros(B, S, 2, X, Y),
        "instance_flow": torch.zeros(B, S, 2, X, Y),
        "depth": torch.zeros(B, 3, 1, 4, 2, 2),
    }
    Sb = S + 2  # the dataset window may be longer than the outputs: cut to S'
    batch = {
        "segmentation": torch.zeros(B, Sb, X, Y, dtype=torch.long),
        "pedestrian": torch.zeros(B, Sb, X, Y, dtype=torch.long),
        "hdmap": torch.zeros(B, L, X, Y, dtype=torch.long),
        "centerness": torch.zeros(B, Sb, 1, X, Y),
        "offset": torch.full((B, Sb, 2, X, Y), 255.0),
        "flow": torch.full((B, Sb, 2, X, Y), 255.0),
        "depth": torch.full((B, 3, 1, 2, 2), 255, dtype=torch.long),
    }
    batch["depth"][0, 0, 0, 0, 0] = 1
    return outputs, batch


def test_stp3_loss_terms_and_uncertainty_total():
    cfg = load_config("tiny", ["data.hdmap_layers=[lane_divider,drivable_area]"])
    loss = STP3Loss(cfg, "perception")
    outputs, batch = _outputs_and_batch(cfg, S=3)
    batch["hdmap"][0, 1, :4] = 1  # half the drivable area: weights [1, 1], uniform logits -> ln2 anyway
    terms = loss(outputs, batch)
    assert set(terms) == {
        "segmentation",
        "pedestrian",
        "hdmap_lane_divider",
        "hdmap_drivable_area",
        "instance_center",
        "instance_offset",
        "instance_flow",
        "depth",
        "total",
    }
    for k in ("segmentation", "pedestrian", "hdmap_lane_divider", "hdmap_drivable_area"):
        assert math.isclose(terms[k].item(), LN2, rel_tol=1e-6), k
    assert math.isclose(terms["instance_center"].item(), 0.25, rel_tol=1e-6)
    assert terms["instance_offset"].item() == 0.0 and terms["instance_flow"].item() == 0.0
    assert math.isclose(terms["depth"].item(), math.log(4), rel_tol=1e-6)
    # s = 0: total = 0.5 sum(L) + depth weight * depth
    expected = 0.5 * (4 * LN2 + 0.25) + cfg.depth.loss_weight * math.log(4)
    assert math.isclose(terms["total"].item(), expected, rel_tol=1e-6)
    # s = ln 2 on segmentation: 0.5 exp(-s) L + 0.5 s = 0.25 ln2 + 0.5 ln2 instead of 0.5 ln2
    with torch.no_grad():
        loss.log_variance["segmentation"].fill_(LN2)
    t2 = loss(outputs, batch)["total"].item()
    assert math.isclose(t2, expected - 0.5 * LN2 + 0.75 * LN2, rel_tol=1e-6)
    # the learnable weights get gradients
    loss(outputs, batch)["total"].backward()
    assert all(p.grad is not None for p in loss.parameters())


def test_drivable_area_is_plain_ce_and_lanes_topk():
    cfg = load_config(
        "tiny", ["data.hdmap_layers=[lane_divider,drivable_area]", "semantic.hdmap_weights=[1,1]"]
    )
    loss = STP3Loss(cfg, "perception")
    outputs, batch = _outputs_and_batch(cfg, S=3)
    # one badly wrong pixel (loss ~ 10) among 64 correct-ish ones in both layers
    outputs["hdmap"][0, 1, 0, 0] = 10.0  # lane: class 1 logit high where the target is 0
    outputs["hdmap"][0, 3, 0, 0] = 10.0  # drivable: same
    terms = loss(outputs, batch)
    bad = -torch.log_softmax(torch.tensor([0.0, 10.0]), 0)[0].item()
    # lane: top 25 % = 16 pixels: (bad + 15 ln2) / 16; drivable: mean over 64 pixels
    assert math.isclose(terms["hdmap_lane_divider"].item(), (bad + 15 * LN2) / 16, rel_tol=1e-5)
    assert math.isclose(terms["hdmap_drivable_area"].item(), (bad + 63 * LN2) / 64, rel_tol=1e-5)


def test_hdmap_layer_weights_and_top_k_are_the_references():
    """lane_divider: class weights [1, 5] on its hardest 25 % of pixels; drivable_area: [1, 1] on every pixel
    (ST-P3 stp3/config.py SEMANTIC_SEG.HDMAP), the weighted per-pixel losses averaged as in its HDmapLoss."""
    cfg = load_config("paper")
    assert {k: (list(v.weights), v.top_k_ratio) for k, v in cfg.semantic.hdmap.items()} == {
        "lane_divider": ([1.0, 5.0], 0.25),
        "drivable_area": ([1.0, 1.0], 1.0),
    }
    cfg = load_config("tiny", ["data.hdmap_layers=[lane_divider,drivable_area]"])
    loss = STP3Loss(cfg, "perception")
    outputs, batch = _outputs_and_batch(cfg, S=3)  # 8 x 8 cells, uniform logits: ln2 per pixel before weights
    batch["hdmap"][0, 0, 0, :2] = 1  # 2 lane pixels: 5 ln2 each; the top 16 are these 2 and 14 others (ln2)
    batch["hdmap"][0, 1, 0, :4] = 1  # 4 drivable pixels: weight 1, mean over all 64 -> ln2
    terms = loss(outputs, batch)
    assert math.isclose(terms["hdmap_lane_divider"].item(), (2 * 5 + 14) * LN2 / 16, rel_tol=1e-6)
    assert math.isclose(terms["hdmap_drivable_area"].item(), LN2, rel_tol=1e-6)
    # weights [1, 3] on drivable: the mean of the weighted losses (4 * 3 + 60) ln2 / 64, not F.cross_entropy's
    # weight-normalized mean (which would stay ln2)
    cfg = load_config(
        "tiny",
        ["data.hdmap_layers=[lane_divider,drivable_area]", "semantic.hdmap.drivable_area.weights=[1,3]"],
    )
    terms = STP3Loss(cfg, "perception")(outputs, batch)
    assert math.isclose(terms["hdmap_drivable_area"].item(), (4 * 3 + 60) * LN2 / 64, rel_tol=1e-6)


def test_unlisted_hdmap_layer_uses_the_fallback_weights():
    cfg = load_config("tiny", ["data.hdmap_layers=[ped_crossing]", "semantic.hdmap_weights=[1,2]"])
    loss = STP3Loss(cfg, "perception")
    outputs, batch = _outputs_and_batch(cfg, S=3)
    batch["hdmap"][0, 0, 0, :1] = 1  # one pixel 2 ln2, top 16 (top_k_ratio 0.25): (2 + 15) ln2 / 16
    assert math.isclose(loss(outputs, batch)["hdmap_ped_crossing"].item(), 17 * LN2 / 16, rel_tol=1e-6)


def test_bad_hdmap_loss_config_is_one_clear_error():
    from stp3.config import ConfigError

    with pytest.raises(ConfigError, match="semantic.hdmap.lane_divider.top_k_ratio"):
        load_config("tiny", ["semantic.hdmap.lane_divider.top_k_ratio=0"])
    with pytest.raises(ConfigError, match="semantic.hdmap.lane_divider.weights"):
        load_config("tiny", ["semantic.hdmap.lane_divider.weights=[1,2,3]"])


def test_an_override_may_add_a_map_layer_entry_but_typos_are_errors():
    from stp3.config import ConfigError

    cfg = load_config(
        "tiny", ["data.hdmap_layers=[ped_crossing]", "semantic.hdmap.ped_crossing.weights=[1,3]"]
    )
    assert list(cfg.semantic.hdmap["ped_crossing"].weights) == [1.0, 3.0]
    assert cfg.semantic.hdmap["ped_crossing"].top_k_ratio == 1.0  # the entry's default: every pixel
    loss = STP3Loss(cfg, "perception")
    outputs, batch = _outputs_and_batch(cfg, S=3)
    batch["hdmap"][0, 0, 0, :1] = 1  # one pixel 3 ln2, 63 pixels ln2, mean over all 64
    assert math.isclose(loss(outputs, batch)["hdmap_ped_crossing"].item(), 66 * LN2 / 64, rel_tol=1e-6)
    with pytest.raises(ConfigError, match="wieghts"):
        load_config("tiny", ["semantic.hdmap.lane_divider.wieghts=[1,3]"])
