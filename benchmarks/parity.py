"""End-to-end parity with the official ST-P3 through an imported checkpoint.

    PYTHONPATH=. .venv/bin/python benchmarks/parity.py --reference-repo DIR [--reference-deps DEPS]
        [--size small|paper] [--config paper-reference] [--seed 0] [--json FILE]

1. In a subprocess whose PYTHONPATH is DEPS:DIR (the reference's package is also called ``stp3``), the reference
   network of ``DIR/stp3/configs/nuscenes/Planning.yml`` (with the instance heads switched on, so that they are
   compared too; at --size small also smaller images, grid and candidate set) is built with random weights
   (efficientnet_pytorch's ``from_name`` instead of its ImageNet download; every BatchNorm's statistics and
   affine parameters are randomised so that none is the identity), and saved as Lightning 1.2 saves the
   reference's TrainingModule (``state_dict`` under ``model.`` with the trainer's loss weights, ``hyper_parameters``
   as the config dict, ``callbacks`` keyed by the ModelCheckpoint class).
2. That file is imported with ``stp3 import-checkpoint``'s code (stp3.compat.official.import_checkpoint).
3. Both networks get the same batch: 6 cameras, 3 frames, random uint8 images, a surround rig with jittered
   extrinsics, yaw-only egomotion with turns; and the same candidate trajectories (per command group, arcs of
   random speed and curvature), command and target point. The reference runs its own evaluate.py path
   (STP3.forward, occupancy = argmax vehicle | argmax pedestrian, Planning.forward); its per-term costs come from
   its Cost_Function's modules with the clamps of Cost_Function.forward.
4. Printed: max abs and max relative difference (max |a - b| / max |b|, b = reference) of every output, of every
   cost term on the command's candidates, whether the selected candidate is the same, and the refined trajectory.

The reference's trajectories are (right, forward) in metres (its cost.py flips x before indexing its BEV; the
LiDAR frame); ours are (forward, left): they are converted, x_ref = -y, y_ref = x. The reference keeps the
command's third of the candidates repeated three times; its selected index is compared modulo that third.
Target: relative difference <= 1e-4 in float32 on every output, identical selection. Exit status 0 when every
row meets it, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

HERE = Path(__file__).resolve()
REPO = HERE.parent.parent
TOLERANCE = 1e-4

# The reference config of each size: Planning.yml plus these overrides (yacs merge_from_list pairs).
SIZES = {
    "small": [
        "IMAGE.FINAL_DIM",
        (64, 128),
        "IMAGE.TOP_CROP",
        0,
        "LIFT.X_BOUND",
        [-16.0, 16.0, 0.5],
        "LIFT.Y_BOUND",
        [-16.0, 16.0, 0.5],
        "LIFT.D_BOUND",
        [2.0, 34.0, 1.0],
        "PLANNING.SAMPLE_NUM",
        300,
        # reduce_channel of the front features: 8 channels x (1 x 2) cells after three stride-2 blocks
        "PLANNING.GRU_STATE_SIZE",
        16,
    ],
    "paper": [],
}
# Shared by both sizes: compare the instance heads too (the released Planning.yml switches them off).
COMMON = ["INSTANCE_SEG.ENABLED", True, "INSTANCE_FLOW.ENABLED", True, "PRECISION", 32]

# reference cost term -> our cost terms (summed)
TERM_MAP = {
    "safety": ("safety",),
    "headway": ("headway",),
    "lrdivider": ("lane",),
    "rule": ("drivable",),
    "costvolume": ("learned",),
    "comfort": ("comfort",),
    "progress": ("progress",),
}
# fraction of cells above 0.5 after the reference side shifts its random heads' biases (occupied, map layers)
HEAD_FRACTIONS = {"vehicle": 0.08, "pedestrian": 0.01, "lane_divider": 0.1, "drivable_area": 0.7}
REF_LOSS_WEIGHTS = (
    "segmentation_weight",
    "pedestrian_weight",
    "hdmap_weight",
    "centerness_weight",
    "offset_weight",
    "flow_weight",
    "planning_weight",
)


# ================================================================================= reference side (subprocess)


def _reference_side(work: Path, repo: Path, size: str, seed: int) -> None:
    """Runs with the reference's ``stp3`` on sys.path: build, save the .ckpt, run the batch, save the outputs."""
    import types

    import numpy as np

    if not hasattr(np, "int"):  # the reference's encoder calls np.int (removed in numpy 1.24)
        np.int = int
    from efficientnet_pytorch import EfficientNet

    # random weights, no download: the reference's Encoder calls EfficientNet.from_pretrained(name)
    EfficientNet.from_pretrained = classmethod(lambda cls, name, **kw: cls.from_name(name))

    import argparse as ap

    from stp3.config import get_cfg
    from stp3.models.stp3 import STP3

    cfg = get_cfg(ap.Namespace(config_file=str(repo / "stp3/configs/nuscenes/Planning.yml"), opts=[]))
    cfg.merge_from_list(_yacs_pairs(SIZES[size] + COMMON))
    torch.manual_seed(seed)
    model = STP3(cfg)
    g = torch.Generator().manual_seed(seed + 1)
    for m in model.modules():  # no BatchNorm may be the identity, or a mis-mapped one would go unnoticed
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            n = m.num_features
            m.running_mean.copy_(0.1 * torch.randn(n, generator=g))
            m.running_var.copy_(0.5 + torch.rand(n, generator=g))
            if m.affine:
                m.weight.data.copy_(0.5 + torch.rand(n, generator=g))
                m.bias.data.copy_(0.1 * torch.randn(n, generator=g))
    for name in REF_LOSS_WEIGHTS:  # the trainer adds its learned loss weights to the network
        setattr(model, name, torch.nn.Parameter(0.1 * torch.randn((), generator=g)))
    model.eval()
    batch = torch.load(work / "batch_reference.pt", weights_only=True)
    with torch.no_grad():  # shift the heads' class-1 biases so that the planner's maps are not saturated
        o = model(batch["image"], batch["intrinsics"], batch["extrinsics"], batch["future_egomotion"])
        R = model.receptive_field
        dec = model.decoder
        for head, logits, pairs in (
            (dec.segmentation_head, o["segmentation"][:, R:], [(0, HEAD_FRACTIONS["vehicle"])]),
            (dec.pedestrian_head, o["pedestrian"][:, R:], [(0, HEAD_FRACTIONS["pedestrian"])]),
            (
                dec.hdmap_head,
                o["hdmap"][:, None],
                [(0, HEAD_FRACTIONS["lane_divider"]), (2, HEAD_FRACTIONS["drivable_area"])],
            ),
        ):
            last = head[-1]
            for c0, frac in pairs:
                diff = (logits[:, :, c0 + 1] - logits[:, :, c0]).flatten()
                last.bias[c0 + 1] -= torch.quantile(diff, 1.0 - frac)
        # half of the learned cost volume positive (the reference clamps it to [0, 1000])
        dec.costvolume_head[-1].bias -= torch.quantile(o["costvolume"][:, R:].flatten(), 0.5)

    # Lightning 1.2 keys `callbacks` by the callback class: a module of that name makes the pickle name it
    for mod in (
        "pytorch_lightning",
        "pytorch_lightning.callbacks",
        "pytorch_lightning.callbacks.model_checkpoint",
    ):
        sys.modules.setdefault(mod, types.ModuleType(mod))
    mc = type("ModelCheckpoint", (), {"__module__": "pytorch_lightning.callbacks.model_checkpoint"})
    sys.modules["pytorch_lightning.callbacks.model_checkpoint"].ModelCheckpoint = mc
    ckpt = {
        "epoch": 19,
        "global_step": 1000,
        "pytorch-lightning_version": "1.2.5",
        "callbacks": {
            mc: {
                "monitor": "step_val_loss",
                "best_model_score": torch.tensor(1.0),
                "best_model_path": "",
                "current_score": torch.tensor(1.0),
                "dirpath": ".",
            }
        },
        "optimizer_states": [],
        "lr_schedulers": [],
        "state_dict": {f"model.{k}": v for k, v in model.state_dict().items()},
        "hparams_name": "hparams",
        "hyper_parameters": cfg.convert_to_dict(),
    }
    torch.save(ckpt, work / "reference.ckpt")

    out, cost = {}, {}
    with torch.no_grad():
        captured = {}
        hook = model.present_distribution.register_forward_hook(lambda m, i, o: captured.setdefault("mls", o))
        o = model(batch["image"], batch["intrinsics"], batch["extrinsics"], batch["future_egomotion"])
        hook.remove()
        for k, v in o.items():
            if isinstance(v, torch.Tensor):
                out[k] = v
        L = cfg.MODEL.DISTRIBUTION.LATENT_DIM
        mls = captured["mls"]  # (B, 1, 2L): mu, log_sigma (clamped as in STP3.distribution_forward)
        out["present_mu"] = mls[:, 0, :L]
        out["present_log_sigma"] = mls[:, 0, L : 2 * L].clamp(
            cfg.MODEL.DISTRIBUTION.MIN_LOG_SIGMA, cfg.MODEL.DISTRIBUTION.MAX_LOG_SIGMA
        )
        R = model.receptive_field
        # evaluate.py's planning inputs
        seg = o["segmentation"].argmax(2, keepdim=True)
        ped = o["pedestrian"].argmax(2, keepdim=True)
        occupancy = torch.logical_or(seg, ped)[:, R:].squeeze(2)
        commands = [["LEFT", "FORWARD", "RIGHT"][int(c)] for c in batch["command"]]
        _, final = model.planning(
            cam_front=o["cam_front"],
            trajs=batch["trajs"],
            gt_trajs=batch["gt_traj"],
            cost_volume=o["costvolume"][:, R:],
            semantic_pred=occupancy,
            hd_map=o["hdmap"],
            commands=commands,
            target_points=batch["target_point"],
        )
        out["refined_trajectory"] = final
        # per-term costs of the command's candidates, as Cost_Function.forward computes them
        planning = model.planning
        num = planning.num
        cand = torch.stack(
            [batch["trajs"][b, int(c) * num : (int(c) + 1) * num] for b, c in enumerate(batch["command"])]
        )
        hd = o["hdmap"]
        lane, drivable = (hd[:, 0:1], hd[:, 1:2]) if hd.shape[1] == 2 else (hd[:, 0:2], hd[:, 2:4])
        cf = planning.cost_function
        t = cand[..., :2] * torch.tensor([-1.0, 1.0])
        terms = {
            "safety": cf.safetycost(t, occupancy).clamp(0, 100),
            "headway": cf.headwaycost(t, occupancy, drivable).clamp(0, 100),
            "lrdivider": cf.lrdividercost(t, lane).clamp(0, 100),
            "comfort": cf.comfortcost(t).clamp(0, 100),
            "progress": cf.progresscost(t, batch["target_point"]).clamp(-100, 100),
            "rule": cf.rulecost(t, drivable).clamp(0, 100),
            "costvolume": cf.costvolume(t, o["costvolume"][:, R:]).clamp(0, 100),
        }
        for k, v in terms.items():
            cost[k] = v.sum(-1) if v.ndim == 3 else v  # (B, K) per candidate
        fo = sum(terms[k] for k in ("safety", "headway", "lrdivider", "rule", "costvolume"))
        total = terms["comfort"] + terms["progress"] + fo.sum(-1)
        cost["total"] = total
        cost["selected_index"] = total.argmin(-1)
        cost["selected_trajectory"] = cand[torch.arange(len(cand)), total.argmin(-1)]
    torch.save({"out": out, "cost": cost, "num": num}, work / "reference_outputs.pt")


def _yacs_pairs(items: list) -> list:
    """merge_from_list takes strings it literal_evals: ['KEY', '(64, 128)', ...]."""
    return [str(x) if i % 2 else x for i, x in enumerate(items)]


# ================================================================================= our side


def _rotz(yaw: torch.Tensor) -> torch.Tensor:
    """yaw (...,) -> (..., 3, 3) rotation about z."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    z, o = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack([c, -s, z, s, c, z, z, z, o], -1).view(*yaw.shape, 3, 3)


def make_batch(cfg, n_candidates: int, B: int = 1, seed: int = 0) -> dict:
    """A batch in our format (stp3/data/dataset.py keys) plus the planner's shared inputs.

    image (B, R, N, 3, H, W) uint8; intrinsics (B, R, N, 3, 3); extrinsics (B, R, N, 4, 4) sensor-to-ego;
    future_egomotion (B, S, 4, 4) yaw-only with turns; speed, curvature (B,); command (B,) long;
    candidates (B, n_candidates, T, 3) (x, y, yaw), one third per command (LEFT, FORWARD, RIGHT);
    target_point (B, 2); gt_trajectory (B, T, 3).
    """
    g = torch.Generator().manual_seed(seed)
    R, N = cfg.time.receptive_field, cfg.n_cameras
    S = R + cfg.future_frames(True)
    H, W = cfg.image.final_dim
    T = cfg.planning.horizon

    def u(lo, hi, *shape):
        return lo + (hi - lo) * torch.rand(*shape, generator=g)

    image = torch.randint(0, 256, (B, R, N, 3, H, W), generator=g, dtype=torch.uint8)
    f = u(0.75, 0.85, B, N) * W
    K = torch.zeros(B, N, 3, 3)
    K[..., 0, 0], K[..., 1, 1] = f, f * u(0.98, 1.02, B, N)
    K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = W / 2 + u(-2, 2, B, N), H / 2 + u(-2, 2, B, N), 1.0
    yaws = torch.tensor([55.0, 0.0, -55.0, 110.0, 180.0, -110.0])[:N] * math.pi / 180
    cam_to_ego = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # optical z -> ego x
    E = torch.zeros(B, N, 4, 4)
    E[..., :3, :3] = _rotz(yaws + u(-0.03, 0.03, B, N)) @ cam_to_ego
    E[..., :3, 3] = torch.stack([u(-1.0, 1.7, B, N), u(-0.9, 0.9, B, N), u(1.5, 1.9, B, N)], -1)
    E[..., 3, 3] = 1.0
    ego = torch.zeros(B, S, 4, 4)
    ego[..., :3, :3] = _rotz(u(-0.15, 0.15, B, S))  # turns of up to ~8.6 degrees per 0.5 s
    ego[..., 0, 3], ego[..., 1, 3] = u(1.0, 5.0, B, S), u(-0.3, 0.3, B, S)
    ego[..., 3, 3] = 1.0

    speed = u(2.0, 10.0, B)
    third = n_candidates // 3
    v_max = min(12.0, 0.9 * cfg.bev.x_bound[1] / (0.5 * T))  # most candidates stay inside the grid
    v = u(0.5, v_max, B, 3, third)
    k = torch.stack([u(0.005, 0.08, B, third), u(-0.01, 0.01, B, third), u(-0.08, -0.005, B, third)], 1)
    acc = u(-4.0, 4.0, B, 3, third)  # some candidates past the reference's comfort dead-bands
    t = 0.5 * torch.arange(1, T + 1, dtype=torch.float32)
    s = (
        (v[..., None] * t + 0.5 * acc[..., None] * t**2).clamp_min(0).cummax(-1).values
    )  # arc length (B, 3, third, T)
    heading = k[..., None] * s
    kk = torch.where(k.abs() < 1e-6, torch.full_like(k, 1e-6), k)[..., None]
    x, y = torch.sin(heading) / kk, (1 - torch.cos(heading)) / kk
    cand = torch.stack([x, y, heading], -1).reshape(B, 3 * third, T, 3)
    command = torch.randint(0, 3, (B,), generator=g)
    gt = cand[torch.arange(B), command * third + torch.randint(0, third, (B,), generator=g)]
    return {
        "image": image,
        "intrinsics": K[:, None].expand(B, R, N, 3, 3).contiguous(),
        "extrinsics": E[:, None].expand(B, R, N, 4, 4).contiguous(),
        "future_egomotion": ego,
        "speed": speed,
        "curvature": k[:, 1, 0],
        "command": command,
        "candidates": cand,
        "target_point": gt[:, -1, :2].clone(),
        "gt_trajectory": gt,
        "gt_trajectory_mask": torch.ones(B, T, dtype=torch.bool),
    }


def to_reference_xy(xy: torch.Tensor) -> torch.Tensor:
    """(..., 2) (forward, left) -> the reference's (right, forward)."""
    return torch.stack([-xy[..., 1], xy[..., 0]], -1)


def from_reference_xy(xy: torch.Tensor) -> torch.Tensor:
    """(..., 2) the reference's (right, forward) -> (forward, left)."""
    return torch.stack([xy[..., 1], -xy[..., 0]], -1)


def reference_batch(batch: dict, cfg) -> dict:
    """Our batch -> the reference's forward / planning inputs (normalised float images, 6-DoF egomotion)."""
    from stp3.data.images import normalize_images
    from stp3.geometry import matrix_to_pose_vec

    cand = batch["candidates"]
    trajs = torch.cat([to_reference_xy(cand[..., :2]), cand[..., 2:]], -1)
    gt = batch["gt_trajectory"]
    return {
        "image": normalize_images(batch["image"], cfg.image.mean, cfg.image.std),
        "intrinsics": batch["intrinsics"],
        "extrinsics": batch["extrinsics"],
        # yaw-only motion: our R = Rz Ry Rx and the reference's Rx Ry Rz give the same 6-vector
        "future_egomotion": matrix_to_pose_vec(batch["future_egomotion"]),
        "trajs": trajs,
        "gt_traj": torch.cat([to_reference_xy(gt[..., :2]), gt[..., 2:]], -1),
        "command": batch["command"],
        "target_point": to_reference_xy(batch["target_point"]),
    }


def our_batch(batch: dict) -> dict:
    """The model's batch: our keys (the candidates and target point go to the planner, see run_ours)."""
    return {k: v for k, v in batch.items() if k not in ("candidates", "target_point")}


def run_ours(model, batch: dict) -> dict:
    """Our model's forward with the planner given the batch's candidate set and target point (its ``candidates``
    / ``target_point`` arguments) instead of sampling its own: STP3.plan does not read them from the batch, so
    the planner's forward is wrapped for this call."""
    planner = model.planner
    plain = planner.forward

    def with_candidates(*args, **kwargs):
        kwargs.update(candidates=batch["candidates"], target_point=batch["target_point"])
        return plain(*args, **kwargs)

    planner.forward = with_candidates
    try:
        with torch.no_grad():
            return model(our_batch(batch))
    finally:
        del planner.forward  # back to the class's forward


def _diff(a: torch.Tensor, b: torch.Tensor) -> tuple[float, float]:
    """(max |a - b|, max |a - b| / max |b|) with b the reference."""
    a, b = a.detach().double(), b.detach().double()
    d = (a - b).abs().max().item() if a.numel() else 0.0
    scale = b.abs().max().item() if b.numel() else 0.0
    return d, d / scale if scale > 0 else (0.0 if d == 0 else math.inf)


def compare(ours: dict, ref: dict, ref_cost: dict, num: int, batch: dict, horizon: int) -> list[dict]:
    """Rows {name, abs, rel, ok, note} for every output, cost term, the selection and the refined trajectory."""
    # imported here, not at the top: the reference side runs this file with the reference's own stp3 package
    from stp3.config import DECODER_HEADS

    rows = []

    def row(name, a, b, note=""):
        if a is None:
            rows.append(
                {"name": name, "abs": None, "rel": None, "ok": False, "note": note or "missing in ours"}
            )
            return
        if tuple(a.shape) != tuple(b.shape):
            if a.numel() == b.numel():
                a = a.reshape(b.shape)
            else:
                rows.append(
                    {
                        "name": name,
                        "abs": None,
                        "rel": None,
                        "ok": False,
                        "note": f"shape ours {tuple(a.shape)} vs reference {tuple(b.shape)}",
                    }
                )
                return
        d, r = _diff(a, b)
        rows.append({"name": name, "abs": d, "rel": r, "ok": r <= TOLERANCE, "note": note})

    for key in (*DECODER_HEADS, "present_mu", "present_log_sigma"):
        row(key, ours.get(key), ref[key])
    row("depth", ours.get("depth"), ref["depth_prediction"], "logits (B, R, N, D, H_e, W_e)")
    terms = ours.get("cost_terms") or {}
    B = len(batch["command"])
    for name, ours_names in TERM_MAP.items():
        got = [terms.get(n) for n in ours_names]
        a = None if any(x is None for x in got) else sum(got)
        if a is not None and a.shape[-1] != num:
            a = None
        row(f"cost.{name}", a, ref_cost[name], "command's candidates, summed over time")
    row(
        "cost.total",
        ours.get("costs") if ours.get("costs") is not None and ours["costs"].shape[-1] == num else None,
        ref_cost["total"],
    )
    idx = ours.get("selected_index")
    same = idx is not None and bool((idx.cpu() % num == ref_cost["selected_index"] % num).all())
    rows.append(
        {
            "name": "selected index",
            "abs": None,
            "rel": None,
            "ok": same,
            "note": f"ours {None if idx is None else idx.tolist()} vs reference "
            f"{(ref_cost['selected_index'] % num).tolist()} (modulo the command's {num})",
        }
    )
    sel = ours.get("selected_trajectory")
    row(
        "selected trajectory",
        None if sel is None else sel[..., :2],
        from_reference_xy(ref_cost["selected_trajectory"][..., :2]),
    )
    ref_traj = from_reference_xy(ref["refined_trajectory"][..., :2])
    got = ours.get("refined_trajectory")
    row("refined trajectory", None if got is None else got[..., :2], ref_traj, "(x, y) in metres")
    del B, horizon
    return rows


def format_rows(rows: list[dict]) -> str:
    lines = [f"{'output':<22} {'max abs':>11} {'max rel':>11}  ok   note", "-" * 78]
    for r in rows:
        a = "" if r["abs"] is None else f"{r['abs']:.3e}"
        rel = "" if r["rel"] is None else f"{r['rel']:.3e}"
        lines.append(f"{r['name']:<22} {a:>11} {rel:>11}  {'yes' if r['ok'] else 'NO ':<4} {r['note']}")
    return "\n".join(lines)


def run_parity(
    reference_repo: str | Path,
    reference_deps: str = "",
    size: str = "small",
    config: str = "paper-reference",
    seed: int = 0,
    work: str | Path | None = None,
    timeout: float = 1800,
) -> dict:
    """The whole comparison; returns {"rows": [...], "ok": bool, "import": summary}. See the module docstring."""
    from stp3.checkpoint import load_trained_model
    from stp3.compat.official import import_checkpoint

    repo = Path(reference_repo).resolve()
    if not (repo / "stp3" / "models" / "stp3.py").is_file():
        raise SystemExit(
            f"--reference-repo {repo}: not a checkout of OpenDriveLab/ST-P3 (no stp3/models/stp3.py)"
        )
    tmp = None
    if work is None:
        tmp = tempfile.TemporaryDirectory(prefix="stp3_parity_")
        work = tmp.name
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    try:
        # our config of the same size decides the batch's shapes; the reference's config is built from its own
        # Planning.yml in the subprocess and must translate to the same sizes (checked after the import)
        from stp3.compat.official import translate_config

        hp_probe = _probe_reference_config(repo, reference_deps, size, work, timeout)
        cfg_probe, _, _ = translate_config(hp_probe, config)
        n_cand = cfg_probe.planning.n_samples
        batch = make_batch(cfg_probe, n_cand, B=1, seed=seed)
        torch.save(reference_batch(batch, cfg_probe), work / "batch_reference.pt")
        env = dict(
            os.environ,
            PYTHONPATH=os.pathsep.join(p for p in (reference_deps, str(repo)) if p),
            OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "2"),
        )
        cmd = [
            sys.executable,
            str(HERE),
            "--reference-side",
            "--work",
            str(work),
            "--reference-repo",
            str(repo),
            "--size",
            size,
            "--seed",
            str(seed),
        ]
        proc = subprocess.run(cmd, env=env, cwd=str(work), capture_output=True, text=True, timeout=timeout)
        if proc.returncode != 0:
            raise SystemExit(f"the reference side failed:\n{proc.stderr[-3000:]}")
        summary = import_checkpoint(work / "reference.ckpt", work / "imported.pt", config)
        model, cfg, _ = load_trained_model(work / "imported.pt")
        ours = run_ours(model, batch)
        ref = torch.load(work / "reference_outputs.pt", weights_only=True)
        rows = compare(ours, ref["out"], ref["cost"], ref["num"], batch, cfg.planning.horizon)
        return {"rows": rows, "ok": all(r["ok"] for r in rows), "import": summary, "size": size}
    finally:
        if tmp is not None:
            tmp.cleanup()


def _probe_reference_config(repo: Path, deps: str, size: str, work: Path, timeout: float) -> dict:
    """The reference's config dict of a size (its get_cfg on Planning.yml + overrides), from a subprocess."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (deps, str(repo)) if p))
    cmd = [
        sys.executable,
        str(HERE),
        "--reference-config",
        "--work",
        str(work),
        "--reference-repo",
        str(repo),
        "--size",
        size,
    ]
    proc = subprocess.run(cmd, env=env, cwd=str(work), capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise SystemExit(f"reading the reference config failed:\n{proc.stderr[-3000:]}")
    return json.loads((work / "reference_config.json").read_text())


def _reference_config_side(work: Path, repo: Path, size: str) -> None:
    import argparse as ap

    from stp3.config import get_cfg

    cfg = get_cfg(ap.Namespace(config_file=str(repo / "stp3/configs/nuscenes/Planning.yml"), opts=[]))
    cfg.merge_from_list(_yacs_pairs(SIZES[size] + COMMON))
    (work / "reference_config.json").write_text(json.dumps(cfg.convert_to_dict()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reference-repo", required=True, help="checkout of OpenDriveLab/ST-P3")
    ap.add_argument(
        "--reference-deps",
        default=os.environ.get("STP3_REFERENCE_DEPS", ""),
        help="folder with the reference's extra packages (efficientnet_pytorch, timm, fvcore, yacs, "
        "scikit-image), put before it on PYTHONPATH (default: $STP3_REFERENCE_DEPS)",
    )
    ap.add_argument("--size", choices=sorted(SIZES), default="small")
    ap.add_argument("--config", default="paper-reference", help="preset the import translates onto")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", help="keep the checkpoints and outputs in this folder")
    ap.add_argument("--json", help="also write the rows to this JSON file")
    ap.add_argument("--reference-side", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--reference-config", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    if args.reference_side:
        _reference_side(Path(args.work), Path(args.reference_repo), args.size, args.seed)
        return 0
    if args.reference_config:
        _reference_config_side(Path(args.work), Path(args.reference_repo), args.size)
        return 0
    res = run_parity(args.reference_repo, args.reference_deps, args.size, args.config, args.seed, args.work)
    print(f"imported: stage {res['import']['stage']}, {res['import']['n_tensors']} tensors; size {args.size}")
    print(format_rows(res["rows"]))
    n_ok = sum(r["ok"] for r in res["rows"])
    print(f"\n{n_ok}/{len(res['rows'])} rows within relative difference {TOLERANCE:g} (selection: identical)")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1, default=str))
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
