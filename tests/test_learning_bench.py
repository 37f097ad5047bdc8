"""benchmarks/learning.py at a minimal size: a 4-scene demo-preset world, a few seconds per stage.

The outputs are checked against independent truth: learning.json's final numbers against the evaluation report
the run wrote (eval/metrics.json, the `stp3 eval` path), and every target's pass / fail against the benchmark's
thresholds recomputed here from those numbers, in learning.json and in learning.md's table alike.
"""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import pytest

from stp3.errors import UserError

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("learning_bench", ROOT / "benchmarks" / "learning.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# 16 samples: the shortest scene an event scenario accepts; 4 scenes: 3 train, 1 val (scene-0103)
WORLD = {"n_scenes": 4, "samples_per_scene": 16}
OVERRIDES = ["planning.n_samples=30"]  # the planner's sampled trajectories dominate an evaluation on 2 cores


def _strict(text: str):
    def bad(c):
        raise ValueError(f"non-strict JSON constant {c}")

    return json.loads(text, parse_constant=bad)


def _expected_pass(name: str, value, ref) -> bool:
    """The rule of target ``name`` (written out independently of the script's table)."""
    if value is None:
        return False
    if name.startswith("vehicle IoU"):
        return value >= 40.0
    if name.startswith("drivable"):
        return value >= 85.0
    if ref is None:
        return False
    if name.startswith("future"):
        return value > ref
    if name.startswith("collision"):
        return value < ref
    if name.startswith("L2"):
        return value <= ref
    raise AssertionError(f"unknown target {name}")


@pytest.mark.slow
def test_learning_benchmark_outputs(tmp_path):
    bench = _bench()
    out = tmp_path / "bench"
    res = bench.run(out, minutes=0.3, world="demo", overrides=OVERRIDES, eval_every=0, world_overrides=WORLD)

    data = _strict((out / "learning.json").read_text())
    assert data["benchmark"]["world"] == "demo"
    assert set(data["curves"]) == {"perception", "prediction", "planning", "ego-mlp"}
    for stage, pts in data["curves"].items():
        assert pts, stage  # at least the stage-end evaluation
        steps = [p["step"] for p in pts]
        assert steps == sorted(steps) and steps[-1] == data["benchmark"]["steps"][stage] >= 1
    # only the stages that produce a metric have it on their curve
    assert data["curves"]["perception"][-1]["future_iou"] is None
    assert data["curves"]["perception"][-1]["vehicle_iou"] is not None
    assert data["curves"]["prediction"][-1]["future_pq"] is not None
    assert data["curves"]["planning"][-1]["l2_3s"] is not None
    assert data["curves"]["ego-mlp"][-1]["ego_l2_3s"] is not None

    # the final numbers are those of the evaluation report (stp3 eval's metrics.json)
    rep = _strict((out / "eval" / "metrics.json").read_text())
    f, b = data["final"], data["baselines"]
    st = rep["planning"]["stp3"]
    assert f["vehicle_iou"] == rep["perception"]["vehicle"]
    assert f["drivable_iou"] == rep["perception"]["drivable_area"]
    assert f["future_iou"] == rep["prediction"]["iou"] and f["future_pq"] == rep["prediction"]["pq"]
    assert (
        b["static_iou"] == rep["prediction"]["static_iou"]
        and b["static_pq"] == rep["prediction"]["static_pq"]
    )
    assert f["l2_3s"] == st["stp3"]["l2_3s"] and f["collision_3s"] == st["stp3"]["collision_box_3s"]
    assert b["constant_velocity_l2_3s"] == st["constant_velocity"]["l2_3s"]
    assert b["constant_velocity_collision_3s"] == st["constant_velocity"]["collision_box_3s"]
    assert b["ego_mlp_collision_3s"] == st["ego_mlp"]["collision_box_3s"]
    assert "planning_breakdown" in rep and data["breakdown"] == rep["planning_breakdown"]

    # one row per target, pass / fail by its rule on the numbers above
    refs = {
        "vehicle IoU": None,
        "drivable": None,
        "future vehicle IoU": b["static_iou"],
        "future vehicle PQ": b["static_pq"],
        "collision 3 s (stp3, box) < constant velocity": b["constant_velocity_collision_3s"],
        "collision 3 s (stp3, box) < ego-MLP": b["ego_mlp_collision_3s"],
        "L2": None if b["constant_velocity_l2_3s"] is None else 1.5 * b["constant_velocity_l2_3s"],
    }
    vals = [
        f["vehicle_iou"],
        f["drivable_iou"],
        f["future_iou"],
        f["future_pq"],
        f["collision_3s"],
        f["collision_3s"],
        f["l2_3s"],
    ]
    tg = data["targets"]
    assert len(tg) == 7
    for t, (prefix, ref), v in zip(tg, refs.items(), vals):
        assert t["name"].startswith(prefix)
        assert t["value"] == v
        assert t["passed"] == _expected_pass(t["name"], v, ref), t

    # learning.md: a targets row per target, its pass / FAIL as in learning.json
    md = (out / "learning.md").read_text()
    table = md.split("## Targets")[1].split("\n\n")[1]
    rows = [r for r in table.splitlines() if r.startswith("| ") and not r.startswith("| target")]
    assert len(rows) == len(tg)
    for r, t in zip(rows, tg):
        cells = [c.strip() for c in r.strip("|").split("|")]
        assert cells[0] == t["name"]
        assert cells[3].split()[0] == ("pass" if t["passed"] else "FAIL")
    assert "## Planning by scenario and command" in md  # the demo preset's scenes carry scenario labels

    # learning.png: a PNG of the six panels
    png = out / "learning.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image as mpimg

    h, w = mpimg.imread(png).shape[:2]
    assert w > h > 300
    assert data["benchmark"]["panels"] == [t for _, t, _ in bench.METRICS] and len(bench.METRICS) == 6
    assert not list(out.glob("*.tmp-*")) and not list(out.glob("**/*.tmp-*"))  # nothing half-written left

    # a rerun with the same folder continues: every stage is done, so nothing is trained again
    res2 = bench.run(out, minutes=0.3, world="demo", overrides=OVERRIDES, eval_every=0, world_overrides=WORLD)
    assert res2["benchmark"]["steps"] == res["benchmark"]["steps"]
    assert res2["curves"] == res["curves"]
    # ... and one with other settings is refused before any work
    with pytest.raises(UserError, match="other settings"):
        bench.run(
            out,
            minutes=0.3,
            world="demo",
            overrides=["planning.n_samples=60"],
            eval_every=0,
            world_overrides=WORLD,
        )


def test_learning_benchmark_bad_arguments(tmp_path, capsys):
    bench = _bench()
    assert bench.main(["--out", str(tmp_path / "x"), "--minutes", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(r"--minutes must be > 0", err[0])
    assert bench.main(["--out", str(tmp_path / "x"), "--minutes", "1", "--eval-every", "-1"]) == 2
    assert "--eval-every" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()  # nothing written for a bad command line


def test_targets_rule_hand_cases():
    """Hand-made numbers: the boundary cases of each rule and undefined numbers."""
    bench = _bench()
    final = {
        "vehicle_iou": 40.0,
        "drivable_iou": 84.9,
        "future_iou": 30.0,
        "future_pq": 20.0,
        "l2_3s": 1.5,
        "collision_3s": 0.0,
    }
    base = {
        "static_iou": 30.0,
        "static_pq": 19.0,
        "constant_velocity_l2_3s": 1.0,
        "constant_velocity_collision_3s": 0.0,
        "ego_mlp_collision_3s": 2.0,
    }
    got = [t["passed"] for t in bench.targets(final, base)]
    # 40 >= 40; 84.9 < 85; 30 not > 30; 20 > 19; 0 not < 0; 0 < 2; 1.5 <= 1.5 x 1.0
    assert got == [True, False, False, True, False, True, True]
    final["l2_3s"] = 1.51
    base["ego_mlp_collision_3s"] = None
    t = bench.targets(final, base)
    assert [x["passed"] for x in t][5:] == [False, False]
    assert "note" in t[5] and "note" not in t[6]


def test_shares_parse_and_refuse():
    """--shares: normalised to fractions in the demo's stage order; every malformed text is one clear error."""
    bench = _bench()
    got = bench.parse_shares("planning=30,perception=45,ego-mlp=5,prediction=20")
    assert list(got) == ["perception", "prediction", "planning", "ego-mlp"]
    assert got == pytest.approx({"perception": 0.45, "prediction": 0.20, "planning": 0.30, "ego-mlp": 0.05})
    for text, msg in (
        ("perception=45,prediction=20,planning=30", "no share for ego-mlp"),
        ("perception=45,perception=1,prediction=20,planning=30,ego-mlp=5", "given twice"),
        ("perception=0,prediction=20,planning=30,ego-mlp=5", "positive number"),
        ("perception=x,prediction=20,planning=30,ego-mlp=5", "positive number"),
        ("percept=45,prediction=20,planning=30,ego-mlp=5", "STAGE=NUMBER"),
    ):
        with pytest.raises(UserError, match=msg):
            bench.parse_shares(text)


def test_bad_shares_on_the_command_line(tmp_path, capsys):
    bench = _bench()
    assert bench.main(["--out", str(tmp_path / "x"), "--minutes", "1", "--shares", "planning=1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no share for" in err[0]
    assert not (tmp_path / "x").exists()


def test_planning_stage_trains_only_the_heads_and_the_planner():
    """The benchmark's recipe freezes everything below the decoder's heads in planning (PLANNING_FROZEN): a module
    renamed in the network must fail here, not in the middle of an hour's run."""
    from stp3.builders import build_model
    from stp3.config import load_config

    bench = _bench()
    cfg = load_config("tiny", bench.BASE_OVERRIDES)
    model = build_model(cfg, "planning")
    trained = {".".join(n.split(".")[:2]) for n, p in model.named_parameters() if p.requires_grad}
    assert trained == {"decoder.heads", "planner.refiner"}
    assert all(p.requires_grad for p in build_model(cfg, "prediction").parameters())


def test_curve_point_reads_the_typed_report():
    """point_from_report / baselines_from_report read an EvaluationReport (here one of a parsed metrics.json): a
    perception checkpoint's report has no prediction section and plans nothing, so those numbers are None."""
    from stp3.evaluation import EvaluationReport

    data = {
        "split": "val",
        "cache": "c",
        "protocols": ["stp3"],
        "checkpoint": {
            "path": "p.pt",
            "stage": "perception",
            "step": 3,
            "config_hash": "h",
            "preset": "tiny",
        },
        "ego_mlp_checkpoint": None,
        "samples": {"evaluated": 5, "skipped": 1, "skipped_reasons": {"why": 1}},
        "perception": {"vehicle": 41.5, "drivable_area": None, "mean": 20.0},
        "prediction": None,
        "evaluate_py": {"vehicle_iou": 1.0, "frames": 1.0},
        "planning": {"stp3": {"constant_velocity": {"l2_3s": 2, "collision_box_3s": 0.5}}},
        "undefined": {"perception.drivable_area": "no cell"},
        "demo": {"steps": {"perception": 3}},
    }
    report = EvaluationReport.from_json(data)
    assert report.to_json() == data and report.extra == {"demo": {"steps": {"perception": 3}}}
    bench = _bench()
    point = bench.point_from_report(report)
    assert point["vehicle_iou"] == 41.5 and point["drivable_iou"] is None
    assert point["future_iou"] is None and point["l2_3s"] is None and point["ego_l2_3s"] is None
    base = bench.baselines_from_report(report)
    assert base["constant_velocity_l2_3s"] == 2.0 and isinstance(base["constant_velocity_l2_3s"], float)
    assert base["static_iou"] is None and base["ego_mlp_collision_3s"] is None


# ------------------------------------------------------------------------------------------------ towns
def test_eval_town_that_is_the_training_town_is_refused(tmp_path, capsys):
    """An evaluation town training saw, or an unknown one, is one line and a non-zero exit before anything is
    written; run() refuses the same."""
    bench = _bench()
    out = tmp_path / "x"
    for argv, msg in (
        (["--town", "ashford", "--eval-town", "eastleigh,ashford"], "ashford that training saw"),
        (
            ["--town", "Dunmore", "--eval-town", "fairhaven", "--eval-town", "dunmore"],
            "dunmore that training saw",
        ),
        (["--eval-town", "nowhere"], "unknown town 'nowhere'"),
        (["--town", "nowhere", "--eval-town", "eastleigh"], "unknown town 'nowhere'"),
    ):
        assert bench.main(["--out", str(out), "--minutes", "1", *argv]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], (argv, err)
        assert not out.exists(), argv
    with pytest.raises(UserError, match="carrow that training saw"):
        bench.run(out, minutes=1, town="carrow", eval_towns=["carrow"], world_overrides=WORLD)
    assert not out.exists()


def test_town_arguments_parse():
    """--eval-town values: names or comma lists, any case, each once in the order given; the default training
    layout is the seed's own ("seed-S"), which no named town is."""
    bench = _bench()
    assert bench.parse_towns(["Eastleigh,fairhaven", " eastleigh ", "ashford,"]) == [
        "eastleigh",
        "fairhaven",
        "ashford",
    ]
    assert bench.parse_towns([]) == [] and bench.parse_towns("fairhaven,eastleigh") == [
        "fairhaven",
        "eastleigh",
    ]
    assert bench.check_towns(None, ["eastleigh", "carrow"], 3) == (None, ["eastleigh", "carrow"], "seed-3")
    assert bench.check_towns("ashford", ["eastleigh"], 0) == ("ashford", ["eastleigh"], "ashford")


def _world_truth(root: Path) -> dict:
    """Scenes, samples and town of a world written by stp3 synth, read from its devkit tables."""
    (version,) = [p for p in root.iterdir() if p.name.startswith("v1.0")]
    scenes = json.loads((version / "scene.json").read_text())
    samples = json.loads((version / "sample.json").read_text())
    per_scene = {s["token"]: 0 for s in scenes}
    for s in samples:
        per_scene[s["scene_token"]] += 1
    towns = {t for s in scenes for t in re.findall(r"town=([\w-]+)", s["description"])}
    return {
        "scenes": len(scenes),
        "samples": len(samples),
        "per_scene": list(per_scene.values()),
        "towns": towns,
    }


# 2 scenes: 1 train, 1 val, so that "all scenes" of a held-out world differs from its val split
TOWN_WORLD = {"n_scenes": 2, "samples_per_scene": 16}


@pytest.mark.slow
def test_held_out_town_evaluation(tmp_path, monkeypatch):
    """Train on the seed's own layout, evaluate on eastleigh too: the held-out section counts every scene and sample
    of the eastleigh world the run generated, its numbers are those of its evaluation report, and a rerun reuses
    the world, the cache and the evaluation."""
    bench = _bench()
    from stp3.config import load_config

    out = tmp_path / "bench"
    kw = dict(minutes=0.1, world="demo", overrides=OVERRIDES, eval_every=0, world_overrides=TOWN_WORLD)
    res = bench.run(out, eval_towns=["eastleigh"], **kw)
    data = _strict((out / "learning.json").read_text())
    b = data["benchmark"]
    assert b["town"] == "seed-0" and b["eval_towns"] == ["eastleigh"] and b["train_towns"] == ["seed-0"]
    assert set(data["heldout"]) == {"eastleigh"}
    h = data["heldout"]["eastleigh"]

    # independent truth: the worlds as written (devkit tables)
    train_world = _world_truth(out / "world")
    truth = _world_truth(out / "heldout" / "eastleigh" / "world")
    assert train_world["towns"] == {"seed-0"} and truth["towns"] == {"eastleigh"}
    assert h["scenes"] == truth["scenes"] == TOWN_WORLD["n_scenes"]
    assert h["samples"] == truth["samples"]
    cfg = load_config("tiny", [*bench.BASE_OVERRIDES, *OVERRIDES])
    S = cfg.time.receptive_field + cfg.future_frames(True)  # frames of one planning window
    assert h["windows"] == sum(n - S + 1 for n in truth["per_scene"]) > b["val_windows"]

    # its numbers are those of its own report (same evaluation, protocol all, the ego-MLP beside it)
    rep = _strict((out / "heldout" / "eastleigh" / "eval" / "metrics.json").read_text())
    assert rep["samples"]["evaluated"] == h["windows"] and rep["protocols"] == ["stp3", "uniad"]
    assert rep["checkpoint"]["stage"] == "planning" and rep["ego_mlp_checkpoint"]["stage"] == "ego-mlp"
    st = rep["planning"]["stp3"]
    f, base = h["final"], h["baselines"]
    assert f["vehicle_iou"] == rep["perception"]["vehicle"] and f["future_pq"] == rep["prediction"]["pq"]
    assert f["l2_3s"] == st["stp3"]["l2_3s"] and f["collision_3s"] == st["stp3"]["collision_box_3s"]
    assert base["static_iou"] == rep["prediction"]["static_iou"]
    assert base["constant_velocity_l2_3s"] == st["constant_velocity"]["l2_3s"]
    assert base["ego_mlp_collision_3s"] == st["ego_mlp"]["collision_box_3s"]
    assert [t["name"] for t in h["targets"]] == [t["name"] for t in data["targets"]]
    for t in h["targets"]:
        assert t["passed"] == _expected_pass(t["name"], t["value"], t["reference"]), t

    # learning.md: the held-out table next to the training town's numbers, with the change
    md = (out / "learning.md").read_text()
    part = md.split("### `eastleigh`")[1]
    assert part.startswith(f": {truth['scenes']} scenes, {truth['samples']} samples, {h['windows']} windows")
    rows = [
        r for r in part.split("\n\n")[1].splitlines() if r.startswith("| ") and not r.startswith("| metric")
    ]
    assert len(rows) == len(bench.HELDOUT_ROWS)
    cells = [c.strip() for c in rows[0].strip("|").split("|")]  # vehicle IoU, ST-P3
    assert cells[:2] == ["vehicle IoU (%)", "ST-P3"]
    assert float(cells[2]) == round(data["final"]["vehicle_iou"], 1) and float(cells[3]) == round(
        f["vehicle_iou"], 1
    )
    assert float(cells[4]) == pytest.approx(f["vehicle_iou"] - data["final"]["vehicle_iou"], abs=0.051)

    # a rerun reuses the held-out world, cache and evaluation: the only evaluation is the training town's report
    import stp3.evaluation

    stamp = {p: p.stat().st_mtime_ns for p in (out / "heldout" / "eastleigh").rglob("*") if p.is_file()}
    calls = []
    real = stp3.evaluation.evaluate
    monkeypatch.setattr(stp3.evaluation, "evaluate", lambda *a, **k: calls.append(a[1]) or real(*a, **k))
    res2 = bench.run(out, eval_towns=["eastleigh"], **kw)
    assert [Path(c) for c in calls] == [out / "cache"]
    assert res2["heldout"] == res["heldout"] and res2["benchmark"]["steps"] == res["benchmark"]["steps"]
    assert {p: p.stat().st_mtime_ns for p in stamp} == stamp
    assert _strict((out / "learning.json").read_text())["heldout"] == data["heldout"]
