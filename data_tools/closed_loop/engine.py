"""The closed loop over one route: observe at 2 Hz, plan, follow the plan, move everybody, detect events.

Time: the world moves in substeps of 0.05 s (10 per 0.5 s keyframe interval, the synthetic world's own motion
step). At keyframe t the cameras fire at their dataset offsets (t - 35 ms .. t + 45 ms), the agent plans from
them, and the new control takes effect one substep later, at t + 0.05 s (the exposure-to-actuation latency; it
keeps the loop causal: no camera sees a motion that its own plan caused).

Controller (control.py): from its state at t + 0.05 s the ego drives the plan's own curve to the plan's first
waypoint, reaching its position, heading, speed and curvature at its time (t + 0.5 s), within physical limits;
speed and heading stay continuous. Why this and not pure pursuit + PID: the plan is replanned every
0.5 s anyway, executing its first segment exactly scores the planner instead of a controller's tuning, and the
expert (the world's own drive) is reproduced at every keyframe, pose, speed and curvature, which makes its score
a check of the loop itself (it must be 100) and its inputs those of the dataset (replay parity).

Ego status: the ego's state (speed, yaw rate) on the substep grid is its CAN bus; the network's speed and
curvature at a keyframe are read from it by the dataset's own function, as preprocessing reads the synthetic CAN
bus at the sample time. The command comes from the rear axle's progress along the route (the route is laid out
for the rear axle); the ground is the route's road grade, as in the scenes of ``stp3 synth``.

Contacts: a substep that would move the ego into a vehicle, a static object or a building that it did not touch
before is not executed (the ego stops there), the contact is registered; pedestrians do not stop the ego.
Scripted actors move on regardless (CARLA's scripted actors would be stopped by physics; ours are not).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Callable, Optional

import numpy as np

from data_tools.synthetic.scenarios import IDMParams, idm_step
from data_tools.synthetic.world import ground_pose, planar_pose, plane_z
from stp3.errors import UserError
from stp3.metrics.closed_loop import (
    BLOCKED_SPEED,
    COUNTED,
    PENALTIES,
    ROUTE_DEVIATION,
    CollisionFilter,
    RouteProgress,
    StopLineMonitor,
    route_scores,
)

from .agents import Agent, Observation
from .control import EgoState, control_period
from .sensors import camera_frame, ego_status
from .world_adapter import HISTORY_FRAMES, DriveWorld, Route, SceneView

SUBSTEPS = 10
BLOCKED_TIME = 10.0  # s below 0.1 m/s that end a route as blocked (CARLA: 180 s on routes of 1-2 km)
# the reactive vehicles' IDM: max acceleration, comfortable braking, time headway, jam gap, free-road exponent and
# hard braking once the gap is gone (the desired speed is each vehicle's scripted one)
REACTIVE_IDM = IDMParams(a_max=1.5, b=2.5, headway=1.5, gap0=2.0, delta=4.0, a_min=-8.0)


# ---------------------------------------------------------------------------------------------- geometry


def box_overlap(
    c: np.ndarray, yaw: float, half: np.ndarray, C: np.ndarray, YAW: np.ndarray, HALF: np.ndarray
) -> np.ndarray:
    """Separating-axis test of one oriented rectangle (centre (2,), yaw, half extents (2,)) against many
    (C (A, 2), YAW (A,), HALF (A, 2)) -> (A,) bool; touching counts as overlap."""
    if len(C) == 0:
        return np.zeros(0, dtype=bool)
    u = np.array([math.cos(yaw), math.sin(yaw)])
    v = np.array([-u[1], u[0]])
    U = np.stack([np.cos(YAW), np.sin(YAW)], -1)
    V = np.stack([-U[:, 1], U[:, 0]], -1)
    d = C - c
    out = np.ones(len(C), dtype=bool)
    for ax in (np.broadcast_to(u, U.shape), np.broadcast_to(v, U.shape), U, V):  # the four candidate axes
        r1 = half[0] * np.abs(ax @ u) + half[1] * np.abs(ax @ v)
        r2 = HALF[:, 0] * np.abs(np.sum(U * ax, -1)) + HALF[:, 1] * np.abs(np.sum(V * ax, -1))
        out &= np.abs(np.sum(d * ax, -1)) <= r1 + r2
    return out


def segments_crossed(p: np.ndarray, q: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """Does the move p -> q (2,) cross each segment (K, 2, 2)? (K,) bool (proper crossings: the two
    endpoints of each strictly on opposite sides of the other)."""
    if len(segs) == 0 or np.allclose(p, q):
        return np.zeros(len(segs), dtype=bool)
    a, b = segs[:, 0], segs[:, 1]

    def side(o, e, pt):
        return (e[..., 0] - o[..., 0]) * (pt[..., 1] - o[..., 1]) - (e[..., 1] - o[..., 1]) * (
            pt[..., 0] - o[..., 0]
        )

    s1, s2 = side(a, b, p), side(a, b, q)
    s3, s4 = side(p, q, a), side(p, q, b)
    return (s1 * s2 < 0) & (s3 * s4 < 0)


# ---------------------------------------------------------------------------------------------- state logs


class _Log:
    """States on the substep grid t = n * sub (n from n_first): rows of float arrays; linear interpolation."""

    def __init__(self, n_first: int, sub: float):
        self.n_first, self.sub = n_first, sub
        self.rows: list = []

    def push(self, row) -> None:
        self.rows.append(row)

    def at(self, t: float):
        f = t / self.sub - self.n_first
        i = int(np.clip(math.floor(f), 0, len(self.rows) - 1))
        j = min(i + 1, len(self.rows) - 1)
        w = float(np.clip(f - i, 0.0, 1.0))
        return [a * (1 - w) + b * w for a, b in zip(self.rows[i], self.rows[j])]


class Actors:
    """Positions of the route's actors on the substep grid: scripted, or (reactive vehicles) IDM on their lane
    w.r.t. the ego from the takeover time on."""

    def __init__(self, route: Route, world: DriveWorld, reactive: bool, n_first: int, sub: float):
        self.actors = route.actors
        self.world = world
        self.log = _Log(n_first, sub)
        self.sub = sub
        self.half = np.array([a.size[:2] / 2 for a in self.actors]).reshape(-1, 2)
        self.kind = [a.kind for a in self.actors]
        self.reactive = [i for i, a in enumerate(self.actors) if reactive and a.lane is not None]
        self.s: dict = {}
        self.v: dict = {}

    def scripted(self, t: float):
        A = len(self.actors)
        xy, yaw, sp = np.zeros((A, 2)), np.zeros(A), np.zeros(A)
        for i, a in enumerate(self.actors):
            p, y, v = a.script(t)
            xy[i], yaw[i], sp[i] = p[0], y[0], v[0]
        return xy, yaw, sp

    def push_scripted(self, t: float) -> None:
        self.log.push(self.scripted(t))

    def start_reactive(self, t: float) -> None:
        for i in self.reactive:
            a = self.actors[i]
            self.s[i] = float(a.lane_s(t)[0])
            self.v[i] = float(a.script(t)[2][0])

    def step(self, t_new: float, ego_xy: np.ndarray, ego_yaw: float, ego_speed: float) -> None:
        xy, yaw, sp = self.scripted(t_new)
        L = self.world.ego_size[0]
        n = len(self.reactive)
        v, v_goal = np.zeros(n), np.zeros(n)
        gap, v_lead = np.full((n, 1), np.inf), np.zeros((n, 1))  # the ego, when it is the vehicle's leader
        for k, i in enumerate(self.reactive):
            a = self.actors[i]
            s = self.s[i]
            v[k] = self.v[i]
            v_goal[k] = max(float(a.script(t_new)[2][0]), 0.1)
            s_p, dist = a.lane.project(ego_xy, s, s + 60.0)
            if dist < self.world.lane_half_width + self.world.ego_size[1] / 2 and s_p > s:
                gap[k, 0] = s_p - s - a.size[0] / 2 - L / 2
                _, lane_yaw = a.lane.at([s_p])
                v_lead[k, 0] = ego_speed * math.cos(ego_yaw - float(lane_yaw[0]))
        if n:
            v = idm_step(v, v_goal, gap, v_lead, self.sub, REACTIVE_IDM)
        for k, i in enumerate(self.reactive):
            a = self.actors[i]
            vk = float(v[k])
            s = min(self.s[i] + vk * self.sub, a.lane.length)
            self.s[i], self.v[i] = s, vk
            p, y = a.lane.at([s])
            xy[i], yaw[i], sp[i] = p[0], y[0], vk
        self.log.push((xy, yaw, sp))

    def latest(self):
        return self.log.rows[-1]

    def state_at(self, t: float):
        xy, yaw, _ = self.log.at(t)
        return xy, yaw


# ---------------------------------------------------------------------------------------------- one route


def run_route(
    world: DriveWorld,
    route: Route,
    agent: Agent,
    reactive: bool = False,
    frame_hook: Optional[Callable] = None,
    progress: Optional[Callable] = None,
    step_limit: Optional[int] = None,
    replay: bool = False,
    takeover: Optional[Callable[[float], Optional[Agent]]] = None,
    trace: Optional[dict] = None,
    until: Optional[float] = None,
) -> dict:
    """Drive ``route`` with ``agent``; returns the route's result (docs/closed_loop.md: scores, infractions,
    events with their step and time, termination). ``frame_hook(info)`` is called at every keyframe (videos);
    ``progress(step, max_steps)`` after every step; ``step_limit`` ends the route after that many steps
    (termination 'step_limit', no penalty: for quick looks and tests, not for scores). ``replay``: the ego drives
    the expert's script exactly while the agent still observes and plans every step (its plans are not executed:
    replay parity compares what the agent sees with the dataset's batches of the same drive).

    Recording drives (data_tools.closed_loop.collect): ``takeover(t)`` is asked at every keyframe t; an agent
    it returns (one that needs no cameras: the expert, a perturbation) drives that period instead of ``agent``,
    its control taking effect at t itself (it plans from the state at t, so no latency), while ``agent`` goes
    on observing. ``trace`` (a dict) receives the ego's substep log: ``t`` (N,) times, ``state`` (N, 6) =
    (x, y, yaw unwrapped, v, k, a), ``driver`` (N,) who produced each state from the one before ("expert" for
    the script before the takeover and for any agent named expert, else the agent's name), and ``end`` (the
    last time). ``until``: the route runs until that scene time even when completed (other terminations
    stand; termination 'until')."""
    cfg = agent.cfg
    dt = float(cfg.time.dt)
    if abs(dt - 0.5) > 1e-9:
        raise UserError(f"config time.dt={dt}: the closed loop steps the world at its 2 Hz keyframes (0.5 s)")
    R = agent.receptive_field
    if R - 1 > HISTORY_FRAMES:
        raise UserError(
            f"time.receptive_field={R}: the closed loop gives {HISTORY_FRAMES + 1} frames of history at most"
        )
    sub = dt / SUBSTEPS
    n0 = int(round(route.t0 / sub))
    n_first = n0 - (R - 1) * SUBSTEPS - 2  # covers the earliest camera exposure of the first frame
    L, Wd, ahead = world.ego_size
    half = np.array([L / 2, Wd / 2])
    bc, bh, by = world.buildings
    cameras = list(cfg.image.cameras)

    # -- history: the expert's script up to the takeover
    ego = _Log(n_first, sub)  # rows: the ego's state (x, y, yaw unwrapped, v, k, a) at each substep
    drivers: list = []  # per row: whose control produced it (the trace)
    actors = Actors(route, world, reactive, n_first, sub)
    for n in range(n_first, n0 + 1):
        t = n * sub
        ego.push(np.array(route.expert_track(t)))
        drivers.append("expert")
        actors.push_scripted(t)
    actors.start_reactive(route.t0)
    view = SceneView(route.actors, actors.state_at, route.ground)
    # until the agent's first control takes effect (one substep after the takeover) the expert's drive goes on
    pending = [EgoState(*route.expert_track((n0 + 1) * sub))]
    control = {"by": "expert"}  # who made the pending states

    def driver_name(a) -> str:
        return "expert" if a.name == "expert" else str(a.name)

    def state_at(t):
        """(x, y, yaw) of the ego at time t: between substeps linear in the log; replayed, the script's own."""
        return route.expert_track(t)[:3] if replay else ego.at(t)[:3]

    def pose_at(t):
        """The ego -> world pose at time t on the graded ground (roll and pitch of the grade), as the cameras see."""
        x, y, yaw = state_at(t)
        return ground_pose((x, y), yaw, route.ground)

    def flat_pose_at(t):
        """The sample frame at time t: yaw only, the translation kept (as preprocessing flattens the ego pose)."""
        x, y, yaw = state_at(t)
        return planar_pose((x, y), yaw, float(plane_z(route.ground, (x, y))))

    def observe(t):
        times = world.camera_times(t, cameras)
        poses = [pose_at(tc) for tc in times]
        raw = world.render(view, times, poses, route.rig, cameras)
        return camera_frame(
            raw, route.rig, cameras, poses, flat_pose_at(t), cfg, getattr(agent, "image_path", None)
        )

    def status(t):
        rows = np.array(ego.rows)
        utime = route.start_us + np.round((n_first + np.arange(len(rows))) * sub * 1e6).astype(np.int64)
        return ego_status(utime, rows[:, 3], rows[:, 3] * rows[:, 4], route.start_us + int(round(t * 1e6)))

    frames: deque = deque(maxlen=R)
    if agent.uses_cameras:
        for j in range(R - 1, 0, -1):
            frames.append(observe(route.t0 - j * dt))

    prog = RouteProgress(route.waypoints, route.headings)
    axle = RouteProgress(route.waypoints, route.headings)  # the rear axle's progress: the command's
    filt = CollisionFilter()
    stops = StopLineMonitor() if world.stop_lines is not None else None
    counts: dict = {k: 0 for k in tuple(PENALTIES) + COUNTED}
    counts["red_light"] = "unavailable"  # the world simulates no traffic-light states
    if stops is None:
        counts["stop_sign"] = "unavailable"  # no stop line of its own (stop sign) in this world's map
    events: list = []
    state = {
        "distance": 0.0,
        "blocked": 0.0,
        "n": n0,
        "step": 0,
    }
    max_steps = int(math.ceil((route.timeout - route.t0) / dt))

    def event(kind, t, xy, **extra):
        events.append(
            {
                "type": kind,
                "step": state["step"],
                "time": round(t - route.t0, 6),
                "x": round(float(xy[0]), 3),
                "y": round(float(xy[1]), 3),
                **extra,
            }
        )

    def centre_of(x, y, yaw):
        return np.array([x + ahead * math.cos(yaw), y + ahead * math.sin(yaw)])

    def substep() -> Optional[str]:
        n = state["n"]
        t_new = (n + 1) * sub
        x, y, yaw, v_old = ego.rows[-1][:4]
        nxt = pending.pop(0) if pending else EgoState(x, y, yaw, 0.0, float(ego.rows[-1][4]), 0.0)
        nx, ny, nyaw = nxt.x, nxt.y, nxt.yaw
        c_old, c_new = centre_of(x, y, yaw), centre_of(nx, ny, nyaw)
        actors.step(t_new, c_old, yaw, v_old)
        axy, ayaw, _ = actors.latest()
        solid = np.array([k != "pedestrian" for k in actors.kind], dtype=bool)
        hit_new = box_overlap(c_new, nyaw, half, axy, ayaw, actors.half)
        hit_old = box_overlap(c_old, yaw, half, axy, ayaw, actors.half)
        bld_new = box_overlap(c_new, nyaw, half, bc, by, bh)
        bld_old = box_overlap(c_old, yaw, half, bc, by, bh)
        if np.any(hit_new & ~hit_old & solid) or np.any(bld_new & ~bld_old):
            contacts, bld = hit_new | hit_old, bld_new | bld_old  # the contact happens, the move does not
            nxt = EgoState(x, y, yaw, 0.0, nxt.k, 0.0)
            nx, ny, nyaw, c_new = x, y, yaw, c_old
            pending.clear()  # standing against it until the next control
        else:
            contacts, bld = hit_new, bld_new
        moved = float(np.hypot(nx - x, ny - y))
        state["distance"] += moved
        ego.push(nxt.row())
        drivers.append(control["by"])
        state["n"] = n + 1
        axle.update(np.array([nx, ny]))
        filt.tick(t_new, c_new)
        for i in np.nonzero(contacts)[0]:
            a = route.actors[i]
            if filt.contact(t_new, a.id, a.kind, c_new):
                name = {"vehicle": "collision_vehicle", "pedestrian": "collision_pedestrian"}.get(
                    a.kind, "collision_static"
                )
                counts[name] += 1
                event(name, t_new, c_new, other=int(a.id), category=a.category)
        for b in np.nonzero(bld)[0]:
            if filt.contact(t_new, None, "static", c_new):
                counts["collision_static"] += 1
                event("collision_static", t_new, c_new, other=-1 - int(b), category="building")
        # lanes: outside the drivable area, or in a lane against the route's direction (not at junctions)
        lane = world.lane_direction(c_new)
        wrong = lane is not None and float(lane @ prog.dir[min(prog.index + 1, len(prog.dir) - 1)]) < -0.5
        prog.update(c_new, world.outside_lanes(c_new) or wrong)
        for segs, name in (
            (world.lane_dividers, "lane_divider_crossing"),
            (world.road_dividers, "road_divider_crossing"),
        ):
            nx_ = int(segments_crossed(c_old, c_new, segs).sum())
            if nx_:
                counts[name] += nx_
                event(name, t_new, c_new)
        if stops is not None:
            front = np.array([nx + (ahead + L / 2) * math.cos(nyaw), ny + (ahead + L / 2) * math.sin(nyaw)])
            d = _approach(front, world.stop_lines, world.stop_headings, nyaw)
            crossed = segments_crossed(c_old, c_new, world.stop_lines)
            k = stops.update(d, nxt.v, crossed)
            if k:
                counts["stop_sign"] += k
                event("stop_sign", t_new, c_new)
        # termination
        if until is not None:
            if t_new >= until - 1e-9:
                return "until"
        elif prog.completed(c_new):
            return "completed"
        if float(np.min(np.linalg.norm(route.waypoints - c_new, axis=1))) > ROUTE_DEVIATION:
            counts["route_deviation"] += 1
            event("route_deviation", t_new, c_new)
            return "route_deviation"
        state["blocked"] = state["blocked"] + sub if nxt.v < BLOCKED_SPEED else 0.0
        if state["blocked"] >= BLOCKED_TIME - 1e-9:
            counts["agent_blocked"] += 1
            event("agent_blocked", t_new, c_new)
            return "agent_blocked"
        if t_new >= route.timeout - 1e-9:
            counts["route_timeout"] += 1
            event("route_timeout", t_new, c_new)
            return "route_timeout"
        return None

    def expert_obs(t):
        """The observation of an agent that needs no cameras at keyframe t, with the route and the ego's state."""
        sp, cv = status(t)
        x, y, _ = state_at(t)
        cmd = route.command_at(axle.position(np.array([x, y])))
        return Observation(t, flat_pose_at(t), sp, cv, cmd, [], route, tuple(float(v) for v in ego.at(t)))

    termination = None
    while termination is None:
        t_key = state["n"] * sub
        oracle = takeover(t_key) if takeover is not None else None
        if oracle is not None:  # it plans from the state at t_key and drives from t_key on: no latency
            o_obs = expert_obs(t_key)
            o_plan = _checked(oracle, oracle.plan(o_obs))
            start = EgoState(*(float(v) for v in ego.rows[-1]))
            pending[:] = control_period(start, o_plan, o_obs.pose, dt, sub, v_present=o_obs.speed, latency=0)
            control["by"] = driver_name(oracle)
        termination = substep()  # the previous control runs on until the new one takes effect
        if termination:
            break
        speed, curv = status(t_key)
        x, y, yaw = state_at(t_key)
        command = route.command_at(axle.position(np.array([x, y])))
        if agent.uses_cameras:
            frames.append(observe(t_key))
        expert = agent.name == "expert"
        obs = Observation(
            t_key,
            flat_pose_at(t_key),
            speed,
            curv,
            command,
            list(frames),
            route if expert else None,
            tuple(float(v) for v in ego.at(t_key)) if expert else None,
        )
        if oracle is not None:  # the takeover drives this period; the agent only observed
            plan = o_plan
        elif replay:
            plan = _checked(agent, agent.plan(obs))
            pending[:] = [EgoState(*route.expert_track(t_key + j * sub)) for j in range(2, SUBSTEPS + 2)]
        else:
            plan = _checked(agent, agent.plan(obs))
            start = EgoState(*(float(v) for v in ego.rows[-1]))
            pending[:] = control_period(start, plan, obs.pose, dt, sub, v_present=speed)
            control["by"] = driver_name(agent)
        if frame_hook is not None:
            frame_hook(
                {
                    "world": world,
                    "route": route,
                    "time": t_key,
                    "step": state["step"],
                    "pose": obs.pose,
                    "plan": plan,
                    "command": command,
                    "speed": speed,
                    "curvature": curv,
                    "ego_state": tuple(float(v) for v in ego.at(t_key)),  # (x, y, yaw, v, k, a)
                    "actors": actors.state_at(t_key),
                    "frame": frames[-1] if frames else None,
                    "view": view,
                    "pose_at": pose_at,
                    "counts": dict(counts),
                    "completion": prog.percentage,
                }
            )
        for _ in range(SUBSTEPS - 1):
            termination = substep()
            if termination:
                break
        state["step"] += 1
        if progress is not None:
            progress(state["step"], max_steps)
        if termination is None and step_limit is not None and state["step"] >= step_limit:
            termination = "step_limit"
    if trace is not None:
        trace["t"] = (n_first + np.arange(len(ego.rows))) * sub
        trace["state"] = np.array(ego.rows, dtype=np.float64)
        trace["driver"] = np.array(drivers)
        trace["end"] = float(state["n"] * sub)
    completed = termination == "completed"
    counts["outside_route_lanes"] = round(prog.outside_percentage, 6)
    scores = route_scores(counts, prog.percentage, completed, prog.outside_percentage)
    return {
        "route": route.index,
        "name": route.name,
        "scenario": route.scenario,
        "agent": agent.name,
        "reactive": bool(reactive),
        "length_m": round(prog.length, 6),
        "distance_m": round(state["distance"], 6),
        "steps": state["step"],
        "time_s": round(state["n"] * sub - route.t0, 6),
        "completed": completed,
        "termination": termination,
        "scores": {k: round(float(v), 6) for k, v in scores.items()},
        "infractions": counts,
        "events": events,
    }


def _checked(agent, plan) -> np.ndarray:
    """An agent's plan as (T, 3) or (T, 5) float64, or one UserError naming the agent."""
    plan = np.asarray(plan, dtype=np.float64)
    if plan.ndim != 2 or plan.shape[1] not in (3, 5) or len(plan) < 1 or not np.all(np.isfinite(plan)):
        raise UserError(
            f"agent {agent.name} returned a plan of shape {plan.shape} or non-finite values; a plan is "
            "(T, 3) (x, y, yaw) or (T, 5) with speed and curvature"
        )
    return plan


def _approach(front: np.ndarray, lines: np.ndarray, headings: np.ndarray, yaw: float) -> np.ndarray:
    """Distance (m) from the ego's front to each stop line along the line's approach heading; NaN where the ego
    does not drive in that direction (more than 60 degrees off) or is beside the line."""
    u = np.stack([np.cos(headings), np.sin(headings)], -1)
    mid = lines.mean(1)
    d = np.sum((mid - front) * u, -1)
    lateral = np.abs((mid - front)[:, 0] * u[:, 1] - (mid - front)[:, 1] * u[:, 0])
    half_len = np.linalg.norm(lines[:, 1] - lines[:, 0], axis=1) / 2
    ok = (np.cos(yaw - headings) > 0.5) & (lateral <= half_len + 0.5)
    return np.where(ok, d, np.nan)
