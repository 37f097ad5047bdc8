"""A trained checkpoint over a split -> a report (metrics.json) and its Markdown table.

Every number is defined in docs/evaluation.md. All methods are scored on the same samples: the split's windows
that have R past+present frames and max(F, T) future frames (the planning windows), so that perception,
prediction, planning and the baselines share one denominator.

Report (``evaluate`` return value and metrics.json)::

    {"split", "protocols": [...], "checkpoint": {"path", "stage", "step", "config_hash", "preset"},
     "ego_mlp_checkpoint": {...} | null, "cache": path,
     "samples": {"evaluated", "skipped", "skipped_reasons": {reason: count}},
     "perception": {"drivable_area", "lane_divider", "vehicle", "pedestrian", "mean"}       IoU %
     "prediction": {"iou", "pq", "sq", "rq", "static_iou", "static_pq", ...} | null         (%; stage >= prediction)
     "planning": {protocol: {method: {"l2_1s", ..., "collision_box_3s", ..., "per_step": {...}}}}
     "planning_breakdown": {"scenario" | "command": {group: {"windows", "planning": {protocol: {method: ...}}}}}
                           (only when the scenes carry scenario labels: stp3/metrics/breakdown.py)
    }

methods: "stp3" (the network; planning stage only), "constant_velocity", "constant_motion", "ego_mlp" (with an
ego-MLP checkpoint).
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from stp3.config import config_hash
from stp3.errors import UserError
from stp3.training import check_cache, check_writable, move_to_device

log = logging.getLogger(__name__)

PROTOCOL_CHOICES = ("stp3", "uniad", "all")


def _provenance(path, ckpt: dict, cfg) -> dict:
    return {"path": str(path), "stage": ckpt.get("stage"), "step": int(ckpt.get("step", 0)),
            "config_hash": config_hash(cfg), "preset": cfg.preset}


def skipped_samples(dataset) -> dict:
    """Samples of the split's scenes that are not evaluated, by reason.

    dataset: a SequenceDataset. A sample is skipped when preprocessing marked it invalid (reason from the cache)
    or when its window of R past+present and F future frames does not fit in the scene."""
    reasons: dict[str, int] = {}
    for si, r in enumerate(dataset.scenes):
        for item in r.attrs.get("skipped", []) or []:
            why = f"preprocessing: {item.get('reason', 'unknown')}" if isinstance(item, dict) else "preprocessing"
            reasons[why] = reasons.get(why, 0) + 1
        n_valid = int(np.asarray(r.arrays["valid"]).sum())
        n_windows = sum(1 for s, _ in dataset.windows if s == si)
        incomplete = n_valid - n_windows
        if incomplete > 0:
            key = (f"window does not fit: needs {dataset.R - 1} past and {dataset.F} future valid samples "
                   f"in the scene")
            reasons[key] = reasons.get(key, 0) + incomplete
    return reasons


@torch.no_grad()
def evaluate(checkpoint: str | Path, cache_dir: str | Path, split: str = "val", protocol: str = "all",
             ego_mlp: Optional[str | Path] = None, dataroot: Optional[str | Path] = None,
             device: Optional[str] = None, batch_size: Optional[int] = None, progress: bool = True) -> dict:
    """Score a checkpoint (any ST-P3 stage) and the baselines on ``split`` of a cache. Returns the report."""
    from tqdm.auto import tqdm

    from stp3.data.dataset import SequenceDataset, make_dataloader
    from stp3.inference import load_trained_model
    from stp3.metrics import PerceptionMetrics, PlanningMetrics, PredictionMetrics, baseline_trajectories
    from stp3.metrics.breakdown import PlanningBreakdown

    if protocol not in PROTOCOL_CHOICES:
        raise UserError(f"unknown protocol '{protocol}' (choose from {', '.join(PROTOCOL_CHOICES)})")
    protocols = ["stp3", "uniad"] if protocol == "all" else [protocol]
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    model, cfg, ckpt = load_trained_model(checkpoint, dev)
    stage = ckpt.get("stage")
    if stage == "ego-mlp":
        raise UserError(f"{checkpoint} is an ego-MLP checkpoint: pass it as --ego-mlp next to an ST-P3 checkpoint")
    ego_model = ego_prov = None
    if ego_mlp is not None:
        ego_model, ego_cfg, ego_ck = load_trained_model(ego_mlp, dev)
        if ego_ck.get("stage") != "ego-mlp":
            raise UserError(f"--ego-mlp {ego_mlp} is a '{ego_ck.get('stage')}' checkpoint, not an ego-mlp one")
        if ego_cfg.planning.horizon != cfg.planning.horizon:
            raise UserError(f"--ego-mlp {ego_mlp} plans {ego_cfg.planning.horizon} steps, the model "
                            f"{cfg.planning.horizon}; train it with the same planning.horizon")
        ego_prov = _provenance(ego_mlp, ego_ck, ego_cfg)

    check_cache(cache_dir)
    ds = SequenceDataset(cache_dir, cfg, split, planning=True, dataroot=dataroot)
    if len(ds) == 0:
        raise UserError(f"split '{split}' of {cache_dir} has no sample to evaluate (no window of "
                        f"{ds.S} valid frames); check the split or the cache")
    loader = make_dataloader(ds, cfg, shuffle=False, batch_size=batch_size)
    R = cfg.time.receptive_field
    perception = PerceptionMetrics.from_config(cfg)
    prediction = PredictionMetrics.from_config(cfg) if stage in ("prediction", "planning") else None
    methods = (["stp3"] if stage == "planning" else []) + ["constant_velocity", "constant_motion"] + \
        (["ego_mlp"] if ego_model is not None else [])
    planning = {p: {m: PlanningMetrics.from_config(cfg, p) for m in methods} for p in protocols}
    breakdown = PlanningBreakdown.from_dataset(ds, lambda p: PlanningMetrics.from_config(cfg, p), protocols, methods)
    n = 0
    for batch in tqdm(loader, desc=f"eval {split}", disable=not progress):
        batch = move_to_device(batch, dev)
        out = model(batch)
        perception.update(out, batch)
        if prediction is not None:
            prediction.update(out, batch)
        trajs = baseline_trajectories(batch, R, cfg.planning.horizon, cfg.time.dt)
        if stage == "planning":
            trajs["stp3"] = out["refined_trajectory"].float()
        if ego_model is not None:
            trajs["ego_mlp"] = ego_model(batch)["refined_trajectory"].float()
        for p in protocols:
            for m in methods:
                planning[p][m].update_from_batch(trajs[m], batch, R - 1)
        if breakdown is not None:
            breakdown.update(trajs, batch, R - 1)
        n += len(batch["sample_token"])

    skipped = skipped_samples(ds)
    report = {
        "split": split,
        "cache": str(cache_dir),
        "protocols": protocols,
        "checkpoint": _provenance(checkpoint, ckpt, cfg),
        "ego_mlp_checkpoint": ego_prov,
        "samples": {"evaluated": n, "skipped": int(sum(skipped.values())), "skipped_reasons": skipped},
        "perception": perception.compute(),
        "prediction": prediction.compute() if prediction is not None else None,
        "planning": {p: {m: planning[p][m].compute() | {"per_step": planning[p][m].per_step()} for m in methods}
                     for p in protocols},
    }
    if breakdown is not None:  # scenes labelled with a scenario (the synthetic world's event scenes)
        report["planning_breakdown"] = breakdown.compute()
    return report


def write_report(report: dict, out_dir: str | Path) -> Path:
    """metrics.json (atomically) and metrics.md (the table) into ``out_dir``; returns the JSON path."""
    out_dir = check_writable(out_dir)
    path = out_dir / "metrics.json"
    tmp = path.with_name("metrics.json.tmp")
    tmp.write_text(json.dumps(report, indent=1, allow_nan=True))
    os.replace(tmp, path)
    md = out_dir / "metrics.md"
    md.with_name("metrics.md.tmp").write_text(format_report(report) + "\n")
    os.replace(md.with_name("metrics.md.tmp"), md)
    return path


def _f(x, digits: int = 1) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.{digits}f}"


METHOD_NAMES = {"stp3": "ST-P3 (this checkpoint)", "constant_velocity": "constant velocity",
                "constant_motion": "constant motion (speed + yaw rate)", "ego_mlp": "ego-status MLP"}


def format_report(report: dict) -> str:
    """The report as Markdown: perception, prediction, planning per protocol, samples and provenance."""
    lines = []
    ck = report["checkpoint"]
    lines += [f"## Evaluation on split `{report['split']}`", ""]
    p = report["perception"]
    lines += ["### Perception: IoU (%) of the present frame", "",
              "| method | drivable area | lane | vehicle | pedestrian | mean |", "|---|---|---|---|---|---|",
              f"| ST-P3 | {_f(p.get('drivable_area'))} | {_f(p.get('lane_divider'))} | {_f(p.get('vehicle'))} | "
              f"{_f(p.get('pedestrian'))} | {_f(p.get('mean'))} |", ""]
    q = report.get("prediction")
    if q:
        lines += ["### Prediction: vehicles, present + future frames (%)", "",
                  "| method | future IoU | PQ | SQ | RQ |", "|---|---|---|---|---|",
                  f"| ST-P3 | {_f(q['iou'])} | {_f(q['pq'])} | {_f(q['sq'])} | {_f(q['rq'])} |",
                  f"| Static (present copied) | {_f(q['static_iou'])} | {_f(q['static_pq'])} | "
                  f"{_f(q['static_sq'])} | {_f(q['static_rq'])} |", ""]
    else:
        lines += ["### Prediction", "", f"(not evaluated: a '{ck['stage']}' checkpoint predicts no future)", ""]
    for proto, methods in report["planning"].items():
        secs = [k[3:] for k in next(iter(methods.values())) if k.startswith("l2_")]
        head = " | ".join(f"L2 {s}" for s in secs) + " | " + " | ".join(f"col. {s}" for s in secs)
        lines += [f"### Planning, protocol `{proto}`: L2 (m), collision rate (%), box collision of the reference "
                  "code; [our heading-aware footprint collision]", "",
                  f"| method | {head} |", "|---|" + "---|" * (2 * len(secs))]
        for m, r in methods.items():
            l2 = " | ".join(_f(r[f"l2_{s}"], 2) for s in secs)
            col = " | ".join(f"{_f(r[f'collision_box_{s}'], 2)} [{_f(r[f'collision_footprint_{s}'], 2)}]"
                             for s in secs)
            lines.append(f"| {METHOD_NAMES.get(m, m)} | {l2} | {col} |")
        lines.append("")
    from stp3.metrics.breakdown import format_breakdown

    if report.get("planning_breakdown"):
        lines += [format_breakdown(report["planning_breakdown"], METHOD_NAMES)]
    s = report["samples"]
    lines += [f"Samples evaluated: {s['evaluated']}; skipped: {s['skipped']}"]
    for why, k in s["skipped_reasons"].items():
        lines.append(f"- {k} skipped: {why}")
    lines += ["", f"Checkpoint: `{ck['path']}` (stage {ck['stage']}, step {ck['step']}, config "
                  f"{ck['preset']} #{ck['config_hash']}); cache `{report['cache']}`"]
    if report.get("ego_mlp_checkpoint"):
        e = report["ego_mlp_checkpoint"]
        lines.append(f"Ego-MLP: `{e['path']}` (step {e['step']}, config #{e['config_hash']})")
    return "\n".join(lines)
