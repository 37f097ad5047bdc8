"""The stage registry and the training recipe hooks it carries (lr factor, skipped losses, BatchNorm momentum,
frozen modules)."""

import math

import pytest
import torch
from test_losses import LN2, _outputs_and_batch
from torch.utils.data import default_collate

from stp3.builders import build_loss, build_model, freeze_modules
from stp3.config import ConfigError, load_config
from stp3.errors import UserError
from stp3.stages import NETWORK_STAGES, STAGE_NAMES, STAGES, future_frames_of_stage, get_stage


def test_registry_schedule_and_windows():
    assert STAGE_NAMES == ("perception", "prediction", "planning", "ego-mlp")
    assert NETWORK_STAGES == ("perception", "prediction", "planning")
    cfg = load_config("tiny", ["time.n_future=2", "planning.horizon=6"])
    # F_m: none, n_future, max(n_future, horizon)
    assert [future_frames_of_stage(cfg, s) for s in NETWORK_STAGES] == [0, 2, 6]
    # each stage of the network starts from the previous one; the baseline from nothing
    assert [STAGES[s].init_from for s in STAGE_NAMES] == [None, "perception", "prediction", None]
    assert not STAGES["ego-mlp"].reads_images and STAGES["ego-mlp"].planning_window
    with pytest.raises(UserError, match="unknown stage 'plan'"):
        get_stage("plan")
    with pytest.raises(UserError, match="unknown stage 'ego-mlp'"):
        future_frames_of_stage(cfg, "ego-mlp")  # not a stage of the network


def test_cli_stage_choice_is_the_registry():
    from stp3cli.train import train

    opt = next(p for p in train.params if p.name == "stage")
    assert tuple(opt.type.choices) == STAGE_NAMES


def test_skipped_losses_are_reported_but_not_trained():
    cfg = load_config(
        "tiny",
        ["data.hdmap_layers=[lane_divider,drivable_area]", "optim.skip_losses.perception=[instance_center]"],
    )
    loss = build_loss(cfg, "perception")
    outputs, batch = _outputs_and_batch(cfg, S=3)
    outputs["instance_center"].requires_grad_(True)
    terms = loss(outputs, batch)
    # still computed for the log: (0.5 - 0)^2
    assert math.isclose(terms["instance_center"].item(), 0.25, rel_tol=1e-6)
    # but not in the total: 0.5 (4 ln2) + depth weight * ln 4 (the 0.5 * 0.25 of the centre term is gone)
    expected = 0.5 * 4 * LN2 + cfg.depth.loss_weight * math.log(4)
    assert math.isclose(terms["total"].item(), expected, rel_tol=1e-6)
    terms["total"].backward()
    assert outputs["instance_center"].grad is None  # its head would get no gradient


def test_planning_stage_trains_no_instance_heads_by_default():
    loss = build_loss(load_config("tiny"), "planning")
    assert {"planning_margin", "planning_l1", "segmentation"} <= set(loss.weighted_terms)
    assert not {"instance_center", "instance_offset", "instance_flow"} & set(loss.weighted_terms)


def test_skip_losses_names_must_be_terms():
    cfg = load_config("tiny", ["optim.skip_losses.prediction=[instance_centre]"])
    with pytest.raises(ConfigError, match="optim.skip_losses.prediction"):
        build_loss(cfg, "prediction")


def test_bn_momentum_reaches_every_batchnorm():
    cfg = load_config("tiny", ["model.bn_momentum=0.05"])
    model = build_model(cfg, "perception")
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    assert len(bns) > 10 and all(m.momentum == 0.05 for m in bns)


def test_frozen_modules_keep_weights_and_batchnorm_statistics():
    torch.manual_seed(0)
    model = torch.nn.Sequential()
    model.add_module("body", torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4)))
    model.add_module("head", torch.nn.Linear(4, 1))
    assert freeze_modules(model, ["body"]) == 3 * 4 + 4 + 4 + 4  # linear weight + bias, BN weight + bias
    before = {k: v.clone() for k, v in model.state_dict().items()}
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=0.1)
    model.train()
    for _ in range(3):  # batches whose mean and variance are far from BN's initial (0, 1)
        loss = model(torch.randn(8, 3) * 5 + 3).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = model.state_dict()
    for k in before:
        if k.startswith("body.") and not k.endswith("num_batches_tracked"):
            assert torch.equal(before[k], after[k]), k
    assert all(p.grad is None for p in model.body.parameters())  # backward stopped above them
    assert not torch.equal(before["head.weight"], after["head.weight"])


def test_freeze_config_reaches_the_stage_model():
    cfg = load_config("tiny", ["optim.freeze.planning=[encoder,decoder.layer1]"])
    model = build_model(cfg, "planning")
    frozen = {n for n, p in model.named_parameters() if not p.requires_grad}
    assert frozen and all(n.startswith(("encoder.", "decoder.layer1.")) for n in frozen)
    assert frozen == {n for n, _ in model.named_parameters() if n.startswith(("encoder.", "decoder.layer1."))}
    assert all(p.requires_grad for p in build_model(cfg, "prediction").parameters())  # other stages train all
    with pytest.raises(ConfigError, match="optim.freeze.*'decoder.layer9'"):
        build_model(load_config("tiny", ["optim.freeze.planning=[decoder.layer9]"]), "planning")
    with pytest.raises(ConfigError, match=r"optim\.freeze\.plan.*unknown key"):
        load_config("tiny", ["optim.freeze.plan=[encoder]"])


def test_stage_learning_rate_factor(tmp_path):
    from test_training_unit import ToyData, ToyLoss, ToyModel

    from stp3.training import Trainer

    cfg = load_config("tiny", ["optim.lr=0.01", "optim.lr_factor.prediction=0.5"])
    lrs = {}
    for stage in ("perception", "prediction", "planning"):
        tr = Trainer(
            cfg,
            stage,
            tmp_path / stage,
            ToyModel(),
            ToyLoss(),
            ToyData(),
            None,
            default_collate,
            progress=False,
        )
        lrs[stage] = tr.optimizer.param_groups[0]["lr"]
    # 0.01 x 1, x 0.5 (override), x 0.1 (the planning default)
    assert lrs == pytest.approx({"perception": 0.01, "prediction": 0.005, "planning": 0.001})


def test_a_checkpoint_trained_from_imagenet_loads_offline(tmp_path, monkeypatch):
    """A checkpoint whose config says model.encoder.pretrained=true loads without the ImageNet file: every weight
    comes from the checkpoint, so building it must not download (an offline machine evaluates `paper` runs)."""
    from stp3.builders import build_model
    from stp3.checkpoint import load_trained_model, save_checkpoint
    from stp3.config import config_to_dict, load_config

    cfg = load_config("tiny")
    model = build_model(cfg, "perception")
    stored = load_config("tiny", ["model.encoder.pretrained=true"])
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "no-weights-here"))  # no cached ImageNet file
    path = tmp_path / "ck.pt"
    save_checkpoint(
        path, {"model": model.state_dict(), "config": config_to_dict(stored), "stage": "perception"}
    )
    loaded, cfg2, _ = load_trained_model(path)
    assert cfg2.model.encoder.pretrained is True  # the config still says how it was trained
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k


def test_stage_budget_carries_unused_time_over():
    """Hand-computed: the demo's split of 100 s; a stage that used less leaves its time to the later ones."""
    from stp3cli.demo import BUDGET_SHARES, stage_budget

    assert stage_budget(BUDGET_SHARES, "perception", 100.0) == pytest.approx(70.0)
    # perception used 40 s of its 70: prediction gets 0.17 / 0.30 of the 60 s left
    assert stage_budget(BUDGET_SHARES, "prediction", 60.0) == pytest.approx(60.0 * 0.17 / 0.30)
    assert stage_budget(BUDGET_SHARES, "ego-mlp", 30.0) == pytest.approx(30.0)  # the last stage gets all
    assert stage_budget(BUDGET_SHARES, "planning", 1.0) == 5.0  # the floor


def test_init_from_the_same_stage_takes_the_loss_weights_that_fit(synth_cache, tmp_path, caplog):
    """train(init=...) of the same stage: the loss state's fitting weights start the run, the others are named."""
    from stp3.checkpoint import load_checkpoint, save_checkpoint
    from stp3.config import config_to_dict
    from stp3.training import train

    cfg = load_config("tiny", ["optim.batch_size=1", "logging.val_every=0", "logging.ckpt_every=0"])
    state = {
        k: torch.full_like(v, 0.7) if k.startswith("log_variance.") else v
        for k, v in build_loss(cfg, "perception").state_dict().items()
    }
    del state["log_variance.segmentation"]
    state["log_variance.retired_term"] = torch.tensor(0.7)
    init = save_checkpoint(
        tmp_path / "init.pt",
        {
            "model": build_model(cfg, "perception").state_dict(),
            "loss": state,
            "config": config_to_dict(cfg),
            "stage": "perception",
        },
    )
    with caplog.at_level("WARNING", logger="stp3.training"):
        run = train(
            synth_cache.cache_dir, cfg, "perception", tmp_path / "run", init=init, max_steps=1, progress=False
        )
    [msg] = [r.getMessage() for r in caplog.records if str(init) in r.getMessage()]
    assert "log_variance.segmentation" in msg and "log_variance.retired_term" in msg
    lv = {
        k: v.item()
        for k, v in load_checkpoint(run.checkpoint)["loss"].items()
        if k.startswith("log_variance.")
    }
    lr = cfg.optim.lr  # one Adam step moves a weight by about lr
    assert abs(lv.pop("log_variance.segmentation")) < 2 * lr  # started from 0
    assert all(abs(v - 0.7) < 2 * lr for v in lv.values())  # started from the checkpoint
