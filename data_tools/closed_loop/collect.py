"""Recovery data: drives recorded in the closed loop, written as synthetic nuScenes scenes (docs/closed_loop.md).

A planner trained on the expert's own drives never sees the states its mistakes lead to. The synthetic world
renders any pose, so a drive that leaves the script can be written like any scene and used for training, its
planning targets being the expert's recovery from there:

- :func:`perturbed_world` (``stp3 synth --recovery perturb``): in a share of the train scenes the expert drives,
  a perturbation pushes the ego off its lane, turns it or slows it for 1-2 s at a random moment, and the
  recovering expert (recovery.py) brings it back;
- :class:`DaggerSchedule` (``stp3 drive --collect DIR``): the agent drives, and every 2-4 s the expert takes
  over for the planning horizon plus the receptive field less one keyframe (so that R presents in a row, the
  first where the agent left the ego, have full expert futures), then hands back.

The drives are not reactive: the scripted actors are the scene's own, unchanged. The ego's substep log (engine
trace) becomes a :class:`RecordedTrack` (the interface of ``synthetic.world.Track``) as the scene's ego, and the
scene description gains ``recovery=perturb|dagger`` and ``expert=A-B,...``: the scene seconds in which the expert
drove (the dataset masks every planning target whose interval from the present is not inside one of them).
Perception labels of these scenes are as valid as any: the world renders and annotates whatever the ego did.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from stp3.data.description import format_intervals
from stp3.errors import UserError

from .agents import Agent, ExpertAgent, Observation
from .recovery import (
    Script,
    gap_profile,
    lateral_return,
    offset_curve,
    to_ego_frame,
    where_on,
)

EXPERT = "expert"
PERTURB_KINDS = ("shift", "rotate", "slow")
PERTURB_ATTEMPTS = 6  # draws per scene before it is left as the expert drove it
PLAN_HORIZON, RECEPTIVE_FIELD = 6, 3  # the configs' planning.horizon and time.receptive_field (keyframes)
KEYFRAME_DT = 0.5
RECORD_TAIL = 0.9  # s driven after the last keyframe (the CAN bus is written to 0.8 s after it)
A_PERTURB = 4.0  # m/s^2 of lateral acceleration beyond the script's curve a perturbation may use


# ---------------------------------------------------------------------------------------------- recorded track


class RecordedTrack:
    """A drive recorded on the engine's substep grid, with the interface of ``synthetic.world.Track``:
    ``state(t)``, ``path`` (the script's path: the route, for the CAN bus) and ``times`` (the script's time grid,
    on which the scene tabulates its actors).

    script: the scene's own ego Track (what drove before the log starts); t (N,) the log's times (s), rows
    (N, 6) = (x, y, yaw unwrapped, v, k, a). Between log times the state is linear (as the loop's cameras saw
    it); before the log, the script's; after it, the arc of the last speed and curvature."""

    def __init__(self, script, t: np.ndarray, rows: np.ndarray):
        self.script = script
        self.path = script.path
        self.times = script.times
        self.t = np.asarray(t, np.float64)
        self.rows = np.asarray(rows, np.float64)
        if len(self.t) < 2 or self.rows.shape != (len(self.t), 6):
            raise ValueError("a recorded track needs >= 2 states of (x, y, yaw, v, k, a)")

    @property
    def end(self) -> float:
        return float(self.t[-1])

    def state(self, t) -> dict:
        """t (K,) seconds -> dict xy (K, 2), yaw (K,), speed (K,), accel (K,), curvature (K,)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = np.empty((len(t), 6))
        inside = (t >= self.t[0]) & (t <= self.t[-1])
        for c in range(6):
            out[inside, c] = np.interp(t[inside], self.t, self.rows[:, c])
        before = t < self.t[0]
        if before.any():
            st = self.script.state(t[before])
            out[before] = np.column_stack([st["xy"], st["yaw"], st["speed"], st["curvature"], st["accel"]])
        after = t > self.t[-1]
        if after.any():  # on along the last arc at the last speed
            x, y, yaw, v, k, _ = self.rows[-1]
            d = v * (t[after] - self.t[-1])
            if abs(k) < 1e-9:
                xa, ya, yawa = x + d * math.cos(yaw), y + d * math.sin(yaw), np.full(len(d), yaw)
            else:
                yawa = yaw + k * d
                xa, ya = x + (np.sin(yawa) - math.sin(yaw)) / k, y - (np.cos(yawa) - math.cos(yaw)) / k
            out[after] = np.column_stack(
                [xa, ya, yawa, np.full(len(d), v), np.full(len(d), k), np.zeros(len(d))]
            )
        return {
            "xy": out[:, :2],
            "yaw": out[:, 2],
            "speed": out[:, 3],
            "accel": out[:, 5],
            "curvature": out[:, 4],
        }


def driven_intervals(
    t: np.ndarray, driver: np.ndarray, start: float, stop: float
) -> list[tuple[float, float]]:
    """The intervals (s) in [start, stop] in which the expert drove, from the engine trace: t (N,) the log's
    times, driver (N,) who produced state i from state i - 1 (state 0 and everything before it: the script, the
    expert). Touching intervals are merged."""
    out: list = []
    cur = [start, float(t[0])] if driver[0] == EXPERT else None
    for i in range(1, len(t)):
        if driver[i] == EXPERT:
            if cur is None:
                cur = [float(t[i - 1]), float(t[i])]
            else:
                cur[1] = float(t[i])
        elif cur is not None:
            out.append(tuple(cur))
            cur = None
    if cur is not None:
        out.append(tuple(cur))
    clipped = [(max(a, start), min(b, stop)) for a, b in out]
    return [(round(a, 2), round(b, 2)) for a, b in clipped if b > a + 1e-9]


def first_collision(result: dict, t0: float) -> Optional[float]:
    """Scene time (s) of a route result's first collision event, or None."""
    times = [t0 + e["time"] for e in result["events"] if e["type"].startswith("collision")]
    return min(times) if times else None


def recorded_scene(route, trace: dict, result: dict, fields: list):
    """trace: the engine's (t (N,), state (N, 6), driver (N,)); result: the route's result (its events). The
    route's scene (its actors, rig and grade unchanged) with the recorded drive as its ego: a
    synthetic.world.SceneWorld whose keyframes end before the recording does (and before a first collision:
    what follows was not anybody's to imitate), and the expert intervals (s) in it. ``fields``: (key, value)
    description fields before ``expert=``. Returns (scene world, intervals, description fields) or None when
    fewer than two keyframes remain."""
    sw = route.scene
    track = RecordedTrack(sw.ego, trace["t"], trace["state"])
    stop = track.end
    hit = first_collision(result, route.t0)
    if hit is not None:
        stop = min(stop, hit)
    keys = sw.key_times[
        sw.key_times <= stop - 0.05 + 1e-9
    ]  # the last cameras fire 45 ms after their keyframe
    if len(keys) < 2:
        return None
    new = dataclasses.replace(sw, ego=track, key_times=np.array(keys), _grid=None)
    intervals = driven_intervals(trace["t"], trace["driver"], float(keys[0]), stop)
    return new, intervals, list(fields) + [("expert", format_intervals(intervals))]


# ---------------------------------------------------------------------------------------------- perturbations


@dataclass
class PerturbSpec:
    """One perturbation: ``kind`` (shift | rotate | slow) from scene time ``start`` (a keyframe) for ``length``
    s; shift: ``magnitude`` m to the left (negative: right) of the lane; rotate: ``magnitude`` rad of heading
    (left positive), reached at a constant extra curvature over the stretch; slow: braking at ``rate`` m/s^2
    down to ``magnitude`` x the script's speed."""

    kind: str
    start: float
    length: float
    magnitude: float
    rate: float = 0.0

    def describe(self) -> str:
        """The description's ``perturb=`` value, e.g. "shift:+1.20m@6.00+1.50s"."""
        what = {
            "shift": f"{self.magnitude:+.2f}m",
            "rotate": f"{math.degrees(self.magnitude):+.1f}deg",
            "slow": f"{self.magnitude:.2f}x",
        }[self.kind]
        return f"{self.kind}:{what}@{self.start:.2f}+{self.length:.2f}s"


class PerturbAgent(Agent):
    """Drives a perturbation (PerturbSpec) through the same controller as every agent: its plan (T, 5), from the
    ego's exact state, is the script's longitudinal behaviour with a lateral target (shift), a heading ramp
    (rotate), or the script's lane at a falling speed (slow). Not the expert: what it drives is never a target."""

    name = "perturb"

    def __init__(self, cfg, spec: PerturbSpec):
        super().__init__(cfg)
        self.spec = spec
        self._script = None
        self._v_start = None

    def plan(self, obs: Observation) -> np.ndarray:
        if self._script is None:
            self._script = obs.route.script()
        script, spec, t = self._script, self.spec, obs.time
        state = obs.state[:4]
        s_e, d0, psi0, sdot0 = where_on(script, t, state)
        v = max(float(state[3]), 0.5)
        if self._v_start is None:
            self._v_start = v
        T, dt = self.horizon, self.dt
        sub = 50
        h = dt / sub
        tau = h * np.arange(T * sub + 1)
        idx = sub * np.arange(1, T + 1)
        tk = t + dt * np.arange(1, T + 1)
        if spec.kind == "slow":
            floor = spec.magnitude * script.speed(t + tau)
            sdot = np.maximum(sdot0 - spec.rate * tau, np.minimum(floor, sdot0))
            s_grid = s_e + np.concatenate([[0.0], np.cumsum(0.5 * h * (sdot[1:] + sdot[:-1]))])
            s_k, sdot_k = s_grid[idx], sdot[idx]
            lateral = lateral_return(script, s_e, d0, psi0, v)
        else:
            g, r, _ = gap_profile(
                float(script.arc([t])[0]) - s_e, float(script.speed([t])[0]) - sdot0, script.speed(t + tau), h
            )
            s_k, sdot_k = script.arc(tk) - g[idx], script.speed(tk) - r[idx]
            if spec.kind == "shift":
                ell = max(1.5, self._v_start * spec.length / 4.0)
                lateral = lateral_return(script, s_e, d0, psi0, v, spec.magnitude, ell, A_PERTURB)
            else:
                rate = spec.magnitude / max(self._v_start * spec.length, 1.0)  # rad per m of path
                lateral = _HeadingRamp(d0, psi0, spec.magnitude, rate)
        d, d1, d2 = lateral(s_k - s_e)
        return to_ego_frame(offset_curve(script, s_k, d, d1, d2, sdot_k), obs.pose)


@dataclass
class _HeadingRamp:
    """d(sigma) whose heading against the path goes from psi0 to ``target`` (rad) at ``rate`` rad per metre,
    then holds: d' = tan(psi). Called with sigma (K,) m -> d, d', d'' (K,) each."""

    d0: float
    psi0: float
    target: float
    rate: float

    def __call__(self, sigma):
        sigma = np.maximum(np.asarray(sigma, np.float64), 0.0)
        c = math.copysign(abs(self.rate), self.target - self.psi0) if self.target != self.psi0 else 0.0
        reach = abs(self.target - self.psi0) / abs(c) if c else 0.0
        on = np.minimum(sigma, reach)
        psi = self.psi0 + c * on
        if c:
            d = self.d0 + (np.log(np.cos(self.psi0)) - np.log(np.cos(psi))) / c
        else:
            d = np.full_like(sigma, self.d0)
        d = d + math.tan(self.target if c else self.psi0) * (sigma - on)
        d1 = np.tan(psi)
        d2 = np.where(sigma < reach, c / np.cos(psi) ** 2, 0.0)
        return d, d1, d2


def draw_perturbation(
    rng: np.random.Generator, script: Script, key_times: np.ndarray
) -> Optional[PerturbSpec]:
    """A random perturbation of a scene with keyframes at key_times (K,) s: a kind, a start keyframe after the loop's 2 s of history where the
    script moves (>= 2 m/s over the stretch and a second after it: a perturbation at a standstill does nothing)
    and that leaves the stretch plus the planning horizon before the scene's last keyframe, a stretch of 1, 1.5
    or 2 s (rotate: 1 s, as a heading held for longer drifts the ego out of its lane), a side and a size (shift
    0.5-1.5 m, rotate 5-15 degrees, slow to 30-60 % of the speed at 2-3.5 m/s^2). None when the scene has no
    such keyframe."""
    kind = PERTURB_KINDS[int(rng.integers(len(PERTURB_KINDS)))]
    length = KEYFRAME_DT * int(rng.integers(2, 5))
    if kind == "rotate":
        length = 2 * KEYFRAME_DT
    last = float(key_times[-1]) - length - PLAN_HORIZON * KEYFRAME_DT

    def moving(t):
        return float(np.min(script.speed(np.linspace(t, t + length + 1.0, 11)))) >= 2.0

    starts = [float(t) for t in key_times if 2.0 <= t <= last + 1e-9 and moving(float(t))]
    side = 1.0 if rng.random() < 0.5 else -1.0
    size = rng.random()
    start = starts[int(rng.integers(len(starts)))] if starts else None
    if start is None:
        return None
    if kind == "shift":
        return PerturbSpec(kind, start, length, side * (0.5 + 1.0 * size))
    if kind == "rotate":
        return PerturbSpec(kind, start, length, side * math.radians(5.0 + 10.0 * size))
    return PerturbSpec(kind, start, length, 0.3 + 0.3 * size, 2.0 + 1.5 * rng.random())


def _cfg():
    from stp3.config import load_config

    return load_config("tiny")  # the expert's horizon and keyframe interval only


def perturbed_drive(world, route, spec: PerturbSpec, cfg=None) -> tuple[dict, dict]:
    """Drive ``route`` (a scene's route, world_adapter.scene_route) with the recovering expert, ``spec``'s
    perturbation driving its stretch; every control takes effect at its keyframe (no latency: neither needs
    cameras), so the expert's intervals end and start exactly at the stretch. -> (result, trace)."""
    from .engine import run_route

    cfg = cfg or _cfg()
    expert, perturb = ExpertAgent(cfg), PerturbAgent(cfg, spec)
    end = spec.start + spec.length

    def takeover(t):
        return perturb if spec.start - 1e-9 <= t < end - 1e-9 else expert

    trace: dict = {}
    result = run_route(world, route, expert, takeover=takeover, trace=trace, until=route.t_end + RECORD_TAIL)
    return result, trace


MAX_OFFSET = 2.0  # m: a perturbed drive stays within about a lane of its own
RECOVERED = (0.3, math.radians(3.0), 6.0)  # m, rad within s after the handback (or by the scene's end)


def acceptable(result: dict, trace: dict, script: Script, spec: PerturbSpec) -> bool:
    """(trace: the engine's t (N,), state (N, 6).) A perturbed drive worth keeping: it ran to its end without touching anything or leaving the lanes, never
    more than MAX_OFFSET from its lane, and was back (offset and heading error within RECOVERED) 6 s after the
    handback or at the scene's end, whichever comes first."""
    if result["termination"] != "until" or result["infractions"]["outside_route_lanes"] != 0.0:
        return False
    if [e for e in result["events"] if e["type"].startswith("collision")]:
        return False
    t, rows = trace["t"], trace["state"]
    back = min(spec.start + spec.length + RECOVERED[2], float(t[-1]) - 1.0)
    pick = np.nonzero(
        (t >= spec.start - 1e-9) & (np.abs(t / KEYFRAME_DT - np.round(t / KEYFRAME_DT)) < 1e-6)
    )[0]
    for i in pick:
        _, d, psi, _ = where_on(script, float(t[i]), rows[i, :4])
        if abs(d) > MAX_OFFSET:
            return False
        if t[i] >= back - 1e-9 and (abs(d) > RECOVERED[0] or abs(psi) > RECOVERED[1]):
            return False
    return True


def perturb_scene(world, sc, rng: np.random.Generator, cfg=None) -> Optional[PerturbSpec]:
    """Perturb one scene of a world's truth (a truth.SceneTruth) in place: up to PERTURB_ATTEMPTS draws until a
    drive is acceptable; its recorded drive replaces the scene's ego and its description gains recovery=perturb,
    perturb=<spec> and expert=<intervals>. Returns the spec, or None (the scene is left as it was)."""
    from .world_adapter import scene_route

    cfg = cfg or _cfg()
    sw = sc.world
    route = scene_route(world, sw, sc.rig, sw.index, sc.name, sc.scenario, sw.start_us, 6, 0.5, 2.0)
    script = route.script()
    for _ in range(PERTURB_ATTEMPTS):
        spec = draw_perturbation(rng, script, sw.key_times)
        if spec is None:
            return None
        result, trace = perturbed_drive(world, route, spec, cfg)
        if not acceptable(result, trace, script, spec):
            continue
        rec = recorded_scene(route, trace, result, [("recovery", "perturb"), ("perturb", spec.describe())])
        if rec is None or len(rec[0].key_times) != len(sw.key_times):
            continue
        sc.world, sc.fields = rec[0], tuple(sc.fields) + tuple(rec[2])
        return spec
    return None


def perturbed_world(summary, fraction: float, progress=None) -> dict:
    """Perturb ``fraction`` (0..1) of the train scenes of a world's truth (truth.build_world's WorldSummary) in
    place, deterministically per world seed (the scenes are chosen and drawn with their own generators, so the
    world's other scenes are unchanged: a world's val split is the same with and without recovery data).
    Returns {scene name: PerturbSpec description or None (no acceptable draw)}."""
    from .world_adapter import open_world

    if not (isinstance(fraction, (int, float)) and 0.0 <= fraction <= 1.0):
        raise UserError(f"--recovery-fraction {fraction} out of range: use a share of the scenes in 0..1")
    train = [sc for sc in summary.scenes if sc.split == "train"]
    n = int(round(fraction * len(train)))
    if n == 0:
        return {}
    town = summary.city.town
    spec = f"synthetic:{summary.seed}" + (f":{town}" if not town.startswith("seed-") else "")
    world = open_world(spec, summary.image_size)
    order = np.random.default_rng([summary.seed, 23]).permutation(len(train))
    chosen = sorted(order[:n].tolist())
    cfg = _cfg()
    out = {}
    for j, k in enumerate(chosen):
        sc = train[k]
        got = perturb_scene(world, sc, np.random.default_rng([summary.seed, 23, sc.world.index]), cfg)
        out[sc.name] = got.describe() if got else None
        if progress:
            progress(j + 1, len(chosen))
    return out


def generate_perturbed_world(out_dir, fraction: float, jpeg_quality: int = 90, progress=None, **world_kwargs):
    """``synthetic.generate_world`` with recovery data: the world of ``world_kwargs`` (truth.build_world's
    arguments) with ``fraction`` of its train scenes perturbed (:func:`perturbed_world`), written as a dataroot
    at ``out_dir`` (absent or empty; written beside it and renamed). Returns (WorldSummary, {scene: spec})."""
    import time
    from pathlib import Path

    from data_tools.synthetic.truth import build_world
    from data_tools.synthetic.writer import write_world
    from stp3.errors import check_writable

    t0 = time.time()
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"output folder {out} exists and is not empty: remove it or choose another --out")
    if not (isinstance(fraction, (int, float)) and 0.0 <= fraction <= 1.0):
        raise UserError(f"--recovery-fraction {fraction} out of range: use a share of the scenes in 0..1")
    check_writable(out.parent if str(out.parent) else Path("."))
    summary = build_world(dataroot=out, **world_kwargs)
    specs = perturbed_world(summary, fraction)
    write_world(summary, out, jpeg_quality, progress)
    summary.seconds = time.time() - t0
    return summary, specs


# ---------------------------------------------------------------------------------------------- DAgger


class DaggerSchedule:
    """When the expert takes over an agent's drive: after 2-4 s of the agent (from ``t0``), for ``window``
    keyframes, again and again until ``stop``; drawn once from ``rng``. Called at a keyframe t: the expert
    (ExpertAgent) or None (the agent drives)."""

    def __init__(self, expert: Agent, rng: np.random.Generator, t0: float, stop: float, window: int):
        self.expert = expert
        self.windows: list = []
        t = t0
        while True:
            t += KEYFRAME_DT * int(rng.integers(4, 9))
            if t >= stop - 1e-9:
                break
            self.windows.append((round(t, 2), round(t + window * KEYFRAME_DT, 2)))
            t += window * KEYFRAME_DT

    def __call__(self, t: float) -> Optional[Agent]:
        return self.expert if any(a - 1e-9 <= t < b - 1e-9 for a, b in self.windows) else None


def dagger_drive(
    world, route, agent: Agent, seed: int, progress=None, frame_hook=None
) -> tuple[dict, dict, list]:
    """Drive ``route`` with ``agent`` and the expert's takeovers (DaggerSchedule, drawn from (seed, route index))
    to the scene's end -> (result, trace, takeover windows)."""
    from .engine import run_route

    T, R = int(agent.cfg.planning.horizon), int(agent.cfg.time.receptive_field)
    sched = DaggerSchedule(
        ExpertAgent(agent.cfg),
        np.random.default_rng([seed, 29, route.index]),
        route.t0,
        route.t_end - T * KEYFRAME_DT,
        T + R - 1,
    )
    trace: dict = {}
    result = run_route(
        world,
        route,
        agent,
        takeover=sched,
        trace=trace,
        until=route.t_end + RECORD_TAIL,
        progress=progress,
        frame_hook=frame_hook,
    )
    return result, trace, sched.windows


def train_scene_names(version: str, n: int) -> list[str]:
    """n scene names of the devkit's train list of ``version`` (recorded drives are training data: no val)."""
    from nuscenes.utils import splits

    from data_tools.check import CAN_BLACKLIST

    names = (
        list(splits.mini_train)
        if version == "v1.0-mini"
        else [s for s in splits.train if int(s[-4:]) not in CAN_BLACKLIST]
    )
    if n > len(names):
        raise UserError(f"{version} has {len(names)} train scene names; {n} recorded routes do not fit")
    return names[:n]


def write_recordings(world, recordings: list, out_dir, version: str = "v1.0-trainval", progress=None) -> list:
    """Write recorded scenes as a nuScenes dataroot at ``out_dir`` (absent or empty; written beside it and
    renamed): recordings = [(route, scene world, description fields)], all train scenes. Returns the scene
    names."""
    from data_tools.synthetic.truth import SceneTruth, Tokens

    from .world_adapter import write_scenes

    names = train_scene_names(version, len(recordings))
    tok = Tokens(world.seed)
    scenes = [
        SceneTruth(
            name=name,
            token=tok("scene", name),
            split="train",
            location=sw.location,
            scenario=route.scenario,
            world=sw,
            rig=route.rig,
            town=world.city.town,
            fields=tuple(fields),
        )
        for name, (route, sw, fields) in zip(names, recordings)
    ]
    write_scenes(world, scenes, out_dir, version, progress)
    return names


__all__ = [
    "DaggerSchedule",
    "PerturbAgent",
    "PerturbSpec",
    "RecordedTrack",
    "dagger_drive",
    "draw_perturbation",
    "generate_perturbed_world",
    "driven_intervals",
    "perturb_scene",
    "perturbed_drive",
    "perturbed_world",
    "recorded_scene",
    "write_recordings",
]
