"""`stp3 demo`: synthetic world -> preprocess -> train `tiny` through every stage -> eval -> predict a val scene."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import click

from stp3.stages import STAGES

# share of the training budget per stage (perception learns the BEV that everything else builds on)
STAGE_SHARE = {"perception": 0.55, "prediction": 0.25, "planning": 0.15, "ego-mlp": 0.05}
VAL_SCENE = "scene-0103"


@click.command("demo")
@click.option("--out", "out_dir", default="demo_out", show_default=True, type=click.Path(path_type=Path))
@click.option("--minutes", default=10.0, show_default=True, help="Training budget over all stages.")
@click.option("--scenes", default=10, show_default=True, help="Synthetic scenes (v1.0-mini: 8 train, 2 val).")
@click.option("--samples-per-scene", default=20, show_default=True)
@click.option("--seed", default=0, show_default=True)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Config overrides for training.")
def demo(out_dir, minutes, scenes, samples_per_scene, seed, overrides):
    """The whole workflow on the synthetic world, bounded to about --minutes of training on the CPU."""
    from data_tools.preprocess import PreprocessOptions, run_preprocess
    from data_tools.synthetic import generate_world
    from stp3.config import load_config
    from stp3.evaluation import evaluate, format_report, write_report
    from stp3.inference import predict_scene
    from stp3.training import check_writable, train

    t0 = time.time()
    check_writable(out_dir)
    world, cache, runs = out_dir / "world", out_dir / "cache", out_dir / "runs"
    if not (world / "v1.0-mini").is_dir():
        click.echo(f"[demo] synthetic world: {scenes} scenes x {samples_per_scene} samples -> {world}")
        generate_world(world, version="v1.0-mini", n_scenes=scenes, samples_per_scene=samples_per_scene,
                       image_size=(400, 225), seed=seed)
    cfg = load_config("tiny", ["optim.epochs=1000", "logging.log_every=10", "logging.ckpt_every=200",
                               "logging.val_every=0", *overrides])
    click.echo(f"[demo] preprocess -> {cache}")
    run_preprocess(cfg, PreprocessOptions(dataroot=str(world), version="v1.0-mini", out=str(cache),
                                          splits=("train", "val"), cache_images=True, progress=False))
    if runs.exists():
        shutil.rmtree(runs)  # the demo's own previous runs
    budget = minutes * 60.0
    t_train = time.time()
    ckpt = {}
    for stage, st in STAGES.items():
        init = ckpt.get(st.init_from) if st.init_from else None
        # unused time of earlier stages carries over to later ones
        left = budget - (time.time() - t_train)
        share = STAGE_SHARE[stage] / sum(v for k, v in STAGE_SHARE.items()
                                         if list(STAGE_SHARE).index(k) >= list(STAGE_SHARE).index(stage))
        click.echo(f"[demo] train {stage} for up to {left * share:.0f} s" + (f" from {init}" if init else ""))
        # the stage's learning rate factor (optim.lr_factor) is applied by train itself
        res = train(cache, cfg, stage, runs / stage, init=init, time_budget_s=max(left * share, 5.0), progress=True)
        ckpt[stage] = res.checkpoint
        click.echo(f"[demo]   {res.step} steps in {res.seconds:.0f} s, last loss "
                   f"{next((x for x in reversed(res.losses) if x == x), float('nan')):.4f}")
    train_s = time.time() - t_train
    click.echo("[demo] evaluate on val")
    report = evaluate(ckpt["planning"], cache, "val", "all", ego_mlp=ckpt["ego-mlp"])
    report["demo"] = {"train_seconds": train_s, "total_seconds": time.time() - t0,
                      "steps": {s: int(_step(p)) for s, p in ckpt.items()}}
    write_report(report, out_dir / "eval")
    click.echo(f"[demo] predict {VAL_SCENE}")
    pred = predict_scene(ckpt["planning"], cache, VAL_SCENE, out_dir / "predict", video=True)
    click.echo("")
    click.echo(format_report(report))
    click.echo("")
    click.echo(f"training {train_s / 60:.1f} min, total {(time.time() - t0) / 60:.1f} min; steps "
               + ", ".join(f"{s} {n}" for s, n in report["demo"]["steps"].items()))
    click.echo(f"metrics: {out_dir / 'eval' / 'metrics.json'}")
    click.echo(f"pictures: {out_dir / 'predict' / 'frames'} ({len(pred['frames'])} PNG), video "
               f"{out_dir / 'predict' / pred['video']}, loss curves {runs}/<stage>/loss_curve.png")


def _step(path) -> int:
    from stp3.checkpoint import load_checkpoint

    return load_checkpoint(path)["step"]
