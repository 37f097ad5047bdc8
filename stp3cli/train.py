"""`stp3 train`: one stage of ST-P3 (or the ego-status MLP) from a cache into a run folder."""

from __future__ import annotations

import logging

import click

from stp3.stages import STAGE_NAMES, STAGES
from stp3cli.common import config_options, resolve_config


@click.command("train")
@click.option(
    "--cache",
    "cache_dir",
    required=True,
    multiple=True,
    type=click.Path(),
    help="Cache folder (stp3 preprocess); repeat it to train on several side by side, e.g. a world's cache and "
    "the cache of drives recorded in it (stp3 drive --collect).",
)
@config_options
@click.option(
    "--stage",
    type=click.Choice(STAGE_NAMES),
    required=True,
    help="Training stage, in schedule order: " + "; ".join(f"{s.name}: {s.help}" for s in STAGES.values()),
)
@click.option("--out", "out_dir", required=True, type=click.Path(), help="Run folder (checkpoints, logs).")
@click.option(
    "--init",
    "init",
    type=click.Path(),
    default=None,
    help="Initialise from a checkpoint of an earlier stage (matching tensors only).",
)
@click.option("--resume", is_flag=True, help="Continue OUT/checkpoints/last.pt exactly.")
@click.option("--max-steps", type=int, default=None, help="Stop after N steps (overrides optim.max_steps).")
@click.option(
    "--device", type=click.Choice(["cpu", "cuda"]), default=None, help="Default: CUDA when available."
)
@click.option(
    "--dataroot", type=click.Path(), default=None, help="nuScenes dataroot when images are not cached."
)
@click.option("--time-budget", type=float, default=None, help="Stop (and save) after this many seconds.")
@click.option("--no-progress", is_flag=True, help="No tqdm bar.")
def train(
    cache_dir,
    config_name,
    overrides,
    stage,
    out_dir,
    init,
    resume,
    max_steps,
    device,
    dataroot,
    time_budget,
    no_progress,
):
    """Train a stage: Adam, gradient clipping, mixed precision (optim.precision: fp16 / bf16 on CUDA, bf16 on
    the CPU), DDP under torchrun (rank 0 logs and saves).

    Multi-GPU / multi-process: torchrun --nproc_per_node=G -m stp3cli train ...
    """
    from stp3.training import train as run_training

    logging.getLogger("stp3").setLevel(logging.INFO)
    cfg = resolve_config(config_name, overrides)
    result = run_training(
        list(cache_dir) if len(cache_dir) > 1 else cache_dir[0],
        cfg,
        stage,
        out_dir,
        init=init,
        resume=resume,
        max_steps=max_steps,
        device=device,
        progress=not no_progress,
        dataroot=dataroot,
        time_budget_s=time_budget,
    )
    import os

    if int(os.environ.get("RANK", "0")) == 0:
        last = next((x for x in reversed(result.losses) if x == x), float("nan"))
        click.echo(
            f"{stage}: {result.step} steps in {result.seconds:.0f} s, last loss {last:.4f}, "
            f"{result.nan_skipped} skipped; checkpoint {result.checkpoint}"
        )
