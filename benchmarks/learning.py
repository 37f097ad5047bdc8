"""Does it learn? Train every stage on a synthetic world within a time budget and score it against the baselines.

    PYTHONPATH=. .venv/bin/python benchmarks/learning.py --out DIR --minutes N [--world benchmark|demo]
        [--config tiny] [--set KEY=VALUE ...] [--eval-every S] [--seed 0] [--clock wall|cpu]
        [--shares perception=45,prediction=20,planning=30,ego-mlp=5] [--town NAME] [--eval-town NAME ...]

Steps (each one reused when DIR already holds its result, so a rerun with the same DIR continues; steps 1 to 4
are data_tools/pipeline.py's, which stp3 demo runs too):

1. the world: ``stp3 synth --preset <world> [--town NAME]`` (data_tools/synthetic/presets.py; the seed's own
   layout without ``--town``, a named town of data_tools/synthetic/towns.py with it) into DIR/world;
2. the cache: ``stp3 preprocess`` into DIR/cache (complete scenes are skipped, so an interrupted one resumes);
3. training: perception -> prediction -> planning (each initialised from the previous stage) and the ego-MLP
   baseline, with the benchmark's shares of the budget (LEARNING_SHARES: 45 / 20 / 30 / 5 %) or ``--shares``;
   the planning stage trains the decoder's heads and the planner only (PLANNING_FROZEN; ``--set
   'optim.freeze.planning=[]'`` trains everything, as the reference);
   unused time of a stage carries over to the later ones. A stage trains in chunks of --eval-every seconds;
   after each chunk its checkpoint is scored on the val split (stp3.evaluation.evaluate: the numbers ``stp3 eval``
   reports), which gives the learning curves (val metrics vs training steps). A rerun resumes the stage from its
   last.pt (stp3.training's exact resume); the budget counts the training calls (``--clock``: wall time, or CPU
   time per torch thread), evaluation excluded;
4. the final report: the planning checkpoint with the ego-MLP beside it (``stp3 eval --protocol all``), written
   to DIR/eval/metrics.json + metrics.md, with the planning breakdown by scenario and command;
5. held-out towns (``--eval-town``, repeatable or a comma list; none by default): per town, a world of the same
   preset, seed and world settings in that town (DIR/heldout/<town>/world), its cache with the same config
   (.../cache), and the final planning checkpoint with the ego-MLP beside it evaluated as in step 4 on ALL its
   scenes (no scene of it was trained on; .../all is a manifest listing the cache's train and val scenes under
   the one split "heldout") into .../eval. A town's numbers are kept in .../heldout.json with what was
   evaluated (the two checkpoints' provenance, the world), so a rerun reuses them when these match. An
   evaluation town that is the training town (``--town``, or the seed's own layout "seed-S", which no named
   town is) is refused before anything is written, and so is an unknown name; after training, the towns the
   checkpoints record (``data_source["towns"]``) are checked again.

Outputs (written atomically: a killed run leaves the previous file or none, never a part):

- DIR/learning.json  strict JSON: {"benchmark": settings (among them "town": the training town's name,
  "seed-S" for the seed's own layout, "eval_towns", and "train_towns": those the final checkpoints record) and
  timings, "curves": {stage: [point]}, "final": the table's numbers, "baselines", "targets": [{"name", "value",
  "reference", "op", "passed", ...}], "heldout": {town: {"scenes", "samples", "windows", "final", "baselines",
  "targets", "report", ...}}};
- DIR/learning.md    the eval table next to the baselines, the targets with pass / fail, per held-out town a
  table of its numbers next to the training town's with the change, the breakdown by scenario;
- DIR/learning.png   one panel per metric: val metric vs training step per stage, baselines as horizontal lines;
- DIR/learning_state.json  progress of the run (what a rerun continues from).

The targets (on the val split): vehicle IoU >= 40 %, drivable area IoU >= 85 %, future vehicle IoU and
PQ above Static, planning collision rate at 3 s (protocol stp3, box) below constant velocity's and below the
ego-MLP's, L2 at 3 s at most 1.5x constant velocity's. A target whose number is undefined (null) fails.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import Optional

if __package__ in (None, ""):  # run as a script: the project root (this file's parent's parent) on the path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from data_tools import pipeline  # noqa: E402
from data_tools.pipeline import stage_checkpoint as _ckpt  # noqa: E402
from data_tools.pipeline import write_json as _write_json  # noqa: E402
from stp3.errors import UserError  # noqa: E402
from stp3.files import atomic_write  # noqa: E402

log = logging.getLogger("stp3.benchmarks.learning")

STATE_NAME = "learning_state.json"
# the planning stage trains only the decoder's heads and the planner (pipeline.PLANNING_FROZEN, as stp3 demo)
PLANNING_FROZEN = list(pipeline.PLANNING_FROZEN)
# training defaults of the benchmark (epochs beyond any budget: the budget stops a stage; PLANNING_FROZEN); the
# trainer's own loss-only validation is off (val_every beyond any run) because the benchmark scores the
# checkpoints itself, outside the budget
BASE_OVERRIDES = [
    "optim.epochs=100000",
    "logging.log_every=10",
    "logging.ckpt_every=200",
    "logging.val_every=1000000000",
    pipeline.PLANNING_FROZEN_OVERRIDE,
]

# (key in a curve point, panel title, unit): the metrics plotted and tabled
METRICS = [
    ("vehicle_iou", "vehicle IoU (present)", "%"),
    ("drivable_iou", "drivable area IoU", "%"),
    ("future_iou", "future vehicle IoU", "%"),
    ("future_pq", "future vehicle PQ", "%"),
    ("l2_3s", "planning L2 at 3 s (stp3)", "m"),
    ("collision_3s", "collision rate at 3 s (stp3, box)", "%"),
]


# ---------------------------------------------------------------------------------------------------- helpers
def point_from_report(report) -> dict:
    """The curve metrics of one evaluation report (stp3.evaluation.EvaluationReport): None where the checkpoint's
    stage does not produce them (a perception checkpoint has no future, only a planning one plans)."""
    return {
        "vehicle_iou": report.perception_iou("vehicle"),
        "drivable_iou": report.perception_iou("drivable_area"),
        "future_iou": report.prediction_metric("iou"),
        "future_pq": report.prediction_metric("pq"),
        "l2_3s": report.planning_metric("stp3", "l2_3s"),
        "collision_3s": report.planning_metric("stp3", "collision_box_3s"),
        "ego_l2_3s": report.planning_metric("ego_mlp", "l2_3s"),
        "ego_collision_3s": report.planning_metric("ego_mlp", "collision_box_3s"),
    }


def baselines_from_report(report) -> dict:
    """Static (prediction) and constant velocity / constant motion / ego-MLP (planning, protocol stp3) numbers of
    an EvaluationReport."""
    out = {
        "static_iou": report.prediction_metric("static_iou"),
        "static_pq": report.prediction_metric("static_pq"),
    }
    for m in ("constant_velocity", "constant_motion", "ego_mlp"):
        out[f"{m}_l2_3s"] = report.planning_metric(m, "l2_3s")
        out[f"{m}_collision_3s"] = report.planning_metric(m, "collision_box_3s")
    return out


def targets(final: dict, base: dict) -> list[dict]:
    """The targets from the final numbers (``point_from_report``) and the baselines
    (``baselines_from_report``). A target whose value or reference is None (undefined) fails."""
    rows = [
        ("vehicle IoU >= 40 %", final["vehicle_iou"], ">=", 40.0, "40 %"),
        ("drivable area IoU >= 85 %", final["drivable_iou"], ">=", 85.0, "85 %"),
        ("future vehicle IoU > Static", final["future_iou"], ">", base["static_iou"], "Static"),
        ("future vehicle PQ > Static", final["future_pq"], ">", base["static_pq"], "Static"),
        (
            "collision 3 s (stp3, box) < constant velocity",
            final["collision_3s"],
            "<",
            base["constant_velocity_collision_3s"],
            "constant velocity",
        ),
        (
            "collision 3 s (stp3, box) < ego-MLP",
            final["collision_3s"],
            "<",
            base["ego_mlp_collision_3s"],
            "ego-MLP",
        ),
        (
            "L2 3 s <= 1.5 x constant velocity",
            final["l2_3s"],
            "<=",
            None if base["constant_velocity_l2_3s"] is None else 1.5 * base["constant_velocity_l2_3s"],
            "1.5 x constant velocity",
        ),
    ]
    ops = {
        ">=": lambda a, b: a >= b,
        ">": lambda a, b: a > b,
        "<": lambda a, b: a < b,
        "<=": lambda a, b: a <= b,
    }
    out = []
    for name, value, op, ref, ref_name in rows:
        defined = value is not None and ref is not None and math.isfinite(value) and math.isfinite(ref)
        out.append(
            {
                "name": name,
                "value": value,
                "op": op,
                "reference": ref,
                "reference_name": ref_name,
                "passed": bool(defined and ops[op](value, ref)),
                **({} if defined else {"note": "undefined (null): counted as failed"}),
            }
        )
    return out


# ---------------------------------------------------------------------------------------------------- stages
# the benchmark's default split of the budget: more for planning than stp3 demo's split (stp3cli.demo.BUDGET_SHARES),
# because within an hour the planning stage is the one short of steps (docs/learning.md compares the splits); the
# demo keeps its own (in its few minutes perception is the stage short of steps)
LEARNING_SHARES = {"perception": 0.45, "prediction": 0.20, "planning": 0.30, "ego-mlp": 0.05}


def parse_shares(text: str) -> dict:
    """``--shares`` text 'perception=45,prediction=20,planning=30,ego-mlp=5' -> {stage: fraction} summing to 1,
    in schedule order. Every stage of LEARNING_SHARES must be given once, with a positive number."""
    names = list(LEARNING_SHARES)
    out: dict = {}
    for part in text.split(","):
        key, sep, value = part.partition("=")
        key = key.strip()
        if not sep or key not in names:
            raise UserError(
                f"--shares: {part.strip()!r} is not STAGE=NUMBER with STAGE one of {', '.join(names)}"
            )
        if key in out:
            raise UserError(f"--shares: stage {key} given twice")
        try:
            v = float(value)
        except ValueError:
            v = math.nan
        if not (math.isfinite(v) and v > 0):
            raise UserError(f"--shares: the share of {key} must be a positive number, got {value.strip()!r}")
        out[key] = v
    missing = [n for n in names if n not in out]
    if missing:
        raise UserError(f"--shares: no share for {', '.join(missing)}")
    total = sum(out.values())
    return {n: out[n] / total for n in names}


def prepare_world(
    out: Path,
    world: str,
    seed: int,
    world_overrides: Optional[dict] = None,
    town: Optional[str] = None,
) -> tuple[Path, dict]:
    """``out``/world from the preset, in ``town`` (None: the seed's own layout); generated once, its settings kept
    in ``out``/world.json: a folder made with other world settings is an error."""
    folders = pipeline.RunFolders(out)
    root = folders.world

    def generating(kw):
        log.info(
            "world: preset %s (%d scenes x %d samples), town %s -> %s",
            world,
            kw["n_scenes"],
            kw["samples_per_scene"],
            town or "of the seed",
            root,
        )

    spec = pipeline.build_world(
        root,
        world,
        seed,
        world_overrides,
        town=town,
        spec_path=folders.world_spec,
        on_generate=generating,
        on_reuse=lambda: log.info("world: reusing %s", root),
    )
    return root, spec


def prepare_cache(cfg, world_root: Path, version: str, cache: Path) -> None:
    t = time.time()
    s = pipeline.build_cache(cfg, pipeline.cache_options(world_root, version, cache))
    log.info(
        "cache: %d scenes preprocessed, %d already complete (%.0f s)",
        s.scenes_done,
        s.scenes_skipped_complete,
        time.time() - t,
    )


# ---------------------------------------------------------------------------------------------------- towns
HELDOUT_SPLIT = "heldout"  # the one split of a held-out town's evaluation view: every scene of its world


def parse_towns(values) -> list[str]:
    """``--eval-town`` values (each a town name or a comma list of them) -> the names, lower case, in the order
    given, each once; UserError (one line) for an unknown name."""
    from data_tools.synthetic.towns import check_town

    out: list[str] = []
    for value in [values] if isinstance(values, str) else values or ():
        for part in str(value).split(","):
            name = check_town(part.strip())
            if name and name not in out:
                out.append(name)
    return out


def check_towns(town: Optional[str], eval_towns, seed: int) -> tuple[Optional[str], list[str], str]:
    """The towns of a run, checked before anything is written: (the training world's town or None for the seed's
    own layout, the evaluation towns, the training town's name as scene descriptions and checkpoints give it:
    the named town or "seed-S"). UserError for an unknown town or an evaluation town that is the training one."""
    from data_tools.synthetic.towns import check_held_out, check_town, seed_town

    town = check_town(town)
    evals = parse_towns(eval_towns)
    train_name = town or seed_town(seed)
    check_held_out([train_name], evals)
    return town, evals, train_name


def trained_towns(runs: Path) -> Optional[list[str]]:
    """The towns of the scenes the final checkpoints (planning, ego-MLP) trained on, from their ``data_source``;
    None when a checkpoint records none."""
    from stp3.checkpoint import load_checkpoint

    towns: set = set()
    for stage in ("planning", "ego-mlp"):
        got = (load_checkpoint(_ckpt(runs, stage), check_config=False).get("data_source") or {}).get("towns")
        if got is None:
            return None
        towns |= set(got)
    return sorted(towns)


def write_heldout_view(cache: Path, view: Path) -> dict:
    """``view``/manifest.json: the manifest of ``cache`` with every scene under the one split HELDOUT_SPLIT, its
    file named relative to ``view`` (the scene files stay where preprocessing wrote them; the cache itself keeps
    its own train / val manifest). A held-out world is not trained on, so all its scenes are evaluated: the
    dataset reads the view like any cache. Rewritten on every call (cheap). Returns the view's manifest."""
    import os

    from stp3.data.cache import MANIFEST, check_manifest

    m = check_manifest(cache)
    view.mkdir(parents=True, exist_ok=True)
    scenes = {
        name: dict(s, split=HELDOUT_SPLIT, file=os.path.relpath(cache / s["file"], view))
        for name, s in m["scenes"].items()
    }
    manifest = dict(m, scenes=scenes, splits={HELDOUT_SPLIT: sorted(scenes)}, view_of=str(cache))
    with atomic_write(view / MANIFEST) as tmp:
        tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True))
    return manifest


def evaluate_heldout(
    cfg,
    out: Path,
    town: str,
    world: str,
    seed: int,
    world_overrides: Optional[dict],
    runs: Path,
    key: dict,
) -> dict:
    """One held-out town into ``out``/heldout/<town>: its world (the training world's preset, seed and overrides in
    ``town``), its cache (the same config), the view of all its scenes and the evaluation of the final planning
    checkpoint with the ego-MLP beside it (protocol all, as the training town's final report) in eval/. Returns
    the town's learning.json section, also kept in heldout.json with ``key`` (what was evaluated: the two
    checkpoints' provenance and the world); a rerun whose key matches reuses it without any work."""
    from dataclasses import asdict

    d = out / "heldout" / town
    record_path = d / "heldout.json"
    key = dict(key, world=pipeline.world_spec(world, seed, world_overrides, town))
    if record_path.is_file():
        rec = json.loads(record_path.read_text())
        if rec.get("key") == key:
            log.info("held-out %s: reusing %s", town, rec["section"]["report"])
            return rec["section"]
    d.mkdir(parents=True, exist_ok=True)
    root, spec = prepare_world(d, world, seed, world_overrides, town=town)
    folders = pipeline.RunFolders(d)
    prepare_cache(cfg, root, spec["version"], folders.cache)
    manifest = write_heldout_view(folders.cache, d / "all")
    t = time.time()
    ckpts = {s: _ckpt(runs, s) for s in ("planning", "ego-mlp")}
    report, report_path = pipeline.final_report(ckpts, d / "all", folders.eval, HELDOUT_SPLIT, progress=False)
    final, base = point_from_report(report), baselines_from_report(report)
    section = {
        "town": town,
        "world_settings": spec,
        "split": "all scenes",
        "scenes": manifest["n_scenes"],
        "samples": manifest["n_samples"],
        "windows": report.samples.evaluated,
        "skipped": report.samples.skipped,
        "checkpoint": asdict(report.checkpoint),
        "ego_mlp_checkpoint": asdict(report.ego_mlp_checkpoint),
        "eval_seconds": time.time() - t,
        "report": str(report_path),
        "final": final,
        "baselines": base,
        "targets": targets(final, base),
        "breakdown": report.planning_breakdown,
    }
    _write_json(record_path, {"key": key, "section": section})
    section = json.loads(record_path.read_text())[
        "section"
    ]  # as a rerun reads it (strict JSON: nulls, lists)
    log.info(
        "held-out %s: %d scenes, %d windows: %s",
        town,
        section["scenes"],
        section["windows"],
        ", ".join(f"{k} {v:.2f}" for k, v in final.items() if v is not None),
    )
    return section


def _evaluate_point(runs: Path, cache: Path, stage: str) -> tuple[dict, float]:
    """Score the stage's current checkpoint on val (protocol stp3); the ego-MLP is scored beside the planning
    checkpoint (evaluate needs a network checkpoint). Returns (curve metrics, seconds)."""
    from stp3.evaluation import evaluate

    t = time.time()
    if stage == "ego-mlp":
        rep = evaluate(
            _ckpt(runs, "planning"), cache, "val", "stp3", ego_mlp=_ckpt(runs, stage), progress=False
        )
    else:
        rep = evaluate(_ckpt(runs, stage), cache, "val", "stp3", progress=False)
    return point_from_report(rep), time.time() - t


def train_stages(
    cfg,
    cache: Path,
    runs: Path,
    budget_s: float,
    eval_every: float,
    state: dict,
    state_path: Path,
    progress: bool,
    clock: str = "wall",
    shares: Optional[dict] = None,
) -> dict[str, Path]:
    """Train every stage within ``budget_s`` seconds of ``clock`` (stp3.training.BUDGET_CLOCKS; see the module
    docstring) in chunks of ``eval_every`` seconds (0: one per stage), each continuing the stage's last.pt and
    scored after it; the curves and progress are kept in ``state``["stages"] (saved to ``state_path`` after every
    chunk), so that a rerun continues. Returns {stage: its last checkpoint}."""

    def chunk_start(chunk, st):
        log.info(
            "train %s: %.0f s of %.0f s left, chunk %.0f s%s",
            chunk.stage,
            st["budget_s"] - st["train_s"],
            st["budget_s"],
            chunk.seconds,
            " (resumed)" if chunk.resume else (f" from {chunk.init}" if chunk.init else ""),
        )

    def chunk_end(stage, st, res):
        point, eval_s = _evaluate_point(runs, cache, stage)
        st["eval_s"] += eval_s
        st["curve"].append({"step": st["step"], "train_s": st["train_s"]} | point)
        log.info(
            "  %s step %d: %s (eval %.0f s)",
            stage,
            st["step"],
            ", ".join(f"{k} {v:.2f}" for k, v in point.items() if v is not None),
            eval_s,
        )
        _write_json(state_path, state)

    return pipeline.train_stages(
        cfg,
        cache,
        runs,
        budget_s,
        shares or LEARNING_SHARES,
        records=state.setdefault("stages", {}),
        clock=clock,
        chunk_s=eval_every if eval_every > 0 else math.inf,
        resume=True,
        progress=progress,
        record_fields={"eval_s": 0.0, "curve": []},
        on_chunk_start=chunk_start,
        on_chunk_end=chunk_end,
        on_stage_end=lambda stage, st: _write_json(state_path, state),
    )


# ---------------------------------------------------------------------------------------------------- outputs
def _fmt(x, digits: int = 1) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"


def format_markdown(result: dict, breakdown_md: str) -> str:
    """learning.md: settings, the eval table next to the baselines, the targets with pass / fail, the breakdown."""
    b, f, base = result["benchmark"], result["final"], result["baselines"]
    steps = ", ".join(f"{s} {n}" for s, n in b["steps"].items())
    lines = [
        f"# Learning benchmark: world `{b['world']}`, town `{b.get('town', '-')}`, config `{b['config']}`",
        "",
        f"Budget {b['minutes']:g} min of training by the {b.get('clock', 'wall')} clock "
        f"({b['train_seconds'] / 60:.1f} min used, {b.get('train_wall_seconds', b['train_seconds']) / 60:.1f} min "
        f"wall; evaluation "
        f"{b['eval_seconds'] / 60:.1f} min on top; this invocation {b['total_seconds'] / 60:.1f} min in all); steps: {steps}. "
        f"Val split: {b['val_windows']} windows. Overrides: {', '.join(b['overrides']) or 'none'}.",
        "",
        "## Perception and prediction (val, %)",
        "",
        "| method | vehicle IoU | drivable IoU | future vehicle IoU | future PQ |",
        "|---|---|---|---|---|",
        f"| ST-P3 (planning checkpoint) | {_fmt(f['vehicle_iou'])} | {_fmt(f['drivable_iou'])} | "
        f"{_fmt(f['future_iou'])} | {_fmt(f['future_pq'])} |",
        f"| Static (present copied) | - | - | {_fmt(base['static_iou'])} | {_fmt(base['static_pq'])} |",
        "",
        "## Planning (val, protocol stp3, box collisions)",
        "",
        "| method | L2 3 s (m) | collision 3 s (%) |",
        "|---|---|---|",
        f"| ST-P3 | {_fmt(f['l2_3s'], 2)} | {_fmt(f['collision_3s'], 2)} |",
    ]
    for m, name in (
        ("constant_velocity", "constant velocity"),
        ("constant_motion", "constant motion"),
        ("ego_mlp", "ego-status MLP"),
    ):
        lines.append(f"| {name} | {_fmt(base[f'{m}_l2_3s'], 2)} | {_fmt(base[f'{m}_collision_3s'], 2)} |")
    lines += ["", "## Targets", "", "| target | value | reference | result |", "|---|---|---|---|"]
    for t in result["targets"]:
        lines.append(
            f"| {t['name']} | {_fmt(t['value'], 2)} | {t['reference_name']} = {_fmt(t['reference'], 2)} | "
            f"{'pass' if t['passed'] else 'FAIL'}{' (undefined)' if t.get('note') else ''} |"
        )
    n_pass = sum(t["passed"] for t in result["targets"])
    lines += ["", f"{n_pass} of {len(result['targets'])} targets met.", ""]
    heldout_md = format_heldout_markdown(result)
    if heldout_md:
        lines += [heldout_md]
    if breakdown_md:
        lines += ["## Planning by scenario and command (training town, val)", "", breakdown_md, ""]
    lines += [f"Full report: `{b['report']}`; curves: `learning.png`, numbers: `learning.json`.", ""]
    return "\n".join(lines)


# (metric, method, its number in a section's "final" / "baselines", decimals): the rows of a held-out table
HELDOUT_ROWS = [
    ("vehicle IoU (%)", "ST-P3", ("final", "vehicle_iou"), 1),
    ("drivable area IoU (%)", "ST-P3", ("final", "drivable_iou"), 1),
    ("future vehicle IoU (%)", "ST-P3", ("final", "future_iou"), 1),
    ("future vehicle IoU (%)", "Static", ("baselines", "static_iou"), 1),
    ("future vehicle PQ (%)", "ST-P3", ("final", "future_pq"), 1),
    ("future vehicle PQ (%)", "Static", ("baselines", "static_pq"), 1),
    ("L2 3 s (m)", "ST-P3", ("final", "l2_3s"), 2),
    ("L2 3 s (m)", "constant velocity", ("baselines", "constant_velocity_l2_3s"), 2),
    ("L2 3 s (m)", "constant motion", ("baselines", "constant_motion_l2_3s"), 2),
    ("L2 3 s (m)", "ego-status MLP", ("baselines", "ego_mlp_l2_3s"), 2),
    ("collision 3 s (%)", "ST-P3", ("final", "collision_3s"), 2),
    ("collision 3 s (%)", "constant velocity", ("baselines", "constant_velocity_collision_3s"), 2),
    ("collision 3 s (%)", "constant motion", ("baselines", "constant_motion_collision_3s"), 2),
    ("collision 3 s (%)", "ego-status MLP", ("baselines", "ego_mlp_collision_3s"), 2),
]


def _change(new, old, digits: int) -> str:
    ok = all(x is not None and math.isfinite(x) for x in (new, old))
    return f"{new - old:+.{digits}f}" if ok else "-"


def format_heldout_markdown(result: dict) -> str:
    """learning.md's held-out section: per held-out town, its numbers (all its scenes) next to the training
    town's (val split) and the change, then the targets on both. Empty without held-out towns."""
    held = result.get("heldout") or {}
    if not held:
        return ""
    b = result["benchmark"]
    train = f"`{b['town']}` (val)"
    lines = [
        "## Held-out towns",
        "",
        f"The final checkpoints (trained on `{b['town']}`) scored on every scene of a world in a town training "
        "never saw (the same preset and seed), by the same evaluation and baselines; change = held-out minus "
        "training town.",
        "",
    ]
    for town, h in held.items():
        lines += [
            f"### `{town}`: {h['scenes']} scenes, {h['samples']} samples, {h['windows']} windows",
            "",
            f"| metric | method | {train} | `{town}` (all scenes) | change |",
            "|---|---|---|---|---|",
        ]
        for metric, method, (part, name), digits in HELDOUT_ROWS:
            a, c = result[part][name], h[part][name]
            lines.append(
                f"| {metric} | {method} | {_fmt(a, digits)} | {_fmt(c, digits)} | {_change(c, a, digits)} |"
            )
        lines += ["", f"| target | {train} | `{town}` |", "|---|---|---|"]
        for t, u in zip(result["targets"], h["targets"]):

            def cell(x):
                return f"{'pass' if x['passed'] else 'FAIL'} ({_fmt(x['value'], 2)})"

            lines.append(f"| {t['name']} | {cell(t)} | {cell(u)} |")
        n_a, n_c = sum(t["passed"] for t in result["targets"]), sum(t["passed"] for t in h["targets"])
        lines += [
            "",
            f"{n_c} of {len(h['targets'])} targets met on `{town}` ({n_a} on the training town). "
            f"Report: `{h['report']}`.",
            "",
        ]
    return "\n".join(lines)


def plot_curves(result: dict, path: Path) -> list[str]:
    """learning.png: one panel per metric (METRICS), val metric vs training step. The network stages share one
    step axis (prediction continues from perception's last step, planning from prediction's); the ego-MLP, an
    independent model, is plotted over its own steps (top axis). Baselines and targets are horizontal lines.
    Returns the panel titles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves, base, b = result["curves"], result["baselines"], result["benchmark"]
    offsets, off = {}, 0
    for s in ("perception", "prediction", "planning"):
        offsets[s] = off
        off += int(b["steps"].get(s, 0))
    lines = {
        "vehicle_iou": [("target 40 %", 40.0, "k", ":")],
        "drivable_iou": [("target 85 %", 85.0, "k", ":")],
        "future_iou": [("Static", base["static_iou"], "tab:gray", "--")],
        "future_pq": [("Static", base["static_pq"], "tab:gray", "--")],
        "l2_3s": [
            ("constant velocity", base["constant_velocity_l2_3s"], "tab:gray", "--"),
            (
                "1.5 x constant velocity",
                None if base["constant_velocity_l2_3s"] is None else 1.5 * base["constant_velocity_l2_3s"],
                "k",
                ":",
            ),
            ("ego-MLP (final)", base["ego_mlp_l2_3s"], "tab:purple", "-."),
        ],
        "collision_3s": [
            ("constant velocity", base["constant_velocity_collision_3s"], "tab:gray", "--"),
            ("ego-MLP (final)", base["ego_mlp_collision_3s"], "tab:purple", "-."),
        ],
    }
    colors = {
        "perception": "tab:blue",
        "prediction": "tab:orange",
        "planning": "tab:green",
        "ego-mlp": "tab:purple",
    }
    fig, axes = plt.subplots(2, 3, figsize=(15, 8), squeeze=False)
    titles = []
    for ax, (key, title, unit) in zip(axes.flat, METRICS):
        handles = []
        for stage, pts in curves.items():
            k = (
                {"l2_3s": "ego_l2_3s", "collision_3s": "ego_collision_3s"}.get(key)
                if stage == "ego-mlp"
                else key
            )
            if k is None:
                continue
            xy = [(p["step"] + offsets.get(stage, 0), p[k]) for p in pts if p.get(k) is not None]
            if not xy:
                continue
            target = ax
            if stage == "ego-mlp":  # its own step count (usually far more, cheaper steps): the top axis
                target = ax.twiny()
                target.set_xlabel("ego-MLP step", color=colors[stage], fontsize=8)
            handles += target.plot(*zip(*xy), "o-", color=colors.get(stage), ms=3, label=stage)
        for name, y, c, ls in lines.get(key, []):
            if y is not None and math.isfinite(y):
                handles.append(ax.axhline(y, color=c, ls=ls, lw=1, label=name))
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("training step (perception -> prediction -> planning, chained)", fontsize=8)
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
        if handles:
            ax.legend(handles=handles, fontsize=7)
        titles.append(title)
    fig.suptitle(
        f"val metrics vs training steps: world {b['world']}, {b['minutes']:g} min budget "
        f"({b['train_seconds'] / 60:.1f} min trained)"
    )
    fig.tight_layout()
    with atomic_write(path, keep_suffix=True) as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)
    return titles


# ---------------------------------------------------------------------------------------------------- entry
def run(
    out: str | Path,
    minutes: float,
    world: str = "demo",
    config: str = "tiny",
    overrides=(),
    eval_every: float = 60.0,
    seed: int = 0,
    world_overrides: Optional[dict] = None,
    progress: bool = False,
    clock: str = "wall",
    shares: Optional[dict] = None,
    town: Optional[str] = None,
    eval_towns=(),
) -> dict:
    """The whole benchmark into ``out`` (see the module docstring); returns the learning.json object.

    ``world_overrides``: generate_world arguments replacing the preset's (e.g. {"n_scenes": 4} for a test);
    ``clock``: what the budget counts ("wall" seconds, or "cpu": this process's CPU seconds per torch thread, the
    same on an idle machine and fair on a shared one); ``town``: the training world's town (None: the seed's own
    layout); ``eval_towns``: towns (names or comma lists) whose worlds the final checkpoints are also evaluated on,
    each refused (before anything is written) when it is the training town."""
    from stp3.config import load_config
    from stp3.errors import check_writable
    from stp3.metrics.breakdown import format_breakdown

    if not minutes > 0:
        raise UserError(f"--minutes must be > 0, got {minutes}")
    if eval_every < 0:
        raise UserError(f"--eval-every must be >= 0 seconds (0: at each stage's end only), got {eval_every}")
    town, eval_towns, train_town = check_towns(town, eval_towns, seed)
    t0 = time.time()
    out = Path(out)
    check_writable(out)
    state_path = out / STATE_NAME
    settings = {
        "world": world,
        "config": config,
        "overrides": list(overrides),
        "seed": seed,
        "world_overrides": world_overrides or {},
        # absent when default, so that run folders made before these options still continue
        **({"clock": clock} if clock != "wall" else {}),
        **({"shares": shares} if shares else {}),
        **({"town": town} if town else {}),
    }
    state = json.loads(state_path.read_text()) if state_path.is_file() else {}
    if state and state.get("settings") != settings:
        raise UserError(
            f"{out} holds a benchmark run with other settings ({state_path}: {state.get('settings')}); "
            f"use another --out"
        )
    state["settings"] = settings
    state["minutes"] = minutes  # a rerun may raise the budget of the stages that have not started yet
    cfg = load_config(config, [*BASE_OVERRIDES, *overrides])  # a bad override fails before any work
    world_root, spec = prepare_world(out, world, seed, world_overrides, town=town)
    folders = pipeline.RunFolders(out)
    cache, runs = folders.cache, folders.runs
    prepare_cache(cfg, world_root, spec["version"], cache)
    _write_json(state_path, state)
    ckpts = train_stages(
        cfg, cache, runs, minutes * 60.0, eval_every, state, state_path, progress, clock, shares
    )

    t = time.time()
    report, report_path = pipeline.final_report(ckpts, cache, folders.eval, progress=False)
    final_eval_s = time.time() - t
    final, base = point_from_report(report), baselines_from_report(report)
    stages = state["stages"]
    result = {
        "benchmark": {
            "world": world,
            "config": config,
            "overrides": list(overrides),
            "seed": seed,
            "town": train_town,
            "eval_towns": eval_towns,
            "train_towns": trained_towns(runs),  # as the final checkpoints record them
            "world_settings": spec,
            "minutes": minutes,
            "eval_every_s": eval_every,
            "clock": clock,
            "shares": shares or LEARNING_SHARES,
            "train_seconds": sum(s["train_s"] for s in stages.values()),
            "train_wall_seconds": sum(s.get("wall_s", 0.0) for s in stages.values()),
            "eval_seconds": sum(s["eval_s"] for s in stages.values()) + final_eval_s,
            "total_seconds": time.time() - t0,  # this invocation (a resumed run: since the rerun)
            "steps": {s: v["step"] for s, v in stages.items()},
            "stage_budget_s": {s: v["budget_s"] for s, v in stages.items()},
            "stage_train_s": {s: v["train_s"] for s, v in stages.items()},
            "stage_wall_s": {s: v.get("wall_s") for s, v in stages.items()},
            "val_windows": report.samples.evaluated,
            "report": str(report_path),
        },
        "curves": {s: v["curve"] for s, v in stages.items()},
        "final": final,
        "baselines": base,
        "targets": targets(final, base),
        "breakdown": report.planning_breakdown,
        "heldout": {},  # town -> its section (evaluate_heldout), filled below
    }
    from stp3.evaluation import METHOD_NAMES

    breakdown_md = format_breakdown(report.planning_breakdown, METHOD_NAMES)
    result["benchmark"]["panels"] = plot_curves(result, out / "learning.png")
    write_outputs(out, result, breakdown_md)  # the training town's results stand while the held-out ones run
    if eval_towns:
        from dataclasses import asdict

        seen = result["benchmark"]["train_towns"]
        if seen is None:
            log.warning("the final checkpoints record no training towns; the held-out check used --town only")
        else:
            from data_tools.synthetic.towns import check_held_out

            check_held_out(seen, eval_towns)
        key = {
            "checkpoint": asdict(report.checkpoint),
            "ego_mlp_checkpoint": asdict(report.ego_mlp_checkpoint),
        }
        for name in eval_towns:
            result["heldout"][name] = evaluate_heldout(
                cfg, out, name, world, seed, world_overrides, runs, key
            )
        result["benchmark"]["eval_seconds"] += sum(h["eval_seconds"] for h in result["heldout"].values())
        result["benchmark"]["total_seconds"] = time.time() - t0
        write_outputs(out, result, breakdown_md)
    return result


def write_outputs(out: Path, result: dict, breakdown_md: str) -> None:
    """learning.md and learning.json (atomically) from the result object."""
    with atomic_write(out / "learning.md") as tmp:
        tmp.write_text(format_markdown(result, breakdown_md))
    _write_json(out / "learning.json", result)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="run folder (a rerun with the same folder continues)")
    ap.add_argument("--minutes", type=float, required=True, help="training budget over all stages")
    ap.add_argument("--world", choices=["benchmark", "demo"], default="demo", help="synth preset")
    ap.add_argument("--config", default="tiny", help="config preset or YAML file")
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override (repeat)",
    )
    ap.add_argument(
        "--eval-every",
        type=float,
        default=60.0,
        help="seconds of training between val evaluations (0: at each stage's end only)",
    )
    ap.add_argument("--seed", type=int, default=0, help="world seed")
    ap.add_argument(
        "--clock",
        choices=["wall", "cpu"],
        default="wall",
        help="what --minutes counts: wall time, or CPU time per torch thread (fair on a shared machine)",
    )
    ap.add_argument(
        "--shares",
        help="split of the budget, e.g. perception=45,prediction=20,planning=30,ego-mlp=5 "
        "(default: 45 / 20 / 30 / 5; stp3 demo's is 55 / 25 / 15 / 5)",
    )
    ap.add_argument(
        "--town",
        help="the training world's town (data_tools/synthetic/towns.py; default: the seed's own layout)",
    )
    ap.add_argument(
        "--eval-town",
        dest="eval_towns",
        action="append",
        default=[],
        metavar="NAME",
        help="also evaluate the final checkpoints on every scene of a world in this town (repeat or comma "
        "list; e.g. eastleigh,fairhaven, the held-out towns); the training town is refused",
    )
    ap.add_argument("--progress", action="store_true", help="tqdm bars while training")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[learning] %(message)s")
    for name in ("stp3.training", "stp3.evaluation", "data_tools"):
        logging.getLogger(name).setLevel(
            logging.WARNING
        )  # the trainer's per-chunk notes would drown the curve
    try:
        shares = parse_shares(args.shares) if args.shares else None
        res = run(
            args.out,
            args.minutes,
            args.world,
            args.config,
            args.overrides,
            args.eval_every,
            args.seed,
            progress=args.progress,
            clock=args.clock,
            shares=shares,
            town=args.town,
            eval_towns=args.eval_towns,
        )
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print((Path(args.out) / "learning.md").read_text())
    held = "".join(
        f", {sum(t['passed'] for t in h['targets'])} on {name}" for name, h in res["heldout"].items()
    )
    print(
        f"wrote {Path(args.out) / 'learning.json'}, {Path(args.out) / 'learning.png'}; "
        f"{sum(t['passed'] for t in res['targets'])} of {len(res['targets'])} targets met{held}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
