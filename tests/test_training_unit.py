"""Training loop pieces on toy data: checkpoints, RNG state, data order, exact resume, NaN policy, baselines."""

import json
import math
import pickle
import random
import time

import numpy as np
import pytest
import torch
from torch import nn
from torch.utils.data import default_collate

from stp3.checkpoint import load_checkpoint, load_model_state, save_checkpoint
from stp3.config import load_config
from stp3.distributed import EpochSampler
from stp3.errors import UserError
from stp3.models.baselines import EgoMLP, EgoMLPLoss, ego_features
from stp3.seeding import rng_state, set_rng_state
from stp3.training import Trainer, TrainingDiverged, autocast_dtype, lr_multiplier, read_metrics

# ---------------------------------------------------------------------------------------------- toy task


class ToyData(torch.utils.data.Dataset):
    """y = x . w_true; sample ``nan_at`` has a NaN target (to exercise the NaN policy)."""

    def __init__(self, n=24, nan_at=()):
        g = torch.Generator().manual_seed(123)
        self.x = torch.randn(n, 4, generator=g)
        self.y = self.x @ torch.tensor([1.0, -2.0, 0.5, 3.0])
        for i in nan_at:
            self.y[i] = float("nan")

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return {"x": self.x[i], "y": self.y[i], "scene": f"s{i}"}


class ToyModel(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(4, 1)
        self.drop = nn.Dropout(0.3)  # consumes the torch RNG: exact resume must restore it

    def forward(self, batch):
        return {"y": self.lin(self.drop(batch["x"]))[:, 0]}


class ToyLoss(nn.Module):
    def __init__(self):
        super().__init__()
        self.log_w = nn.Parameter(torch.zeros(()))  # a learnable loss weight, like STP3Loss's

    def forward(self, out, batch):
        mse = ((out["y"] - batch["y"]) ** 2).mean()
        return {"mse": mse, "total": torch.exp(-self.log_w) * mse + self.log_w}


def toy_cfg(**over):
    items = [f"{k}={v}" for k, v in over.items()]
    return load_config(
        "tiny", ["optim.batch_size=4", "optim.lr=0.01", "logging.log_every=1", "logging.ckpt_every=0", *items]
    )


def toy_trainer(tmp, cfg, data=None, max_steps=None):
    torch.manual_seed(0)
    return Trainer(
        cfg,
        "perception",
        tmp,
        ToyModel(),
        ToyLoss(),
        data or ToyData(),
        ToyData(8),
        default_collate,
        max_steps=max_steps,
        progress=False,
    )


# ---------------------------------------------------------------------------------------------- checkpoints


def test_checkpoint_round_trip_weights_only(tmp_path):
    payload = {
        "model": {"w": torch.arange(6.0).view(2, 3)},
        "config": {"a": [1, 2]},
        "step": 7,
        "rng": [rng_state(torch.device("cpu"))],
    }
    p = save_checkpoint(tmp_path / "c" / "last.pt", payload)
    assert [f.name for f in (tmp_path / "c").iterdir()] == ["last.pt"]  # no temporary left
    back = torch.load(p, weights_only=True)  # only tensors and plain containers inside
    assert back["step"] == 7 and back["config"] == {"a": [1, 2]}
    assert torch.equal(back["model"]["w"], payload["model"]["w"])


def test_rng_state_restores_every_generator():
    torch.manual_seed(1)
    np.random.seed(1)
    random.seed(1)
    torch.randn(3), np.random.randn(3), random.random()
    state = rng_state(torch.device("cpu"))
    first = (torch.randn(5), np.random.randn(5), [random.random() for _ in range(5)])
    torch.randn(100), np.random.randn(100), random.random()
    set_rng_state(state, torch.device("cpu"))
    second = (torch.randn(5), np.random.randn(5), [random.random() for _ in range(5)])
    assert torch.equal(first[0], second[0])
    assert np.array_equal(first[1], second[1])
    assert first[2] == second[2]


class Evil:
    """An arbitrary class: weights_only loading must refuse to build it."""


def test_pickled_object_checkpoint_is_refused(tmp_path):
    p = tmp_path / "evil.pt"
    torch.save({"model": {}, "config": {}, "obj": Evil()}, p)
    # the refusal says why (pickled objects could run code) and keeps torch's reason
    with pytest.raises(UserError, match="is refused: it holds pickled Python objects.*Evil"):
        load_checkpoint(p)
    (tmp_path / "junk.pt").write_bytes(pickle.dumps([1, 2]) + b"garbage")
    with pytest.raises(UserError, match="junk.pt"):
        load_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(UserError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")


def test_state_that_does_not_fit_is_one_line():
    model = nn.Linear(4, 2)
    with pytest.raises(UserError, match=r"does not fit the config: 'weight' has shape \(3, 4\)"):
        load_model_state(
            model, {"weight": torch.zeros(3, 4), "bias": torch.zeros(2)}, strict=False, source="x"
        )
    missing, unexpected = load_model_state(
        model, {"weight": torch.ones(2, 4), "extra": torch.zeros(1)}, strict=False, source="x"
    )
    assert missing == ["bias"] and unexpected == ["extra"]
    assert torch.equal(model.weight, torch.ones(2, 4))
    with pytest.raises(UserError, match="1 missing and 1 unexpected"):
        load_model_state(
            model, {"weight": torch.ones(2, 4), "extra": torch.zeros(1)}, strict=True, source="x"
        )


# ---------------------------------------------------------------------------------------------- data order


def test_epoch_sampler_is_a_function_of_seed_and_epoch():
    a, b = EpochSampler(10, seed=3), EpochSampler(10, seed=3)
    a.set_epoch(2)
    b.set_epoch(2)
    assert a.indices() == b.indices()
    assert sorted(a.indices()) == list(range(10))
    b.set_epoch(3)
    assert a.indices() != b.indices()
    full = a.indices()
    a.set_epoch(2, skip=4)
    assert a.indices() == full[4:] and len(a) == 6


def test_epoch_sampler_ranks_partition_the_padded_permutation():
    ranks = [EpochSampler(11, world_size=2, rank=r, seed=0) for r in range(2)]
    for s in ranks:
        s.set_epoch(1)
    single = EpochSampler(11, seed=0)
    single.set_epoch(1)
    perm = single.indices()
    r0, r1 = ranks[0].indices(), ranks[1].indices()
    assert len(r0) == len(r1) == 6
    # global batch k of size 2B on one process == union of batch k (size B) of both ranks
    padded = perm + perm[:1]
    assert r0 == padded[0::2] and r1 == padded[1::2]


# ---------------------------------------------------------------------------------------------- the loop


def test_resume_repeats_the_uninterrupted_run_exactly(tmp_path):
    cfg = toy_cfg(**{"optim.epochs": 3, "logging.val_every": 4})  # 6 steps/epoch; validation mid-epoch
    full = toy_trainer(tmp_path / "full", cfg).fit()
    assert len(full.losses) == 18 and all(math.isfinite(x) for x in full.losses)

    part = toy_trainer(tmp_path / "part", cfg, max_steps=8).fit()  # stops inside epoch 1
    assert part.losses == full.losses[:8]
    ck = load_checkpoint(tmp_path / "part" / "checkpoints" / "last.pt")
    assert ck["step"] == 8 and ck["epoch"] == 1 and ck["batch_in_epoch"] == 2 and ck["finished"]
    # scramble the global RNG: the resume must restore it from the checkpoint
    torch.manual_seed(999)
    t = toy_trainer(tmp_path / "part", cfg)
    t.load_state(ck, "part")
    rest = t.fit()
    assert rest.losses == full.losses[8:]
    rows = read_metrics(tmp_path / "part" / "metrics.jsonl")
    train_steps = [r["step"] for r in rows if r["split"] == "train"]
    assert train_steps == list(range(1, 19))
    assert (tmp_path / "part" / "loss_curve.png").stat().st_size > 0
    vals = [r for r in rows if r["split"] == "val"]
    assert [v["step"] for v in vals] == [4, 8, 12, 16] and all(v["samples"] == 8 for v in vals)


def test_training_reduces_the_toy_loss(tmp_path):
    cfg = toy_cfg(**{"optim.epochs": 30, "optim.lr": 0.05, "logging.log_every": 6})
    res = toy_trainer(tmp_path, cfg).fit()
    assert np.mean(res.losses[-6:]) < 0.5 * np.mean(res.losses[:6])
    rows = read_metrics(tmp_path / "metrics.jsonl")
    assert all(r["step"] % 6 == 0 for r in rows if r["split"] == "train")
    assert {"loss", "loss_avg", "grad_norm", "lr", "it_s", "loss/mse"} <= set(rows[0])


@pytest.mark.parametrize(
    "precision, dtype", [("bf16", torch.bfloat16), ("16", torch.float32), ("32", torch.float32)]
)
def test_cpu_precision(tmp_path, monkeypatch, precision, dtype):
    """On the CPU, bf16 autocasts the forward (linear layers compute in bf16) with fp32 weights and optimiser;
    "16" (fp16 needs CUDA's kernels and gradient scaling) and "32" train in fp32."""
    monkeypatch.setenv("STP3_ALLOW_EMULATED_BF16", "1")  # a CPU without native bf16 refuses it otherwise
    cfg = toy_cfg(**{"optim.epochs": 30, "optim.lr": 0.05, "optim.precision": precision})
    trainer = toy_trainer(tmp_path, cfg)
    seen = []
    trainer.module.model.lin.register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    res = trainer.fit()
    assert set(seen) == {dtype}
    assert trainer.module.model.lin.weight.dtype == torch.float32
    assert np.mean(res.losses[-6:]) < 0.5 * np.mean(res.losses[:6])  # and it still learns y = x . w


def test_autocast_dtype_per_precision_and_device():
    table = {
        ("16", "cuda"): torch.float16,
        ("bf16", "cuda"): torch.bfloat16,
        ("bf16", "cpu"): torch.bfloat16,
        ("16", "cpu"): None,
        ("32", "cpu"): None,
        ("32", "cuda"): None,
    }
    for (precision, device), dtype in table.items():
        assert autocast_dtype(precision, device) is dtype, (precision, device)


def test_nan_loss_skips_the_step_and_counts_it(tmp_path):
    cfg = toy_cfg(**{"optim.epochs": 1, "optim.batch_size": 1})
    data = ToyData(nan_at=(3, 7))  # shuffled order: two separate NaN batches
    t = toy_trainer(tmp_path, cfg, data)
    before = {k: v.clone() for k, v in t.module.state_dict().items()}
    res = t.fit()
    assert res.nan_skipped == 2
    assert sum(not math.isfinite(x) for x in res.losses) == 2
    assert all(torch.isfinite(v).all() for v in t.module.state_dict().values())
    assert any(not torch.equal(before[k], v) for k, v in t.module.state_dict().items())


def test_nan_patience_stops_with_a_clear_message(tmp_path):
    cfg = toy_cfg(**{"optim.epochs": 1, "optim.batch_size": 4, "logging.nan_patience": 3})
    data = ToyData(nan_at=range(24))
    with pytest.raises(TrainingDiverged, match="3 non-finite losses in a row"):
        toy_trainer(tmp_path, cfg, data).fit()


def test_empty_training_set_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="no samples"):
        Trainer(toy_cfg(), "perception", tmp_path, ToyModel(), ToyLoss(), ToyData(0), None, default_collate)


# ---------------------------------------------------------------------------------------------- baselines


def test_ego_features_and_masked_l1():
    f = ego_features(torch.tensor([5.0]), torch.tensor([-0.02]), torch.tensor([2]))
    assert torch.allclose(f, torch.tensor([[0.5, -0.2, 0.0, 0.0, 1.0]]))
    out = {"refined_trajectory": torch.zeros(1, 2, 3)}
    batch = {
        "gt_trajectory": torch.tensor([[[1.0, 2.0, 3.0], [100.0, 100.0, 100.0]]]),
        "gt_trajectory_mask": torch.tensor([[True, False]]),
    }
    assert EgoMLPLoss()(out, batch)["total"].item() == pytest.approx(2.0)  # (1 + 2 + 3) / 3


def test_ego_mlp_shapes():
    cfg = load_config("tiny")
    out = EgoMLP(cfg)(
        {"speed": torch.rand(4), "curvature": torch.zeros(4), "command": torch.tensor([0, 1, 2, 1])}
    )
    assert out["refined_trajectory"].shape == (4, cfg.planning.horizon, 3)


def test_metrics_jsonl_is_json_per_line(tmp_path):
    toy_trainer(tmp_path, toy_cfg(**{"optim.epochs": 1})).fit()
    for line in (tmp_path / "metrics.jsonl").read_text().splitlines():
        json.loads(line)


# ---------------------------------------------------------------------------------------------- loaders


class ThreadReportingData(ToyData):
    """Each item carries cv2's thread count and the process id of the process that loaded it."""

    def __getitem__(self, i):
        import os

        import cv2

        return super().__getitem__(i) | {"cv2_threads": cv2.getNumThreads(), "pid": os.getpid()}


def test_training_loader_workers_run_the_worker_initialiser(tmp_path):
    import os

    import cv2

    before = cv2.getNumThreads()
    cv2.setNumThreads(3)  # what a worker would inherit unless the loader factory sets 1
    try:
        # this process has run OpenCV's and torch's thread pools: a worker forked after that hung when it called
        # cv2.setNumThreads itself
        img = np.zeros((2000, 3000, 3), np.uint8)
        for _ in range(3):
            cv2.resize(img, (1500, 1000), interpolation=cv2.INTER_AREA)
        a = torch.randn(1500, 1500)
        for _ in range(3):
            a @ a
        cfg = toy_cfg(**{"data.num_workers": 2, "data.persistent_workers": "true"})
        tr = toy_trainer(tmp_path, cfg, data=ThreadReportingData())
        assert tr.train_loader.persistent_workers and tr.train_loader.num_workers == 2
        tr.train_loader.timeout = 120  # a hung worker fails the test instead of hanging the suite
        tr.sampler.set_epoch(0)
        batches = list(tr.train_loader)
        pids = {int(p) for b in batches for p in b["pid"]}
        assert os.getpid() not in pids and len(pids) >= 1  # loaded in worker processes
        assert all(int(t) == 1 for b in batches for t in b["cv2_threads"])
        # set in this process before the workers fork: cv2.setNumThreads inside a forked worker can deadlock
        # once this process has used OpenCV's thread pool
        assert cv2.getNumThreads() == 1
        # persistent: the second epoch is served by the same worker processes
        tr.sampler.set_epoch(1)
        assert {int(p) for b in tr.train_loader for p in b["pid"]} <= pids
    finally:
        cv2.setNumThreads(before)


def test_every_run_writes_tensorboard_events(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    toy_trainer(tmp_path, toy_cfg(), max_steps=3).fit()
    events = list((tmp_path / "tb").glob("events.out.tfevents.*"))
    assert len(events) == 1
    acc = EventAccumulator(str(events[0]))
    acc.Reload()
    # one train/loss scalar per logged step (logging.log_every=1), equal to the metrics.jsonl rows
    rows = [r for r in read_metrics(tmp_path / "metrics.jsonl") if r["split"] == "train"]
    scalars = acc.Scalars("train/loss")
    assert [s.step for s in scalars] == [1, 2, 3] == [r["step"] for r in rows]
    assert [s.value for s in scalars] == pytest.approx([r["loss"] for r in rows], rel=1e-6)


class SleepyModel(ToyModel):
    """Each forward waits 50 ms without using the CPU: what a step looks like to a process whose cores another
    job has taken."""

    def forward(self, batch):
        time.sleep(0.05)
        return super().forward(batch)


def _sleepy_trainer(tmp, cfg, budget, schedule_s=None, clock="wall"):
    torch.manual_seed(0)
    return Trainer(
        cfg,
        "perception",
        tmp,
        SleepyModel(),
        ToyLoss(),
        ToyData(),
        None,
        default_collate,
        progress=False,
        time_budget_s=budget,
        budget_clock=clock,
        schedule_s=schedule_s,
    )


@pytest.mark.parametrize("clock", ["wall", "cpu"])
def test_time_budget_clock(tmp_path, clock):
    """A 0.4 s budget: by the wall clock the 50 ms waits end the run after a few of its 18 steps; by the CPU
    clock (CPU seconds per thread) waiting costs nothing, so all 18 steps run."""
    cfg = toy_cfg(**{"optim.epochs": 3})  # 24 samples / batch 4 = 6 steps per epoch
    res = _sleepy_trainer(tmp_path, cfg, 0.4, clock=clock).fit()
    if clock == "wall":
        assert 1 <= res.step <= 9
    else:
        assert res.step == 18


def test_unknown_budget_clock_is_refused(tmp_path):
    with pytest.raises(UserError, match="unknown budget clock 'gpu'"):
        Trainer(
            toy_cfg(),
            "perception",
            tmp_path,
            ToyModel(),
            ToyLoss(),
            ToyData(),
            None,
            default_collate,
            progress=False,
            time_budget_s=1.0,
            budget_clock="gpu",
        )


def test_init_loss_state_loads_what_fits_and_names_the_rest(caplog):
    """A same-stage --init whose loss state differs from this config's loss: the tensors of the same name and shape
    load, every other one is named in one warning."""
    from stp3.builders import build_loss
    from stp3.training import load_loss_state

    cfg = load_config("tiny")
    state = build_loss(cfg, "planning").state_dict()  # + planning_margin / planning_l1 weights
    for k in state:
        if k.startswith("log_variance."):
            state[k] = torch.tensor(0.7)
    del state["log_variance.segmentation"]
    state["vehicle_weights"] = torch.ones(3)  # (2,) in the loss
    loss = build_loss(cfg, "perception")
    with caplog.at_level("WARNING", logger="stp3.training"):
        skipped = load_loss_state(loss, state, "ck.pt")
    assert skipped == sorted(
        [
            "log_variance.segmentation",
            "log_variance.planning_margin",
            "log_variance.planning_l1",
            "vehicle_weights",
        ]
    )
    lv = loss.log_variance
    assert lv["segmentation"].item() == 0.0  # kept its initial value
    assert all(v.item() == pytest.approx(0.7) for k, v in lv.items() if k != "segmentation")
    assert torch.equal(loss.vehicle_weights, torch.tensor(cfg.semantic.vehicle_weights, dtype=torch.float32))
    [rec] = [r for r in caplog.records if "ck.pt" in r.getMessage()]
    msg, n = rec.getMessage(), len(loss.state_dict())
    assert "not in the checkpoint (initial values kept): log_variance.segmentation" in msg
    assert (
        "not in this loss (ignored): log_variance.planning_" in msg
        and f"loaded {n - 2} of the loss's {n} tensors" in msg
    )
    assert "vehicle_weights (3,) for (2,)" in msg
    caplog.clear()
    assert (
        load_loss_state(loss, loss.state_dict(), "same.pt") == [] and not caplog.records
    )  # all fits: silent


# ---------------------------------------------------------------------------------------------- lr schedule


def _train_lrs(run) -> list:
    """The learning rate of every logged training step of the run folder ``run``."""
    return [r["lr"] for r in read_metrics(run / "metrics.jsonl") if r["split"] == "train"]


def test_lr_multiplier_hand_values():
    assert lr_multiplier("constant", 0.7, 50, 0, 0.0) == 1.0
    assert lr_multiplier("cosine", 0.0, 50, 0, 0.0) == 1.0
    assert lr_multiplier("cosine", 0.5, 50, 0, 0.0) == pytest.approx(0.5)
    assert lr_multiplier("cosine", 0.5, 50, 0, 0.2) == pytest.approx(0.6)  # 0.2 + 0.8 * 0.5
    assert lr_multiplier("cosine", 1.0, 50, 0, 0.1) == pytest.approx(0.1)
    assert lr_multiplier("cosine", 1.7, 50, 0, 0.0) == pytest.approx(0.0)  # past the end: the floor
    assert lr_multiplier("cosine", 0.25, 50, 0, 0.0) == pytest.approx(0.5 * (1 + math.sqrt(0.5)))
    # warm-up: steps 0, 1, 2 of 4 at 1/4, 2/4, 3/4, then the schedule alone
    assert [lr_multiplier("constant", 0.0, s, 4, 0.0) for s in range(5)] == [0.25, 0.5, 0.75, 1.0, 1.0]
    assert lr_multiplier("cosine", 0.5, 1, 4, 0.0) == pytest.approx(0.5 * 0.5)


def test_cosine_schedule_over_the_run_steps(tmp_path):
    """12 steps at lr 0.01: step k (1-based) runs at 0.01 * (1 + cos(pi (k - 1) / 12)) / 2, the rate logged with it;
    the constant schedule logs 0.01 at every step."""
    cfg = toy_cfg(**{"optim.epochs": 2, "optim.schedule": "cosine"})  # 6 steps per epoch
    toy_trainer(tmp_path / "cos", cfg).fit()
    rows = [r for r in read_metrics(tmp_path / "cos" / "metrics.jsonl") if r["split"] == "train"]
    assert [r["step"] for r in rows] == list(range(1, 13))
    want = [0.01 * 0.5 * (1 + math.cos(math.pi * (k - 1) / 12)) for k in range(1, 13)]
    assert _train_lrs(tmp_path / "cos") == pytest.approx(want, rel=1e-9)
    toy_trainer(tmp_path / "const", toy_cfg(**{"optim.epochs": 2})).fit()
    assert _train_lrs(tmp_path / "const") == [0.01] * 12


def test_cosine_schedule_over_a_time_budget_and_its_resume(tmp_path):
    """With a time budget (1000 epochs: the steps alone would keep the rate at its start) the cosine follows the
    budget spent: the rate falls at every step and is low by the last one; the checkpoint keeps the progress, and
    a resume starts its rate from there, not from the top."""
    cfg = toy_cfg(**{"optim.epochs": 1000, "optim.schedule": "cosine"})
    trainer = _sleepy_trainer(tmp_path, cfg, 2.0)  # 50 ms steps: up to 40, fewer after a slow setup
    trainer.fit()
    lrs = _train_lrs(tmp_path)
    assert len(lrs) >= 4
    assert all(b < a for a, b in zip(lrs, lrs[1:]))
    assert lrs[-1] < 0.002  # the last step starts within a step of the budget's end
    spent = load_checkpoint(tmp_path / "checkpoints" / "last.pt")["budget_spent_s"]
    assert spent >= 2.0
    # a second call of 2 s: the schedule spans both calls' 4 s and starts the second at least half-way down
    resumed = _sleepy_trainer(tmp_path, cfg, 2.0)
    resumed.load_state(load_checkpoint(tmp_path / "checkpoints" / "last.pt"), "last.pt")
    resumed.fit()
    later = _train_lrs(tmp_path)[len(lrs) :]
    assert len(later) >= 4 and all(b < a for a, b in zip(later, later[1:]))
    assert later[0] <= 0.01 * 0.5 * (1 + math.cos(math.pi * spent / (spent + 2.0))) + 1e-12
    assert later[-1] < 0.002
    assert load_checkpoint(tmp_path / "checkpoints" / "last.pt")["budget_spent_s"] >= spent + 2.0


def test_timed_cosine_over_a_budget_given_in_pieces(tmp_path):
    """A 2 s piece of a 4 s schedule (schedule_s): the rate of its last step is still about half the start's."""
    cfg = toy_cfg(**{"optim.epochs": 1000, "optim.schedule": "cosine"})
    _sleepy_trainer(tmp_path, cfg, 2.0, schedule_s=4.0).fit()
    lrs = _train_lrs(tmp_path)
    # the last step starts before 2 s of the 4: cos(pi / 2) or above, within a step (50 ms) of it
    assert 0.005 <= lrs[-1] < 0.01 * 0.5 * (1 + math.cos(math.pi * 1.7 / 4.0))
