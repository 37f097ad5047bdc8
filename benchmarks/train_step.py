"""Training-step benchmark: steps/s, seconds per phase and FLOP of one optimisation step per stage, on this CPU.

    .venv/bin/python benchmarks/train_step.py [--quick] [--paper] [--threads N] [--stages S,S] [--data D]
        [--against REV] [--rounds N] [--json PATH]

One step is what stp3.training.Trainer's training step does, without DDP: the next batch (data), the model and
the stage's loss under ``optim.precision``'s autocast (forward), zero_grad + backward of the total (backward),
gradient-norm clipping at ``optim.grad_clip``, the finite check and the Adam step (optimiser). The model and the
loss come from stp3.builders (``build_model`` / ``build_loss``: the stage's frozen modules and left-out loss terms
applied), random weights (``model.encoder.pretrained=false``), as the tree holds them now.

Rows:

1. the machine: ``lscpu``'s model name, the CPU flags of interest (avx2, avx512f, avx512_bf16, amx_bf16 /
   amx_tile), torch, the threads (``--threads``, default 2), the load average at the start and at the end (a
   reader can tell whether the machine was idle), and its measured limits in the same run and threads: fp32 GEMM
   1024^3 and 2048^3, a 3x3 convolution (8 x 64 x 56 x 56, 64 -> 64 channels) in NCHW and channels-last, in
   GFLOP/s (median of 5 after 2 warm-ups); also the 1024 GEMM on one thread: when it beats the multi-threaded
   one, other jobs hold the cores (a parallel region waits for its descheduled threads: on a shared 2-core
   machine ``--threads 1`` is then faster and steadier);
2. per stage (``tiny``, batch 2: every stage of the schedule, perception, prediction, planning and ego-mlp;
   ``paper``, batch 1: perception and planning, one quick round, skipped by ``--quick`` unless ``--paper``):
   steps/s and the median step's seconds per phase (the phases of the step whose time is the median, so that they
   add up to its time; the per-phase medians are in the JSON), over ``--steps`` timed steps after the warm-up
   ones (tiny: 2 + 7, ``--quick`` 1 + 5; paper: 1 + 2); GFLOP per forward and per step, and GFLOP/s achieved
   (forward GFLOP / forward s, backward GFLOP / backward s, step GFLOP / step s, with per-phase medians) with the
   step's share of the 2048 GEMM rate, and the 1-minute load average after the stage;
3. per stage and model part (image encoder, lift + BEV pooling, temporal model, prediction, BEV decoder,
   planning, loss, other): forward and backward GFLOP, the seconds its operators ran, and GFLOP/s, from one
   profiled step between the warm-up and the timed steps. FLOP are counted by
   ``torch.utils.flop_counter.FlopCounterMode`` (its totals and its per-module forward table are in the JSON);
   each operator goes to the innermost part it runs for: in the forward, the module being called; in the
   backward, the module whose forward created the autograd node being executed (FlopCounterMode's own module
   tracker loses its place in a backward whose module outputs feed several consumers). Lift + BEV pooling is the
   network's ``lift_splat`` call (wrapped in a module for this step only); other = the network's own code between
   its modules (image normalisation, BEV accumulation, the planner's inputs). Only matmuls, convolutions and
   attention have FLOP formulas: elementwise work, normalisation, softmax and the pooling's index_add count 0
   (so the lift shows time but no FLOP). torch 2.14's formula for the convolution backward counts a grouped
   (depthwise) convolution's weight gradient as if it were dense (the tiny network's backward then reads 8x its
   forward); here it is replaced (``--torch-conv-formula`` keeps it) by the forward's multiply-adds once per
   gradient computed. Operator times exclude the Python between operators, so they add up to less than a step;
4. ``--against REV``: the same stages of ``tiny`` for another git revision, checked out in a temporary
   ``git worktree`` (removed afterwards); each measurement (2 warm-up steps, then 5 timed, ``--quick`` 3) in its
   own fresh subprocess (this file, with PYTHONPATH=<that tree>, so that it imports that tree's stp3: only
   ``load_config``, the stage builders and the batches saved by this run), this tree and REV interleaved per
   stage and round; the ratio this tree / REV of steps/s per stage (medians over ``--rounds``, with the range: on
   a shared machine the spread shows whether a ratio means anything). Both sides step on the same preloaded
   batches, so the data phase is out of these steps. A revision that lacks the config key or the builders is
   named in one line and skipped. "this tree" is the working tree as it is, uncommitted changes included.

Data: ``--data synthetic`` (default for tiny): real batches of a small synthetic world (one scene of 13 keyframes
at 400x225, generated and preprocessed with the tiny config into a temporary folder, ~15 s), read through
stp3.data.dataset.make_dataloader as the Trainer reads them, so the data phase is timed; ``--data random`` (and
``paper`` always): a random batch with exactly the keys, shapes and dtypes of stp3/data/dataset.py's batch table
for the preset and the stage's windows (``random_batch``), and the data phase is not timed ("-").

``--json PATH`` writes everything (machine, limits, every step's phases, the FLOP tables, the --against samples).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from math import prod
from pathlib import Path
from typing import Callable, Iterable, Optional

import torch
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from model import _measure, _median_finite, _rig  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PHASES = ("data", "forward", "backward", "optimiser")
PARTS = (
    "image encoder",
    "lift + BEV pooling",
    "temporal model",
    "prediction",
    "BEV decoder",
    "planning",
    "loss",
    "other",
)
# the network's top-level modules -> the part they belong to (a module not named here counts as "other")
CHILD_PARTS = {
    "encoder": "image encoder",
    "temporal": "temporal model",
    "distribution": "prediction",
    "predictor": "prediction",
    "prediction_tail": "prediction",
    "decoder": "BEV decoder",
    "planner": "planning",
}
TINY_STAGES = ("perception", "prediction", "planning", "ego-mlp")
PAPER_STAGES = ("perception", "planning")
OVERRIDES = ["model.encoder.pretrained=false"]  # random weights: speed, not accuracy
FLAGS_OF_INTEREST = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")


class MissingApi(RuntimeError):
    """The stp3 on the path lacks something this benchmark calls (an older revision)."""


# ---------------------------------------------------------------------------------------------- FLOP and time


def conv_backward_flop(
    grad_out_shape,
    x_shape,
    w_shape,
    _bias,
    _stride,
    _padding,
    _dilation,
    transposed,
    _output_padding,
    _groups,
    output_mask,
    out_shape=None,
    **kwargs,
) -> int:
    """FLOP (2 per multiply-add) of ``aten.convolution_backward`` from its shapes: grad_out (N, C_out, *out),
    x (N, C_in, *in), weight (C_out, C_in / groups, *k) (transposed: (C_in, C_out / groups, *k)). Each gradient
    computed (``output_mask``: input, weight) takes the forward's multiply-adds once more: every (output position,
    weight element) pair of a convolution (every input position of a transposed one), the groups included, as the
    weight's shape holds only C_in / groups inputs per output channel."""
    positions = prod((x_shape if transposed else grad_out_shape)[2:])
    forward = 2 * x_shape[0] * positions * prod(w_shape)
    return forward * (int(bool(output_mask[0])) + int(bool(output_mask[1])))


def flop_counter(torch_conv_formula: bool = False):
    """A FlopCounterMode (no printing, every depth), with :func:`conv_backward_flop` for the convolution backward
    unless ``torch_conv_formula``."""
    from torch.utils.flop_counter import FlopCounterMode

    mapping = {} if torch_conv_formula else {torch.ops.aten.convolution_backward: conv_backward_flop}
    return FlopCounterMode(display=False, depth=None, custom_mapping=mapping)


_PROBE: list = []


def _sequence_now() -> int:
    """The autograd sequence number the next node created on this thread gets (a probe node takes this one)."""
    if not _PROBE:
        _PROBE.append(torch.ones((), requires_grad=True))
    with torch.enable_grad():
        return (_PROBE[0] * 1.0).grad_fn._sequence_nr()


class PartTracker:
    """Which part of ``parts`` (module -> part name) an operator runs for: in the forward (or a forward recomputed
    in the backward) the innermost of those modules being called; in the backward the innermost whose forward
    created the autograd node being executed (autograd nodes are numbered in creation order, so each module's
    forward owns the numbers created between its start and its end); "other" when none."""

    def __init__(self, parts: dict[nn.Module, str]):
        self.parts = parts
        self.stack: list[tuple[nn.Module, int]] = []
        self.spans: list[tuple[int, int, str]] = []  # (first, end) sequence numbers of a forward, part

    def __enter__(self):
        from torch.nn.modules.module import register_module_forward_hook, register_module_forward_pre_hook

        self._handles = [
            register_module_forward_pre_hook(self._pre),
            register_module_forward_hook(self._post),
        ]
        return self

    def __exit__(self, *exc):
        for h in self._handles:
            h.remove()

    def _pre(self, mod, args):
        """Global forward pre-hook: ``args`` are the module's inputs, tensors of any shape (not read)."""
        if mod in self.parts:
            self.stack.append((mod, _sequence_now()))

    def _post(self, mod, args, out):
        """Global forward hook: ``args`` / ``out`` the module's inputs and outputs, any shapes (not read)."""
        if mod in self.parts and self.stack and self.stack[-1][0] is mod:
            _, first = self.stack.pop()
            self.spans.append((first, _sequence_now(), self.parts[mod]))

    def current(self) -> str:
        if self.stack:
            return self.parts[self.stack[-1][0]]
        node = torch._C._current_autograd_node()
        if node is None:
            return "other"
        seq = node._sequence_nr()
        inside = [(first, part) for first, end, part in self.spans if first <= seq < end]
        return max(inside, key=lambda x: x[0])[1] if inside else "other"


class OpProfile(TorchDispatchMode):
    """Times every operator and counts its FLOP with ``registry`` (a FlopCounterMode's ``flop_registry``), per
    phase (forward / backward: whether autograd's engine is running) and per part (``tracker.current()``).
    Entered before the FlopCounterMode, so that it sees the operators that FlopCounterMode counts (after its
    decompositions)."""

    def __init__(self, tracker: PartTracker, registry: dict):
        super().__init__()
        self.tracker, self.registry = tracker, registry
        self.flop = {p: defaultdict(int) for p in ("forward", "backward")}
        self.seconds = {p: defaultdict(float) for p in ("forward", "backward")}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        """Any operator: ``args`` / ``kwargs`` its inputs (tensors of any shape), returns its outputs."""
        kwargs = kwargs or {}
        t0 = time.perf_counter()
        out = func(*args, **kwargs)
        dt = time.perf_counter() - t0
        phase = "backward" if torch._C._current_graph_task_id() != -1 else "forward"
        part = self.tracker.current()
        self.seconds[phase][part] += dt
        formula = self.registry.get(func._overloadpacket)
        if formula is not None:
            self.flop[phase][part] += int(formula(*args, **kwargs, out_val=out))
        return out


def profile(
    run: Callable[[], torch.Tensor], parts: dict[nn.Module, str], torch_conv_formula: bool = False
) -> dict:
    """One forward, ``run()`` (returns the scalar to differentiate), and its backward, profiled: FLOP counted by
    FlopCounterMode, operator seconds, both per part (:class:`PartTracker`). Returns {"forward" | "backward":
    {"flop": {part: n}, "seconds": {part: s}}, "flop_counter": {"forward": n, "backward": n} (FlopCounterMode's
    totals, which the parts add up to), "modules_forward": {module name: n} (FlopCounterMode's own per-module
    table of the forward, two levels deep)}. Gradients are left in the parameters' .grad."""
    fc = flop_counter(torch_conv_formula)
    with PartTracker(parts) as tracker, OpProfile(tracker, fc.flop_registry) as prof, fc:
        total = run()
        fwd_total = fc.get_total_flops()
        modules = {k: sum(v.values()) for k, v in fc.get_flop_counts().items() if k.count(".") <= 2}
        total.backward()
        bwd_total = fc.get_total_flops() - fwd_total
    out = {
        phase: {"flop": dict(prof.flop[phase]), "seconds": dict(prof.seconds[phase])}
        for phase in ("forward", "backward")
    }
    out["flop_counter"] = {"forward": fwd_total, "backward": bwd_total}
    out["modules_forward"] = modules
    return out


class _LiftPart(nn.Module):
    """The network's lift_splat function as a module, so that the part tracker sees its call."""

    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, *args, **kwargs):
        """lift_splat's arguments (stp3.models.lift: features (B, R, N, C, H_e, W_e), depth probabilities
        (B, R, N, D, H_e, W_e), the frustum, intrinsics, extrinsics, egomotion, the config) -> its BEV
        (B, R, C, X, Y)."""
        return self.fn(*args, **kwargs)


@contextlib.contextmanager
def lift_as_module():
    """For the profiled step: stp3.models.stp3's ``lift_splat`` replaced by a module calling it (yields that module,
    or None where the network has no such function: the lift then counts as "other")."""
    try:
        import stp3.models.stp3 as net
    except ImportError:
        yield None
        return
    fn = getattr(net, "lift_splat", None)
    if fn is None:
        yield None
        return
    part = _LiftPart(fn)
    net.lift_splat = part
    try:
        yield part
    finally:
        net.lift_splat = fn


def network_parts(model: nn.Module, loss: nn.Module, lift: Optional[nn.Module], network: bool) -> dict:
    """module -> part name for the profile: the network's top-level modules by CHILD_PARTS (others: "other"),
    the network itself "other" (its own code between modules), the lift module, the loss; a baseline model
    (``network`` False) is all "planning"."""
    if not network:
        return {model: "planning", loss: "loss"}
    parts = {model: "other", loss: "loss"}
    for name, child in model.named_children():
        parts[child] = CHILD_PARTS.get(name, "other")
    if lift is not None:
        parts[lift] = "lift + BEV pooling"
    return parts


# ---------------------------------------------------------------------------------------------- batches


def random_batch(cfg, stage: str, B: int, seed: int = 0) -> dict:
    """A batch with the keys, shapes and dtypes of stp3/data/dataset.py's table for ``stage``'s windows (S = R + F,
    F = cfg.future_frames(planning window)): uint8 random images, benchmarks/model.py's six-camera rig and 2 m /
    frame egomotion, a few 4 x 2-cell vehicles (instance ids, their masks, centres, offsets / flows with the ignore
    index elsewhere), a pedestrian cell, a drivable band and a lane divider, depth bins on half the pixels (the
    rest ignored), a straight expert trajectory at 4 m/s, command FORWARD.

    -> image (B, R, N, 3, H, W) uint8; intrinsics (B, R, N, 3, 3); extrinsics (B, R, N, 4, 4); future_egomotion
    (B, S, 4, 4); segmentation, pedestrian, instance (B, S, X, Y) int64; centerness (B, S, 1, X, Y); offset, flow
    (B, S, 2, X, Y); hdmap (B, L, X, Y) int64; gt_trajectory (B, T, 3); gt_trajectory_mask (B, T) bool; command
    (B,) int64; speed, curvature (B,); depth (B, R, N, H_e, W_e) int64; sample_token, scene: lists of B str."""
    from stp3.stages import get_stage

    g = torch.Generator().manual_seed(seed)
    R, N = cfg.time.receptive_field, cfg.n_cameras
    S = R + cfg.future_frames(get_stage(stage).planning_window)
    H, W = cfg.image.final_dim
    He, We = cfg.feature_size
    X, Y = cfg.bev_size
    T, L, D = cfg.planning.horizon, len(cfg.data.hdmap_layers), cfg.depth_bins
    ign = cfg.instance.ignore_index
    intr, ext, ego = _rig(cfg, B)
    instance = torch.zeros(B, S, X, Y, dtype=torch.int64)
    centerness = torch.zeros(B, S, 1, X, Y)
    for b in range(B):
        for i in range(1, 5):
            x0 = int(torch.randint(0, X - 4, (), generator=g))
            y0 = int(torch.randint(0, Y - 2, (), generator=g))
            instance[b, :, x0 : x0 + 4, y0 : y0 + 2] = i
            centerness[b, :, 0, x0 + 2, y0 + 1] = 1.0
    fg = instance > 0
    offset = torch.where(fg[:, :, None], torch.zeros(B, S, 2, X, Y), torch.full((B, S, 2, X, Y), float(ign)))
    pedestrian = torch.zeros(B, S, X, Y, dtype=torch.int64)
    pedestrian[:, :, X // 3, Y // 3] = 1
    hdmap = torch.zeros(B, L, X, Y, dtype=torch.int64)
    for i, layer in enumerate(cfg.data.hdmap_layers):
        if layer == "drivable_area":
            hdmap[:, i, :, Y // 2 - Y // 8 : Y // 2 + Y // 8] = 1
        else:
            hdmap[:, i, :, Y // 2] = 1
    depth = torch.randint(0, D, (B, R, N, He, We), generator=g)
    depth[torch.rand(B, R, N, He, We, generator=g) < 0.5] = cfg.depth.ignore_index
    t = 0.5 * torch.arange(1, T + 1, dtype=torch.float32)
    traj = torch.stack([4.0 * t, torch.zeros(T), torch.zeros(T)], -1)
    return {
        "image": torch.randint(0, 256, (B, R, N, 3, H, W), generator=g, dtype=torch.uint8),
        "intrinsics": intr,
        "extrinsics": ext,
        "future_egomotion": ego[:, :1].expand(B, S, 4, 4).clone(),
        "segmentation": fg.long(),
        "pedestrian": pedestrian,
        "instance": instance,
        "centerness": centerness,
        "offset": offset,
        "flow": offset.clone(),
        "hdmap": hdmap,
        "gt_trajectory": traj.expand(B, T, 3).clone(),
        "gt_trajectory_mask": torch.ones(B, T, dtype=torch.bool),
        "command": torch.ones(B, dtype=torch.int64),
        "speed": torch.full((B,), 4.0),
        "curvature": torch.zeros(B),
        "depth": depth,
        "sample_token": [f"random-{b}" for b in range(B)],
        "scene": ["random"] * B,
    }


def synthetic_cache(folder: Path, cfg) -> Path:
    """A small synthetic world (one v1.0-mini train scene of 13 keyframes at 400x225, seed 0) preprocessed with
    ``cfg`` (images cached) into ``folder``/cache; returns the cache folder."""
    from data_tools.preprocess import PreprocessOptions, run_preprocess
    from data_tools.synthetic import generate_world

    world = folder / "world"
    generate_world(
        world, version="v1.0-mini", n_scenes=1, samples_per_scene=13, image_size=(400, 225), seed=0
    )
    cache = folder / "cache"
    opts = PreprocessOptions(
        dataroot=str(world),
        version="v1.0-mini",
        out=str(cache),
        splits=("train",),
        cache_images=True,
        progress=False,
    )
    run_preprocess(cfg, opts)
    return cache


class LoaderBatches:
    """The training loader's batches of a cache for a stage, as the Trainer reads them (stp3.training's
    build_dataset, stp3.data.dataset.make_dataloader with the config's workers, shuffled), started again when an
    epoch ends; ``next()`` is the data phase."""

    def __init__(self, cache: Path, cfg, stage: str):
        from stp3.data.dataset import make_dataloader
        from stp3.training import build_dataset

        self.dataset = build_dataset(cache, cfg, "train", stage)
        self.loader = make_dataloader(self.dataset, cfg, shuffle=True, device="cpu")
        self._it = iter(self.loader)

    def __call__(self) -> dict:
        try:
            return next(self._it)
        except StopIteration:
            self._it = iter(self.loader)
            return next(self._it)

    def first(self, n: int) -> list[dict]:
        """Up to ``n`` batches of a fresh pass (saved for the --against children)."""
        out = []
        for batch in self.loader:
            out.append(batch)
            if len(out) == n:
                break
        return out


# ---------------------------------------------------------------------------------------------- the step


def _builders():
    try:
        from stp3.builders import build_loss, build_model
    except ImportError as e:
        raise MissingApi(f"stp3.builders.build_model / build_loss ({e})") from None
    return build_model, build_loss


def _autocast(cfg):
    """The Trainer's autocast for ``optim.precision`` on the CPU (none where this stp3 has no precision_autocast;
    both presets train in fp32 on the CPU)."""
    try:
        from stp3.training import precision_autocast
    except ImportError:
        return contextlib.nullcontext()
    return precision_autocast(cfg.optim.precision, "cpu")


def _is_network(stage: str) -> bool:
    try:
        from stp3.stages import get_stage
    except ImportError:
        return stage != "ego-mlp"
    return get_stage(stage).network


def median_step(samples: list[dict]) -> dict:
    """The sample (a step's {"step": s, phase: s}) whose step time is the median (the lower middle for an even
    count), so that its phases add up to its step time."""
    ordered = sorted(samples, key=lambda s: s["step"])
    return ordered[(len(ordered) - 1) // 2]


def time_steps(
    cfg,
    stage: str,
    next_batch: Callable[[], dict],
    steps: int,
    warmup: int,
    data_timed: bool,
    after_warmup: Optional[Callable] = None,
) -> dict:
    """Build the stage's model + loss (stp3.builders) and Adam as the Trainer does, run ``warmup`` steps, then
    ``steps`` timed ones, each phase timed (module docstring). ``next_batch()`` -> a batch (stp3/data/dataset.py
    keys); ``data_timed`` False: its time is not a data phase (preloaded batches) and reads 0.
    ``after_warmup(model, loss, batch)``: called once between the warm-up and the timed steps (the profiled step:
    warm, so that its operator times are not the first calls' kernel builds and allocations).

    Returns {"samples": [{"step", "data", "forward", "backward", "optimiser"} per timed step, seconds],
    "step_s": the median (the lower middle for an even count), "steps_per_s", "phases_s": that step's phases,
    "phase_medians_s", "parameters", "trained_parameters"}."""
    build_model, build_loss = _builders()
    torch.manual_seed(0)
    model, loss = build_model(cfg, stage), build_loss(cfg, stage)
    model.train()
    loss.train()
    params = [p for p in (*model.parameters(), *loss.parameters()) if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)

    def one_step() -> dict:
        t0 = time.perf_counter()
        batch = next_batch()
        t1 = time.perf_counter()
        with _autocast(cfg):
            total = loss(model(batch), batch)["total"]
        t2 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        t3 = time.perf_counter()
        with_grad = [p for p in params if p.grad is not None]
        norm = (
            torch.nn.utils.clip_grad_norm_(with_grad, cfg.optim.grad_clip) if with_grad else torch.zeros(())
        )
        if bool(torch.isfinite(total.detach())) and math.isfinite(float(norm)):
            optimizer.step()
        t4 = time.perf_counter()
        start = t0 if data_timed else t1  # a preloaded batch's fetch is no part of the step
        phases = {"data": t1 - start, "forward": t2 - t1, "backward": t3 - t2, "optimiser": t4 - t3}
        return {"step": t4 - start, **phases}

    for _ in range(warmup):
        one_step()
    if after_warmup is not None:
        after_warmup(model, loss, next_batch())
    samples = [one_step() for _ in range(steps)]
    mid = median_step(samples)
    return {
        "samples": samples,
        "step_s": mid["step"],
        "steps_per_s": 1.0 / mid["step"],
        "phases_s": {p: mid[p] for p in PHASES} | {"step": mid["step"]},
        "phase_medians_s": {p: statistics.median(s[p] for s in samples) for p in PHASES},
        "parameters": sum(p.numel() for p in model.parameters()),
        "trained_parameters": sum(p.numel() for p in params),
    }


def measure_stage(
    cfg,
    stage: str,
    next_batch: Callable[[], dict],
    steps: int,
    warmup: int,
    data_timed: bool,
    torch_conv_formula: bool = False,
) -> dict:
    """The stage's row of tables 2 and 3: :func:`time_steps` with one profiled step after the warm-up
    (:func:`profile`, its gradients discarded), then the FLOP per step and part and the rates. ``next_batch()``
    -> a batch as in stp3/data/dataset.py; ``data_timed``: whether fetching it is the data phase (real data) or
    preloaded.

    Returns time_steps' dict plus "profile" (profile()'s dict), "gflop" {"forward", "backward", "step"},
    "gflop_s" {"forward", "backward", "step"} (with the timed medians) and "parts" {part: {"forward_gflop",
    "backward_gflop", "forward_s", "backward_s", "forward_gflop_s", "backward_gflop_s"}}."""
    prof: dict = {}

    def profiled(model, loss, batch):
        with lift_as_module() as lift:
            parts = network_parts(model, loss, lift, _is_network(stage))
            with _autocast(cfg):
                prof.update(profile(lambda: loss(model(batch), batch)["total"], parts, torch_conv_formula))
        model.zero_grad(set_to_none=True)
        loss.zero_grad(set_to_none=True)

    res = time_steps(cfg, stage, next_batch, steps, warmup, data_timed, after_warmup=profiled)
    fwd, bwd = (sum(prof[p]["flop"].values()) / 1e9 for p in ("forward", "backward"))
    ph = res["phase_medians_s"]
    res["profile"] = prof
    res["gflop"] = {"forward": fwd, "backward": bwd, "step": fwd + bwd}
    res["gflop_s"] = {
        "forward": fwd / ph["forward"],
        "backward": bwd / ph["backward"],
        "step": (fwd + bwd) / res["step_s"],
    }
    parts = {}
    for part in PARTS:
        row = {}
        for p in ("forward", "backward"):
            g = prof[p]["flop"].get(part, 0) / 1e9
            s = prof[p]["seconds"].get(part, 0.0)
            row |= {f"{p}_gflop": g, f"{p}_s": s, f"{p}_gflop_s": g / s if s > 0 else 0.0}
        if row["forward_s"] or row["backward_s"] or row["forward_gflop"] or row["backward_gflop"]:
            parts[part] = row
    res["parts"] = parts
    return res


# ---------------------------------------------------------------------------------------------- the machine


def machine_info(threads: int) -> dict:
    """lscpu's model name, the flags of interest (from /proc/cpuinfo), torch, threads, cores."""
    from stp3.precision import read_cpuinfo

    info = read_cpuinfo()
    model = info.model
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        model = next(ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name"))
    except (OSError, subprocess.SubprocessError, StopIteration):
        pass
    return {
        "cpu": model,
        "flags": {f: f in info.flags for f in FLAGS_OF_INTEREST},
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "threads": threads,
    }


def machine_limits(threads: int, runs: int = 5) -> dict:
    """GFLOP/s of fp32 GEMM (1024^3, 2048^3; also 1024^3 on one thread) and of a 3x3 convolution (8 x 64 x 56 x 56,
    64 -> 64 channels, padding 1) in NCHW and channels-last: medians of ``runs`` after warm-ups
    (benchmarks/model.py's _measure), on ``threads`` threads."""
    g = torch.Generator().manual_seed(0)
    out = {}

    def rate(name, fn, flop, n_threads=threads):
        torch.set_num_threads(n_threads)
        try:
            t = _measure(fn, runs)["time_s"]
        finally:
            torch.set_num_threads(threads)
        out[name] = {"gflop": flop / 1e9, "time_s": t, "gflop_s": flop / 1e9 / t, "threads": n_threads}

    for n in (1024, 2048):
        a, b = torch.randn(n, n, generator=g), torch.randn(n, n, generator=g)
        rate(f"gemm_{n}", lambda a=a, b=b: torch.mm(a, b), 2 * n**3)
    a, b = torch.randn(1024, 1024, generator=g), torch.randn(1024, 1024, generator=g)
    rate("gemm_1024_1thread", lambda: torch.mm(a, b), 2 * 1024**3, n_threads=1)
    conv = nn.Conv2d(64, 64, 3, padding=1, bias=False)
    x = torch.randn(8, 64, 56, 56, generator=g)
    flop = 2 * 8 * 56 * 56 * 64 * 64 * 9
    with torch.no_grad():
        rate("conv3x3_nchw", lambda: conv(x), flop)
        conv_cl = nn.Conv2d(64, 64, 3, padding=1, bias=False).to(memory_format=torch.channels_last)
        x_cl = x.to(memory_format=torch.channels_last)
        rate("conv3x3_channels_last", lambda: conv_cl(x_cl), flop)
    return out


LIMIT_LABELS = {
    "gemm_1024": "fp32 GEMM 1024x1024x1024",
    "gemm_2048": "fp32 GEMM 2048x2048x2048",
    "gemm_1024_1thread": "fp32 GEMM 1024^3, one thread",
    "conv3x3_nchw": "3x3 conv 8x64x56x56 -> 64, NCHW",
    "conv3x3_channels_last": "3x3 conv 8x64x56x56 -> 64, channels-last",
}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


# ---------------------------------------------------------------------------------------------- --against


def _child(work: Path, preset: str, stage: str, steps: int, warmup: int) -> dict:
    """In a fresh process with some tree's stp3 on PYTHONPATH: time_steps of ``stage`` on the batches this run
    saved (work/<preset>_<stage>.pt), cycled; {"missing": what} where that stp3 lacks an API."""
    import stp3

    try:
        from stp3.config import load_config

        cfg = load_config(preset, OVERRIDES)
        batches = torch.load(work / f"{preset}_{stage}.pt", weights_only=True)
        k = [0]

        def next_batch():
            k[0] += 1
            return batches[(k[0] - 1) % len(batches)]

        res = time_steps(cfg, stage, next_batch, steps, warmup, data_timed=False)
    except (MissingApi, ImportError, AttributeError) as e:
        return {"missing": str(e).splitlines()[0] if str(e) else type(e).__name__}
    except Exception as e:  # an older config or model that refuses these batches (e.g. an unknown key)
        if type(e).__name__ in ("ConfigError", "UserError"):
            return {"missing": str(e).splitlines()[0]}
        raise
    return res | {"stp3": str(Path(stp3.__file__).resolve().parent.parent)}


def _run_child(root: Path, threads: int, argv: list[str], timeout: float = 1800) -> dict:
    env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS=str(threads))
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--threads", str(threads), *argv],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=str(root),
    )
    if proc.returncode != 0:
        raise SystemExit(f"benchmark child {' '.join(argv)} ({root}) failed:\n{proc.stderr[-3000:]}")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    if "stp3" in res and Path(res["stp3"]) != root.resolve():
        raise SystemExit(f"benchmark child imported stp3 from {res['stp3']}, not from {root}")
    return res


def against(
    rev: str, work: Path, stages: Iterable[str], rounds: int, steps: int, warmup: int, threads: int
) -> dict:
    """Table 4: ``rev`` checked out in a temporary worktree (removed afterwards); per round and stage a fresh child
    with this tree, then one with ``rev`` (work/tiny_<stage>.pt must hold the batches). Returns {"rev", "commit",
    "label", "stages": {stage: {"ours": [steps/s per round], "theirs": [...], "ratio": median ours / median
    theirs, "runs": {"ours" | "theirs": [each child's medians and the 1-minute load before it]}} or {"skipped":
    line}}."""
    commit = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--verify", f"{rev}^{{commit}}"], capture_output=True, text=True
    )
    if commit.returncode != 0:
        raise SystemExit(f"--against {rev}: not a revision of {ROOT} ({commit.stderr.strip()})")
    sha = commit.stdout.strip()
    tree = Path(tempfile.mkdtemp(prefix="stp3_against_")) / "tree"
    added = subprocess.run(
        ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), sha],
        capture_output=True,
        text=True,
    )
    if added.returncode != 0:
        shutil.rmtree(tree.parent, ignore_errors=True)
        raise SystemExit(f"--against {rev}: git worktree add failed: {added.stderr.strip()}")
    label = rev if sha.startswith(rev) else f"{rev} ({sha[:7]})"
    out: dict = {"rev": rev, "commit": sha, "label": label, "stages": {}}
    try:
        samples = {s: {"ours": [], "theirs": []} for s in stages}
        runs = {s: {"ours": [], "theirs": []} for s in stages}
        skipped: dict[str, str] = {}
        for r in range(rounds):
            for stage in stages:
                if stage in skipped:
                    continue
                argv = [
                    "--_child",
                    "--work",
                    str(work),
                    "--stage",
                    stage,
                    "--steps",
                    str(steps),
                    "--warmup",
                    str(warmup),
                ]
                for side, root in (("ours", ROOT), ("theirs", tree)):
                    load = _load()[0]
                    res = _run_child(root, threads, argv)
                    if "missing" in res:
                        skipped[stage] = f"{rev} ({sha[:7]}) lacks what the benchmark calls: {res['missing']}"
                        print(f"  --against: stage {stage} skipped: {skipped[stage]}", file=sys.stderr)
                        break
                    samples[stage][side].append(res["steps_per_s"])
                    keep = ("step_s", "steps_per_s", "phases_s", "phase_medians_s")
                    runs[stage][side].append({"load_1min_before": load} | {k: res[k] for k in keep})
                if stage not in skipped:
                    print(
                        f"  round {r + 1}/{rounds} {stage}: this tree {samples[stage]['ours'][-1]:.3f} steps/s, "
                        f"{rev} {samples[stage]['theirs'][-1]:.3f} steps/s",
                        file=sys.stderr,
                    )
        for stage in stages:
            if stage in skipped:
                out["stages"][stage] = {"skipped": skipped[stage]}
                continue
            o, t = _median_finite(samples[stage]["ours"]), _median_finite(samples[stage]["theirs"])
            out["stages"][stage] = {
                **samples[stage],
                "ours_median": o,
                "theirs_median": t,
                "ratio": o / t,
                "runs": runs[stage],
            }
    finally:
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], capture_output=True
        )
        subprocess.run(["git", "-C", str(ROOT), "worktree", "prune"], capture_output=True)
        shutil.rmtree(tree.parent, ignore_errors=True)
    return out


# ---------------------------------------------------------------------------------------------- output


def _f(x: Optional[float], fmt: str = ".3f") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, fmt)


def print_tables(res: dict) -> None:
    m, lim = res["machine"], res["limits"]
    flags = ", ".join(f"{f} {'yes' if v else 'no'}" for f, v in m["flags"].items())
    print(f"machine: {m['cpu']}, {m['cores']} cores ({flags}); torch {m['torch']}, {m['threads']} threads")
    print(f"load average (1, 5, 15 min) at start: {res['load_start']}, at end: {res['load_end']}\n")
    print(f"| measured limit ({m['threads']} threads unless said) | GFLOP | s | GFLOP/s |")
    print("|---|---|---|---|")
    for k, v in lim.items():
        print(f"| {LIMIT_LABELS.get(k, k)} | {v['gflop']:.2f} | {v['time_s']:.4f} | {v['gflop_s']:.1f} |")
    peak = lim["gemm_2048"]["gflop_s"]
    print(
        "\n| preset / stage | batch | data | steps/s | step s | data s | forward s | backward s | optimiser s "
        "| GFLOP fwd / step | GFLOP/s fwd / bwd / step | step % of GEMM 2048 | load after |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in res["stages"]:
        ph = r["phases_s"]
        print(
            f"| {r['preset']} / {r['stage']} | {r['batch']} | {r['data_source']} | {r['steps_per_s']:.3f} | "
            f"{ph['step']:.3f} | {_f(ph['data']) if r['data_timed'] else '-'} | {ph['forward']:.3f} | "
            f"{ph['backward']:.3f} | {ph['optimiser']:.3f} | {r['gflop']['forward']:.2f} / {r['gflop']['step']:.2f}"
            f" | {r['gflop_s']['forward']:.1f} / {r['gflop_s']['backward']:.1f} / {r['gflop_s']['step']:.1f} | "
            f"{100 * r['gflop_s']['step'] / peak:.0f} % | {r['load_1min_after']:.1f} |"
        )
    print(
        "\n| preset / stage / part | fwd GFLOP | bwd GFLOP | fwd ops s | bwd ops s | fwd GFLOP/s | bwd GFLOP/s "
        "| share of op time |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in res["stages"]:
        total = sum(v["forward_s"] + v["backward_s"] for v in r["parts"].values()) or 1.0
        for part, v in r["parts"].items():
            print(
                f"| {r['preset']} / {r['stage']} / {part} | {v['forward_gflop']:.3f} | {v['backward_gflop']:.3f} | "
                f"{v['forward_s']:.3f} | {v['backward_s']:.3f} | {v['forward_gflop_s']:.1f} | "
                f"{v['backward_gflop_s']:.1f} | {100 * (v['forward_s'] + v['backward_s']) / total:.0f} % |"
            )
    ag = res.get("against")
    if ag:
        print(
            f"\n| tiny stage (median of rounds; range) | this tree steps/s | {ag['label']} steps/s | this tree / "
            f"{ag['rev']} | rounds |"
        )
        print("|---|---|---|---|---|")
        for stage, v in ag["stages"].items():
            if "skipped" in v:
                print(f"| {stage} | - | - | skipped: {v['skipped']} | - |")
                continue
            o, t = v["ours"], v["theirs"]
            print(
                f"| {stage} | {v['ours_median']:.3f} ({min(o):.3f}-{max(o):.3f}) | {v['theirs_median']:.3f} "
                f"({min(t):.3f}-{max(t):.3f}) | {v['ratio']:.2f}x | {len(o)} |"
            )


# ---------------------------------------------------------------------------------------------- main


def run(
    presets: list[tuple[str, int, tuple[str, ...], int, int]],
    data: str,
    threads: int,
    work: Path,
    against_rev: Optional[str] = None,
    rounds: int = 3,
    child_steps: tuple[int, int] = (5, 2),
    torch_conv_formula: bool = False,
    limit_runs: int = 5,
) -> dict:
    """Everything the tables show, as a dict: ``presets`` = [(preset, batch, stages, steps, warm-up)]; ``data``:
    "synthetic" (tiny's batches from a synthetic world cache built in ``work``) or "random"; ``against_rev``:
    table 4 with ``rounds`` rounds of ``child_steps`` = (steps, warm-up) per child."""
    from stp3.config import load_config

    torch.set_num_threads(threads)
    res: dict = {"load_start": _load(), "machine": machine_info(threads), "stages": []}
    res["limits"] = machine_limits(threads, limit_runs)
    for preset, B, stages, steps, warmup in presets:
        cfg = load_config(preset, [*OVERRIDES, f"optim.batch_size={B}"])
        real = data == "synthetic" and preset == "tiny"
        if real:
            t0 = time.perf_counter()
            cache = synthetic_cache(work / "synthetic", cfg)
            res["synthetic_cache_s"] = time.perf_counter() - t0
            print(f"  synthetic world + cache: {res['synthetic_cache_s']:.0f} s", file=sys.stderr)
        for stage in stages:
            if real:
                loader = LoaderBatches(cache, cfg, stage)
                next_batch = loader
                if against_rev and preset == "tiny":
                    torch.save(loader.first(4), work / f"tiny_{stage}.pt")
            else:
                batch = random_batch(cfg, stage, B)
                next_batch = lambda batch=batch: batch  # noqa: E731
                if against_rev and preset == "tiny":
                    torch.save([batch], work / f"tiny_{stage}.pt")
            t0 = time.perf_counter()
            r = measure_stage(cfg, stage, next_batch, steps, warmup, real, torch_conv_formula)
            r |= {
                "preset": preset,
                "stage": stage,
                "batch": B,
                "data_source": "synthetic" if real else "random",
                "data_timed": real,
                "steps": steps,
                "warmup": warmup,
                "wall_s": time.perf_counter() - t0,
            }
            r["load_1min_after"] = _load()[0]
            res["stages"].append(r)
            print(
                f"  {preset} {stage}: {r['steps_per_s']:.3f} steps/s ({r['wall_s']:.0f} s)", file=sys.stderr
            )
    if against_rev:
        tiny = next((p for p in presets if p[0] == "tiny"), None)
        if tiny is None:
            raise SystemExit("--against compares the tiny stages: drop --stages that leave none")
        res["against"] = against(against_rev, work, tiny[2], rounds, *child_steps, threads)
    res["load_end"] = _load()
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps; paper skipped unless --paper")
    ap.add_argument("--paper", action="store_true", help="measure paper even with --quick")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--stages", help="comma list of tiny stages (default: all four)")
    ap.add_argument("--steps", type=int, help="timed steps per tiny stage (default 7, --quick 5)")
    ap.add_argument("--warmup", type=int, help="warm-up steps per tiny stage (default 2, --quick 1)")
    ap.add_argument("--data", choices=["synthetic", "random"], default="synthetic", help="tiny's batches")
    ap.add_argument("--against", metavar="REV", help="also this tree / REV steps/s per tiny stage")
    ap.add_argument("--rounds", type=int, help="interleaved --against rounds (default 3, --quick 2)")
    ap.add_argument(
        "--torch-conv-formula", action="store_true", help="torch's convolution-backward FLOP formula"
    )
    ap.add_argument("--json", help="also write everything to this JSON file")
    ap.add_argument("--_child", dest="child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--limit-runs", type=int, default=5, help=argparse.SUPPRESS)  # the tests use fewer
    ap.add_argument("--work", help=argparse.SUPPRESS)
    ap.add_argument("--stage", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.child:  # one --against measurement: one JSON line on stdout
        print(json.dumps(_child(Path(args.work), "tiny", args.stage, args.steps, args.warmup)))
        return 0
    stages = tuple(args.stages.split(",")) if args.stages else TINY_STAGES
    unknown = [s for s in stages if s not in TINY_STAGES]
    if unknown:
        raise SystemExit(f"--stages: unknown {unknown} (stages: {', '.join(TINY_STAGES)})")
    steps = args.steps or (5 if args.quick else 7)
    warmup = args.warmup if args.warmup is not None else (1 if args.quick else 2)
    presets = [("tiny", 2, stages, steps, warmup)]
    if args.paper or not args.quick:
        presets.append(("paper", 1, PAPER_STAGES, 2, 1))
    rounds = args.rounds or (2 if args.quick else 3)
    child = (3, 2) if args.quick else (5, 2)  # two warm-up steps: the first timed ones are slower after one
    with tempfile.TemporaryDirectory(prefix="stp3_train_step_") as tmp:
        res = run(
            presets,
            args.data,
            args.threads,
            Path(tmp),
            args.against,
            rounds,
            child,
            args.torch_conv_formula,
            args.limit_runs,
        )
    res["settings"] = {"quick": args.quick, "data": args.data, "rounds": rounds, "child_steps_warmup": child}
    print_tables(res)
    if args.json:
        from stp3.files import atomic_write
        from stp3.metrics import json_safe

        with atomic_write(args.json) as tmp, open(tmp, "w") as fh:
            json.dump(json_safe(res), fh, indent=1, allow_nan=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
