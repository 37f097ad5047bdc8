"""`stp3 predict`: a checkpoint over one scene -> frame PNGs, optional MP4, predictions.json."""

from __future__ import annotations

import click


@click.command("predict")
@click.option(
    "--checkpoint", required=True, type=click.Path(), help="ST-P3 checkpoint (planning stage for plans)."
)
@click.option("--cache", "cache_dir", type=click.Path(), default=None, help="Cache folder (stp3 preprocess).")
@click.option(
    "--dataroot",
    type=click.Path(),
    default=None,
    help="nuScenes dataroot: the scene is preprocessed into a temporary cache (or images are read here).",
)
@click.option("--version", default=None, help="nuScenes version with --dataroot, e.g. v1.0-mini.")
@click.option("--scene", required=True, help="Scene name, e.g. scene-0103.")
@click.option(
    "--out", "out_dir", type=click.Path(), default=None, help="Output folder (default predict_<scene>)."
)
@click.option("--video", is_flag=True, help="Also write an MP4 of the frames.")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default=None)
@click.option("--no-progress", is_flag=True, help="No tqdm bar.")
def predict(checkpoint, cache_dir, dataroot, version, scene, out_dir, video, device, no_progress):
    """Per frame: six cameras with the plan drawn into CAM_FRONT, BEV panels, cost map; predictions.json."""
    from stp3.errors import UserError
    from stp3.files import check_outside_inputs
    from stp3.inference import check_scene_name, predict_scene

    out_dir = out_dir or f"predict_{check_scene_name(scene)}"  # never a path built from an unchecked name
    check_outside_inputs(out_dir, {"cache": cache_dir, "dataroot": dataroot})
    if cache_dir is not None:
        result = predict_scene(
            checkpoint,
            cache_dir,
            scene,
            out_dir,
            video=video,
            dataroot=dataroot,
            device=device,
            progress=not no_progress,
        )
    elif dataroot is not None:
        if version is None:
            raise UserError("--dataroot needs --version (e.g. v1.0-mini)")
        import tempfile

        from data_tools.preprocess import preprocess_one_scene
        from stp3.checkpoint import checkpoint_config, load_checkpoint

        cfg = checkpoint_config(load_checkpoint(checkpoint), checkpoint)
        with tempfile.TemporaryDirectory(prefix="stp3_predict_") as tmp:
            preprocess_one_scene(cfg, dataroot, version, scene, tmp)
            result = predict_scene(
                checkpoint,
                tmp,
                scene,
                out_dir,
                video=video,
                dataroot=dataroot,
                device=device,
                progress=not no_progress,
            )
    else:
        raise UserError("pass --cache CACHE or --dataroot D --version V")
    click.echo(
        f"{scene}: {len(result['frames'])} frames -> {out_dir}/frames"
        + (f", video {out_dir}/{result['video']}" if result.get("video") else "")
        + f", {out_dir}/predictions.json"
    )
