"""data_tools.pipeline's training step with a stand-in trainer and clock: the budget split, time an earlier stage
left unused carried over, the 5 s floor, chunks that resume, and records handed back to continue a run. Every
expected number is worked out by hand in the comments."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from data_tools import pipeline

# given out of schedule order: the pipeline trains perception -> prediction -> planning -> ego-mlp
SHARES = {"planning": 0.2, "ego-mlp": 0.05, "perception": 0.5, "prediction": 0.25}


@pytest.fixture
def fake_train(monkeypatch, tmp_path):
    """stp3.training.train replaced: each call advances a clock ("test") by the seconds the stage's list says
    (or by the requested budget when the list is used up), writes last.pt, and is recorded."""
    import stp3.training

    clock = {"t": 0.0}
    monkeypatch.setitem(stp3.training.BUDGET_CLOCKS, "test", lambda: clock["t"])
    calls, uses, steps, spans = [], {}, {}, []

    def train(cache, cfg, stage, out_dir, init=None, resume=False, time_budget_s=None, **kw):
        planned = uses.get(stage) or []
        used = planned.pop(0) if planned else time_budget_s
        clock["t"] += used
        calls.append((stage, round(time_budget_s, 6), init, resume))
        spans.append((stage, kw.get("schedule_s")))
        steps[stage] = steps.get(stage, 0) + 10
        ckpt = pipeline.stage_checkpoint(out_dir.parent, stage)
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        ckpt.write_bytes(b"x")
        return SimpleNamespace(step=steps[stage], checkpoint=ckpt)

    monkeypatch.setattr(stp3.training, "train", train)
    return SimpleNamespace(calls=calls, uses=uses, spans=spans, runs=tmp_path / "runs")


def test_unused_time_carries_over_to_the_later_stages(fake_train):
    f = fake_train
    f.uses.update(perception=[30.0], planning=[20.0])  # both stop before their budgets
    records = {}
    ckpts = pipeline.train_stages(None, "cache", f.runs, 100.0, SHARES, records=records, clock="test")
    # perception: 100 x 0.5 / 1.0 = 50, used 30
    # prediction: (100 - 30) x 0.25 / 0.5 = 35, used all 35
    # planning: (100 - 65) x 0.2 / 0.25 = 28, used 20
    # ego-mlp: the last stage gets what is left, 100 - 85 = 15
    budgets = {s: r["budget_s"] for s, r in records.items()}
    assert list(budgets) == ["perception", "prediction", "planning", "ego-mlp"]
    assert budgets == pytest.approx(
        {"perception": 50.0, "prediction": 35.0, "planning": 28.0, "ego-mlp": 15.0}
    )
    assert {s: r["train_s"] for s, r in records.items()} == pytest.approx(
        {"perception": 30.0, "prediction": 35.0, "planning": 20.0, "ego-mlp": 15.0}
    )
    # one call per stage without chunks, even for a stage that stopped early; each initialised from the stage
    # the registry names, never resumed
    ck = {s: pipeline.stage_checkpoint(f.runs, s) for s in budgets}
    assert f.calls == [
        ("perception", 50.0, None, False),
        ("prediction", 35.0, ck["perception"], False),
        ("planning", 28.0, ck["prediction"], False),
        ("ego-mlp", 15.0, None, False),
    ]
    assert ckpts == ck
    assert all(r["done"] and r["chunks"] == 1 and r["step"] == 10 for r in records.values())


def test_a_stage_gets_at_least_five_seconds(fake_train):
    f = fake_train
    f.uses.update(perception=[9.0])  # its budget: 10 x 0.5 / 1.0 = 5; it overran to 9
    records = {}
    pipeline.train_stages(None, "cache", f.runs, 10.0, SHARES, records=records, clock="test")
    # prediction: (10 - 9) x 0.25 / 0.5 = 0.5 -> 5; planning: (10 - 14) < 0 -> 5; ego-mlp likewise 5
    assert [c[1] for c in f.calls] == [5.0, 5.0, 5.0, 5.0]


def test_chunks_resume_and_a_rerun_continues(fake_train):
    f = fake_train
    shares = {"perception": 0.8, "prediction": 0.2}
    # perception's budget 25 x 0.8 = 20 in chunks of at most 8 s, each overrunning by 0.5 s:
    # 8 (8.5 used, 11.5 left), 8 (17 used, 3 left), 3 (20.5 used, -0.5 left): done
    f.uses.update(perception=[8.5, 8.5, 3.5])
    events = []
    records = {}
    pipeline.train_stages(
        None,
        "cache",
        f.runs,
        25.0,
        shares,
        records=records,
        clock="test",
        chunk_s=8.0,
        resume=True,
        record_fields={"curve": []},
        on_chunk_start=lambda chunk, rec: events.append(("start", chunk.stage, chunk.seconds, chunk.resume)),
        on_chunk_end=lambda stage, rec, res: rec["curve"].append(res.step),
        on_stage_end=lambda stage, rec: events.append(("end", stage)),
    )
    ck = pipeline.stage_checkpoint(f.runs, "perception")
    assert [c[:2] for c in f.calls[:3]] == [("perception", 8.0), ("perception", 8.0), ("perception", 3.0)]
    # the first call starts fresh, the later ones continue the stage's own last.pt (no init then)
    assert [c[2:] for c in f.calls[:3]] == [(None, False), (None, True), (None, True)]
    assert records["perception"]["curve"] == [10, 20, 30] and records["perception"]["chunks"] == 3
    # a timed learning-rate schedule spans the stage's 20 s, not each chunk's
    assert f.spans[:3] == [("perception", 20.0)] * 3
    # prediction: 25 - 20.5 = 4.5 left -> the 5 s floor, one chunk of 5 from perception's checkpoint
    assert f.calls[3] == ("prediction", 5.0, ck, False)
    assert events[3] == ("end", "perception") and events[-1] == ("end", "prediction")
    assert records["prediction"]["curve"] == [10]  # its own copy of the caller's fields

    # handed back as they are, the records train nothing more
    n = len(f.calls)
    pipeline.train_stages(None, "cache", f.runs, 25.0, shares, records=records, clock="test", chunk_s=8.0)
    assert len(f.calls) == n

    # a record left mid-stage (as a killed run saved it) continues with the budget it was given
    records["prediction"] = dict(records["prediction"], train_s=1.0, done=False)
    f.uses.update(prediction=[4.0])
    pipeline.train_stages(
        None, "cache", f.runs, 99.0, shares, records=records, clock="test", chunk_s=8.0, resume=True
    )
    assert f.calls[n:] == [("prediction", 4.0, None, True)]
    assert records["prediction"]["train_s"] == pytest.approx(5.0) and records["prediction"]["done"]
