"""The continuous planning cost (``planning.cost_style: area``) f = f_o + f_v + f_r, vectorized over batch x
samples x time. (The cell-count formulation of the reference, the ``paper`` default, is in cells.py;
:func:`build_cost` picks one from the config.)

Every term is returned per step, weighted by ``cfg.planning.cost`` (CostWeights), as (B, K, T); a trajectory's
cost is the sum over its (valid) steps. Maps are read at a fixed set of sample points per pose (a grid of cell
midpoints inside the rotated ego rectangle, spacing half a BEV cell) by gathering the cell that contains each
point (cell i = floor((x - x_min) / res), docs/design.md). Area terms are integrals over the rectangle in m^2 (mean of
the map over the points times the rectangle's area), so that their scale does not depend on the BEV resolution.

Terms (sign and monotonicity, all per step t = 1..T):

- ``safety`` >= 0: w_safety * (A_0(occ_t) + v_t * A_lambda(occ_t)), A_0 the occupied area under the footprint
  (length x width, centre ``ego.rear_axle_to_center`` ahead of the rear axle, rotated by yaw), A_lambda under the
  footprint inflated by ``safety_lambda`` m on every side, v_t the step speed. Non-decreasing in occupancy.
- ``headway`` >= 0: w_headway * occupied drivable area (occ_t * drivable) of the box of ego width from the front
  bumper to L = max(headway_min, v_t * headway_time) ahead. Non-decreasing in occupancy.
- ``lane`` >= 0: w_lane * integral over the footprint of exp(-d / lane_sigma), d the distance (m) to the nearest
  lane divider: a soft distance transform (max over a window of 3 sigma of divider(q) * exp(-|p - q| / sigma)),
  equal to the exact transform's exp(-d / sigma) on a binary divider map and differentiable in the probabilities.
  Non-decreasing in the divider map.
- ``drivable`` >= 0: w_drivable * area of the footprint outside the drivable area (1 - drivable). Non-increasing
  in the drivable map.
- ``learned`` in [0, w_learned * learned_clip]: w_learned * mean over the footprint of the cost volume clipped to
  [0, learned_clip] (unit-free: its scale is learned). Non-decreasing in the cost volume.
- ``lateral_acc``, ``longitudinal_acc``, ``jerk`` >= 0: weights times the squares of v_t * yaw rate, of the
  longitudinal acceleration and of its rate (finite differences at dt, the first from the current speed).
- ``progress`` <= 0 for forward motion: -w_progress * (x_t - x_(t-1)); its sum over steps is -w * x_T.

Outside the BEV grid nothing is known: occupancy, divider and cost volume read 0 and drivable reads 1.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from stp3.geometry import BEVGrid

TERMS = (
    "safety",
    "headway",
    "lane",
    "drivable",
    "learned",
    "lateral_acc",
    "longitudinal_acc",
    "jerk",
    "progress",
)


def _rectangle_points(length: float, width: float, spacing: float, x_offset: float = 0.0) -> torch.Tensor:
    """Midpoints of a grid covering a length x width rectangle centred at (x_offset, 0): (P, 2) body frame."""
    nl = max(1, math.ceil(length / spacing - 1e-9))
    nw = max(1, math.ceil(width / spacing - 1e-9))
    u = (torch.arange(nl, dtype=torch.float64) + 0.5) / nl * length - length / 2 + x_offset
    w = (torch.arange(nw, dtype=torch.float64) + 0.5) / nw * width - width / 2
    return torch.stack(torch.meshgrid(u, w, indexing="ij"), -1).reshape(-1, 2)


def trajectory_kinematics(
    trajectories: torch.Tensor, speed: torch.Tensor, dt: float
) -> dict[str, torch.Tensor]:
    """Finite-difference kinematics of trajectories starting at the rear axle (0, 0, 0).

    trajectories: (B, K, T, 3) (x, y, yaw); speed: (B,) current speed (m/s). Returns (B, K, T) tensors:
    ``step`` (B, K, T, 2) displacement over each step, ``v`` step speed |step| / dt, ``a_lon`` longitudinal
    acceleration (the first from the current speed, half a step earlier), ``a_lat`` v * yaw rate, ``jerk``
    (0 at the first step).
    """
    xy = trajectories[..., :2]
    prev = torch.cat([torch.zeros_like(xy[..., :1, :]), xy[..., :-1, :]], -2)
    step = xy - prev
    # sqrt with an epsilon: gradients stay finite for standing trajectories
    v = torch.sqrt((step**2).sum(-1) + 1e-12) / dt
    v0 = speed.to(v.dtype)[:, None, None].expand_as(v[..., :1])
    a_first = (v[..., :1] - v0) / (dt / 2)  # v_1 is the mean speed over [0, dt], i.e. at dt / 2
    a_lon = torch.cat([a_first, (v[..., 1:] - v[..., :-1]) / dt], -1)
    jerk = torch.cat([torch.zeros_like(a_lon[..., :1]), (a_lon[..., 1:] - a_lon[..., :-1]) / dt], -1)
    yaw = trajectories[..., 2]
    dyaw = yaw - torch.cat([torch.zeros_like(yaw[..., :1]), yaw[..., :-1]], -1)
    dyaw = torch.atan2(torch.sin(dyaw), torch.cos(dyaw))  # wrap to (-pi, pi]
    return {"step": step, "v": v, "a_lon": a_lon, "a_lat": v * dyaw / dt, "jerk": jerk}


def build_cost(cfg) -> nn.Module:
    """The cost module of ``cfg.planning.cost_style``: CellCost (cells) or TrajectoryCost (area). Both have
    ``step_terms`` (returned (B, K, T)) and ``trajectory_terms`` (returned (B, K)) and the same forward."""
    if cfg.planning.cost_style == "cells":
        from stp3.models.planning.cells import CellCost

        return CellCost(cfg)
    return TrajectoryCost(cfg)


class TrajectoryCost(nn.Module):
    """f(tau) per step and per term; see the module docstring for every term's definition and sign.

    No learnable parameters: the weights come from ``cfg.planning.cost`` (the learned part is the cost volume).
    """

    step_terms = TERMS
    trajectory_terms = ()

    def __init__(self, cfg):
        super().__init__()
        self.grid = BEVGrid.from_config(cfg.bev)
        self.w = cfg.planning.cost
        self.dt = float(cfg.time.dt)
        ego = cfg.ego
        res_x, res_y = float(self.grid.resolution[0]), float(self.grid.resolution[1])
        self.res = (res_x, res_y)
        self.lower = (float(self.grid.lower[0]), float(self.grid.lower[1]))
        # footprint sampled at half a cell, the larger inflated and headway boxes at one cell
        spacing = min(res_x, res_y) / 2
        self.spacing = 2 * spacing
        lam = float(self.w.safety_lambda)
        self.ego_length, self.ego_width = float(ego.length), float(ego.width)
        self.front = float(ego.rear_axle_to_center) + ego.length / 2  # front bumper ahead of the rear axle
        self.register_buffer(
            "footprint",
            _rectangle_points(ego.length, ego.width, spacing, ego.rear_axle_to_center).float(),
            persistent=False,
        )
        self.register_buffer(
            "inflated",
            _rectangle_points(
                ego.length + 2 * lam, ego.width + 2 * lam, self.spacing, ego.rear_axle_to_center
            ).float(),
            persistent=False,
        )
        self.area = ego.length * ego.width
        self.area_inflated = (ego.length + 2 * lam) * (ego.width + 2 * lam)
        # headway box: a fixed grid of (fraction of L, lateral offset), one cell apart for the box at 20 m/s
        # (fixed, so that a trajectory's cost never depends on the other trajectories of the batch)
        l_cap = max(self.w.headway_min, 20.0 * self.w.headway_time)
        nh = max(1, math.ceil(l_cap / self.spacing - 1e-9))
        across = _rectangle_points(self.spacing, ego.width, self.spacing)[:, 1]
        along = (torch.arange(nh, dtype=torch.float64) + 0.5) / nh
        unit = torch.stack(torch.meshgrid(along, across, indexing="ij"), -1).reshape(-1, 2)
        self.register_buffer("headway_unit", unit.float(), persistent=False)
        # soft distance transform window: taps within 3 sigma, weights exp(-distance / sigma)
        sigma = float(self.w.lane_sigma)
        self.lane_radius = (max(1, math.ceil(3 * sigma / res_x)), max(1, math.ceil(3 * sigma / res_y)))
        rx, ry = self.lane_radius
        di = torch.arange(-rx, rx + 1, dtype=torch.float64) * res_x
        dj = torch.arange(-ry, ry + 1, dtype=torch.float64) * res_y
        dist = torch.sqrt(di[:, None] ** 2 + dj[None, :] ** 2)
        self.register_buffer(
            "lane_kernel", torch.exp(-dist / max(sigma, 1e-6)).reshape(-1).float(), persistent=False
        )

    # ------------------------------------------------------------------------------------------- maps

    def lane_cost_map(self, lane_divider: torch.Tensor) -> torch.Tensor:
        """Soft exp(-d / sigma) of the distance d to the nearest divider: (B, X, Y) in [0, 1] -> (B, X, Y)."""
        B, X, Y = lane_divider.shape
        rx, ry = self.lane_radius
        padded = F.pad(lane_divider[:, None], (ry, ry, rx, rx))  # zeros: no divider outside the grid
        windows = F.unfold(padded, kernel_size=(2 * rx + 1, 2 * ry + 1))  # (B, taps, X * Y)
        return (windows * self.lane_kernel[None, :, None].to(windows.dtype)).amax(1).reshape(B, X, Y)

    def _pose_matrices(self, trajectories: torch.Tensor) -> torch.Tensor:
        """(B, K, T, 3) poses -> (B, K, T, 3, 2) affine maps A with [bx, by, 1] @ A = the body point's continuous
        cell coordinates in the grid padded by one cell (i.e. (x - x_min) / res_x + 1, (y - y_min) / res_y + 1)."""
        x, y, yaw = trajectories.unbind(-1)
        c, s = torch.cos(yaw), torch.sin(yaw)
        rx, ry = self.res
        rows = [
            torch.stack([c / rx, s / ry], -1),
            torch.stack([-s / rx, c / ry], -1),
            torch.stack([(x - self.lower[0]) / rx + 1, (y - self.lower[1]) / ry + 1], -1),
        ]
        return torch.stack(rows, -2)

    def _flat_index(self, cells: torch.Tensor) -> torch.Tensor:
        """Continuous padded cell coordinates (B, K, T, P, 2) -> flat index (B, K, T, P) long into the maps of
        :meth:`_padded`; points outside the grid land on the padding ring, which holds the 'unknown' value."""
        B, K, T, P, _ = cells.shape
        X, Y = self.grid.size
        hi = torch.tensor([X + 1.0, Y + 1.0], dtype=cells.dtype, device=cells.device)
        cells = torch.minimum(torch.floor(cells).clamp_(min=0.0), hi)
        stride = torch.tensor([Y + 2.0, 1.0], dtype=cells.dtype, device=cells.device)
        flat = (cells @ stride).long()
        # frame t for step t, then batch element b
        per_t = (X + 2) * (Y + 2)
        offset = (
            torch.arange(B, device=flat.device)[:, None] * T + torch.arange(T, device=flat.device)
        ) * per_t
        return flat + offset[:, None, :, None]

    @staticmethod
    def _padded(maps: torch.Tensor) -> torch.Tensor:
        """(B, T, X, Y[, C]) -> rows (B * T * (X + 2) * (Y + 2)[, C]), zero-padded by one cell in x and y."""
        pad = (1, 1, 1, 1) if maps.ndim == 4 else (0, 0, 1, 1, 1, 1)
        p = F.pad(maps, pad)
        return p.reshape(-1, maps.shape[-1]) if maps.ndim == 5 else p.reshape(-1)

    @staticmethod
    def _read(rows: torch.Tensor, flat: torch.Tensor) -> torch.Tensor:
        """rows (N[, C]) at flat (B, K, T, P) -> mean over the P points (B, K, T[, C])."""
        out = torch.index_select(rows, 0, flat.reshape(-1))
        return out.reshape(*flat.shape, *rows.shape[1:]).mean(3)

    # ------------------------------------------------------------------------------------------- cost

    def forward(
        self,
        trajectories: torch.Tensor,
        occupancy: torch.Tensor,
        drivable: torch.Tensor,
        lane_divider: torch.Tensor,
        cost_volume: torch.Tensor,
        speed: torch.Tensor,
        target: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Weighted cost terms per step.

        trajectories: (B, K, T, 3) (x, y, yaw) rear-axle poses at dt..T dt; occupancy, cost_volume: (B, T, X, Y)
        (frame t for step t); drivable, lane_divider: (B, X, Y) in [0, 1]; speed: (B,) m/s; target (B, 2): not
        used by this formulation (accepted for a common interface with CellCost).
        Returns {term: (B, K, T)} float32 for every name in TERMS. Computed in float32 with autocast off: cell
        indices go through float matmuls, which half precision would round to the wrong cell.
        """
        with torch.autocast(device_type=occupancy.device.type, enabled=False):
            f = [t.float() for t in (trajectories, occupancy, drivable, lane_divider, cost_volume, speed)]
            return self._terms(*f)

    def _terms(self, trajectories, occupancy, drivable, lane_divider, cost_volume, speed):
        w = self.w
        traj = trajectories
        kin = trajectory_kinematics(traj, speed, self.dt)
        v = kin["v"]

        T = traj.shape[2]
        A = self._pose_matrices(traj)  # (B, K, T, 3, 2)

        def cells(
            body: torch.Tensor,
        ) -> torch.Tensor:  # body (P, 2) -> padded cell coordinates (B, K, T, P, 2)
            return torch.cat([body, torch.ones_like(body[:, :1])], -1).to(A.dtype) @ A

        # channels read under the footprint; 'unknown' (padding, outside the grid) reads 0 in every one of them
        lane = self.lane_cost_map(lane_divider) if w.lane != 0 else torch.zeros_like(drivable)
        static = torch.stack([1 - drivable, lane], -1)[:, None].expand(-1, T, -1, -1, -1)
        under = torch.cat([torch.stack([occupancy, cost_volume.clamp(0.0, w.learned_clip)], -1), static], -1)
        foot = self._read(self._padded(under), self._flat_index(cells(self.footprint)))  # (B, K, T, 4)
        occ1 = self._read(self._padded(occupancy), self._flat_index(cells(self.inflated)))
        out = {"safety": w.safety * (foot[..., 0] * self.area + v * occ1 * self.area_inflated)}

        # headway box: from the front bumper to L = max(headway_min, v * headway_time) ahead
        L = torch.clamp(v * w.headway_time, min=w.headway_min)  # (B, K, T)
        base = torch.stack(
            [torch.full_like(self.headway_unit[:, 1], self.front), self.headway_unit[:, 1]], -1
        )
        along = self.headway_unit[:, 0].to(A.dtype)  # (Ph,) fraction of L of each base point
        hcells = cells(base) + along[:, None] * (L[..., None] * A[..., 0, :])[..., None, :]
        ahead = self._read(self._padded(occupancy * drivable[:, None]), self._flat_index(hcells))
        out["headway"] = w.headway * ahead * L * self.ego_width

        out["lane"] = w.lane * foot[..., 3] * self.area
        out["drivable"] = w.drivable * foot[..., 2] * self.area
        out["learned"] = w.learned * foot[..., 1]
        out["lateral_acc"] = w.lateral_acc * kin["a_lat"] ** 2
        out["longitudinal_acc"] = w.longitudinal_acc * kin["a_lon"] ** 2
        out["jerk"] = w.jerk * kin["jerk"] ** 2
        out["progress"] = -w.progress * kin["step"][..., 0]
        return out
