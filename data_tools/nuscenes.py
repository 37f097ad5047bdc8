"""nuScenes access through the official devkit: dataset, splits, maps, CAN bus, calibration, boxes and LiDAR.

The only module (with labels.py and depth.py) that reads a raw dataroot. Every failure that the user can fix
raises :class:`stp3.errors.UserError` with one line naming the file and what to do.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stp3.errors import UserError
from stp3.geometry import (
    flat_pose_matrix,
    invert_pose,
    matrix_yaw,
    pose_matrix,
    quaternion_yaw,
    sensor_to_world,
)

log = logging.getLogger(__name__)

SPLITS = ("train", "val", "test", "mini_train", "mini_val", "train_detect", "train_track")
# 'train' / 'val' of a mini version are the devkit's mini lists (some mini_train scenes are in the full val list)
MINI_SPLITS = {"train": "mini_train", "val": "mini_val"}


def devkit_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("nuscenes-devkit")
    except PackageNotFoundError:  # pragma: no cover
        return "unknown"


def open_dataset(dataroot: str | Path, version: str):
    """``NuScenes(version, dataroot)`` with clear errors for a missing dataroot or version folder."""
    from nuscenes.nuscenes import NuScenes

    dataroot = Path(dataroot)
    if not dataroot.is_dir():
        raise UserError(
            f"nuScenes dataroot {dataroot} does not exist; pass --dataroot pointing at the folder "
            f"that holds {version}/, samples/, sweeps/ and maps/"
        )
    if not (dataroot / version).is_dir():
        found = sorted(p.name for p in dataroot.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        raise UserError(
            f"version folder {dataroot / version} not found (found: {found or 'none'}); "
            f"pass --version with one of them"
        )
    with contextlib.redirect_stdout(io.StringIO()):  # the devkit prints its loading log
        try:
            return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
        except (AssertionError, FileNotFoundError, KeyError, ValueError) as e:
            raise UserError(f"the devkit cannot load {dataroot / version}: {e}") from None


def select_scenes(nusc, splits: list[str]) -> list[tuple[dict, str]]:
    """(scene record, split name) for the scenes of ``splits`` present in the dataset, in table order.

    For a ``*-mini`` version, 'train' and 'val' select the devkit's mini_train and mini_val lists."""
    from nuscenes.utils.splits import create_splits_scenes

    lists = create_splits_scenes()
    bad = [s for s in splits if s not in SPLITS]
    if bad:
        raise UserError(f"unknown split(s) {bad}; choose from {', '.join(SPLITS)}")
    owner: dict[str, str] = {}
    mini = "mini" in str(nusc.version)
    for sp in splits:
        for name in lists[MINI_SPLITS.get(sp, sp) if mini else sp]:
            owner.setdefault(name, sp)
    return [(s, owner[s["name"]]) for s in nusc.scene if s["name"] in owner]


def scene_samples(nusc, scene: dict) -> list[dict]:
    """Keyframe sample records of a scene in time order."""
    out, tok = [], scene["first_sample_token"]
    while tok:
        s = nusc.get("sample", tok)
        out.append(s)
        tok = s["next"]
    return out


def map_path(dataroot: str | Path, location: str) -> Path:
    return Path(dataroot) / "maps" / "expansion" / f"{location}.json"


def open_map(dataroot: str | Path, location: str):
    """``NuScenesMap`` of a location, or UserError saying which expansion file is missing and where it goes."""
    from nuscenes.map_expansion.map_api import NuScenesMap

    p = map_path(dataroot, location)
    if not p.is_file():
        raise UserError(
            f"map expansion {p.name} not found: put the nuScenes map expansion (v1.3) file at {p}"
        )
    try:
        return NuScenesMap(dataroot=str(dataroot), map_name=location)
    except Exception as e:  # the devkit raises bare Exceptions / JSON errors here
        raise UserError(
            f"map expansion {p} cannot be read ({type(e).__name__}: {e}); re-download it"
        ) from None


def open_can_bus(dataroot: str | Path):
    """``NuScenesCanBus`` or None (with one warning) when ``<dataroot>/can_bus`` is absent."""
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus

    d = Path(dataroot) / "can_bus"
    if not d.is_dir():
        log.warning("CAN bus folder %s not found: speed and curvature come from the ego poses instead", d)
        return None
    return NuScenesCanBus(dataroot=str(dataroot))


def can_speed_curvature(can, scene_name: str, timestamps: np.ndarray, min_speed: float = 0.5):
    """Speed (m/s) and curvature (1/m, left positive) at ``timestamps`` (n,) us from the CAN bus 'pose' messages
    (forward velocity; yaw rate / speed, 0 below ``min_speed``), linearly interpolated.

    Returns two (n,) arrays, or None when this scene has no usable CAN data."""
    if can is None:
        return None
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            msgs = can.get_messages(scene_name, "pose", print_warnings=False)
    except Exception:  # blacklisted scene, missing file, bad name: fall back to poses
        return None
    if len(msgs) < 2:
        return None
    t = np.array([m["utime"] for m in msgs], dtype=np.float64)
    vel = np.array([m["vel"] for m in msgs], dtype=np.float64)
    rate = np.array([m["rotation_rate"] for m in msgs], dtype=np.float64)
    order = np.argsort(t)
    t, vel, rate = t[order], vel[order], rate[order]
    ts = np.asarray(timestamps, dtype=np.float64)
    speed = np.interp(ts, t, vel[:, 0])
    yaw_rate = np.interp(ts, t, rate[:, 2])
    curv = np.where(np.abs(speed) >= min_speed, yaw_rate / np.where(speed == 0, 1, speed), 0.0)
    return speed, curv


def pose_speed_curvature(poses: np.ndarray, timestamps: np.ndarray, min_dist: float = 0.25):
    """Speed and curvature from keyframe ego poses by central differences (one-sided at the ends).

    poses: (n, 4, 4) flat ego -> world, timestamps: (n,) us. Curvature = d(yaw) / d(arc), 0 when the ego moved
    less than ``min_dist`` m. Returns two (n,) arrays."""
    n = len(poses)
    if n < 2:
        return np.zeros(n), np.zeros(n)
    i = np.arange(n)
    a, b = np.maximum(i - 1, 0), np.minimum(i + 1, n - 1)
    pos = poses[:, :2, 3]
    yaw = matrix_yaw(poses)
    dt = (timestamps[b] - timestamps[a]) * 1e-6
    ds = np.linalg.norm(pos[b] - pos[a], axis=1)
    # sign of the motion along the heading, so that reversing gives a negative speed
    fwd = np.einsum("ij,ij->i", pos[b] - pos[a], np.stack([np.cos(yaw), np.sin(yaw)], 1))
    speed = np.where(dt > 0, np.sign(fwd) * ds / np.where(dt > 0, dt, 1), 0.0)
    dyaw = np.angle(np.exp(1j * (yaw[b] - yaw[a])))
    curv = np.where(ds >= min_dist, dyaw / np.where(ds > 0, ds, 1) * np.sign(fwd + (fwd == 0)), 0.0)
    return speed, curv


@dataclass
class CameraInfo:
    """One camera of one sample."""

    K: np.ndarray  # (3, 3) original intrinsics
    extrinsics: np.ndarray  # (4, 4) camera -> the sample's flat LIDAR_TOP ego frame
    cam_to_world: np.ndarray  # (4, 4) camera -> world at the camera's own timestamp
    path: str  # relative to the dataroot
    size: tuple[int, int]  # original (H, W)


def sample_ego_pose(nusc, sample: dict) -> np.ndarray:
    """4x4 flat ego -> world of the sample (its LIDAR_TOP ego pose, yaw only)."""
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    ep = nusc.get("ego_pose", sd["ego_pose_token"])
    return flat_pose_matrix(ep["rotation"], ep["translation"])


def sample_cameras(nusc, sample: dict, cameras: list[str], ego_to_world: np.ndarray) -> list[CameraInfo]:
    """Calibration of each camera, with the camera's own ego pose (cameras and LiDAR fire at different times)
    and the roll / pitch dropped by the flat sample frame folded into the extrinsics."""
    world_to_ego = invert_pose(ego_to_world)
    out = []
    for cam in cameras:
        if cam not in sample["data"]:
            raise UserError(f"sample {sample['token']} has no {cam} sample_data; the dataset is incomplete")
        sd = nusc.get("sample_data", sample["data"][cam])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        ep = nusc.get("ego_pose", sd["ego_pose_token"])
        cam_to_world = sensor_to_world(
            pose_matrix(cs["rotation"], cs["translation"]), pose_matrix(ep["rotation"], ep["translation"])
        )
        out.append(
            CameraInfo(
                np.asarray(cs["camera_intrinsic"], dtype=np.float64),
                world_to_ego @ cam_to_world,
                cam_to_world,
                sd["filename"],
                (int(sd["height"]), int(sd["width"])),
            )
        )
    return out


@dataclass
class Annotation:
    """The fields of a sample_annotation that the labels need (world frame)."""

    instance_token: str
    category: str
    visibility: int
    translation: np.ndarray  # (3,)
    size: np.ndarray  # (3,) width, length, height
    yaw: float


def sample_annotations(nusc, sample: dict) -> list[Annotation]:
    out = []
    for tok in sample["anns"]:
        a = nusc.get("sample_annotation", tok)
        vis = nusc.get("visibility", a["visibility_token"])["level"] if a["visibility_token"] else "v0-40"
        out.append(
            Annotation(
                a["instance_token"],
                a["category_name"],
                visibility_level(a["visibility_token"], vis),
                np.asarray(a["translation"], float),
                np.asarray(a["size"], float),
                quaternion_yaw(a["rotation"]),
            )
        )
    return out


def visibility_level(token: str, level_name: str) -> int:
    """nuScenes visibility token '1'..'4' (v0-40, v40-60, v60-80, v80-100) -> int 1..4."""
    if str(token).isdigit():
        return int(token)
    return {"v0-40": 1, "v40-60": 2, "v60-80": 3, "v80-100": 4}.get(level_name, 1)


def lidar_sweeps(nusc, sample: dict, n_sweeps: int) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """The sample's LIDAR_TOP keyframe and up to ``n_sweeps - 1`` previous sweeps.

    Returns a list of (points (P, 3) in the LiDAR frame, lidar -> world 4x4 at that sweep's time, file path).
    Raises UserError naming the file when one is missing or malformed."""
    from nuscenes.utils.data_classes import LidarPointCloud

    out = []
    tok = sample["data"]["LIDAR_TOP"]
    for _ in range(max(1, n_sweeps)):
        sd = nusc.get("sample_data", tok)
        path = os.path.join(nusc.dataroot, sd["filename"])
        try:
            size = os.path.getsize(path)
            if size == 0 or size % (5 * 4):
                raise ValueError(f"{size} bytes is not a whole number of 5-float points")
            pts = LidarPointCloud.from_file(path).points[:3].T.astype(np.float64)
        except (OSError, ValueError) as e:
            raise UserError(f"LiDAR file {path} is missing or corrupt ({e})") from None
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        ep = nusc.get("ego_pose", sd["ego_pose_token"])
        l2w = sensor_to_world(
            pose_matrix(cs["rotation"], cs["translation"]), pose_matrix(ep["rotation"], ep["translation"])
        )
        out.append((pts, l2w, path))
        tok = sd["prev"]
        if not tok:
            break
    return out
