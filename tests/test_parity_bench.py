"""benchmarks/parity.py: the end-to-end comparison with the official ST-P3 through an imported checkpoint.

The comparison itself needs a checkout of OpenDriveLab/ST-P3 (STP3_REFERENCE_REPO; its extra packages in
STP3_REFERENCE_DEPS, os.pathsep-separated) and is skipped without one. The harness's own pieces (frames, batch,
difference measure) are checked here by hand-computed cases.
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import parity  # noqa: E402

REPO = os.environ.get("STP3_REFERENCE_REPO", "")
DEPS = os.environ.get("STP3_REFERENCE_DEPS", "")


def test_frames_reference_axes():
    # ours (forward, left) -> the reference's (right, forward): 3 m ahead, 1 m left = 1 m left of it (x -1), 3 ahead
    assert parity.to_reference_xy(torch.tensor([3.0, 1.0])).tolist() == [-1.0, 3.0]
    assert parity.from_reference_xy(torch.tensor([-1.0, 3.0])).tolist() == [3.0, 1.0]


def test_difference_measure():
    a, b = torch.tensor([1.0, 2.0, 4.5]), torch.tensor([1.0, 2.5, 5.0])
    d, r = parity._diff(a, b)
    assert d == pytest.approx(0.5) and r == pytest.approx(0.1)  # 0.5 / max |b| = 0.5 / 5
    assert parity._diff(torch.zeros(3), torch.zeros(3)) == (0.0, 0.0)


def test_batch_has_the_documented_content():
    from test_import_checkpoint import REFERENCE_PLANNING, _preset, _with

    from stp3.compat.official import translate_config

    hp = _with(
        REFERENCE_PLANNING,
        IMAGE__FINAL_DIM=(64, 128),
        LIFT__X_BOUND=[-16.0, 16.0, 0.5],
        LIFT__Y_BOUND=[-16.0, 16.0, 0.5],
        PLANNING__SAMPLE_NUM=300,
        PLANNING__GRU_STATE_SIZE=16,
    )
    cfg, _, _ = translate_config(hp, _preset())
    b = parity.make_batch(cfg, 300, B=2, seed=1)
    assert b["image"].dtype == torch.uint8 and tuple(b["image"].shape) == (2, 3, 6, 3, 64, 128)
    ego = b["future_egomotion"]
    assert tuple(ego.shape) == (2, 9, 4, 4)
    yaw = torch.atan2(ego[..., 1, 0], ego[..., 0, 0])
    assert yaw.abs().max() > 0.05 and torch.allclose(ego[..., 2, 2], torch.ones(2, 9))  # turns, yaw only
    cand = b["candidates"]
    assert tuple(cand.shape) == (2, 300, 6, 3)
    left, straight, right = cand[:, :100], cand[:, 100:200], cand[:, 200:]
    assert (left[..., -1, 1] >= 0).all() and (right[..., -1, 1] <= 0).all()  # LEFT bends to +y, RIGHT to -y
    assert straight[..., -1, 1].abs().max() < left[..., -1, 1].max()
    ref = parity.reference_batch(b, cfg)
    assert tuple(ref["future_egomotion"].shape) == (2, 9, 6)
    assert torch.allclose(ref["future_egomotion"][..., 5], yaw) and torch.allclose(
        ref["future_egomotion"][..., 0], ego[..., 0, 3]
    )
    # normalised images: (x / 255 - mean) / std of the first pixel, by hand
    x = b["image"][0, 0, 0, 0, 0, 0].item()
    assert ref["image"][0, 0, 0, 0, 0, 0].item() == pytest.approx((x / 255 - 0.485) / 0.229, abs=1e-5)
    assert math.isclose(float(ref["trajs"][0, 0, -1, 1]), float(cand[0, 0, -1, 0]))


@pytest.mark.skipif(
    not REPO or not Path(REPO, "stp3", "models", "stp3.py").is_file(),
    reason="needs a checkout of OpenDriveLab/ST-P3: set STP3_REFERENCE_REPO (and STP3_REFERENCE_DEPS "
    "for its packages: efficientnet_pytorch, timm, yacs, fvcore, iopath, scikit-image)",
)
def test_imported_reference_network_computes_what_the_reference_computes(tmp_path):
    res = parity.run_parity(REPO, DEPS, size="small", config="paper-reference", seed=0, work=tmp_path)
    bad = [r for r in res["rows"] if not r["ok"]]
    assert not bad, "\n" + parity.format_rows(bad)
