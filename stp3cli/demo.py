"""`stp3 demo`: synthetic world -> preprocess -> train `tiny` through every stage -> eval -> predict a val scene."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import click

from data_tools.pipeline import RunFolders, stage_budget  # noqa: F401  (the rule BUDGET_SHARES is applied by)
from data_tools.synthetic.presets import PRESETS
from stp3.errors import UserError
from stp3.stages import STAGES

DEMO_WORLD = PRESETS["demo"]  # the world's size and scene names (v1.0-trainval: v1.0-mini has only 10 scenes)
VERSION = DEMO_WORLD["version"]
# written by the demo into --out: lists what it wrote there, so that a rerun replaces only that
MARKER = ".stp3-demo.json"
TOP = ("world", "cache", "runs", "eval", "predict")  # what the demo writes into --out
# split of the training budget over the stages (perception learns the BEV that everything else builds on, and
# the vehicles are what ten minutes learn last: 8.6 % vehicle IoU after 680 steps, 26.1 % after 1,360 on the
# demo world, docs/learning.md); benchmarks/learning.py has its own (LEARNING_SHARES)
BUDGET_SHARES = {"perception": 0.70, "prediction": 0.17, "planning": 0.10, "ego-mlp": 0.03}
# a short run learns faster at 3x tiny's rate (vehicle IoU 14.7 against 8.6 % after 680 perception steps; 5x gave
# 14.5): tiny's own rate stays that of the hour-long runs it was measured with. The prediction stage keeps tiny's
# rate (a third of the demo's): at 3x its first hundred steps unlearn the present's vehicles (one A/B from the
# same perception checkpoint: vehicle IoU 12.1 against 20.5, future IoU 3.3 against 5.9, docs/learning.md)
DEMO_LR = ("optim.lr=3e-3", "optim.lr_factor.prediction=0.3333333333")


def demo_val_scene(n_scenes: int) -> str:
    """The val scene whose pictures the demo draws: the first val scene of a world of ``n_scenes`` scenes."""
    from data_tools.synthetic import scene_names

    val = [name for name, split in scene_names(VERSION, n_scenes) if split == "val"]
    if not val:
        raise UserError(
            f"--scenes {n_scenes}: a world of fewer than 2 scenes has no val scene to evaluate on"
        )
    return val[0]


def _own_entries() -> list[str]:
    return list(TOP) + [f"runs/{s}" for s in STAGES]


def claim_folder(out_dir: Path, overwrite: bool, cache_hash: str) -> None:
    """Check that the demo may write into ``out_dir``, remove its own earlier stage runs, write the marker.

    Refused (UserError, before anything is removed): a non-empty folder without the demo's marker, unless
    ``overwrite``; an entry the demo must write into (``TOP``, ``runs/<stage>``) that an earlier demo run did not
    write (never, whatever the flag); other entries in ``runs/`` (other runs) unless ``overwrite``, and then they
    stay; scene files in ``cache/`` of another config hash than ``cache_hash`` unless ``overwrite``. Only the
    ``runs/<stage>`` folders an earlier demo run wrote are removed; user files are never touched.
    """
    from stp3.data import cache as cache_mod

    marker = out_dir / MARKER
    own: set[str] = set()
    if marker.is_file():
        try:
            data = json.loads(marker.read_text())
            own = set(data["wrote"]) if data.get("tool") == "stp3 demo" else set()
        except (ValueError, KeyError, TypeError):
            raise UserError(
                f"{marker} is not a stp3 demo marker (unreadable); choose another --out"
            ) from None
    others = sorted(p.name for p in out_dir.iterdir() if p.name != MARKER) if out_dir.is_dir() else []
    if others and not marker.is_file() and not overwrite:
        raise UserError(
            f"{out_dir} is not empty ({len(others)} entries, e.g. {others[0]}) and was not made by "
            f"stp3 demo; choose another --out, or pass --overwrite to write the demo's "
            f"{', '.join(TOP)} beside them (nothing of yours is removed)"
        )
    for rel in _own_entries():
        if (out_dir / rel).exists() and rel not in own:
            raise UserError(
                f"{out_dir / rel} exists and was not written by stp3 demo; the demo would have to "
                f"replace it: move it away or choose another --out"
            )
    runs = out_dir / "runs"
    foreign_runs = (
        sorted(p.name for p in runs.iterdir() if f"runs/{p.name}" not in own) if runs.is_dir() else []
    )
    if foreign_runs and not overwrite:
        raise UserError(
            f"{runs} holds runs that stp3 demo did not write ({', '.join(foreign_runs[:3])}); choose "
            f"another --out, or pass --overwrite to replace only the demo's own runs (yours stay)"
        )
    cache_dir = out_dir / "cache"
    if cache_dir.is_dir() and not overwrite:
        other = []
        for f in sorted(cache_dir.glob("*.h5")):
            try:
                h = cache_mod.read_attrs(f).get("config_hash")
            except UserError:  # unreadable: preprocess redoes it like a partial file
                continue
            if h != cache_hash:
                other.append(f.name)
        if other:
            raise UserError(
                f"{cache_dir} holds scene files made with another config ({len(other)}, e.g. "
                f"{other[0]}); pass --overwrite to redo them with this config, or choose another --out"
            )
    out_dir.mkdir(parents=True, exist_ok=True)
    from stp3.files import atomic_write

    with atomic_write(
        marker
    ) as tmp:  # claimed before anything is written, so that a killed run is still ours
        tmp.write_text(
            json.dumps({"tool": "stp3 demo", "wrote": sorted(own | set(_own_entries()))}, indent=1)
        )
    for s in STAGES:  # the demo's own previous runs (train refuses a folder that holds a run)
        d = runs / s
        if f"runs/{s}" not in own:
            continue
        if d.is_symlink():
            d.unlink()  # the link, never what it points to
        elif d.is_dir():
            shutil.rmtree(d)


@click.command("demo")
@click.option("--out", "out_dir", default="demo_out", show_default=True, type=click.Path(path_type=Path))
@click.option("--minutes", default=10.0, show_default=True, help="Training budget over all stages.")
@click.option(
    "--scenes",
    default=DEMO_WORLD["n_scenes"],
    show_default=True,
    help="Synthetic scenes (v1.0-trainval names; a fifth are val).",
)
@click.option(
    "--samples-per-scene",
    default=DEMO_WORLD["samples_per_scene"],
    show_default=True,
    help="At least 16 (the event scenarios).",
)
@click.option("--seed", default=0, show_default=True)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Config overrides for training.")
@click.option(
    "--overwrite",
    is_flag=True,
    help="Write into a non-empty --out that holds other files or runs (they stay), or redo a cache of "
    "another config in --out/cache. Only what a demo run wrote is ever removed.",
)
def demo(out_dir, minutes, scenes, samples_per_scene, seed, overrides, overwrite):
    """The whole workflow on the synthetic world, bounded to about --minutes of training on the CPU."""
    import data_tools.preprocess as prep
    from data_tools import pipeline
    from stp3.config import load_config
    from stp3.evaluation import format_report
    from stp3.inference import predict_scene
    from stp3.training import check_writable

    t0 = time.time()
    val_scene = demo_val_scene(scenes)  # a world without val scenes is refused before anything is written
    cfg = load_config(
        "tiny",
        [
            "optim.epochs=1000",
            "logging.log_every=10",
            "logging.ckpt_every=200",
            "logging.val_every=0",
            *DEMO_LR,
            pipeline.PLANNING_FROZEN_OVERRIDE,  # the planning stage keeps the learned BEV (pipeline.py says why)
            *overrides,
        ],
    )
    folders = RunFolders(out_dir)
    world, cache, runs = folders.world, folders.cache, folders.runs
    popts = pipeline.cache_options(world, VERSION, cache)
    claim_folder(out_dir, overwrite, prep.cache_config_hash(prep.effective_config(cfg, popts), VERSION))
    check_writable(out_dir)
    # the demo preset's event scenes (its val scenes too), so that the val split tells planners apart
    pipeline.build_world(
        world,
        "demo",
        seed,
        {"n_scenes": scenes, "samples_per_scene": samples_per_scene},
        on_generate=lambda kw: click.echo(
            f"[demo] synthetic world: {scenes} scenes x {samples_per_scene} samples -> {world}"
        ),
    )
    click.echo(f"[demo] preprocess -> {cache}")
    pipeline.build_cache(cfg, popts)

    def chunk_start(chunk, rec):
        init = chunk.init
        click.echo(
            f"[demo] train {chunk.stage} for up to {chunk.seconds:.0f} s" + (f" from {init}" if init else "")
        )

    def chunk_end(stage, rec, res):
        click.echo(
            f"[demo]   {res.step} steps in {res.seconds:.0f} s, last loss "
            f"{next((x for x in reversed(res.losses) if x == x), float('nan')):.4f}"
        )

    t_train = time.time()
    records: dict = {}
    # one training call per stage; unused time of earlier stages carries over to later ones
    ckpt = pipeline.train_stages(
        cfg,
        cache,
        runs,
        minutes * 60.0,
        BUDGET_SHARES,
        records=records,
        progress=True,
        on_chunk_start=chunk_start,
        on_chunk_end=chunk_end,
    )
    train_s = time.time() - t_train
    click.echo("[demo] evaluate on val")
    report, _ = pipeline.final_report(
        ckpt,
        cache,
        folders.eval,
        extra=lambda: {
            "demo": {
                "train_seconds": train_s,
                "total_seconds": time.time() - t0,
                "steps": {s: int(r["step"]) for s, r in records.items()},
            }
        },
    )
    click.echo(f"[demo] predict {val_scene}")
    pred = predict_scene(ckpt["planning"], cache, val_scene, out_dir / "predict", video=True)
    click.echo("")
    click.echo(format_report(report))
    click.echo("")
    click.echo(
        f"training {train_s / 60:.1f} min, total {(time.time() - t0) / 60:.1f} min; steps "
        + ", ".join(f"{s} {n}" for s, n in report.extra["demo"]["steps"].items())
    )
    click.echo(f"metrics: {out_dir / 'eval' / 'metrics.json'}")
    click.echo(
        f"pictures: {out_dir / 'predict' / 'frames'} ({len(pred['frames'])} PNG), video "
        f"{out_dir / 'predict' / pred['video']}, loss curves {runs}/<stage>/loss_curve.png"
    )
