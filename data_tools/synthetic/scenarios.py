"""Scenario scenes where the trivial planners are wrong: the ego reacts to a hazard, so its ground-truth future is
what a good planner should do, and driving straight on at constant speed hits someone.

Each builder returns the ego's motion along its route and the actors that make the event; the background traffic
is added afterwards by scenes.make_scene (which keeps everything collision-free against the ego's GT track).

- ``lead_brake``: a lead vehicle in the ego's lane brakes hard to a stop, waits, drives on; the ego follows (IDM).
- ``ped_crossing``: a pedestrian walks off the right sidewalk and across the road mid-block in front of the ego;
  the ego brakes to a stop before them and drives on once they have left its lane.
- ``cut_in``: a slower vehicle changes from the inner lane into the ego's lane just ahead; the ego brakes to keep
  its gap.
- ``intersection_yield``: the ego stops at the stop line of an intersection while cross traffic passes, then goes
  straight on.
- ``intersection_left`` / ``intersection_right``: the ego turns at an intersection while traffic moves through it
  (left: it waits at the stop line for a gap first).

The ego's longitudinal motion comes from :func:`idm_step` (Treiber's Intelligent Driver Model interaction term,
combined with the curvature speed limit of world.speed_profile), stepped on the motion grid against "obstacles":
arc lengths along the ego's path of things it must stay behind. ``idm_step`` is also the per-step model of the
closed loop's reactive vehicles (the full model with its free-road exponent, ``IDMParams.delta``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .world import (
    BUS,
    CAR,
    DIRS,
    EGO_CENTER_AHEAD,
    EGO_LENGTH,
    EGO_WIDTH,
    KEYFRAME_DT,
    PEDESTRIAN,
    TRUCK,
    City,
    Path,
    Track,
    edge_start,
    lane_route,
    rect_overlap,
    segment_points,
    turn_site,
)

EGO_FRONT = EGO_CENTER_AHEAD + EGO_LENGTH / 2  # rear axle -> front bumper
# the scenes built around an event, one plan_* builder each (make_plan)
EVENT_SCENARIOS = (
    "lead_brake",
    "ped_crossing",
    "cut_in",
    "intersection_yield",
    "intersection_left",
    "intersection_right",
)


@dataclass(frozen=True)
class IDMParams:
    """Intelligent Driver Model parameters (Treiber et al. 2000): comfortable acceleration / deceleration (m/s^2),
    jam gap s0 (m), time headway T (s), plus the hard braking limit and the lateral-acceleration speed limit.

    ``delta``: the free-road exponent of the full model, a = a_max (1 - (v / v_goal)^delta - (s* / s)^2); None
    (the scenarios' ego): the speed tracks v_goal at a_max / a_dec instead, capped by the interaction term alone,
    a_max (1 - (s* / s)^2)."""

    a_max: float = 1.5
    b: float = 2.0
    gap0: float = 2.5
    headway: float = 1.2
    a_min: float = -7.0
    a_dec: float = 2.5  # approach of a lower target / curve speed (delta None)
    a_lat: float = 2.0
    delta: float | None = None


def idm_step(
    v: np.ndarray,
    v_goal: np.ndarray,
    gap: np.ndarray,
    v_obstacle: np.ndarray,
    dt: float,
    p: IDMParams = IDMParams(),
) -> np.ndarray:
    """One step of the longitudinal model for K vehicles: v, v_goal (K,) m/s, gap (K, M) m to each of M obstacles
    ahead (bumper to obstacle edge; inf = none; gaps below 5 cm count as 5 cm, so a vehicle at or past contact
    brakes at a_min), v_obstacle (K, M) their speeds along the path. Returns the new speeds (K,): with
    ``p.delta`` None towards v_goal at a_max / a_dec, and never above what IDM's interaction term allows; with an
    exponent, the full model against the nearest-acting obstacle (the largest (s* / s)^2). The acceleration is
    never below a_min."""
    v = np.asarray(v, np.float64)
    dv = v[:, None] - v_obstacle
    s_star = p.gap0 + np.maximum(
        0.0, v[:, None] * p.headway + v[:, None] * dv / (2 * math.sqrt(p.a_max * p.b))
    )
    if p.delta is None:
        a_track = np.clip((np.asarray(v_goal) - v) / dt, -p.a_dec, p.a_max)
        with np.errstate(divide="ignore", invalid="ignore"):
            a_int = np.where(np.isfinite(gap), p.a_max * (1 - (s_star / np.maximum(gap, 0.05)) ** 2), np.inf)
        a = np.minimum(a_track, a_int.min(1) if a_int.shape[1] else np.inf)
    else:
        a = p.a_max * (1 - (v / np.asarray(v_goal, np.float64)) ** p.delta)
        with np.errstate(divide="ignore", invalid="ignore"):
            push = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.05)) ** 2, 0.0)
        if push.shape[1]:
            a = a - p.a_max * push.max(1)
    a = np.maximum(a, p.a_min)
    return np.maximum(v + a * dt, 0.0)


def _curve_limit(path: Path, p: IDMParams) -> tuple[np.ndarray, np.ndarray]:
    """Speed limit along the path from curvature, with the braking envelope (as world.speed_profile)."""
    ds = 0.25
    sg = np.arange(0.0, path.length + ds, ds)
    _, _, k = path.at(sg)
    vlim = np.sqrt(p.a_lat / np.maximum(np.abs(k), 1e-4))
    for m in range(len(sg) - 2, -1, -1):
        vlim[m] = min(vlim[m], math.sqrt(vlim[m + 1] ** 2 + 2 * p.a_dec * ds))
    return sg, vlim


def stop_decel(v: float, gap: float, b_start: float = 2.8, rest_gap: float = 1.0) -> float:
    """Braking for a stop line ``gap`` m ahead (inf = none): a driver brakes at the constant deceleration that
    stops the car ``rest_gap`` m before it, once that deceleration reaches ``b_start`` (m/s^2). Returns the
    acceleration (<= 0), or inf when there is nothing to brake for yet."""
    if not np.isfinite(gap):
        return math.inf
    room = gap - rest_gap
    if room <= 0.3:
        if v <= 0.0:
            return -1e9  # standing at the line: stay (the caller clips the speed at 0)
        # nearly there: brake to a stand in the room left, as hard as a car can (not instantly)
        return -min(7.0, max(v * v / (2 * max(room, 0.01)), b_start))
    need = v * v / (2 * room)
    return -need if need >= b_start else math.inf


def drive(
    path: Path,
    times: np.ndarray,
    v_des,
    obstacles: list,
    s0: float,
    v0: float,
    p: IDMParams = IDMParams(),
    stop_lines=None,
) -> np.ndarray:
    """The ego's arc length s (T,) on the time grid: desired speed ``v_des`` (scalar or (T,)), curvature limits,
    obstacles, each a pair (edge (T,), speed (T,)) of arc length along ``path`` of the nearest edge of something
    the ego's front must stay behind (np.inf where it does not matter), and ``stop_lines`` (T,): arc length of a
    stop line in force (np.inf when none), approached with :func:`stop_decel`."""
    sg, vlim = _curve_limit(path, p)
    stop_lines = np.full(len(times), np.inf) if stop_lines is None else stop_lines
    v_des = np.broadcast_to(np.asarray(v_des, np.float64), times.shape)
    edges = np.array([o[0] for o in obstacles]).reshape(len(obstacles), len(times))
    speeds = np.array([o[1] for o in obstacles]).reshape(len(obstacles), len(times))
    s = np.empty_like(times)
    s[0], v = s0, float(v0)
    for n in range(1, len(times)):
        dt = times[n] - times[n - 1]
        goal = min(float(v_des[n - 1]), float(np.interp(s[n - 1], sg, vlim)))
        gap = edges[:, n - 1] - (s[n - 1] + EGO_FRONT)
        gap = np.where(gap > -1.0, gap, np.inf)  # things behind the front bumper are not ahead any more
        v_new = float(idm_step(np.array([v]), np.array([goal]), gap[None], speeds[None, :, n - 1], dt, p)[0])
        a_stop = stop_decel(v, float(stop_lines[n - 1] - (s[n - 1] + EGO_FRONT)))
        v = max(0.0, min(v_new, v + a_stop * dt))
        s[n] = s[n - 1] + v * dt
    return s


def project(path: Path, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (T, 2) -> arc length (T,) of the nearest path sample and signed lateral offset (T,) (left > 0)."""
    d2 = ((xy[:, None, :] - path.xy[None, ::2]) ** 2).sum(-1)
    idx = np.argmin(d2, 1) * 2
    h = path.heading[idx]
    rel = xy - path.xy[idx]
    along = rel[:, 0] * np.cos(h) + rel[:, 1] * np.sin(h)
    lat = -rel[:, 0] * np.sin(h) + rel[:, 1] * np.cos(h)
    return path.s[idx] + along, lat


# ---------------------------------------------------------------------------------------------- plans


@dataclass
class Actor:
    """An agent the scenario needs: kind, size (l, w, h), its track, whether it must be kept."""

    kind: object
    size: np.ndarray
    track: Track | None = None
    static_xy: np.ndarray | None = None
    static_yaw: float = 0.0


@dataclass
class Plan:
    path: Path
    decisions: list
    s: np.ndarray  # (T,) ego arc length on the time grid
    actors: list = field(default_factory=list)
    event_time: float = 0.0  # s from scene start: when the hazard begins (brake, step onto the road, ...)
    info: dict = field(default_factory=dict)


def _sized(rng, kind) -> np.ndarray:
    return np.array(kind.size_mean) + rng.uniform(-1, 1, 3) * np.array(kind.size_jitter)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _straight_route(city: City, rng, v_max: float, duration: float):
    """The ego's route straight across the town from its border (in the outer lane; turning where a segment is
    closed)."""
    d = int(rng.integers(4))
    start = edge_start(city, d, rng)
    path, taken = lane_route(city, start, d, ["S"] * max(city.shape), city.ego_offset, lead_in=30.0)
    return path, taken


def _event_time(rng, n_samples: int) -> float:
    """Event at 30-55 % of the scene, on the motion grid."""
    T = (n_samples - 1) * KEYFRAME_DT
    return round(float(rng.uniform(0.3, 0.55) * T) / 0.05) * 0.05


def plan_lead_brake(city, rng, times, n_samples) -> Plan:
    v = float(rng.uniform(8.0, 11.0))
    path, taken = _straight_route(city, rng, v, times[-1] - times[0])
    t_ev = _event_time(rng, n_samples)
    kind = CAR if rng.random() < 0.8 else TRUCK
    size = _sized(rng, kind)
    p = IDMParams()
    s_ego0 = 10.0
    gap0 = p.gap0 + v * p.headway + float(rng.uniform(0, 4))
    s_lead0 = s_ego0 + EGO_FRONT + gap0 + size[0] / 2
    # lead: cruise, brake at 3.5-5.5 m/s^2 to a stop, wait 2-4 s, accelerate back at 1.5 m/s^2
    decel = float(rng.uniform(3.5, 5.5))
    wait = float(rng.uniform(2.0, 4.0))
    vl = np.empty_like(times)
    cur = v
    t_stop = None
    for n, t in enumerate(times):
        if t < t_ev:
            cur = v
        elif cur > 0 and t_stop is None:
            cur = max(cur - decel * 0.05, 0.0)
            if cur == 0:
                t_stop = t
        elif t_stop is not None and t > t_stop + wait:
            cur = min(cur + 1.5 * 0.05, v)
        vl[n] = cur
    s_lead = s_lead0 + np.concatenate([[0.0], np.cumsum(0.5 * (vl[1:] + vl[:-1]) * np.diff(times))])
    lead = Track(path, times, s_lead)
    s = drive(path, times, v, [(s_lead - size[0] / 2, vl)], s_ego0, v, p)
    return Plan(path, taken, s, [Actor(kind, size, lead)], t_ev, {"decel": decel})


def plan_cut_in(city, rng, times, n_samples) -> Plan:
    v = float(rng.uniform(9.0, 12.0))
    path, taken = _straight_route(city, rng, v, times[-1] - times[0])
    t_ev = _event_time(rng, n_samples)
    size = _sized(rng, CAR)
    p = IDMParams()
    s_ego0 = 10.0
    # ego at constant v until the event: where it is then, from its free drive
    s_free = s_ego0 + v * (times - times[0])
    k_ev = int(np.searchsorted(times, t_ev))
    ahead = float(
        rng.uniform(4.0, 8.0)
    )  # cutter's rear this far ahead of the ego's front when it starts moving over
    v_cut = v - float(rng.uniform(3.5, 5.5))
    dur = float(rng.uniform(2.0, 3.0))  # lane change duration
    vc = np.where(times < t_ev, v, np.maximum(v_cut, v - (v - v_cut) * (times - t_ev) / 1.5))
    sc = np.concatenate([[0.0], np.cumsum(0.5 * (vc[1:] + vc[:-1]) * np.diff(times))])
    sc = sc - sc[k_ev] + s_free[k_ev] + EGO_FRONT + ahead + size[0] / 2
    # the cutter's own path: the ego's lane shifted one lane to the left, blending into it over the change
    u0 = float(sc[k_ev])
    u1 = u0 + float(np.interp(t_ev + dur, times, sc)) - u0
    base_s = np.arange(max(0.0, float(sc[0]) - 5), min(path.length, float(sc[-1]) + 5), 0.2)
    xy, yaw, _ = path.at(base_s)
    # from the neighbouring lane on the left, or, on a one-lane street, out of the parking strip on the right
    start_off = city.lane_width if city.lanes > 1 else -(city.lane_width + city.parking) / 2
    shift = start_off * (1 - _smoothstep((base_s - u0) / (u1 - u0)))
    cxy = xy + shift[:, None] * np.stack([-np.sin(yaw), np.cos(yaw)], -1)
    cpath = Path(cxy)
    # the cutter's arc on its own path: map the along-road coordinate through the lane change geometry
    s_on = np.interp(sc, base_s, cpath.s)
    cut = Track(cpath, times, s_on)
    st = cut.state(times)
    along, lat = project(path, st["xy"])
    relevant = np.abs(lat) < EGO_WIDTH / 2 + size[1] / 2 + 0.8
    edge = np.where(relevant, along - size[0] / 2, np.inf)
    s = drive(path, times, v, [(edge, st["speed"])], s_ego0, v, p)
    return Plan(path, taken, s, [Actor(CAR, size, cut)], t_ev, {"v_cut": v_cut})


def plan_ped_crossing(city, rng, times, n_samples) -> Plan:
    v = float(rng.uniform(7.0, 10.0))
    path, taken = _straight_route(city, rng, v, times[-1] - times[0])
    s_ego0 = 10.0
    xs, ys = city.road_coords
    hw, ego_off = city.half_width, city.ego_offset
    for _ in range(50):
        t_ev = _event_time(rng, n_samples)  # the pedestrian steps off the curb
        vp = float(rng.uniform(1.2, 1.7))
        # unobstructed, the ego's centre would pass the crossing point while they walk through its lane
        t_reach = t_ev + (hw - ego_off) / vp + float(rng.uniform(-0.3, 0.5))
        s_cross = s_ego0 + v * (t_reach - times[0]) + EGO_CENTER_AHEAD
        pxy, pyaw, _ = path.at(np.array([s_cross]))
        along_x = abs(math.cos(pyaw[0])) > 0.5
        g = city.bend.inverse(pxy[0])  # grid coordinates, where the roads are straight
        along_road, cross = (g[0], xs) if along_x else (g[1], ys)
        if np.min(np.abs(cross - along_road)) > city.stop_line + 6 and 5 < along_road < city.size - 5:
            break
    else:
        raise RuntimeError("no mid-block crossing point on the route")
    h = float(pyaw[0])
    fwd = np.array([math.cos(h), math.sin(h)])
    left = np.array([-math.sin(h), math.cos(h)])
    centre = pxy[0] + left * ego_off  # road centre line at the crossing
    side = hw + city.sidewalk / 2
    a = centre - left * side - fwd * float(rng.uniform(4, 10))  # walking along the right sidewalk, towards it
    b = centre - left * side
    e = centre + left * side
    ped_path = Path(np.concatenate([segment_points(a, b, 0.2), segment_points(b, e, 0.2)]))
    size = _sized(rng, PEDESTRIAN)
    # arc length at which they step onto the road (the curb, half_width from the centre)
    s_curb = float(np.linalg.norm(b - a)) + (side - hw)
    sp = s_curb + vp * (times - t_ev)
    ped = Track(ped_path, times, np.clip(sp, 0, ped_path.length))
    st = ped.state(times)
    along, lat = project(path, st["xy"])
    # a driver brakes for someone about to enter the lane, and goes once they have left it on the far side
    near = (lat > -(EGO_WIDTH / 2 + size[1] / 2 + 1.6)) & (lat < EGO_WIDTH / 2 + size[1] / 2 + 0.8)
    edge = np.where(near, along - size[0] / 2, np.inf)
    s = drive(path, times, v, [(edge, np.zeros_like(times))], s_ego0, v)
    # where the kerb is close to the ego's lane (no parking strip) the driver brakes before they step off: the
    # event is then the start of braking, when the hazard becomes visible in the ego's motion
    vs = np.gradient(s, times)
    braking = vs < v - 0.2
    if braking.any():
        t_ev = min(t_ev, round(float(times[np.argmax(braking)]) / 0.05) * 0.05)
    return Plan(path, taken, s, [Actor(PEDESTRIAN, size, ped)], t_ev, {"ped_speed": vp})


def _turn_route(city, rng, turn: str):
    start, d, node = turn_site(city, rng, turn)
    path, taken = lane_route(city, start, d, [turn, "S"], city.ego_offset, lead_in=40.0)
    return path, taken, node, d


def _stream_candidates(city, rng, node, ego_dir: int, t_lo: float, t_hi: float, times, n: int) -> list:
    """Vehicles driving straight through intersection ``node`` on the other arms, passing its centre at times in
    [t_lo, t_hi], on the built stretch of their road through the node."""
    out = []
    centre = city.intersection(*node)
    for _ in range(n):
        # heading of the stream vehicle: mostly cross traffic, some oncoming
        arm = (ego_dir + [1, 3, 1, 3, 2][int(rng.integers(5))]) % 4
        if not (city.arm_open(*node, arm) and city.arm_open(*node, (arm + 2) % 4)):
            continue  # no straight road through the node on that axis (a T-junction's stem)
        if not city.allows(*node, arm):
            continue  # a one-way road the other way (no oncoming traffic beside the ego on a one-way road)
        off = city.ego_offset if rng.random() < 0.5 else city.inner_offset
        if city.way(*city.road(*node, arm)) and rng.random() < 0.5:
            off = -off  # a one-way road's lanes left of its centre line
        kind = [CAR, CAR, CAR, TRUCK, BUS][int(rng.integers(5))]
        size = _sized(rng, kind)
        v = float(rng.uniform(7.0, 10.0))
        dvec = DIRS[arm].astype(np.float64)
        right = np.array([dvec[1], -dvec[0]])
        a = centre - dvec * 150 + right * off
        b = centre + dvec * 150 + right * off
        lo, hi = city.open_run(*node, arm % 2)
        ax = arm % 2
        a[ax], b[ax] = (lo, hi) if dvec[ax] > 0 else (hi, lo)
        a = np.clip(a, 0.5, city.size - 0.5)
        b = np.clip(b, 0.5, city.size - 0.5)
        path = Path(city.bend(segment_points(a, b, 0.5)))
        s_c = float(project(path, city.bend(centre + right * off)[None])[0][0])
        t_c = float(rng.uniform(t_lo, t_hi))
        s = s_c + v * (times - t_c)
        if s[0] < 0 or s[-1] > path.length:
            continue
        out.append(Actor(kind, size, Track(path, times, s)))
    return out


def plan_intersection(city, rng, times, n_samples, turn: str, stop: bool) -> Plan:
    """Ego through an inner intersection (turn "S" / "L" / "R"); with ``stop`` it waits at the stop line first."""
    path, taken, node, d = _turn_route(city, rng, turn)
    v = float(rng.uniform(7.0, 10.0))
    centre = city.intersection(*node)
    dvec = DIRS[d].astype(np.float64)
    # arc length of the stop line on the ego path: stop_line before the centre along the approach
    stop_at = centre - dvec * city.stop_line + np.array([dvec[1], -dvec[0]]) * city.ego_offset
    s_line, _ = project(path, city.bend(stop_at)[None])
    s_line = float(s_line[0])
    t_ev = _event_time(rng, n_samples)
    p = IDMParams()
    if stop:
        # arrive (unobstructed, at v) at the stop line around the event time, wait 2-4 s there
        s0 = s_line - EGO_FRONT - v * (t_ev - times[0]) - 6.0
        if s0 < 0:
            raise RuntimeError("approach too short")
        first = drive(path, times, v, [], s0, v, p, stop_lines=np.full_like(times, s_line))
        t_rest = float(times[np.argmax((np.gradient(first, times) < 0.05) & (first > s0 + 5))])
        t_go = t_rest + float(rng.uniform(2.0, 4.0))
        s = drive(path, times, v, [], s0, v, p, stop_lines=np.where(times < t_go, s_line, np.inf))
        lo, hi = t_ev - 3.0, t_go
    else:
        s0 = s_line - EGO_FRONT - v * (t_ev - times[0])
        if s0 < 0:
            raise RuntimeError("approach too short")
        s = drive(path, times, v, [], s0, v, p)
        lo, hi = t_ev - 2.0, t_ev + 4.0
    # the event: the ego starts braking (for the stop line, or for the turn)
    vs = np.gradient(s, times)
    event = float(times[np.argmax(vs < v - 0.2)])
    cands = _stream_candidates(city, rng, node, d, lo, hi, times, 80)
    return Plan(path, taken, s, [], event, {"candidates": cands, "node": node})


def make_plan(city: City, rng: np.random.Generator, scenario: str, times: np.ndarray, n_samples: int) -> Plan:
    if scenario == "lead_brake":
        return plan_lead_brake(city, rng, times, n_samples)
    if scenario == "cut_in":
        return plan_cut_in(city, rng, times, n_samples)
    if scenario == "ped_crossing":
        return plan_ped_crossing(city, rng, times, n_samples)
    if scenario == "intersection_yield":
        return plan_intersection(city, rng, times, n_samples, "S", stop=True)
    if scenario == "intersection_left":
        return plan_intersection(city, rng, times, n_samples, "L", stop=True)
    if scenario == "intersection_right":
        return plan_intersection(city, rng, times, n_samples, "R", stop=False)
    raise ValueError(f"unknown event scenario {scenario!r}")


# ---------------------------------------------------------------------------------------------- CV check


def cv_collisions(
    ego: Track, key_times: np.ndarray, agent_states: list, horizon: int = 6, margin: float = 0.0
) -> np.ndarray:
    """For each keyframe present k (R >= 2 past frames needed for the speed), whether constant-velocity
    extrapolation (straight ahead at the speed of the last 0.5 s) of the ego collides with one of the agents
    within ``horizon`` keyframes. agent_states: list of (xy (K, 2), yaw (K,), half (2,)) sampled on key_times.
    Returns (K,) bool (False where no speed is known or the horizon leaves the scene)."""
    est = ego.state(key_times)
    K = len(key_times)
    out = np.zeros(K, bool)
    half_e = np.array([EGO_LENGTH / 2, EGO_WIDTH / 2])
    for k in range(1, K - horizon):
        v = float(np.linalg.norm(est["xy"][k] - est["xy"][k - 1])) / KEYFRAME_DT
        yaw = float(est["yaw"][k])
        f = np.array([math.cos(yaw), math.sin(yaw)])
        steps = np.arange(1, horizon + 1)
        c = est["xy"][k] + (v * steps * KEYFRAME_DT + EGO_CENTER_AHEAD)[:, None] * f
        yy = np.full(horizon, yaw)
        for xy, ayaw, half in agent_states:
            if np.any(
                rect_overlap(
                    c, yy, half_e, xy[k + 1 : k + 1 + horizon], ayaw[k + 1 : k + 1 + horizon], half, margin
                )
            ):
                out[k] = True
                break
    return out


def event_cv_share(scene, before: float = 1.0, after: float = 2.0, horizon: int = 6) -> tuple[int, int]:
    """(presents where constant velocity collides with an agent within ``horizon`` keyframes, presents) over the
    keyframes from ``before`` s before to ``after`` s after a world.SceneWorld's event (those with a full horizon).
    Uses the agents' truth (every agent, annotated or not)."""
    kt = scene.key_times
    states = [(st["xy"], st["yaw"], a.size[:2] / 2) for a in scene.agents for st in [a.state(kt)]]
    hit = cv_collisions(scene.ego, kt, states, horizon)
    around = (
        (kt >= scene.event_time - before)
        & (kt <= scene.event_time + after)
        & (np.arange(len(kt)) < len(kt) - horizon)
    )
    return int(hit[around].sum()), int(around.sum())
