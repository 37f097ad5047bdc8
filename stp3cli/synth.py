"""`stp3 synth`: generate a synthetic world as a nuScenes dataroot."""

from __future__ import annotations

from pathlib import Path

import click

from stp3.errors import UserError


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--image-size {text!r} is not WIDTHxHEIGHT, e.g. 1600x900") from None
    return w, h


@click.command("synth")
@click.option(
    "--out",
    required=True,
    type=click.Path(path_type=Path),
    help="Output dataroot (must not exist or be empty).",
)
@click.option(
    "--preset",
    type=click.Choice(["benchmark", "demo", "recovery"]),
    default=None,
    help="A named world (data_tools/synthetic/presets.py): benchmark = 50 v1.0-trainval scenes x 40 "
    "samples with the event scenarios (320 val windows); demo = the make-demo size; recovery = the benchmark "
    "world with --recovery perturb --recovery-fraction 0.5 (its val scenes the benchmark's own). Options "
    "given explicitly override the preset's values.",
)
@click.option(
    "--version",
    default="v1.0-mini",
    show_default=True,
    help="v1.0-mini (at most 10 scenes) or v1.0-trainval.",
)
@click.option("--scenes", default=4, show_default=True, type=int, help="Number of scenes.")
@click.option(
    "--samples-per-scene", default=16, show_default=True, type=int, help="Keyframes (2 Hz) per scene."
)
@click.option("--image-size", default="1600x900", show_default=True, help="Camera image WIDTHxHEIGHT.")
@click.option("--seed", default=0, show_default=True, type=int, help="Random seed (same seed, same bytes).")
@click.option(
    "--lidar-sweeps",
    default=0,
    show_default=True,
    type=int,
    help="Intermediate LIDAR_TOP sweeps per keyframe interval.",
)
@click.option(
    "--scenario",
    "scenarios",
    multiple=True,
    help="Force scene k's scenario (repeat, in scene order): straight, left_turn, right_turn, random, "
    "lead_brake, ped_crossing, cut_in, intersection_yield, intersection_left, intersection_right.",
)
@click.option(
    "--town",
    default=None,
    help="A named town's road layout (ashford, brookfield, carrow, dunmore for training; eastleigh, fairhaven, "
    "glenmoor held out for evaluation); default: a layout drawn from --seed.",
)
@click.option(
    "--recovery",
    type=click.Choice(["none", "perturb"]),
    default="none",
    show_default=True,
    help="Recovery data (docs/closed_loop.md): perturb = in a share of the train scenes the ego is pushed off "
    "its lane, turned or slowed for 1-2 s and the expert recovers; those seconds are never planning targets.",
)
@click.option(
    "--recovery-fraction",
    default=0.5,
    show_default=True,
    type=float,
    help="Share of the train scenes perturbed (with --recovery perturb).",
)
@click.pass_context
def synth(
    ctx,
    out,
    preset,
    version,
    scenes,
    samples_per_scene,
    image_size,
    seed,
    lidar_sweeps,
    scenarios,
    town,
    recovery,
    recovery_fraction,
):
    """Generate a synthetic city drive in the nuScenes on-disk format (tables, cameras, LiDAR, maps, CAN bus)."""
    from tqdm import tqdm

    from data_tools.synthetic import generate_world
    from data_tools.synthetic.towns import check_town

    size = _parse_size(image_size)
    town = check_town(town)
    given_here = {
        k for k in ctx.params if ctx.get_parameter_source(k) == click.core.ParameterSource.COMMANDLINE
    }
    if preset is not None:
        from data_tools.synthetic.presets import RECOVERY_PRESETS, preset_kwargs

        if preset in RECOVERY_PRESETS:
            preset, kind, share = RECOVERY_PRESETS[preset]
            recovery = recovery if "recovery" in given_here else kind
            recovery_fraction = recovery_fraction if "recovery_fraction" in given_here else share

        given = {
            k
            for k in ("version", "scenes", "samples_per_scene", "image_size", "lidar_sweeps", "scenarios")
            if ctx.get_parameter_source(k) == click.core.ParameterSource.COMMANDLINE
        }
        kw = preset_kwargs(
            preset,
            version=version if "version" in given else None,
            n_scenes=scenes if "scenes" in given else None,
            samples_per_scene=samples_per_scene if "samples_per_scene" in given else None,
            image_size=size if "image_size" in given else None,
            lidar_sweeps=lidar_sweeps if "lidar_sweeps" in given else None,
            scenarios=list(scenarios) if "scenarios" in given else None,
        )
        version, scenes, samples_per_scene = kw["version"], kw["n_scenes"], kw["samples_per_scene"]
        size, lidar_sweeps, scenarios = kw["image_size"], kw["lidar_sweeps"], kw["scenarios"]
    bars = []  # created on the first progress call, so that bad arguments print only their error line

    def progress(done, total):
        if not bars:
            bars.append(tqdm(total=total, unit="sample", desc="synth", leave=False))
        bars[0].n = done
        bars[0].refresh()

    kwargs = dict(
        version=version,
        n_scenes=scenes,
        samples_per_scene=samples_per_scene,
        image_size=size,
        seed=seed,
        lidar_sweeps=lidar_sweeps,
        scenarios=list(scenarios) or None,
        town=town,
    )
    specs = None
    try:
        if recovery == "perturb":
            from data_tools.closed_loop.collect import generate_perturbed_world

            summary, specs = generate_perturbed_world(out, recovery_fraction, progress=progress, **kwargs)
        else:
            if "recovery_fraction" in given_here:
                raise UserError("--recovery-fraction needs --recovery perturb")
            summary = generate_world(out, progress=progress, **kwargs)
    finally:
        for b in bars:
            b.close()
    n_val = sum(s.split == "val" for s in summary.scenes)
    click.echo(
        f"wrote {len(summary.scenes)} scenes ({n_val} val), {summary.n_samples} samples, "
        f"{size[0]}x{size[1]} images, {lidar_sweeps} LiDAR sweeps per interval, {version}, "
        f"town {town or f'of seed {seed}'}, to {out} "
        f"in {summary.seconds:.1f} s"
    )
    if specs is not None:
        done = sum(v is not None for v in specs.values())
        rest = " (the others had no stretch where a perturbation kept clear of the traffic)"
        click.echo(
            f"recovery: {done} of {len(specs)} chosen train scenes perturbed and recovered by the expert"
            + (rest if done < len(specs) else "")
        )
