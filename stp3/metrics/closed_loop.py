"""Closed-loop scores after the CARLA leaderboard (1.0): events of a driven route -> route completion, infraction
penalty, driving score; per route and aggregated. Pure functions and small state machines over numbers: no
world, no renderer (the engine in ``data_tools.closed_loop`` feeds them). docs/closed_loop.md defines every
number and cites the leaderboard files these rules follow.

Per route (CARLA ``statistics_manager.compute_route_statistics``)::

    RC  = 100 when the route is completed, else the % of the route's length passed (RouteCompletionTest)
    IP  = prod_j p_j ** n_j  *  (1 - outside% / 100)        p: PENALTIES below; outside%: OutsideRouteLanesTest
    DS  = RC * IP

Aggregate (``compute_global_statistics``): the mean of RC, IP and DS over the routes (DS is the mean of the
per-route products, not the product of the means), plus infraction counts and counts per driven km.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

# Leaderboard 1.0 penalty coefficients (leaderboard/utils/statistics_manager.py, PENALTY_*).
PENALTIES = {
    "collision_pedestrian": 0.50,
    "collision_vehicle": 0.60,
    "collision_static": 0.65,
    "red_light": 0.70,
    "stop_sign": 0.80,
}
# events that are counted and reported but carry no penalty factor (the leaderboard has none for them either:
# lane invasions are not scored; a timeout, a blocked agent and a route deviation end the route, which costs
# route completion)
COUNTED = (
    "lane_divider_crossing",
    "road_divider_crossing",
    "route_timeout",
    "agent_blocked",
    "route_deviation",
)
INFRACTIONS = tuple(PENALTIES) + COUNTED + ("outside_route_lanes",)

# scenario_runner atomic_criteria.py constants
COLLISION_RADIUS = 5.0  # CollisionTest: two collisions within this distance (m) count as one
COLLISION_MAX_ID_TIME = 5.0  # CollisionTest: the same object again within this time (s) counts once
COMPLETION_PERCENTAGE = 99.0  # RouteCompletionTest.PERCENTAGE_THRESHOLD
COMPLETION_DISTANCE = 10.0  # RouteCompletionTest.DISTANCE_THRESHOLD (m from the goal)
ROUTE_DEVIATION = 30.0  # InRouteTest offroad_max (m)
BLOCKED_SPEED = 0.1  # ActorSpeedAboveThresholdTest speed_threshold (m/s)


# ---------------------------------------------------------------------------------------------- route progress


class RouteProgress:
    """RouteCompletionTest and the distance bookkeeping of OutsideRouteLanesTest over one route.

    waypoints (M, 2) world xy along the route (about 1 m apart, the first at the start, the last at the goal),
    headings (M,) rad. ``update(xy, outside)`` moves the passed-waypoint index forward: waypoint m is passed when
    the vehicle lies ahead of the plane through it along its heading (dot product > 0), looking at most
    ``window`` waypoints ahead of the current index. The route length passed while ``outside`` is true adds to
    the outside distance. Returns the newly passed route length (m).
    """

    def __init__(self, waypoints: np.ndarray, headings: np.ndarray, window: int = 2):
        self.wp = np.asarray(waypoints, dtype=np.float64)
        h = np.asarray(headings, dtype=np.float64)
        self.dir = np.stack([np.cos(h), np.sin(h)], -1)
        seg = np.linalg.norm(np.diff(self.wp, axis=0), axis=1)
        self.accum = np.concatenate([[0.0], np.cumsum(seg)])
        self.window = int(window)
        self.index = 0
        self.total = 0.0  # route length passed (m)
        self.outside = 0.0  # of which while outside the route lanes (m)

    @property
    def length(self) -> float:
        return float(self.accum[-1])

    @property
    def percentage(self) -> float:
        """Route completion (%) of the waypoints passed so far."""
        return 100.0 * float(self.accum[self.index]) / max(self.length, 1e-9)

    @property
    def outside_percentage(self) -> float:
        """Outside-lanes distance as % of the route length passed (OutsideRouteLanesTest's percentage)."""
        return 100.0 * self.outside / self.total if self.total > 0 else 0.0

    def update(self, xy: np.ndarray, outside: bool = False) -> float:
        xy = np.asarray(xy, dtype=np.float64)
        start = self.index
        for m in range(self.index + 1, min(self.index + self.window + 1, len(self.wp))):
            if float((xy - self.wp[m]) @ self.dir[m]) > 0:
                self.index = m
        new = float(self.accum[self.index] - self.accum[start])
        self.total += new
        if outside:
            self.outside += new
        return new

    def position(self, xy: np.ndarray) -> float:
        """Arc length (m from the start) of the point (2,) along the route: the last passed waypoint's, plus the
        point's projection onto the segment after it (clamped to the segment)."""
        i = min(self.index, len(self.wp) - 2)
        if i < 0:
            return 0.0
        seg = self.wp[i + 1] - self.wp[i]
        n = float(np.linalg.norm(seg))
        if n < 1e-12:
            return float(self.accum[i])
        along = float((np.asarray(xy, dtype=np.float64) - self.wp[i]) @ seg) / n
        return float(self.accum[i]) + min(max(along, 0.0), n)

    def completed(self, xy: np.ndarray) -> bool:
        """RouteCompletionTest's success: more than 99 % passed and within 10 m of the goal."""
        return (
            self.percentage > COMPLETION_PERCENTAGE
            and float(np.linalg.norm(np.asarray(xy, dtype=np.float64) - self.wp[-1])) < COMPLETION_DISTANCE
        )


# ---------------------------------------------------------------------------------------------- collisions


@dataclass
class CollisionFilter:
    """CollisionTest's rule that turns raw contacts into counted collisions.

    A contact (time s, other object id, its class, the ego's location) is ignored when it is with the object of
    the last counted collision less than 5 s after it, or when the ego is within 5 m of the last counted
    collision's location; ``tick`` forgets that location once the ego is more than 5 m away and the id after 5 s.
    Static objects (id None) never set the remembered id, as in CARLA (id 0).
    """

    last_id: Optional[int] = None
    last_time: Optional[float] = None
    last_location: Optional[np.ndarray] = None
    counted: list = field(default_factory=list)

    def tick(self, time: float, location: np.ndarray) -> None:
        location = np.asarray(location, dtype=np.float64)
        if (
            self.last_location is not None
            and np.linalg.norm(location - self.last_location) > COLLISION_RADIUS
        ):
            self.last_location = None
        if self.last_id is not None and time - self.last_time > COLLISION_MAX_ID_TIME:
            self.last_id = None

    def contact(self, time: float, other_id: Optional[int], kind: str, location: np.ndarray) -> bool:
        """Register a raw contact; True when it counts as a collision (then appended to ``counted``).
        kind: 'vehicle' | 'pedestrian' | 'static'."""
        location = np.asarray(location, dtype=np.float64)
        if other_id is not None and other_id == self.last_id:
            return False
        if (
            self.last_location is not None
            and np.linalg.norm(location - self.last_location) <= COLLISION_RADIUS
        ):
            return False
        self.last_time = time
        self.last_location = location
        if other_id is not None:
            self.last_id = other_id
        self.counted.append({"time": float(time), "other": other_id, "kind": kind})
        return True


# ---------------------------------------------------------------------------------------------- stop lines


@dataclass
class StopLineMonitor:
    """RunningStopTest in its simplest form: crossing a stop line without having been slower than 0.1 m/s while
    inside its approach zone (``zone`` m before the line) is one stop infraction."""

    zone: float = 4.0
    min_speed: dict = field(default_factory=dict)  # stop line index -> lowest speed seen in its zone

    def update(self, approach_distances: np.ndarray, speed: float, crossed: np.ndarray) -> int:
        """approach_distances (L,) m from the ego's front to each line, measured along the line's approach
        direction (negative once past, NaN where the ego is not approaching it); crossed (L,) bool: the ego
        crossed line l during this step. Returns the number of new infractions."""
        n = 0
        for li in np.nonzero(
            np.isfinite(approach_distances) & (approach_distances >= 0) & (approach_distances <= self.zone)
        )[0]:
            self.min_speed[int(li)] = min(self.min_speed.get(int(li), math.inf), float(speed))
        for li in np.nonzero(crossed)[0]:
            if self.min_speed.pop(int(li), math.inf) >= BLOCKED_SPEED:
                n += 1
        return n


# ---------------------------------------------------------------------------------------------- scores


def infraction_penalty(counts: dict, outside_percentage: float = 0.0) -> float:
    """prod_j p_j ** n_j over PENALTIES (missing / 'unavailable' counts are 0), times (1 - outside% / 100)."""
    p = 1.0
    for name, coef in PENALTIES.items():
        n = counts.get(name, 0)
        if isinstance(n, (int, float)) and n > 0:
            p *= coef**n
    return p * max(0.0, 1.0 - float(outside_percentage) / 100.0)


def route_scores(counts: dict, route_completion: float, completed: bool, outside_percentage: float) -> dict:
    """{'route_completion', 'infraction_penalty', 'driving_score'} of one route (percent, fraction, percent)."""
    rc = 100.0 if completed else float(np.clip(route_completion, 0.0, 100.0))
    ip = infraction_penalty(counts, outside_percentage)
    return {"route_completion": rc, "infraction_penalty": ip, "driving_score": max(rc * ip, 0.0)}


def bootstrap_interval(
    values, level: float = 0.95, resamples: int = 10000, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values`` (n,): the mean over ``resamples`` resamplings of
    the n values with replacement, its (1 - level) / 2 and (1 + level) / 2 quantiles. Deterministic (``seed``),
    so results files stay byte-identical across runs; (mean, mean) for fewer than two values."""
    v = np.asarray(values, dtype=np.float64)
    if len(v) < 2:
        m = float(v.mean()) if len(v) else 0.0
        return m, m
    idx = np.random.default_rng(seed).integers(0, len(v), size=(resamples, len(v)))
    means = v[idx].mean(1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def aggregate(routes: list[dict]) -> dict:
    """Mean scores over routes (each a dict with 'scores', 'infractions', 'distance_m'), each with its bootstrap
    95 % interval over the routes ('<score>_ci95': [lo, hi]), and infraction totals / per km driven.
    'unavailable' infractions stay 'unavailable' when every route has them so."""
    n = len(routes)
    out: dict = {"routes": n}
    for key in ("driving_score", "route_completion", "infraction_penalty"):
        vals = [r["scores"][key] for r in routes]
        out[key] = float(np.mean(vals)) if n else 0.0
        out[f"{key}_ci95"] = list(bootstrap_interval(vals))
    km = sum(float(r.get("distance_m", 0.0)) for r in routes) / 1000.0
    out["distance_km"] = km
    totals, per_km = {}, {}
    for name in INFRACTIONS:
        vals = [r["infractions"].get(name, 0) for r in routes]
        nums = [v for v in vals if isinstance(v, (int, float))]
        if n and not nums:
            totals[name] = per_km[name] = "unavailable"
            continue
        if name == "outside_route_lanes":  # a percentage per route: report the mean
            totals[name] = float(np.mean(nums)) if nums else 0.0
            continue
        totals[name] = int(sum(nums))
        per_km[name] = float(totals[name] / km) if km > 0 else 0.0
    out["infractions"] = totals
    out["infractions_per_km"] = per_km
    out["completed"] = int(sum(bool(r.get("completed")) for r in routes))
    return out


def format_table(rows: list[tuple[str, dict]]) -> str:
    """Plain-text table of (name, aggregate or route result) rows: DS, RC, IP and the infraction counts
    ('n/a' where the world cannot produce the event, e.g. stop lines without a lane graph); an aggregate row ends
    with the bootstrap 95 % interval of its DS."""
    cols = (
        ("DS", "driving_score", "{:.1f}"),
        ("RC", "route_completion", "{:.1f}"),
        ("IP", "infraction_penalty", "{:.3f}"),
        ("ped", "collision_pedestrian", "{}"),
        ("veh", "collision_vehicle", "{}"),
        ("static", "collision_static", "{}"),
        ("outside%", "outside_route_lanes", "{:.1f}"),
        ("lane.x", "lane_divider_crossing", "{}"),
        ("stop", "stop_sign", "{}"),
        ("red", "red_light", "{}"),
        ("timeout", "route_timeout", "{}"),
        ("blocked", "agent_blocked", "{}"),
        ("dev", "route_deviation", "{}"),
    )
    width = max([len(name) for name, _ in rows] + [5])
    lines = [f"{'':<{width}}" + "".join(f"{c:>10}" for c, _, _ in cols)]
    for name, r in rows:
        scores = r.get("scores", r)
        cells = []
        for _, key, fmt in cols:
            v = scores[key] if key in scores else r["infractions"].get(key, 0)
            cells.append("n/a" if isinstance(v, str) else fmt.format(v))
        ci = r.get("driving_score_ci95")  # aggregates carry the interval of their mean DS
        tail = f"   DS 95 % CI [{ci[0]:.1f}, {ci[1]:.1f}]" if ci else ""
        lines.append(f"{name:<{width}}" + "".join(f"{x:>10}" for x in cells) + tail)
    return "\n".join(lines)
