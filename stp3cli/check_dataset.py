"""`stp3 check-dataset`: what a nuScenes dataroot has and lacks, checked with the devkit."""

from __future__ import annotations

from pathlib import Path

import click

from stp3.errors import UserError


@click.command("check-dataset")
@click.option("--dataroot", required=True, type=click.Path(path_type=Path), help="nuScenes dataroot.")
@click.option("--version", default="v1.0-trainval", show_default=True, help="Table version, e.g. v1.0-mini.")
@click.option("--verify-images", is_flag=True, help="Also decode every JPEG (slow on the full dataset).")
def check_dataset(dataroot, version, verify_images):
    """Load a dataset with the nuScenes devkit and report tables, images, LiDAR, map expansion and CAN bus."""
    from data_tools.check import check_dataset as run_check

    report = run_check(dataroot, version, verify_images=verify_images)
    for line in report.lines():
        click.echo(line)
    if not report.ok:
        more = f" (+{len(report.problems) - 1} more problems above)" if len(report.problems) > 1 else ""
        for p in report.problems[1:]:
            click.echo(f"problem    {p}")
        raise UserError(f"dataset {dataroot} ({version}) is incomplete: {report.problems[0]}{more}")
    click.echo("OK")
