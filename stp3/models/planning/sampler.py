"""ST-P3's trajectory set: straight lines, circles and clothoids from the current speed and curvature.

Every trajectory is integrated with the kinematic (bicycle / unicycle-with-curvature) model in the docs/design.md frame:
it starts at the rear axle (0, 0, 0) of the present ego frame, x forward, y left, yaw counter-clockwise from x, and
is returned at t = dt, 2 dt, ..., T dt as (x, y, yaw).

A candidate is defined by a constant longitudinal acceleration ``a`` (speed clamped at 0: braking ends in a stop)
and a curvature profile kappa(t):

- straight line: kappa = 0;
- circle: kappa = kappa_c, constant;
- clothoid: kappa linear in time from the current curvature to kappa_1 at the horizon.

Sampled curvatures are bounded by ``planning.max_curvature`` and by a lateral-acceleration limit
(kappa <= a_lat_max / v_max^2, v_max the candidate's top speed), so that fast candidates stay drivable; the
current curvature is kept as the clothoid's start (clamped to max_curvature). Three anchors are always part of
the pool and always selected first: the constant-speed straight line, the constant-speed circle of the current
curvature, and the full-brake straight line.

A pool of candidates is split into LEFT / FORWARD / RIGHT by the docs/design.md command rule on each candidate's final
lateral offset y (``planning.command_threshold``), and K = n_samples // 3 are kept per group in a fixed, seeded
priority order (anchors first). Where a group has fewer than K members its members are repeated; where it has none
(e.g. at standstill with a small max_acceleration) it is filled with stop trajectories (all poses (0, 0, 0)),
flagged in ``valid`` as False.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from stp3.geometry import FORWARD, LEFT, RIGHT

# fine integration steps per dt: trapezoidal integration of speed, heading and position
_SUBSTEPS = 10
# pool of candidates = this factor x n_samples, before the split into groups
_POOL_FACTOR = 2
_N_ANCHORS = 3


@dataclass
class SamplerParams:
    """Unit-free random draws of a candidate pool (M candidates), independent of speed and curvature.

    kind: (M,) long, 0 straight, 1 circle, 2 clothoid; accel_u, kappa_u: (M,) in [-1, 1], scaled at build time;
    priority: (M,) float in [0, 1) (anchors -3, -2, -1): the order in which group members are kept."""

    kind: torch.Tensor
    accel_u: torch.Tensor
    kappa_u: torch.Tensor
    priority: torch.Tensor

    def to(self, device) -> "SamplerParams":
        return SamplerParams(
            *(getattr(self, f).to(device) for f in ("kind", "accel_u", "kappa_u", "priority"))
        )


def draw_sampler_params(n_samples: int, generator: torch.Generator | None = None) -> SamplerParams:
    """Draw the unit-free parameters of a pool of ``_POOL_FACTOR * n_samples`` candidates (CPU tensors)."""
    m = max(_POOL_FACTOR * n_samples, _N_ANCHORS + 3)
    kind = torch.randint(0, 3, (m,), generator=generator)
    accel_u = torch.rand(m, generator=generator, dtype=torch.float64) * 2 - 1
    kappa_u = torch.rand(m, generator=generator, dtype=torch.float64) * 2 - 1
    priority = torch.rand(m, generator=generator, dtype=torch.float64)
    # anchors: constant-speed straight line, constant-speed circle of the current curvature, full brake
    kind[:_N_ANCHORS] = torch.tensor([0, 2, 0])
    accel_u[:_N_ANCHORS] = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    kappa_u[:_N_ANCHORS] = torch.tensor(
        [0.0, math.nan, 0.0], dtype=torch.float64
    )  # nan: keep current curvature
    priority[:_N_ANCHORS] = torch.arange(-_N_ANCHORS, 0, dtype=torch.float64)  # anchors first, in this order
    return SamplerParams(kind, accel_u, kappa_u, priority)


def integrate_candidates(
    speed: torch.Tensor,
    curvature: torch.Tensor,
    params: SamplerParams,
    horizon: int,
    dt: float,
    max_acceleration: float,
    max_curvature: float,
    max_lateral_acceleration: float,
) -> torch.Tensor:
    """Integrate the candidate pool for each batch element.

    speed, curvature: (B,) m/s and 1/m (left positive). Returns (B, M, T, 3) float64 (x, y, yaw) at dt..T dt.
    """
    dev = speed.device
    v0 = speed.to(torch.float64).clamp(min=0.0)[:, None, None]  # (B, 1, 1)
    k0 = curvature.to(torch.float64).clamp(-max_curvature, max_curvature)[:, None, None]
    p = params.to(dev)
    n_fine = horizon * _SUBSTEPS
    h = dt / _SUBSTEPS
    t = torch.arange(n_fine + 1, dtype=torch.float64, device=dev) * h  # (J,)
    a = (p.accel_u * max_acceleration)[None, :, None]  # (1, M, 1)
    v = (v0 + a * t).clamp(min=0.0)  # (B, M, J): braking ends in a stop, no reversing

    # curvature bound from the lateral-acceleration limit at the candidate's top speed
    v_top = torch.maximum(v[..., :1], v[..., -1:])
    k_bound = torch.minimum(
        torch.full_like(v_top, max_curvature), max_lateral_acceleration / v_top.clamp(min=1e-6) ** 2
    )
    k_sampled = p.kappa_u[None, :, None] * k_bound
    k_keep = torch.isnan(p.kappa_u)[None, :, None]
    k_end = torch.where(k_keep, k0.expand_as(k_sampled), torch.nan_to_num(k_sampled))
    kind = p.kind[None, :, None]
    frac = t / t[-1]
    kappa = torch.where(
        kind == 0, torch.zeros_like(v), torch.where(kind == 1, k_end.expand_as(v), k0 + (k_end - k0) * frac)
    )

    def cumtrapz(f: torch.Tensor) -> torch.Tensor:
        inc = 0.5 * (f[..., 1:] + f[..., :-1]) * h
        return torch.cat([torch.zeros_like(f[..., :1]), torch.cumsum(inc, -1)], -1)

    yaw = cumtrapz(v * kappa)
    x = cumtrapz(v * torch.cos(yaw))
    y = cumtrapz(v * torch.sin(yaw))
    keep = slice(_SUBSTEPS, None, _SUBSTEPS)  # t = dt, 2 dt, ..., T dt
    return torch.stack([x[..., keep], y[..., keep], yaw[..., keep]], -1)


def command_groups(final_y: torch.Tensor, threshold: float) -> torch.Tensor:
    """docs/design.md's command rule, vectorized: final_y (...,) m -> (...,) long LEFT 0 / FORWARD 1 / RIGHT 2."""
    g = torch.full_like(final_y, FORWARD, dtype=torch.long)
    g = torch.where(final_y >= threshold, torch.full_like(g, LEFT), g)
    return torch.where(final_y <= -threshold, torch.full_like(g, RIGHT), g)


def sample_trajectories(
    speed: torch.Tensor,
    curvature: torch.Tensor,
    cfg,
    generator: torch.Generator | None = None,
    params: SamplerParams | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The trajectory set of ST-P3, K = cfg.planning.n_samples // 3 per command group.

    speed, curvature: (B,) m/s and 1/m (left positive). ``params`` (from :func:`draw_sampler_params`) or a
    ``generator`` (default: seeded with cfg.planning.seed) fix the random draws, so equal inputs give equal sets.
    Returns trajectories (B, 3, K, T, 3) float32 (x, y, yaw) indexed [batch, command, sample, step] and
    valid (B, 3, K) bool (False for stop trajectories that fill an otherwise empty group).
    """
    pc = cfg.planning
    if speed.ndim != 1 or curvature.shape != speed.shape:
        from stp3.errors import UserError

        raise UserError(
            f"sample_trajectories: speed and curvature must both be (B,), got {tuple(speed.shape)} "
            f"and {tuple(curvature.shape)}"
        )
    if params is None:
        if generator is None:
            generator = torch.Generator().manual_seed(pc.seed)
        params = draw_sampler_params(pc.n_samples, generator)
    k = pc.n_samples // 3
    pool = integrate_candidates(
        speed,
        curvature,
        params,
        pc.horizon,
        cfg.time.dt,
        pc.max_acceleration,
        pc.max_curvature,
        pc.max_lateral_acceleration,
    )  # (B, M, T, 3)
    B, M = pool.shape[:2]
    group = command_groups(pool[:, :, -1, 1], pc.command_threshold)  # (B, M)
    member = group[:, None, :] == torch.arange(3, device=pool.device)[None, :, None]  # (B, 3, M)
    # members in priority order first, then non-members; the first K members (repeated when fewer) are kept
    key = params.priority.to(pool.device)[None, None, :] + 10.0 * (~member)  # priorities lie in [-3, 1)
    order = torch.argsort(key, dim=-1, stable=True)  # (B, 3, M)
    count = member.sum(-1, keepdim=True)  # (B, 3, 1)
    slot = torch.arange(k, device=pool.device)[None, None, :] % count.clamp(min=1)  # (B, 3, K)
    idx = torch.gather(order, -1, slot)  # (B, 3, K) pool indices
    traj = torch.gather(
        pool[:, None].expand(B, 3, M, pc.horizon, 3), 2, idx[..., None, None].expand(B, 3, k, pc.horizon, 3)
    )
    valid = (count > 0).expand(B, 3, k)
    traj = torch.where(valid[..., None, None], traj, torch.zeros_like(traj))
    return traj.to(torch.float32), valid


# ------------------------------------------------------------------------------------------------------------
# The reference's sampler (planning.sampler: reference), OpenDriveLab/ST-P3 stp3/utils/sampler.py, evaluated in
# its own axes (x right, y forward) and returned in ours (x forward, y left).


@dataclass
class ReferenceDraws:
    """The random numbers of one reference trajectory set of M trajectories (numpy arrays, float64 in [0, 1)).

    accel (M,): acceleration 10 (u - 0.5) + 2 m/s^2; speed (M,): a random speed 15 u m/s, used where
    speed_pick (M,) >= 0.2 (the current speed otherwise); alpha (C,): clothoid scale 74 u + 6, C = M - int(0.2 M)
    curves; curve_kind (C,) int: 0 circle, 1 clothoid (1 with probability 0.8)."""

    accel: "np.ndarray"
    speed: "np.ndarray"
    speed_pick: "np.ndarray"
    alpha: "np.ndarray"
    curve_kind: "np.ndarray"


def draw_reference_draws(n_samples: int, generator: torch.Generator | None = None) -> ReferenceDraws:
    """Random draws of a reference trajectory set, with the reference's distributions (torch's generator)."""
    m = n_samples
    n_curves = int(m * 0.4) + int(m * 0.4)

    def u(n):
        return torch.rand(n, generator=generator, dtype=torch.float64).numpy()

    return ReferenceDraws(u(m), u(m), u(m), u(n_curves), (u(n_curves) >= 0.2).astype(np.int64))


def reference_trajectory_set(
    v0: float, kappa: float, draws: ReferenceDraws, horizon: int, dt: float
) -> np.ndarray:
    """The reference's trajectory set for one sample: (M, horizon, 3) float64 (x, y, yaw) in our frame at
    dt..horizon dt, ordered as the reference orders it (by final lateral offset, leftmost first).

    v0: m/s; kappa: 1/m, left positive (the reference: 2 x steering angle / 2.588 m)."""
    from scipy.special import fresnel

    m = len(draws.accel)
    straight_num, left_num, right_num = int(m * 0.2), int(m * 0.4), int(m * 0.4)
    t_interval = dt / 10
    tt = np.arange(0.0, horizon * dt + t_interval, t_interval)  # the reference's fine time stamps
    T0 = np.array([0.0, 1.0])  # forward, in the reference's axes (x right, y forward)
    N0 = np.array([1.0, 0.0]) if kappa <= 0 else np.array([-1.0, 0.0])
    accelerations = 10 * (draws.accel - 0.5) + 2
    v_options = np.stack((np.full(m, v0), 15 * draws.speed))
    velocities = v_options[(draws.speed_pick >= 0.2).astype(int), np.arange(m)]
    L = velocities[:, None] * tt[None, :] + accelerations[:, None] * (tt[None, :] ** 2) / 2
    L_straight, L = L[:straight_num], L[straight_num:]
    alphas = (80 - 6) * draws.alpha + 6
    # straight lines
    lines = np.concatenate(
        (L_straight[:, :, None] * T0[None, None, :], np.zeros_like(L_straight)[:, :, None]), -1
    )
    # circles of the current curvature (at least 0.01 1/m)
    krappa = min(-0.01, kappa) if kappa <= 0 else max(0.01, kappa)
    radius = np.abs(1 / krappa)
    center = np.array([-1 / krappa, 0])
    phis = L / radius if krappa >= 0 else np.pi - L / radius
    circle_points = np.dstack([center[0] + radius * np.cos(phis), center[1] + radius * np.sin(phis)])
    circle_thetas = L / radius if krappa >= 0 else -L / radius
    circle_thetas = (circle_thetas + np.pi) % (2 * np.pi) - np.pi
    circles = np.concatenate((circle_points, circle_thetas[:, :, None]), axis=-1)
    # clothoids from the Fresnel integrals, rotated so that they start along the heading
    xi0 = np.abs(kappa) / np.pi
    xis = xi0 + L
    ss, cs = fresnel(xis / alphas[:, None])
    pts = alphas[:, None, None] * (cs[:, :, None] * T0[None, None, :] + ss[:, :, None] * N0[None, None, :])
    xs = pts[:, :, 0] - pts[:, 0, 0, None]
    ys = pts[:, :, 1] - pts[:, 0, 1, None]
    theta0 = (0.5 * np.pi * ((kappa / np.pi / alphas) ** 2))[:, None]
    s0 = theta0 * np.sign(kappa)
    pts[:, :, 0] = np.cos(s0) * xs + np.sin(s0) * ys
    pts[:, :, 1] = -np.sin(s0) * xs + np.cos(s0) * ys
    thetas = (0.5 * np.pi * ((xis / alphas[:, None]) ** 2) - theta0) * np.sign(kappa)  # 0 when kappa = 0
    thetas = (thetas + np.pi) % (2 * np.pi) - np.pi
    clothoids = np.concatenate((pts, thetas[:, :, None]), axis=-1)
    curves = np.stack((circles, clothoids))[draws.curve_kind, np.arange(left_num + right_num)]

    def mirror(c):
        return np.dstack((-c[:, :, 0], c[:, :, 1], -c[:, :, 2]))

    if kappa > 0:
        left_curve, right_curve = curves[:left_num], mirror(curves[left_num : left_num + right_num])
    else:
        right_curve, left_curve = curves[:left_num], mirror(curves[left_num : left_num + right_num])
    trajs = np.concatenate([left_curve, lines, right_curve], axis=0)
    trajs = trajs[np.argsort(trajs[:, -1, 0])]  # numpy's default sort, as the reference
    trajs = trajs[:, ::10][:, 1 : horizon + 1]  # keyframes dt..horizon dt
    return np.stack([trajs[..., 1], -trajs[..., 0], trajs[..., 2]], -1)  # (x right, y fwd) -> (x fwd, y left)


def sample_reference_trajectories(
    speed: torch.Tensor, curvature: torch.Tensor, cfg, draws: ReferenceDraws
) -> tuple[torch.Tensor, torch.Tensor]:
    """The reference's set per batch element, grouped as the reference groups it: LEFT / FORWARD / RIGHT are
    the first / second / last third of the set ordered by final lateral offset.

    speed, curvature: (B,). Returns trajectories (B, 3, K, T, 3) float32 and valid (B, 3, K) (all True),
    K = n_samples // 3."""
    pc = cfg.planning
    k = pc.n_samples // 3
    sets = [
        reference_trajectory_set(float(v), float(c), draws, pc.horizon, cfg.time.dt)
        for v, c in zip(speed.tolist(), curvature.tolist())
    ]
    traj = torch.from_numpy(np.stack(sets)).to(torch.float32).view(len(sets), 3, k, pc.horizon, 3)
    return traj.to(speed.device), torch.ones(len(sets), 3, k, dtype=torch.bool, device=speed.device)
