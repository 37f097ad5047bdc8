"""Pseudo-depth for the auxiliary depth loss: LiDAR points projected into each camera, stored sparse as
(u, v, d) in original pixels (d = camera z, metres). Pixels without a point simply have no entry, so "no depth"
never collides with any depth value."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stp3.geometry import invert_pose, project_points, transform_points

MIN_DEPTH = 0.1  # m in front of the camera; closer points are behind / on the lens


def project_to_camera(
    points_world: np.ndarray, cam_to_world: np.ndarray, K: np.ndarray, size_hw: tuple[int, int]
) -> np.ndarray:
    """World points (P, 3) -> (Q, 3) float32 (u, v, d) of those in front of the camera and inside the image.

    cam_to_world: (4, 4), K: (3, 3) original intrinsics, size_hw: original (H, W)."""
    pc = transform_points(invert_pose(cam_to_world), points_world)
    uv, d = project_points(pc[pc[:, 2] > MIN_DEPTH], K)
    H, W = size_hw
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    return np.concatenate([uv[inside], d[inside, None]], 1).astype(np.float32)


def sweeps_to_world(sweeps: list[tuple[np.ndarray, np.ndarray, str]]) -> np.ndarray:
    """LiDAR sweeps (points (P, 3) in the LiDAR frame, lidar -> world (4, 4)) -> world points (sum P, 3).

    Each sweep is placed in the world with the ego pose of its own timestamp; projecting the result with a
    camera's pose at the camera's timestamp then motion-compensates the static scene into that camera."""
    return np.concatenate([transform_points(l2w, pts) for pts, l2w, _ in sweeps], 0)


def released_dense_path(dataroot: str | Path, camera: str, image_filename: str) -> Path:
    """ST-P3's released dense depth map of an image: depths/<CAM>/npy/<image basename>.npy."""
    return Path(dataroot) / "depths" / camera / "npy" / (Path(image_filename).stem + ".npy")


def dense_to_sparse(depth: np.ndarray, size_hw: tuple[int, int], target_px: int = 4) -> np.ndarray:
    """Dense depth map (h, w) (0 or non-finite = no depth) -> (Q, 3) float32 (u, v, d) in original pixels of an
    (H, W) image, keeping the nearest depth in blocks of about ``target_px`` original pixels (compact storage)."""
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim == 3:
        depth = depth[..., 0]
    h, w = depth.shape
    H, W = size_hw
    b = max(1, int(round(target_px * w / W)))
    hb, wb = h // b, w // b
    d = np.where(np.isfinite(depth) & (depth > 0), depth, np.inf)[: hb * b, : wb * b]
    blocks = d.reshape(hb, b, wb, b).transpose(0, 2, 1, 3).reshape(hb, wb, b * b)
    best = blocks.min(-1)
    k = blocks.argmin(-1)
    rows = np.arange(hb)[:, None] * b + k // b
    cols = np.arange(wb)[None, :] * b + k % b
    ok = np.isfinite(best)
    u = (cols[ok] + 0.5) * W / w
    v = (rows[ok] + 0.5) * H / h
    return np.stack([u, v, best[ok]], 1).astype(np.float32)
