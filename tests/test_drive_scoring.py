"""Closed-loop scoring (stp3.metrics.closed_loop) and the engine's geometry, against hand-computed cases."""

import json
import math

import numpy as np
import pytest

from data_tools.closed_loop.engine import advance, box_overlap, follow_plan, segments_crossed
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
    json.dumps(agg, allow_nan=False)
    assert "n/a" in format_table([("mean", agg)])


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


def test_follow_plan_reaches_the_first_waypoint():
    I = np.eye(4)
    # straight: 3.5 m ahead in 0.5 s -> 7 m/s, no curvature
    v, k = follow_plan(np.array([[3.5, 0.0, 0.0]]), I, I, 7.0, 0.5)
    assert v == pytest.approx(7.0) and k == pytest.approx(0.0)
    # a point on the circle of radius 10 m to the left, 30 degrees round: arc 10 * pi / 6 in 1 s (5.24 m/s,
    # lateral acceleration 2.7 m/s^2: inside the limits)
    R, a = 10.0, math.pi / 6
    p = np.array([[R * math.sin(a), R * (1 - math.cos(a)), 0.0]])
    v, k = follow_plan(p, I, I, 5.0, 1.0)
    assert k == pytest.approx(1 / R) and v == pytest.approx(R * a)
    x, y, yaw = advance(0.0, 0.0, 0.0, v, k, 1.0)
    assert (x, y, yaw) == pytest.approx((p[0, 0], p[0, 1], a))
    # the same arc asked at 15 m/s: curvature limited to 6 m/s^2 / v^2 (and speed to +4 m/s^2 * 0.5 s)
    v, k = follow_plan(p, I, I, 15.0, R * a / 15.0)
    assert v == pytest.approx(15.0) and k == pytest.approx(6.0 / 15.0**2)
    # limits: from 2 m/s the ego gains at most 4 m/s^2 * 0.5 s; a waypoint behind means stop (within braking)
    assert follow_plan(np.array([[10.0, 0.0, 0.0]]), I, I, 2.0, 0.5)[0] == pytest.approx(4.0)
    assert follow_plan(np.array([[-1.0, 0.0, 0.0]]), I, I, 10.0, 0.5)[0] == pytest.approx(6.0)
    assert follow_plan(np.array([[-1.0, 0.0, 0.0]]), I, I, 3.0, 0.5)[0] == 0.0
