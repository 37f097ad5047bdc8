"""`stp3 preprocess`: nuScenes dataroot -> HDF5 cache (data_tools.preprocess); `--check CACHE` validates one."""

from __future__ import annotations

import click

from stp3.errors import UserError
from stp3cli.common import config_options, resolve_config


@click.command("preprocess")
@click.option("--dataroot", type=click.Path(file_okay=False), help="nuScenes dataroot.")
@click.option(
    "--version", "version", default="v1.0-trainval", show_default=True, help="v1.0-trainval, v1.0-mini, ..."
)
@click.option("--out", type=click.Path(file_okay=False), help="Cache folder to write.")
@click.option("--splits", default="train,val", show_default=True, help="Comma-separated split names.")
@click.option("--workers", default=0, show_default=True, type=int, help="Worker processes (0: this process).")
@click.option("--shard", default="0/1", show_default=True, help="k/n: scenes k, k+n, ... (0 <= k < n).")
@click.option("--sweeps", default=None, type=int, help="LiDAR sweeps for pseudo-depth [config depth.sweeps].")
@click.option(
    "--cache-images/--no-cache-images",
    default=None,
    help="Store resized + cropped JPEGs at image.final_dim [config data.cache_images].",
)
@click.option(
    "--check",
    "check_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Validate an existing cache instead of writing one (every dataset read, every cached JPEG decoded).",
)
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@config_options
def preprocess(
    dataroot,
    version,
    out,
    splits,
    workers,
    shard,
    sweeps,
    cache_images,
    check_dir,
    no_progress,
    config_name,
    overrides,
):
    """Compute BEV labels, HD-map layers, ego motion, calibration and pseudo-depth once, into CACHE."""
    from data_tools import preprocess as pp

    if check_dir is not None:
        results = pp.check(check_dir)
        for r in results:
            status = "ok" if r.ok else "FAIL"
            click.echo(
                f"{status:4s} {r.scene_file}  samples={r.n_samples}"
                + ("" if r.ok else "  " + "; ".join(r.problems))
            )
        bad = sum(not r.ok for r in results)
        click.echo(f"{len(results) - bad}/{len(results)} files ok")
        if bad:
            raise UserError(f"{bad} cache file(s) failed the check; rerun stp3 preprocess to redo them")
        return
    if not dataroot or not out:
        raise UserError("stp3 preprocess needs --dataroot and --out (or --check CACHE)")
    if workers < 0:
        raise UserError(f"--workers must be >= 0, got {workers}")
    cfg = resolve_config(config_name, overrides)
    opts = pp.PreprocessOptions(
        dataroot=dataroot,
        version=version,
        out=out,
        splits=tuple(s.strip() for s in splits.split(",") if s.strip()),
        workers=workers,
        shard=pp.parse_shard(shard),
        sweeps=sweeps,
        cache_images=cache_images,
        progress=not no_progress,
    )
    s = pp.run_preprocess(cfg, opts)
    click.echo(
        f"scenes: {s.scenes_done} written, {s.scenes_skipped_complete} already complete, of {s.scenes_total}; "
        f"samples: {s.samples} ({s.samples_skipped} skipped, see manifest.json); {s.seconds:.1f} s, "
        f"{s.samples_per_s:.2f} samples/s; {s.bytes_on_disk / 2**20:.1f} MiB on disk; "
        f"speed from {s.speed_sources or '-'}"
    )
