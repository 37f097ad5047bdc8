"""The STP3 network: shapes per stage, parameter names across stages, gradients, determinism, encoder weights."""

import math

import numpy as np
import pytest
import torch

from stp3.config import load_config
from stp3.errors import UserError
from stp3.geometry import pose_matrix, pose_vec_to_matrix, yaw_quaternion
from stp3.losses import STP3Loss
from stp3.models import STP3
from stp3.models.encoder import Encoder, pretrained_weights_path
from stp3.models.planning import planning_loss

CAM_YAWS = [55.0, 0.0, -55.0, 110.0, 180.0, -110.0]  # image.cameras order
CAM_TO_EGO_ROT = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def make_batch(cfg, stage, B=2, seed=0):
    """Random tensors of the batch contract's shapes, with a plausible surround rig and forward motion."""
    g = torch.Generator().manual_seed(seed)
    R, N = cfg.time.receptive_field, cfg.n_cameras
    F = cfg.future_frames(stage == "planning")
    S = R + F
    H, W = cfg.image.final_dim
    X, Y = cfg.bev_size
    He, We = cfg.feature_size
    T = cfg.planning.horizon
    f = 0.5 * W / math.tan(math.radians(35))
    K = torch.tensor([[f, 0, W / 2 - 0.5], [0, f, H / 2 - 0.5], [0, 0, 1]], dtype=torch.float32)
    ext = []
    for yaw in CAM_YAWS[:N]:
        T4 = pose_matrix(yaw_quaternion(math.radians(yaw)), [1.0, 0.0, 1.6])
        T4[:3, :3] = T4[:3, :3] @ CAM_TO_EGO_ROT
        ext.append(T4)
    ext = torch.tensor(np.stack(ext), dtype=torch.float32)
    ego = pose_vec_to_matrix(
        torch.tensor([-2.0, 0.1, 0, 0, 0, 0.02])
    ).float()  # frame t -> t+1: moved 2 m ahead
    offset = torch.randint(0, 3, (B, S, 2, X, Y), generator=g).float()
    offset[offset == 2] = float(cfg.instance.ignore_index)
    batch = {
        "image": torch.randint(0, 256, (B, R, N, 3, H, W), generator=g, dtype=torch.uint8),
        "intrinsics": K.expand(B, R, N, 3, 3).clone(),
        "extrinsics": ext.expand(B, R, N, 4, 4).clone(),
        "future_egomotion": ego.expand(B, S, 4, 4).clone(),
        "segmentation": torch.randint(0, 2, (B, S, X, Y), generator=g),
        "pedestrian": torch.randint(0, 2, (B, S, X, Y), generator=g),
        "centerness": torch.rand(B, S, 1, X, Y, generator=g),
        "offset": offset,
        "flow": offset.flip(2).clone(),
        "hdmap": torch.randint(0, 2, (B, len(cfg.data.hdmap_layers), X, Y), generator=g),
        "depth": torch.randint(0, cfg.depth_bins, (B, R, N, He, We), generator=g),
        "command": torch.randint(0, 3, (B,), generator=g),
        "speed": torch.rand(B, generator=g) * 8,
        "curvature": (torch.rand(B, generator=g) - 0.5) * 0.05,
        "gt_trajectory": torch.stack(
            [torch.arange(1, T + 1).float().expand(B, T) * 2, torch.zeros(B, T), torch.zeros(B, T)], -1
        ),
        "gt_trajectory_mask": torch.ones(B, T, dtype=torch.bool),
    }
    return batch


def _planner_available():
    try:
        from stp3.models.planning import Planner  # noqa: F401
    except ImportError:
        return False
    return True


def expected_shapes(cfg, stage, B):
    R, N, D = cfg.time.receptive_field, cfg.n_cameras, cfg.depth_bins
    S = R + {"perception": 0, "prediction": cfg.time.n_future, "planning": cfg.future_frames(True)}[stage]
    X, Y = cfg.bev_size
    He, We = cfg.feature_size
    L = len(cfg.data.hdmap_layers)
    return {
        "segmentation": (B, S, 2, X, Y),
        "pedestrian": (B, S, 2, X, Y),
        "hdmap": (B, 2 * L, X, Y),
        "instance_center": (B, S, 1, X, Y),
        "instance_offset": (B, S, 2, X, Y),
        "instance_flow": (B, S, 2, X, Y),
        "costvolume": (B, S, X, Y),
        "depth": (B, R, N, D, He, We),
    }


STAGES = ["perception", "prediction"] + (["planning"] if _planner_available() else [])


@pytest.mark.parametrize("stage,B", [("perception", 1), ("prediction", 2)])
def test_tiny_shapes(stage, B):
    cfg = load_config("tiny")
    torch.manual_seed(0)
    model = STP3(cfg, stage)
    batch = make_batch(cfg, stage, B=B)
    with torch.no_grad():
        out = model(batch)
    for k, shape in expected_shapes(cfg, stage, B).items():
        assert tuple(out[k].shape) == shape, k
    c = out["instance_center"]
    assert c.min() >= 0 and c.max() <= 1
    L = cfg.model.distribution.latent_dim
    if stage == "perception":
        assert "present_mu" not in out
    else:
        assert out["present_mu"].shape == (B, L) and out["present_log_sigma"].shape == (B, L)
        assert out["present_log_sigma"].min() >= cfg.model.distribution.min_log_sigma


def test_bernoulli_distribution_outputs():
    cfg = load_config("tiny", ["model.distribution.kind=bernoulli"])
    model = STP3(cfg, "prediction")
    out = model(make_batch(cfg, "prediction", B=1))
    X, Y = cfg.bev_size
    lp = out["present_log_prob"]
    assert lp.shape == (1, cfg.model.distribution.latent_dim, X, Y)
    assert lp.max() <= 0
    assert out["segmentation"].shape[1] == cfg.time.receptive_field + cfg.time.n_future


def test_parameter_names_identical_across_stages():
    cfg = load_config("tiny")
    names = {s: set(STP3(cfg, s).state_dict()) for s in STAGES}
    assert names["perception"] == names["prediction"]
    if "planning" in names:
        extra = names["planning"] - names["prediction"]
        assert extra and all(n.startswith("planner.") for n in extra)
        assert names["prediction"] <= names["planning"]
    # a perception checkpoint initialises the prediction model exactly
    a, b = STP3(cfg, "perception"), STP3(cfg, "prediction")
    b.load_state_dict(a.state_dict())
    assert all(torch.equal(a.state_dict()[k], v) for k, v in b.state_dict().items())


@pytest.mark.parametrize("stage", ["perception", "prediction"])
def test_gradients_reach_every_trainable_parameter(stage):
    cfg = load_config("tiny")
    torch.manual_seed(0)
    model = STP3(cfg, stage).train()
    loss_fn = STP3Loss(cfg, stage)
    batch = make_batch(cfg, stage, B=1)
    terms = loss_fn(model(batch), batch)
    assert torch.isfinite(terms["total"])
    terms["total"].backward()
    missing = [
        n
        for n, p in model.named_parameters()
        if p.requires_grad and (p.grad is None or not p.grad.abs().sum() > 0)
    ]
    # the cost-volume head is trained by the planning loss only
    missing = [n for n in missing if not n.startswith("decoder.heads.costvolume")]
    assert missing == []
    frozen = [n for n, p in model.named_parameters() if not p.requires_grad]
    if stage == "perception":
        assert frozen and all(n.startswith(("distribution.", "predictor.")) for n in frozen)
    else:
        assert frozen == []


@pytest.mark.skipif(not _planner_available(), reason="planner not available")
def test_planning_stage_shapes_gradients_and_loss_terms():
    # the area cost reads the cost volume over the whole footprint: every batch gives it a gradient (the default
    # cells cost reads one cell per step, clipped to [0, 1], so a random batch may not; see test_planning_planner)
    cfg = load_config("tiny", ["planning.cost_style=area"])
    torch.manual_seed(0)
    model = STP3(cfg, "planning").train()
    loss_fn = STP3Loss(cfg, "planning")
    batch = make_batch(cfg, "planning", B=1)
    out = model(batch)
    for k, shape in expected_shapes(cfg, "planning", 1).items():
        assert tuple(out[k].shape) == shape, k
    T, K = cfg.planning.horizon, cfg.planning.n_samples // 3
    assert out["trajectories"].shape == (1, K, T, 3) and out["costs"].shape == (1, K)
    assert out["refined_trajectory"].shape == (1, T, 3) and out["selected_trajectory"].shape == (1, T, 3)
    terms = loss_fn(out, batch)
    assert {"planning_margin", "planning_l1"} <= set(terms)
    terms["total"].backward()
    no_grad = [
        n
        for n, p in model.named_parameters()
        if p.requires_grad and p.grad is None and not n.startswith("planner.")
    ]
    assert no_grad == []
    cv = [p for n, p in model.named_parameters() if n.startswith("decoder.heads.costvolume")]
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in cv)


def test_eval_forward_is_deterministic():
    cfg = load_config("tiny")
    model = STP3(cfg, "prediction").eval()
    batch = make_batch(cfg, "prediction", B=1)
    with torch.no_grad():
        a, b = model(batch), model(batch)
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_training_samples_the_latent():
    # train mode samples the Gaussian: two forwards differ (with BN frozen in eval so only the sample varies)
    cfg = load_config("tiny", ["model.distribution.min_log_sigma=0.0"])
    model = STP3(cfg, "prediction").eval()
    model.distribution.train()
    batch = make_batch(cfg, "prediction", B=1)
    with torch.no_grad():
        a, b = model(batch), model(batch)
    R = cfg.time.receptive_field
    assert torch.equal(a["segmentation"][:, :R], b["segmentation"][:, :R])  # the past does not see the sample
    assert not torch.equal(a["segmentation"][:, R:], b["segmentation"][:, R:])


def test_unknown_stage_and_bad_batch_are_user_errors():
    cfg = load_config("tiny")
    with pytest.raises(UserError, match="stage"):
        STP3(cfg, "flying")
    model = STP3(cfg, "perception")
    batch = make_batch(cfg, "perception", B=1)
    batch["image"] = batch["image"][:, :, :5]
    with pytest.raises(UserError, match="image"):
        model(batch)


def test_pretrained_without_cached_weights_says_where(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))

    def offline(url, *a, **k):  # the test must not need (or use) the internet
        raise OSError(f"<urlopen error [Errno -3] Temporary failure in name resolution> ({url})")

    monkeypatch.setattr(torch.hub, "download_url_to_file", offline)
    cfg = load_config("tiny", ["model.encoder.pretrained=true"])
    path = pretrained_weights_path(cfg.model.encoder.name)
    assert path.startswith(str(tmp_path / "hub" / "checkpoints"))
    with pytest.raises(UserError, match="hub/checkpoints"):
        Encoder(cfg)


@pytest.mark.slow
def test_paper_forward_batch_1():
    cfg = load_config("paper")
    model = STP3(cfg, "prediction").eval()
    batch = make_batch(cfg, "prediction", B=1)
    with torch.no_grad():
        out = model(batch)
    for k, shape in expected_shapes(cfg, "prediction", 1).items():
        assert tuple(out[k].shape) == shape, k
    assert out["depth"].shape[-2:] == (28, 60) and out["segmentation"].shape[-2:] == (200, 200)


@pytest.mark.parametrize("detach,source", [(True, "predicted"), (False, "predicted"), (False, "gt")])
def test_planning_margin_reaches_perception_heads_only_when_not_detached(detach, source):
    # the margin loss alone: with planning.detach_perception the segmentation / map heads get no gradient from it
    # (the prior-knowledge costs read them as fixed inputs), the learned cost volume always does; with
    # planning.train_costs_from=gt (the reference's) the costs read the labels, so the heads get none either
    # (area cost: it reads the soft maps everywhere under the footprint; the cells cost thresholds them)
    cfg = load_config(
        "tiny",
        [
            f"planning.detach_perception={str(detach).lower()}",
            f"planning.train_costs_from={source}",
            "planning.cost_style=area",
        ],
    )
    detach = detach or source == "gt"
    torch.manual_seed(0)
    model = STP3(cfg, "planning").train()
    batch = make_batch(cfg, "planning", B=1)
    out = model(batch)
    planning_loss(out, batch["gt_trajectory"], batch["gt_trajectory_mask"])["planning_margin"].backward()

    def grad_sum(prefix):
        return sum(
            float(p.grad.abs().sum())
            for n, p in model.named_parameters()
            if n.startswith(prefix) and p.grad is not None
        )

    assert grad_sum("decoder.heads.costvolume") > 0
    for head in ("segmentation", "hdmap"):
        if detach:
            assert grad_sum(f"decoder.heads.{head}") == 0.0, head
        else:
            assert grad_sum(f"decoder.heads.{head}") > 0.0, head
