"""Evaluation metrics: accumulate over a split, then compute; DDP-safe through raw counters.

Every metric is a :class:`CounterMetric`: ``update(...)`` adds to raw counters (float64 tensors: pixel counts,
matched-instance counts, per-step sums), ``compute()`` turns the counters into a ``dict[str, float]``. Counters are
sums, so metrics of different ranks (or of different shards of a split) combine by adding them:

    metric = PlanningMetrics.from_config(cfg, protocol="stp3")
    for batch, outputs in loader:                   # each rank sees its share of the split
        metric.update_from_batch(outputs["refined_trajectory"], batch)
    metric.all_reduce()                             # torch.distributed SUM of every counter; no-op without DDP
    results = metric.compute()                      # identical on every rank

``state()`` returns the counters by dotted name (children included), ``load_state()`` puts them back (resuming an
evaluation), ``merge(other)`` adds another instance's counters, ``reset()`` zeros them. ``all_reduce`` packs all
counters of a metric and its children into ONE flat tensor and reduces it with one collective (moved to the current
CUDA device under NCCL, kept on the CPU under gloo).

What is here (docs/evaluation.md defines every number exactly):

- :mod:`stp3.metrics.segmentation`: :class:`BinaryIoU` (dataset-level TP / FP / FN), :class:`PerceptionMetrics`
  (present-frame IoU of drivable area, lane divider, vehicle, pedestrian and their mean, from model outputs + batch).
- :mod:`stp3.metrics.panoptic`: :class:`PanopticQuality` (FIERY's temporally consistent video PQ / SQ / RQ),
  :class:`PredictionMetrics` (future vehicle IoU + PQ / SQ / RQ from model outputs, and the Static baseline).
- :mod:`stp3.metrics.planning`: :class:`PlanningMetrics` (L2 and collision rates at 1 / 2 / 3 s under the named
  protocols ``stp3`` and ``uniad``, with the reference point / box collisions and our heading-aware footprint), and
  the constant-velocity baselines.
- :mod:`stp3.postprocess`: instances from centre NMS + offsets, linked over time by the predicted flow.
"""

from __future__ import annotations

from typing import Dict, Optional

import torch


class CounterMetric:
    """Base class: named float64 counters (and child metrics) that add up across batches, shards and ranks."""

    def __init__(self) -> None:
        self._counters: Dict[str, torch.Tensor] = {}
        self._children: Dict[str, "CounterMetric"] = {}

    # -- registration (subclasses call these in __init__)
    def add_counter(self, name: str, shape: tuple = ()) -> None:
        self._counters[name] = torch.zeros(shape, dtype=torch.float64)

    def add_child(self, name: str, metric: "CounterMetric") -> None:
        self._children[name] = metric

    def counter(self, name: str) -> torch.Tensor:
        return self._counters[name]

    def child(self, name: str) -> "CounterMetric":
        return self._children[name]

    # -- state
    def state(self) -> Dict[str, torch.Tensor]:
        """All counters by dotted name (children as ``child.counter``); the live tensors, not copies."""
        out = dict(self._counters)
        for cname, child in self._children.items():
            out.update({f"{cname}.{k}": v for k, v in child.state().items()})
        return out

    def load_state(self, state: Dict[str, torch.Tensor]) -> None:
        """Overwrite the counters with ``state`` (as returned by :meth:`state`); the key sets must be equal."""
        mine = self.state()
        if set(mine) != set(state):
            raise ValueError(f"metric state keys differ: missing {sorted(set(mine) - set(state))}, "
                             f"unexpected {sorted(set(state) - set(mine))}")
        for k, v in mine.items():
            v.copy_(torch.as_tensor(state[k], dtype=torch.float64).reshape(v.shape))

    def merge(self, other: "CounterMetric") -> "CounterMetric":
        """Add the counters of ``other`` (same class and configuration) to this one."""
        theirs = other.state()
        for k, v in self.state().items():
            v += theirs[k].to(v.dtype)
        return self

    def reset(self) -> None:
        for v in self.state().values():
            v.zero_()

    def all_reduce(self, group=None) -> "CounterMetric":
        """Sum every counter over the ranks of ``group`` (one collective); a no-op outside torch.distributed."""
        import torch.distributed as dist

        if not (dist.is_available() and dist.is_initialized()):
            return self
        tensors = list(self.state().values())
        if not tensors:
            return self
        device = torch.device("cpu")
        if dist.get_backend(group) == "nccl":  # NCCL only reduces CUDA tensors
            device = torch.device("cuda", torch.cuda.current_device())
        flat = torch.cat([t.reshape(-1) for t in tensors]).to(device)
        dist.all_reduce(flat, op=dist.ReduceOp.SUM, group=group)
        flat = flat.cpu()
        i = 0
        for t in tensors:
            n = t.numel()
            t.copy_(flat[i:i + n].reshape(t.shape))
            i += n
        return self

    def compute(self) -> Dict[str, float]:  # pragma: no cover - abstract
        raise NotImplementedError


def safe_ratio(num: torch.Tensor, den: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """num / den * scale elementwise, NaN where den == 0 (an undefined metric is reported as NaN, not 0)."""
    num = torch.as_tensor(num, dtype=torch.float64)
    den = torch.as_tensor(den, dtype=torch.float64)
    return torch.where(den > 0, num / den.clamp_min(1e-300) * scale, torch.full_like(num, float("nan")))


def to_float(x: Optional[torch.Tensor]) -> float:
    return float("nan") if x is None else float(x)


from stp3.metrics.panoptic import PanopticQuality, PredictionMetrics  # noqa: E402
from stp3.metrics.planning import (  # noqa: E402
    PROTOCOLS,
    PlanningMetrics,
    PlanningProtocol,
    baseline_trajectories,
    constant_motion_trajectory,
    constant_velocity_trajectory,
)
from stp3.metrics.segmentation import BinaryIoU, PerceptionMetrics  # noqa: E402

__all__ = [
    "CounterMetric", "safe_ratio", "BinaryIoU", "PerceptionMetrics", "PanopticQuality", "PredictionMetrics",
    "PROTOCOLS", "PlanningProtocol", "PlanningMetrics", "constant_velocity_trajectory",
    "constant_motion_trajectory", "baseline_trajectories",
]
