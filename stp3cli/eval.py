"""`stp3 eval`: a checkpoint over a split -> metrics.json + a Markdown table."""

from __future__ import annotations

import click


@click.command("eval")
@click.option("--checkpoint", required=True, type=click.Path(), help="ST-P3 checkpoint (any stage).")
@click.option(
    "--cache", "cache_dir", required=True, type=click.Path(), help="Cache folder (stp3 preprocess)."
)
@click.option("--split", default="val", show_default=True, help="train | val | test | a devkit split name.")
@click.option(
    "--out",
    "out_dir",
    type=click.Path(),
    default=None,
    help="Folder for metrics.json / metrics.md (default: next to the checkpoint's run, eval_<split>).",
)
@click.option(
    "--protocol",
    type=click.Choice(["stp3", "uniad", "all"]),
    default="all",
    show_default=True,
    help="Planning protocol(s); docs/evaluation.md defines them.",
)
@click.option(
    "--ego-mlp",
    "ego_mlp",
    type=click.Path(),
    default=None,
    help="Checkpoint of `stp3 train --stage ego-mlp`, scored beside the network.",
)
@click.option(
    "--dataroot", type=click.Path(), default=None, help="nuScenes dataroot when images are not cached."
)
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default=None)
@click.option("--no-progress", is_flag=True, help="No tqdm bar.")
def eval_cmd(checkpoint, cache_dir, split, out_dir, protocol, ego_mlp, dataroot, device, no_progress):
    """Perception IoU, future IoU + PQ/SQ/RQ vs Static, planning L2 / collisions vs baselines."""
    from pathlib import Path

    from stp3.evaluation import evaluate, format_report, write_report
    from stp3.files import check_outside_inputs

    if out_dir is None:
        ck = Path(checkpoint)
        run = ck.parent.parent if ck.parent.name == "checkpoints" else ck.parent
        out_dir = run / f"eval_{split}"
    check_outside_inputs(out_dir, {"cache": cache_dir, "dataroot": dataroot})
    report = evaluate(
        checkpoint,
        cache_dir,
        split,
        protocol,
        ego_mlp=ego_mlp,
        dataroot=dataroot,
        device=device,
        progress=not no_progress,
    )
    path = write_report(report, out_dir)
    click.echo(format_report(report))
    click.echo(f"\nwrote {path}")
