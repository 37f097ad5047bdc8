"""A trained model over one scene -> per-frame pictures, an optional video and ``predictions.json``.

Output folder::

    frames/<scene>_<k:03d>.png   six cameras (planned trajectory drawn into the front camera) | GT BEV |
                                 predicted BEV (drivable, lanes, vehicles / pedestrians now and future, sampled,
                                 selected, refined and GT trajectories) | learned cost map (first planned step)
    <scene>.mp4                  the frames at 2 Hz (with ``video``)
    predictions.json             {"scene", "checkpoint", "stage", "frames": [{"index", "sample_token", "command",
                                 "speed", "curvature", "gt_trajectory" (T x 3), "gt_trajectory_mask",
                                 "selected_trajectory", "refined_trajectory" (T x 3, planning stage only),
                                 "metrics": {"vehicle_iou", "drivable_area_iou", "l2" (per step, m)}, "png"}]}

IoUs of a frame are in percent (NaN when the frame has neither predicted nor true pixels of the class).
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from stp3 import viz
from stp3.checkpoint import load_trained_model
from stp3.data.cache import check_manifest
from stp3.data.dataset import move_to_device
from stp3.errors import UserError, check_writable
from stp3.files import atomic_write
from stp3.metrics import dumps_strict
from stp3.stages import STAGES

log = logging.getLogger(__name__)


# a scene name as nuScenes writes them (scene-0103); it becomes part of file names, so nothing that builds a path
_SCENE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


def check_scene_name(scene: str) -> str:
    """``scene`` if it is a plain name (letters, digits, ``_.-``; no separator, no ``..``), else a UserError."""
    if not _SCENE_NAME.fullmatch(scene or "") or ".." in scene:
        raise UserError(
            f"scene name '{scene}' is not a scene name (letters, digits, '-', '_', '.'; e.g. "
            f"scene-0103); it is used in file names, so paths are refused"
        )
    return scene


def check_scene_in_cache(cache_dir: str | Path, scene: str) -> dict:
    """The manifest of ``cache_dir`` after checking that it holds ``scene`` (a UserError naming it otherwise)."""
    check_scene_name(scene)
    manifest = check_manifest(cache_dir)
    if scene not in manifest["scenes"]:
        names = sorted(manifest["scenes"])
        raise UserError(
            f"scene '{scene}' is not in the cache {cache_dir} (it has {len(names)} scenes, e.g. "
            f"{', '.join(names[:5])})"
        )
    return manifest


def scene_dataset(cache_dir: str | Path, cfg, scene: str, dataroot=None, planning: bool = True):
    """SequenceDataset restricted to the windows of one scene (whatever split holds it)."""
    from torch.utils.data import Subset

    from stp3.data.dataset import SequenceDataset

    manifest = check_scene_in_cache(cache_dir, scene)
    split = manifest["scenes"][scene]["split"]
    ds = SequenceDataset(cache_dir, cfg, split, planning=planning, dataroot=dataroot)
    names = [r.attrs["scene_name"] for r in ds.scenes]
    idx = [k for k, (si, _) in enumerate(ds.windows) if names[si] == scene]
    if not idx:
        raise UserError(
            f"scene '{scene}' has no complete window of {ds.S} frames (too short for this config)"
        )
    return Subset(ds, idx), ds


def _iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """pred, gt: (X, Y) bool -> IoU in % (NaN when both are empty)."""
    union = np.logical_or(pred, gt).sum()
    return float(100.0 * np.logical_and(pred, gt).sum() / union) if union else float("nan")


def frame_picture(batch: dict, out: dict, b: int, cfg, n_sampled: int = 60) -> np.ndarray:
    """Compose the picture of sample ``b`` of a batch (shapes: stp3/data/dataset.py, stp3/models/stp3.py).

    Returns RGB uint8 (H, W, 3): camera mosaic | GT BEV | predicted BEV | cost map, over a legend strip.
    """
    R = cfg.time.receptive_field
    xb, yb = cfg.bev.x_bound, cfg.bev.y_bound
    ego = (cfg.ego.length, cfg.ego.width, cfg.ego.rear_axle_to_center)
    layers = cfg.data.hdmap_layers
    traj_pred = out.get("refined_trajectory")
    imgs = batch["image"][b, R - 1].cpu().numpy()  # (N, 3, H, W)
    K = batch["intrinsics"][b, R - 1].cpu().numpy()
    E = batch["extrinsics"][b, R - 1].cpu().numpy()
    cams = []
    for n, name in enumerate(cfg.image.cameras):
        img = np.ascontiguousarray(imgs[n].transpose(1, 2, 0))  # batch images are uint8 RGB (3, H, W)
        if name == cfg.planning.front_camera:
            img = viz.draw_trajectory_on_camera(
                img, batch["gt_trajectory"][b].cpu().numpy(), K[n], E[n], viz.COLORS["gt"]
            )
            if traj_pred is not None:
                img = viz.draw_trajectory_on_camera(img, traj_pred[b].detach().cpu().numpy(), K[n], E[n])
        cams.append(img)
    mosaic = viz.camera_grid(cams, cfg.image.cameras)

    def layer(arr, name):
        return arr[layers.index(name)] if name in layers else None

    gt_map = batch["hdmap"][b].cpu().numpy()
    gt_traj = batch["gt_trajectory"][b].cpu().numpy()[batch["gt_trajectory_mask"][b].cpu().numpy()]
    gt_panel = viz.render_bev(
        xb,
        yb,
        drivable=layer(gt_map, "drivable_area"),
        lane=layer(gt_map, "lane_divider"),
        vehicles=batch["segmentation"][b, R - 1 :].cpu().numpy(),
        pedestrians=batch["pedestrian"][b, R - 1 :].cpu().numpy(),
        trajectories={"gt": gt_traj},
        ego_size=ego,
        title="ground truth",
    )
    hd = out["hdmap"][b].detach()
    pred_map = np.stack([(hd[2 * i + 1] > hd[2 * i]).cpu().numpy() for i in range(len(layers))])
    veh = (out["segmentation"][b, R - 1 :].detach().argmax(1) == 1).cpu().numpy()
    ped = (out["pedestrian"][b, R - 1 :].detach().argmax(1) == 1).cpu().numpy()
    trajs = {"gt": gt_traj}
    if "trajectories" in out:
        k = out["trajectories"][b].detach().cpu().numpy()
        step = max(1, len(k) // n_sampled)  # a readable subset of the sampled set
        trajs = {
            "sampled": k[::step],
            "gt": gt_traj,
            "selected": out["selected_trajectory"][b].detach().cpu().numpy(),
            "refined": out["refined_trajectory"][b].detach().cpu().numpy(),
        }
    pred_panel = viz.render_bev(
        xb,
        yb,
        drivable=layer(pred_map, "drivable_area"),
        lane=layer(pred_map, "lane_divider"),
        vehicles=veh,
        pedestrians=ped,
        trajectories=trajs,
        ego_size=ego,
        title="prediction",
    )
    panels = [gt_panel, pred_panel]
    if "costvolume" in out:
        S_out = out["costvolume"].shape[1]
        t = min(R, S_out - 1)  # first future frame (present when the stage predicts none)
        panels.append(
            viz.overlay_cost(
                out["costvolume"][b, t].detach().float().cpu().numpy(),
                title=f"learned cost t+{t - R + 1}",
                x_bound=xb,
                y_bound=yb,
                ego_size=ego,
            )
        )
    H = gt_panel.shape[0]
    top = viz.hstack_panels([viz.fit_height(mosaic, H)] + panels)
    names = [
        "drivable",
        "lane",
        "vehicle_now",
        "vehicle_future",
        "pedestrian_now",
        "pedestrian_future",
        "ego",
        "gt",
    ] + [n for n in ("sampled", "selected", "refined") if n in trajs]
    return np.concatenate([top, viz.legend(top.shape[1], names)], 0)


def frame_record(batch: dict, out: dict, b: int, cfg) -> dict:
    """The predictions.json entry of sample ``b`` (see the module docstring)."""
    R = cfg.time.receptive_field
    layers = cfg.data.hdmap_layers
    veh_pred = (out["segmentation"][b, R - 1].detach().argmax(0) == 1).cpu().numpy()
    metrics = {"vehicle_iou": _iou(veh_pred, batch["segmentation"][b, R - 1].cpu().numpy() > 0)}
    if "drivable_area" in layers:
        i = layers.index("drivable_area")
        hd = out["hdmap"][b].detach()
        metrics["drivable_area_iou"] = _iou(
            (hd[2 * i + 1] > hd[2 * i]).cpu().numpy(), batch["hdmap"][b, i].cpu().numpy() > 0
        )
    gt = batch["gt_trajectory"][b].cpu()
    mask = batch["gt_trajectory_mask"][b].cpu()
    rec = {
        "sample_token": batch["sample_token"][b],
        "command": int(batch["command"][b]),
        "speed": float(batch["speed"][b]),
        "curvature": float(batch["curvature"][b]),
        "gt_trajectory": gt.tolist(),
        "gt_trajectory_mask": mask.tolist(),
    }
    if "refined_trajectory" in out:
        ref = out["refined_trajectory"][b].detach().float().cpu()
        rec["selected_trajectory"] = out["selected_trajectory"][b].detach().float().cpu().tolist()
        rec["refined_trajectory"] = ref.tolist()
        l2 = torch.linalg.norm(ref[:, :2] - gt[:, :2], dim=-1)
        metrics["l2"] = [float(v) if m else None for v, m in zip(l2, mask)]
    rec["metrics"] = metrics
    return rec


@torch.no_grad()
def predict_scene(
    checkpoint: str | Path,
    cache_dir: str | Path,
    scene: str,
    out_dir: str | Path,
    video: bool = False,
    dataroot: Optional[str | Path] = None,
    device: Optional[str] = None,
    progress: bool = True,
) -> dict:
    """Run a checkpoint over every complete window of ``scene`` and write the outputs described above.

    Returns the predictions.json content (plus "video" when written)."""
    from tqdm.auto import tqdm

    from stp3.data.dataset import make_dataloader

    # every input is checked before anything is created: the scene (its name builds file names), the checkpoint,
    # the windows of the scene
    check_scene_in_cache(cache_dir, scene)
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    model, cfg, ckpt = load_trained_model(checkpoint, dev)
    stage = ckpt.get("stage")
    if stage in STAGES and not STAGES[stage].network:  # a baseline (the ego-status MLP)
        raise UserError(f"{checkpoint} is a '{stage}' baseline checkpoint; predict needs an ST-P3 checkpoint")
    subset, _ = scene_dataset(cache_dir, cfg, scene, dataroot=dataroot, planning=True)
    out_dir = check_writable(out_dir)
    frames_dir = check_writable(out_dir / "frames")
    loader = make_dataloader(subset, cfg, shuffle=False, device=dev)
    records, pngs = [], []
    for batch in tqdm(loader, desc=f"predict {scene}", disable=not progress):
        batch = move_to_device(batch, dev)
        out = model(batch)
        for b in range(len(batch["sample_token"])):
            k = len(records)
            png = viz.save_png(frame_picture(batch, out, b, cfg), frames_dir / f"{scene}_{k:03d}.png")
            rec = {"index": k} | frame_record(batch, out, b, cfg) | {"png": str(png.relative_to(out_dir))}
            records.append(rec)
            pngs.append(png)
    result = {
        "scene": scene,
        "checkpoint": str(checkpoint),
        "stage": stage,
        "step": int(ckpt.get("step", 0)),
        "frames": records,
    }
    if video:
        result["video"] = str(
            viz.write_video(pngs, out_dir / f"{scene}.mp4", fps=1.0 / cfg.time.dt).relative_to(out_dir)
        )
    with atomic_write(out_dir / "predictions.json") as tmp:
        tmp.write_text(dumps_strict(result, indent=1))  # strict JSON: non-finite numbers as null
    log.info("wrote %d frames of %s to %s", len(records), scene, out_dir)
    return result
