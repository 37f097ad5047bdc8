"""Frames, poses, egomotion, the BEV grid and camera intrinsics (docs/design.md: one convention everywhere).

Conventions:
- quaternions are (w, x, y, z) as in nuScenes; 4x4 matrices map points of the child frame into the parent frame
  (sensor -> ego, ego -> world);
- the ego frame of a sample is its LIDAR_TOP ego pose flattened to yaw only (x forward, y left, z up);
- ``egomotion(pose_t, pose_t1)`` maps points of frame t into frame t+1;
- 6-DoF vectors are (tx, ty, tz, rx, ry, rz) with R = Rz(rz) @ Ry(ry) @ Rx(rx);
- BEV tensors are (..., X, Y): axis -2 indexes x with i = floor((x - x_min) / res_x), axis -1 indexes y.

Functions accept numpy arrays; those marked *array-generic* also accept torch tensors (same ops, same dtype).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np


def _xp(a):
    """torch for torch tensors, numpy otherwise; torch is imported lazily so that data tools start fast."""
    if type(a).__module__.startswith("torch"):
        import torch

        return torch
    return np


# ---------------------------------------------------------------------------------------------- rotations, poses


def quaternion_to_matrix(q: Sequence[float]) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> 3x3 rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """3x3 rotation -> unit quaternion (w, x, y, z) with w >= 0."""
    from pyquaternion import Quaternion

    q = Quaternion(matrix=np.asarray(R, dtype=np.float64), atol=1e-6).elements
    return q if q[0] >= 0 else -q


def yaw_quaternion(yaw: float) -> np.ndarray:
    """Rotation about z by ``yaw`` (rad) as (w, x, y, z)."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def quaternion_yaw(q: Sequence[float]) -> float:
    """Yaw (rad, counter-clockwise about z) of the rotation's x axis projected on the ground plane."""
    R = quaternion_to_matrix(q)
    return float(np.arctan2(R[1, 0], R[0, 0]))


def matrix_yaw(T):
    """Yaw (rad, CCW about z) of the rotation(s) in T (..., 3+, 3+) -> (...). *array-generic*."""
    return _xp(T).arctan2(T[..., 1, 0], T[..., 0, 0])


def pose_matrix(rotation: Sequence[float], translation: Sequence[float], inverse: bool = False) -> np.ndarray:
    """nuScenes (rotation quaternion wxyz, translation xyz) -> 4x4 child -> parent (or parent -> child)."""
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(rotation)
    T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return invert_pose(T) if inverse else T


def flat_pose_matrix(rotation: Sequence[float], translation: Sequence[float]) -> np.ndarray:
    """Ego pose flattened to yaw only (roll and pitch dropped), translation kept: 4x4 ego -> world."""
    return pose_matrix(yaw_quaternion(quaternion_yaw(rotation)), translation)


def invert_pose(T):
    """Inverse of rigid 4x4 transform(s). *array-generic*; T: (..., 4, 4)."""
    xp = _xp(T)
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = np.swapaxes(R, -1, -2) if xp is np else R.transpose(-1, -2)
    out = xp.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1
    return out


def transform_points(T, points):
    """Apply 4x4 transform(s) to points. *array-generic*; T: (..., 4, 4), points: (..., N, 3) -> (..., N, 3)."""
    return points @ T[..., :3, :3].swapaxes(-1, -2) + T[..., None, :3, 3]


def sensor_to_world(sensor_to_ego: np.ndarray, ego_to_world: np.ndarray) -> np.ndarray:
    """Chain a sensor's calibration and an ego pose: 4x4 sensor -> world."""
    return ego_to_world @ sensor_to_ego


def sensor_to_present_ego(
    sensor_to_ego: np.ndarray, ego_to_world: np.ndarray, present_ego_to_world: np.ndarray
) -> np.ndarray:
    """4x4 from a sensor at one time into the (flat) ego frame of another sample."""
    return invert_pose(present_ego_to_world) @ ego_to_world @ sensor_to_ego


def egomotion(pose_t: np.ndarray, pose_t1: np.ndarray) -> np.ndarray:
    """(..., 4, 4) mapping points of ego frame t into ego frame t+1, from the ego -> world poses (..., 4, 4)."""
    return invert_pose(pose_t1) @ pose_t


# ---------------------------------------------------------------------------------------------- 6-DoF vectors


def matrix_to_pose_vec(T):
    """Rigid 4x4 -> (tx, ty, tz, rx, ry, rz), R = Rz(rz) Ry(ry) Rx(rx). *array-generic*; (..., 4, 4) -> (..., 6)."""
    xp = _xp(T)
    R = T[..., :3, :3]
    ry = xp.arcsin(xp.clip(-R[..., 2, 0], -1.0, 1.0))
    rx = xp.arctan2(R[..., 2, 1], R[..., 2, 2])
    rz = xp.arctan2(R[..., 1, 0], R[..., 0, 0])
    return xp.stack([T[..., 0, 3], T[..., 1, 3], T[..., 2, 3], rx, ry, rz], -1)


def pose_vec_to_matrix(v):
    """(tx, ty, tz, rx, ry, rz) -> rigid 4x4. *array-generic*; (..., 6) -> (..., 4, 4)."""
    xp = _xp(v)
    rx, ry, rz = v[..., 3], v[..., 4], v[..., 5]
    cx, sx, cy, sy, cz, sz = xp.cos(rx), xp.sin(rx), xp.cos(ry), xp.sin(ry), xp.cos(rz), xp.sin(rz)
    rows = [
        [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx, v[..., 0]],
        [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx, v[..., 1]],
        [-sy, cy * sx, cy * cx, v[..., 2]],
    ]
    zero = xp.zeros_like(rx)
    one = xp.ones_like(rx)
    mat = [xp.stack(r, -1) for r in rows] + [xp.stack([zero, zero, zero, one], -1)]
    return xp.stack(mat, -2)


# ---------------------------------------------------------------------------------------------- BEV grid


@dataclass(frozen=True)
class BEVGrid:
    """The BEV grid of docs/design.md: x_bound, y_bound, z_bound are [min, max, resolution]."""

    x_bound: tuple
    y_bound: tuple
    z_bound: tuple

    @classmethod
    def from_config(cls, bev) -> "BEVGrid":
        return cls(tuple(bev.x_bound), tuple(bev.y_bound), tuple(bev.z_bound))

    @property
    def resolution(self) -> np.ndarray:
        """(3,) cell size in metres along x, y, z."""
        return np.array([self.x_bound[2], self.y_bound[2], self.z_bound[2]], dtype=np.float64)

    @property
    def lower(self) -> np.ndarray:
        """(3,) lower corner in metres."""
        return np.array([self.x_bound[0], self.y_bound[0], self.z_bound[0]], dtype=np.float64)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(X, Y, Z) number of cells."""
        return tuple(int(round((b[1] - b[0]) / b[2])) for b in (self.x_bound, self.y_bound, self.z_bound))

    @property
    def size(self) -> tuple[int, int]:
        """(X, Y)."""
        return self.shape[:2]

    def _lower_res(self, like, dtype=None):
        """(lower, resolution) of x, y as arrays of ``like``'s kind (numpy, or torch on its device)."""
        lo, res = self.lower[:2], self.resolution[:2]
        if _xp(like) is np:
            return lo, res
        import torch

        dtype = dtype or like.dtype
        return (
            torch.as_tensor(lo, dtype=dtype, device=like.device),
            torch.as_tensor(res, dtype=dtype, device=like.device),
        )

    def metric_to_cell(self, xy):
        """Metric (..., 2) -> integer cell indices (..., 2) by floor (points below the grid get negative ids).

        *array-generic*."""
        lo, res = self._lower_res(xy)
        cells = _xp(xy).floor((xy - lo) / res)
        return cells.astype(np.int64) if _xp(xy) is np else cells.long()

    def cell_to_metric(self, ij):
        """Cell indices (..., 2) -> metric centre of the cell (..., 2), float64. *array-generic*."""
        if _xp(ij) is np:
            ij = np.asarray(ij, dtype=np.float64)
        else:
            import torch

            ij = ij.to(torch.float64)
        lo, res = self._lower_res(ij)
        return lo + (ij + 0.5) * res

    def in_grid(self, ij):
        """Boolean mask (...,) of cell indices (..., 2) inside the grid. *array-generic*."""
        X, Y = self.size
        return (ij[..., 0] >= 0) & (ij[..., 0] < X) & (ij[..., 1] >= 0) & (ij[..., 1] < Y)

    def cell_centers(self) -> np.ndarray:
        """(X, Y, 2) metric centres of every cell."""
        X, Y = self.size
        ii, jj = np.meshgrid(np.arange(X), np.arange(Y), indexing="ij")
        return self.cell_to_metric(np.stack([ii, jj], -1))

    def world_to_pixel_affine(self) -> np.ndarray:
        """3x3 affine: metric (x, y, 1) -> continuous (col=i, row=j) cell coordinates, for rasterizers that take
        (u, v) = (axis -2 index, axis -1 index) in cell units (cell (i, j) spans [i, i+1) x [j, j+1))."""
        res = self.resolution
        lo = self.lower
        return np.array([[1 / res[0], 0, -lo[0] / res[0]], [0, 1 / res[1], -lo[1] / res[1]], [0, 0, 1]])


# ---------------------------------------------------------------------------------------------- images


def resize_crop_params(
    orig_hw: Sequence[int], final_hw: Sequence[int], resize_scale: float = 0.0, top_crop: int = -1
) -> tuple[float, int, int]:
    """(scale, crop_top, crop_left) that turn an image of ``orig_hw`` into ``final_hw``: resize by ``scale``,
    then crop ``crop_top`` rows from the top and centre horizontally.

    ``resize_scale`` 0 fits the width; ``top_crop`` -1 crops whatever rows remain above the final height.
    Raises ValueError when the requested resize and crop cannot produce ``final_hw``.
    """
    H, W = orig_hw
    h, w = final_hw
    scale = resize_scale if resize_scale > 0 else w / W
    new_h, new_w = int(round(H * scale)), int(round(W * scale))
    crop_top = top_crop if top_crop >= 0 else new_h - h
    crop_left = (new_w - w) // 2
    if crop_top < 0 or crop_left < 0 or crop_top + h > new_h:
        raise ValueError(
            f"cannot make a {h}x{w} image from {H}x{W} with resize {scale} and top crop {crop_top}"
        )
    return scale, crop_top, crop_left


def intrinsics_after_resize_crop(K: np.ndarray, scale: float, crop_top: int, crop_left: int) -> np.ndarray:
    """3x3 intrinsics after resizing by ``scale`` then cropping (crop_top, crop_left) pixels."""
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[:2] *= scale
    K2[0, 2] -= crop_left
    K2[1, 2] -= crop_top
    return K2


def project_points(points_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N, 3) -> pixel (u, v) (N, 2) and depth (N,) (z along the optical axis)."""
    depth = points_cam[:, 2]
    uvw = points_cam @ np.asarray(K).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, depth


# ---------------------------------------------------------------------------------------------- commands

LEFT, FORWARD, RIGHT = 0, 1, 2
COMMAND_NAMES = ("LEFT", "FORWARD", "RIGHT")


def command_from_trajectory(final_y: float, threshold: float = 2.0) -> int:
    """docs/design.md's rule on the lateral offset y (m) of the last valid GT point: >= 2 LEFT, <= -2 RIGHT."""
    if final_y >= threshold:
        return LEFT
    if final_y <= -threshold:
        return RIGHT
    return FORWARD
