"""`stp3 import-checkpoint`: a checkpoint of the official ST-P3 (OpenDriveLab/ST-P3) -> a checkpoint of ours."""

from __future__ import annotations

import click


@click.command("import-checkpoint")
@click.option(
    "--official",
    "official",
    required=True,
    type=click.Path(),
    help="Lightning .ckpt of OpenDriveLab/ST-P3 (read without running pickled code).",
)
@click.option(
    "--out", "out", required=True, type=click.Path(), help="Checkpoint to write (stp3 eval / predict)."
)
@click.option(
    "--config",
    "config_name",
    default="paper-reference",
    show_default=True,
    help="Preset (or YAML file) the reference's settings are translated onto.",
)
@click.option("--force", is_flag=True, help="Replace --out if it exists (after the import has succeeded).")
def import_checkpoint(official, out, config_name, force):
    """Translate the reference's config and tensors into this toolkit's checkpoint format."""
    from stp3.compat.official import import_checkpoint as run

    summary = run(official, out, config_name, force=force)
    click.echo(
        f"wrote {summary['out']}: stage {summary['stage']}, {summary['n_tensors']} tensors, "
        f"config {summary['preset']} + the reference's settings"
    )
    if summary["ignored_keys"]:
        click.echo(
            f"reference settings of its training run only, not translated: "
            f"{', '.join(summary['ignored_keys'])}"
        )
