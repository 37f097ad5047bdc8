"""The closed loop on the synthetic world: the expert scores 100 (the world's drives are collision-free by
construction), constant velocity runs into a stopped vehicle at the step computed by hand, IDM vehicles stop
behind the ego, and the ego status and egomotion of the batch match the world's script."""

import math

import numpy as np
import pytest

from data_tools.closed_loop.agents import make_agent
from data_tools.closed_loop.engine import Actors, run_route
from data_tools.closed_loop.world_adapter import make_route, open_world, stopped_vehicle
from stp3.config import load_config


class _Spy:
    """A camera agent (receptive field 3) that keeps every observation and drives constant velocity."""

    name, uses_cameras, receptive_field = "spy", True, 3

    def __init__(self, cfg, seen: list):
        self.cfg, self.seen = cfg, seen
        self.cv = make_agent("constant-velocity", cfg=cfg)

    def plan(self, obs):
        self.seen.append(obs)
        return self.cv.plan(obs)


@pytest.fixture(scope="module")
def world():
    return open_world("synthetic:0", (64, 36))


@pytest.fixture(scope="module")
def straight_world():
    """A town without a bend (eastleigh), where a straight route is a straight line: hand-computed motion."""
    w = open_world("synthetic:0:eastleigh", (64, 36))
    assert w.city.warp is None
    return w


@pytest.fixture(scope="module")
def cfg():
    return load_config("tiny")


def test_expert_completes_every_scenario_with_100(world, cfg):
    expert = make_agent("expert", cfg=cfg)
    for i in range(len(world.scenarios)):  # one route per scenario of the world
        route = make_route(world, i, 5, 6.0, 6, 0.5, 2.0)
        res = run_route(world, route, expert)
        assert res["termination"] == "completed", (route.scenario, res["events"])
        assert res["scores"] == {"route_completion": 100.0, "infraction_penalty": 1.0, "driving_score": 100.0}
        assert not [e for e in res["events"] if e["type"].startswith("collision")]
        assert res["infractions"]["outside_route_lanes"] == 0.0
        # the map's stop lines all stand at traffic lights, whose states the world does not simulate
        assert res["infractions"]["stop_sign"] == "unavailable"
        # the route length is the sum of its waypoint chords, as the leaderboard measures routes
        steps = np.linalg.norm(np.diff(route.waypoints, axis=0), axis=1)
        chords = float(steps.sum())

        def left_of_route(t, route=route, steps=steps):  # (distance still to drive, distance to the goal)
            xy = route.expert_pose(t)[:2, 3]
            k = int(np.argmin(np.linalg.norm(route.waypoints - xy, axis=1)))
            return float(steps[k:].sum()), float(np.linalg.norm(xy - route.goal))

        # the expert completes (> 99 % of the route, within 10 m of the goal) when its script does: at the
        # script's end for a drive that keeps moving, earlier when the script slows to a stop near the goal
        # (lead_brake); never after the end, and one keyframe earlier the script was not there yet
        assert res["time_s"] <= route.t_end - route.t0 + 0.5 + 1e-9
        rest, gap = left_of_route(route.t0 + res["time_s"])
        assert rest <= 0.01 * chords + 1.5 and gap < 10.0  # waypoints every ~1 m
        rest, gap = left_of_route(route.t0 + res["time_s"] - 0.5)
        assert rest > 0.01 * chords - 1.5 or gap >= 10.0
        assert res["length_m"] == pytest.approx(chords, abs=1e-5) and chords <= route.path.length + 1e-9


def test_constant_velocity_hits_a_stopped_vehicle_at_the_hand_computed_step(straight_world, cfg):
    world = straight_world
    route = make_route(world, 0, 5, 6.0, 6, 0.5, 2.0, scenario="straight")
    # the straight scenario drives at 7 m/s: the ego's front closes a gap of 10.33 m after 10.33 / 7 = 1.476 s,
    # i.e. in the 30th motion substep of 0.05 s (0.35 m each: 29 * 0.35 = 10.15 < 10.33 <= 30 * 0.35 = 10.5),
    # which ends at 1.50 s after the takeover; substeps 21..30 belong to decision step 2 (each step is 10)
    gap, v = 10.33, 7.0
    assert route.expert_state(route.t0)[0] == pytest.approx(v)
    n = math.ceil(gap / (v * 0.05))
    assert n == 30
    route.actors.append(stopped_vehicle(world, route, gap, actor_id=999))
    res = run_route(world, route, make_agent("constant-velocity", cfg=cfg))
    hits = [e for e in res["events"] if e["type"] == "collision_vehicle"]
    assert hits and hits[0]["other"] == 999
    assert hits[0]["time"] == pytest.approx(n * 0.05)
    assert hits[0]["step"] == (n - 1) // 10 == 2
    assert res["infractions"]["collision_vehicle"] == 1  # pushing against it again is the same collision
    assert res["scores"]["infraction_penalty"] == pytest.approx(0.6)
    # the contact stopped the ego (no driving through), and standing still ends the route as blocked
    assert res["termination"] == "agent_blocked"
    assert res["distance_m"] == pytest.approx((n - 1) * 0.35, abs=1e-6)
    # the expert (the world's script) knows nothing of the added car either: same contact at the same step
    res_e = run_route(world, route, make_agent("expert", cfg=cfg))
    assert [e["step"] for e in res_e["events"] if e["type"] == "collision_vehicle"][:1] == [2]


def test_reactive_vehicle_stops_behind_a_standing_ego(world):
    route = make_route(world, 0, 5, 6.0, 6, 0.5, 2.0, scenario="straight")
    car = next(a for a in route.actors if a.lane is not None)
    s0 = float(car.lane_s(route.t0)[0])
    ego_xy, _ = car.lane.at([s0 + 30.0])  # the ego stands 30 m ahead on the car's lane
    sub = 0.05
    n0 = int(round(route.t0 / sub))
    result = {}
    for reactive in (False, True):
        acts = Actors(route, world, reactive, n0, sub)
        acts.push_scripted(route.t0)
        acts.start_reactive(route.t0)
        i = route.actors.index(car)
        gaps = []
        for n in range(1, 400):  # 20 s
            acts.step(route.t0 + n * sub, ego_xy[0], 0.0, 0.0)
            s_car, _ = car.lane.project(acts.latest()[0][i], 0.0, car.lane.length)
            gaps.append(s0 + 30.0 - s_car - car.size[0] / 2 - world.ego_size[0] / 2)
        result[reactive] = np.array(gaps)
    assert result[False].min() < -5.0  # the script drives through the ego
    assert result[True].min() > 0.5  # IDM keeps a gap
    assert result[True][-1] < 10.0 and acts.v[i] < 0.1  # and it has stopped behind


def test_ego_status_and_egomotion_follow_the_script(straight_world, cfg):
    """The batch's ego inputs, computed by the loop through the dataset's functions, equal the world's truth:
    7 m/s straight ahead -> speed 7, curvature 0, each past egomotion 3.5 m forward up the road's grade; the
    command is FORWARD."""
    from data_tools.closed_loop.sensors import build_batch

    world = straight_world
    route = make_route(world, 0, 5, 3.0, 6, 0.5, 2.0, scenario="straight")
    seen = []
    spy = _Spy(cfg, seen)
    run_route(world, route, spy)
    obs = seen[0]
    assert obs.speed == pytest.approx(7.0) and obs.curvature == pytest.approx(0.0, abs=1e-9)
    assert obs.command == 1 and len(obs.frames) == 3
    b = build_batch(obs.frames, obs.speed, obs.curvature, obs.command, cfg)
    H, W = cfg.image.final_dim
    assert tuple(b["image"].shape) == (1, 3, 6, 3, H, W)
    ego = b["future_egomotion"][0].numpy()
    # points of frame t seen from frame t+1: 3.5 m further back, and lower by the road's climb over 3.5 m (the
    # route's grade, as stp3 synth tilts the scenes of its location; the sample frame keeps its height)
    gx, gy, _ = route.ground
    yaw = route.headings[0]
    climb = 3.5 * (gx * math.cos(yaw) + gy * math.sin(yaw))
    assert abs(climb) > 1e-3  # the route is graded
    for t in range(2):
        assert ego[t, :3, 3] == pytest.approx([-3.5, 0.0, -climb], abs=1e-4)
    assert np.allclose(ego[2:], np.eye(4))
    # CAM_FRONT fires 5 ms after the keyframe: 3.5 cm further along; the ego body is pitched by the grade g along
    # the heading, so the rig's offset (x, z) appears in the flat sample frame at x / sqrt(1 + g^2) - z g / |n|
    k = list(cfg.image.cameras).index("CAM_FRONT")
    x_rig, _, z_rig = route.rig.cam_to_ego["CAM_FRONT"][:3, 3]
    g = climb / 3.5
    want = 0.035 + x_rig / math.sqrt(1 + g * g) - z_rig * g / math.sqrt(1 + gx * gx + gy * gy)
    assert float(b["extrinsics"][0, -1, k, 0, 3]) == pytest.approx(want, abs=1e-4)


def test_expert_replays_every_keyframe_pose_and_curvature(world, cfg):
    """Driven through the controller, the expert's plan reproduces the expert's script at every keyframe: position
    within 0.05 m, heading within 0.5 degrees, the logged curvature within 0.01 1/m, on the default routes (seed 0,
    20 s) and on turn-heavy ones; the ego status the agent is given is the script's speed and curvature."""
    expert = make_agent("expert", cfg=cfg)
    routes = [make_route(world, i, 0, 20.0, 6, 0.5, 2.0) for i in range(8)]
    routes += [
        make_route(world, i, 1, 20.0, 6, 0.5, 2.0, scenario=s)
        for i, s in enumerate(["left_turn", "right_turn"] * 2)
    ]
    turned = 0.0
    for route in routes:
        seen = []
        res = run_route(world, route, expert, frame_hook=seen.append)
        assert res["termination"] == "completed", (route.scenario, res["events"])
        assert len(seen) >= 30
        for info in seen:
            x, y, yaw, v, k, _ = route.expert_track(info["time"])
            ex, ey, eyaw, ev, ek, _ = info["ego_state"]
            assert math.hypot(ex - x, ey - y) <= 0.05, (route.name, info["time"])
            assert abs(math.degrees(eyaw - yaw)) <= 0.5, (route.name, info["time"])
            assert abs(ek - k) <= 0.01, (route.name, info["time"])
            assert info["speed"] == pytest.approx(ev, abs=1e-9) and info["curvature"] == pytest.approx(
                ek if ev >= 0.5 else 0.0, abs=1e-9
            )
        turned = max(
            turned, abs(route.expert_track(seen[-1]["time"])[2] - route.expert_track(seen[0]["time"])[2])
        )
    assert turned > math.radians(80)  # the routes do turn


def test_history_across_the_heading_wrap_keeps_the_camera_poses(world, cfg):
    """A route (the first of seed 0 found) that turns through the heading +-pi during the expert's 2 s of
    history: every camera's extrinsics equal those of the script's own poses (a wrapped yaw interpolated linearly
    would turn them round)."""
    from data_tools.synthetic.world import ground_pose, planar_pose
    from stp3.geometry import invert_pose

    def crosses(route):  # the drive crosses the wrap in the frames the network sees
        yaws = [route.expert_track(route.t0 - 1.1 + 0.05 * n)[2] for n in range(23)]
        # (heading exactly +-pi at one end counts: its wrapped value flips between pi and -pi)
        wraps = [math.pi * (2 * m + 1) for m in (-2, -1, 0, 1)]
        return any(min(yaws) - 1e-6 <= w <= max(yaws) + 1e-6 for w in wraps) and np.ptp(yaws) > 0.2

    # a 3 s turn route has the middle of its turn 0.5 s after the takeover: its start lies in the history
    turns = ("left_turn", "right_turn")
    route = next(
        r for i in range(100) for r in [make_route(world, i, 0, 3.0, 6, 0.5, 2.0, turns[i % 2])] if crosses(r)
    )
    seen = []
    spy = _Spy(cfg, seen)
    hooks = []
    run_route(world, route, spy, step_limit=1, frame_hook=hooks.append)
    # the ego's pose at any time of the history, between substeps too, has the script's heading
    pose_at = hooks[0]["pose_at"]
    for t in route.t0 - 1.1 + 0.005 * np.arange(230):
        P = pose_at(t)
        err = math.remainder(math.atan2(P[1, 0], P[0, 0]) - route.expert_track(t)[2], 2 * math.pi)
        assert abs(err) < 0.01, t
    obs = seen[0]
    cams = list(cfg.image.cameras)
    for j, frame in enumerate(obs.frames):  # keyframes t0 - 1.0, t0 - 0.5, t0
        t_key = route.t0 - 0.5 * (len(obs.frames) - 1 - j)
        x, y, yaw = route.expert_track(t_key)[:3]
        gx, gy, gz = route.ground
        key = planar_pose((x, y), yaw, gx * x + gy * y + gz)
        for n, (name, tc) in enumerate(zip(cams, world.camera_times(t_key, cams))):
            xc, yc, yawc = route.expert_track(tc)[:3]
            want = invert_pose(key) @ ground_pose((xc, yc), yawc, route.ground) @ route.rig.cam_to_ego[name]
            assert np.abs(frame.extrinsics[n] - want).max() < 2e-3, (j, name)


def test_a_plan_without_yaw_or_with_nan_is_refused_in_one_line(world, cfg):
    from stp3.errors import UserError

    route = make_route(world, 0, 5, 3.0, 6, 0.5, 2.0, scenario="straight")
    conf = cfg
    for bad in (np.zeros((6, 2)), np.full((6, 3), np.nan), np.zeros((0, 3))):

        class Bad:
            name, uses_cameras, receptive_field, cfg = "bad", False, 1, conf

            def plan(self, obs, bad=bad):
                return bad

        with pytest.raises(UserError, match="returned a plan of shape"):
            run_route(world, route, Bad(), step_limit=1)
