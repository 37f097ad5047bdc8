"""End to end on the small synthetic world: train every stage a few steps, eval, predict; files as documented.

Expected counts come from the world itself (16 samples per scene; scene-0103 is the only val scene of v1.0-mini
in this world), not from the code under test.
"""

import json
import math

import cv2
import numpy as np
import pytest
import torch

from stp3.training import read_metrics
from stp3cli.main import main

VAL_SCENE = "scene-0103"
SAMPLES_PER_SCENE = 16
FAST = [
    "--set",
    "optim.batch_size=1",
    "--set",
    "logging.log_every=1",
    "--set",
    "planning.n_samples=60",
    "--set",
    "logging.val_every=2",
]


def run_cli(*args):
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return e.value.code


@pytest.fixture(scope="module")
def pipeline(synth_cache, tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    cache = synth_cache.cache_dir
    runs = {s: root / s for s in ("perception", "prediction", "planning", "ego-mlp")}
    common = ["--cache", cache, "--config", "tiny", "--no-progress", *FAST]
    assert (
        run_cli("train", *common, "--stage", "perception", "--out", runs["perception"], "--max-steps", 2) == 0
    )
    assert (
        run_cli(
            "train",
            *common,
            "--stage",
            "prediction",
            "--out",
            runs["prediction"],
            "--max-steps",
            2,
            "--init",
            runs["perception"] / "checkpoints" / "last.pt",
        )
        == 0
    )
    assert (
        run_cli(
            "train",
            *common,
            "--stage",
            "planning",
            "--out",
            runs["planning"],
            "--max-steps",
            2,
            "--init",
            runs["prediction"] / "checkpoints" / "last.pt",
        )
        == 0
    )
    assert run_cli("train", *common, "--stage", "ego-mlp", "--out", runs["ego-mlp"], "--max-steps", 8) == 0
    ckpt = runs["planning"] / "checkpoints" / "last.pt"
    assert (
        run_cli(
            "eval",
            "--checkpoint",
            ckpt,
            "--cache",
            cache,
            "--split",
            "val",
            "--out",
            root / "eval",
            "--ego-mlp",
            runs["ego-mlp"] / "checkpoints" / "last.pt",
            "--no-progress",
        )
        == 0
    )
    assert (
        run_cli(
            "predict",
            "--checkpoint",
            ckpt,
            "--cache",
            cache,
            "--scene",
            VAL_SCENE,
            "--out",
            root / "pred",
            "--video",
            "--no-progress",
        )
        == 0
    )
    return root, runs, synth_cache


def test_each_stage_writes_its_run_folder(pipeline):
    _, runs, _ = pipeline
    for stage, run in runs.items():
        ck = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
        assert ck["stage"] == stage and ck["finished"]
        assert ck["step"] == (8 if stage == "ego-mlp" else 2)
        assert {"model", "loss", "optimizer", "rng", "config", "epoch", "batch_in_epoch"} <= set(ck)
        assert ck["config"]["optim"]["batch_size"] == 1  # the resolved config, overrides included
        rows = [r for r in read_metrics(run / "metrics.jsonl") if r["split"] == "train"]
        assert [r["step"] for r in rows] == list(range(1, ck["step"] + 1))
        assert all(math.isfinite(r["loss"]) for r in rows)
        assert (run / "config.yaml").is_file()
        # validation ran at step 2 (logging.val_every=2) with finite losses, and IoU for the BEV stages
        val = [r for r in read_metrics(run / "metrics.jsonl") if r["split"] == "val"]
        assert val and val[0]["step"] == 2 and val[0]["samples"] > 0 and math.isfinite(val[0]["total"])
        if stage != "ego-mlp":
            assert 0.0 <= val[0]["iou_drivable_area"] <= 100.0
        png = cv2.imread(str(run / "loss_curve.png"))
        assert png is not None and png.shape[2] == 3


def test_eval_report_counts_and_ranges(pipeline):
    root, _, _ = pipeline

    def refuse(name):
        raise ValueError(f"metrics.json holds {name}: not strict JSON")

    report = json.loads((root / "eval" / "metrics.json").read_text(), parse_constant=refuse)
    # the val scene's windows need R - 1 = 2 past and max(F, T) = 6 future samples
    expected = SAMPLES_PER_SCENE - 2 - 6
    assert report["samples"]["evaluated"] == expected
    assert report["samples"]["skipped"] == SAMPLES_PER_SCENE - expected
    assert set(report["perception"]) == {"drivable_area", "lane_divider", "vehicle", "pedestrian", "mean"}
    for k, v in report["perception"].items():  # undefined IoUs are null, with their reason
        assert (v is None and f"perception.{k}" in report["undefined"]) or 0.0 <= v <= 100.0
    assert {"iou", "pq", "sq", "rq", "static_iou", "static_pq"} <= set(report["prediction"])
    assert set(report["planning"]) == {"stp3", "uniad"}
    for proto in report["planning"].values():
        assert set(proto) == {"stp3", "constant_velocity", "constant_motion", "ego_mlp"}
        for res in proto.values():
            for s in ("1s", "2s", "3s"):
                assert math.isfinite(res[f"l2_{s}"]) and res[f"l2_{s}"] >= 0
                assert 0.0 <= res[f"collision_box_{s}"] <= 100.0
            assert res["samples"] == expected
    assert report["checkpoint"]["stage"] == "planning" and report["checkpoint"]["step"] == 2
    md = (root / "eval" / "metrics.md").read_text()
    assert "| ST-P3 |" in md and "constant velocity" in md and "ego-status MLP" in md and "Static" in md


def test_predict_frames_video_and_json(pipeline):
    root, _, cache = pipeline
    pred = root / "pred"
    out = json.loads((pred / "predictions.json").read_text())
    n = SAMPLES_PER_SCENE - 2 - 6
    assert out["scene"] == VAL_SCENE and len(out["frames"]) == n
    pngs = sorted((pred / "frames").glob("*.png"))
    assert len(pngs) == n
    shapes = {cv2.imread(str(p)).shape for p in pngs}
    assert len(shapes) == 1
    cap = cv2.VideoCapture(str(pred / out["video"]))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == n
    cap.release()
    truth = cache.world.scene(VAL_SCENE)
    poses = [np.asarray(smp.ego_pose, dtype=np.float64) for smp in truth.samples]
    T = 6
    for k, f in enumerate(out["frames"]):
        p = k + 2  # the first window's present is sample R - 1 = 2
        assert f["sample_token"] == truth.samples[p].token
        # the ground-truth plan is the world's own future ego positions in the present ego frame: the present pose
        # flattened to its yaw (design.md), so that the road's grade does not tilt the plan
        flat = poses[p].copy()
        yaw = np.arctan2(flat[1, 0], flat[0, 0])
        flat[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]]
        rel = np.stack([np.linalg.inv(flat) @ poses[p + t] for t in range(1, T + 1)])
        assert np.allclose(np.array(f["gt_trajectory"])[:, :2], rel[:, :2, 3], atol=2e-3)
        assert np.isfinite(np.array(f["refined_trajectory"])).all()
        assert np.array(f["refined_trajectory"]).shape == (T, 3)
        assert len(f["metrics"]["l2"]) == T and all(v >= 0 for v in f["metrics"]["l2"])
        assert f["command"] in (0, 1, 2)


def test_predict_from_dataroot_matches_the_cache_run(pipeline, tmp_path):
    """`stp3 predict --dataroot D --version V`: the scene is preprocessed on the fly; the same frames and ground
    truth as the run from the cache (both come from the same world)."""
    root, runs, cache = pipeline
    ckpt = runs["planning"] / "checkpoints" / "last.pt"
    out = tmp_path / "pred_dataroot"
    assert (
        run_cli(
            "predict",
            "--checkpoint",
            ckpt,
            "--dataroot",
            cache.synth.dataroot,
            "--version",
            cache.synth.version,
            "--scene",
            VAL_SCENE,
            "--out",
            out,
            "--no-progress",
        )
        == 0
    )
    a = json.loads((out / "predictions.json").read_text())
    b = json.loads((root / "pred" / "predictions.json").read_text())
    assert [f["sample_token"] for f in a["frames"]] == [f["sample_token"] for f in b["frames"]]
    for fa, fb in zip(a["frames"], b["frames"]):
        assert np.allclose(fa["gt_trajectory"], fb["gt_trajectory"], atol=1e-4)
        assert fa["command"] == fb["command"]
    assert len(list((out / "frames").glob("*.png"))) == len(a["frames"])
