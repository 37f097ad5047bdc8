"""The ego's controller: it drives the plan's own curve to the plan's first waypoint, arriving there at its time
with the waypoint's heading, speed and curvature, starting from the ego's actual state, within physical limits.

One control period: the plan comes at keyframe t (plan origin = the ego's pose at t), the new control takes
effect one substep later, at t + sub (exposure-to-actuation latency: no camera sees a motion its own plan
caused), and runs until t + dt + sub, when the next plan's control takes over. Speed and heading are continuous;
the curvature is continuous within a period and may jump where a new control takes over (the new plan steers at
once: a curve pinned to the old curvature overshoots the curvature limit where the road bends just after a
keyframe):

- geometry: the quartic Hermite curve from the ego's pose at t + sub to the first waypoint's position, heading and
  curvature (tangent lengths = the chord, the usual choice that keeps the curve close to arc-length
  parametrised); past the waypoint the curve goes on as the arc of the waypoint's curvature;
- speed: the cubic s(tau) that starts with the ego's speed and reaches the curve's end at the waypoint's time with
  the waypoint's speed (a plan that stops: constant deceleration to a stop at the curve's end); past the waypoint,
  the waypoint's acceleration;
- the waypoint's speed, acceleration and curvature are the plan's own where the agent gives them (a (T, 5) plan
  with speed and curvature columns, as the expert's script has them), otherwise central differences over the
  plan's poses, the present pose first (the synthetic world defines its own ego's speed and curvature the same
  way: ``np.gradient`` of arc length over time and of heading over arc length).

The motion is integrated in micro-steps along the curve's curvature (exact arcs), with the limits applied at
every micro-step: acceleration 4 m/s^2, braking 8 m/s^2, speed 20 m/s, curvature 0.2 1/m and lateral
acceleration 6 m/s^2; no reversing. Where the plan is feasible nothing is clipped and the ego reaches the
waypoint's pose exactly; where it is not, the ego does what the limits allow. A first waypoint beside or behind
the ego means stop: the ego brakes at up to 8 m/s^2 keeping its curvature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# K_MAX: a small car's rear axle at full lock (the synthetic ego, a Renault Zoe: 10.6 m turning circle, 2.59 m
# wheelbase -> about 3.9 m rear-axle radius)
A_MAX, B_MAX, V_MAX, K_MAX, A_LAT = 4.0, 8.0, 20.0, 0.25, 6.0
MICRO = 10  # integration micro-steps per substep
MIN_DS = (
    0.05  # m: below this between plan poses the plan stands still (curvature 0, as the CAN bus below 0.5 m/s)
)


@dataclass
class EgoState:
    """The ego's rear axle in the world: position (m), heading (rad, unwrapped), speed (m/s), curvature (1/m),
    acceleration (m/s^2)."""

    x: float
    y: float
    yaw: float
    v: float
    k: float
    a: float = 0.0

    def row(self) -> np.ndarray:
        """(6,) = (x, y, yaw, v, k, a)."""
        return np.array([self.x, self.y, self.yaw, self.v, self.k, self.a])


def plan_states(plan: np.ndarray, dt: float, v_present: float) -> np.ndarray:
    """plan (T, 3) (x, y, yaw) or (T, 5) (x, y, yaw, speed, curvature) rear-axle poses at dt, 2 dt, ... in the
    present ego frame, v_present the ego's speed at the plan's origin -> (T, 6) (x, y, yaw unwrapped, speed,
    curvature, acceleration).

    Missing speed / curvature come from central differences over the poses with the present pose (0, 0, 0)
    first: speed = d(arc)/dt with arc the cumulative length of the arcs between consecutive poses (the chord
    lengthened by the heading change), curvature = d(yaw)/d(arc) (0 where the plan
    moves less than MIN_DS between poses); acceleration = d(speed)/dt, the present speed first."""
    plan = np.asarray(plan, dtype=np.float64)
    T = len(plan)
    P = np.vstack([np.zeros((1, 3)), plan[:, :3]])
    yaw = np.unwrap(P[:, 2])
    times = dt * np.arange(T + 1)
    # arc lengths between consecutive poses: the chord, lengthened as the arc of their heading change
    half = np.clip(np.abs(np.diff(yaw)) / 2, 0.0, 1.5)
    arc = np.linalg.norm(np.diff(P[:, :2], axis=0), axis=1) * np.where(
        half > 1e-9, half / np.sin(np.maximum(half, 1e-9)), 1.0
    )
    s = np.concatenate([[0.0], np.cumsum(arc)])
    if plan.shape[1] >= 5:
        v, k = plan[:, 3], plan[:, 4]
    else:
        v = np.gradient(s, times)[1:]
        # central differences at waypoints 1..T (one-sided at the last)
        a, b = np.arange(T), np.minimum(np.arange(2, T + 2), T)
        ds = s[b] - s[a]
        k = np.where(ds > MIN_DS, (yaw[b] - yaw[a]) / np.where(ds > MIN_DS, ds, 1.0), 0.0)
    acc = np.gradient(np.concatenate([[v_present], v]), dt)[1:]
    return np.stack([P[1:, 0], P[1:, 1], yaw[1:], v, k, acc], -1)


def _speed_profile(v0: float, L: float, v1: float, T: float):
    """Speed v(tau) on [0, T] that starts at v0 and covers L metres, arriving at v1: the cubic s(tau) of these
    four conditions (exact for constant acceleration); where that would reverse and the plan stops (v1 ~ 0), a
    constant deceleration that stops exactly after L metres, then standing."""
    c3 = ((v1 + v0) * T - 2 * L) / T**3
    c2 = (L - v0 * T - c3 * T**3) / T**2

    def cubic_speed(tau):
        return v0 + 2 * c2 * tau + 3 * c3 * tau * tau

    if v1 < 0.05 and v0 > 1e-6 and float(np.min(cubic_speed(np.linspace(0.0, T, 46)))) < -1e-6:
        b = v0 / max(min(2 * L / v0, T), 1e-9)
        return lambda tau: max(v0 - b * tau, 0.0)
    return lambda tau: float(cubic_speed(tau))


class _Curve:
    """The quartic Hermite curve from pose (0, 0, 0) to (x1, y1, yaw1) that ends with curvature k1 (in the start
    frame; tangent lengths = the chord), tabulated by arc length: s (M,), curvature (M,). Its start curvature is
    free: a new plan may steer at once (a curve pinned to the old curvature overshoots the limit where the plan's
    road bends right after the keyframe)."""

    def __init__(self, x1: float, y1: float, yaw1: float, k1: float, m: int = 513):
        d = math.hypot(x1, y1)
        t1 = np.array([math.cos(yaw1), math.sin(yaw1)])
        n1 = np.array([-t1[1], t1[0]])
        p1, d0, d1, dd1 = np.array([x1, y1]), np.array([d, 0.0]), d * t1, d * d * k1 * n1
        # P(u) = d0 u + c2 u^2 + c3 u^3 + c4 u^4 with P(1) = p1, P'(1) = d1, P''(1) = dd1
        A = np.array([[1.0, 1.0, 1.0], [2.0, 3.0, 4.0], [2.0, 6.0, 12.0]])
        c2, c3, c4 = np.linalg.solve(A, np.stack([p1 - d0, d1 - d0, dd1]))
        u = np.linspace(0.0, 1.0, m)[:, None]
        P1 = d0 + 2 * c2 * u + 3 * c3 * u**2 + 4 * c4 * u**3
        P2 = 2 * c2 + 6 * c3 * u + 12 * c4 * u**2
        speed = np.linalg.norm(P1, axis=1)
        self.k = (P1[:, 0] * P2[:, 1] - P1[:, 1] * P2[:, 0]) / np.maximum(speed, 1e-9) ** 3
        # arc length by the trapezoid rule on |P'(u)|
        self.s = np.concatenate([[0.0], np.cumsum((speed[1:] + speed[:-1]) / 2 * np.diff(u[:, 0]))])
        self.length = float(self.s[-1])
        self.k_end = float(k1)

    def curvature(self, s: float) -> float:
        if s >= self.length:
            return self.k_end
        return float(np.interp(s, self.s, self.k))


def _arc(x: float, y: float, yaw: float, k: float, d: float) -> tuple[float, float, float]:
    """Exact motion d metres along the arc of curvature k from (x, y, yaw)."""
    if abs(k) < 1e-9:
        return x + d * math.cos(yaw), y + d * math.sin(yaw), yaw
    yaw1 = yaw + k * d
    return x + (math.sin(yaw1) - math.sin(yaw)) / k, y - (math.cos(yaw1) - math.cos(yaw)) / k, yaw1


def k_limit(v: float) -> float:
    """Largest curvature (1/m) at speed v: K_MAX, and the lateral acceleration limit A_LAT / v^2."""
    return K_MAX if v < 1e-6 else min(K_MAX, A_LAT / (v * v))


def control_period(
    start: EgoState,
    plan: np.ndarray,
    present_pose: np.ndarray,
    dt: float,
    sub: float,
    v_present: float,
    latency: int = 1,
) -> list[EgoState]:
    """The ego's states at the substeps of one control period, from ``start`` (its state when the control takes
    effect, ``latency`` substeps after the plan's keyframe: 1 in the loop, 0 for a takeover that needs no
    cameras) to dt + sub after the keyframe: (dt / sub + 1 - latency) states, the first at start + sub, the one
    before the last at the first waypoint's time, the last one substep beyond it.

    plan: (T, 3) or (T, 5) in the frame of present_pose (4, 4), the ego's (flat) pose at the plan's keyframe;
    v_present: the ego's speed then (m/s)."""
    W = plan_states(plan, dt, v_present)[0]
    c, s_ = present_pose[0, 0], present_pose[1, 0]
    yaw_p = math.atan2(s_, c)
    # the first waypoint in the world, then in the start frame
    wx = present_pose[0, 3] + c * W[0] - s_ * W[1]
    wy = present_pose[1, 3] + s_ * W[0] + c * W[1]
    cy, sy = math.cos(start.yaw), math.sin(start.yaw)
    dx, dy = wx - start.x, wy - start.y
    x1, y1 = cy * dx + sy * dy, -sy * dx + cy * dy
    yaw1 = W[2] + yaw_p - start.yaw
    yaw1 = (yaw1 + math.pi) % (2 * math.pi) - math.pi  # heading change to reach, in (-pi, pi]
    n_sub = int(round(dt / sub)) + 1 - int(latency)
    tau_end = (n_sub - 1) * sub  # the waypoint's time after the control takes effect
    v1 = float(np.clip(W[3], 0.0, V_MAX)) if np.isfinite(W[3]) else 0.0
    k1 = float(W[4]) if np.isfinite(W[4]) else 0.0
    a1 = float(W[5]) if np.isfinite(W[5]) else 0.0
    stop = x1 <= 1e-3 or math.hypot(x1, y1) < 1e-3
    curve = None if stop else _Curve(x1, y1, yaw1, k1)
    speed = None if stop else _speed_profile(start.v, curve.length, v1, tau_end)
    h = sub / MICRO
    x, y, yaw, v, k = start.x, start.y, start.yaw, start.v, start.k
    s_along = 0.0
    out: list[EgoState] = []
    for n in range(1, n_sub + 1):
        v_sub0 = v
        for m in range(1, MICRO + 1):
            tau = ((n - 1) * MICRO + m) * h
            if stop:
                v_des = 0.0
            elif tau <= tau_end + 1e-12:
                v_des = speed(tau)
            else:
                v_des = v1 + a1 * (tau - tau_end)
            v_new = min(max(v_des, v - B_MAX * h, 0.0), v + A_MAX * h, V_MAX)
            ds = (v + v_new) / 2 * h
            k_path = start.k if stop else curve.curvature(s_along + ds / 2)
            lim = k_limit(max(v, v_new))
            x, y, yaw = _arc(x, y, yaw, min(max(k_path, -lim), lim), ds)
            s_along += ds
            v = v_new
        # the logged state: the curvature where the ego now is (at the waypoint: the waypoint's)
        lim = k_limit(v)
        k = min(max(start.k if stop else curve.curvature(s_along), -lim), lim)
        out.append(EgoState(x, y, yaw, v, k, (v - v_sub0) / sub))
    return out
