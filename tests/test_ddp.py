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


@pytest.mark.slow
def test_two_process_ddp_matches_single_process(synth_cache, tmp_path):
    common = ["train", "--cache", str(synth_cache.cache_dir), "--config", "tiny", "--stage", "perception",
              "--max-steps", "3", "--no-progress", "--device", "cpu", "--set", "logging.log_every=1",
              "--set", "logging.val_every=1000"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    single = subprocess.run([sys.executable, "-m", "stp3cli", *common, "--out", str(tmp_path / "single"),
                             "--set", "optim.batch_size=2"], capture_output=True, text=True, timeout=600, env=env)
    assert single.returncode == 0, single.stderr[-2000:]
    ddp = subprocess.run([str(TORCHRUN), "--nproc_per_node=2", "--master_port=0", "-m", "stp3cli", *common,
                          "--out", str(tmp_path / "ddp"), "--set", "optim.batch_size=1"],
                         capture_output=True, text=True, timeout=600, env=env)
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    a, b = losses(tmp_path / "single"), losses(tmp_path / "ddp")
    assert len(a) == len(b) == 3
    # same global batch (rank r takes positions r, r + 2, ... of the same permutation); BatchNorm sees per-rank
    # statistics under DDP, so equality holds up to a tolerance
    for x, y in zip(a, b):
        assert abs(x - y) <= 0.05 * abs(x), (a, b)
