"""Observations -> the network's batch, through the dataset's own preprocessing functions (stp3.data.dataset,
stp3.geometry, data_tools.nuscenes): nothing here re-implements an image resize / crop, an intrinsics update, an
egomotion or the ego status.

A camera frame goes the way a synthetic sample went into the batches that trained the network: rendered at the
world's camera size -> JPEG at the writer's quality (``stp3 synth``'s 90) -> decoded -> ``resize_crop`` to
``image.final_dim`` -> (when the training cache held the images) JPEG at the cache's quality and decoded again, as
``stp3 preprocess --cache-images`` stored it. Which of the two is the checkpoint's record of its training data
(``data_source``), not a config flag: the dataset reads cached images whenever the cache has them.
Extrinsics map each camera, at its own exposure time and ego pose, into the flat ego frame of its keyframe, as
``data_tools.nuscenes.sample_cameras`` does; speed and curvature come from CAN-bus-like pose messages of the
driven ego through ``data_tools.nuscenes.can_speed_curvature``, as preprocessing reads the synthetic CAN bus.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from data_tools.nuscenes import can_speed_curvature
from stp3.data.images import decode_jpeg_into, encode_jpeg, image_transform, resize_crop
from stp3.geometry import egomotion, intrinsics_after_resize_crop, sensor_to_present_ego

WRITER_JPEG_QUALITY = 90  # generate_world's default (the images the dataset was made from)


@dataclass
class CameraFrame:
    """One keyframe's cameras: image (N, 3, H, W) uint8 RGB at image.final_dim, intrinsics (N, 3, 3) after the
    resize and crop, extrinsics (N, 4, 4) camera -> this keyframe's flat ego frame, pose (4, 4) the keyframe's
    ego -> world, raw (N, H0, W0, 3) the rendered images (for videos)."""

    image: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    pose: np.ndarray
    raw: np.ndarray


def _jpeg_roundtrip(img: np.ndarray, quality: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> the same image after a JPEG encode/decode at ``quality`` (what the dataset reads)."""
    out = np.empty((3,) + img.shape[:2], np.uint8)
    decode_jpeg_into(np.frombuffer(encode_jpeg(img, quality), np.uint8), out)
    return np.ascontiguousarray(out.transpose(1, 2, 0))


def camera_frame(
    raw: np.ndarray, rig, cameras, cam_poses: list, key_pose: np.ndarray, cfg, image_path: dict | None = None
) -> CameraFrame:
    """raw (N, H0, W0, 3) uint8 rendered images in ``cameras`` order, rig (render.SensorRig), cam_poses N ego
    poses (4, 4) at each camera's exposure, key_pose (4, 4) the keyframe's flat ego pose -> CameraFrame.
    image_path: {'images': 'cache', 'jpeg_quality': q} (the cache's re-encoding) or {'images': 'dataroot'}
    (default)."""
    path = image_path or {"images": "dataroot"}
    imgs, Ks, Es = [], [], []
    for n, name in enumerate(cameras):
        jpg = _jpeg_roundtrip(raw[n], WRITER_JPEG_QUALITY)
        img = resize_crop(jpg, cfg.image)
        if path.get("images") == "cache":
            img = _jpeg_roundtrip(img, int(path["jpeg_quality"]))
        imgs.append(img.transpose(2, 0, 1))
        scale, top, left = image_transform(raw[n].shape[:2], cfg.image)
        Ks.append(intrinsics_after_resize_crop(rig.intrinsics[name], scale, top, left))
        Es.append(sensor_to_present_ego(rig.cam_to_ego[name], cam_poses[n], key_pose))
    return CameraFrame(
        np.stack(imgs), np.stack(Ks).astype(np.float32), np.stack(Es).astype(np.float32), key_pose, raw
    )


class _PoseMessages:
    """The CAN bus API's get_messages(scene, 'pose') over the loop's own ego history."""

    def __init__(self, utime: np.ndarray, speed: np.ndarray, yaw_rate: np.ndarray):
        self.msgs = [
            {"utime": int(u), "vel": [float(v), 0.0, 0.0], "rotation_rate": [0.0, 0.0, float(w)]}
            for u, v, w in zip(utime, speed, yaw_rate)
        ]

    def get_messages(self, scene_name, message_name, print_warnings=False):
        return self.msgs


def ego_status(
    utime: np.ndarray, speed: np.ndarray, yaw_rate: np.ndarray, at_utime: int
) -> tuple[float, float]:
    """Speed (m/s) and curvature (1/m) at ``at_utime`` from pose messages (utime (K,) us, speed (K,), yaw rate
    (K,) rad/s), exactly as preprocessing reads them from the CAN bus."""
    out = can_speed_curvature(_PoseMessages(utime, speed, yaw_rate), "closed-loop", np.array([at_utime]))
    return float(out[0][0]), float(out[1][0])


def build_batch(frames: list, speed: float, curvature: float, command: int, cfg) -> dict:
    """The last R CameraFrames (oldest first) + ego status -> batch (stp3/data/dataset.py) with B = 1:
    image (1, R, N, 3, H, W) uint8, intrinsics (1, R, N, 3, 3), extrinsics (1, R, N, 4, 4), future_egomotion
    (1, R + F, 4, 4) (t -> t+1 for the past, identity for the unknown future, as after a scene's end), speed,
    curvature (1,) float32, command (1,) int64."""
    R = cfg.time.receptive_field
    S = R + cfg.future_frames(True)
    poses = np.stack([f.pose for f in frames])
    ego = np.tile(np.eye(4), (S, 1, 1))
    ego[: R - 1] = egomotion(poses[:-1], poses[1:])
    return {
        "image": torch.from_numpy(np.stack([f.image for f in frames]))[None],
        "intrinsics": torch.from_numpy(np.stack([f.intrinsics for f in frames]))[None],
        "extrinsics": torch.from_numpy(np.stack([f.extrinsics for f in frames]))[None],
        "future_egomotion": torch.from_numpy(ego.astype(np.float32))[None],
        "speed": torch.tensor([speed], dtype=torch.float32),
        "curvature": torch.tensor([curvature], dtype=torch.float32),
        "command": torch.tensor([command], dtype=torch.int64),
    }
