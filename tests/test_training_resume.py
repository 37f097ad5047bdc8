"""Exact resume of a real stage on the synthetic cache: 2 steps + resume 2 steps == 4 uninterrupted steps.

The prediction stage samples its latent from the present distribution, so this also checks that every RNG state
comes back from the checkpoint."""

import pytest
import torch

from stp3.checkpoint import load_checkpoint
from stp3.config import load_config
from stp3.training import read_metrics, train

OVR = ["optim.batch_size=1", "logging.log_every=1", "logging.ckpt_every=0", "logging.val_every=0"]


@pytest.mark.slow
def test_resume_gives_the_same_losses(synth_cache, tmp_path):
    cfg = load_config("tiny", OVR)
    full = train(synth_cache.cache_dir, cfg, "prediction", tmp_path / "full", max_steps=4, progress=False)
    part = train(synth_cache.cache_dir, cfg, "prediction", tmp_path / "part", max_steps=2, progress=False)
    assert part.losses == full.losses[:2]
    torch.manual_seed(12345)  # a different global RNG state: resume must restore the saved one
    rest = train(
        synth_cache.cache_dir, cfg, "prediction", tmp_path / "part", resume=True, max_steps=4, progress=False
    )
    assert rest.losses == full.losses[2:]
    a = load_checkpoint(tmp_path / "full" / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "part" / "checkpoints" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    rows = [r for r in read_metrics(tmp_path / "part" / "metrics.jsonl") if r["split"] == "train"]
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
