"""A trained checkpoint over a split -> a report (metrics.json) and its Markdown table.

Every number is defined in docs/evaluation.md. All methods are scored on the same samples: the split's windows
that have R past+present frames and max(F, T) future frames (the planning windows), so that perception,
prediction, planning and the baselines share one denominator.

Report (``evaluate`` returns an :class:`EvaluationReport`; its ``to_json()`` is metrics.json)::

    {"split", "protocols": [...], "checkpoint": {"path", "stage", "step", "config_hash", "preset"},
     "ego_mlp_checkpoint": {...} | null, "cache": path,
     "samples": {"evaluated", "skipped", "skipped_reasons": {reason: count}},
     "perception": {"drivable_area", "lane_divider", "vehicle", "pedestrian", "mean"}       IoU %
     "prediction": {"iou", "pq", "sq", "rq", "static_iou", "static_pq", ..., "pedestrian_iou"} | null
                                                                                   (%; stage >= prediction)
     "evaluate_py": {"vehicle_iou", "pedestrian_iou", "frames"}   ST-P3 evaluate.py's IoU over the present and
                                                                  every output future frame (%)
     "planning": {protocol: {method: {"l2_1s", ..., "collision_box_3s", ..., "per_step": {...}}}},
     "planning_breakdown": {"scenario" | "command": {group: {"windows", "planning": {protocol: {method: ...}}}}}
                           (only when the scenes carry scenario labels: stp3/metrics/breakdown.py)
     "undefined": {dotted path: reason}   every metric that is null (undefined: an empty denominator) and why
    }

metrics.json is strict JSON (no NaN / Infinity): undefined numbers are null, explained in "undefined".

methods: "stp3" (the network; planning stage only), "constant_velocity", "constant_motion", "ego_mlp" (with an
ego-MLP checkpoint).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np
import torch

from stp3.checkpoint import load_trained_model
from stp3.config import config_hash
from stp3.data.cache import check_manifest
from stp3.data.dataset import move_to_device
from stp3.errors import UserError, check_writable
from stp3.files import atomic_write
from stp3.metrics import json_safe
from stp3.stages import STAGES

log = logging.getLogger(__name__)

PROTOCOL_CHOICES = ("stp3", "uniad", "all")


@dataclass
class Provenance:
    """Which checkpoint was scored: its file, stage, training step and config."""

    path: str
    stage: Optional[str]
    step: int
    config_hash: str
    preset: str


@dataclass
class SampleCounts:
    evaluated: int  # windows scored (every method shares them)
    skipped: int
    skipped_reasons: dict[str, int]  # reason -> samples


# a metric section: metric name -> value (%, m, counts; None where undefined, the reason in ``undefined``), or a
# nested section (per_step)
Section = dict[str, Any]


@dataclass
class EvaluationReport:
    """What :func:`evaluate` returns; :meth:`to_json` is metrics.json (the module docstring's layout), and
    :meth:`from_json` reads metrics.json back. The accessors return a metric as a float, or None where the
    checkpoint's stage does not produce it or it is undefined."""

    split: str
    cache: str
    protocols: list[str]
    checkpoint: Provenance
    ego_mlp_checkpoint: Optional[Provenance]
    samples: SampleCounts
    perception: Section  # class -> IoU %
    prediction: Optional[Section]  # None below the prediction stage
    evaluate_py: Section
    planning: dict[str, dict[str, Section]]  # protocol -> method -> metrics
    undefined: dict[str, str]  # dotted path of every null metric -> why
    planning_breakdown: Optional[dict] = None  # only when the scenes carry scenario labels
    # further top-level sections a caller adds (``stp3 demo``: its timings), written after the others
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """Plain data, in metrics.json's key order (not yet made strict: write_report nulls non-finite values)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "extra"}
        out["checkpoint"] = dataclasses.asdict(self.checkpoint)
        out["ego_mlp_checkpoint"] = (
            None if self.ego_mlp_checkpoint is None else dataclasses.asdict(self.ego_mlp_checkpoint)
        )
        out["samples"] = dataclasses.asdict(self.samples)
        if self.planning_breakdown is None:
            del out["planning_breakdown"]
        return out | self.extra

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> EvaluationReport:
        """The report of a parsed metrics.json (or of :meth:`to_json`); keys it does not know go to ``extra``."""
        names = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        kw = {k: v for k, v in data.items() if k in names}
        kw["checkpoint"] = Provenance(**data["checkpoint"])
        ego = data.get("ego_mlp_checkpoint")
        kw["ego_mlp_checkpoint"] = None if ego is None else Provenance(**ego)
        kw["samples"] = SampleCounts(**data["samples"])
        return cls(**kw, extra={k: v for k, v in data.items() if k not in names})

    def perception_iou(self, name: str) -> Optional[float]:
        """Present-frame IoU (%) of ``name`` (a map layer, vehicle, pedestrian, mean)."""
        return _number(self.perception.get(name))

    def prediction_metric(self, name: str) -> Optional[float]:
        """A prediction number (%): iou, pq, sq, rq, static_iou, static_pq, ..., pedestrian_iou."""
        return None if self.prediction is None else _number(self.prediction.get(name))

    def planning_metric(self, method: str, name: str, protocol: str = "stp3") -> Optional[float]:
        """A planning number of ``method`` (stp3, constant_velocity, constant_motion, ego_mlp) under ``protocol``:
        l2_1s .. l2_3s (m), collision_box_*, collision_footprint_* (%)."""
        return _number(self.planning.get(protocol, {}).get(method, {}).get(name))


def _number(x) -> Optional[float]:
    return float(x) if isinstance(x, (int, float)) else None


def _provenance(path, ckpt: dict, cfg) -> Provenance:
    return Provenance(
        path=str(path),
        stage=ckpt.get("stage"),
        step=int(ckpt.get("step", 0)),
        config_hash=config_hash(cfg),
        preset=cfg.preset,
    )


def skipped_samples(dataset) -> dict:
    """Samples of the split's scenes that are not evaluated, by reason.

    dataset: a SequenceDataset. A sample is skipped when preprocessing marked it invalid (reason from the cache)
    or when its window of R past+present and F future frames does not fit in the scene."""
    reasons: dict[str, int] = {}
    for si, r in enumerate(dataset.scenes):
        for item in r.attrs.get("skipped", []) or []:
            why = (
                f"preprocessing: {item.get('reason', 'unknown')}"
                if isinstance(item, dict)
                else "preprocessing"
            )
            reasons[why] = reasons.get(why, 0) + 1
        n_valid = int(np.asarray(r.arrays["valid"]).sum())
        n_windows = sum(1 for s, _ in dataset.windows if s == si)
        incomplete = n_valid - n_windows
        if incomplete > 0:
            key = (
                f"window does not fit: needs {dataset.R - 1} past and {dataset.F} future valid samples "
                f"in the scene"
            )
            reasons[key] = reasons.get(key, 0) + incomplete
    return reasons


@torch.no_grad()
def evaluate(
    checkpoint: str | Path,
    cache_dir: str | Path,
    split: str = "val",
    protocol: str = "all",
    ego_mlp: Optional[str | Path] = None,
    dataroot: Optional[str | Path] = None,
    device: Optional[str] = None,
    batch_size: Optional[int] = None,
    progress: bool = True,
) -> EvaluationReport:
    """Score a checkpoint (any ST-P3 stage) and the baselines on ``split`` of a cache. Returns the report."""
    from tqdm.auto import tqdm

    from stp3.data.dataset import SequenceDataset, make_dataloader
    from stp3.metrics import (
        PerceptionMetrics,
        PlanningMetrics,
        PredictionMetrics,
        SequenceIoU,
        baseline_trajectories,
        null_undefined,
    )
    from stp3.metrics.breakdown import PlanningBreakdown

    if protocol not in PROTOCOL_CHOICES:
        raise UserError(f"unknown protocol '{protocol}' (choose from {', '.join(PROTOCOL_CHOICES)})")
    protocols = ["stp3", "uniad"] if protocol == "all" else [protocol]
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    model, cfg, ckpt = load_trained_model(checkpoint, dev)
    stage = ckpt.get("stage")
    if stage in STAGES and not STAGES[stage].network:  # a baseline (the ego-status MLP)
        raise UserError(
            f"{checkpoint} is a '{stage}' baseline checkpoint: pass it as --ego-mlp next to an ST-P3 checkpoint"
        )
    ego_model = ego_prov = None
    if ego_mlp is not None:
        ego_model, ego_cfg, ego_ck = load_trained_model(ego_mlp, dev)
        if ego_ck.get("stage") != "ego-mlp":
            raise UserError(
                f"--ego-mlp {ego_mlp} is a '{ego_ck.get('stage')}' checkpoint, not an ego-mlp one"
            )
        if ego_cfg.planning.horizon != cfg.planning.horizon:
            raise UserError(
                f"--ego-mlp {ego_mlp} plans {ego_cfg.planning.horizon} steps, the model "
                f"{cfg.planning.horizon}; train it with the same planning.horizon"
            )
        ego_prov = _provenance(ego_mlp, ego_ck, ego_cfg)

    check_manifest(cache_dir)
    ds = SequenceDataset(cache_dir, cfg, split, planning=True, dataroot=dataroot)
    if len(ds) == 0:
        raise UserError(
            f"split '{split}' of {cache_dir} has no sample to evaluate (no window of "
            f"{ds.S} valid frames); check the split or the cache"
        )
    loader = make_dataloader(ds, cfg, shuffle=False, batch_size=batch_size, device=dev)
    R = cfg.time.receptive_field
    perception = PerceptionMetrics.from_config(cfg)
    prediction = PredictionMetrics.from_config(cfg) if stage in ("prediction", "planning") else None
    evaluate_py = SequenceIoU.from_config(cfg)
    methods = (
        (["stp3"] if stage == "planning" else [])
        + ["constant_velocity", "constant_motion"]
        + (["ego_mlp"] if ego_model is not None else [])
    )
    planning = {p: {m: PlanningMetrics.from_config(cfg, p) for m in methods} for p in protocols}
    breakdown = PlanningBreakdown.from_dataset(
        ds, lambda p: PlanningMetrics.from_config(cfg, p), protocols, methods
    )
    n = 0
    for batch in tqdm(loader, desc=f"eval {split}", disable=not progress):
        batch = move_to_device(batch, dev)
        out = model(batch)
        perception.update(out, batch)
        evaluate_py.update(out, batch)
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
    undefined: dict = {}
    planning_report = {}
    for p in protocols:
        planning_report[p] = {}
        for m in methods:
            metric = planning[p][m]
            planning_report[p][m] = null_undefined(
                metric.compute() | {"per_step": metric.per_step()},
                metric.undefined_reasons(),
                f"planning.{p}.{m}",
                undefined,
            )
    return EvaluationReport(
        split=split,
        cache=str(cache_dir),
        protocols=protocols,
        checkpoint=_provenance(checkpoint, ckpt, cfg),
        ego_mlp_checkpoint=ego_prov,
        samples=SampleCounts(evaluated=n, skipped=int(sum(skipped.values())), skipped_reasons=skipped),
        perception=null_undefined(
            perception.compute(), perception.undefined_reasons(), "perception", undefined
        ),
        prediction=null_undefined(
            prediction.compute(), prediction.undefined_reasons(), "prediction", undefined
        )
        if prediction is not None
        else None,
        evaluate_py=null_undefined(
            evaluate_py.compute(), evaluate_py.undefined_reasons(), "evaluate_py", undefined
        ),
        planning=planning_report,
        undefined=undefined,
        # scenes labelled with a scenario (the synthetic world's event scenes)
        planning_breakdown=breakdown.compute() if breakdown is not None else None,
    )


ReportLike = Union[EvaluationReport, dict]  # a report, or plain data in metrics.json's layout


def _plain(report: ReportLike) -> dict:
    return report.to_json() if isinstance(report, EvaluationReport) else dict(report)


def write_report(report: ReportLike, out_dir: str | Path) -> Path:
    """metrics.json (atomically) and metrics.md (the table) into ``out_dir``; returns the JSON path."""
    out_dir = check_writable(out_dir)
    path = out_dir / "metrics.json"
    report = _plain(report)
    report["undefined"] = dict(report.get("undefined") or {})
    report = json_safe(report, report["undefined"])  # anything still non-finite: null, with a generic reason
    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(report, indent=1, allow_nan=False))
    with atomic_write(out_dir / "metrics.md") as tmp:
        tmp.write_text(format_report(report) + "\n")
    return path


def _f(x, digits: int = 1) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.{digits}f}"


METHOD_NAMES = {
    "stp3": "ST-P3 (this checkpoint)",
    "constant_velocity": "constant velocity",
    "constant_motion": "constant motion (speed + yaw rate)",
    "ego_mlp": "ego-status MLP",
}


def format_report(report: ReportLike) -> str:
    """The report as Markdown: perception, prediction, planning per protocol, samples and provenance."""
    if not isinstance(report, EvaluationReport):
        report = EvaluationReport.from_json(report)
    lines = []
    ck = report.checkpoint
    lines += [f"## Evaluation on split `{report.split}`", ""]
    p = report.perception
    lines += [
        "### Perception: IoU (%) of the present frame",
        "",
        "| method | drivable area | lane | vehicle | pedestrian | mean |",
        "|---|---|---|---|---|---|",
        f"| ST-P3 | {_f(p.get('drivable_area'))} | {_f(p.get('lane_divider'))} | {_f(p.get('vehicle'))} | "
        f"{_f(p.get('pedestrian'))} | {_f(p.get('mean'))} |",
        "",
    ]
    q = report.prediction
    if q:
        lines += [
            "### Prediction: vehicles, present + future frames (%)",
            "",
            "| method | future IoU | PQ | SQ | RQ | future pedestrian IoU |",
            "|---|---|---|---|---|---|",
            f"| ST-P3 | {_f(q['iou'])} | {_f(q['pq'])} | {_f(q['sq'])} | {_f(q['rq'])} | "
            f"{_f(q.get('pedestrian_iou'))} |",
            f"| Static (present copied) | {_f(q['static_iou'])} | {_f(q['static_pq'])} | "
            f"{_f(q['static_sq'])} | {_f(q['static_rq'])} | - |",
            "",
        ]
    else:
        lines += [
            "### Prediction",
            "",
            f"(not evaluated: a '{ck.stage}' checkpoint predicts no future)",
            "",
        ]
    e = report.evaluate_py
    if e:
        n = int(e["frames"]) if e.get("frames") is not None else 0
        lines += [
            f"### ST-P3 evaluate.py IoU (%): present + {max(n - 1, 0)} future frames (every output frame)",
            "",
            "| method | vehicle | pedestrian |",
            "|---|---|---|",
            f"| ST-P3 | {_f(e.get('vehicle_iou'))} | {_f(e.get('pedestrian_iou'))} |",
            "",
        ]
    for proto, methods in report.planning.items():
        secs = [k[3:] for k in next(iter(methods.values())) if k.startswith("l2_")]
        head = " | ".join(f"L2 {s}" for s in secs) + " | " + " | ".join(f"col. {s}" for s in secs)
        lines += [
            f"### Planning, protocol `{proto}`: L2 (m), collision rate (%), box collision of the reference "
            "code; [our heading-aware footprint collision]",
            "",
            f"| method | {head} |",
            "|---|" + "---|" * (2 * len(secs)),
        ]
        for m, r in methods.items():
            l2 = " | ".join(_f(r[f"l2_{s}"], 2) for s in secs)
            col = " | ".join(
                f"{_f(r[f'collision_box_{s}'], 2)} [{_f(r[f'collision_footprint_{s}'], 2)}]" for s in secs
            )
            lines.append(f"| {METHOD_NAMES.get(m, m)} | {l2} | {col} |")
        lines.append("")
    if report.undefined:
        lines += ["Undefined (shown as -, null in metrics.json):"]
        lines += [f"- `{k}`: {why}" for k, why in report.undefined.items()]
        lines.append("")
    s = report.samples
    lines += [f"Samples evaluated: {s.evaluated}; skipped: {s.skipped}"]
    for why, k in s.skipped_reasons.items():
        lines.append(f"- {k} skipped: {why}")
    lines += [
        "",
        f"Checkpoint: `{ck.path}` (stage {ck.stage}, step {ck.step}, config "
        f"{ck.preset} #{ck.config_hash}); cache `{report.cache}`",
    ]
    if report.ego_mlp_checkpoint:
        e = report.ego_mlp_checkpoint
        lines.append(f"Ego-MLP: `{e.path}` (step {e.step}, config #{e.config_hash})")
    return "\n".join(lines)
