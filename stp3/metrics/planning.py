"""Open-loop planning metrics: L2 and collision rate at 1 / 2 / 3 s under named protocols, and baselines.

Per sample b and future step t (t = 1..T, 0.5 s apart; trajectories are rear-axle (x, y, yaw) in the present ego
frame, occupancy is the ground-truth BEV of step t in that frame) the per-step quantities are:

- ``l2[b, t]``: Euclidean distance (m) between planned and ground-truth (x, y).
- ``point[b, t]``: the reference code's point collision: the cell of the planned point, indexed as
  ``trunc((x - (x_min + res/2)) / res)`` (the reference's half-cell-shifted truncation), is occupied; points whose
  index falls outside the grid never collide.
- ``box[b, t]``: the reference code's box collision: an axis-aligned footprint (length x width, centred
  ``REFERENCE_FOOTPRINT_FORWARD`` = 0.5 m ahead of the trajectory point, never rotated) rasterized ONCE at the origin
  (the cells whose centres lie inside it), shifted by ``floor(position / res)`` whole cells and clipped onto the grid
  border, touches an occupied cell.
- ``footprint[b, t]`` (ours): the true footprint (cfg.ego.length x cfg.ego.width, centred cfg.ego.rear_axle_to_center
  ahead of the rear axle, rotated by the trajectory's yaw) rasterized at its exact position (cells whose centres lie
  inside the rotated rectangle; cells off the grid are ignored) touches an occupied cell.

Both reference codes (ST-P3 metrics.py PlanningMetric and UniAD planning_metrics.py) drop the point and box
collisions of steps where the ground-truth trajectory's own box collides (``box`` evaluated on the GT); such a step
adds 0 to the collision count but still counts in the denominator. Our footprint collision is excluded the same way,
with the footprint evaluated on the GT trajectory.

Protocols (see docs/evaluation.md): ``stp3`` reports at horizon k steps the mean over steps 1..k of the per-step
means over samples, occupancy = vehicles OR pedestrians; ``uniad`` reports the per-step mean over samples at step k,
occupancy = vehicles only.

Orientation of the reference formulas (``PlanningProtocol.orientation``): both reference files index the BEV
with rows along the forward axis, but ST-P3's columns run to the LEFT (its BEV is the ego frame's: axis -1 = y)
while UniAD's run to the RIGHT (+x of the LiDAR frame: UniAD's ``update`` negates x once more before the shared
``evaluate_coll``). The half-cell-shifted truncation of ``point`` and the ``floor`` shift of ``box`` are not
mirror-symmetric, so the same formula looks up different cells in the two layouts (a point on y = 0 reads cell
Y/2 - 1 in ST-P3's layout and Y/2 in UniAD's). ``orientation="uniad"`` evaluates point and box in UniAD's own
layout: the occupancy mirrored along y, the trajectories with y negated, on the grid whose lateral bounds are
[-y_max, -y_min]; L2 and our footprint do not depend on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, Optional, Sequence

import torch

from stp3.errors import UserError
from stp3.geometry import BEVGrid, invert_pose
from stp3.metrics import CounterMetric, safe_ratio

# ST-P3 / UniAD evaluate_single_coll: box from -L/2 + 0.5 to L/2 + 0.5 along x (forward), -W/2..W/2 along y.
REFERENCE_FOOTPRINT_FORWARD = 0.5


@dataclass(frozen=True)
class PlanningProtocol:
    """How the per-step quantities are turned into the table's numbers."""

    name: str
    cumulative: bool  # True: value at k = mean over steps 1..k (ST-P3); False: value at step k (UniAD)
    classes: tuple  # occupancy: ("vehicle", "pedestrian") or ("vehicle",)
    exclude_gt_collisions: bool = True  # both reference codes do
    seconds: tuple = (1.0, 2.0, 3.0)
    orientation: str = (
        "stp3"  # BEV layout the point / box formulas run in: "stp3" (columns = +y) | "uniad" (-y)
    )


PROTOCOLS: Dict[str, PlanningProtocol] = {
    "stp3": PlanningProtocol("stp3", cumulative=True, classes=("vehicle", "pedestrian")),
    # UniAD's own layout; PlanningProtocol("uniad", False, ("vehicle",)) is the former protocol of this toolkit
    # (UniAD's aggregation in ST-P3's layout), kept reachable for comparisons with old reports
    "uniad": PlanningProtocol("uniad", cumulative=False, classes=("vehicle",), orientation="uniad"),
}
ORIENTATIONS = ("stp3", "uniad")


def get_protocol(name: str) -> PlanningProtocol:
    if name not in PROTOCOLS:
        raise UserError(f"unknown planning protocol '{name}' (choose from {', '.join(PROTOCOLS)})")
    return PROTOCOLS[name]


# ---------------------------------------------------------------------------------------------- per-step quantities


def l2_error(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """pred, gt: (B, T, >=2) (x, y[, yaw]) -> (B, T) Euclidean distance of (x, y) in metres."""
    return torch.linalg.norm(pred[..., :2].double() - gt[..., :2].double(), dim=-1)


def _half_cell_origin(grid: BEVGrid) -> torch.Tensor:
    """(2,) the reference's ``bx``: centre of cell 0 along x and y."""
    return torch.as_tensor(grid.lower[:2] + grid.resolution[:2] / 2, dtype=torch.float64)


def reference_footprint_cells(
    grid: BEVGrid, length: float, width: float, forward: float = REFERENCE_FOOTPRINT_FORWARD
) -> torch.Tensor:
    """Cells of the reference's axis-aligned footprint at the origin: (K, 2) int64 (i, j), cells whose centres lie
    inside [-length/2 + forward, length/2 + forward] x [-width/2, width/2] (boundary included)."""
    bx = _half_cell_origin(grid)
    res = torch.as_tensor(grid.resolution[:2], dtype=torch.float64)
    lo = (torch.tensor([-length / 2 + forward, -width / 2], dtype=torch.float64) - bx) / res
    hi = (torch.tensor([length / 2 + forward, width / 2], dtype=torch.float64) - bx) / res
    ii = torch.arange(math.ceil(lo[0]), math.floor(hi[0]) + 1)
    jj = torch.arange(math.ceil(lo[1]), math.floor(hi[1]) + 1)
    return torch.stack(torch.meshgrid(ii, jj, indexing="ij"), -1).reshape(-1, 2).long()


def _gather(occupancy: torch.Tensor, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
    """occupancy (B, T, X, Y); i, j (B, T, K) in-grid indices -> (B, T, K) bool."""
    B, T, X, Y = occupancy.shape
    flat = occupancy.reshape(B, T, X * Y).bool()
    return torch.gather(flat, 2, (i * Y + j).reshape(B, T, -1))


def box_collision_reference(
    traj: torch.Tensor, occupancy: torch.Tensor, cells: torch.Tensor, grid: BEVGrid
) -> torch.Tensor:
    """The reference box collision. traj: (B, T, >=2) (x, y); occupancy: (B, T, X, Y); cells: (K, 2) from
    :func:`reference_footprint_cells`. Returns (B, T) bool."""
    X, Y = grid.size
    res = torch.as_tensor(grid.resolution[:2], dtype=torch.float64)
    shift = traj[..., :2].double().to(occupancy.device) / res.to(
        occupancy.device
    )  # (B, T, 2) cells, fractional
    pos = torch.floor(cells.to(occupancy.device).double()[None, None] + shift[:, :, None])  # (B, T, K, 2)
    i = pos[..., 0].clamp(0, X - 1).long()  # the reference clips off-grid cells onto the border
    j = pos[..., 1].clamp(0, Y - 1).long()
    return _gather(occupancy, i, j).any(dim=-1)


def point_collision_reference(traj: torch.Tensor, occupancy: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """The reference point collision. traj: (B, T, >=2); occupancy: (B, T, X, Y) -> (B, T) bool."""
    X, Y = grid.size
    dev = occupancy.device
    bx = _half_cell_origin(grid).to(dev)
    res = torch.as_tensor(grid.resolution[:2], dtype=torch.float64, device=dev)
    idx = torch.trunc((traj[..., :2].double().to(dev) - bx) / res).long()  # (B, T, 2), as torch's .long()
    inside = (idx[..., 0] >= 0) & (idx[..., 0] < X) & (idx[..., 1] >= 0) & (idx[..., 1] < Y)
    i = idx[..., 0].clamp(0, X - 1)
    j = idx[..., 1].clamp(0, Y - 1)
    return _gather(occupancy, i[..., None], j[..., None])[..., 0] & inside


def mirrored_grid(grid: BEVGrid) -> BEVGrid:
    """The grid in UniAD's lateral orientation: column c covers -y in [-y_max + c res, ...), i.e. our column
    Y - 1 - c."""
    lo, hi, res = grid.y_bound
    return BEVGrid(tuple(grid.x_bound), (-hi, -lo, res), tuple(grid.z_bound))


def to_uniad_layout(traj: torch.Tensor, occupancy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """traj (B, T, >=2) (x, y[, yaw]) and occupancy (B, T, X, Y) in our layout -> the same in UniAD's (y and yaw
    negated, columns reversed); use with :func:`mirrored_grid`."""
    flip = torch.ones(traj.shape[-1], dtype=traj.dtype, device=traj.device)
    flip[1:3] = -1
    return traj * flip, occupancy.flip(-1)


def footprint_cells(
    traj: torch.Tensor, grid: BEVGrid, length: float, width: float, rear_to_center: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cells of the heading-aware footprint of each pose.

    traj: (..., 3) rear-axle (x, y, yaw). Returns cells (..., K, 2) int64 candidate (i, j) and inside (..., K) bool:
    the cell's centre lies in the rotated rectangle AND the cell is on the grid."""
    dev = traj.device
    lower = torch.as_tensor(grid.lower[:2], dtype=torch.float64, device=dev)
    res = torch.as_tensor(grid.resolution[:2], dtype=torch.float64, device=dev)
    X, Y = grid.size
    t = traj.double()
    c, s = torch.cos(t[..., 2]), torch.sin(t[..., 2])
    centre = t[..., :2] + rear_to_center * torch.stack([c, s], -1)  # (..., 2)
    # candidate window: every cell within the half-diagonal of the centre
    n = (math.hypot(length, width) / 2 / res + 1).ceil().long()  # (2,) cells
    di = torch.arange(-int(n[0]), int(n[0]) + 1, device=dev)
    dj = torch.arange(-int(n[1]), int(n[1]) + 1, device=dev)
    d = torch.stack(torch.meshgrid(di, dj, indexing="ij"), -1).reshape(-1, 2)  # (K, 2)
    base = torch.floor((centre - lower) / res).long()  # (..., 2)
    cells = base[..., None, :] + d  # (..., K, 2)
    rel = (
        lower + (cells.double() + 0.5) * res - centre[..., None, :]
    )  # cell centre relative to the box centre
    along = rel[..., 0] * c[..., None] + rel[..., 1] * s[..., None]
    across = -rel[..., 0] * s[..., None] + rel[..., 1] * c[..., None]
    eps = 1e-9  # a centre exactly on an edge counts as inside, whatever the rounding of cos / sin
    inside = (along.abs() <= length / 2 + eps) & (across.abs() <= width / 2 + eps)
    inside &= (cells[..., 0] >= 0) & (cells[..., 0] < X) & (cells[..., 1] >= 0) & (cells[..., 1] < Y)
    return cells, inside


def footprint_collision(
    traj: torch.Tensor,
    occupancy: torch.Tensor,
    grid: BEVGrid,
    length: float,
    width: float,
    rear_to_center: float,
) -> torch.Tensor:
    """Our heading-aware collision. traj: (B, T, 3); occupancy: (B, T, X, Y) -> (B, T) bool."""
    X, Y = grid.size
    cells, inside = footprint_cells(traj.to(occupancy.device), grid, length, width, rear_to_center)
    i = cells[..., 0].clamp(0, X - 1)
    j = cells[..., 1].clamp(0, Y - 1)
    return (_gather(occupancy, i, j) & inside).any(dim=-1)


# ---------------------------------------------------------------------------------------------- accumulator

STEP_COUNTERS = ("count", "l2", "point", "box", "footprint", "gt_box", "gt_footprint")


class PlanningMetrics(CounterMetric):
    """L2 (m) and collision rates (%) of planned trajectories under one protocol.

    Counters, each (T,) per future step: count (valid GT steps), l2 (sum), point, box, footprint (collisions after
    the GT exclusion), gt_box, gt_footprint (steps where the GT itself collides: the excluded ones)."""

    def __init__(
        self,
        grid: BEVGrid,
        horizon: int,
        dt: float,
        protocol: str | PlanningProtocol = "stp3",
        ego_length: float = 4.084,
        ego_width: float = 1.85,
        rear_axle_to_center: float = 1.44,
    ) -> None:
        super().__init__()
        self.grid = grid
        self.horizon = horizon
        self.dt = dt
        self.protocol = get_protocol(protocol) if isinstance(protocol, str) else protocol
        if self.protocol.orientation not in ORIENTATIONS:
            raise UserError(
                f"planning protocol '{self.protocol.name}': orientation must be one of "
                f"{', '.join(ORIENTATIONS)}, got '{self.protocol.orientation}'"
            )
        self.ego = (ego_length, ego_width, rear_axle_to_center)
        # the grid the reference formulas run on (UniAD's layout: mirrored lateral bounds)
        self.ref_grid = mirrored_grid(grid) if self.protocol.orientation == "uniad" else grid
        self.cells = reference_footprint_cells(self.ref_grid, ego_length, ego_width)
        for name in STEP_COUNTERS:
            self.add_counter(name, (horizon,))

    @classmethod
    def from_config(cls, cfg, protocol: str = "stp3") -> "PlanningMetrics":
        return cls(
            BEVGrid.from_config(cfg.bev),
            cfg.planning.horizon,
            cfg.time.dt,
            protocol,
            cfg.ego.length,
            cfg.ego.width,
            cfg.ego.rear_axle_to_center,
        )

    def occupancy(self, vehicles: torch.Tensor, pedestrians: Optional[torch.Tensor]) -> torch.Tensor:
        """The protocol's occupancy from (B, T, X, Y) masks -> (B, T, X, Y) bool."""
        occ = vehicles.bool()
        if "pedestrian" in self.protocol.classes:
            if pedestrians is None:
                raise UserError(f"planning protocol '{self.protocol.name}' needs pedestrian occupancy")
            occ = occ | pedestrians.bool()
        return occ

    def update(
        self,
        pred: torch.Tensor,
        gt: torch.Tensor,
        gt_mask: Optional[torch.Tensor],
        vehicles: torch.Tensor,
        pedestrians: Optional[torch.Tensor] = None,
    ) -> None:
        """pred, gt: (B, T, 3) rear-axle (x, y, yaw), present ego frame; gt_mask: (B, T) bool valid GT steps (None =
        all); vehicles, pedestrians: (B, T, X, Y) ground-truth occupancy of future steps 1..T, present ego frame."""
        T = self.horizon
        if pred.shape[1:] != (T, 3) or gt.shape != pred.shape:
            raise UserError(
                f"planning metrics: trajectories must be (B, {T}, 3), got planned {tuple(pred.shape)} "
                f"and ground truth {tuple(gt.shape)}"
            )
        if vehicles.shape[:2] != pred.shape[:2] or tuple(vehicles.shape[2:]) != tuple(self.grid.size):
            raise UserError(
                f"planning metrics: occupancy must be (B, {T}, {self.grid.size[0]}, "
                f"{self.grid.size[1]}), got {tuple(vehicles.shape)}"
            )
        occ = self.occupancy(vehicles, pedestrians)
        dev = occ.device
        pred, gt = pred.to(dev), gt.to(dev)
        valid = (
            torch.ones(pred.shape[:2], dtype=torch.bool, device=dev)
            if gt_mask is None
            else gt_mask.to(dev).bool()
        )
        length, width, r2c = self.ego
        if self.protocol.orientation == "uniad":
            pred_ref, occ_ref = to_uniad_layout(pred, occ)
            gt_ref, _ = to_uniad_layout(gt, occ[:, :0])
        else:
            pred_ref, gt_ref, occ_ref = pred, gt, occ
        gt_box = box_collision_reference(gt_ref, occ_ref, self.cells, self.ref_grid)
        gt_fp = footprint_collision(gt, occ, self.grid, length, width, r2c)
        keep_ref = ~gt_box if self.protocol.exclude_gt_collisions else torch.ones_like(gt_box)
        keep_fp = ~gt_fp if self.protocol.exclude_gt_collisions else torch.ones_like(gt_fp)
        per_step = {
            "count": valid,
            "l2": torch.where(valid, l2_error(pred, gt), torch.zeros((), dtype=torch.float64, device=dev)),
            "point": point_collision_reference(pred_ref, occ_ref, self.ref_grid) & keep_ref & valid,
            "box": box_collision_reference(pred_ref, occ_ref, self.cells, self.ref_grid) & keep_ref & valid,
            "footprint": footprint_collision(pred, occ, self.grid, length, width, r2c) & keep_fp & valid,
            "gt_box": gt_box & valid,
            "gt_footprint": gt_fp & valid,
        }
        for name, v in per_step.items():
            self.counter(name).add_(v.double().sum(0).cpu())

    def update_from_batch(
        self, pred: torch.Tensor, batch: Dict[str, torch.Tensor], target_present: int
    ) -> None:
        """pred: (B, T, 3), e.g. outputs['refined_trajectory']; batch: the dataset's batch (gt_trajectory (B, T, 3),
        gt_trajectory_mask (B, T), segmentation and pedestrian (B, S, X, Y) with S >= target_present + 1 + T);
        target_present: the present's index in the batch, R - 1 (cfg.time.receptive_field - 1)."""
        T = self.horizon
        sl = slice(target_present + 1, target_present + 1 + T)
        if batch["segmentation"].shape[1] < target_present + 1 + T:
            raise UserError(
                f"planning metrics need {T} future frames of labels after the present "
                f"(index {target_present}); the batch has {batch['segmentation'].shape[1]} frames"
            )
        self.update(
            pred,
            batch["gt_trajectory"],
            batch.get("gt_trajectory_mask"),
            batch["segmentation"][:, sl],
            batch.get("pedestrian")[:, sl] if batch.get("pedestrian") is not None else None,
        )

    def per_step(self) -> Dict[str, list]:
        """Per-step values over samples: l2 (m) and collision rates (%), lists of T floats (NaN without data)."""
        cnt = self.counter("count")
        out = {"l2": safe_ratio(self.counter("l2"), cnt).tolist()}
        for name in ("point", "box", "footprint", "gt_box", "gt_footprint"):
            out[name] = safe_ratio(self.counter(name), cnt, 100.0).tolist()
        return out

    def compute(self) -> Dict[str, float]:
        """Keys ``l2_{s}s``, ``collision_point_{s}s``, ``collision_box_{s}s``, ``collision_footprint_{s}s`` for each
        protocol second s within the horizon, and ``samples`` (valid first steps) and ``gt_collision_box_steps``."""
        steps = self.per_step()
        names = {
            "l2": "l2",
            "point": "collision_point",
            "box": "collision_box",
            "footprint": "collision_footprint",
        }
        res: Dict[str, float] = {}
        for s in self.protocol.seconds:
            k = int(round(s / self.dt))
            if k < 1 or k > self.horizon:
                continue
            label = f"{s:g}s"
            for key, out_name in names.items():
                vals = torch.tensor(steps[key][:k], dtype=torch.float64)
                if self.protocol.cumulative:
                    res[f"{out_name}_{label}"] = float(vals.mean())  # NaN if any step has no data
                else:
                    res[f"{out_name}_{label}"] = float(vals[-1])
        res["samples"] = float(self.counter("count")[0])
        res["gt_collision_box_steps"] = float(self.counter("gt_box").sum())
        res["gt_collision_footprint_steps"] = float(self.counter("gt_footprint").sum())
        return res

    def undefined_reasons(self) -> Dict[str, str]:
        out = {}
        for s in self.protocol.seconds:
            why = (
                f"a step up to {s:g} s has no valid ground-truth step in any sample"
                if self.protocol.cumulative
                else f"no sample has a valid ground-truth step at {s:g} s"
            )
            for name in ("l2", "collision_point", "collision_box", "collision_footprint"):
                out[f"{name}_{s:g}s"] = why
        out["per_step"] = "null entries: steps without any valid ground-truth step"
        return out


# ---------------------------------------------------------------------------------------------- baselines


def _inverse_flat(E: torch.Tensor) -> torch.Tensor:
    """Rigid transforms E (..., 4, 4) -> their inverses (..., 4, 4) float64."""
    return invert_pose(E.double())


def speed_from_egomotion(egomotion: torch.Tensor, dt: float) -> torch.Tensor:
    """egomotion: (B, 4, 4) mapping frame t-1 into frame t (future_egomotion[R-2]) -> (B,) m/s over that step."""
    return torch.linalg.norm(_inverse_flat(egomotion)[:, :2, 3], dim=-1) / dt


def constant_velocity_trajectory(speed: torch.Tensor, horizon: int, dt: float) -> torch.Tensor:
    """Straight ahead at constant speed: speed (B,) m/s -> (B, T, 3) with x = v * k * dt, y = 0, yaw = 0."""
    k = torch.arange(1, horizon + 1, dtype=torch.float64, device=speed.device) * dt
    x = speed.double()[:, None] * k[None]
    return torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], -1).float()


def constant_motion_trajectory(egomotion: torch.Tensor, horizon: int) -> torch.Tensor:
    """The last past step's motion repeated (constant speed AND yaw rate).

    egomotion: (B, 4, 4) mapping frame R-2 into frame R-1. The pose of frame R-1+k in frame R-1 is M^k with
    M = egomotion^-1 (the pose of the next frame in the current one). Returns (B, T, 3) rear-axle (x, y, yaw)."""
    M = _inverse_flat(egomotion)
    pose = M.clone()
    out = []
    for _ in range(horizon):  # T matrix products, not a per-element loop
        out.append(torch.stack([pose[:, 0, 3], pose[:, 1, 3], torch.atan2(pose[:, 1, 0], pose[:, 0, 0])], -1))
        pose = pose @ M
    return torch.stack(out, 1).float()


def baseline_trajectories(
    batch: Dict[str, torch.Tensor], receptive_field: int, horizon: int, dt: float
) -> Dict[str, torch.Tensor]:
    """Baselines scored on the same samples as the model: 'constant_velocity' (straight at the speed of the last
    past step, from future_egomotion[R-2]; falls back to batch['speed'] when R == 1) and 'constant_motion' (the last
    past step's motion, with its yaw rate, repeated). Each (B, T, 3). Uses no future information."""
    if receptive_field >= 2:
        E = batch["future_egomotion"][:, receptive_field - 2]
        speed = speed_from_egomotion(E, dt)
        return {
            "constant_velocity": constant_velocity_trajectory(speed, horizon, dt),
            "constant_motion": constant_motion_trajectory(E, horizon),
        }
    return {"constant_velocity": constant_velocity_trajectory(batch["speed"], horizon, dt)}


__all__: Sequence[str] = [
    "REFERENCE_FOOTPRINT_FORWARD",
    "PlanningProtocol",
    "PROTOCOLS",
    "get_protocol",
    "l2_error",
    "reference_footprint_cells",
    "box_collision_reference",
    "point_collision_reference",
    "mirrored_grid",
    "to_uniad_layout",
    "footprint_cells",
    "footprint_collision",
    "PlanningMetrics",
    "speed_from_egomotion",
    "constant_velocity_trajectory",
    "constant_motion_trajectory",
    "baseline_trajectories",
]
