"""EAA accumulation (hand-computed), egomotion channels (past only), temporal model shape and causality."""

import numpy as np
import torch

from stp3.config import load_config
from stp3.geometry import pose_vec_to_matrix
from stp3.models.temporal import TemporalModel, accumulate, accumulation_matrix, past_egomotion_channels


def test_accumulation_hand_computed():
    # x1 = b1; x2 = b2 + .5 x1; x3 = b3 + .5 x2 + .25 x1, with b = 1, 10, 100
    b = torch.tensor([1.0, 10.0, 100.0]).view(1, 3, 1, 1, 1).expand(2, 3, 2, 2, 3)
    x = accumulate(b, 0.5)
    x1 = 1.0
    x2 = 10 + 0.5 * x1
    x3 = 100 + 0.5 * x2 + 0.25 * x1
    assert torch.allclose(x[:, :, 0, 0, 0], torch.tensor([x1, x2, x3]).expand(2, 3))
    assert x.shape == b.shape


def test_egomotion_channels_are_past_motion_only():
    v = torch.tensor(
        [
            [1.0, 0.2, 0.0, 0.0, 0.0, 0.1],
            [2.0, -0.3, 0.0, 0.0, 0.0, -0.05],
            [3.0, 0.0, 0.0, 0.0, 0.0, 0.2],
            [4.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ],
        dtype=torch.float64,
    )
    ego = pose_vec_to_matrix(v)[None]  # (1, 4, 4, 4): frame t -> t+1
    ch = past_egomotion_channels(ego, 3)
    assert ch.shape == (1, 3, 6)
    assert torch.all(ch[0, 0] == 0)
    torch.testing.assert_close(ch[0, 1:], v[:2])  # frame t gets the motion t-1 -> t
    ego2 = ego.clone()
    ego2[0, 2] = torch.eye(4, dtype=torch.float64)  # the present -> next motion must not matter
    assert torch.equal(past_egomotion_channels(ego2, 3), ch)


def test_temporal_model_shape_and_causality():
    cfg = load_config("tiny")
    torch.manual_seed(0)
    m = TemporalModel(cfg).eval()
    C = cfg.model.encoder.out_channels
    x = torch.randn(2, 3, C, 16, 16)
    e = torch.randn(2, 3, 6)
    y = m(x, e)
    assert y.shape == (2, 3, cfg.model.bev_channels, 16, 16)
    x2 = x.clone()
    x2[:, 2] += 1.0  # change the last frame only
    y2 = m(x2, e)
    assert torch.equal(y[:, :2], y2[:, :2])
    assert not torch.allclose(y[:, 2], y2[:, 2])
    assert np.isfinite(y.detach().numpy()).all()


def test_recursive_accumulation_hand_computed():
    # the reference's x~_t = b_t + alpha x~_{t-1}: weights 0.25, 0.5, 1 on b1, b2, b3 (the paper's: 0.5, 0.5, 1)
    b = torch.tensor([1.0, 10.0, 100.0]).view(1, 3, 1, 1, 1)
    x = accumulate(b, 0.5, "recursive")
    assert x.flatten().tolist() == [1.0, 10.5, 105.25]
    assert accumulate(b, 0.5).flatten().tolist() == [1.0, 10.5, 105.5]
    assert accumulation_matrix(3, 0.5, mode="recursive").tolist() == [[1, 0, 0], [0.5, 1, 0], [0.25, 0.5, 1]]


def _rot(axis, a):
    c, s = np.cos(a), np.sin(a)
    m = {
        "x": [[1, 0, 0], [0, c, -s], [0, s, c]],
        "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
        "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]],
    }[axis]
    return torch.tensor(m, dtype=torch.float64)


def test_egomotion_channels_in_the_reference_euler_convention():
    rx, ry, rz = 0.03, -0.02, 0.4
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = _rot("x", rx) @ _rot("y", ry) @ _rot("z", rz)  # the reference's R = Rx Ry Rz
    T[:3, 3] = torch.tensor([1.0, -0.5, 0.1])
    ego = T.expand(1, 3, 4, 4)
    ch = past_egomotion_channels(ego, 3, "xyz")
    torch.testing.assert_close(ch[0, 1], torch.tensor([1.0, -0.5, 0.1, rx, ry, rz], dtype=torch.float64))
    assert not torch.allclose(past_egomotion_channels(ego, 3, "zyx")[0, 1, 3:], ch[0, 1, 3:])
    Tz = torch.eye(4, dtype=torch.float64)
    Tz[:3, :3] = _rot("z", rz)  # a pure yaw: both conventions agree
    Tz = Tz.expand(1, 3, 4, 4)
    torch.testing.assert_close(past_egomotion_channels(Tz, 3, "xyz"), past_egomotion_channels(Tz, 3, "zyx"))


def test_reference_temporal_blocks_shape_and_causality():
    cfg = load_config("tiny", ["model.temporal.block=reference", "model.temporal.final_head=true"])
    torch.manual_seed(0)
    m = TemporalModel(cfg).eval()
    assert len(m.blocks) == cfg.time.receptive_field - 1
    x = torch.randn(2, 3, cfg.model.encoder.out_channels, 16, 16)
    e = torch.randn(2, 3, 6)
    y = m(x, e)
    assert y.shape == (2, 3, cfg.model.bev_channels, 16, 16)
    x2 = x.clone()
    x2[:, 2] += 1.0
    y2 = m(x2, e)
    assert torch.equal(y[:, :2], y2[:, :2]) and not torch.allclose(y[:, 2], y2[:, 2])


def test_conv3d_under_cpu_bf16_autocast_runs_in_fp32():
    """torch's oneDNN bf16 backward of a 1x1x1 Conv3d on a (1, 64, 3, 200, 200) input (the paper's BEV) kills the
    process; the temporal model's convolutions compute in fp32 under CPU autocast instead. In a subprocess, so that
    a crash is a failure, not the end of the test run; the result must equal the plain fp32 convolution."""
    import subprocess
    import sys

    code = """
import torch
from stp3.models.temporal import _Conv3d
torch.manual_seed(0)
conv = _Conv3d(64, 64, 1, bias=False)
ref = torch.nn.Conv3d(64, 64, 1, bias=False)
ref.load_state_dict(conv.state_dict())
x = torch.randn(1, 64, 3, 200, 200, requires_grad=True)
with torch.autocast("cpu", dtype=torch.bfloat16):
    y = conv(x)
assert y.dtype == torch.float32, y.dtype
y.mean().backward()
g = x.grad.clone(); x.grad = None
ref(x).mean().backward()
assert torch.allclose(y, ref(x), atol=1e-6) and torch.allclose(g, x.grad, atol=1e-9)
print("ok")
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", (proc.returncode, proc.stderr[-2000:])
