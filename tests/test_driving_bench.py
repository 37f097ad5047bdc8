"""The closed-loop learning benchmark (benchmarks/driving.py) and its constant-motion agent."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------------ constant motion
def test_constant_motion_plan_is_the_arc_of_the_present_speed_and_yaw_rate():
    """5 m/s on curvature 0.1 1/m (yaw rate 0.5 rad/s), keyframes 0.5 s apart: after k keyframes the heading is
    0.25 k rad and the rear axle at (sin(0.25 k) / 0.1, (1 - cos(0.25 k)) / 0.1), values computed by hand."""
    from data_tools.closed_loop.agents import Observation, make_agent

    agent = make_agent("constant-motion")
    assert agent.horizon == 6 and agent.dt == 0.5
    plan = agent.plan(Observation(0.0, np.eye(4), 5.0, 0.1, 1))
    want = np.array(
        [
            [2.474039593, 0.310875783, 0.25],
            [4.794255386, 1.224174381, 0.50],
            [6.816387600, 2.683111311, 0.75],
            [8.414709848, 4.596976941, 1.00],
            [9.489846194, 6.846776492, 1.25],
            [9.974949866, 9.292627983, 1.50],
        ]
    )
    assert plan.shape == (6, 5)
    np.testing.assert_allclose(plan[:, :3], want, atol=2e-5)
    np.testing.assert_allclose(plan[:, 3:], [[5.0, 0.1]] * 6)
    # right turn: the mirror image; straight: constant velocity's plan; standing (or reversing): no motion
    right = agent.plan(Observation(0.0, np.eye(4), 5.0, -0.1, 1))
    np.testing.assert_allclose(right[:, :3], want * [1, -1, -1], atol=2e-5)
    straight = agent.plan(Observation(0.0, np.eye(4), 4.0, 0.0, 1))
    np.testing.assert_allclose(straight[:, :3], [[2.0 * k, 0.0, 0.0] for k in range(1, 7)], atol=1e-6)
    still = agent.plan(Observation(0.0, np.eye(4), -1.0, 0.2, 1))
    np.testing.assert_allclose(still[:, :4], 0.0, atol=1e-9)


def test_constant_motion_matches_the_open_loop_baseline():
    """The open-loop baseline (stp3.metrics.planning.baseline_trajectories) of a window whose last past interval
    is the arc of speed v and curvature k is the agent's plan for that speed and curvature."""
    import torch

    from data_tools.closed_loop.agents import Observation, arc_motion, make_agent
    from stp3.metrics.planning import baseline_trajectories

    v, k = 7.0, -0.04
    E = torch.from_numpy(np.linalg.inv(arc_motion(v, k, 0.5)))  # frame R-2 into frame R-1
    batch = {"future_egomotion": torch.stack([E, E, E])[None].float()}
    open_loop = baseline_trajectories(batch, 3, 6, 0.5)["constant_motion"][0].numpy()
    plan = make_agent("constant-motion").plan(Observation(0.0, np.eye(4), v, k, 1))
    np.testing.assert_allclose(plan[:, :3], open_loop, atol=1e-4)


def test_drive_with_constant_motion(tmp_path):
    """stp3 drive --agent constant-motion runs and scores its routes."""
    from stp3cli.main import main

    out = tmp_path / "cm"
    with pytest.raises(SystemExit) as e:
        main(["drive", "--world", "synthetic:0", "--agent", "constant-motion", "--routes", "1", "--seconds", "2",
              "--out", str(out)])  # fmt: skip
    assert e.value.code == 0
    res = json.loads((out / "results.json").read_text())
    assert res["settings"]["agent"] == "constant-motion" and res["routes"][0]["agent"] == "constant-motion"
    assert res["routes"][0]["distance_m"] > 1.0


def test_closed_loop_benchmark_drives_constant_motion(tmp_path):
    """benchmarks/closed_loop.py --agent cm=constant-motion: its own row in the pooled table and summary."""
    spec = importlib.util.spec_from_file_location("closed_loop_bench", ROOT / "benchmarks" / "closed_loop.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = tmp_path / "cl"
    argv = ["--out", str(out), "--worlds", "0:eastleigh", "--routes", "1", "--seconds", "2", "--workers", "1"]
    assert bench.main([*argv, "--agent", "cm=constant-motion"]) == 0
    summary = _strict((out / "summary.json").read_text())
    assert (
        summary["agents"]["cm"]["kind"] == "constant-motion"
        and summary["agents"]["cm"]["aggregate"]["routes"] == 1
    )
    assert (out / "cm" / "world-0-eastleigh" / "results.json").is_file()
    assert "| cm | 1 |" in (out / "table.md").read_text()


# ------------------------------------------------------------------------------------------ the benchmark
def _bench():
    spec = importlib.util.spec_from_file_location("driving_bench", ROOT / "benchmarks" / "driving.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _strict(text: str):
    def bad(c):
        raise ValueError(f"non-strict JSON constant {c}")

    return json.loads(text, parse_constant=bad)


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--town", "eastleigh"], "--town eastleigh is a held-out town"),
        (["--town", "Glenmoor"], "--town glenmoor is a held-out town"),
        (["--town", "nowhere"], "unknown town 'nowhere'"),
        (["--recovery", "sometimes"], "unknown --recovery 'sometimes'"),
        (["--recovery", "none", "--dagger-rounds", "2"], "--dagger-rounds needs --recovery dagger or both"),
        (["--dagger-rounds", "0"], "--dagger-rounds must be at least 1"),
        (["--worlds", "0:eastleigh,1:ashford"], "ashford that training saw"),
        (["--town", "carrow", "--worlds", "3:carrow"], "carrow that training saw"),
        (["--worlds", "x:eastleigh"], "is not SEED or SEED:TOWN"),
        (["--minutes", "0"], "--minutes must be > 0"),
        (["--clock", "sundial"], "unknown --clock 'sundial'"),
        (["--routes", "0"], "--routes must be at least 1"),
        (["--seconds", "0.5"], "out of range"),
        (["--shares", "planning=1"], "no share for"),
    ],
)
def test_bad_arguments_are_one_line_and_write_nothing(tmp_path, capsys, argv, words):
    bench = _bench()
    out = tmp_path / "x"
    assert bench.main(["--out", str(out), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err
    assert not out.exists()


def test_compare_and_out_are_checked(tmp_path, capsys):
    bench = _bench()
    assert bench.main([]) == 2
    assert "--out is required" in capsys.readouterr().err
    assert bench.main(["--compare", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "driving.json does not exist" in err[0]


def test_training_settings_are_parsed():
    bench = _bench()
    assert bench.check_train_town(None) == "ashford" and bench.check_train_town(" Dunmore") == "dunmore"
    assert [bench.check_recovery(k) for k in ("None", "perturb", "DAGGER", "both")] == list(
        bench.RECOVERY_KINDS
    )
    assert bench.check_dagger("dagger", None) == 1 and bench.check_dagger("both", 3) == 3
    assert bench.check_dagger("perturb", None) == 0 and bench.check_dagger("none", None) == 0
    assert [bench.WORLD_PRESET[k] for k in bench.RECOVERY_KINDS] == [
        "benchmark",
        "recovery",
        "benchmark",
        "recovery",
    ]


def _agg(ds, lo, hi, outside=0.0):
    return {
        "driving_score": ds,
        "driving_score_ci95": [lo, hi],
        "infractions": {"outside_route_lanes": outside},
    }


def test_closed_loop_targets_on_hand_cases():
    """Intervals apart pass, overlapping and touching ones fail; the DS and outside-lanes bounds are inclusive;
    a missing agent fails with a note."""
    bench = _bench()
    agents = {
        "stp3": _agg(80.0, 72.0, 88.0, outside=3.0),
        "constant-velocity": _agg(60.0, 50.0, 71.9),  # apart: 72.0 > 71.9
        "ego-mlp": _agg(65.0, 55.0, 72.0),  # touching: 72.0 is not above 72.0
    }
    t = bench.closed_loop_targets(agents)
    assert [x["name"] for x in t] == [
        "DS above constant velocity's, 95 % intervals apart",
        "DS above the ego-MLP's, 95 % intervals apart",
        "DS >= 70",
        "outside route lanes <= 3 %",
    ]
    assert [x["passed"] for x in t] == [True, False, True, True]
    assert t[0]["value"] == 72.0 and t[0]["reference"] == 71.9 and t[0]["reference_ds"] == 60.0
    assert t[1]["interval"] == [72.0, 88.0] and t[1]["reference_interval"] == [55.0, 72.0]
    # overlapping although the mean is higher; DS 70 exactly passes, 69.99 fails; outside 3.01 % fails
    agents["constant-velocity"] = _agg(60.0, 40.0, 75.0)
    agents["stp3"] = _agg(70.0, 72.0, 88.0, outside=3.01)
    assert [x["passed"] for x in bench.closed_loop_targets(agents)] == [False, False, True, False]
    agents["stp3"]["driving_score"] = 69.99
    assert bench.closed_loop_targets(agents)[2]["passed"] is False
    del agents["ego-mlp"]
    t = bench.closed_loop_targets(agents)
    assert t[1]["passed"] is False and "note" in t[1] and "note" not in t[0]
    # with learning.py's seven open-loop targets after the closed-loop ones
    final = dict.fromkeys(("vehicle_iou", "drivable_iou", "future_iou", "future_pq", "l2_3s", "collision_3s"))
    base = dict.fromkeys(
        (
            "static_iou",
            "static_pq",
            "constant_velocity_l2_3s",
            "constant_velocity_collision_3s",
            "ego_mlp_collision_3s",
        )
    )
    both = bench.all_targets(agents, final, base)
    assert [x["loop"] for x in both] == ["closed"] * 4 + ["open"] * 7
    assert not any(x["passed"] for x in both[4:])  # undefined numbers fail


@pytest.fixture
def fake_steps(monkeypatch, tmp_path):
    """stp3.training.train replaced by a stand-in on a test clock (each call uses the budget it is given, writes
    last.pt and is recorded with its caches); collections advance the same clock by 4 s."""
    import stp3.training
    from data_tools import pipeline

    clock = {"t": 0.0}
    monkeypatch.setitem(stp3.training.BUDGET_CLOCKS, "test", lambda: clock["t"])
    calls, collected = [], []

    def train(cache, cfg, stage, out_dir, init=None, resume=False, time_budget_s=None, **kw):
        clock["t"] += time_budget_s
        calls.append(
            (
                stage,
                round(time_budget_s, 6),
                [str(c) for c in cache] if isinstance(cache, list) else str(cache),
                resume,
            )
        )
        ckpt = pipeline.stage_checkpoint(out_dir.parent, stage)
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        ckpt.write_bytes(b"x")
        return SimpleNamespace(step=10, checkpoint=ckpt)

    def collect(r, record):
        clock["t"] += 4.0
        collected.append(r)
        return dict(record, cost_s=4.0, cache=f"B{r}", done=True)

    monkeypatch.setattr(stp3.training, "train", train)
    return SimpleNamespace(calls=calls, collected=collected, collect=collect, runs=tmp_path / "runs")


def test_dagger_rounds_share_the_planning_budget_with_their_collections(fake_steps):
    """100 s, the benchmark's shares, two DAgger rounds; every number worked out by hand below."""
    bench = _bench()
    f = fake_steps
    state, saves = {}, []
    kw = dict(clock="test", dagger_rounds=2, collect=f.collect)
    ckpts, caches = bench.train_all(
        None, "A", f.runs, 100.0, bench.learning.LEARNING_SHARES, state, lambda: saves.append(1), **kw
    )
    # perception 100 x 0.45 = 45; prediction (100 - 45) x 0.20 / 0.55 = 20; planning P = (100 - 65) x 0.30 / 0.35
    # = 30 in 3 parts: 10 on A; round 1 collects (4 s), trains (30 - 10 - 4) / 2 = 8 on A + B1; round 2 collects
    # (4 s), trains (30 - 10 - 4 - 8 - 4) / 1 = 4 -> the 5 s floor on A + B1 + B2; ego-mlp: what is left,
    # 100 - 96 = 4 -> 5 s, on A only
    assert f.calls == [
        ("perception", 45.0, "A", False),
        ("prediction", 20.0, "A", False),
        ("planning", 10.0, "A", False),
        ("planning", 8.0, ["A", "B1"], True),
        ("planning", 5.0, ["A", "B1", "B2"], True),
        ("ego-mlp", 5.0, "A", False),
    ]
    assert f.collected == [1, 2] and [str(c) for c in caches] == ["A", "B1", "B2"]
    assert state["planning_budget_s"] == pytest.approx(30.0)
    assert [rd["records"]["planning"]["budget_s"] for rd in state["dagger"]] == pytest.approx([8.0, 5.0])
    assert set(ckpts) == {"perception", "prediction", "planning", "ego-mlp"} and saves
    state = json.loads(json.dumps(state))  # as the state file holds it

    # handed back, nothing runs again; a run killed before round 2's training trains only that, no collection
    n = len(f.calls)
    bench.train_all(None, "A", f.runs, 100.0, bench.learning.LEARNING_SHARES, state, lambda: None, **kw)
    assert len(f.calls) == n and f.collected == [1, 2]
    state["dagger"][1]["records"] = {}
    state["stages"].pop("ego-mlp")
    bench.train_all(None, "A", f.runs, 100.0, bench.learning.LEARNING_SHARES, state, lambda: None, **kw)
    # (the ego-MLP's last.pt is there: its stage continues it)
    assert f.calls[n:] == [("planning", 5.0, ["A", "B1", "B2"], True), ("ego-mlp", 5.0, "A", True)]
    assert f.collected == [1, 2]


def test_without_dagger_the_stages_get_learning_s_split(fake_steps):
    bench = _bench()
    f = fake_steps
    state = {}
    bench.train_all(
        None, "A", f.runs, 100.0, bench.learning.LEARNING_SHARES, state, lambda: None, clock="test"
    )
    assert [c[:2] for c in f.calls] == [
        ("perception", 45.0),
        ("prediction", 20.0),
        ("planning", 30.0),
        ("ego-mlp", 5.0),
    ]
    assert "dagger" not in state or state["dagger"] == []


def test_collection_clock_counts_the_drive_workers():
    """With --clock cpu a collection is charged its worker processes' CPU time too (per torch thread)."""
    import subprocess

    import torch

    bench = _bench()
    now = bench.collection_clock("cpu")
    c0 = now()
    subprocess.run(
        [
            sys.executable,
            "-c",
            "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.4: pass",
        ],
        check=True,
    )
    assert now() - c0 >= 0.35 / torch.get_num_threads()


def _fake_run(bench, folder: Path, recovery: str, ds: dict) -> None:
    folder.mkdir()
    agents = {
        n: {"kind": n, "checkpoint": None, "aggregate": _agg(v, v - 5, v + 5, 1.5)} for n, v in ds.items()
    }
    res = {
        "benchmark": {"recovery": recovery},
        "budget": {"used_s": 5400.0},
        "closed_loop": {"towns": ["eastleigh", "fairhaven"], "agents": agents},
        "targets": [{"passed": True}, {"passed": False}],
        "targets_met": 1,
    }
    (folder / "driving.json").write_text(json.dumps(res))


def test_compare_tabulates_runs_side_by_side(tmp_path, capsys):
    bench = _bench()
    _fake_run(bench, tmp_path / "none", "none", {"expert": 100.0, "stp3": 40.0})
    _fake_run(bench, tmp_path / "dagger", "dagger", {"expert": 100.0, "stp3": 62.5, "ego-mlp": 20.0})
    assert bench.main(["--compare", str(tmp_path / "none"), str(tmp_path / "dagger")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "| agent | `none` (none) | `dagger` (dagger) |"
    rows = {
        ln.split("|")[1].strip(): [c.strip() for c in ln.strip("|").split("|")[1:]]
        for ln in lines[2:]
        if ln.startswith("| ")
    }
    assert rows["stp3 DS"] == ["40.0 [35.0, 45.0]", "62.5 [57.5, 67.5]"]
    assert rows["ego-mlp DS"] == ["-", "20.0 [15.0, 25.0]"]
    assert rows["stp3 outside route lanes %"] == ["1.5", "1.5"] and rows["targets met"] == [
        "1 of 2",
        "1 of 2",
    ]


def test_the_recovery_preset_s_world_spec():
    """pipeline.world_spec of the recovery preset: the benchmark world's arguments with the perturbed share; the
    other presets' specs have no recovery keys (spec files written before them still match)."""
    from data_tools import pipeline
    from data_tools.synthetic.presets import RECOVERY_PRESETS

    rec, base = (
        pipeline.world_spec("recovery", 0, town="ashford"),
        pipeline.world_spec("benchmark", 0, town="ashford"),
    )
    assert RECOVERY_PRESETS["recovery"] == ("benchmark", "perturb", 0.5)
    assert rec.pop("recovery") == "perturb" and rec.pop("recovery_fraction") == 0.5
    assert rec.pop("preset") == "recovery" and base.pop("preset") == "benchmark" and rec == base
    assert "recovery" not in pipeline.world_spec("demo", 1, {"n_scenes": 2})


# 4 scenes of 16 samples at 64x36 (3 train, scene-0003 val), the 5 s floor per stage, 1 route of 2 s per world
SMOKE = dict(
    minutes=0.1,
    recovery="both",
    clock="wall",
    overrides=["planning.n_samples=30"],
    world_overrides={"n_scenes": 4, "samples_per_scene": 16, "image_size": (64, 36)},
    dagger_routes=1,
    dagger_seconds=2.0,
    routes=1,
    seconds=2.0,
    workers=1,
)


@pytest.mark.slow
def test_smoke_run_writes_its_outputs_and_a_rerun_resumes(tmp_path, monkeypatch):
    """The whole benchmark at its smallest (perturbed world and one DAgger round: 1.6 minutes with a rerun on the
    2-core machine, 4 under a load of 4): the outputs exist and are strict JSON, the numbers are those of the
    files they come from, and a rerun trains, collects and drives nothing again."""
    import stp3.training
    from data_tools.closed_loop import runner
    from stp3.checkpoint import load_checkpoint

    bench = _bench()
    out = tmp_path / "bench"
    res = bench.run(out, **SMOKE)
    data = _strict((out / "driving.json").read_text())
    state = _strict((out / bench.STATE_NAME).read_text())
    summary = _strict((out / "drive" / "summary.json").read_text())
    assert (out / "drive" / "driving_score.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.rglob("*.tmp-*"))  # nothing half-written left

    # the training world: perturbed scenes; the DAgger round: a recorded dataroot, its cache trained on
    world = _strict((out / "world" / "v1.0-trainval" / "scene.json").read_text())
    assert any("recovery=perturb" in s["description"] for s in world)
    (rd,) = data["budget"]["dagger"]
    rec = _strict((Path(rd["collect"]["dataroot"]) / "v1.0-trainval" / "scene.json").read_text())
    assert len(rec) == rd["collect"]["scenes"] >= 1 and all(
        "recovery=dagger" in s["description"] for s in rec
    )
    assert data["benchmark"]["planning_caches"] == [str(out / "cache"), rd["collect"]["cache"]]
    ck = load_checkpoint(out / "runs" / "planning" / "checkpoints" / "last.pt", check_config=False)
    assert ck["data_source"]["towns"] == ["ashford"] and data["benchmark"]["train_towns"] == ["ashford"]
    assert ck["step"] == rd["records"]["planning"]["step"] > state["stages"]["planning"]["step"]

    # the budget: every training call and the collection, as the state file recorded them
    used = sum(r["train_s"] for r in state["stages"].values()) + rd["records"]["planning"]["train_s"]
    assert data["budget"]["used_s"] == pytest.approx(used + rd["collect"]["cost_s"])
    assert rd["collect"]["cost_s"] > 0 and data["budget"]["stages"] == state["stages"]

    # closed loop: every agent on one route of each held-out town, the table's numbers drive_table's summary
    assert sorted(summary["agents"]) == sorted(a[0] for a in bench.AGENTS) and summary["towns"] == [
        "eastleigh",
        "fairhaven",
    ]
    for name, a in summary["agents"].items():
        assert a["aggregate"]["routes"] == 2 and data["closed_loop"]["agents"][name] == a
    assert summary["agents"]["expert"]["aggregate"]["driving_score"] == 100.0
    # the targets: 4 closed-loop by their rule on the summary, then learning.py's 7 on the final report
    rep = _strict((out / "eval" / "metrics.json").read_text())
    assert data["open_loop"]["final"]["l2_3s"] == rep["planning"]["stp3"]["stp3"]["l2_3s"]
    tg = data["targets"]
    assert [t["loop"] for t in tg] == ["closed"] * 4 + ["open"] * 7 and data["targets_met"] == sum(
        t["passed"] for t in tg
    )
    net, cv = summary["agents"]["stp3"]["aggregate"], summary["agents"]["constant-velocity"]["aggregate"]
    assert tg[0]["passed"] == (net["driving_score_ci95"][0] > cv["driving_score_ci95"][1])
    assert tg[2]["passed"] == (net["driving_score"] >= 70.0)
    md = (out / "driving.md").read_text()
    rows = [
        r
        for r in md.split("## Targets")[1].splitlines()
        if r.startswith("| ") and not r.startswith("| target")
    ]
    assert [r.strip("|").split("|")[-1].split()[0] for r in rows] == [
        "pass" if t["passed"] else "FAIL" for t in tg
    ]

    # a rerun with the same folder continues: nothing trained, collected or driven again
    def refuse(*a, **k):
        raise AssertionError("trained again")

    monkeypatch.setattr(stp3.training, "train", refuse)
    driven = []
    real = runner.run_drive
    monkeypatch.setattr(runner, "run_drive", lambda o: driven.append(o.collect) or real(o))
    res2 = bench.run(out, **SMOKE)
    assert driven == [None] * len(bench.AGENTS) * 2  # the closed-loop folders, resumed; no collection
    assert res2["budget"] == res["budget"] and res2["closed_loop"]["agents"] == res["closed_loop"]["agents"]
    # ... and other training settings are refused before any work
    from stp3.errors import UserError

    with pytest.raises(UserError, match="other settings"):
        bench.run(out, **{**SMOKE, "recovery": "perturb"})
