"""The whole workflow on a synthetic world, as `stp3 demo` and benchmarks/learning.py run it.

1. the world: ``build_world`` generates a synth preset's world (in a named town or the seed's own layout; a
   recovery preset with its perturbed drives) once;
   with a spec file it records what the world was made from and refuses a folder made with other settings;
2. the cache: ``cache_options`` (train and val, images cached) and ``build_cache`` (stp3 preprocess: complete
   scene files are skipped, so an interrupted cache resumes);
3. training: ``train_stages`` trains the stages of a split of the time budget in schedule order (perception ->
   prediction -> planning, each from the checkpoint of the stage stp3.stages initialises it from, and the
   ego-MLP).
   A stage's budget is fixed when it starts (``stage_budget``: its share of what is left, so unused time of an
   earlier stage carries over); the budget counts the training calls by a clock of
   stp3.training.BUDGET_CLOCKS. A stage trains in one call, or in chunks that continue its last.pt (exact
   resume); its progress is a plain-data record that the caller may keep and hand back to continue a run;
4. the evaluation: ``final_report`` scores the planning checkpoint with the ego-MLP beside it (protocol all, as
   ``stp3 eval --protocol all``) and writes metrics.json + metrics.md.

The callers keep their own reporting (the hooks of each step receive what a message needs) and their own
recipe (shares, config overrides, what runs between chunks).
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

from stp3.errors import UserError

# the planning stage of a CPU budget trains the decoder's heads (the cost volume among them) and the planner only:
# with the whole network trainable the planning loss, which dominates the total, reshapes the BEV features that
# the other heads read (vehicle IoU 45.8 -> 37.8 in one 60-minute run), and every step pays for the backward
# through the image encoder (2.4x fewer steps); docs/learning.md has the runs
PLANNING_FROZEN = (
    "encoder",
    "temporal",
    "distribution",
    "predictor",
    "decoder.stem",
    "decoder.skip0",
    "decoder.layer1",
    "decoder.layer2",
    "decoder.layer3",
    "decoder.up1",
    "decoder.up2",
    "decoder.up3",
)
PLANNING_FROZEN_OVERRIDE = f"optim.freeze.planning=[{','.join(PLANNING_FROZEN)}]"

MIN_CHUNK_S = 1.0  # a chunk shorter than this is not started (the trainer always does one step)
MIN_STAGE_S = 5.0  # the least budget a stage gets


@dataclass(frozen=True)
class RunFolders:
    """Where the steps write under one folder: world/ (+ world.json, its spec), cache/, runs/<stage>/, eval/."""

    root: Path

    @property
    def world(self) -> Path:
        return self.root / "world"

    @property
    def world_spec(self) -> Path:
        return self.root / "world.json"

    @property
    def cache(self) -> Path:
        return self.root / "cache"

    @property
    def runs(self) -> Path:
        return self.root / "runs"

    @property
    def eval(self) -> Path:
        return self.root / "eval"


def stage_checkpoint(runs: Path, stage: str) -> Path:
    """The last checkpoint of ``stage`` trained into ``runs``/<stage>."""
    from stp3.checkpoint import CHECKPOINT_NAME

    return Path(runs) / stage / "checkpoints" / CHECKPOINT_NAME


def write_json(path: Path, obj) -> None:
    """``obj`` as strict JSON (non-finite numbers as null), atomically."""
    from stp3.files import atomic_write
    from stp3.metrics import json_safe

    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(json_safe(obj), indent=1, allow_nan=False) + "\n")


# ---------------------------------------------------------------------------------------------------- world
def world_recipe(preset: str, overrides: Optional[dict] = None) -> tuple[dict, Optional[tuple[str, float]]]:
    """(generate_world arguments, recovery data) of synth preset ``preset``: a recovery preset
    (presets.RECOVERY_PRESETS, e.g. ``recovery``) is its base preset's arguments and (kind, share of the train
    scenes), as ``stp3 synth --preset`` makes it; any other preset has no recovery data (None)."""
    from data_tools.synthetic.presets import RECOVERY_PRESETS, preset_kwargs

    base, kind, share = RECOVERY_PRESETS.get(preset, (preset, None, 0.0))
    return preset_kwargs(base, **(overrides or {})), ((kind, share) if kind else None)


def world_spec(preset: str, seed: int, overrides: Optional[dict] = None, town: Optional[str] = None) -> dict:
    """What a world is made from: the preset's generate_world arguments, the seed, the town and the recovery data
    (the keys only when a town is named / the preset has recovery data, so that spec files written before
    either existed still match)."""
    kw, recovery = world_recipe(preset, overrides)
    return {
        "preset": preset,
        "seed": seed,
        **({"town": town} if town else {}),
        **({"recovery": recovery[0], "recovery_fraction": recovery[1]} if recovery else {}),
        **{k: (list(v) if isinstance(v, tuple) else v) for k, v in kw.items()},
    }


def build_world(
    root: Path,
    preset: str,
    seed: int,
    overrides: Optional[dict] = None,
    town: Optional[str] = None,
    spec_path: Optional[Path] = None,
    on_generate: Optional[Callable[[dict], None]] = None,
    on_reuse: Optional[Callable[[], None]] = None,
) -> dict:
    """The world of synth preset ``preset`` (its arguments replaced by ``overrides``) at ``root``, in ``town``
    (None: the seed's own layout), generated unless ``root`` already holds it; a recovery preset (``recovery``)
    with its share of the train scenes perturbed (data_tools.closed_loop.collect.generate_perturbed_world, as
    ``stp3 synth --preset recovery``). Returns its spec (``world_spec``).

    Without ``spec_path`` a world whose version folder exists is reused as it is. With it, the spec is written
    there after generating, and a world is reused only when that file exists and matches: other settings, or a
    ``root`` without the file (not ours, or a run killed between the two), are a UserError. ``on_generate(kw)``
    is called before generating with the generate_world arguments, ``on_reuse()`` when a world is reused."""
    from data_tools.synthetic import generate_world

    root = Path(root)
    kw, recovery = world_recipe(preset, overrides)
    spec = world_spec(preset, seed, overrides, town)
    have = (root / kw["version"]).is_dir()
    if spec_path is None:
        reuse = have
    else:
        spec_path = Path(spec_path)
        reuse = spec_path.is_file() and have
        if reuse:
            old = json.loads(spec_path.read_text())
            if old != spec:
                raise UserError(
                    f"{spec_path.parent} holds a world made with other settings ({spec_path}: preset "
                    f"{old.get('preset')}, {old.get('n_scenes')} scenes, seed {old.get('seed')}, town "
                    f"{old.get('town') or 'of the seed'}); use another --out"
                )
        elif root.exists():
            raise UserError(f"{root} exists but {spec_path} does not: remove {root} or use another --out")
    if reuse:
        if on_reuse:
            on_reuse()
        return spec
    if on_generate:
        on_generate(kw)
    if recovery is not None:
        # the only kind of recovery data a preset has: perturbed drives (written beside root, then renamed)
        from data_tools.closed_loop.collect import generate_perturbed_world

        generate_perturbed_world(root, recovery[1], seed=seed, town=town, **kw)
    else:
        generate_world(root, seed=seed, town=town, **kw)  # writes <root>.tmp-synth and renames it at the end
    if spec_path is not None:
        write_json(spec_path, spec)
    return spec


# ---------------------------------------------------------------------------------------------------- cache
def cache_options(world_root: Path, version: str, cache: Path):
    """The preprocess options of the pipeline's cache: the train and val splits of the world, images cached."""
    from data_tools.preprocess import PreprocessOptions

    return PreprocessOptions(
        dataroot=str(world_root),
        version=version,
        out=str(cache),
        splits=("train", "val"),
        cache_images=True,
        progress=False,
    )


def build_cache(cfg, options):
    """Preprocess with ``options`` (``cache_options``); complete scene files are kept. Returns the stats."""
    from data_tools import preprocess

    return preprocess.run_preprocess(cfg, options)


# ---------------------------------------------------------------------------------------------------- training
def stage_budget(shares: dict[str, float], stage: str, left_s: float) -> float:
    """Seconds that ``stage`` gets of ``left_s``, the budget still left to it and the stages after it in the order
    of ``shares``: its share over the sum of its own and the later shares, so that time an earlier stage left
    unused carries over; at least MIN_STAGE_S (the trainer always does one step)."""
    names = list(shares)
    later = names[names.index(stage) :]
    return max(left_s * shares[stage] / sum(shares[s] for s in later), MIN_STAGE_S)


def schedule(shares: dict[str, float]) -> dict[str, float]:
    """``shares`` in schedule order (stp3.stages): the order that "later stages" means; stages without a share
    are left out."""
    from stp3.stages import STAGES

    return {s: shares[s] for s in STAGES if s in shares}


@dataclass(frozen=True)
class Chunk:
    """One training call about to start: ``seconds`` of the stage's budget, resuming its last.pt or starting
    from ``init`` (the checkpoint of the stage it is initialised from, None for none)."""

    stage: str
    seconds: float
    resume: bool
    init: Optional[Path]


def train_stages(
    cfg,
    cache: Path,
    runs: Path,
    budget_s: float,
    shares: dict[str, float],
    records: Optional[dict] = None,
    clock: str = "wall",
    chunk_s: Optional[float] = None,
    resume: bool = False,
    progress: bool = False,
    record_fields: Optional[dict] = None,
    on_chunk_start: Optional[Callable[[Chunk, dict], None]] = None,
    on_chunk_end: Optional[Callable[[str, dict, object], None]] = None,
    on_stage_end: Optional[Callable[[str, dict], None]] = None,
) -> dict[str, Path]:
    """Train the stages of ``shares`` into ``runs``/<stage> within ``budget_s`` seconds of ``clock``; returns
    {stage: its last checkpoint}.

    ``records``: {stage: progress record}, filled in place (plain data, so that the caller can save it and hand
    it back to continue): a record holds "budget_s" (fixed when the stage starts: ``stage_budget`` of the budget
    less the "train_s" of the records already there), "train_s" (the clock's seconds of its training calls),
    "wall_s", "step", "chunks", "done", and a copy of ``record_fields`` (the caller's own keys). A done stage is
    skipped. ``chunk_s``: None, one training call per stage; a number, calls of at most that many seconds (inf:
    the rest of the budget) until less than MIN_CHUNK_S of it is left. ``resume``: a stage whose last.pt exists
    continues it (stp3.training's exact resume); without, such a folder is the trainer's refusal.

    Hooks: ``on_chunk_start(chunk, record)`` before each call, ``on_chunk_end(stage, record, train_result)``
    after it (the record updated), ``on_stage_end(stage, record)`` once it is done."""
    from stp3.stages import STAGES
    from stp3.training import BUDGET_CLOCKS, train

    now = BUDGET_CLOCKS[clock]
    shares = schedule(shares)
    records = {} if records is None else records
    for stage in shares:
        rec = records.get(stage)
        if rec is not None and rec["done"]:
            continue
        if rec is None:
            used = sum(r["train_s"] for r in records.values())
            rec = records[stage] = {
                "budget_s": stage_budget(shares, stage, budget_s - used),
                "train_s": 0.0,
                "wall_s": 0.0,
                **copy.deepcopy(record_fields or {}),
                "step": 0,
                "chunks": 0,
                "done": False,
            }
        init_from = STAGES[stage].init_from
        init = stage_checkpoint(runs, init_from) if init_from else None
        while rec["budget_s"] - rec["train_s"] >= MIN_CHUNK_S:
            left = rec["budget_s"] - rec["train_s"]
            cont = resume and stage_checkpoint(runs, stage).is_file()
            chunk = Chunk(stage, left if chunk_s is None else min(left, chunk_s), cont, init)
            if on_chunk_start:
                on_chunk_start(chunk, rec)
            t, c = time.time(), now()
            # the stage's learning rate factor (optim.lr_factor) is applied by train itself
            res = train(
                cache,
                cfg,
                stage,
                Path(runs) / stage,
                init=None if cont else init,
                resume=cont,
                time_budget_s=chunk.seconds,
                progress=progress,
                budget_clock=clock,
                schedule_s=rec["budget_s"],  # a timed schedule spans the stage's budget, not one chunk
            )
            rec["train_s"] += now() - c
            rec["wall_s"] = rec.get("wall_s", 0.0) + time.time() - t
            rec["step"], rec["chunks"] = int(res.step), rec["chunks"] + 1
            if on_chunk_end:
                on_chunk_end(stage, rec, res)
            if chunk_s is None:
                break
        rec["done"] = True
        if on_stage_end:
            on_stage_end(stage, rec)
    return {s: stage_checkpoint(runs, s) for s in shares}


# ---------------------------------------------------------------------------------------------------- evaluation
def final_report(
    checkpoints: dict[str, Path],
    cache: Path,
    out_dir: Path,
    split: str = "val",
    progress: bool = True,
    extra: Optional[Callable[[], dict]] = None,
):
    """The planning checkpoint of ``checkpoints`` with the ego-MLP's beside it, every protocol, on ``split`` of
    ``cache``, written to ``out_dir``/metrics.json + metrics.md. ``extra()``: top-level sections added to the
    report after the evaluation, before it is written. Returns (EvaluationReport, metrics.json's path)."""
    from stp3.evaluation import evaluate, write_report

    report = evaluate(
        checkpoints["planning"], cache, split, "all", ego_mlp=checkpoints["ego-mlp"], progress=progress
    )
    if extra is not None:
        report.extra.update(extra())
    return report, write_report(report, out_dir)
