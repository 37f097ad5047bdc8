"""The planning table broken down by scenario and by driving command.

Scenes label themselves in their nuScenes ``description`` with machine-readable ``key=value`` fields separated by
"; " (the synthetic world writes e.g. "scenario=lead_brake; event_t=8.75; synthetic lead_brake drive, ..."),
preprocessing copies the label into each scene file's attrs (``scenario``), and evaluation groups the planning
windows by it. A real nuScenes description ("Night, big street, bus stop") has no such field: then there is no
breakdown.

    breakdown = PlanningBreakdown.from_dataset(dataset, make_metric, protocols, methods)   # None: no labels
    breakdown.update(trajectories, batch, target_present)    # per batch, with the same inputs as PlanningMetrics
    report["planning_breakdown"] = breakdown.compute()
    markdown = format_breakdown(report["planning_breakdown"])

Every group is a full :class:`stp3.metrics.planning.PlanningMetrics` over the windows of that group, so its numbers
mean exactly what the overall table's numbers mean.
"""

from __future__ import annotations

import math
from typing import Callable, Dict, Iterable, Optional

import torch

from stp3.data.description import parse_description  # lives in the leaf module; readers may import it here
from stp3.geometry import COMMAND_NAMES

# keys of the batch that PlanningMetrics.update_from_batch reads; a group's sub-batch carries only these
_PLANNING_KEYS = ("gt_trajectory", "gt_trajectory_mask", "segmentation", "pedestrian")


def scenario_label(text: str | None) -> Optional[str]:
    """The ``scenario`` field of a scene description, or None."""
    return parse_description(text).get("scenario") or None


def scene_towns(descriptions) -> list:
    """The sorted ``town`` fields of scene descriptions (iterable of str or None), scenes without one left out: the
    synthetic towns a dataset's scenes are in."""
    return sorted({t for t in (parse_description(d).get("town") for d in descriptions) if t})


class PlanningBreakdown:
    """Planning metrics per group of windows: ``scenario`` (the scene's label) and ``command`` (LEFT / FORWARD /
    RIGHT of the window's GT). ``make_metric(protocol)`` builds one PlanningMetrics; ``scene_scenarios`` maps scene
    name -> label (scenes without one are grouped as "unlabelled")."""

    def __init__(
        self,
        make_metric: Callable[[str], object],
        protocols: Iterable[str],
        methods: Iterable[str],
        scene_scenarios: Dict[str, str],
    ) -> None:
        self.make_metric = make_metric
        self.protocols = list(protocols)
        self.methods = list(methods)
        self.scene_scenarios = dict(scene_scenarios)
        self.groups: Dict[str, Dict[str, dict]] = {"scenario": {}, "command": {}}
        self.windows: Dict[str, Dict[str, int]] = {"scenario": {}, "command": {}}

    @classmethod
    def from_dataset(cls, dataset, make_metric, protocols, methods) -> Optional["PlanningBreakdown"]:
        """From a SequenceDataset's scene readers (attrs ``scenario``); None when no scene carries a label."""
        labels = {}
        for r in dataset.scenes:
            lab = r.attrs.get("scenario") or scenario_label(r.attrs.get("description"))
            if lab:
                labels[str(r.attrs["scene_name"])] = str(lab)
        return cls(make_metric, protocols, methods, labels) if labels else None

    def _metrics(self, kind: str, name: str) -> dict:
        g = self.groups[kind]
        if name not in g:
            g[name] = {p: {m: self.make_metric(p) for m in self.methods} for p in self.protocols}
            self.windows[kind][name] = 0
        return g[name]

    def update(self, trajectories: Dict[str, torch.Tensor], batch: dict, target_present: int) -> None:
        """trajectories: method -> (B, T, 3) planned rear-axle (x, y, yaw); batch: the dataset's batch with
        ``scene`` (B names), ``command`` (B,) and the keys PlanningMetrics reads; target_present: R - 1."""
        scenes = list(batch["scene"])
        commands = [int(c) for c in torch.as_tensor(batch["command"]).reshape(-1).tolist()]
        keys = {
            "scenario": [self.scene_scenarios.get(str(s), "unlabelled") for s in scenes],
            "command": [COMMAND_NAMES[c] if 0 <= c < len(COMMAND_NAMES) else str(c) for c in commands],
        }
        for kind, names in keys.items():
            for name in sorted(set(names)):
                idx = torch.tensor([i for i, n in enumerate(names) if n == name], dtype=torch.long)
                sub = {
                    k: batch[k][idx.to(batch[k].device)] for k in _PLANNING_KEYS if batch.get(k) is not None
                }
                for per_method in self._metrics(kind, name).values():
                    for m, metric in per_method.items():
                        metric.update_from_batch(
                            trajectories[m][idx.to(trajectories[m].device)], sub, target_present
                        )
                self.windows[kind][name] += len(idx)

    def compute(self) -> dict:
        """{"scenario" | "command": {group: {"windows": n, "planning": {protocol: {method: metrics}}}}}."""
        return {
            kind: {
                name: {
                    "windows": self.windows[kind][name],
                    "planning": {p: {m: met.compute() for m, met in per.items()} for p, per in g.items()},
                }
                for name, g in sorted(groups.items())
            }
            for kind, groups in self.groups.items()
        }


def _f(x, digits: int) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def format_breakdown(breakdown: Optional[dict], method_names: Optional[Dict[str, str]] = None) -> str:
    """Markdown tables (one per grouping and protocol): windows, L2 (m) and box collision rate (%) at each
    protocol second, per group and method. Empty string without a breakdown."""
    if not breakdown:
        return ""
    names = method_names or {}
    lines = []
    for kind, groups in breakdown.items():
        if not groups:
            continue
        first = next(iter(groups.values()))["planning"]
        for proto in first:
            m0 = next(iter(first[proto].values()))
            secs = [k[3:] for k in m0 if k.startswith("l2_")]
            head = " | ".join(f"L2 {s}" for s in secs) + " | " + " | ".join(f"col. {s}" for s in secs)
            lines += [
                f"### Planning by {kind}, protocol `{proto}`: L2 (m), box collision rate (%)",
                "",
                f"| {kind} | windows | method | {head} |",
                "|---|---|---|" + "---|" * (2 * len(secs)),
            ]
            for name, g in groups.items():
                for m, r in g["planning"][proto].items():
                    l2 = " | ".join(_f(r[f"l2_{s}"], 2) for s in secs)
                    col = " | ".join(_f(r[f"collision_box_{s}"], 2) for s in secs)
                    lines.append(f"| {name} | {g['windows']} | {names.get(m, m)} | {l2} | {col} |")
            lines.append("")
    return "\n".join(lines)
