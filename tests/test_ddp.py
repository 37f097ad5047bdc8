"""2-process gloo DDP through the real torchrun matches one process on the same global batch."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

TORCHRUN = Path(sys.executable).with_name("torchrun")


def losses(run):
    rows = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines() if ln.strip()]
    return [r["loss"] for r in rows if r["split"] == "train"]


def single_vs_ddp(cache_dir, tmp_path, stage, steps):
    common = [
        "train",
        "--cache",
        str(cache_dir),
        "--config",
        "tiny",
        "--stage",
        stage,
        "--max-steps",
        str(steps),
        "--no-progress",
        "--device",
        "cpu",
        "--set",
        "logging.log_every=1",
        "--set",
        "logging.val_every=1000",
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    single = subprocess.run(
        [
            sys.executable,
            "-m",
            "stp3cli",
            *common,
            "--out",
            str(tmp_path / "single"),
            "--set",
            "optim.batch_size=2",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        env=env,
    )
    assert single.returncode == 0, single.stderr[-2000:]
    ddp = subprocess.run(
        [
            str(TORCHRUN),
            "--standalone",
            "--nproc_per_node=2",
            "-m",
            "stp3cli",
            *common,
            "--out",
            str(tmp_path / "ddp"),
            "--set",
            "optim.batch_size=1",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        env=env,
    )
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    a, b = losses(tmp_path / "single"), losses(tmp_path / "ddp")
    assert len(a) == len(b) == steps
    return a, b


def test_ddp_ego_mlp_equals_single_process(synth_cache, tmp_path):
    # no batch-dependent layers: rank r takes positions r, r + 2, ... of the same permutation, so the 2 x 1
    # global batch is the single process's batch of 2 and the averaged gradients are the same
    a, b = single_vs_ddp(synth_cache.cache_dir, tmp_path, "ego-mlp", 6)
    for x, y in zip(a, b):
        assert abs(x - y) <= 1e-5 * max(abs(x), 1.0), (a, b)
    assert a[0] != a[-1]  # the parameters moved: the comparison covers the optimiser steps too


@pytest.mark.slow
def test_ddp_perception_matches_single_process(synth_cache, tmp_path):
    # BatchNorm normalises with per-rank statistics under DDP: equal up to a tolerance
    a, b = single_vs_ddp(synth_cache.cache_dir, tmp_path, "perception", 3)
    for x, y in zip(a, b):
        assert abs(x - y) <= 0.05 * abs(x), (a, b)
