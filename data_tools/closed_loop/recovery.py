"""The recovering expert: from any ego state on a route, the expert's plan back to its script.

The world's expert is a script: a path (the ego's lane, rear axle) and the arc length along it over time. The
closed loop's expert used to replay that script at t + k dt, which says nothing about what to do from a state off
it. Here the plan is built in the script's path coordinates (s along the path, d to its left):

- where the ego is: its rear axle projected onto the path (s_e, offset d0), its heading error psi0 against the
  path's heading there, its speed v0;
- lateral: d(sigma), sigma = s - s_e, the critically damped return d'' + 2 w d' + w^2 d = 0 from d(0) = d0,
  d'(0) = (1 - k d0) tan(psi0): d = (d0 + (d0' + w d0) sigma) exp(-w sigma). Its length scale 1 / w =
  max(3 m, v x 1 s) is lengthened (x 1.25 at a time, up to 40 m) until the returning curve keeps its curvature
  within 0.2 1/m, its lateral acceleration within 5 m/s^2 and within 3 m/s^2 of the script's own curve. The
  offset and the heading error decay to zero without oscillating: beyond ``settle_distance(tol)`` the offset
  stays below tol (for d0 alone: 5 % of d0 after 4.74 / w). The equation does not depend on where it starts,
  so the plan made half a second later from a state on this curve continues the same curve;
- longitudinal: the gap g = s_script(t) - s behind the script's own position, with its rate r = v_script - ds/dt,
  decays critically damped (rate 0.6 1/s, faster when the ego closes in quicker than that) within relative
  accelerations of +2 (catching up) and -6 m/s^2 (falling back), at most 3 m/s faster than the script, never
  reversing, and g is held at >= 0 where it was >= 0: a plan from a state at or behind the script never gets
  ahead of the script's own position. Otherwise it follows the script's speed profile (stops, speed changes);
- the plan's poses are the path's points offset by d along its normal, heading = path heading +
  atan2(d', 1 - k d), speed = ds/dt x sqrt((1 - k d)^2 + d'^2), curvature the offset curve's own.

On the script (d0 = 0, psi0 = 0, s_e = s_script(t), v0 = v_script(t)) every correction is exactly zero and the
plan is the script's poses, speeds and curvatures at t + k dt (what ``ExpertAgent`` replayed before).

What this does not guarantee: the script is collision-free with the scripted actors, and being at or behind its
position on its lane keeps the ego clear of what drives ahead of it; but a late ego can meet what the script
passed before it (cross traffic at intersections, a pedestrian who has started to cross, a scripted vehicle
following the ego, which does not react), an ego beside its lane may touch what the script passed at a distance
(parked cars, the oncoming lane), and the expert does not see the actors at all. From a state ahead of the script
(faster than the script, or placed ahead) it falls back behind it (gap rate 1.5 1/s), ahead meanwhile.
Heading errors are taken as at most 80 degrees (a reversed ego is not recovered).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

K_LIMIT = 0.2  # 1/m, the return's curvature (the controller allows 0.25)
A_LAT_LIMIT = 5.0  # m/s^2 in all (the controller allows 6)
A_EXTRA = 3.0  # m/s^2 of lateral acceleration beyond the script's own curve
LATERAL_TIME = 1.0  # s: the return's length scale is max(ELL_MIN, v * LATERAL_TIME)
ELL_MIN, ELL_MAX = 3.0, 40.0  # m
GAP_RATE, GAP_RATE_MAX = 0.6, 3.0  # 1/s, the longitudinal gap's decay (the max keeps the integration stable)
GAP_RATE_AHEAD = 1.5  # 1/s, the decay from a state ahead of the script (back behind it quickly)
CATCH_UP = 3.0  # m/s at most faster than the script
REL_ACCEL, REL_BRAKE = 2.0, 6.0  # m/s^2 relative to the script: catching up / falling back
MAX_HEADING_ERROR = math.radians(80.0)
STEP = 0.01  # s, the longitudinal integration step
BACK_WINDOW, AHEAD_WINDOW = 60.0, 20.0  # m around the script's own position where the ego is looked for


@dataclass
class Script:
    """The expert's script: its path, xy (M, 2), arc length s (M,), heading (M,) unwrapped and curvature (M,)
    at the path's points, and the arc length s_t (N,) and speed v_t (N,) on its time grid times (N,) (scene
    seconds). Its states are those of ``data_tools.synthetic.world.Track.state``: linear in s along the path,
    linear in time on the grid, clamped at the ends."""

    xy: np.ndarray
    s: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    times: np.ndarray
    s_t: np.ndarray
    v_t: np.ndarray

    def __post_init__(self):
        self.dk = np.gradient(self.curvature, self.s) if len(self.s) > 2 else np.zeros_like(self.s)

    @classmethod
    def from_track(cls, track) -> "Script":
        """From a world Track (path with xy, s, heading, curvature; times, s, v_grid)."""
        p = track.path
        return cls(p.xy, p.s, p.heading, p.curvature, track.times, track.s, track.v_grid)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def arc(self, t) -> np.ndarray:
        """The script's arc length (K,) at times t (K,)."""
        return np.interp(np.atleast_1d(np.asarray(t, np.float64)), self.times, self.s_t)

    def speed(self, t) -> np.ndarray:
        """The script's speed (K,) at times t (K,)."""
        return np.interp(np.atleast_1d(np.asarray(t, np.float64)), self.times, self.v_t)

    def at(self, s) -> tuple:
        """Arc length s (K,) -> xy (K, 2), heading (K,), curvature (K,), d(curvature)/ds (K,) (clamped)."""
        s = np.clip(np.atleast_1d(np.asarray(s, np.float64)), 0.0, self.length)
        xy = np.stack([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])], -1)
        return (
            xy,
            np.interp(s, self.s, self.heading),
            np.interp(s, self.s, self.curvature),
            np.interp(s, self.s, self.dk),
        )

    def project(self, p: np.ndarray, s_lo: float, s_hi: float) -> tuple[float, float]:
        """The point of the path nearest to p (2,) with arc length in [s_lo, s_hi] -> (its s, the signed offset
        of p from it along the path's normal, left positive)."""
        n = len(self.s)
        a = max(int(np.searchsorted(self.s, s_lo)) - 1, 0)
        b = min(int(np.searchsorted(self.s, s_hi)) + 1, n - 1)
        b = max(b, min(a + 1, n - 1))
        p0, p1 = self.xy[a:b], self.xy[a + 1 : b + 1]
        e = p1 - p0
        u = np.clip(np.sum((p - p0) * e, -1) / np.maximum(np.sum(e * e, -1), 1e-18), 0.0, 1.0)
        dist = np.linalg.norm(p - (p0 + u[:, None] * e), axis=1)
        i = int(np.argmin(dist))
        s = float(self.s[a + i] + u[i] * (self.s[a + i + 1] - self.s[a + i]))
        xy, yaw, _, _ = self.at([s])
        d = float(-math.sin(yaw[0]) * (p[0] - xy[0, 0]) + math.cos(yaw[0]) * (p[1] - xy[0, 1]))
        return s, d


@dataclass
class LateralReturn:
    """The critically damped lateral profile d(sigma) towards ``target`` (m, left of the path) from d(0) = d0,
    d'(0) = slope0, with length scale 1 / omega (module docstring)."""

    d0: float
    slope0: float
    omega: float
    target: float = 0.0

    def __call__(self, sigma) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """sigma (K,) m along the path from the start (>= 0) -> d, d', d'' (K,) each."""
        sigma = np.maximum(np.asarray(sigma, np.float64), 0.0)
        w, x = self.omega, self.d0 - self.target
        b = self.slope0 + w * x
        e = np.exp(-w * sigma)
        lin = x + b * sigma
        return self.target + lin * e, (b - w * lin) * e, (w * w * lin - 2 * w * b) * e

    def settle_distance(self, tol: float) -> float:
        """The distance (m) beyond which |d - target| stays below tol: where the envelope (|x| + |b| sigma)
        exp(-w sigma) of the offset x = d0 - target, b = slope0 + w x, falls below it for good."""
        w, x = self.omega, abs(self.d0 - self.target)
        b = abs(self.slope0 + self.omega * (self.d0 - self.target))
        sig = np.linspace(0.0, 60.0 / w, 6001)
        env = (x + b * sig) * np.exp(-w * sig)
        above = np.nonzero(env > tol)[0]
        return 0.0 if len(above) == 0 else float(sig[min(above[-1] + 1, len(sig) - 1)])


@dataclass
class Recovery:
    """A recovering plan in the world: states (T, 5) = (x, y, yaw, speed, curvature) of the rear axle at
    t + k dt, k = 1..T; where it started (s_e, offset d0, heading error psi0, the script's arc length s_script),
    the lateral profile and the longitudinal gap's rate."""

    states: np.ndarray
    s_e: float
    d0: float
    psi0: float
    s_script: float
    lateral: LateralReturn
    gap_rate: float

    def ego_frame(self, pose: np.ndarray) -> np.ndarray:
        """The plan in the frame of ``pose`` (4, 4) (the present flat ego pose): (T, 5)."""
        return to_ego_frame(self.states, pose)


def to_ego_frame(states: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World states (T, >= 5) = (x, y, yaw, speed, curvature, ...) -> (T, 5) in the frame of the flat pose (4, 4):
    x, y, yaw (wrapped to (-pi, pi]) in that frame, speed and curvature unchanged (as ExpertAgent always did)."""
    from stp3.geometry import invert_pose

    inv = invert_pose(pose)
    xy = states[:, :2] @ inv[:2, :2].T + inv[:2, 3]  # world -> present ego frame (the flat pose: yaw only)
    yaw = states[:, 2] - math.atan2(pose[1, 0], pose[0, 0])
    return np.stack([xy[:, 0], xy[:, 1], np.angle(np.exp(1j * yaw)), states[:, 3], states[:, 4]], -1)


def where_on(script: Script, t: float, state) -> tuple[float, float, float, float]:
    """The ego state (x, y, yaw, speed) at time t in the script's path coordinates: (s_e, offset d0, heading error
    psi0 in [-80, 80] degrees, ds/dt)."""
    x, y, yaw, v = (float(a) for a in state[:4])
    s_ref = float(script.arc([t])[0])
    s_e, d0 = script.project(np.array([x, y]), s_ref - BACK_WINDOW, s_ref + AHEAD_WINDOW)
    _, th, k, _ = script.at([s_e])
    psi = math.remainder(yaw - float(th[0]), 2 * math.pi)
    psi = min(max(psi, -MAX_HEADING_ERROR), MAX_HEADING_ERROR)
    stretch = 1.0 - float(k[0]) * d0
    sdot = v * math.cos(psi) / stretch if stretch > 0.1 else v * math.cos(psi)
    return s_e, d0, psi, sdot


def offset_curve(
    script: Script, s: np.ndarray, d: np.ndarray, d1: np.ndarray, d2: np.ndarray, sdot: np.ndarray
):
    """The world states (K, 5) = (x, y, yaw, speed, curvature) of the curve offset by d (K,) from the path at arc
    lengths s (K,), with dd/ds d1 (K,), d2 (K,), moving along it at ds/dt = sdot (K,)."""
    xy, th, k, dk = script.at(s)
    a = 1.0 - k * d
    q = a * a + d1 * d1
    heading = th + np.arctan2(d1, a)
    curv = (a * (k * a + d2) + d1 * (dk * d + 2.0 * k * d1)) / q**1.5
    nrm = np.stack([-np.sin(th), np.cos(th)], -1)
    pos = xy + d[:, None] * nrm
    return np.stack([pos[:, 0], pos[:, 1], heading, sdot * np.sqrt(q), curv], -1)


def fits_limits(
    script: Script, s_e: float, lateral: Callable, v: float, length: float, a_extra: float
) -> bool:
    """Whether the curve of ``lateral`` (sigma -> d, d', d'') from s_e over ``length`` m keeps its curvature
    within K_LIMIT, its lateral acceleration at speed v within A_LAT_LIMIT and within ``a_extra`` of the path's."""
    sig = np.linspace(0.0, length, 121)
    d, d1, d2 = lateral(sig)
    k_path = script.at(s_e + sig)[2]
    k = offset_curve(script, s_e + sig, d, d1, d2, np.zeros_like(sig))[:, 4]
    v2 = max(v, 0.5) ** 2
    return bool(
        np.all(np.abs(k) <= K_LIMIT + 1e-12)
        and np.all(v2 * np.abs(k) <= max(A_LAT_LIMIT, v2 * float(np.max(np.abs(k_path)))) + 1e-9)
        and np.all(v2 * np.abs(k - k_path) <= a_extra + 1e-9)
    )


def lateral_return(
    script: Script,
    s_e: float,
    d0: float,
    psi0: float,
    v: float,
    target: float = 0.0,
    ell: Optional[float] = None,
    a_extra: float = A_EXTRA,
) -> LateralReturn:
    """The lateral profile from offset d0 and heading error psi0 at s_e towards ``target``: length scale ``ell``
    (default max(ELL_MIN, v LATERAL_TIME)) lengthened until the curve fits the limits at speed v (up to ELL_MAX)."""
    k0 = float(script.at([s_e])[2][0])
    slope = (1.0 - k0 * d0) * math.tan(psi0)
    ell = max(ELL_MIN, v * LATERAL_TIME) if ell is None else ell
    while True:
        lat = LateralReturn(d0, slope, 1.0 / ell, target)
        if ell >= ELL_MAX or fits_limits(script, s_e, lat, v, 8.0 * ell, a_extra):
            return lat
        ell = min(ell * 1.25, ELL_MAX)


def gap_profile(g0: float, r0: float, v_script: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The longitudinal gap behind the script on the grid tau = n h, n = 0..N: g0 (m, > 0 behind), r0 = v_script -
    ds/dt (m/s) at tau = 0, v_script (N + 1,) the script's speed on the grid -> g (N + 1,), r (N + 1,), the rate
    used (1/s). Critically damped within the relative limits (module docstring); exactly zero when g0 = r0 = 0."""
    lam = GAP_RATE if g0 >= 0.0 else GAP_RATE_AHEAD
    if g0 > 1e-6 and r0 < -lam * g0:  # closing in faster than the decay would: decay faster, never overshoot
        lam = min(-r0 / g0, GAP_RATE_MAX)
    n = len(v_script)
    g, r = np.empty(n), np.empty(n)
    g[0], r[0] = g0, r0
    hold = g0 >= 0.0  # at or behind the script: stays so
    for i in range(n - 1):
        acc = min(max(-2.0 * lam * r[i] - lam * lam * g[i], -REL_ACCEL), REL_BRAKE)
        rn = r[i] + h * acc
        rn = max(min(rn, float(v_script[i + 1])), -CATCH_UP)  # never reversing, at most CATCH_UP faster
        gn = g[i] + h * 0.5 * (r[i] + rn)
        if hold and gn < 0.0:  # arrived at the script's position: from there on it is the script
            gn, rn = 0.0, max(rn, 0.0)
        g[i + 1], r[i + 1] = gn, rn
    return g, r, lam


def recover(script: Script, t: float, state, horizon: int, dt: float) -> Recovery:
    """The recovering expert's plan from the ego state (x, y, yaw, speed) at scene time t: the world states at
    t + k dt, k = 1..horizon (module docstring)."""
    s_e, d0, psi0, sdot0 = where_on(script, t, state)
    s_scr = float(script.arc([t])[0])
    v_ref = max(float(state[3]), float(script.speed([t])[0]))
    sub = max(1, int(round(dt / STEP)))
    h = dt / sub
    tau = h * np.arange(horizon * sub + 1)
    v_grid = script.speed(t + tau)
    g, r, lam = gap_profile(s_scr - s_e, float(script.speed([t])[0]) - sdot0, v_grid, h)
    tk = t + dt * np.arange(1, horizon + 1)  # the script's own times, as it is replayed
    idx = sub * np.arange(1, horizon + 1)
    s_k = script.arc(tk) - g[idx]
    sdot_k = script.speed(tk) - r[idx]
    v_chk = max(v_ref, float(np.max(v_grid - r)))
    lat = lateral_return(script, s_e, d0, psi0, v_chk)
    d, d1, d2 = lat(s_k - s_e)
    states = offset_curve(script, s_k, d, d1, d2, sdot_k)
    return Recovery(states, s_e, d0, psi0, s_scr, lat, lam)


def recovery_plan(script: Script, t: float, state, pose: np.ndarray, horizon: int, dt: float) -> np.ndarray:
    """The recovering expert's plan (T, 5) = (x, y, yaw, speed, curvature) in the frame of the present flat pose
    (4, 4), from the ego state (x, y, yaw, speed) at time t."""
    return recover(script, t, state, horizon, dt).ego_frame(pose)
