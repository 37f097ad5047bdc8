"""Recovery data (data_tools/closed_loop/collect.py, docs/closed_loop.md): perturbed drives written by
``stp3 synth --recovery perturb`` and DAgger drives written by ``stp3 drive --collect`` are nuScenes dataroots that
the devkit loads and ``stp3 preprocess`` caches; ``SequenceDataset`` masks exactly the planning targets whose time
from the present overlaps what the expert did not drive (the expected sets computed here from the perturbation's
start and length and from the takeover windows, not from the description's expert= field); the planning losses and
metrics ignore a sample without targets; several caches train side by side."""

import json
import math

import numpy as np
import pytest
import torch

from stp3.config import load_config


def _run(*args):
    from stp3cli.main import main

    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    assert e.value.code == 0, args


def _cli(capsys, *args):
    from stp3cli.main import main

    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    cap = capsys.readouterr()
    return e.value.code, cap.err


def _scenes(root, version):
    return json.loads((root / version / "scene.json").read_text())


WORLD = dict(version="v1.0-mini", n_scenes=2, samples_per_scene=20, image_size=(64, 36), seed=2)


@pytest.fixture(scope="module")
def perturbed(tmp_path_factory):
    """What stp3 synth --recovery perturb --recovery-fraction 1 writes (2 scenes x 20 samples at 64x36, seed 2:
    the train scene perturbed, the val scene not; a coarse LiDAR to keep it quick), its tiny cache, and an
    untouched copy of the world's truth."""
    import copy

    from data_tools.closed_loop.collect import perturbed_world
    from data_tools.synthetic.truth import build_world
    from data_tools.synthetic.writer import write_world

    tmp = tmp_path_factory.mktemp("recovery")
    root, cache = tmp / "world", tmp / "cache"
    summary = build_world(**WORLD, lidar_azimuths=256)
    pristine = copy.deepcopy(summary.scenes)
    specs = perturbed_world(summary, 1.0)
    write_world(summary, root)
    _run("preprocess", "--dataroot", root, "--version", "v1.0-mini", "--out", cache, "--config", "tiny",
         "--no-progress", "--cache-images")  # fmt: skip
    return root, cache, summary, pristine, specs


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """stp3 drive --collect: constant velocity on a route of 10 s at 64x36, and the recorded drive's cache."""
    tmp = tmp_path_factory.mktemp("dagger")
    root, cache, run = tmp / "collected", tmp / "cache", tmp / "drive"
    _run("drive", "--world", "synthetic:0", "--agent", "constant-velocity", "--routes", 1, "--seconds", 10,
         "--image-size", "64x36", "--out", run, "--collect", root)  # fmt: skip
    _run("preprocess", "--dataroot", root, "--version", "v1.0-trainval", "--out", cache, "--config", "tiny",
         "--no-progress", "--cache-images")  # fmt: skip
    return root, cache, run


def _perturb_field(description):
    """'shift:+1.20m@6.00+1.50s' -> (6.0, 1.5)."""
    from stp3.data.description import parse_description

    spec = parse_description(description)["perturb"]
    start, length = spec.split("@")[1].rstrip("s").split("+")
    return float(start), float(length)


# ---------------------------------------------------------------------------------------------- units


def test_recorded_track_is_its_log_and_the_script_before_it():
    from data_tools.closed_loop.collect import RecordedTrack
    from data_tools.synthetic.world import Path, Track

    path = Path(np.stack([np.linspace(0, 100, 501), np.zeros(501)], -1))
    times = np.arange(-1.0, 12.0, 0.05)
    script = Track(path, times, 5.0 + 4.0 * (times - times[0]))
    t = np.arange(40, 81) * 0.05  # 2 s .. 4 s
    rows = np.stack([np.full(41, 20.0) + t, 0.5 * t, 0.1 * t, np.full(41, 1.0), np.full(41, 0.02), 0 * t], -1)
    rec = RecordedTrack(script, t, rows)
    st = rec.state(t)
    assert np.allclose(st["xy"], rows[:, :2]) and np.allclose(st["yaw"], rows[:, 2])
    mid = rec.state([2.025])  # linear between substeps, as the loop's cameras saw it
    assert np.allclose(mid["xy"][0], (rows[0, :2] + rows[1, :2]) / 2)
    before = rec.state([0.5, 1.0])
    assert np.allclose(before["xy"], script.state([0.5, 1.0])["xy"])
    after = rec.state([4.5])  # on along the last arc (curvature 0.02) at 1 m/s
    x, y, yaw = rows[-1, :3]
    yaw1 = yaw + 0.02 * 0.5
    want = (x + (math.sin(yaw1) - math.sin(yaw)) / 0.02, y - (math.cos(yaw1) - math.cos(yaw)) / 0.02)
    assert np.allclose(after["xy"][0], want) and after["yaw"][0] == pytest.approx(yaw1)
    assert rec.times is script.times and rec.path is script.path


def test_expert_intervals_of_a_trace():
    from data_tools.closed_loop.collect import driven_intervals
    from stp3.data.description import expert_drove, format_intervals, parse_intervals

    t = np.arange(36, 101) * 0.05  # 1.8 .. 5.0 s
    driver = np.array(["expert"] * len(t), dtype=object)
    driver[(t > 2.5 + 1e-9) & (t <= 3.0 + 1e-9)] = "perturb"  # the states 2.55 .. 3.0: the motion 2.5 -> 3.0
    driver[t > 4.0 + 1e-9] = "constant-velocity"
    iv = driven_intervals(t, driver, 0.0, 5.0)
    assert iv == [(0.0, 2.5), (3.0, 4.0)]
    assert parse_intervals(format_intervals(iv)) == iv == parse_intervals("0.00-2.50, 3.00-4.00")
    assert expert_drove(2.0, [2.5, 3.0], iv) == [True, False]
    assert expert_drove(3.0, [3.5, 4.0, 4.5], iv) == [True, True, False]
    assert expert_drove(0.0, [9.0], None) == [True]
    with pytest.raises(ValueError):
        parse_intervals("3.0-2.0")


def test_planning_losses_and_metrics_ignore_a_sample_without_targets():
    from stp3.metrics.planning import PlanningMetrics
    from stp3.models.baselines import EgoMLPLoss
    from stp3.models.planning.loss import planning_loss

    torch.manual_seed(0)
    B, K, T = 3, 5, 6
    out = {
        "trajectories": torch.randn(B, K, T, 3),
        "refined_trajectory": torch.randn(B, T, 3),
        "cost_steps": torch.rand(B, K, T),
        "expert_cost_steps": torch.rand(B, T),
        "cost_trajectory": torch.rand(B, K),
        "expert_cost_trajectory": torch.rand(B) + 2.0,  # the margin of a target-free sample would not be 0
    }
    gt = torch.randn(B, T, 3)
    mask = torch.ones(B, T, dtype=torch.bool)
    mask[1] = False
    mask[2, 3:] = False
    keep = [0, 2]
    for form in ("toolkit", "reference"):
        full = planning_loss(out, gt, mask, formulation=form)
        alone = planning_loss({k: v[keep] for k, v in out.items()}, gt[keep], mask[keep], formulation=form)
        for k in full:
            assert float(full[k]) == pytest.approx(float(alone[k]), rel=1e-6), (form, k)
        none = planning_loss(out, gt, torch.zeros(B, T, dtype=torch.bool), formulation=form)
        assert all(float(v) == 0.0 for v in none.values())
        every = planning_loss(out, gt, torch.ones(B, T, dtype=torch.bool), formulation=form)
        assert all(torch.isfinite(v) for v in every.values())
    ego = EgoMLPLoss()
    a = ego(
        {"refined_trajectory": out["refined_trajectory"]}, {"gt_trajectory": gt, "gt_trajectory_mask": mask}
    )
    b = ego(
        {"refined_trajectory": out["refined_trajectory"][keep]},
        {"gt_trajectory": gt[keep], "gt_trajectory_mask": mask[keep]},
    )
    assert float(a["l1"]) == pytest.approx(float(b["l1"]))
    cfg = load_config("tiny")
    X, Y = cfg.bev_size
    occ = torch.zeros(B, T, X, Y, dtype=torch.bool)
    m_full, m_alone = PlanningMetrics.from_config(cfg), PlanningMetrics.from_config(cfg)
    m_full.update(out["refined_trajectory"], gt, mask, occ, occ)
    m_alone.update(out["refined_trajectory"][keep], gt[keep], mask[keep], occ[keep], occ[keep])
    assert json.dumps(m_full.compute()) == json.dumps(m_alone.compute())


# ---------------------------------------------------------------------------------------------- perturbed drives


def test_perturbed_world_is_deterministic_and_leaves_the_val_scene_alone(perturbed):
    """The dataroot's ego poses are those of the same world perturbed again from its untouched truth:
    deterministic per seed; the val scene is the world's own drive; every train scene was perturbed (its drive
    leaves the script's by at least 0.3 m)."""
    import dataclasses

    from nuscenes.nuscenes import NuScenes

    from data_tools.closed_loop.collect import perturbed_world

    root, _, written, pristine, specs_written = perturbed
    nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)  # the devkit loads it
    summary = dataclasses.replace(written, scenes=pristine)
    script = {sc.name: sc.world.ego for sc in summary.scenes}
    specs = perturbed_world(summary, 1.0)
    assert specs == specs_written and len(specs) == 1 and all(specs.values())
    for sc in summary.scenes:
        rec = next(s for s in nusc.scene if s["name"] == sc.name)
        token, poses = rec["first_sample_token"], []
        while token:
            sample = nusc.get("sample", token)
            lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
            poses.append(nusc.get("ego_pose", lidar["ego_pose_token"])["translation"][:2])
            token = sample["next"]
        want = np.array([sc.world.ego_pose(float(t))[:2, 3] for t in sc.world.key_times])
        assert np.allclose(np.array(poses), want, atol=1e-6), sc.name
        off = np.linalg.norm(want - script[sc.name].state(sc.world.key_times)["xy"], axis=1).max()
        if sc.split == "val":
            assert "recovery=" not in rec["description"] and off == 0.0
        else:
            assert (
                f"perturb={specs[sc.name]}" in rec["description"] and "recovery=perturb" in rec["description"]
            )
            assert off >= 0.3, (sc.name, off)


def test_gt_mask_is_false_exactly_for_futures_overlapping_the_perturbation(perturbed):
    from stp3.data.dataset import SequenceDataset

    cache = perturbed[1]
    cfg = load_config("tiny")
    ds = SequenceDataset(cache, cfg, "train", planning=True, images="none")
    stretch = {r.attrs["scene_name"]: _perturb_field(r.attrs["description"]) for r in ds.scenes}
    assert len(stretch) == 1
    seen = {"full": 0, "part": 0, "none": 0}
    for idx, (si, p) in enumerate(ds.windows):
        a, length = stretch[ds.scenes[si].attrs["scene_name"]]
        t = 0.5 * p
        # valid: the whole of [t, t + 0.5 k] lies before the stretch or after it
        want = np.array(
            [t + 0.5 * k <= a + 1e-9 or t >= a + length - 1e-9 for k in range(1, cfg.planning.horizon + 1)]
        )
        got = ds[idx]["gt_trajectory_mask"].numpy()
        assert (got == want).all(), (si, p, got, want)
        seen["full" if want.all() else "none" if not want.any() else "part"] += 1
    assert min(seen.values()) > 0, seen


# ---------------------------------------------------------------------------------------------- DAgger


def test_drive_collect_writes_a_dataroot_with_the_takeovers(collected):
    from nuscenes.nuscenes import NuScenes

    from stp3.data.description import expert_intervals

    root, _, run = collected
    info = json.loads((root / "collect.json").read_text())
    assert info["agent"] == "constant-velocity" and info["recovery"] == "dagger" and len(info["scenes"]) == 1
    nusc = NuScenes(version="v1.0-trainval", dataroot=str(root), verbose=False)
    assert len(nusc.scene) == 1
    for s, m in zip(_scenes(root, "v1.0-trainval"), info["scenes"]):
        assert "recovery=dagger" in s["description"] and "agent=constant-velocity" in s["description"]
        assert m["takeovers"] and all(b - a == pytest.approx(4.0) for a, b in m["takeovers"])  # T + R - 1
        # the script before the takeover (its latency substep included), then each window from its keyframe
        # to one substep after it (the agent's control takes effect then)
        want = [(0.0, 2.05)] + [(a, min(b + 0.05, 12.9)) for a, b in m["takeovers"]]  # driven to 12.9 s
        got = expert_intervals(s["description"])
        assert len(got) == len(want) and np.allclose(got, want)
    assert json.loads((run / "run.json").read_text())["collect"] == 1


def test_dagger_presents_left_by_the_agent_have_the_expert_s_full_future(collected):
    from stp3.data.dataset import SequenceDataset

    root, cache, _ = collected
    info = json.loads((root / "collect.json").read_text())
    cfg = load_config("tiny")
    ds = SequenceDataset(cache, cfg, "train", planning=True, images="none")
    windows = {m["scene"]: m["takeovers"] for m in info["scenes"]}
    R = cfg.time.receptive_field
    full = 0
    for idx, (si, p) in enumerate(ds.windows):
        t = 0.5 * p
        mask = ds[idx]["gt_trajectory_mask"].numpy()
        for a, _ in windows[ds.scenes[si].attrs["scene_name"]]:
            if a - 1e-9 <= t <= a + 0.5 * (R - 1) + 1e-9:  # the R presents of a takeover: all the expert's
                assert mask.all(), (t, mask)
                full += 1
            if a - 2.0 - 1e-9 <= t < a - 1e-9:  # the agent drove on from here: nothing to imitate
                assert not mask.any(), (t, mask)
    assert full >= R


def test_several_caches_train_side_by_side(perturbed, collected, tmp_path):
    from stp3.data.dataset import SequenceDataset

    cache_p = perturbed[1]
    _, cache_d, _ = collected
    cfg = load_config("tiny")
    both = SequenceDataset([cache_p, cache_d], cfg, "train", planning=True)
    one = [SequenceDataset(c, cfg, "train", planning=True) for c in (cache_p, cache_d)]
    assert len(both) == sum(len(d) for d in one) and both.images == "cache"
    assert torch.equal(both[len(one[0])]["gt_trajectory_mask"], one[1][0]["gt_trajectory_mask"])
    _run("train", "--cache", cache_p, "--cache", cache_d, "--config", "tiny", "--stage", "ego-mlp",
         "--out", tmp_path / "run", "--max-steps", 2, "--no-progress")  # fmt: skip
    assert (tmp_path / "run" / "checkpoints" / "last.pt").is_file()


def test_bad_recovery_settings_give_one_line(tmp_path, capsys):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    base = ["drive", "--world", "synthetic:0", "--agent", "constant-velocity", "--out", tmp_path / "d"]
    for extra, words in (
        (["--collect", tmp_path / "full"], "exists and is not empty"),
        (["--collect", tmp_path / "c", "--reactive"], "drop --reactive"),
        (["--collect", tmp_path / "c", "--step-limit", 2], "drop --step-limit"),
        (["--collect", tmp_path / "d" / "c"], "lies inside"),
    ):
        code, err = _cli(capsys, *base, *extra)
        assert code != 0 and err.strip().count("\n") == 0 and words in err, (extra, err)
    assert not (tmp_path / "d").exists() and not (tmp_path / "c").exists()
    synth = ["synth", "--out", tmp_path / "w", "--scenes", 2, "--image-size", "64x36"]
    for extra, words in (
        (["--recovery", "perturb", "--recovery-fraction", 2], "out of range"),
        (["--recovery-fraction", 0.5], "needs --recovery perturb"),
    ):
        code, err = _cli(capsys, *synth, *extra)
        assert code != 0 and err.strip().count("\n") == 0 and words in err, (extra, err)
    assert not (tmp_path / "w").exists()


@pytest.mark.slow
def test_synth_recovery_preset_and_option_from_the_command_line(tmp_path):
    """stp3 synth --recovery perturb writes the perturbed world (the descriptions say so); --preset recovery is
    the benchmark world with --recovery perturb --recovery-fraction 0.5 (options given win)."""
    from data_tools.synthetic.presets import RECOVERY_PRESETS

    root = tmp_path / "w"
    _run("synth", "--out", root, "--scenes", 3, "--samples-per-scene", 20, "--image-size", "64x36", "--seed", 2,
         "--recovery", "perturb", "--recovery-fraction", 1)  # fmt: skip
    desc = [s["description"] for s in _scenes(root, "v1.0-mini")]
    assert sum("recovery=perturb" in d and "expert=" in d for d in desc) >= 1
    assert RECOVERY_PRESETS["recovery"] == ("benchmark", "perturb", 0.5)


@pytest.mark.slow
def test_collecting_with_the_network_records_its_checkpoint(tmp_path):
    """The model agent (a tiny planning checkpoint, random weights) collects one 8 s route; the scene and
    collect.json name the checkpoint by its SHA-256."""
    from stp3.builders import build_model
    from stp3.checkpoint import save_checkpoint
    from stp3.config import config_to_dict
    from stp3.files import file_sha256

    cfg = load_config("tiny", ["planning.n_samples=30"])
    torch.manual_seed(0)
    ckpt = tmp_path / "planning.pt"
    save_checkpoint(
        ckpt,
        {
            "model": build_model(cfg, "planning").state_dict(),
            "config": config_to_dict(cfg),
            "stage": "planning",
            "step": 0,
            "data_source": {"images": "cache", "jpeg_quality": 95},
        },
    )
    root = tmp_path / "collected"
    _run("drive", "--world", "synthetic:0", "--agent", "model", "--checkpoint", ckpt, "--routes", 1,
         "--seconds", 8, "--image-size", "64x36", "--out", tmp_path / "run", "--collect", root)  # fmt: skip
    sha = file_sha256(ckpt)
    info = json.loads((root / "collect.json").read_text())
    assert info["checkpoint_sha256"] == sha and info["scenes"][0]["takeovers"]
    assert f"agent=model@{sha[:12]}" in _scenes(root, "v1.0-trainval")[0]["description"]
