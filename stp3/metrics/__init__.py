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
  (present-frame IoU of drivable area, lane divider, vehicle, pedestrian and their mean, from model outputs + batch),
  :class:`SequenceIoU` (ST-P3 evaluate.py's vehicle / pedestrian IoU over the present and every output future frame).
- :mod:`stp3.metrics.panoptic`: :class:`PanopticQuality` (FIERY's temporally consistent video PQ / SQ / RQ),
  :class:`PredictionMetrics` (future vehicle IoU + PQ / SQ / RQ from model outputs, and the Static baseline).
- :mod:`stp3.metrics.planning`: :class:`PlanningMetrics` (L2 and collision rates at 1 / 2 / 3 s under the named
  protocols ``stp3`` and ``uniad``, with the reference point / box collisions and our heading-aware footprint), and
  the constant-velocity baselines.
- Strict JSON: :func:`null_undefined` (a metric's values with NaN -> None and the metric's reason recorded),
  :func:`json_safe`, :func:`dumps_strict` (``allow_nan=False``).
- :mod:`stp3.postprocess`: instances from centre NMS + offsets, linked over time by the predicted flow.
"""

from __future__ import annotations

import json
import math
from typing import Any, Dict, Optional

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
            raise ValueError(
                f"metric state keys differ: missing {sorted(set(mine) - set(state))}, "
                f"unexpected {sorted(set(state) - set(mine))}"
            )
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
            t.copy_(flat[i : i + n].reshape(t.shape))
            i += n
        return self

    def compute(self) -> Dict[str, float]:  # pragma: no cover - abstract
        raise NotImplementedError

    def undefined_reasons(self) -> Dict[str, str]:
        """Why each key of :meth:`compute` would be undefined (NaN), for the report's ``undefined`` map."""
        return {}


def safe_ratio(num: torch.Tensor, den: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """num / den * scale elementwise, NaN where den == 0 (an undefined metric is reported as NaN, not 0)."""
    num = torch.as_tensor(num, dtype=torch.float64)
    den = torch.as_tensor(den, dtype=torch.float64)
    return torch.where(den > 0, num / den.clamp_min(1e-300) * scale, torch.full_like(num, float("nan")))


def to_float(x: Optional[torch.Tensor]) -> float:
    return float("nan") if x is None else float(x)


# ---------------------------------------------------------------------------------------------- strict JSON
# metrics.json and every other JSON file the toolkit writes is strict JSON: an undefined number (NaN, +-inf) is
# written as null, and the report says why (an `undefined` map of dotted path -> reason).

GENERIC_REASON = "not a finite number"


def _nullify(x: Any) -> tuple[Any, bool]:
    """(x with every non-finite float replaced by None, recursively through dicts / lists / tuples, whether any
    was replaced)."""
    if isinstance(x, float) or isinstance(x, torch.Tensor) and x.dim() == 0:
        v = float(x)
        return (v, False) if math.isfinite(v) else (None, True)
    if isinstance(x, dict):
        items = {k: _nullify(v) for k, v in x.items()}
        return {k: v for k, (v, _) in items.items()}, any(c for _, c in items.values())
    if isinstance(x, (list, tuple)):
        items = [_nullify(v) for v in x]
        return [v for v, _ in items], any(c for _, c in items)
    return x, False


def null_undefined(
    values: Dict[str, Any], reasons: Dict[str, str], where: str, undefined: Dict[str, str]
) -> Dict[str, Any]:
    """A metric's ``compute()`` dict made JSON-safe: non-finite numbers become None, and for each key holding one,
    ``undefined[f"{where}.{key}"]`` = ``reasons[key]`` (the metric's own explanation) or a generic one."""
    out = {}
    for k, v in values.items():
        out[k], changed = _nullify(v)
        if changed:
            undefined[f"{where}.{k}"] = reasons.get(k, GENERIC_REASON)
    return out


def json_safe(obj: Any, undefined: Optional[Dict[str, str]] = None, path: str = "") -> Any:
    """obj with every non-finite float replaced by None; the paths of those not yet in ``undefined`` are added to
    it with the generic reason (the last line of defence before ``json.dumps(..., allow_nan=False)``)."""
    if isinstance(obj, dict):
        return {k: json_safe(v, undefined, f"{path}.{k}" if path else str(k)) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        vals = [_nullify(v) for v in obj]
        if undefined is not None and any(c for _, c in vals) and path not in undefined:
            undefined[path] = GENERIC_REASON
        return [v for v, _ in vals]
    v, changed = _nullify(obj)
    if changed and undefined is not None and path not in undefined:
        undefined[path] = GENERIC_REASON
    return v


def dumps_strict(obj: Any, **kwargs) -> str:
    """json.dumps of :func:`json_safe` (obj) with ``allow_nan=False``: always strict JSON."""
    return json.dumps(json_safe(obj), allow_nan=False, **kwargs)


from stp3.metrics.panoptic import PanopticQuality, PredictionMetrics  # noqa: E402
from stp3.metrics.planning import (  # noqa: E402
    PROTOCOLS,
    PlanningMetrics,
    PlanningProtocol,
    baseline_trajectories,
    constant_motion_trajectory,
    constant_velocity_trajectory,
)
from stp3.metrics.segmentation import BinaryIoU, PerceptionMetrics, SequenceIoU  # noqa: E402

__all__ = [
    "CounterMetric",
    "safe_ratio",
    "null_undefined",
    "json_safe",
    "dumps_strict",
    "BinaryIoU",
    "PerceptionMetrics",
    "SequenceIoU",
    "PanopticQuality",
    "PredictionMetrics",
    "PROTOCOLS",
    "PlanningProtocol",
    "PlanningMetrics",
    "constant_velocity_trajectory",
    "constant_motion_trajectory",
    "baseline_trajectories",
]
