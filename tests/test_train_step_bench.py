"""benchmarks/train_step.py: the FLOP counts against hand counts, the random batch against the dataset's batch
table, the invariants of one stage's measurement (phases add up to the step, positive rates, parts add up to
FlopCounterMode's totals), and --against HEAD end to end on the cheap stage."""

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import train_step as ts  # noqa: E402

from stp3.config import load_config  # noqa: E402


def conv_flop(n, cin, cout, k, h, w, groups=1):
    """2 FLOP per multiply-add: every output position of every image takes cin / groups * k * k per channel."""
    return 2 * n * (cin // groups) * cout * k * k * h * w


def test_flop_of_a_conv_and_a_linear_equal_the_hand_count():
    torch.manual_seed(0)
    conv, lin = nn.Conv2d(3, 8, 3, padding=1), nn.Linear(8 * 16 * 16, 10)
    x = torch.randn(2, 3, 16, 16)  # no gradient: the conv's backward computes its weight gradient only
    prof = ts.profile(lambda: lin(conv(x).flatten(1)).sum(), {conv: "conv", lin: "linear"})
    f, b = prof["forward"]["flop"], prof["backward"]["flop"]
    assert f["conv"] == conv_flop(2, 3, 8, 3, 16, 16) == 221_184
    assert f["linear"] == 2 * 2 * (8 * 16 * 16) * 10
    assert b["conv"] == f["conv"]  # weight gradient only
    assert b["linear"] == 2 * f["linear"]  # input and weight gradients
    assert prof["flop_counter"] == {"forward": sum(f.values()), "backward": sum(b.values())}
    assert all(s >= 0 for p in ("forward", "backward") for s in prof[p]["seconds"].values())


def test_a_depthwise_conv_backward_counts_its_groups():
    conv = nn.Conv2d(32, 32, 3, padding=1, groups=32, bias=False)
    x = torch.randn(2, 32, 16, 16, requires_grad=True)
    ours = ts.profile(lambda: conv(x).sum(), {conv: "dw"})
    hand = conv_flop(2, 32, 32, 3, 16, 16, groups=32)
    assert ours["forward"]["flop"]["dw"] == hand
    assert (
        ours["backward"]["flop"]["dw"] == 2 * hand
    )  # input and weight gradients, as many multiply-adds each
    torch_formula = ts.profile(lambda: conv(x).sum(), {conv: "dw"}, torch_conv_formula=True)
    assert torch_formula["backward"]["flop"]["dw"] > 2 * hand  # torch 2.14 counts the weight gradient dense


def test_backward_goes_to_the_module_that_made_the_nodes():
    """A module output feeding two consumers (FlopCounterMode's own tracker loses its place there): each
    module's backward FLOP is its own."""
    a, b, c = nn.Linear(16, 16), nn.Linear(16, 16), nn.Linear(16, 16)
    x = torch.randn(4, 16, requires_grad=True)

    def run():
        h = a(x)
        return (b(h) + c(h) + h).sum()

    prof = ts.profile(run, {a: "a", b: "b", c: "c"})
    one = 2 * 4 * 16 * 16
    assert prof["forward"]["flop"] == {"a": one, "b": one, "c": one}
    assert prof["backward"]["flop"] == {"a": 2 * one, "b": 2 * one, "c": 2 * one}


def _table(cfg, planning: bool) -> dict:
    """stp3/data/dataset.py's batch table as {key: (shape, dtype)}, its symbols evaluated for ``cfg``."""
    from stp3.data import dataset

    R, N = cfg.time.receptive_field, cfg.n_cameras
    H, W = cfg.image.final_dim
    He, We = cfg.feature_size
    X, Y = cfg.bev_size
    sizes = dict(B=2, R=R, N=N, H=H, W=W, H_e=He, W_e=We, X=X, Y=Y, L=len(cfg.data.hdmap_layers))
    sizes |= dict(S=R + cfg.future_frames(planning), T=cfg.planning.horizon)
    out = {}
    for line in dataset.__doc__.splitlines():
        m = re.match(r"^(\w+)\s+\(([^)]*)\)\s+(\w+)\s", line)
        if m:
            dims = [d.strip() for d in m.group(2).split(",") if d.strip()]
            out[m.group(1)] = (tuple(sizes[d] if d in sizes else int(d) for d in dims), m.group(3))
        m = re.match(r"^(\w+)\s+list\[str\] of B", line)
        if m:
            out[m.group(1)] = ("list", "str")
    return out


@pytest.mark.parametrize("stage", ["perception", "planning"])
def test_random_batch_has_the_dataset_tables_shapes(stage):
    cfg = load_config("tiny")
    table = _table(cfg, planning=stage == "planning")
    assert len(table) >= 19 and "image" in table and "depth" in table  # the table was read
    batch = ts.random_batch(cfg, stage, 2)
    assert set(batch) == set(table)
    for key, (shape, dtype) in table.items():
        v = batch[key]
        if shape == "list":
            assert isinstance(v, list) and len(v) == 2 and all(isinstance(s, str) for s in v)
        else:
            assert tuple(v.shape) == shape and str(v.dtype) == f"torch.{dtype}", key


@pytest.fixture
def one_thread():
    """One torch thread: the invariants do not need two, and on a shared 2-core machine a 2-thread parallel region
    waits for its descheduled sibling (the step is several times slower)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_one_stage_measurement_keeps_its_invariants(one_thread):
    cfg = load_config("tiny", ts.OVERRIDES)
    batch = ts.random_batch(cfg, "perception", 2)
    res = ts.measure_stage(cfg, "perception", lambda: batch, steps=1, warmup=0, data_timed=False)
    for s in [*res["samples"], res["phases_s"]]:
        assert sum(s[p] for p in ts.PHASES) <= s["step"] * (1 + 1e-9) and s["data"] == 0.0
        assert all(s[p] > 0 for p in ("forward", "backward", "optimiser"))
    assert res["phases_s"]["step"] in [s["step"] for s in res["samples"]]
    assert res["step_s"] > 0 and res["steps_per_s"] == pytest.approx(1 / res["step_s"])
    g, rate = res["gflop"], res["gflop_s"]
    assert g["step"] == pytest.approx(g["forward"] + g["backward"]) and g["forward"] > 0 and g["backward"] > 0
    assert all(v > 0 for v in rate.values())
    prof = res["profile"]
    for p in ("forward", "backward"):  # the parts add up to FlopCounterMode's totals
        assert sum(prof[p]["flop"].values()) == prof["flop_counter"][p]
    assert set(res["parts"]) <= set(ts.PARTS)
    enc = res["parts"]["image encoder"]
    assert enc["forward_gflop"] > 0 and enc["forward_s"] > 0 and enc["forward_gflop_s"] > 0
    assert res["parts"]["lift + BEV pooling"]["forward_s"] > 0  # the lift is seen as a part
    assert "STP3.encoder" in prof["modules_forward"]
    assert res["trained_parameters"] <= res["parameters"]


def test_a_timed_data_phase_is_part_of_the_step():
    cfg = load_config("tiny", ts.OVERRIDES)
    batch = ts.random_batch(cfg, "ego-mlp", 2)

    def slow():
        time.sleep(0.02)
        return batch

    res = ts.time_steps(cfg, "ego-mlp", slow, steps=3, warmup=1, data_timed=True)
    for s in res["samples"]:
        assert s["data"] >= 0.02 and sum(s[p] for p in ts.PHASES) <= s["step"] * (1 + 1e-9)
    assert res["phases_s"]["data"] >= 0.02


def test_against_head_end_to_end(tmp_path, capsys):
    out = tmp_path / "bench.json"
    flags = "--quick --data random --stages ego-mlp --steps 3 --warmup 1 --against HEAD --rounds 1"
    flags += " --limit-runs 1 --threads 1"  # one thread: see one_thread
    argv = [*flags.split(), "--json", str(out)]
    assert ts.main(argv) == 0
    text = capsys.readouterr().out
    res = json.loads(out.read_text())
    ag = res["against"]["stages"]["ego-mlp"]
    assert len(ag["ours"]) == len(ag["theirs"]) == 1 and ag["ratio"] > 0
    assert "| tiny stage (median of rounds; range) | this tree steps/s | HEAD (" in text
    assert "fp32 GEMM 2048x2048x2048" in text and res["against"]["label"].startswith("HEAD (")
    m = res["machine"]
    assert m["threads"] == 1 and set(ts.FLAGS_OF_INTEREST) == set(m["flags"]) and m["cpu"]
    assert len(res["load_start"]) == 3 and len(res["load_end"]) == 3
    assert all(v["gflop_s"] > 0 for v in res["limits"].values())
    worktrees = subprocess.run(["git", "-C", str(ROOT), "worktree", "list"], capture_output=True, text=True)
    assert "stp3_against_" not in worktrees.stdout  # the temporary worktree is gone
