"""The machine-readable fields of a scene description, and the expert intervals of a recorded drive.

Scenes label themselves in their nuScenes ``description`` with ``key=value`` fields separated by "; " (the
synthetic world writes e.g. "scenario=lead_brake; event_t=8.75; town=eastleigh; synthetic lead_brake drive, ...").
A drive recorded in the closed loop (recovery data, docs/closed_loop.md) adds ``recovery=perturb`` or
``recovery=dagger`` and ``expert=A-B,C-D``: the intervals (seconds from the scene's first keyframe) in which the
expert drove. Outside them something else drove (a perturbation, the agent being trained), and such motion is
never a planning target (stp3.data.dataset masks it).

A leaf module (no torch, no HDF5): the dataset, the metrics and the writer all read it.
"""

from __future__ import annotations

import math
from typing import Dict, Optional, Sequence

# keyframe and substep times are multiples of 0.05 s, written with two decimals: a millisecond covers rounding
INTERVAL_TOLERANCE = 1e-3


def parse_description(text: str | None) -> Dict[str, str]:
    """The ``key=value`` fields of a scene description (parts separated by ";"; a key has no spaces). Parts
    without "=" are prose and ignored. "scenario=cut_in; event_t=8.50; synthetic ..." -> {"scenario": "cut_in",
    "event_t": "8.50"}."""
    out: Dict[str, str] = {}
    for part in (text or "").split(";"):
        key, eq, value = part.strip().partition("=")
        if eq and key and " " not in key.strip():
            out[key.strip()] = value.strip()
    return out


def format_intervals(intervals: Sequence[tuple]) -> str:
    """[(a, b), ...] seconds -> "a-b,c-d" with two decimals (the ``expert=`` field's value)."""
    return ",".join(f"{a:.2f}-{b:.2f}" for a, b in intervals)


def parse_intervals(text: str) -> list[tuple[float, float]]:
    """ "3.00-9.50,12.00-20.00" -> [(3.0, 9.5), (12.0, 20.0)]; "" -> [] (the expert never drove). ValueError on
    anything else (an interval must be two finite numbers a <= b)."""
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        a, sep, b = part.partition("-")
        if not sep:
            raise ValueError(f"expert interval {part!r} is not A-B")
        lo, hi = float(a), float(b)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ValueError(f"expert interval {part!r} is not two finite numbers A <= B")
        out.append((lo, hi))
    return out


def expert_intervals(text: str | None) -> Optional[list[tuple[float, float]]]:
    """The ``expert=`` intervals of a scene description, or None when it has no such field (an ordinary scene:
    the expert drove all of it). ValueError when the field is malformed."""
    fields = parse_description(text)
    if "expert" not in fields:
        return None
    return parse_intervals(fields["expert"])


def expert_drove(t0: float, t1, intervals: Optional[Sequence[tuple]]):
    """Whether the expert drove all of [t0, t1] for each t1: t0 a float, t1 (K,) array-like of seconds, intervals
    as from :func:`expert_intervals` (None: always) -> (K,) list of bool. Endpoints within INTERVAL_TOLERANCE
    count as inside."""
    t1 = [float(x) for x in t1]
    if intervals is None:
        return [True] * len(t1)
    eps = INTERVAL_TOLERANCE
    return [any(a - eps <= t0 and b + eps >= max(t0, x) for a, b in intervals) for x in t1]
