"""The recovering expert (data_tools/closed_loop/recovery.py) against independent truth: on its script it is the
script (the world Track's own states at t + k dt); from a hand-built state 1 m left of a straight lane with its
heading 10 degrees off, the plan's poses are those of its own curve (positions, headings and curvatures by finite
differences), and the ego driven by the controller from that state converges to the lane within the stated
distance with bounded curvature; longitudinally it never gets ahead of the script's position."""

import math

import numpy as np
import pytest

from data_tools.closed_loop.control import A_LAT, K_MAX, EgoState, control_period
from data_tools.closed_loop.recovery import K_LIMIT, Script, recover, recovery_plan
from data_tools.synthetic.world import Path, Track, fillet_polyline, planar_pose, speed_profile

DT, SUB, T = 0.5, 0.05, 6


def straight_script(v: float = 7.0, seconds: float = 40.0) -> tuple[Script, Track]:
    """A lane along +x (y = 0) driven at constant speed v from x = 10."""
    path = Path(np.stack([np.linspace(0.0, 400.0, 2001), np.zeros(2001)], -1))
    times = np.arange(-1.0, seconds + 1e-9, 0.05)
    track = Track(path, times, 10.0 + v * (times - times[0]))
    return Script.from_track(track), track


def turning_script() -> tuple[Script, Track]:
    """A lane with a 90-degree left turn of radius 12 m and a speed profile with a stop (as the world's random
    drives have)."""
    path = Path(fillet_polyline([(0.0, 0.0), (80.0, 0.0), (80.0, 120.0)], [12.0]))
    times = np.arange(-1.0, 30.0 + 1e-9, 0.05)
    target = np.where((times > 5.0) & (times < 15.0), 0.0, 8.0)
    track = Track(path, times, speed_profile(path, times, target, s0=5.0, v0=6.0))
    return Script.from_track(track), track


def script_plan(track: Track, t: float, pose: np.ndarray) -> np.ndarray:
    """The script replayed at t + k dt in the frame of ``pose``: (T, 5), computed from the Track directly."""
    st = track.state(t + DT * np.arange(1, T + 1))
    c, s = pose[0, 0], pose[1, 0]
    d = st["xy"] - pose[:2, 3]
    x, y = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    yaw = np.angle(np.exp(1j * (st["yaw"] - math.atan2(s, c))))
    return np.stack([x, y, yaw, st["speed"], st["curvature"]], -1)


@pytest.mark.parametrize("make", [straight_script, turning_script])
def test_on_its_script_the_plan_is_the_script(make):
    script, track = make()
    worst = 0.0
    for t in np.arange(0.0, 25.0, 0.5):
        st = track.state([t])
        state = (st["xy"][0, 0], st["xy"][0, 1], st["yaw"][0], st["speed"][0])
        pose = planar_pose(st["xy"][0], float(st["yaw"][0]))
        worst = max(
            worst,
            float(np.max(np.abs(recovery_plan(script, t, state, pose, T, DT) - script_plan(track, t, pose)))),
        )
    assert worst < 1e-9


@pytest.mark.parametrize("heading_deg", [10.0, -10.0])
def test_from_one_metre_left_and_ten_degrees_off_the_plan_is_its_own_smooth_curve(heading_deg):
    script, track = straight_script()
    t = 5.0
    x = float(track.state([t])["xy"][0, 0])
    yaw = math.radians(heading_deg)
    rec = recover(script, t, (x, 1.0, yaw, 7.0), T, DT)
    assert rec.d0 == pytest.approx(1.0, abs=1e-9) and rec.psi0 == pytest.approx(yaw, abs=1e-9)
    w = rec.lateral.omega
    # the lane is straight: the curve is y(x') = (1 + (tan(psi) + w) x') exp(-w x') with x' = x - x0
    xs = rec.states[:, 0] - x
    want_y = (1.0 + (math.tan(yaw) + w) * xs) * np.exp(-w * xs)
    assert np.allclose(rec.states[:, 1], want_y, atol=1e-9)
    # heading and curvature are the curve's own: finite differences of the dense curve
    e = 1e-3
    for x1, yaw1, k1 in rec.states[:, [0, 2, 4]]:
        xp = np.array([x1 - e, x1, x1 + e]) - x
        yp = (1.0 + (math.tan(yaw) + w) * xp) * np.exp(-w * xp)
        dy, ddy = (yp[2] - yp[0]) / (2 * e), (yp[2] - 2 * yp[1] + yp[0]) / e**2
        assert yaw1 == pytest.approx(math.atan(dy), abs=1e-6)
        assert k1 == pytest.approx(ddy / (1 + dy * dy) ** 1.5, abs=1e-5)
    # bounded: the curvature limit and the lateral acceleration at the plan's speed
    assert np.all(np.abs(rec.states[:, 4]) <= K_LIMIT + 1e-9)
    assert np.all(rec.states[:, 3] ** 2 * np.abs(rec.states[:, 4]) <= 5.0 + 1e-9)


@pytest.mark.parametrize("heading_deg", [10.0, -10.0])
def test_driven_by_the_controller_it_converges_to_the_lane_within_the_stated_distance(heading_deg):
    """The ego starts 1 m left of the lane with its heading 10 degrees off and is driven by the loop's controller,
    replanning every 0.5 s: beyond the distance the first plan states (the offset below 5 cm) it stays within
    5 cm of the lane and within 0.5 degrees of its heading; curvature and lateral acceleration stay within the
    controller's limits all the way."""
    script, track = straight_script()
    t = 5.0
    x0 = float(track.state([t])["xy"][0, 0])
    ego = EgoState(x0, 1.0, math.radians(heading_deg), 7.0, 0.0)
    settle = recover(script, t, (ego.x, ego.y, ego.yaw, ego.v), T, DT).lateral.settle_distance(0.05)
    assert 10.0 < settle < 80.0
    log = []
    for _ in range(24):  # 12 s
        pose = planar_pose((ego.x, ego.y), ego.yaw)
        plan = recovery_plan(script, t, (ego.x, ego.y, ego.yaw, ego.v), pose, T, DT)
        states = control_period(ego, plan, pose, DT, SUB, ego.v, latency=0)
        log += states[:-1]
        ego, t = states[-2], t + DT  # the state at the first waypoint's time: the next keyframe
    xs = np.array([s.x for s in log])
    ys = np.array([s.y for s in log])
    yaws = np.array([s.yaw for s in log])
    ks = np.array([s.k for s in log])
    vs = np.array([s.v for s in log])
    past = xs - x0 >= settle
    assert past.sum() > 20
    assert np.all(np.abs(ys[past]) <= 0.05) and np.all(np.abs(np.degrees(yaws[past])) <= 0.5)
    assert np.all(np.abs(ks) <= K_MAX + 1e-9) and np.all(vs**2 * np.abs(ks) <= A_LAT + 1e-6)
    assert abs(ys[-1]) < 0.01


def test_it_never_gets_ahead_of_the_script_and_catches_up_from_behind():
    script, track = straight_script(v=7.0)
    t = 5.0
    x_scr = float(track.state([t])["xy"][0, 0])
    # 6 m behind and 2 m/s faster than the script: closing in, it slows down before reaching it
    for gap, v in ((6.0, 9.0), (6.0, 7.0), (1.0, 12.0), (0.3, 7.0)):
        rec = recover(script, t, (x_scr - gap, 0.0, 0.0, v), T, DT)
        ahead = rec.states[:, 0] - track.state(t + DT * np.arange(1, T + 1))["xy"][:, 0]
        assert np.all(ahead <= 1e-9), (gap, v, ahead)
        assert np.all(np.diff(rec.states[:, 0]) >= 0.0)  # never reversing
    # from behind at the script's speed it catches up (the gap shrinks), at most 3 m/s faster
    rec = recover(script, t, (x_scr - 6.0, 0.0, 0.0, 7.0), T, DT)
    gaps = track.state(t + DT * np.arange(1, T + 1))["xy"][:, 0] - rec.states[:, 0]
    assert np.all(np.diff(gaps) < 0) and gaps[-1] < 4.0 and np.all(rec.states[:, 3] <= 7.0 + 3.0 + 1e-9)
    # placed ahead of its script, it falls back behind it
    rec = recover(script, t, (x_scr + 2.0, 0.0, 0.0, 7.0), T, DT)
    lead = rec.states[:, 0] - track.state(t + DT * np.arange(1, T + 1))["xy"][:, 0]
    assert lead[-1] < 0.15 and np.all(np.diff(lead) <= 1e-9)


def test_behind_a_script_that_stops_it_stops_at_or_behind_the_script():
    script, track = turning_script()
    t = 10.0  # the script stands still from about 8.2 to 15 s
    st = track.state([t])
    s_scr = float(np.interp(t, track.times, track.s))
    xy, yaw, _ = track.path.at(np.array([s_scr - 3.0]))
    rec = recover(script, t, (xy[0, 0], xy[0, 1], float(yaw[0]), 2.0), T, DT)
    s_plan = [script.project(p, s_scr - 10, s_scr + 10)[0] for p in rec.states[:, :2]]
    s_script = np.interp(t + DT * np.arange(1, T + 1), track.times, track.s)
    assert np.all(np.array(s_plan) <= s_script + 1e-6)
    assert np.all(np.diff(s_plan) >= -1e-9) and s_plan[-1] > s_scr - 3.0 + 1.0  # it creeps up to the script
    assert st["speed"][0] == 0.0 and np.all(rec.states[:, 3] <= 2.0 + 1e-9)
