"""Whether this CPU runs bf16 natively, and the refusal of ``optim.precision=bf16`` where it does not.

CPU bf16 autocast is fast only where oneDNN has bf16 instructions to use: AMX (``amx_bf16``, Intel Sapphire
Rapids and later) or AVX512-BF16 (``avx512_bf16``); aarch64's ``bf16`` extension likewise. Elsewhere the bf16
kernels are emulated, and emulation is not a little slower but orders of magnitude (a 256x256 matmul on an AVX2
AMD EPYC: 24 ms in bf16 against 0.4 ms in fp32; a 2048x2048 one did not finish in 10 minutes under autocast), so
a training run would seem to hang. ``require_native_cpu_bf16`` therefore refuses bf16 on such a CPU with one line
that names the CPU and the slowdown it measured, unless :data:`ALLOW_ENV` is set (then it warns).

torch's own check (``torch.ops.mkldnn._is_mkldnn_bf16_supported``) is necessary but not sufficient: some torch
versions report any AVX512 core CPU as supported, where oneDNN still emulates bf16 with AVX512 instructions; so
native support also needs one of the CPU flags above, read from ``/proc/cpuinfo`` where it exists.
"""

from __future__ import annotations

import logging
import os
import platform
import time
from dataclasses import dataclass
from typing import Optional

from stp3.errors import ConfigError

log = logging.getLogger(__name__)

ALLOW_ENV = "STP3_ALLOW_EMULATED_BF16"  # "1": train in bf16 on a CPU without native bf16 anyway (a warning)
X86_BF16_FLAGS = ("amx_bf16", "avx512_bf16")  # /proc/cpuinfo "flags" names of the instructions oneDNN uses
ARM_BF16_FEATURES = ("bf16",)  # /proc/cpuinfo "Features" name on aarch64
CPUINFO = "/proc/cpuinfo"


@dataclass(frozen=True)
class CpuInfo:
    """What /proc/cpuinfo says: the model name and the flags (x86 ``flags`` or aarch64 ``Features``); ``read``
    is False where the file does not exist or cannot be read (then only torch's check decides)."""

    model: str
    flags: frozenset[str]
    read: bool


def parse_cpuinfo(text: str) -> CpuInfo:
    """CpuInfo of the text of /proc/cpuinfo (the first processor's model name and flags)."""
    model, flags = "", None
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        key = key.strip().lower()
        if key in ("model name", "cpu model", "hardware") and not model:
            model = value.strip()
        elif key in ("flags", "features") and flags is None:
            flags = frozenset(value.split())
    return CpuInfo(model or platform.processor() or platform.machine(), flags or frozenset(), True)


def read_cpuinfo(path: str = CPUINFO) -> CpuInfo:
    """CpuInfo of this machine (``read`` False where ``path`` cannot be read, e.g. not Linux)."""
    try:
        with open(path) as f:
            return parse_cpuinfo(f.read())
    except OSError:
        return CpuInfo(platform.processor() or platform.machine() or "unknown CPU", frozenset(), False)


@dataclass(frozen=True)
class Bf16Support:
    """The detection's result. ``native``: bf16 runs on bf16 instructions; ``onednn``: torch's oneDNN check;
    ``flags``: the bf16 CPU flags found (empty where none, or where /proc/cpuinfo was not read)."""

    native: bool
    onednn: bool
    flags: tuple[str, ...]
    cpu: str
    cpuinfo_read: bool

    def describe(self) -> str:
        """E.g. ``AMD EPYC has no native bf16 (no AMX / AVX512-BF16 flag; oneDNN bf16 check: no)``."""
        found = ", ".join(self.flags) if self.flags else "no AMX / AVX512-BF16 flag"
        if not self.cpuinfo_read:
            found = f"{CPUINFO} not readable"
        has = "has native bf16" if self.native else "has no native bf16"
        return f"{self.cpu} {has} ({found}; oneDNN bf16 check: {'yes' if self.onednn else 'no'})"


def _onednn_bf16() -> bool:
    import torch

    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a torch without oneDNN, or without this private check
        return False


def native_bf16_support() -> Bf16Support:
    """Detect native CPU bf16: torch's oneDNN check, and, where /proc/cpuinfo is readable, one of the bf16 flags
    (x86 amx_bf16 / avx512_bf16, aarch64 bf16) too."""
    info = read_cpuinfo()
    onednn = _onednn_bf16()
    flags = tuple(f for f in (*X86_BF16_FLAGS, *ARM_BF16_FEATURES) if f in info.flags)
    native = onednn and (bool(flags) or not info.read)
    return Bf16Support(native, onednn, flags, info.model, info.read)


@dataclass(frozen=True)
class Bf16Timing:
    """One timed matmul in both dtypes: ``n`` x ``n`` operands, best-of seconds in bf16 and in fp32."""

    n: int
    bf16_s: float
    fp32_s: float

    @property
    def slowdown(self) -> float:
        return self.bf16_s / max(self.fp32_s, 1e-9)

    def describe(self) -> str:
        return (
            f"a {self.n}x{self.n} bf16 matmul took {self.bf16_s * 1e3:.2f} ms against {self.fp32_s * 1e3:.3f} ms "
            f"in fp32 ({self.slowdown:.0f}x slower, one thread)"
        )


def measure_bf16_slowdown(max_n: int = 256, cap_s: float = 0.05, repeats: int = 3) -> Bf16Timing:
    """Time an n x n matmul in bf16 and in fp32 on one thread (one thread: the kernels' speed, not how the
    scheduler treats a parallel region on a shared machine), n = 64, 128, ... up to ``max_n``. A size's bf16 time
    grows 8x per doubling, so the next size is skipped once one bf16 call takes over ``cap_s`` / 8: the whole
    measurement stays well under a second even where emulation is very slow. Returns the largest size timed."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    timing = None
    try:
        n = 64
        while n <= max_n:
            a, b = torch.randn(n, n, generator=g), torch.randn(n, n, generator=g)
            best = {}
            for dtype in (torch.float32, torch.bfloat16):
                x, y = a.to(dtype), b.to(dtype)
                times = []
                for _ in range(repeats + 1):  # the first call loads the kernel: not counted
                    t0 = time.perf_counter()
                    torch.mm(x, y)
                    times.append(time.perf_counter() - t0)
                    if times[-1] > cap_s:  # very slow: one measured call is enough
                        break
                best[dtype] = min(times[1:] or times)
            timing = Bf16Timing(n, best[torch.bfloat16], best[torch.float32])
            if timing.bf16_s * 8 > cap_s:
                break
            n *= 2
    finally:
        torch.set_num_threads(threads)
    return timing


def detection_line(support: Bf16Support, timing: Optional[Bf16Timing] = None) -> str:
    """The detection as one line: the CPU and its bf16 support, and where measured the bf16 / fp32 matmul times."""
    line = f"the CPU {support.describe()}"
    return line + (f": bf16 runs emulated, {timing.describe()}" if timing is not None else "")


def require_native_cpu_bf16(what: str = "optim.precision=bf16") -> Optional[str]:
    """Refuse CPU bf16 on a CPU without native bf16: a ConfigError of one line naming the CPU and the measured
    slowdown, unless the environment sets :data:`ALLOW_ENV` to 1 (then the same line is logged as a warning and
    returned). Returns None where bf16 is native. ``what``: the setting named in the message."""
    support = native_bf16_support()
    if support.native:
        return None
    line = f"{what}: {detection_line(support, measure_bf16_slowdown())}"
    if os.environ.get(ALLOW_ENV) == "1":
        line += f"; {ALLOW_ENV}=1: running emulated bf16 anyway"
        log.warning(line)
        return line
    raise ConfigError(
        f"{line}; refused: use optim.precision=32 on this CPU (CPU bf16 is fast with AMX), or set {ALLOW_ENV}=1 "
        f"to run it emulated anyway"
    )
