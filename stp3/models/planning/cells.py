"""The cell-count planning cost (``planning.cost_style: cells``): the reference's formulation of ST-P3's cost.

The terms, their weights and scales are those of OpenDriveLab/ST-P3 (stp3/cost.py, configs/nuscenes/Planning.yml),
written for our frame (docs/design.md: x forward, y left, BEV axis -2 = x). Weights: ``cfg.planning.cell_cost``.
Per step t = 1..T (frame t of occupancy and cost volume scores step t), each clamped to [0, term_cap]:

- ``safety``  = w * (n(occ_t, box_0) + v_t * n(occ_t, box_lambda)): n(m, box) the sum of the map over the cells
  whose centres lie in the box, box_0 the footprint (length x width, centre ``box_offset`` ahead of the point),
  box_lambda the footprint grown by lambda on every side, v_t = |p_t - p_(t-1)| / dt (p_0 the origin);
- ``headway`` = w * n(occ_t * drivable, footprint moved L ahead), L = max(headway_distance, v_t * headway_time);
- ``lane``    = w * (d_max - d)^2 for d <= d_max, d the distance from the point's cell to the nearest lane-divider
  cell (divider probability > 0.5), 0 without one;
- ``learned`` = w * cost volume at the point's cell clipped to [0, learned_clip];
- ``drivable`` = w * number of footprint cells whose drivable probability is below 0.5.

Per trajectory (the reference's f_c): ``comfort`` = w * sum over (lateral acc, longitudinal acc, jerk) of
clamp(max_t |a| - dead-band, 0, clip)^2, clamped to [0, term_cap] (accelerations of the ego-frame y and x
coordinates by finite differences at dt, the first acceleration and the first two jerks 0, as the reference);
``progress`` = w * (|p_T - target|^2 when a target is given - max_t x_t), clamped to [-term_cap, term_cap].

Maps are thresholded as in the reference: drivable p < 0.5 -> 0, divider p <= 0.5 -> 0 (exact for 0/1 labels).

Our fixes (defaults) and the reference's bugs (options, ``planning.cell_cost``):

==========================  ============================================  =====================================
look-up                     ours                                          reference (option)
==========================  ============================================  =====================================
footprint cells             rotated with the pose's yaw; cells off the    axis-aligned cells of the box at the
                            grid are unknown (not counted)                origin shifted by the truncated offset
                                                                          of the point; off-grid reads the edge
                                                                          (``reference_box_lookup``)
headway box                 moved L along the heading                     moved L along ego x (same option)
point cell                  floor((p - lower) / res); off the grid: 0     floor((p - lower) / res - 0.5), edge
                                                                          (``reference_point_lookup``)
safety inflation            lambda metres                                 int(lambda / res_x) metres
                                                                          (``lambda_cells_as_metres``)
progress target             |p_T - target|^2 per element with a           mirrored laterally, switched on for
                            non-zero target                               the whole batch when its coordinates
                                                                          sum to >= 0.5 (``reference_target``)
==========================  ============================================  =====================================
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from stp3.geometry import BEVGrid

STEP_TERMS = ("safety", "headway", "lane", "learned", "drivable")  # the reference's order of f_o's sum
TRAJECTORY_TERMS = ("comfort", "progress")
CELL_TERMS = STEP_TERMS + TRAJECTORY_TERMS


def box_cells_at_origin(
    x0: float, x1: float, y0: float, y1: float, centre0: tuple[float, float], res: tuple[float, float]
) -> torch.Tensor:
    """Integer cells (P, 2) long (i along x, j along y) whose centres lie in [x0, x1] x [y0, y1] (m, boundaries
    included); ``centre0`` is the centre of cell (0, 0). Cells may lie off the grid (callers clamp)."""
    u0, u1 = (x0 - centre0[0]) / res[0], (x1 - centre0[0]) / res[0]
    v0, v1 = (y0 - centre0[1]) / res[1], (y1 - centre0[1]) / res[1]
    i = torch.arange(math.ceil(u0), math.floor(u1) + 1)
    j = torch.arange(math.ceil(v0), math.floor(v1) + 1)
    return torch.stack(torch.meshgrid(i, j, indexing="ij"), -1).reshape(-1, 2)


class CellCost(nn.Module):
    """Cell-count cost terms; see the module docstring. No learnable parameters.

    forward(trajectories (B, K, T, 3), occupancy (B, T, X, Y), drivable (B, X, Y), lane_divider (B, X, Y),
    cost_volume (B, T, X, Y), speed (B,), target (B, 2) or None) -> {term: (B, K, T) for STEP_TERMS,
    (B, K) for TRAJECTORY_TERMS}, float32.
    """

    step_terms = STEP_TERMS
    trajectory_terms = TRAJECTORY_TERMS

    def __init__(self, cfg):
        super().__init__()
        self.w = w = cfg.planning.cell_cost
        grid = BEVGrid.from_config(cfg.bev)
        self.size = tuple(int(s) for s in grid.size)
        self.res = (float(grid.resolution[0]), float(grid.resolution[1]))
        self.lower = (float(grid.lower[0]), float(grid.lower[1]))
        self.centre0 = (self.lower[0] + self.res[0] / 2, self.lower[1] + self.res[1] / 2)
        self.dt = float(cfg.time.dt)
        self.offset = float(cfg.ego.rear_axle_to_center if w.box_offset is None else w.box_offset)
        self.half = (float(cfg.ego.length) / 2, float(cfg.ego.width) / 2)
        # the reference converts lambda to cells and then uses the count as metres
        self.lam = (
            float(int(w.safety_lambda / self.res[0])) if w.lambda_cells_as_metres else float(w.safety_lambda)
        )
        hl, hw = self.half
        if w.reference_box_lookup:
            for name, lam in (("box0", 0.0), ("box_lam", self.lam)):
                cells = box_cells_at_origin(
                    -hl + self.offset - lam,
                    hl + self.offset + lam,
                    -hw - lam,
                    hw + lam,
                    self.centre0,
                    self.res,
                )
                self.register_buffer(name, cells, persistent=False)
        else:
            # window of cells around the box centre, large enough for the inflated box at any yaw
            r = math.hypot(hl + self.lam, hw + self.lam)
            ri, rj = math.ceil(r / self.res[0]) + 1, math.ceil(r / self.res[1]) + 1
            di, dj = torch.arange(-ri, ri + 1), torch.arange(-rj, rj + 1)
            self.register_buffer(
                "taps",
                torch.stack(torch.meshgrid(di, dj, indexing="ij"), -1).reshape(-1, 2),
                persistent=False,
            )
        # lane: (d_max - d)^2 of every window tap within d_max; the reference scales row offsets by res_y and
        # column offsets by res_x (equal on square cells)
        d_max = float(w.lane_distance)
        rr, rc = (self.res[1], self.res[0]) if w.reference_point_lookup else self.res
        ni, nj = int(d_max / rr + 1e-9), int(d_max / rc + 1e-9)
        di = torch.arange(-ni, ni + 1)
        dj = torch.arange(-nj, nj + 1)
        off = torch.stack(torch.meshgrid(di, dj, indexing="ij"), -1).reshape(-1, 2)
        dist = torch.sqrt(((off * torch.tensor([rr, rc], dtype=torch.float32)) ** 2).sum(-1))
        kern = torch.where(dist > d_max, torch.zeros_like(dist), (d_max - dist) ** 2)
        self.lane_window = (2 * ni + 1, 2 * nj + 1)
        self.register_buffer("lane_kernel", kern, persistent=False)

    # ------------------------------------------------------------------------------------------ look-ups

    def _gather(
        self, maps: torch.Tensor, i: torch.Tensor, j: torch.Tensor, ok: torch.Tensor | None
    ) -> torch.Tensor:
        """Sum of maps (B, T', X, Y), T' in {1, T}, at cells i, j (B, K, T, P) long of frame t (or 0 when T' = 1)
        over P; cells where ``ok`` (B, K, T, P) bool is False count 0. -> (B, K, T)."""
        B, Tm, X, Y = maps.shape
        _, K, T, P = i.shape
        b = torch.arange(B, device=i.device).view(B, 1, 1, 1)
        t = (
            torch.arange(T, device=i.device).view(1, 1, T, 1)
            if Tm > 1
            else torch.zeros(1, 1, 1, 1, dtype=torch.long, device=i.device)
        )
        if ok is not None:
            i, j = torch.where(ok, i, torch.zeros_like(i)), torch.where(ok, j, torch.zeros_like(j))
        flat = ((b * Tm + t) * X + i) * Y + j
        vals = maps.reshape(-1)[flat.reshape(-1)].view(B, K, T, P)
        if ok is not None:
            vals = vals * ok.to(vals.dtype)
        return vals.sum(-1)

    def _box_sum(self, maps: torch.Tensor, traj: torch.Tensor, lam: float, ahead) -> torch.Tensor:
        """Sum of maps (B, T', X, Y) over the cells of the footprint grown by ``lam`` at the poses traj
        (B, K, T, 3), moved ``ahead`` (float or (B, K, T) m) forward. -> (B, K, T)."""
        X, Y = self.size
        x, y, yaw = traj.unbind(-1)
        if self.w.reference_box_lookup:
            cells = self.box0 if lam == 0.0 else self.box_lam
            xs = x + ahead if not (isinstance(ahead, float) and ahead == 0.0) else x
            # the reference: point / res (x over res_y, y over res_x) + origin cells, truncated, clamped
            off = torch.stack([xs / self.res[1], y / self.res[0]], -1)
            pos = (off[..., None, :] + cells.to(off.dtype)).long()
            return self._gather(maps, pos[..., 0].clamp(0, X - 1), pos[..., 1].clamp(0, Y - 1), None)
        c, s = torch.cos(yaw), torch.sin(yaw)
        along = self.offset + ahead
        cx, cy = x + along * c, y + along * s
        lo = torch.tensor(self.lower, dtype=traj.dtype, device=traj.device)
        res = torch.tensor(self.res, dtype=traj.dtype, device=traj.device)
        centre = torch.stack([cx, cy], -1)
        base = torch.floor((centre - lo) / res).long()  # (B, K, T, 2)
        cells = base[..., None, :] + self.taps  # (B, K, T, P, 2)
        d = lo + (cells.to(traj.dtype) + 0.5) * res - centre[..., None, :]
        u = d[..., 0] * c[..., None] + d[..., 1] * s[..., None]
        v = -d[..., 0] * s[..., None] + d[..., 1] * c[..., None]
        hl, hw = self.half
        ok = (u.abs() <= hl + lam) & (v.abs() <= hw + lam)
        ok &= (cells[..., 0] >= 0) & (cells[..., 0] < X) & (cells[..., 1] >= 0) & (cells[..., 1] < Y)
        return self._gather(maps, cells[..., 0], cells[..., 1], ok)

    def _point_cells(self, traj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Cell (i, j) (B, K, T, 1) long of each trajectory point and its on-grid mask (None: always valid)."""
        X, Y = self.size
        x, y = traj[..., 0:1], traj[..., 1:2]
        if self.w.reference_point_lookup:
            # the reference measures from the centre of cell 0, truncates and clamps
            i = ((x - self.centre0[0]) / self.res[0]).long().clamp(0, X - 1)
            j = ((y - self.centre0[1]) / self.res[1]).long().clamp(0, Y - 1)
            return i, j, None
        i = torch.floor((x - self.lower[0]) / self.res[0]).long()
        j = torch.floor((y - self.lower[1]) / self.res[1]).long()
        return i, j, (i >= 0) & (i < X) & (j >= 0) & (j < Y)

    def lane_cost_map(self, divider: torch.Tensor) -> torch.Tensor:
        """(d_max - d)^2 of the distance d to the nearest divider cell: (B, X, Y) binary -> (B, X, Y)."""
        B, X, Y = divider.shape
        wi, wj = self.lane_window
        padded = F.pad(divider[:, None], (wj // 2, wj // 2, wi // 2, wi // 2))  # no divider off the grid
        windows = F.unfold(padded, kernel_size=(wi, wj))  # (B, taps, X * Y)
        return (windows * self.lane_kernel[None, :, None].to(windows.dtype)).amax(1).reshape(B, X, Y)

    # ------------------------------------------------------------------------------------------ terms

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
        """See the class docstring; computed in float32 with autocast off (cell indices must not be rounded)."""
        with torch.autocast(device_type=occupancy.device.type, enabled=False):
            f = [t.float() for t in (trajectories, occupancy, drivable, lane_divider, cost_volume)]
            return self._terms(*f, None if target is None else target.float())

    def _terms(self, traj, occupancy, drivable, lane_divider, cost_volume, target):
        w, dt = self.w, self.dt
        xy = traj[..., :2]
        prev = torch.cat([torch.zeros_like(xy[..., :1, :]), xy[..., :-1, :]], -2)
        step = xy - prev
        v = torch.sqrt((step**2).sum(-1)) / dt  # (B, K, T)
        # the reference's map rules: drivable kept where p >= 0.5, divider where p > 0.5
        drivable = torch.where(drivable < 0.5, torch.zeros_like(drivable), drivable)
        divider = (lane_divider > 0.5).to(lane_divider.dtype)
        out = {}
        safety = self._box_sum(occupancy, traj, 0.0, 0.0) + self._box_sum(occupancy, traj, self.lam, 0.0) * v
        out["safety"] = safety * w.safety
        ahead = (
            float(w.headway_distance)
            if w.headway_time == 0
            else torch.clamp(v * w.headway_time, min=w.headway_distance)
        )
        out["headway"] = self._box_sum(occupancy * drivable[:, None], traj, 0.0, ahead) * w.headway
        i, j, ok = self._point_cells(traj)
        lane = self._gather(self.lane_cost_map(divider)[:, None], i, j, ok)
        out["lane"] = lane * w.lane
        out["learned"] = self._gather(cost_volume.clamp(0.0, w.learned_clip), i, j, ok) * w.learned
        dangerous = (drivable == 0).to(drivable.dtype)[:, None]
        out["drivable"] = self._box_sum(dangerous, traj, 0.0, 0.0) * w.drivable
        cap = float(w.term_cap)
        if cap > 0:
            for k in STEP_TERMS:
                out[k] = out[k].clamp(0.0, cap)
        out["comfort"] = self._comfort(xy, v)
        out["progress"] = self._progress(xy, target)
        if cap > 0:
            out["comfort"] = out["comfort"].clamp(0.0, cap)
            out["progress"] = out["progress"].clamp(-cap, cap)
        return out

    def _comfort(self, xy: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """(B, K, T, 2) points, (B, K, T) step speeds -> (B, K) weighted comfort."""
        dt = self.dt
        first = xy[..., :1, :] / dt
        vel = torch.cat([first, (xy[..., 1:, :] - xy[..., :-1, :]) / dt], -2)  # (B, K, T, 2)
        acc = torch.cat([torch.zeros_like(vel[..., :1, :]), (vel[..., 1:, :] - vel[..., :-1, :]) / dt], -2)
        a_lat = acc[..., 1].abs().amax(-1)  # the ego-frame y axis, as the reference's "lateral"
        a_lon = acc[..., 0].abs().amax(-1)
        a = torch.cat([torch.zeros_like(v[..., :1]), (v[..., 1:] - v[..., :-1]) / dt], -1)
        jerk = torch.cat([torch.zeros_like(a[..., :2]), (a[..., 2:] - a[..., 1:-1]) / dt], -1)
        jerk = jerk.abs().amax(-1)
        (d_lat, d_lon, d_jerk), (c_lat, c_lon, c_jerk) = self.w.comfort_deadbands, self.w.comfort_clip
        total = torch.clamp(a_lat - d_lat, 0, c_lat) ** 2
        total = total + torch.clamp(a_lon - d_lon, 0, c_lon) ** 2
        total = total + torch.clamp(jerk - d_jerk, 0, c_jerk) ** 2
        return total * self.w.comfort

    def _progress(self, xy: torch.Tensor, target: torch.Tensor | None) -> torch.Tensor:
        """(B, K, T, 2) points, target (B, 2) or None -> (B, K) weighted progress."""
        forward = xy[..., 0].amax(-1)
        to_target = torch.zeros_like(forward)
        if target is not None:
            end = xy[..., -1, :]
            if self.w.reference_target:
                # the reference: target in its axes (x right, y forward) = (-y, x); trajectory as (y, x)
                t_ref = torch.stack([-target[:, 1], target[:, 0]], -1)
                if float(t_ref.sum()) >= 0.5:
                    to_target = ((end.flip(-1) - t_ref[:, None]) ** 2).sum(-1)
            else:
                given = (target != 0).any(-1).to(xy.dtype)[:, None]
                to_target = ((end - target[:, None]) ** 2).sum(-1) * given
        return (to_target - forward) * self.w.progress
