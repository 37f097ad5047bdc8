"""CPU bf16: the native-support detection (parsed /proc/cpuinfo, torch's oneDNN check) and the refusal of
``optim.precision=bf16`` on a CPU without it, with its override; the detection is monkeypatched, so these tests
hold on any CPU."""

import logging
import time

import pytest
import torch
from torch import nn
from torch.utils.data import default_collate

from stp3 import precision
from stp3.config import load_config
from stp3.errors import ConfigError
from stp3.precision import ALLOW_ENV, Bf16Support, Bf16Timing, CpuInfo, parse_cpuinfo
from stp3.training import Trainer

X86 = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC
flags\t\t: fpu sse sse2 avx avx2 fma
"""
SPR = """processor\t: 0
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu avx2 avx512f avx512_bf16 amx_bf16 amx_tile
"""
ARM = """processor\t: 0
Features\t: fp asimd sve bf16
CPU implementer\t: 0x41
"""

EMULATED = Bf16Support(False, False, (), "AMD EPYC", True)
TIMING = Bf16Timing(256, 0.024, 0.0004)


def test_parse_cpuinfo_reads_the_model_and_the_flags():
    amd, spr, arm = parse_cpuinfo(X86), parse_cpuinfo(SPR), parse_cpuinfo(ARM)
    assert amd.model == "AMD EPYC" and "avx2" in amd.flags and "avx512_bf16" not in amd.flags
    assert spr.model.startswith("Intel(R) Xeon(R)") and {"amx_bf16", "avx512_bf16"} <= spr.flags
    assert "bf16" in arm.flags and arm.read


@pytest.mark.parametrize(
    "text, onednn, native",
    [
        (X86, False, False),
        (X86, True, False),  # torch says yes (an AVX512 core CPU on some versions), the CPU has no bf16 flag
        (SPR, True, True),
        (SPR, False, False),  # the instructions exist but torch's oneDNN would not use them
        (ARM, True, True),
    ],
)
def test_native_needs_torch_and_a_cpu_flag(monkeypatch, text, onednn, native):
    monkeypatch.setattr(precision, "read_cpuinfo", lambda path=precision.CPUINFO: parse_cpuinfo(text))
    monkeypatch.setattr(precision, "_onednn_bf16", lambda: onednn)
    assert precision.native_bf16_support().native is native


def test_without_cpuinfo_torch_decides(monkeypatch):
    monkeypatch.setattr(
        precision, "read_cpuinfo", lambda path=precision.CPUINFO: CpuInfo("cpu", frozenset(), False)
    )
    for onednn in (True, False):
        monkeypatch.setattr(precision, "_onednn_bf16", lambda onednn=onednn: onednn)
        support = precision.native_bf16_support()
        assert support.native is onednn and "not readable" in support.describe()


def _emulated(monkeypatch):
    monkeypatch.setattr(precision, "native_bf16_support", lambda: EMULATED)
    monkeypatch.setattr(precision, "measure_bf16_slowdown", lambda: TIMING)


def test_refusal_names_the_cpu_and_the_slowdown(monkeypatch):
    _emulated(monkeypatch)
    monkeypatch.delenv(ALLOW_ENV, raising=False)
    with pytest.raises(ConfigError) as e:
        precision.require_native_cpu_bf16()
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("optim.precision=bf16: the CPU AMD EPYC has no native bf16")
    assert "a 256x256 bf16 matmul took 24.00 ms against 0.400 ms in fp32 (60x slower" in msg
    assert f"{ALLOW_ENV}=1" in msg and "optim.precision=32" in msg


def test_override_warns_and_goes_on(monkeypatch, caplog):
    _emulated(monkeypatch)
    monkeypatch.setenv(ALLOW_ENV, "1")
    with caplog.at_level(logging.WARNING, logger="stp3.precision"):
        line = precision.require_native_cpu_bf16()
    assert "60x slower" in line and "anyway" in line
    assert any("60x slower" in r.getMessage() for r in caplog.records)


def test_native_cpu_passes_without_measuring(monkeypatch):
    monkeypatch.setattr(
        precision, "native_bf16_support", lambda: Bf16Support(True, True, ("amx_bf16",), "x", True)
    )
    monkeypatch.setattr(precision, "measure_bf16_slowdown", lambda: pytest.fail("measured on a native CPU"))
    assert precision.require_native_cpu_bf16() is None


class _Tiny(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(4, 1)

    def forward(self, batch):
        return {"y": self.lin(batch["x"])[:, 0]}


class _Mse(nn.Module):
    def forward(self, out, batch):
        return {"total": ((out["y"] - batch["y"]) ** 2).mean()}


def _trainer(tmp_path, prec):
    cfg = load_config("tiny", [f"optim.precision={prec}", "optim.batch_size=2", "logging.ckpt_every=0"])
    data = [{"x": torch.randn(4), "y": torch.randn(())} for _ in range(4)]
    return Trainer(cfg, "perception", tmp_path, _Tiny(), _Mse(), data, None, default_collate, progress=False)


def test_trainer_refuses_emulated_bf16_and_takes_the_override(monkeypatch, tmp_path):
    _emulated(monkeypatch)
    monkeypatch.delenv(ALLOW_ENV, raising=False)
    with pytest.raises(ConfigError, match="has no native bf16"):
        _trainer(tmp_path / "a", "bf16")
    _trainer(tmp_path / "b", "32")  # fp32 is not checked
    monkeypatch.setenv(ALLOW_ENV, "1")
    assert _trainer(tmp_path / "c", "bf16").fit().step == 2


def test_the_measurement_is_bounded_and_restores_the_threads():
    threads = torch.get_num_threads()
    t0 = time.perf_counter()
    timing = precision.measure_bf16_slowdown()
    assert time.perf_counter() - t0 < 1.0 and timing.n >= 64
    assert timing.bf16_s > 0 and timing.fp32_s > 0 and torch.get_num_threads() == threads


def test_train_refuses_emulated_bf16_before_making_the_run_folder(monkeypatch, tmp_path):
    """The refusal comes before anything is written: no empty run folder is left under --out."""
    from stp3.training import train

    _emulated(monkeypatch)
    monkeypatch.delenv(ALLOW_ENV, raising=False)
    cfg = load_config("tiny", ["optim.precision=bf16"])
    out = tmp_path / "runs" / "perception"
    with pytest.raises(ConfigError, match="has no native bf16"):
        train(tmp_path / "cache", cfg, "perception", out, device="cpu", progress=False)
    assert not out.exists() and not (tmp_path / "runs").exists()
