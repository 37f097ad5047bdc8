"""SIGTERM / SIGINT during `stp3 train`: a checkpoint is saved before exit and the run resumes from it."""

import json
import signal
import subprocess
import sys
import time

import pytest
import torch


def _train_cmd(cache, out, *extra):
    return [
        sys.executable,
        "-m",
        "stp3cli",
        "train",
        "--cache",
        str(cache),
        "--config",
        "tiny",
        "--stage",
        "ego-mlp",
        "--out",
        str(out),
        "--no-progress",
        "--set",
        "logging.log_every=1",
        "--set",
        "logging.ckpt_every=0",
        *extra,
    ]


def _logged_steps(run):
    f = run / "metrics.jsonl"
    if not f.is_file():
        return 0
    rows = [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
    return max((r["step"] for r in rows if r.get("split") == "train"), default=0)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_saves_checkpoint_then_resume(synth_cache, tmp_path, signum):
    run = tmp_path / "run"
    proc = subprocess.Popen(
        _train_cmd(synth_cache.cache_dir, run, "--max-steps", "1000000"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.time() + 120
        while _logged_steps(run) < 3:  # well inside the run, with no periodic checkpoint written
            assert proc.poll() is None, proc.communicate()[1]
            assert time.time() < deadline, "training did not start"
            time.sleep(0.2)
        assert not (run / "checkpoints" / "last.pt").exists()
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signum, err
    assert "Traceback" not in err
    assert signal.Signals(signum).name in err and "--resume" in err
    ck = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert not ck["finished"]
    stopped = ck["step"]
    assert stopped >= 3
    # the saved run continues where it stopped
    r = subprocess.run(
        _train_cmd(synth_cache.cache_dir, run, "--resume", "--max-steps", str(stopped + 2)),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    ck = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert ck["finished"] and ck["step"] == stopped + 2
