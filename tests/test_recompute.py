"""model.recompute: activations recomputed in backward give the same function, the same gradients and the same
BatchNorm running statistics as the plain forward."""

from __future__ import annotations

import pytest
import torch
from test_model import make_batch
from torch import nn

from stp3.config import load_config
from stp3.models import STP3
from stp3.models.recompute import recomputed


class Block(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(2, 3, 3, padding=1)
        self.bn = nn.BatchNorm2d(3, momentum=0.1)
        self.drop = nn.Dropout(0.5)

    def forward(self, x):
        return self.drop(torch.relu(self.bn(self.conv(x))))


@pytest.mark.parametrize("enabled", [False, True])
def test_running_stats_are_updated_once(enabled):
    """One training step: running_mean = 0.9 * 0 + 0.1 * (batch mean of the conv output), computed by hand, and
    one counted batch, whether or not the block is recomputed."""
    torch.manual_seed(0)
    blk = Block().train()
    x = torch.randn(4, 2, 5, 5, requires_grad=True)
    with torch.no_grad():
        want = 0.1 * blk.conv(x).mean((0, 2, 3))
    y = recomputed(blk, x, enabled=enabled)
    y.square().sum().backward()
    torch.testing.assert_close(blk.bn.running_mean, want, rtol=0, atol=1e-6)
    assert int(blk.bn.num_batches_tracked) == 1
    assert blk.bn.momentum == 0.1


def test_recomputed_block_equals_the_plain_one():
    """Same output (dropout draws replayed), same input and weight gradients."""
    torch.manual_seed(0)
    a = Block().train()
    b = Block().train()
    b.load_state_dict(a.state_dict())
    x = torch.randn(4, 2, 5, 5)
    xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
    torch.manual_seed(7)
    ya = a(xa)
    torch.manual_seed(7)
    yb = recomputed(b, xb)
    torch.testing.assert_close(ya, yb, rtol=0, atol=0)
    ya.square().sum().backward()
    yb.square().sum().backward()
    torch.testing.assert_close(xa.grad, xb.grad, rtol=0, atol=1e-7)
    torch.testing.assert_close(a.conv.weight.grad, b.conv.weight.grad, rtol=0, atol=1e-6)


def test_inference_and_eval_do_not_checkpoint():
    blk = Block().eval()
    x = torch.randn(1, 2, 5, 5, requires_grad=True)
    y = recomputed(blk, x)
    assert y.grad_fn is not None and "Checkpoint" not in type(y.grad_fn).__name__


def test_model_with_recompute_is_the_same_function():
    """The tiny network, stage prediction: outputs, every parameter's gradient and the BN statistics after one
    training step agree with and without model.recompute."""
    base = load_config("tiny")
    models = []
    for flag in (False, True):
        cfg = load_config("tiny", [f"model.recompute={str(flag).lower()}"])
        torch.manual_seed(0)
        models.append(STP3(cfg, "prediction").train())
    plain, rec = models
    rec.load_state_dict(plain.state_dict())
    batch = make_batch(base, "prediction", B=1)
    outs = []
    for m in models:
        torch.manual_seed(3)
        out = m(batch)
        sum(v.float().mean() for k, v in out.items() if v.requires_grad).backward()
        outs.append(out)
    for k in outs[0]:
        torch.testing.assert_close(outs[0][k], outs[1][k], rtol=1e-5, atol=1e-6, msg=k)
    grads = {n: p.grad for n, p in rec.named_parameters()}
    checked = 0
    for n, p in plain.named_parameters():
        if p.grad is None:
            assert grads[n] is None, n
            continue
        torch.testing.assert_close(p.grad, grads[n], rtol=1e-4, atol=1e-6, msg=n)
        checked += 1
    assert checked > 50
    sb = rec.state_dict()
    for n, v in plain.state_dict().items():
        if "running_" in n or "num_batches" in n:
            torch.testing.assert_close(v, sb[n], rtol=1e-5, atol=1e-7, msg=n)
