"""Model benchmark: time and peak memory of the ST-P3 network and of lift + BEV pooling, on this CPU.

    .venv/bin/python benchmarks/model.py [--quick] [--threads N] [--pooling-only]

Tables (medians of several runs; --quick: fewer runs):

1. STP3 forward (no grad) and forward + backward (train mode, sum of the outputs' means) for ``tiny``
   (batch 2) and ``paper`` (batch 1), stage prediction.
2. Lift + BEV pooling at the paper's size (B=1, R=3, N=6, C=64, D=48, 28x60 features, 200x200 grid), forward and
   forward + backward: ours (stp3.models.lift.lift_splat, what the model runs: cells computed from the rays inside
   the sparse pooling, no outer product; and, for reference, bev_pool on cells precomputed by frustum_to_present_ego
   + point_cells) against the Lift-Splat baseline measured in the same run (outer product materialised, then per
   sample and per frame: sort by cell, cumulative sum, last of each run: ``bev_pool_cumsum_baseline``, on cells
   from frustum_to_present_ego + point_cells), with ratios (baseline / lift_splat). Every row includes the
   geometry (frustum to the present ego frame, cell indices), the depth softmax and the (B, R, C, X, Y) output;
   the backward receives a precomputed upstream gradient of the BEV's shape. --pooling-only: table 2 only.

3. With ``--reference-repo DIR`` (a checkout of OpenDriveLab/ST-P3; ``--reference-deps`` its extra packages,
   default $STP3_REFERENCE_DEPS), instead: ours against the reference network, one table. Both networks come from
   the reference's nuScenes Planning.yml (ours: its translation onto ``--reference-config``, default
   paper-reference, as ``stp3 import-checkpoint`` makes it; stage prediction with its 6 future frames, i.e. the
   reference's STP3.forward without the planner), random weights, batch 1, ``--size paper`` (224x480, 200x200;
   default) or ``small`` (benchmarks/parity.py's small size). Every measurement is a fresh process (ours with
   this repository, the reference with PYTHONPATH=DEPS:DIR) that builds the network, runs once to warm up, then
   once timed; peak = that process's ru_maxrss (everything it ever held: weights, activations, the warm-up).
   Rounds interleave ours and the reference (forward, then forward + backward); medians over ``--rounds``.
   The reference at paper size peaks at ~22 GB for forward + backward: run it on a quiet machine.
   ``--recompute`` adds ours with ``model.recompute=true`` (activations recomputed in backward) as a row;
   ``--bf16`` ours under CPU bf16 autocast (``optim.precision=bf16``: oneDNN's bf16 kernels on AMX / AVX512-BF16;
   the reference's Lightning 1.2 has no bf16), and with both flags also bf16 + recompute.

Times: medians after warm-up runs (oneDNN builds its kernels over the first calls), in a fresh subprocess.
Peak memory: in another fresh subprocess (inputs and model built, one warm-up run); during one more run a thread
samples the resident set size (/proc/self/statm) every 0.5 ms; peak = maximum sampled RSS minus
the RSS just before the run (with MALLOC_MMAP_THRESHOLD_=65536), i.e. the extra memory the operation needs as the OS sees it (torch's CPU allocator
hands large blocks back to the OS, so freed tensors do not linger in the RSS). Times exclude the warm-up run.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _rig(cfg, B):
    """Surround-camera intrinsics (B, R, N, 3, 3), extrinsics (B, R, N, 4, 4) and 2 m/frame forward egomotion."""
    from stp3.geometry import pose_matrix, pose_vec_to_matrix, yaw_quaternion

    R, N = cfg.time.receptive_field, cfg.n_cameras
    H, W = cfg.image.final_dim
    f = 0.5 * W / math.tan(math.radians(35))
    K = torch.tensor([[f, 0, W / 2 - 0.5], [0, f, H / 2 - 0.5], [0, 0, 1]], dtype=torch.float32)
    cam_to_ego = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    ext = []
    for yaw in [55.0, 0.0, -55.0, 110.0, 180.0, -110.0][:N]:
        T = pose_matrix(yaw_quaternion(math.radians(yaw)), [1.0, 0.0, 1.6])
        T[:3, :3] = T[:3, :3] @ cam_to_ego
        ext.append(T)
    ext = torch.tensor(np.stack(ext), dtype=torch.float32)
    S = R + cfg.time.n_future
    ego = pose_vec_to_matrix(torch.tensor([-2.0, 0.1, 0, 0, 0, 0.02])).float()
    return K.expand(B, R, N, 3, 3).clone(), ext.expand(B, R, N, 4, 4).clone(), ego.expand(B, S, 4, 4).clone()


def _peak_rss_during(fn) -> tuple[float, int]:
    """(seconds, peak extra RSS bytes) of one call of fn, RSS sampled by a thread (torch ops release the GIL)."""
    before = _rss_bytes()
    peak = [before]
    done = threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], _rss_bytes())
            time.sleep(0.0005)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    t0 = time.perf_counter()
    fn()
    dt = time.perf_counter() - t0
    done.set()
    th.join()
    peak[0] = max(peak[0], _rss_bytes())
    return dt, peak[0] - before


def _measure(fn, runs: int) -> dict:
    """runs == 0: peak memory of one run after a warm-up; else: median time of ``runs`` runs after warm-ups."""
    if runs == 0:
        fn()  # warm-up: thread pools, lazily loaded kernels, oneDNN primitives
        return {"peak_bytes": max(_peak_rss_during(fn)[1], 0)}
    for _ in range(2 if runs > 1 else 1):  # oneDNN builds its primitives over the first calls of a shape
        fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"time_s": statistics.median(times)}


def _job_model(preset: str, B: int, backward: bool, runs: int) -> dict:
    torch.set_num_threads(int(os.environ["STP3_BENCH_THREADS"]))
    from stp3.config import load_config
    from stp3.models import STP3

    torch.manual_seed(0)
    cfg = load_config(preset, ["model.encoder.pretrained=false"])  # random weights: speed, not accuracy
    model = STP3(cfg, "prediction")
    R, N = cfg.time.receptive_field, cfg.n_cameras
    H, W = cfg.image.final_dim
    intr, ext, ego = _rig(cfg, B)
    batch = {
        "image": torch.randint(0, 256, (B, R, N, 3, H, W), dtype=torch.uint8),
        "intrinsics": intr,
        "extrinsics": ext,
        "future_egomotion": ego,
    }

    return _measure(_step(model, lambda m: m(batch), backward), runs)


def _job_pool(method: str, backward: bool, runs: int) -> dict:
    torch.set_num_threads(int(os.environ["STP3_BENCH_THREADS"]))
    from stp3.config import load_config
    from stp3.models.lift import (
        bev_pool,
        bev_pool_cumsum_baseline,
        frustum_to_present_ego,
        lift_splat,
        make_frustum,
        point_cells,
    )

    cfg = load_config("paper")
    B, R, N = 1, cfg.time.receptive_field, cfg.n_cameras
    C, D = cfg.model.encoder.out_channels, cfg.depth_bins
    He, We = cfg.feature_size
    g = torch.Generator().manual_seed(0)
    feat = torch.randn(B, R, N, C, He, We, generator=g, requires_grad=backward)
    logits = torch.randn(B, R, N, D, He, We, generator=g, requires_grad=backward)
    intr, ext, ego = _rig(cfg, B)
    frustum = make_frustum(cfg)
    pool = bev_pool if method == "sparse_cells" else bev_pool_cumsum_baseline
    X, Y = cfg.bev_size
    upstream = torch.randn(
        B, R, C, X, Y, generator=g
    )  # the gradient arriving from the temporal model: an input

    def run():
        with torch.set_grad_enabled(backward):
            if method == "sparse":
                bev = lift_splat(feat, logits.softmax(3), frustum, intr, ext, ego, cfg)
            else:
                pts = frustum_to_present_ego(frustum, intr, ext, ego)
                cell, valid = point_cells(pts, cfg)
                del pts
                bev = pool(feat, logits.softmax(3), cell, valid, cfg.bev_size)
            if backward:
                feat.grad = logits.grad = None
                bev.backward(upstream)

    return _measure(run, runs)


def _in_subprocess(target, *args, malloc_env: bool = False) -> dict:
    """Run target(*args) in a fresh spawned process; ``malloc_env``: with a fixed glibc mmap threshold (64 KB), so
    that every freed block over 64 KB goes back to the OS at once and the sampled RSS follows the live tensors
    (glibc's dynamic threshold otherwise keeps freed blocks of up to 32 MB in the heap). Timings run without it
    (the fixed threshold makes every large allocation a fresh mmap, which is slower than normal use)."""
    ctx = mp.get_context("spawn")
    old = os.environ.get("MALLOC_MMAP_THRESHOLD_")
    if malloc_env:
        os.environ["MALLOC_MMAP_THRESHOLD_"] = "65536"
    try:
        with ctx.Pool(1) as pool:
            return pool.apply(target, args)
    finally:
        if malloc_env:
            if old is None:
                os.environ.pop("MALLOC_MMAP_THRESHOLD_", None)
            else:
                os.environ["MALLOC_MMAP_THRESHOLD_"] = old


def _time_and_peak(target, *args, runs: int) -> dict:
    out = _in_subprocess(target, *args, runs)
    out.update(_in_subprocess(target, *args, 0, malloc_env=True))
    return out


def _fmt_s(t: float) -> str:
    return f"{t:.2f}" if math.isfinite(t) else "killed (OOM)"


def _fmt_mb(b: float) -> str:
    return f"{b / 2**20:,.0f}" if math.isfinite(b) else "killed (OOM)"


# ------------------------------------------------------------------------------------ ours vs the reference


def _child_measure(fn) -> dict:
    """Warm-up call, timed call, then this process's peak RSS (ru_maxrss, KiB on Linux)."""
    fn()
    t0 = time.perf_counter()
    fn()
    dt = time.perf_counter() - t0
    return {"time_s": dt, "peak_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}


def _grad_sum(outputs) -> torch.Tensor:
    return sum(v.float().mean() for v in outputs.values() if isinstance(v, torch.Tensor) and v.requires_grad)


def _step(model: torch.nn.Module, call, backward: bool):
    """The measured function: ``call(model)`` (-> dict of output tensors) in eval mode without gradients, or with
    ``backward`` in train mode followed by the backward pass of the outputs' means."""

    def fwd():
        model.eval()
        with torch.no_grad():
            call(model)

    def fwd_bwd():
        model.train()
        model.zero_grad(set_to_none=True)
        _grad_sum(call(model)).backward()

    return fwd_bwd if backward else fwd


def _ours_job(work: Path, config: str, backward: bool, recompute: bool = False, bf16: bool = False) -> dict:
    """In a fresh process with this repository: our network of the translated reference config (with
    ``model.recompute`` when ``recompute``; under CPU bf16 autocast, as ``optim.precision=bf16`` trains, when
    ``bf16``)."""
    from stp3.compat.official import translate_config
    from stp3.models import STP3

    hp = json.loads((work / "reference_config.json").read_text())
    cfg, _, _ = translate_config(hp, config)
    cfg.model.recompute = recompute
    torch.manual_seed(0)
    model = STP3(
        cfg, "prediction"
    )  # 6 future frames of the planning config; the reference's forward has no planner
    batch = torch.load(work / "batch_ours.pt", weights_only=True)

    from stp3.training import precision_autocast

    def call(m):
        with precision_autocast("bf16" if bf16 else "32", "cpu"):
            return m(batch)

    return _child_measure(_step(model, call, backward))


def _reference_job(work: Path, repo: Path, size: str, backward: bool) -> dict:
    """In a fresh process with the reference's ``stp3`` on the path: its STP3 of Planning.yml at ``size``."""
    import argparse as ap

    import numpy as np

    if not hasattr(np, "int"):  # its encoder calls np.int (removed in numpy 1.24)
        np.int = int
    from efficientnet_pytorch import EfficientNet

    EfficientNet.from_pretrained = classmethod(lambda cls, name, **kw: cls.from_name(name))  # no download
    from parity import COMMON, SIZES, _yacs_pairs

    from stp3.config import get_cfg
    from stp3.models.stp3 import STP3

    cfg = get_cfg(ap.Namespace(config_file=str(repo / "stp3/configs/nuscenes/Planning.yml"), opts=[]))
    cfg.merge_from_list(_yacs_pairs(SIZES[size] + COMMON))
    torch.manual_seed(0)
    model = STP3(cfg)
    b = torch.load(work / "batch_reference.pt", weights_only=True)
    args = (b["image"], b["intrinsics"], b["extrinsics"], b["future_egomotion"])

    return _child_measure(_step(model, lambda m: m(*args), backward))


def _run_child(argv: list[str], pythonpath: str, threads: int, timeout: float = 3600) -> dict:
    env = dict(
        os.environ, PYTHONPATH=pythonpath, OMP_NUM_THREADS=str(threads), STP3_BENCH_THREADS=str(threads)
    )
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), *argv],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if proc.returncode == -9:  # the kernel's OOM killer (the reference at paper size on a small machine)
        print(f"  child {' '.join(argv[:1])} killed (SIGKILL: out of memory?)", file=sys.stderr)
        return {"time_s": math.nan, "peak_bytes": math.nan, "killed": True}
    if proc.returncode != 0:
        raise SystemExit(f"benchmark child {' '.join(argv)} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _median_finite(xs) -> float:
    """Median of the finite values (a killed run is NaN); NaN when none."""
    xs = [x for x in xs if math.isfinite(x)]
    return statistics.median(xs) if xs else math.nan


def reference_table(
    repo: str,
    deps: str,
    size: str,
    config: str,
    threads: int,
    rounds: int,
    recompute: bool = False,
    bf16: bool = False,
) -> dict:
    """Ours vs the reference network (docstring item 3); prints one table, returns the medians. ``recompute``:
    ours with ``model.recompute=true`` too; ``bf16``: ours under CPU bf16 autocast too (and bf16 + recompute with
    both), one row each."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import parity

    repo_p = Path(repo).resolve()
    ours_path = str(Path(__file__).resolve().parent.parent)
    ref_path = os.pathsep.join(p for p in (deps, str(repo_p)) if p)
    with tempfile.TemporaryDirectory(prefix="stp3_bench_ref_") as tmp:
        work = Path(tmp)
        from stp3.compat.official import translate_config

        hp = parity._probe_reference_config(repo_p, deps, size, work, timeout=600)
        cfg, _, _ = translate_config(hp, config)
        batch = parity.make_batch(cfg, cfg.planning.n_samples, B=1, seed=0)
        torch.save(
            {k: batch[k] for k in ("image", "intrinsics", "extrinsics", "future_egomotion")},
            work / "batch_ours.pt",
        )
        torch.save(parity.reference_batch(batch, cfg), work / "batch_reference.pt")
        # our variants: (flags of the child, row label)
        variants = {"ours": ([], f"ours ({config}, stage prediction)")}
        if recompute:
            variants["ours_recompute"] = (["--recompute"], f"ours ({config}, model.recompute=true)")
        if bf16:
            variants["ours_bf16"] = (["--bf16"], f"ours ({config}, optim.precision=bf16)")
            if recompute:
                variants["ours_bf16_recompute"] = (
                    ["--bf16", "--recompute"],
                    f"ours ({config}, bf16 + recompute)",
                )
        sides = (*variants, "reference")
        samples: dict = {(side, kind): [] for side in sides for kind in ("forward", "fwd_bwd")}
        for r in range(rounds):
            for kind in ("forward", "fwd_bwd"):
                bwd = ["--backward"] if kind == "fwd_bwd" else []
                for side, (flags, _) in variants.items():
                    samples[(side, kind)].append(
                        _run_child(
                            ["--_ours-job", *flags, "--work", str(work), "--reference-config", config, *bwd],
                            ours_path,
                            threads,
                        )
                    )
                samples[("reference", kind)].append(
                    _run_child(
                        [
                            "--_reference-job",
                            "--work",
                            str(work),
                            "--reference-repo",
                            str(repo_p),
                            "--size",
                            size,
                            *bwd,
                        ],
                        ref_path,
                        threads,
                    )
                )
                print(
                    f"  round {r + 1}/{rounds} {kind}: "
                    + ", ".join(f"{side} {samples[(side, kind)][-1]['time_s']:.2f} s" for side in sides),
                    file=sys.stderr,
                )
    med = {
        f"{side}/{kind}": {m: _median_finite([x[m] for x in v]) for m in ("time_s", "peak_bytes")}
        for (side, kind), v in samples.items()
    }
    H, W = cfg.image.final_dim
    X, Y = cfg.bev_size
    print(
        f"| network ({size}: {H}x{W}, {X}x{Y} BEV, batch 1, {threads} threads, median of {rounds}) | forward s | "
        "forward peak MB | fwd+bwd s | fwd+bwd peak MB |"
    )
    print("|---|---|---|---|---|")
    labels = {side: label for side, (_, label) in variants.items()} | {
        "reference": "reference (OpenDriveLab/ST-P3)"
    }
    for side in sides:
        f, fb = med[f"{side}/forward"], med[f"{side}/fwd_bwd"]
        print(
            f"| {labels[side]} | {_fmt_s(f['time_s'])} | {_fmt_mb(f['peak_bytes'])} | {_fmt_s(fb['time_s'])} | "
            f"{_fmt_mb(fb['peak_bytes'])} |"
        )

    def ratio(side, key, m):  # "-" where a side has no measurement (killed)
        r = med[f"{side}/{key}"][m] / med[f"reference/{key}"][m]
        return f"{r:.2f}x" if math.isfinite(r) else "-"

    for side in sides[:-1]:
        print(
            f"| {side.replace('_', ' ')} / reference | "
            f"{ratio(side, 'forward', 'time_s')} | {ratio(side, 'forward', 'peak_bytes')} | "
            f"{ratio(side, 'fwd_bwd', 'time_s')} | {ratio(side, 'fwd_bwd', 'peak_bytes')} |"
        )
    return {
        "size": size,
        "threads": threads,
        "rounds": rounds,
        "config": config,
        "medians": med,
        "samples": {f"{s}/{k}": v for (s, k), v in samples.items()},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer runs (1 for paper-size models)")
    ap.add_argument("--threads", type=int, default=min(4, os.cpu_count() or 1))
    ap.add_argument("--json", help="also write the results to this JSON file")
    ap.add_argument("--pooling-only", action="store_true", help="only the lift + BEV pooling table")
    ap.add_argument(
        "--reference-repo", help="checkout of OpenDriveLab/ST-P3: the ours-vs-reference table only"
    )
    ap.add_argument(
        "--reference-deps",
        default=os.environ.get("STP3_REFERENCE_DEPS", ""),
        help="the reference's extra packages (default: $STP3_REFERENCE_DEPS)",
    )
    ap.add_argument(
        "--reference-config", default="paper-reference", help="our preset the reference config maps onto"
    )
    ap.add_argument("--size", choices=["small", "paper"], default="paper", help="size of the reference table")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of the reference table")
    ap.add_argument(
        "--recompute", action="store_true", help="reference table: also ours with model.recompute=true"
    )
    ap.add_argument(
        "--bf16",
        action="store_true",
        help="reference table: also ours under CPU bf16 autocast (optim.precision=bf16)",
    )
    ap.add_argument("--work", help=argparse.SUPPRESS)
    ap.add_argument("--backward", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--_ours-job", dest="ours_job", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--_reference-job", dest="reference_job", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.ours_job or args.reference_job:  # a child of the reference table: one JSON line on stdout
        torch.set_num_threads(int(os.environ.get("STP3_BENCH_THREADS", "2")))
        res = (
            _ours_job(Path(args.work), args.reference_config, args.backward, args.recompute, args.bf16)
            if args.ours_job
            else _reference_job(Path(args.work), Path(args.reference_repo), args.size, args.backward)
        )
        print(json.dumps(res))
        return 0
    if args.bf16:  # emulated CPU bf16 is orders slower: the rows would never finish
        from stp3.errors import ConfigError
        from stp3.precision import require_native_cpu_bf16

        try:
            line = require_native_cpu_bf16("--bf16")
        except ConfigError as e:
            print(f"{e}; the bf16 rows are left out", file=sys.stderr)
            args.bf16 = False
        else:
            if line:
                print(line, file=sys.stderr)
    if args.reference_repo:
        print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        res = reference_table(
            args.reference_repo,
            args.reference_deps,
            args.size,
            args.reference_config,
            args.threads,
            1 if args.quick else args.rounds,
            args.recompute,
            args.bf16,
        )
        print(f"\nload average at end: {os.getloadavg()[0]:.1f}")
        if args.json:
            from stp3.metrics import json_safe

            Path(args.json).write_text(json.dumps(json_safe(res), indent=1, allow_nan=False))
        return 0
    os.environ["STP3_BENCH_THREADS"] = str(args.threads)  # read by the spawned workers
    runs_small, runs_big = (3, 1) if args.quick else (7, 2)
    results = {"threads": args.threads, "torch": torch.__version__, "model": [], "pool": []}

    print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(
        f"torch {torch.__version__}, {args.threads} threads, medians "
        f"({runs_small} runs tiny / {runs_big} runs paper); peak = extra resident memory (MB)\n"
    )
    if not args.pooling_only:
        print(
            "| model (stage prediction) | batch | forward s | forward peak MB | fwd+bwd s | fwd+bwd peak MB |"
        )
        print("|---|---|---|---|---|---|")
    for preset, B, runs in () if args.pooling_only else (("tiny", 2, runs_small), ("paper", 1, runs_big)):
        f = _time_and_peak(_job_model, preset, B, False, runs=runs)
        fb = _time_and_peak(_job_model, preset, B, True, runs=runs)
        results["model"].append({"preset": preset, "batch": B, "forward": f, "forward_backward": fb})
        print(
            f"| {preset} | {B} | {f['time_s']:.3f} | {_fmt_mb(f['peak_bytes'])} | {fb['time_s']:.3f} | "
            f"{_fmt_mb(fb['peak_bytes'])} |"
        )
        sys.stdout.flush()

    print("\n| lift + BEV pooling, paper size | forward s | forward peak MB | fwd+bwd s | fwd+bwd peak MB |")
    print("|---|---|---|---|---|")
    rows = {}
    for method, label in (
        ("sparse", "ours: lift_splat (sparse product, cells from the rays)"),
        ("sparse_cells", "ours: bev_pool on precomputed cells"),
        ("baseline", "baseline: outer product + cumsum"),
    ):
        f = _time_and_peak(_job_pool, method, False, runs=runs_small)
        fb = _time_and_peak(_job_pool, method, True, runs=runs_small)
        rows[method] = (f, fb)
        results["pool"].append({"method": method, "forward": f, "forward_backward": fb})
        print(
            f"| {label} | {f['time_s']:.3f} | {_fmt_mb(f['peak_bytes'])} | {fb['time_s']:.3f} | "
            f"{_fmt_mb(fb['peak_bytes'])} |"
        )
        sys.stdout.flush()
    (sf, sfb), (bf, bfb) = rows["sparse"], rows["baseline"]

    def ratio(a, b):
        return f"{a / b:.1f}x" if b > 0 else "inf"

    print(
        f"| baseline / lift_splat | {ratio(bf['time_s'], sf['time_s'])} | "
        f"{ratio(bf['peak_bytes'], sf['peak_bytes'])} | {ratio(bfb['time_s'], sfb['time_s'])} | "
        f"{ratio(bfb['peak_bytes'], sfb['peak_bytes'])} |"
    )
    print(f"\nload average at end: {os.getloadavg()[0]:.1f}")
    if args.json:
        from stp3.files import atomic_write

        with atomic_write(args.json) as tmp, open(tmp, "w") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
