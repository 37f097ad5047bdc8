"""Does training make a planner that drives, on towns it never saw? The closed-loop learning benchmark.

    PYTHONPATH=. .venv/bin/python benchmarks/driving.py --out DIR [--minutes 90] [--clock cpu|wall]
        [--recovery none|perturb|dagger|both] [--town ashford] [--seed 0] [--dagger-rounds 1]
        [--dagger-routes 8] [--dagger-seconds 20] [--worlds 0:eastleigh,1:fairhaven] [--routes 16]
        [--seconds 20] [--route-seed 0] [--workers 2] [--config tiny] [--set KEY=VALUE ...]
        [--shares perception=45,prediction=20,planning=30,ego-mlp=5] [--progress]
    PYTHONPATH=. .venv/bin/python benchmarks/driving.py --compare DIR1 DIR2 ...

Steps (each one kept when DIR already holds its result, so a rerun with the same DIR continues):

1. the training world, on a training town only (``--town``, default ashford; a held-out town is refused): the
   synth preset ``benchmark``, or ``recovery`` (the benchmark world with half of its train scenes perturbed and
   recovered by the expert) for ``--recovery perturb|both``, into DIR/world; its cache into DIR/cache
   (data_tools.pipeline.build_world / build_cache);
2. training within ``--minutes`` by ``--clock`` (default: 90 CPU minutes, stp3.training.core_seconds):
   perception -> prediction -> planning and the ego-MLP, with benchmarks/learning.py's recipe (BASE_OVERRIDES:
   its PLANNING_FROZEN planning stage; LEARNING_SHARES of the budget, unused time carried over), through
   data_tools.pipeline.train_stages, in chunks of at most CHUNK_S that continue the stage's last.pt;
3. with ``--recovery dagger|both``, DAgger in the planning stage: its budget P (fixed when it starts) is split
   into ``--dagger-rounds`` + 1 equal parts; after the first, round r drives a copy of the planning checkpoint
   (DIR/dagger/round-r/agent.pt) on ``--dagger-routes`` routes of the TRAINING town with the expert's takeovers
   (data_tools.closed_loop.runner.run_drive with ``collect``: what ``stp3 drive --collect`` runs), preprocesses
   the recorded dataroot into a cache with the same config, and continues the planning stage's run on the
   world's cache and every collected one (stp3.training.train with several caches) for (P - what planning and
   its collections used so far) / (rounds left + 1). The ego-MLP trains on the world's cache only;
4. the open-loop final report (pipeline.final_report: the planning checkpoint with the ego-MLP beside it, every
   protocol, on the training world's val split) into DIR/eval;
5. the closed loop: expert, constant-velocity, constant-motion, ego-mlp and stp3 (the network) drive
   ``--routes`` routes of each of ``--worlds`` (default the held-out towns eastleigh and fairhaven) through
   benchmarks/closed_loop.py's drive_table (a resumable run folder per agent and world under DIR/drive, the
   routes pooled, bootstrap 95 % intervals, table.md, summary.json, driving_score.png); a checkpoint trained on
   one of the worlds' towns is refused there, and a world in the training town before anything is written.

Budget accounting: ``--minutes`` counts the training calls (model and loader set-up included) and the DAgger
collection, each by the clock: with ``--clock wall`` wall seconds; with ``--clock cpu`` CPU seconds per torch
thread (core_seconds), the collection's including its drive workers' CPU time (collection_clock). A collection
(driving, writing the dataroot, preprocessing it) is charged to the planning stage's budget, out of the time the
later rounds and the ego-MLP get. Not counted, as in benchmarks/learning.py: generating the world and its cache
and every evaluation. The perturbed world is not charged either: its perturbed scenes replace train scenes one
for one (the same scenes and samples rendered), and the expert's perturbed drives, without cameras, take seconds
(``world_s`` in driving.json says how long the world took).

Outputs (each file written atomically):

- DIR/driving.json  strict JSON: "benchmark" (settings, CPU model, cores, load average at start and end,
  timings), "budget" (per stage and per DAgger round: budget, used, wall seconds, steps; collections: cost,
  routes, scenes, samples), "open_loop" (final numbers, baselines, learning.py's seven targets, report path),
  "closed_loop" (drive_table's summary: per agent the pooled aggregate with intervals), "targets" (closed-loop
  then open-loop, each with pass / fail), "targets_met";
- DIR/driving.md    the budget table, the closed-loop table, the open-loop table, the targets with pass / FAIL;
- DIR/drive/driving_score.png  DS per agent with its interval (and drive/table.md, drive/summary.json);
- DIR/driving_state.json  progress (a rerun continues: finished steps kept, a stage resumes from its last.pt);
  a rerun with other training settings is refused; ``--minutes`` may change (for what has not started), and
  so may the closed-loop settings (the per-agent folders resume or are new).

The targets: the network's DS above constant velocity's and above the ego-MLP's with 95 % intervals apart (its
lower bound above theirs' upper bound), its DS >= 70, outside route lanes <= 3 %; and learning.py's seven
open-loop targets (benchmarks/learning.py targets) on the training town's val split. Undefined numbers fail.

``--compare DIR1 DIR2 ...``: the closed-loop DS with its interval per agent of each run side by side (e.g. the
ablation: the same budget with ``--recovery none``, ``perturb`` and ``dagger``, one DIR each).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import math
import os
import shutil
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Optional

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script: the project root on the path
    sys.path.insert(0, str(ROOT))

from data_tools import pipeline  # noqa: E402
from data_tools.pipeline import write_json as _write_json  # noqa: E402
from stp3.errors import UserError  # noqa: E402
from stp3.files import atomic_write  # noqa: E402

log = logging.getLogger("stp3.benchmarks.driving")


def _load(name: str):
    """benchmarks/<name>.py as a module (benchmarks/ is no package), under a name of its own."""
    spec = importlib.util.spec_from_file_location(
        f"stp3_bench_{name}", Path(__file__).with_name(f"{name}.py")
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


learning = _load(
    "learning"
)  # the recipe (BASE_OVERRIDES, LEARNING_SHARES), the open-loop numbers and targets
closed_loop = _load("closed_loop")  # the closed-loop table: run folders, pooling, intervals, table, plot

STATE_NAME = "driving_state.json"
RECOVERY_KINDS = ("none", "perturb", "dagger", "both")
# the training world's synth preset per recovery kind (the recovery preset: the benchmark world, half of its train
# scenes perturbed; data_tools/synthetic/presets.py)
WORLD_PRESET = {"none": "benchmark", "perturb": "recovery", "dagger": "benchmark", "both": "recovery"}
DEFAULT_TOWN = "ashford"
CHUNK_S = (
    600.0  # a stage trains in calls of at most this much budget: a killed run loses at most that accounting
)
DAGGER_ROUTE_SEED = 100  # route seed of round r: 100 + r (other drives than the world's own scenes)
# the closed-loop agents: (name in the table and run folders, stp3 drive's agent kind, checkpoint's stage)
AGENTS = (
    ("expert", "expert", None),
    ("constant-velocity", "constant-velocity", None),
    ("constant-motion", "constant-motion", None),
    ("ego-mlp", "ego-mlp", "ego-mlp"),
    ("stp3", "model", "planning"),
)
NETWORK = "stp3"
DS_TARGET = 70.0
OUTSIDE_TARGET = 3.0  # % of the route driven outside the route's lanes


# ---------------------------------------------------------------------------------------------------- checks
def check_recovery(kind: str) -> str:
    """``--recovery`` -> the kind; UserError (one line) for another word."""
    k = str(kind).strip().lower()
    if k not in RECOVERY_KINDS:
        raise UserError(f"unknown --recovery {kind!r}: use one of {', '.join(RECOVERY_KINDS)}")
    return k


def check_train_town(town: Optional[str]) -> str:
    """``--town`` -> a training town's name (data_tools/synthetic/towns.py TRAIN_TOWNS); UserError for an unknown
    or a held-out one (the closed loop drives on the held-out towns)."""
    from data_tools.synthetic.towns import HELDOUT_TOWNS, TRAIN_TOWNS, check_town

    name = check_town(town) or DEFAULT_TOWN
    if name in HELDOUT_TOWNS:
        raise UserError(
            f"--town {name} is a held-out town: train on one of {', '.join(TRAIN_TOWNS)} (the benchmark drives "
            f"on held-out towns)"
        )
    if name not in TRAIN_TOWNS:
        raise UserError(f"--town {name} is not a training town: use one of {', '.join(TRAIN_TOWNS)}")
    return name


def check_dagger(kind: str, rounds: Optional[int]) -> int:
    """The DAgger rounds of a run: ``rounds`` (default 1) with ``--recovery dagger|both``, 0 otherwise; UserError
    for fewer than one round, or rounds given without DAgger."""
    if kind not in ("dagger", "both"):
        if rounds is not None:
            raise UserError(f"--dagger-rounds needs --recovery dagger or both (got --recovery {kind})")
        return 0
    rounds = 1 if rounds is None else rounds
    if rounds < 1:
        raise UserError(f"--dagger-rounds must be at least 1, got {rounds}")
    return int(rounds)


def check_drive_settings(worlds: str, town: str, routes: int, seconds: float, workers: int) -> list[dict]:
    """The closed-loop settings, before anything is written: the worlds (closed_loop.parse_worlds; none in the
    training town), at least one route and worker, a route duration the loop accepts. Returns the worlds."""
    from data_tools.closed_loop.world_adapter import check_route_seconds
    from data_tools.synthetic.towns import check_held_out

    parsed = closed_loop.parse_worlds(worlds)
    check_held_out([town], [w["town"] for w in parsed])
    if routes < 1:
        raise UserError(f"--routes must be at least 1 (got {routes})")
    if workers < 1:
        raise UserError(f"--workers must be at least 1 (got {workers})")
    check_route_seconds(seconds)
    return parsed


# ---------------------------------------------------------------------------------------------------- machine
def machine_info() -> dict:
    """The CPU's model name (stp3.precision.read_cpuinfo), its logical cores, torch's intra-op threads."""
    import torch

    from stp3.precision import read_cpuinfo

    return {
        "cpu_model": read_cpuinfo().model,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
    }


def load_average() -> Optional[list]:
    """The 1, 5 and 15 minute load averages (None where the system has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def collection_clock(clock: str) -> Callable[[], float]:
    """What a collection is charged by: the wall clock for ``wall``; for ``cpu`` the CPU seconds of this process
    AND of its finished children (the drive's worker processes) per torch thread, the unit of the training's
    cpu clock (stp3.training.core_seconds, which sees this process only); another name: that budget clock."""
    import resource

    import torch

    from stp3.training import BUDGET_CLOCKS

    if clock != "cpu":
        return BUDGET_CLOCKS[clock]

    def cpu() -> float:
        ch = resource.getrusage(resource.RUSAGE_CHILDREN)
        return (time.process_time() + ch.ru_utime + ch.ru_stime) / max(torch.get_num_threads(), 1)

    return cpu


# ---------------------------------------------------------------------------------------------------- training
def train_all(
    cfg,
    cache: Path,
    runs: Path,
    budget_s: float,
    shares: dict,
    state: dict,
    save: Callable[[], None],
    clock: str = "wall",
    progress: bool = False,
    dagger_rounds: int = 0,
    collect: Optional[Callable[[int, dict], dict]] = None,
) -> tuple[dict, list]:
    """Train the stages of ``shares`` into ``runs``/<stage> within ``budget_s`` seconds of ``clock``, DAgger
    rounds in the planning stage (module docstring, steps 2 and 3). Returns ({stage: last checkpoint}, the caches
    the planning stage trained on last).

    ``state`` keeps the progress (plain data; ``save()`` is called after every chunk and step): "stages" {stage:
    pipeline.train_stages record} (the planning record: its first part), "planning_budget_s" (P, with DAgger),
    "dagger" [{"round", "collect": collect's record, "records": {"planning": the round's training record}}].
    ``collect(r, record)`` (DAgger only) collects round r from the planning stage's current checkpoint and
    returns its record with "cost_s" (the clock's seconds it used, charged to planning), "cache" and "done". A
    finished stage, collection or round is skipped, an unfinished one continues."""
    shares = pipeline.schedule(shares)
    stages = state.setdefault("stages", {})
    rounds = state.setdefault("dagger", [])

    def spent(rd: dict) -> float:
        rec = rd.get("records", {}).get("planning") or {}
        return float((rd.get("collect") or {}).get("cost_s", 0.0)) + float(rec.get("train_s", 0.0))

    def charged() -> float:  # all budget used so far: every training call and collection
        return sum(r["train_s"] for r in stages.values()) + sum(spent(rd) for rd in rounds)

    def train_one(stage: str, records: dict, seconds: float, caches) -> None:
        # train_stages fixes a new record's budget at (its budget argument - the records' time) for a single
        # stage; an unfinished record keeps the budget it was given
        used = sum(r["train_s"] for r in records.values())
        pipeline.train_stages(
            cfg,
            caches,
            runs,
            used + seconds,
            {stage: 1.0},
            records=records,
            clock=clock,
            chunk_s=CHUNK_S,
            resume=True,
            progress=progress,
            on_chunk_start=lambda chunk, rec: log.info(
                "train %s: %.0f of %.0f s left%s",
                chunk.stage,
                rec["budget_s"] - rec["train_s"],
                rec["budget_s"],
                " (resumed)" if chunk.resume else "",
            ),
            on_chunk_end=lambda s, rec, res: save(),
            on_stage_end=lambda s, rec: save(),
        )

    caches: list = [Path(cache)]
    for stage in shares:
        if not (stage == "planning" and dagger_rounds):
            if not (stages.get(stage) or {}).get("done"):
                train_one(stage, stages, pipeline.stage_budget(shares, stage, budget_s - charged()), cache)
            continue
        if "planning_budget_s" not in state:  # P: the planning stage's share of what is left when it starts
            state["planning_budget_s"] = pipeline.stage_budget(shares, "planning", budget_s - charged())
            save()
        P, parts = float(state["planning_budget_s"]), dagger_rounds + 1
        if not (stages.get("planning") or {}).get("done"):
            train_one("planning", stages, max(P / parts, pipeline.MIN_STAGE_S), cache)
        for r in range(1, dagger_rounds + 1):
            if len(rounds) < r:
                rounds.append({"round": r, "collect": {}, "records": {}})
                save()
            rd = rounds[r - 1]
            if not rd["collect"].get("done"):
                rd["collect"] = collect(r, rd["collect"])
                save()
            caches.append(Path(rd["collect"]["cache"]))
            if not (rd["records"].get("planning") or {}).get("done"):
                used = stages["planning"]["train_s"] + sum(spent(x) for x in rounds[:r])
                left = max((P - used) / (parts - r), pipeline.MIN_STAGE_S)
                log.info("DAgger round %d: planning continues on %d caches for %.0f s", r, len(caches), left)
                train_one("planning", rd["records"], left, list(caches))
    return {s: pipeline.stage_checkpoint(runs, s) for s in shares}, caches


def collect_round(
    cfg,
    out: Path,
    r: int,
    checkpoint: Path,
    world: str,
    image_size: tuple,
    routes: int,
    seconds: float,
    workers: int,
    clock: str,
    record: dict,
    save: Callable[[], None],
) -> dict:
    """DAgger round ``r`` into ``out``/dagger/round-r: the planning checkpoint copied to agent.pt (the drives'
    checkpoint, fixed while the planning run goes on), ``routes`` routes of ``seconds`` of ``world`` (a training
    town, cameras at ``image_size`` (W, H)) driven by it with the expert's takeovers (runner.run_drive with
    ``collect``, as ``stp3 drive --collect``) into drive/ with the recorded dataroot at dataroot/, preprocessed
    with ``cfg`` into cache/. ``record`` (continued when a run was killed) gains "cost_s" (the collection clock's
    seconds), "wall_s", the counts and "done". Resumable: finished routes are not driven again, a dataroot
    without its collect.json (a write cut short) is written again, complete cache scenes are kept."""
    from data_tools.closed_loop.runner import DriveOptions, run_drive
    from stp3.data.cache import check_manifest
    from stp3.files import file_sha256

    d = out / "dagger" / f"round-{r}"
    agent, drive, root, cache = d / "agent.pt", d / "drive", d / "dataroot", d / "cache"
    now = collection_clock(clock)
    rec = dict(record)
    rec.setdefault("cost_s", 0.0)
    rec.setdefault("wall_s", 0.0)

    def charged(fn):
        t, c = time.time(), now()
        try:
            return fn()
        finally:
            rec["cost_s"] += now() - c
            rec["wall_s"] += time.time() - t
            record.update(rec)  # the caller's state holds this record: saved with what was used
            save()

    d.mkdir(parents=True, exist_ok=True)
    if not agent.is_file():
        with atomic_write(agent) as tmp:
            shutil.copyfile(checkpoint, tmp)
    if root.exists() and not (root / "collect.json").is_file():
        shutil.rmtree(root)  # ours, cut short between the dataroot's rename and its collect.json
    if not root.exists():
        log.info("DAgger round %d: %d routes of %s with %s", r, routes, world, agent)
        res = charged(
            lambda: run_drive(
                DriveOptions(
                    world=world,
                    out=str(drive),
                    routes=routes,
                    agent="model",
                    checkpoint=str(agent),
                    seed=DAGGER_ROUTE_SEED + r,
                    workers=workers,
                    seconds=seconds,
                    image_size=tuple(image_size),
                    progress=False,
                    collect=str(root),
                )
            )
        )
        agg = res["results"]["aggregate"]
        rec["drive"] = {k: agg[k] for k in ("driving_score", "route_completion", "infraction_penalty")}
    charged(lambda: pipeline.build_cache(cfg, pipeline.cache_options(root, "v1.0-trainval", cache)))
    info = json.loads((root / "collect.json").read_text())
    m = check_manifest(cache)
    rec.update(
        {
            "world": world,
            "routes": routes,
            "seconds": seconds,
            "route_seed": DAGGER_ROUTE_SEED + r,
            "agent_sha256": file_sha256(agent),
            "dataroot": str(root),
            "cache": str(cache),
            "scenes": len(info["scenes"]),
            "samples": m["n_samples"],
            "takeovers": sum(len(s["takeovers"]) for s in info["scenes"]),
            "done": True,
        }
    )
    log.info(
        "DAgger round %d: %d scenes, %d samples, %.0f s charged (%.0f s wall)",
        r,
        rec["scenes"],
        rec["samples"],
        rec["cost_s"],
        rec["wall_s"],
    )
    return rec


# ---------------------------------------------------------------------------------------------------- targets
def closed_loop_targets(agents: dict) -> list[dict]:
    """The closed-loop targets from the pooled aggregates ``agents`` ({name: stp3.metrics.closed_loop.aggregate
    output}, the network under NETWORK): its DS above constant velocity's and above the ego-MLP's with the 95 %
    intervals apart (passed when its lower bound exceeds the other's upper bound: touching intervals overlap),
    its DS >= DS_TARGET, its outside-route-lanes percentage <= OUTSIDE_TARGET. Rows in learning.targets' format
    (value, op, reference, passed) with "loop": "closed"; the interval rows also carry both means and intervals.
    A number that is missing or not finite fails."""
    net = agents.get(NETWORK)

    def finite(*xs) -> bool:
        return all(isinstance(x, (int, float)) and math.isfinite(x) for x in xs)

    out = []
    for other, label in (("constant-velocity", "constant velocity"), ("ego-mlp", "the ego-MLP")):
        o = agents.get(other)
        lo = net["driving_score_ci95"][0] if net else None
        hi = o["driving_score_ci95"][1] if o else None
        ok = finite(lo, hi)
        out.append(
            {
                "name": f"DS above {label}'s, 95 % intervals apart",
                "loop": "closed",
                "value": lo,
                "op": ">",
                "reference": hi,
                "reference_name": f"upper bound of {label}'s DS interval",
                "ds": net["driving_score"] if net else None,
                "interval": net["driving_score_ci95"] if net else None,
                "reference_ds": o["driving_score"] if o else None,
                "reference_interval": o["driving_score_ci95"] if o else None,
                "passed": bool(ok and lo > hi),
                **({} if ok else {"note": "undefined (missing agent): counted as failed"}),
            }
        )
    ds = net["driving_score"] if net else None
    outside = (net.get("infractions") or {}).get("outside_route_lanes") if net else None
    for name, value, op, ref, ref_name in (
        (f"DS >= {DS_TARGET:g}", ds, ">=", DS_TARGET, f"{DS_TARGET:g}"),
        (
            f"outside route lanes <= {OUTSIDE_TARGET:g} %",
            outside,
            "<=",
            OUTSIDE_TARGET,
            f"{OUTSIDE_TARGET:g} %",
        ),
    ):
        ok = finite(value)
        passed = ok and (value >= ref if op == ">=" else value <= ref)
        out.append(
            {
                "name": name,
                "loop": "closed",
                "value": value,
                "op": op,
                "reference": ref,
                "reference_name": ref_name,
                "passed": bool(passed),
                **({} if ok else {"note": "undefined (null): counted as failed"}),
            }
        )
    return out


def all_targets(agents: dict, final: dict, base: dict) -> list[dict]:
    """The closed-loop targets, then learning.py's open-loop ones (its ``targets``) marked "loop": "open"."""
    return closed_loop_targets(agents) + [dict(t, loop="open") for t in learning.targets(final, base)]


# ---------------------------------------------------------------------------------------------------- outputs
_fmt = learning._fmt


def _ci(a: Optional[dict], key: str = "driving_score", digits: int = 1) -> str:
    if not a:
        return "-"
    lo, hi = a[f"{key}_ci95"]
    return f"{a[key]:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def budget_rows(result: dict) -> list[tuple]:
    """(step, budget s or None, used s, wall s, training steps or None) of the run, in the order they ran."""
    b = result["budget"]
    rows = []
    for stage, rec in b["stages"].items():
        if stage == "ego-mlp":
            continue
        label = "planning (world's cache)" if stage == "planning" and b["dagger"] else stage
        rows.append((label, rec["budget_s"], rec["train_s"], rec.get("wall_s"), rec["step"]))
    for rd in b["dagger"]:
        c = rd["collect"]
        rows.append(
            (
                f"DAgger round {rd['round']}: collection (routes {c.get('routes')} -> scenes {c.get('scenes')}, "
                f"samples {c.get('samples')})",
                None,
                c.get("cost_s", 0.0),
                c.get("wall_s"),
                None,
            )
        )
        p = rd["records"].get("planning")
        if p:
            name = f"planning, round {rd['round']} (world's + {rd['round']} collected caches)"
            rows.append((name, p["budget_s"], p["train_s"], p.get("wall_s"), p["step"]))
    if "ego-mlp" in b["stages"]:
        rec = b["stages"]["ego-mlp"]
        rows.append(("ego-mlp", rec["budget_s"], rec["train_s"], rec.get("wall_s"), rec["step"]))
    return rows


def format_markdown(result: dict) -> str:
    """driving.md: settings and machine, the budget table, the closed-loop table, the open-loop table, the targets
    with pass / FAIL."""
    b, bud, ol, cl = result["benchmark"], result["budget"], result["open_loop"], result["closed_loop"]
    load = lambda x: "-" if not x else " / ".join(f"{v:.2f}" for v in x)  # noqa: E731
    lines = [
        f"# Closed-loop learning benchmark: recovery `{b['recovery']}`, training town `{b['town']}`, config "
        f"`{b['config']}`",
        "",
        f"World: preset `{b['world']}`, seed {b['seed']}, town {b['town']} ({b['train_scenes']} train scenes, "
        f"{b['val_windows']} val windows); DAgger rounds: {b['dagger_rounds']}. Budget {b['minutes']:g} min by "
        f"the {b['clock']} clock: {bud['used_s'] / 60:.1f} min used ({bud['train_s'] / 60:.1f} training, "
        f"{bud['collect_s'] / 60:.1f} collection), {bud['wall_s'] / 60:.1f} min wall. Overrides: "
        f"{', '.join(b['overrides']) or 'none'}.",
        "",
        f"Machine: {b['machine']['cpu_model']}, {b['machine']['cores']} cores, {b['machine']['torch_threads']} "
        f"torch threads; load average (1 / 5 / 15 min) {load(b['load_start'])} at the start, "
        f"{load(b['load_end'])} at the end of this invocation ({b['total_seconds'] / 60:.1f} min).",
        "",
        "## Budget use",
        "",
        "| step | budget (s) | used (s) | wall (s) | steps |",
        "|---|---|---|---|---|",
    ]
    for name, budget, used, wall, steps in budget_rows(result):
        lines.append(
            f"| {name} | {_fmt(budget, 0)} | {_fmt(used, 0)} | {_fmt(wall, 0)} | "
            f"{'-' if steps is None else steps} |"
        )
    lines += [
        "",
        f"## Closed loop: towns {', '.join(cl['towns'])} (never trained on), {cl['routes_per_world']} route(s) "
        "per world",
        "",
        closed_loop.format_summary(cl),
        "",
        "![driving score per agent with its bootstrap 95 % interval](drive/driving_score.png)",
        "",
        "## Open loop: the training town's val split (protocol stp3, box collisions)",
        "",
        "| method | vehicle IoU | drivable IoU | future vehicle IoU | future PQ | L2 3 s (m) | collision 3 s (%) |",
        "|---|---|---|---|---|---|---|",
    ]
    f, base = ol["final"], ol["baselines"]
    lines.append(
        f"| ST-P3 | {_fmt(f['vehicle_iou'])} | {_fmt(f['drivable_iou'])} | {_fmt(f['future_iou'])} | "
        f"{_fmt(f['future_pq'])} | {_fmt(f['l2_3s'], 2)} | {_fmt(f['collision_3s'], 2)} |"
    )
    lines.append(f"| Static | - | - | {_fmt(base['static_iou'])} | {_fmt(base['static_pq'])} | - | - |")
    for m, name in (
        ("constant_velocity", "constant velocity"),
        ("constant_motion", "constant motion"),
        ("ego_mlp", "ego-status MLP"),
    ):
        lines.append(
            f"| {name} | - | - | - | - | {_fmt(base[f'{m}_l2_3s'], 2)} | {_fmt(base[f'{m}_collision_3s'], 2)} |"
        )
    lines += ["", "## Targets", "", "| target | loop | value | reference | result |", "|---|---|---|---|---|"]
    for t in result["targets"]:
        if "interval" in t:
            value = (
                f"DS {_fmt(t['ds'])} [{_fmt(t['interval'][0])}, {_fmt(t['interval'][1])}]"
                if t.get("interval")
                else "-"
            )
            ref = (
                f"DS {_fmt(t['reference_ds'])} [{_fmt(t['reference_interval'][0])}, "
                f"{_fmt(t['reference_interval'][1])}]"
                if t.get("reference_interval")
                else "-"
            )
        else:
            value, ref = _fmt(t["value"], 2), f"{t['reference_name']} = {_fmt(t['reference'], 2)}"
        lines.append(
            f"| {t['name']} | {t['loop']} | {value} | {ref} | {'pass' if t['passed'] else 'FAIL'}"
            f"{' (undefined)' if t.get('note') else ''} |"
        )
    n = result["targets_met"]
    closed = sum(t["passed"] for t in result["targets"] if t["loop"] == "closed")
    n_closed = sum(t["loop"] == "closed" for t in result["targets"])
    lines += [
        "",
        f"{n} of {len(result['targets'])} targets met ({closed} of {n_closed} closed-loop). Open-loop report: "
        f"`{ol['report']}`; closed-loop runs: `drive/`; numbers: `driving.json`.",
        "",
    ]
    return "\n".join(lines)


def compare(dirs) -> str:
    """Markdown: the closed-loop DS [95 % interval] of every agent in the driving.json of each folder of ``dirs``,
    side by side (one column per run, headed by its folder and recovery kind), then the network's outside-lanes
    percentage and the targets met. UserError for a folder without a finished run."""
    runs = []
    for d in dirs:
        p = Path(d) / "driving.json"
        if not p.is_file():
            raise UserError(f"--compare: {p} does not exist (a finished benchmarks/driving.py run folder?)")
        try:
            runs.append((Path(d), json.loads(p.read_text())))
        except ValueError as e:
            raise UserError(f"--compare: {p} is not JSON ({e})") from None
    if not runs:
        raise UserError("--compare: name at least one run folder")
    heads = [f"`{d.name}` ({r['benchmark']['recovery']})" for d, r in runs]
    agents: list = []
    for _, r in runs:
        agents += [a for a in r["closed_loop"]["agents"] if a not in agents]
    lines = ["| agent | " + " | ".join(heads) + " |", "|---|" + "---|" * len(runs)]
    for a in agents:
        cells = [_ci(r["closed_loop"]["agents"].get(a, {}).get("aggregate")) for _, r in runs]
        lines.append(f"| {a} DS | " + " | ".join(cells) + " |")

    def outside(r):
        g = r["closed_loop"]["agents"].get(NETWORK, {}).get("aggregate")
        return _fmt(g["infractions"]["outside_route_lanes"]) if g else "-"

    lines.append(f"| {NETWORK} outside route lanes % | " + " | ".join(outside(r) for _, r in runs) + " |")
    lines.append(
        "| targets met | " + " | ".join(f"{r['targets_met']} of {len(r['targets'])}" for _, r in runs) + " |"
    )
    towns = sorted({", ".join(r["closed_loop"]["towns"]) for _, r in runs})
    used = [f"{r['budget']['used_s'] / 60:.1f}" for _, r in runs]
    lines += [
        "",
        f"Routes of towns {' / '.join(towns)}; budget used (min): {', '.join(used)}; DS: mean [bootstrap 95 % "
        "interval] over the pooled routes.",
    ]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------- entry
def run(
    out: str | Path,
    minutes: float = 90.0,
    recovery: str = "dagger",
    town: Optional[str] = DEFAULT_TOWN,
    seed: int = 0,
    config: str = "tiny",
    overrides=(),
    clock: str = "cpu",
    shares: Optional[dict] = None,
    dagger_rounds: Optional[int] = None,
    dagger_routes: int = 8,
    dagger_seconds: float = 20.0,
    worlds: str = "0:eastleigh,1:fairhaven",
    routes: int = 16,
    seconds: float = 20.0,
    route_seed: int = 0,
    workers: int = 2,
    world_overrides: Optional[dict] = None,
    progress: bool = False,
) -> dict:
    """The whole benchmark into ``out`` (module docstring); returns the driving.json object. Every setting is
    checked before anything is written. ``world_overrides``: generate_world arguments replacing the preset's
    (e.g. {"n_scenes": 4, "image_size": (64, 36)} for a test)."""
    from data_tools.closed_loop.world_adapter import check_route_seconds
    from stp3.config import load_config
    from stp3.errors import check_writable
    from stp3.training import BUDGET_CLOCKS

    if not (isinstance(minutes, (int, float)) and math.isfinite(minutes) and minutes > 0):
        raise UserError(f"--minutes must be > 0, got {minutes}")
    if clock not in BUDGET_CLOCKS:
        raise UserError(f"unknown --clock {clock!r}: use one of {', '.join(BUDGET_CLOCKS)}")
    recovery = check_recovery(recovery)
    town = check_train_town(town)
    rounds = check_dagger(recovery, dagger_rounds)
    if rounds:
        if dagger_routes < 1:
            raise UserError(f"--dagger-routes must be at least 1 (got {dagger_routes})")
        check_route_seconds(dagger_seconds)
    parsed_worlds = check_drive_settings(worlds, town, routes, seconds, workers)
    preset = WORLD_PRESET[recovery]
    cfg = load_config(config, [*learning.BASE_OVERRIDES, *overrides])  # a bad override fails before any work
    t0, load_start = time.time(), load_average()
    out = Path(out)
    check_writable(out)
    state_path = out / STATE_NAME
    settings = {
        "recovery": recovery,
        "world": preset,
        "town": town,
        "seed": seed,
        "config": config,
        "overrides": list(overrides),
        "world_overrides": {
            k: (list(v) if isinstance(v, tuple) else v) for k, v in (world_overrides or {}).items()
        },
        "clock": clock,
        "shares": shares or learning.LEARNING_SHARES,
        "dagger_rounds": rounds,
        **({"dagger_routes": dagger_routes, "dagger_seconds": float(dagger_seconds)} if rounds else {}),
    }
    state = json.loads(state_path.read_text()) if state_path.is_file() else {}
    if state and state.get("settings") != settings:
        raise UserError(
            f"{out} holds a driving benchmark run with other settings ({state_path}: {state.get('settings')}); "
            "use another --out"
        )
    state["settings"], state["minutes"] = settings, minutes

    def save() -> None:
        _write_json(state_path, state)

    folders = pipeline.RunFolders(out)
    t = time.time()
    spec = pipeline.build_world(
        folders.world,
        preset,
        seed,
        world_overrides,
        town=town,
        spec_path=folders.world_spec,
        on_generate=lambda kw: log.info(
            "world: preset %s (%d scenes x %d samples), town %s -> %s",
            preset,
            kw["n_scenes"],
            kw["samples_per_scene"],
            town,
            folders.world,
        ),
        on_reuse=lambda: log.info("world: reusing %s", folders.world),
    )
    state.setdefault("world_s", time.time() - t)  # the first invocation's: generating it
    t = time.time()
    learning.prepare_cache(cfg, folders.world, spec["version"], folders.cache)
    state.setdefault("cache_s", time.time() - t)
    save()

    image_size = tuple(spec["image_size"])
    collect = None
    if rounds:

        def collect(r, record):
            return collect_round(
                cfg,
                out,
                r,
                pipeline.stage_checkpoint(folders.runs, "planning"),
                f"synthetic:{seed}:{town}",
                image_size,
                dagger_routes,
                dagger_seconds,
                workers,
                clock,
                record,
                save,
            )

    ckpts, caches = train_all(
        cfg,
        folders.cache,
        folders.runs,
        minutes * 60.0,
        shares or learning.LEARNING_SHARES,
        state,
        save,
        clock,
        progress,
        rounds,
        collect,
    )

    t = time.time()
    report, report_path = pipeline.final_report(ckpts, folders.cache, folders.eval, progress=False)
    final, base = learning.point_from_report(report), learning.baselines_from_report(report)
    open_eval_s = time.time() - t

    t = time.time()
    agent_specs = [f"{name}={kind}" + (f":{ckpts[stage]}" if stage else "") for name, kind, stage in AGENTS]
    drive_dir = out / "drive"
    drive_dir.mkdir(parents=True, exist_ok=True)
    summary = closed_loop.drive_table(
        SimpleNamespace(
            out=str(drive_dir),
            agent=agent_specs,
            worlds=worlds,
            route_seed=route_seed,
            routes=routes,
            workers=workers,
            seconds=seconds,
            image_size=image_size,
        )
    )
    drive_s = time.time() - t
    agents = {name: a["aggregate"] for name, a in summary["agents"].items()}

    stages, dagger = state["stages"], state.get("dagger", [])
    train_s = sum(r["train_s"] for r in stages.values()) + sum(
        (rd["records"].get("planning") or {}).get("train_s", 0.0) for rd in dagger
    )
    collect_s = sum(rd["collect"].get("cost_s", 0.0) for rd in dagger)
    wall_s = (
        sum(r.get("wall_s", 0.0) for r in stages.values())
        + sum((rd["records"].get("planning") or {}).get("wall_s", 0.0) for rd in dagger)
        + sum(rd["collect"].get("wall_s", 0.0) for rd in dagger)
    )
    from stp3.data.cache import check_manifest

    manifest = check_manifest(folders.cache)
    tg = all_targets(agents, final, base)
    result = {
        "benchmark": {
            **settings,
            "shares": shares or learning.LEARNING_SHARES,
            "minutes": minutes,
            "world_settings": spec,
            "train_scenes": len(manifest["splits"].get("train", [])),
            "val_windows": report.samples.evaluated,
            "planning_caches": [str(c) for c in caches],
            "train_towns": learning.trained_towns(folders.runs),
            "worlds": [w["spec"] for w in parsed_worlds],
            "routes_per_world": routes,
            "seconds": seconds,
            "route_seed": route_seed,
            "workers": workers,
            "machine": machine_info(),
            "load_start": load_start,
            "load_end": load_average(),
            "world_s": state.get("world_s"),
            "cache_s": state.get("cache_s"),
            "open_loop_eval_s": open_eval_s,
            "closed_loop_s": drive_s,
            "total_seconds": time.time() - t0,  # this invocation (a resumed run: since the rerun)
        },
        "budget": {
            "budget_s": minutes * 60.0,
            "used_s": train_s + collect_s,
            "train_s": train_s,
            "collect_s": collect_s,
            "wall_s": wall_s,
            "planning_budget_s": state.get("planning_budget_s"),
            "stages": stages,
            "dagger": dagger,
        },
        "open_loop": {
            "final": final,
            "baselines": base,
            "targets": [t for t in tg if t["loop"] == "open"],
            "report": str(report_path),
        },
        "closed_loop": {**summary, "table": str(drive_dir / "table.md")},
        "targets": tg,
        "targets_met": sum(t["passed"] for t in tg),
    }
    with atomic_write(out / "driving.md") as tmp:
        tmp.write_text(format_markdown(result))
    _write_json(out / "driving.json", result)
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", help="run folder (a rerun with the same folder continues)")
    ap.add_argument(
        "--compare", nargs="+", metavar="DIR", help="tabulate the closed-loop DS of finished runs"
    )
    ap.add_argument("--minutes", type=float, default=90.0, help="budget: training and DAgger collection")
    ap.add_argument(
        "--clock",
        default="cpu",
        help="what --minutes counts: cpu (CPU seconds per torch thread, the default) or wall",
    )
    ap.add_argument(
        "--recovery",
        default="dagger",
        help="recovery data: none (the benchmark world), perturb (the recovery world: half of its train scenes "
        "perturbed), dagger (the benchmark world and DAgger rounds) or both (default: dagger)",
    )
    ap.add_argument(
        "--town", default=DEFAULT_TOWN, help="the training town (a training town; default ashford)"
    )
    ap.add_argument("--seed", type=int, default=0, help="world seed")
    ap.add_argument("--config", default="tiny", help="config preset or YAML file")
    ap.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="config override"
    )
    ap.add_argument("--shares", help="split of the budget (learning.py's --shares; default 45 / 20 / 30 / 5)")
    ap.add_argument("--dagger-rounds", type=int, default=None, help="DAgger rounds (default 1)")
    ap.add_argument(
        "--dagger-routes", type=int, default=8, help="routes collected per DAgger round (default 8)"
    )
    ap.add_argument("--dagger-seconds", type=float, default=20.0, help="expert seconds per collected route")
    ap.add_argument(
        "--worlds",
        default="0:eastleigh,1:fairhaven",
        help="closed-loop worlds, SEED or SEED:TOWN, comma-separated (default: the held-out towns)",
    )
    ap.add_argument("--routes", type=int, default=16, help="closed-loop routes per world")
    ap.add_argument("--seconds", type=float, default=20.0, help="expert seconds per closed-loop route")
    ap.add_argument("--route-seed", type=int, default=0, help="route seed of the first world (then +1 each)")
    ap.add_argument("--workers", type=int, default=2, help="drive processes (closed loop and collection)")
    ap.add_argument("--progress", action="store_true", help="tqdm bars while training")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[driving] %(message)s")
    for name in ("stp3.training", "stp3.evaluation", "data_tools"):
        logging.getLogger(name).setLevel(logging.WARNING)  # the trainer's notes would drown the steps
    try:
        if args.compare:
            print(compare(args.compare))
            return 0
        if not args.out:
            raise UserError("--out is required (or --compare DIR ...)")
        res = run(
            args.out,
            args.minutes,
            args.recovery,
            args.town,
            args.seed,
            args.config,
            args.overrides,
            args.clock,
            learning.parse_shares(args.shares) if args.shares else None,
            args.dagger_rounds,
            args.dagger_routes,
            args.dagger_seconds,
            args.worlds,
            args.routes,
            args.seconds,
            args.route_seed,
            args.workers,
            progress=args.progress,
        )
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print((Path(args.out) / "driving.md").read_text())
    for t in res["targets"]:
        print(f"{'pass' if t['passed'] else 'FAIL'}  [{t['loop']} loop] {t['name']}")
    print(
        f"wrote {Path(args.out) / 'driving.json'}, {Path(args.out) / 'drive' / 'driving_score.png'}; "
        f"{res['targets_met']} of {len(res['targets'])} targets met"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
