"""Scene assembly: the ego's drive for a scenario and the traffic around it, on a town of world.py.

``make_world_scenes`` draws all scenes of a world (what ``stp3 synth`` writes), ``make_scene`` one of them (the
closed loop's routes too): the ego's route and motion for a basic scenario here, for an event scenario from
scenarios.make_plan; then ``_populate`` adds the scenario's actors and the background traffic (moving, stopped and
parked vehicles, pedestrians, barriers), all without collisions against the ego's track and each other.
"""

from __future__ import annotations

import math

import numpy as np

from .scenarios import EVENT_SCENARIOS, cv_collisions, make_plan
from .world import (
    BARRIER,
    BUS,
    CAR,
    CONE,
    DIRS,
    DT,
    EGO_CENTER_AHEAD,
    EGO_LENGTH,
    EGO_WIDTH,
    KEYFRAME_DT,
    LOCATIONS,
    PEDESTRIAN,
    TRUCK,
    Agent,
    City,
    Path,
    SceneWorld,
    Track,
    edge_start,
    lane_route,
    rect_overlap,
    scene_ground,
    segment_points,
    speed_profile,
    turn_site,
)

# draws of a scene before giving up: an event scenario is redrawn until constant velocity fails around its event
# (the intersection ones succeed in about one draw of eight on some towns)
SCENE_ATTEMPTS = 60

BASIC_SCENARIOS = ("straight", "left_turn", "right_turn", "random")
SCENARIOS = BASIC_SCENARIOS + EVENT_SCENARIOS


def _time_grid(n_samples: int, pre: float, post: float) -> np.ndarray:
    return np.arange(-pre, (n_samples - 1) * KEYFRAME_DT + post + DT, DT)


def make_scene(
    city: City,
    rng: np.random.Generator,
    index: int,
    name: str,
    location: str,
    n_samples: int,
    scenario: str,
    start_us: int,
) -> SceneWorld:
    """Ego route + agents for one scene. ``scenario`` in SCENARIOS."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; use one of {SCENARIOS}")
    pre, post = 1.0, 1.0  # seconds of motion before the first / after the last keyframe (sweeps, cameras)
    times = _time_grid(n_samples, pre, post)
    duration = times[-1] - times[0]
    nx, ny = city.shape
    ego_offset = city.ego_offset  # the outer (kerb-side) lane
    plan = None
    if scenario in EVENT_SCENARIOS:
        plan = make_plan(city, rng, scenario, times, n_samples)
        path, taken, s = plan.path, plan.decisions, plan.s
    elif scenario == "straight":
        v = 7.0
        d = int(rng.integers(4))
        start = edge_start(city, d, rng)
        path, taken = lane_route(city, start, d, ["S"] * max(nx, ny), ego_offset, lead_in=30.0)
        s0 = 10.0
        s = s0 + v * (times - times[0])
    elif scenario in ("left_turn", "right_turn"):
        v = 4.0
        turn = "L" if scenario == "left_turn" else "R"
        # start one block before an inner intersection, turn there, mid-scene
        (i, j), d, _ = turn_site(city, rng, turn)
        path, taken = lane_route(city, (i, j), d, [turn, "S"], ego_offset, lead_in=40.0)
        # arc length of the turn's middle: where heading has changed by 45 degrees
        h = np.abs(path.heading - path.heading[0])
        s_mid = float(path.s[np.argmax(h >= np.pi / 4)])
        t_mid = 0.5 * (n_samples - 1) * KEYFRAME_DT
        s = s_mid + v * (times - t_mid)
    else:
        start = (int(rng.integers(nx)), int(rng.integers(ny)))
        d = int(rng.choice([k for k in range(4) if city.exit_open(*start, k)]))
        turns = list(rng.choice(["S", "L", "R"], size=2 * max(nx, ny), p=[0.4, 0.3, 0.3]))
        path, taken = lane_route(city, start, d, turns, ego_offset, lead_in=30.0)
        # target speeds change every few seconds; sometimes a stop of 1.5-3 s
        target = np.empty_like(times)
        tcur = times[0]
        level = rng.uniform(5, 10)
        while tcur <= times[-1]:
            seg = rng.uniform(2.0, 4.0)
            m = (times >= tcur) & (times < tcur + seg)
            target[m] = level
            tcur += seg
            level = 0.0 if (rng.random() < 0.3 and level > 0) else rng.uniform(3, 11)
        s = speed_profile(path, times, target, s0=30.0, v0=float(target[0]) * 0.6)
    if s[-1] > path.length - 1.0 or s[0] < 0:
        raise RuntimeError(f"scene {name}: route too short for {duration:.1f} s (city too small)")
    ego = Track(path, times, s)
    scene = SceneWorld(
        index=index,
        name=name,
        location=location,
        scenario=scenario,
        ego=ego,
        agents=[],
        key_times=np.arange(n_samples) * KEYFRAME_DT,
        start_us=start_us,
        decisions=taken,
        event_time=plan.event_time if plan else None,
    )
    _populate(scene, city, rng, times, plan)
    return scene


def _populate(scene: SceneWorld, city: City, rng: np.random.Generator, times: np.ndarray, plan=None) -> None:
    """The scenario's actors (all of them, or RuntimeError), its candidate actors chosen greedily for the
    keyframes where constant velocity would hit them, then moving vehicles, parked vehicles, pedestrians and
    barriers near the ego's route; all without collisions against the ego's track and each other."""
    est = scene.ego.state(times)
    ego_c = est["xy"] + EGO_CENTER_AHEAD * np.stack([np.cos(est["yaw"]), np.sin(est["yaw"])], -1)
    placed = [(ego_c, est["yaw"], np.array([EGO_LENGTH / 2, EGO_WIDTH / 2]))]
    agents = []
    nx, ny = city.shape
    xs, ys = city.road_coords
    near = city.bend.inverse(est["xy"][:: max(1, len(times) // 8)])  # in grid coordinates

    def try_add(kind, size, colour, track=None, xy=None, yaw=0.0, parked=False, margin=0.6):
        ag = Agent(
            index=len(agents) + 1,
            kind=kind,
            size=size,
            colour=colour,
            track=track,
            static_xy=xy,
            static_yaw=yaw,
            parked=parked,
        )
        st = ag.state(times)
        half = size[:2] / 2
        for c, y, h in placed:
            # bounding circles first: most pairs are far apart at all times
            if np.min(np.sum((c - st["xy"]) ** 2, -1)) > (np.hypot(*h) + np.hypot(*half) + margin) ** 2:
                continue
            if np.any(rect_overlap(c, y, h, st["xy"], st["yaw"], half, margin)):
                return False
        placed.append((st["xy"], st["yaw"], half))
        agents.append(ag)
        return True

    def sized(kind):
        return np.array(kind.size_mean) + rng.uniform(-1, 1, 3) * np.array(kind.size_jitter)

    def colour(kind):
        return tuple(int(c) for c in kind.colours[int(rng.integers(len(kind.colours)))])

    if plan is not None:
        for act in plan.actors:
            if not try_add(
                act.kind,
                act.size,
                colour(act.kind),
                track=act.track,
                xy=act.static_xy,
                yaw=act.static_yaw,
                margin=0.3,
            ):
                raise RuntimeError(f"scene {scene.name}: scenario actor collides with the ego")
        cands = plan.info.get("candidates", [])
        kt = scene.key_times

        def cv_hits(act):
            st = act.track.state(kt)
            return cv_collisions(scene.ego, kt, [(st["xy"], st["yaw"], act.size[:2] / 2)])

        covered = np.zeros(len(kt), bool)
        hits = [cv_hits(a) for a in cands]
        for _ in range(8):  # greedy: the candidate that adds most newly covered keyframes, if it fits
            gains = [int((h & ~covered).sum()) for h in hits]
            if not gains or max(gains) == 0:
                break
            k = int(np.argmax(gains))
            act = cands.pop(k)
            h = hits.pop(k)
            if try_add(act.kind, act.size, colour(act.kind), track=act.track, margin=0.6):
                covered |= h
        # the point of the scene: constant velocity must hit one of the actors somewhere around the event
        acts = agents[:]
        states = [(st["xy"], st["yaw"], a.size[:2] / 2) for a in acts for st in [a.state(kt)]]
        hit = cv_collisions(scene.ego, kt, states)
        # (most presents within [-1, +2] s of the event, counting those with a full 3 s future)
        around = (
            (kt >= plan.event_time - 1.0) & (kt <= plan.event_time + 2.0) & (np.arange(len(kt)) < len(kt) - 6)
        )
        if hit[around].sum() <= around.sum() / 2:
            raise RuntimeError(f"scene {scene.name}: constant velocity hits nothing around the event")

    # moving vehicles: inner lanes, random routes starting close to the ego's positions; about a third of them
    # stop for a while in traffic (vehicle.stopped), so that the moving / stopped / parked shares are nuScenes-like
    for _ in range(26):
        p = near[int(rng.integers(len(near)))]
        i = int(np.clip(np.argmin(np.abs(xs - p[0])) + rng.integers(-1, 2), 0, nx - 1))
        j = int(np.clip(np.argmin(np.abs(ys - p[1])) + rng.integers(-1, 2), 0, ny - 1))
        d = int(rng.integers(4))
        if not city.leads(i, j, d):
            continue
        kind = rng.choice([CAR, CAR, CAR, CAR, TRUCK, BUS])
        turns = list(rng.choice(["S", "L", "R"], size=max(nx, ny)))
        lead_in = float(rng.uniform(0, 30))
        # on one-way roads, half the vehicles keep to the lanes left of the centre line (drawn only in towns
        # with one-way roads: the others' traffic stays what it was)
        side = -1 if city.one_way and rng.random() < 0.5 else 1
        path, _ = lane_route(city, (i, j), d, turns, city.inner_offset, lead_in=lead_in, one_way_side=side)
        v = rng.uniform(4, 10)
        target = np.full(len(times), v)
        if rng.random() < 0.35:
            t_stop = rng.uniform(times[0], times[-1])
            target[(times >= t_stop) & (times < t_stop + rng.uniform(2.0, 6.0))] = 0.0
        s = speed_profile(path, times, target, s0=float(rng.uniform(0, 20)), v0=v)
        if s[-1] > path.length - 1:
            continue
        try_add(kind, sized(kind), colour(kind), track=Track(path, times, s))
    # parked vehicles along the parking strips of roads near the ego
    hw = city.half_width
    for _ in range(16 if city.parking > 0 else 0):
        p = near[int(rng.integers(len(near)))]
        horizontal = rng.random() < 0.5
        side = rng.choice([-1.0, 1.0])
        # parked in the direction of the traffic beside them (on a one-way road, its direction on both kerbs)
        if horizontal:
            k_road = int(np.argmin(np.abs(ys - p[1])))
            x = p[0] + rng.uniform(-50, 50)
            xy = np.array([x, ys[k_road] + side * (hw - city.parking / 2)])
            yaw = 0.0 if (city.way(0, k_road) or -side) > 0 else math.pi
            along, cross = x, xs
        else:
            k_road = int(np.argmin(np.abs(xs - p[0])))
            y = p[1] + rng.uniform(-50, 50)
            xy = np.array([xs[k_road] + side * (hw - city.parking / 2), y])
            yaw = math.pi / 2 if (city.way(1, k_road) or side) > 0 else -math.pi / 2
            along, cross = y, ys
        if np.min(np.abs(cross - along)) < city.stop_line + 3.0 or not (5 < along < city.size - 5):
            continue
        if not city.built_at(0 if horizontal else 1, k_road, along):
            continue
        size = sized(CAR)
        size[1] = min(size[1], city.parking - 0.4 + 0.5)
        xy, yaw = city.bend(xy), float(city.bend.heading(xy, yaw))
        try_add(CAR, size, colour(CAR), xy=xy, yaw=yaw, parked=True, margin=0.3)
    # pedestrians: walk on sidewalks between block corners and cross at crosswalks
    a = hw + city.sidewalk / 2
    for _ in range(16):
        p = near[int(rng.integers(len(near)))]
        i = int(np.argmin(np.abs(xs - p[0])))
        j = int(np.argmin(np.abs(ys - p[1])))
        sx, sy = rng.choice([-1, 1]), rng.choice([-1, 1])
        pts = [city.intersection(i, j) + a * np.array([sx, sy])]
        for _step in range(3):
            move = int(rng.integers(3))
            if move == 0:
                sx = -sx  # cross the north/south arm
            elif move == 1:
                sy = -sy  # cross the east/west arm
            else:  # walk along the block side to the neighbouring intersection's corner
                if rng.random() < 0.5 and city.inside(i + sx, j):
                    i, sx = i + sx, -sx
                elif city.inside(i, j + sy):
                    j, sy = j + sy, -sy
            pts.append(city.intersection(i, j) + a * np.array([sx, sy]))
        path = Path(
            city.bend(np.concatenate([segment_points(pts[k], pts[k + 1], 0.2) for k in range(len(pts) - 1)]))
        )
        if path.length < 5:
            continue
        v = 0.0 if rng.random() < 0.15 else rng.uniform(1.0, 1.6)
        s0 = float(rng.uniform(0, max(0.1, path.length - v * (times[-1] - times[0]) - 1)))
        s = s0 + v * (times - times[0])
        if s[-1] > path.length:
            continue
        try_add(PEDESTRIAN, sized(PEDESTRIAN), colour(PEDESTRIAN), track=Track(path, times, s), margin=0.3)
    # barriers and cones in parking strips near intersections
    for _ in range(5 if city.parking > 0 else 0):
        p = near[int(rng.integers(len(near)))]
        i = int(np.argmin(np.abs(xs - p[0])))
        j = int(np.argmin(np.abs(ys - p[1])))
        kind = BARRIER if rng.random() < 0.6 else CONE
        arm = int(rng.integers(4))
        if not city.arm_open(i, j, arm):
            continue
        dvec = DIRS[arm].astype(np.float64)
        right = np.array([dvec[1], -dvec[0]])
        xy = (
            city.intersection(i, j)
            + dvec * (city.stop_line + rng.uniform(2, 10))
            + right * (hw - city.parking / 2)
        )
        yaw = math.atan2(dvec[1], dvec[0]) + (math.pi / 2 if kind is BARRIER else 0.0)
        if kind is BARRIER:
            yaw = math.atan2(dvec[1], dvec[0])  # along the curb
        xy, yaw = city.bend(xy), float(city.bend.heading(xy, yaw))
        try_add(kind, sized(kind), colour(kind), xy=xy, yaw=yaw, margin=0.2)
    scene.agents = agents


def make_world_scenes(
    city: City,
    rng: np.random.Generator,
    names: list,
    n_samples: int,
    scenarios: list,
    base_us: int = 1_533_151_603_547_590,
    grades: dict | None = None,
) -> list:
    """All scenes of a world; scene k's location cycles through LOCATIONS; ``grades`` (location -> (gx, gy))
    tilts each location's ground (the canvas centre stays at z = 0)."""
    scenes = []
    for k, (name, sc) in enumerate(zip(names, scenarios)):
        start_us = base_us + k * 3_600_000_000  # an hour apart
        for attempt in range(SCENE_ATTEMPTS):
            try:
                scenes.append(
                    make_scene(city, rng, k, name, LOCATIONS[k % len(LOCATIONS)], n_samples, sc, start_us)
                )
                scenes[-1].ground = scene_ground(grades, scenes[-1].location, city.size)
                break
            except RuntimeError:
                if attempt == SCENE_ATTEMPTS - 1:
                    raise
    return scenes
