"""`stp3 drive`: closed-loop evaluation in the synthetic world, scored like the CARLA leaderboard."""

from __future__ import annotations

import click

from stp3cli.synth import _parse_size


@click.command("drive")
@click.option(
    "--world",
    required=True,
    help="synthetic[:SEED[:TOWN]] (e.g. synthetic:0:eastleigh, a held-out town) or a dataroot written by stp3 synth.",
)
@click.option(
    "--checkpoint",
    default=None,
    help="Checkpoint of the planning stage (--agent model) or of the ego-mlp stage (--agent ego-mlp).",
)
@click.option("--routes", default=4, show_default=True, type=int, help="Number of routes.")
@click.option("--out", default="drive_out", show_default=True, help="Output folder (a rerun resumes it).")
@click.option(
    "--agent",
    default="model",
    show_default=True,
    help="Who drives: model, constant-velocity, constant-motion (speed and yaw rate kept), ego-mlp or expert.",
)
@click.option(
    "--video", is_flag=True, help="Write an MP4 per route (BEV + front camera) and its middle frame."
)
@click.option("--workers", default=1, show_default=True, type=int, help="Routes run in parallel processes.")
@click.option("--seed", default=0, show_default=True, type=int, help="Route seed (same seed, same routes).")
@click.option("--reactive", is_flag=True, help="Vehicles follow IDM on their lane w.r.t. the ego.")
@click.option("--seconds", default=20.0, show_default=True, type=float, help="Expert driving time per route.")
@click.option(
    "--image-size",
    default=None,
    help="Camera WIDTHxHEIGHT for synthetic[:SEED] (default 400x225; a dataroot's own size otherwise).",
)
@click.option(
    "--config",
    "config_name",
    default=None,
    help="Config preset / YAML; must agree with the "
    "checkpoint's (default: the checkpoint's own, tiny for checkpoint-free agents).",
)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Config override (repeatable).")
@click.option("--device", default="cpu", show_default=True, help="Torch device for the network.")
@click.option(
    "--step-limit",
    default=None,
    type=int,
    help="End each route after this many 2 Hz steps (a quick look; the scores then cover a partial route).",
)
@click.option(
    "--collect",
    default=None,
    type=click.Path(),
    help="Recovery data (DAgger): every 2-4 s the expert takes over for the planning horizon plus the receptive "
    "field, then the agent resumes; the drives are written as a nuScenes v1.0-trainval dataroot at this new "
    "folder (for stp3 preprocess; train on it beside the world's cache: stp3 train --cache A --cache B).",
)
def drive(
    world,
    checkpoint,
    routes,
    out,
    agent,
    video,
    workers,
    seed,
    reactive,
    seconds,
    image_size,
    config_name,
    overrides,
    device,
    step_limit,
    collect,
):
    """Drive N routes of the synthetic world in closed loop; print the score table and write results.json."""
    from pathlib import Path

    from data_tools.closed_loop.runner import DriveOptions, run_drive
    from stp3.files import check_outside_inputs

    if Path(world).exists():  # a dataroot (synthetic[:...] names a generated world)
        check_outside_inputs(out, {"world dataroot": world})
    opts = DriveOptions(
        world=world,
        out=out,
        routes=routes,
        agent=agent,
        checkpoint=checkpoint,
        seed=seed,
        workers=workers,
        reactive=reactive,
        video=video,
        seconds=seconds,
        image_size=_parse_size(image_size) if image_size else None,
        config=config_name,
        overrides=list(overrides),
        device=device,
        step_limit=step_limit,
        collect=collect,
    )
    res = run_drive(opts)
    click.echo(res["table"])
    t = res["timing"]
    if t["routes_run"] and t["wall_s"] > 0:
        click.echo(
            f"{t['routes_run']} route(s) driven: {t['steps']} steps in {t['wall_s']:.1f} s "
            f"({t['steps'] / t['wall_s']:.2f} steps/s)"
        )
    else:
        click.echo("all routes were already finished (resumed run)")
    click.echo(f"results: {out}/results.json")
    if "collect" in res:
        c = res["collect"]
        click.echo(
            f"collected: {c['scenes']} recorded drives, a {c['version']} dataroot at {c['dataroot']} "
            f"(stp3 preprocess --dataroot {c['dataroot']} --version {c['version']} --out CACHE)"
        )
