"""``stp3 drive``: N routes of a world with one agent, in parallel processes, resumable, scored.

Output folder::

    run.json                 the run's settings (a rerun with other settings into the same folder is refused)
    routes/route_XXX.json    one result per finished route, written atomically (a rerun skips these)
    results.json             {"settings", "aggregate", "routes": [...]} (strict JSON), rewritten at the end
    videos/route_XXX.mp4     with --video: BEV + front camera per keyframe; frames/route_XXX.png its middle frame
    traces/route_XXX.npz     with --collect: the ego's substep log and the expert's takeovers of each route

With ``collect`` (``stp3 drive --collect DIR``) the expert takes over every 2-4 s (collect.DaggerSchedule), the
routes run to their scene's end, and the drives are written at the end as a nuScenes dataroot at DIR
(collect.write_recordings; DIR/collect.json names the agent, its checkpoint's hash and every takeover).

Nothing in results.json depends on timing or on the number of workers: two runs with the same settings write
the same bytes.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from stp3.errors import UserError, check_writable
from stp3.files import file_sha256
from stp3.metrics.closed_loop import aggregate, format_table

from .agents import AGENTS

HARNESS_VERSION = 2  # 2: pose-true controller, CAN-bus ego status, graded routes, training image path
COLLECT_VERSION = 1  # the takeover schedule and the recording of --collect runs


@dataclass
class DriveOptions:
    world: str
    out: str
    routes: int = 4
    agent: str = "model"
    checkpoint: Optional[str] = None
    seed: int = 0
    workers: int = 1
    reactive: bool = False
    video: bool = False
    seconds: float = 20.0
    image_size: Optional[tuple] = None
    config: Optional[str] = (
        None  # preset / YAML; None: the checkpoint's own (tiny for checkpoint-free agents)
    )
    overrides: list = field(default_factory=list)
    device: str = "cpu"
    progress: bool = True
    step_limit: Optional[int] = None  # end each route after this many steps (quick looks / tests)
    collect: Optional[str] = None  # a dataroot to write the drives to, with the expert's takeovers


def _settings(o: DriveOptions, world, cfg) -> dict:
    """What decides a route's result (the resume check compares these)."""
    return {
        "world": o.world,
        "world_seed": int(world.seed),
        # the town (a named one or "seed-S"); a run folder of an older world has no such key and is not resumed
        "town": world.city.town,
        "image_size": list(world.image_size),
        "seed": o.seed,
        "agent": o.agent,
        "checkpoint": str(Path(o.checkpoint).resolve()) if o.checkpoint else None,
        # the file's content: a checkpoint replaced at the same path is another run, not a resume
        "checkpoint_sha256": file_sha256(o.checkpoint) if o.checkpoint else None,
        "reactive": bool(o.reactive),
        "seconds": float(o.seconds),
        "horizon": int(cfg.planning.horizon),
        "command_threshold": float(cfg.planning.command_threshold),
        "step_limit": o.step_limit,
        # the loop's version: routes scored by an earlier controller / sensor path are not mixed with these
        "harness": HARNESS_VERSION,
        # drives with the expert's takeovers score something else (the key only then: older folders resume)
        **({"collect": COLLECT_VERSION} if o.collect else {}),
    }


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, allow_nan=False, sort_keys=True) + "\n")
    os.replace(tmp, path)


def _setup(o: DriveOptions):
    """(world, agent, cfg) for these options; every bad input is a UserError here, before any route runs."""
    from stp3.config import load_config

    from .agents import make_agent
    from .world_adapter import open_world

    if o.agent not in AGENTS:
        raise UserError(f"unknown agent {o.agent!r}: use one of {', '.join(AGENTS)}")
    if o.routes < 1:
        raise UserError(f"--routes must be at least 1 (got {o.routes})")
    if o.workers < 1:
        raise UserError(f"--workers must be at least 1 (got {o.workers})")
    if o.step_limit is not None and o.step_limit < 1:
        raise UserError(f"--step-limit must be at least 1 (got {o.step_limit})")
    if o.checkpoint is not None and o.agent not in ("model", "ego-mlp"):
        raise UserError(
            f"--checkpoint is read by --agent model and ego-mlp only; --agent {o.agent} needs none"
        )
    from .world_adapter import check_route_seconds

    check_route_seconds(o.seconds)  # before run.json is written: a corrected rerun is not "other settings"
    if o.collect is not None:
        _check_collect(o)
    cfg = load_config(o.config, list(o.overrides)) if (o.config or o.overrides) else None
    if cfg is None and o.agent not in ("model", "ego-mlp"):
        cfg = load_config("tiny")
    agent = make_agent(o.agent, o.checkpoint, cfg, o.device)
    key = (o.world, tuple(o.image_size) if o.image_size else None)
    if key not in _WORLDS:  # a world is static: build it once per process
        _WORLDS.clear()
        _WORLDS[key] = open_world(o.world, o.image_size)
    return _WORLDS[key], agent, agent.cfg


_WORLDS: dict = {}


def _check_collect(o: DriveOptions) -> None:
    """--collect DIR: a new folder outside the inputs and the run folder, and drives the recording can keep."""
    from stp3.files import check_outside_inputs

    c = Path(o.collect)
    if c.exists() and (not c.is_dir() or any(c.iterdir())):
        raise UserError(
            f"--collect {c} exists and is not empty: the drives are written as a new dataroot there"
        )
    if o.reactive:
        raise UserError("--collect records the scene's scripted actors unchanged: drop --reactive")
    if o.step_limit is not None:
        raise UserError("--collect drives every route to its scene's end: drop --step-limit (use --seconds)")
    world_root = o.world if Path(o.world).exists() else None  # synthetic[:...] names no folder
    check_outside_inputs(c, {"run folder (--out)": o.out, "world dataroot": world_root}, flag="--collect")
    check_outside_inputs(o.out, {"dataroot to write (--collect)": c})
    check_writable(c.parent if str(c.parent) else Path("."))


_WORKER: dict = {}


def _init_worker(o: DriveOptions) -> None:
    import cv2
    import torch

    torch.set_num_threads(1)  # routes are the parallelism; one thread each keeps runs reproducible
    cv2.setNumThreads(1)
    _WORKER["setup"] = _setup(o)
    _WORKER["opts"] = o


def _run_one(index: int) -> dict:
    import torch
    from tqdm.auto import tqdm

    from .engine import run_route
    from .video import VideoRecorder
    from .world_adapter import config_route

    world, agent, cfg = _WORKER["setup"]
    o: DriveOptions = _WORKER["opts"]
    torch.manual_seed(o.seed * 100003 + index)
    route = config_route(world, index, o.seed, o.seconds, cfg)
    rec = VideoRecorder(cfg) if o.video else None
    ident = mp.current_process()._identity
    bar = tqdm(
        total=None,
        desc=f"{route.name} ({route.scenario})",
        unit="step",
        leave=False,
        position=(ident[0] - 1) % max(o.workers, 1) if ident else 0,
        disable=not o.progress,
    )

    def progress(step, total):
        bar.total = total
        bar.update(1)

    t0 = time.perf_counter()
    out = Path(o.out)
    try:
        if o.collect is not None:
            from .collect import dagger_drive

            result, trace, windows = dagger_drive(
                world, route, agent, o.seed, progress=progress, frame_hook=rec.hook if rec else None
            )
            _write_trace(out / "traces" / f"{route.name}.npz", trace, windows)
        else:
            result = run_route(
                world,
                route,
                agent,
                reactive=o.reactive,
                frame_hook=rec.hook if rec else None,
                progress=progress,
                step_limit=o.step_limit,
            )
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    if rec is not None:
        rec.write(out / "videos" / f"{route.name}.mp4", out / "frames" / f"{route.name}.png")
    _write_json(out / "routes" / f"{route.name}.json", result)
    return {"index": index, "steps": result["steps"], "wall_s": wall}


def run_drive(o: DriveOptions) -> dict:
    """Run (or resume) the routes; returns {"results": results.json content, "table": str, "timing": {...}}."""
    world, agent, cfg = _setup(o)  # validates everything in this process first: one clear line on bad input
    out = check_writable(o.out)
    check_writable(out / "routes")
    if o.video:
        check_writable(out / "videos")
        check_writable(out / "frames")
    if o.collect is not None:
        check_writable(out / "traces")
    settings = _settings(o, world, cfg)
    run_file = out / "run.json"
    if run_file.is_file():
        try:
            old = json.loads(run_file.read_text())
        except ValueError:
            old = None
        if old != settings:
            diff = sorted(k for k in set(settings) | set(old or {}) if (old or {}).get(k) != settings.get(k))
            raise UserError(
                f"{out} holds a drive run with other settings ({', '.join(diff)}); choose another --out "
                "or remove it"
            )
    else:
        _write_json(run_file, settings)
    names = [f"route-{i:03d}" for i in range(o.routes)]
    todo = [
        i
        for i, n in enumerate(names)
        if not _valid(out / "routes" / f"{n}.json")
        or (o.collect is not None and not (out / "traces" / f"{n}.npz").is_file())
    ]
    timing = {"steps": 0, "wall_s": 0.0, "routes_run": len(todo)}
    if todo:
        t0 = time.perf_counter()
        if o.workers == 1 or len(todo) == 1:
            _WORKER["setup"], _WORKER["opts"] = (world, agent, cfg), o
            import torch

            n_threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                stats = [_run_one(i) for i in todo]
            finally:
                torch.set_num_threads(n_threads)
        else:
            ctx = mp.get_context("spawn")  # fresh interpreters: no forked torch / OpenCV thread state
            with ctx.Pool(min(o.workers, len(todo)), initializer=_init_worker, initargs=(o,)) as pool:
                stats = list(pool.imap_unordered(_run_one, todo))
        timing = {
            "steps": sum(s["steps"] for s in stats),
            "wall_s": time.perf_counter() - t0,
            "route_wall_s": sum(s["wall_s"] for s in stats),
            "routes_run": len(todo),
        }
    routes = [json.loads((out / "routes" / f"{n}.json").read_text()) for n in names]
    agg = aggregate(routes)
    results = {"settings": settings, "aggregate": agg, "routes": routes}
    _write_json(out / "results.json", results)
    rows = [(f"{r['name']} {r['scenario']}", r) for r in routes] + [(f"mean ({o.agent})", agg)]
    out_ = {"results": results, "table": format_table(rows), "timing": timing}
    if o.collect is not None:
        out_["collect"] = _write_collection(o, world, cfg, settings, routes)
    return out_


def _write_trace(path: Path, trace: dict, windows: list) -> None:
    """A route's engine trace (t (N,), state (N, 6), driver (N,), end) and takeover windows (W, 2) s as .npz,
    atomically."""
    import numpy as np

    from stp3.files import atomic_write

    with atomic_write(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(
                f,
                t=trace["t"],
                state=trace["state"],
                driver=trace["driver"].astype("U16"),
                end=np.float64(trace["end"]),
                windows=np.array(windows, dtype=np.float64).reshape(-1, 2),
            )


def _write_collection(o: DriveOptions, world, cfg, settings: dict, routes: list) -> dict:
    """The collected drives as a dataroot at o.collect, and collect.json beside its tables; -> a summary."""
    import numpy as np

    from stp3.files import atomic_write

    from .collect import recorded_scene, write_recordings
    from .world_adapter import config_route

    who = o.agent + (f"@{settings['checkpoint_sha256'][:12]}" if settings.get("checkpoint_sha256") else "")
    recs, meta = [], []
    for i, result in enumerate(routes):
        route = config_route(world, i, o.seed, o.seconds, cfg)
        with np.load(Path(o.out) / "traces" / f"{route.name}.npz") as z:
            trace = {k: z[k] for k in ("t", "state", "driver")}
            windows = z["windows"].tolist()
        got = recorded_scene(route, trace, result, [("recovery", "dagger"), ("agent", who)])
        if got is None:  # a drive that ended within its first second (a collision at once)
            continue
        sw, intervals, fields = got
        recs.append((route, sw, fields))
        meta.append(
            {"route": route.name, "scenario": route.scenario, "expert": intervals, "takeovers": windows}
        )
    if not recs:
        raise UserError("--collect: no route kept two keyframes before its first collision; nothing to write")
    names = write_recordings(world, recs, o.collect)
    for m, n in zip(meta, names):
        m["scene"] = n
    info = {
        "recovery": "dagger",
        "agent": o.agent,
        "checkpoint": settings.get("checkpoint"),
        "checkpoint_sha256": settings.get("checkpoint_sha256"),
        "world": o.world,
        "world_seed": int(world.seed),
        "town": world.city.town,
        "seed": o.seed,
        "seconds": float(o.seconds),
        "horizon": int(cfg.planning.horizon),
        "receptive_field": int(cfg.time.receptive_field),
        "version": "v1.0-trainval",
        "scenes": meta,
    }
    with atomic_write(Path(o.collect) / "collect.json") as tmp:
        tmp.write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")
    return {"dataroot": str(o.collect), "scenes": len(recs), "version": "v1.0-trainval"}


def _valid(path: Path) -> bool:
    """A finished route's file (a half-written one never has the final name; a corrupt or incomplete one, e.g.
    without its scores, is rerun)."""
    if not path.is_file():
        return False
    try:
        scores = json.loads(path.read_text()).get("scores")
    except (ValueError, AttributeError):
        return False
    return isinstance(scores, dict) and all(
        isinstance(scores.get(k), (int, float))
        for k in ("driving_score", "route_completion", "infraction_penalty")
    )
