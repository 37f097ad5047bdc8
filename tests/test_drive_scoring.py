"""Closed-loop scoring (stp3.metrics.closed_loop) and the engine's geometry, against hand-computed cases."""

import json
import math

import numpy as np
import pytest

from data_tools.closed_loop.control import A_LAT, A_MAX, B_MAX, K_MAX, EgoState, control_period
from data_tools.closed_loop.engine import box_overlap, segments_crossed
from stp3.metrics.closed_loop import (
    CollisionFilter,
    RouteProgress,
    StopLineMonitor,
    aggregate,
    format_table,
    infraction_penalty,
    route_scores,
)


def test_penalty_is_the_leaderboard_product():
    # 0.5 (pedestrian) * 0.6^2 (two vehicles) * 0.8 (stop) = 0.144, then 25 % outside the route lanes -> * 0.75
    counts = {
        "collision_pedestrian": 1,
        "collision_vehicle": 2,
        "collision_static": 0,
        "stop_sign": 1,
        "red_light": "unavailable",
        "lane_divider_crossing": 7,
    }
    assert infraction_penalty(counts) == pytest.approx(0.144)
    assert infraction_penalty(counts, 25.0) == pytest.approx(0.108)
    s = route_scores(counts, 40.0, completed=False, outside_percentage=25.0)
    assert s["route_completion"] == 40.0 and s["driving_score"] == pytest.approx(40 * 0.108)
    assert route_scores({}, 97.0, completed=True, outside_percentage=0.0)["driving_score"] == 100.0


def test_aggregate_means_the_per_route_products():
    routes = [
        {
            "scores": route_scores({"collision_pedestrian": 1}, 100, True, 0),
            "distance_m": 500.0,
            "infractions": {
                "collision_pedestrian": 1,
                "stop_sign": "unavailable",
                "outside_route_lanes": 0.0,
            },
            "completed": True,
        },
        {
            "scores": route_scores({}, 50, False, 0),
            "distance_m": 1500.0,
            "infractions": {
                "collision_pedestrian": 0,
                "stop_sign": "unavailable",
                "outside_route_lanes": 10.0,
            },
            "completed": False,
        },
    ]
    agg = aggregate(routes)
    assert agg["driving_score"] == pytest.approx(50.0)  # (100 * 0.5 + 50 * 1) / 2, not 75 * 0.75
    assert agg["route_completion"] == pytest.approx(75.0) and agg["infraction_penalty"] == pytest.approx(0.75)
    assert agg["infractions"]["collision_pedestrian"] == 1
    assert agg["infractions_per_km"]["collision_pedestrian"] == pytest.approx(0.5)  # 1 in 2 km
    assert agg["infractions"]["stop_sign"] == "unavailable"
    assert agg["infractions"]["outside_route_lanes"] == pytest.approx(5.0)
    # two routes with DS 50 and 50: every resample's mean is 50
    assert agg["driving_score_ci95"] == [50.0, 50.0]
    assert agg["route_completion_ci95"] == [50.0, 100.0]  # RC 100 and 50: resample means 50, 75 or 100
    json.dumps(agg, allow_nan=False)
    table = format_table([("mean", agg)])
    assert "n/a" in table and "DS 95 % CI [50.0, 50.0]" in table


def test_route_progress_dot_rule_window_and_outside_distance():
    wp = np.stack([np.arange(11.0), np.zeros(11)], -1)  # 10 m straight east, waypoints every metre
    p = RouteProgress(wp, np.zeros(11), window=2)
    assert p.update(np.array([0.5, 0.0])) == 0.0  # not past waypoint 1 yet
    assert p.update(np.array([1.5, 0.3])) == pytest.approx(1.0)  # past waypoint 1
    assert p.update(np.array([8.5, 0.0])) == pytest.approx(2.0)  # the window: at most 2 waypoints per update
    assert p.index == 3
    p.update(np.array([8.5, 0.0]), outside=True)  # 3 -> 5 while outside
    assert p.outside == pytest.approx(2.0) and p.total == pytest.approx(5.0)
    assert p.outside_percentage == pytest.approx(40.0)
    for _ in range(3):
        p.update(np.array([10.2, 0.0]))
    assert p.percentage == pytest.approx(100.0) and p.completed(np.array([10.2, 0.0]))
    assert not p.completed(np.array([10.2, 12.0]))  # > 99 % but 12 m from the goal


def test_collision_filter_carla_rule():
    f = CollisionFilter()
    assert f.contact(1.0, 7, "vehicle", np.zeros(2))
    f.tick(2.0, np.array([6.0, 0.0]))  # moved 6 m away: the location is forgotten, the id is not (1 s)
    assert not f.contact(2.0, 7, "vehicle", np.array([6.0, 0.0]))
    assert f.contact(2.0, 8, "vehicle", np.array([6.0, 0.0]))  # another object, far from the last one
    assert not f.contact(2.1, 9, "pedestrian", np.array([7.0, 0.0]))  # within 5 m of the last collision
    f.tick(7.5, np.array([20.0, 0.0]))  # 5.5 s later and far: both forgotten
    assert f.contact(7.5, 8, "vehicle", np.array([20.0, 0.0]))
    assert f.contact(8.0, None, "static", np.array([30.0, 0.0]))
    f.tick(8.05, np.array([30.0, 0.0]))
    assert not f.contact(8.05, None, "static", np.array([30.0, 0.0]))  # still at the same place
    assert [c["other"] for c in f.counted] == [7, 8, 8, None]


def test_stop_line_monitor():
    m = StopLineMonitor(zone=4.0)
    # approaching at 5 m/s: 6 m, 3 m (in the zone), then crossing without stopping -> one infraction
    assert m.update(np.array([6.0]), 5.0, np.array([False])) == 0
    assert m.update(np.array([3.0]), 5.0, np.array([False])) == 0
    assert m.update(np.array([-0.5]), 5.0, np.array([True])) == 1
    # stopped (0.05 m/s) inside the zone before crossing: fine
    m.update(np.array([2.0]), 0.05, np.array([False]))
    assert m.update(np.array([-0.5]), 3.0, np.array([True])) == 0


def test_box_overlap_and_crossings():
    half = np.array([2.0, 1.0])
    C = np.array([[4.0, 0.0], [4.01, 0.0], [0.0, 2.0], [0.0, 2.01], [3.5, 3.5], [3.0, 2.0]])
    H = np.array([[2.0, 1.0]] * 6)
    YAW = np.array([0.0, 0.0, 0.0, 0.0, math.pi / 4, math.pi / 4])
    got = box_overlap(np.zeros(2), 0.0, half, C, YAW, H)
    # touching along x (4.00) and y (2.00) counts; 1 cm apart does not. The 45-degree boxes: their edge facing
    # the origin box lies on x + y = cx + cy - 2.828 (3.5, 3.5 -> 4.17; 3, 2 -> 2.17), and the origin box's
    # nearest corner (2, 1) has x + y = 3: separated from the first, overlapping the second (its other axes
    # overlap too: x in [0.88, 5.12], y in [-0.12, 4.12])
    assert got.tolist() == [True, False, True, False, False, True]
    segs = np.array([[[0.0, -1.0], [0.0, 1.0]], [[5.0, -1.0], [5.0, 1.0]]])
    assert segments_crossed(np.array([-0.5, 0.0]), np.array([0.5, 0.0]), segs).tolist() == [True, False]


def _period(start, plan, v_present):
    return control_period(EgoState(*start), np.asarray(plan, float), np.eye(4), 0.5, 0.05, v_present)


def test_controller_reaches_the_first_waypoint_pose_speed_and_curvature():
    # straight at 7 m/s: the control takes effect 0.05 s after the keyframe (0.35 m on); every substep 0.35 m on,
    # the 9th state on the first waypoint, the 10th one substep beyond
    plan = [[3.5 * i, 0.0, 0.0] for i in range(1, 7)]
    out = _period((0.35, 0.0, 0.0, 7.0, 0.0), plan, 7.0)
    assert len(out) == 10
    assert [o.x for o in out] == pytest.approx([0.35 + 0.35 * (i + 1) for i in range(10)], abs=1e-6)
    assert all(o.y == pytest.approx(0.0, abs=1e-9) and o.v == pytest.approx(7.0) for o in out)
    # a circle of radius 10 m to the left at 5 m/s: waypoints every 2.5 m of arc; the ego starts on the circle
    # 0.25 m in (heading 0.025 rad) and reaches waypoint 1 with its heading, speed and curvature; in between it
    # stays on the circle (a quartic arc within a millimetre)
    R, v = 10.0, 5.0

    def on_circle(s):
        a = s / R
        return [R * math.sin(a), R * (1 - math.cos(a)), a]

    plan = [on_circle(2.5 * i) for i in range(1, 7)]
    out = _period(tuple(on_circle(0.25)) + (v, 1 / R), plan, v)
    w = out[8]
    assert (w.x, w.y, w.yaw) == pytest.approx(tuple(plan[0]), abs=1e-4)
    assert w.v == pytest.approx(v, abs=1e-6) and w.k == pytest.approx(1 / R, abs=1e-3)
    assert [math.hypot(o.x, o.y - R) for o in out] == pytest.approx([R] * 10, abs=1e-3)
    # a plan with its own speed and curvature columns (T, 5): those are what the ego arrives with
    plan5 = [p + [v, 1 / R] for p in plan]
    assert _period(tuple(on_circle(0.25)) + (v, 1 / R), plan5, v)[8].k == pytest.approx(1 / R, abs=1e-9)


def test_controller_limits():
    # from 2 m/s towards a waypoint 10 m ahead: +4 m/s^2 at most, 0.5 s -> 4 m/s
    out = _period((0.0, 0.0, 0.0, 2.0, 0.0), [[10.0 * i, 0.0, 0.0] for i in range(1, 7)], 2.0)
    assert out[-1].v == pytest.approx(4.0) and max(o.a for o in out) <= A_MAX + 1e-9
    # a waypoint behind means stop: braking at 8 m/s^2, 10 -> 6 m/s in 0.5 s; from 3 m/s to a stand
    behind = [[-1.0, 0.0, 0.0]] * 6
    assert _period((0.0, 0.0, 0.0, 10.0, 0.0), behind, 10.0)[-1].v == pytest.approx(6.0)
    out = _period((0.0, 0.0, 0.0, 3.0, 0.0), behind, 3.0)
    assert out[-1].v == 0.0 and min(o.v for o in out) >= 0.0
    assert out[-1].x == pytest.approx(3.0**2 / (2 * B_MAX), abs=1e-3)  # the braking distance
    # a circle of radius 2 m at 5 m/s: curvature limited to 6 m/s^2 / 25 = 0.24 1/m (below 0.25 at full lock)
    R = 2.0
    plan = [[R * math.sin(2.5 * i / R), R * (1 - math.cos(2.5 * i / R)), 2.5 * i / R] for i in range(1, 7)]
    out = _period((0.0, 0.0, 0.0, 5.0, 0.0), plan, 5.0)
    assert max(abs(o.k) for o in out) <= min(K_MAX, A_LAT / 25.0) + 1e-9
    assert max(abs(o.k) for o in out) == pytest.approx(0.24, abs=1e-6)


def test_bootstrap_interval_of_the_mean():
    from stp3.metrics.closed_loop import bootstrap_interval

    # two routes, 0 and 100: a resample's mean is 0, 50 or 100 with probabilities 1/4, 1/2, 1/4
    assert bootstrap_interval([0.0, 100.0]) == (0.0, 100.0)
    assert bootstrap_interval([42.0] * 5) == (42.0, 42.0)
    assert bootstrap_interval([7.0]) == (7.0, 7.0)
    # 0..99: the normal approximation, mean 49.5 +- 1.96 * 28.87 / 10
    lo, hi = bootstrap_interval(np.arange(100.0))
    assert lo < 49.5 < hi
    assert (hi - lo) / 2 == pytest.approx(1.96 * np.std(np.arange(100.0)) / 10, rel=0.1)
    assert bootstrap_interval(np.arange(100.0)) == (lo, hi)  # deterministic
