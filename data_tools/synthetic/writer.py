"""Write a synthetic world as a nuScenes dataroot: the 13 tables, camera JPEGs, LIDAR_TOP .pcd.bin (keyframes and
optional intermediate sweeps), map expansion v1.3 for the four locations with their raster masks, and CAN bus.

Tokens are 32 hex digits of a SHA-1 over (seed, table, key): deterministic per seed, unique per world.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path as FsPath

import cv2
import numpy as np

from data_tools.check import CAN_BLACKLIST, TABLES
from stp3.config import CAMERAS
from stp3.errors import UserError, check_writable
from stp3.geometry import matrix_to_quaternion, yaw_quaternion

from .render import CAMERA_SPECS, Renderer, SensorRig, make_rig
from .scenarios import EVENT_SCENARIOS
from .scenes import SCENARIOS, make_world_scenes
from .towns import town_city
from .world import (
    BARRIER,
    BUS,
    CAR,
    CONE,
    FLOAT_GAP,
    KEYFRAME_DT,
    LOCATIONS,
    PEDESTRIAN,
    TRUCK,
    City,
    SceneWorld,
    ground_pose,
    world_grades,
)

log = logging.getLogger(__name__)

VERSIONS = ("v1.0-mini", "v1.0-trainval")
ANNOTATION_RANGE = 75.0  # m from the ego: covers the corners of a +-50 m BEV grid
# annotated boxes are this much larger than the object on every side and on top (annotators draw them loose, and
# LiDAR returns lie exactly on the object's faces); the bottom lies between the ground and the object (which stands
# world.FLOAT_GAP above it), so that the devkit's points_in_box counts exactly the object's own returns
ANNOTATION_MARGIN = 0.05
VISIBILITY_LEVELS = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)
CATEGORY_DESCRIPTIONS = {
    CAR.category: "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, wagons, vans.",
    TRUCK.category: "Vehicles primarily designed to haul cargo including pick-ups, lorrys, trucks and semi-tractors.",
    BUS.category: "Rigid bus.",
    PEDESTRIAN.category: "Adult subcategory.",
    BARRIER.category: "Temporary road barrier placed in the scene in order to redirect traffic.",
    CONE.category: "All types of traffic cone.",
}
ATTRIBUTES = {
    "vehicle.moving": "Vehicle is moving.",
    "vehicle.stopped": "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move.",
    "vehicle.parked": "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    "pedestrian.moving": "The human is moving.",
    "pedestrian.standing": "The human is standing.",
}
WHEELBASE = 2.588  # m, Renault Zoe
STEERING_RATIO = 15.0  # steering wheel angle / road wheel angle
CAN_MESSAGES = ("pose", "steeranglefeedback", "vehicle_monitor", "ms_imu", "meta", "route")


def camera_time_offset(name: str) -> float:
    """Seconds from the LIDAR_TOP keyframe to a camera's exposure: cameras fire as the spinning LiDAR sweeps past
    their yaw (nuScenes: a few tens of ms)."""
    yaw = CAMERA_SPECS[name][1]
    a = (-yaw + 180.0) % 360.0 - 180.0  # clockwise angle from the front, (-180, 180]
    return 0.005 + 0.04 * a / 180.0


# ---------------------------------------------------------------------------------------------- truth records


@dataclass
class AnnotationTruth:
    """One sample_annotation as written: translation (3,) box centre, size (3,) = (width, length, height) as in
    nuScenes, yaw (rad), rotation (4,) wxyz, velocity (2,) m/s world frame, visibility 1..4."""

    token: str
    instance_token: str
    agent_index: int
    category: str
    attributes: list
    translation: np.ndarray
    size: np.ndarray
    yaw: float
    rotation: np.ndarray
    velocity: np.ndarray
    visibility: int
    visible_fraction: float
    num_lidar_pts: int


@dataclass
class SampleTruth:
    """One keyframe: ``time`` (s from scene start), ``timestamp`` (us), ``ego_pose`` 4x4 of its LIDAR_TOP, the
    camera sample_data times/poses, annotations."""

    token: str
    index: int
    time: float
    timestamp: int
    ego_pose: np.ndarray
    camera_times: dict
    camera_poses: dict
    lidar_token: str
    camera_tokens: dict
    annotations: list = field(default_factory=list)


@dataclass
class SceneTruth:
    name: str
    token: str
    split: str
    location: str
    scenario: str
    world: SceneWorld
    rig: SensorRig
    samples: list = field(default_factory=list)
    town: str = ""  # the town the scene is in: a named one, or "seed-S" (the world seed's own layout)

    @property
    def decisions(self) -> list:
        """Ego route decisions (i, j, "S" | "L" | "R") at the intersections of the route."""
        return self.world.decisions


@dataclass
class WorldSummary:
    """What was generated, and the world's own truth. ``renderer`` re-renders any scene state from any pose."""

    dataroot: FsPath
    version: str
    seed: int
    image_size: tuple
    lidar_sweeps: int
    city: City
    renderer: Renderer
    scenes: list
    seconds: float = 0.0

    @property
    def n_samples(self) -> int:
        return sum(len(s.samples) for s in self.scenes)

    def scene(self, name: str) -> SceneTruth:
        for s in self.scenes:
            if s.name == name:
                return s
        raise KeyError(name)

    def map_layer(self, layer: str) -> list:
        """Shapely geometries (world frame) of a map-expansion layer; the same for all four locations."""
        return self.renderer.map.polygons(layer)

    def render(self, scene: int | str, t, ego_pose, channels=CAMERAS):
        """Re-render cameras: see Renderer.cameras."""
        sc = self.scenes[scene] if isinstance(scene, int) else self.scene(scene)
        return self.renderer.cameras(sc.world, t, ego_pose, sc.rig, channels)

    def lidar(self, scene: int | str, t: float, ego_pose):
        """Re-cast a LiDAR sweep: see Renderer.lidar."""
        sc = self.scenes[scene] if isinstance(scene, int) else self.scene(scene)
        return self.renderer.lidar(sc.world, t, ego_pose, sc.rig)


# ---------------------------------------------------------------------------------------------- names, splits


def scene_description(sc: "SceneTruth") -> str:
    """The scene table's description: machine-readable ``key=value`` fields first, separated by "; ", then prose,
    e.g. "scenario=lead_brake; event_t=8.75; town=eastleigh; synthetic lead_brake drive, boston-seaport" (event_t:
    seconds from the first keyframe to the event, event scenarios only; town: a named town or "seed-S", the
    layout of world seed S). stp3.metrics.breakdown.parse_description reads it."""
    fields = [f"scenario={sc.scenario}"]
    if sc.world.event_time is not None:
        fields.append(f"event_t={sc.world.event_time:.2f}")
    if sc.town:
        fields.append(f"town={sc.town}")
    return "; ".join(fields + [f"synthetic {sc.scenario} drive, {sc.location}"])


def scene_names(version: str, n_scenes: int) -> list[tuple[str, str]]:
    """(name, split) of each scene from the devkit's official split lists; about a fifth (at least one when there
    are two or more) are val scenes."""
    from nuscenes.utils import splits

    if version not in VERSIONS:
        raise UserError(f"unknown version {version!r}: use one of {', '.join(VERSIONS)}")
    if n_scenes < 1:
        raise UserError(f"number of scenes must be at least 1 (got {n_scenes})")
    n_val = 0 if n_scenes < 2 else max(1, int(round(n_scenes / 5)))
    n_train = n_scenes - n_val
    if version == "v1.0-mini":
        if n_scenes > len(splits.mini_train) + len(splits.mini_val):
            raise UserError(
                f"v1.0-mini has at most 10 scenes (asked for {n_scenes}); use --version v1.0-trainval"
            )
        n_val = min(n_val, len(splits.mini_val))
        n_train = n_scenes - n_val
        train, val = splits.mini_train, splits.mini_val
    else:
        no_can = CAN_BLACKLIST  # the devkit's CAN bus blacklist: avoid those names
        train = [s for s in splits.train if int(s[-4:]) not in no_can]
        val = [s for s in splits.val if int(s[-4:]) not in no_can]
        if n_train > len(train) or n_val > len(val):
            raise UserError(
                f"v1.0-trainval has {len(train)} train and {len(val)} val scene names; asked for "
                f"{n_scenes} scenes"
            )
    # spread the val scenes over the world (scene k's location and scenario depend on k)
    val_pos = {int((j + 0.5) * n_scenes / n_val) for j in range(n_val)} if n_val else set()
    tr, va = iter(train[:n_train]), iter(val[:n_val])
    return [(next(va), "val") if k in val_pos else (next(tr), "train") for k in range(n_scenes)]


# ---------------------------------------------------------------------------------------------- build


class _Tokens:
    def __init__(self, seed: int):
        self.prefix = f"stp3-synth/{seed}/"

    def __call__(self, *parts) -> str:
        return hashlib.sha1((self.prefix + "/".join(str(p) for p in parts)).encode()).hexdigest()[:32]


def build_world(
    version: str = "v1.0-mini",
    n_scenes: int = 4,
    samples_per_scene: int = 16,
    image_size: tuple = (400, 225),
    seed: int = 0,
    lidar_sweeps: int = 0,
    scenarios=None,
    lidar_azimuths: int | None = None,
    dataroot=None,
    town: str | None = None,
) -> WorldSummary:
    """The world's truth without writing files (deterministic per arguments); ``generate_world`` writes it.

    scenarios: None (all "random") or a list of per-scene names from scenes.SCENARIOS (shorter lists are padded
    with "random")."""
    names = scene_names(version, n_scenes)
    if samples_per_scene < 2:
        raise UserError(f"samples per scene must be at least 2 (got {samples_per_scene})")
    W, H = image_size
    if W < 16 or H < 16 or W > 4000 or H > 4000:
        raise UserError(f"image size {W}x{H} out of range: use e.g. 1600x900 or 400x225")
    if lidar_sweeps < 0 or lidar_sweeps > 9:
        raise UserError(f"lidar sweeps per keyframe interval must be in 0..9 (got {lidar_sweeps})")
    scen = list(scenarios or [])
    for s in scen:
        if s not in SCENARIOS:
            raise UserError(f"unknown scenario {s!r}: use one of {', '.join(SCENARIOS)}")
    if len(scen) > n_scenes:
        raise UserError(f"{len(scen)} scenarios given for {n_scenes} scenes")
    if samples_per_scene < 16 and any(s in EVENT_SCENARIOS for s in scen):
        raise UserError(
            f"event scenarios need scenes of at least 16 samples (8 s) around their event, got "
            f"{samples_per_scene}"
        )
    scen += ["random"] * (n_scenes - len(scen))
    rng = np.random.default_rng(seed)
    city = town_city(seed, town)
    renderer = Renderer(city, seed=seed)
    scenes_w = make_world_scenes(
        city,
        np.random.default_rng([seed, 2]),
        [n for n, _ in names],
        samples_per_scene,
        scen,
        grades=world_grades(seed),
    )
    tok = _Tokens(seed)
    az = lidar_azimuths if lidar_azimuths is not None else 1084
    scenes = []
    for (name, split), sw in zip(names, scenes_w):
        rig = make_rig((W, H), np.random.default_rng([seed, 3, sw.index]), lidar_azimuths=az)
        scenes.append(
            SceneTruth(
                name=name,
                token=tok("scene", name),
                split=split,
                location=sw.location,
                scenario=sw.scenario,
                world=sw,
                rig=rig,
                town=city.town,
            )
        )
    del rng
    return WorldSummary(
        dataroot=FsPath(dataroot) if dataroot else FsPath("."),
        version=version,
        seed=seed,
        image_size=(W, H),
        lidar_sweeps=lidar_sweeps,
        city=city,
        renderer=renderer,
        scenes=scenes,
    )


def visibility_level(fraction: float) -> int:
    """nuScenes visibility token 1..4 for the visible fraction of an object's pixels (0-40, 40-60, 60-80, 80-100%)."""
    if fraction > 0.8:
        return 4
    if fraction > 0.6:
        return 3
    if fraction > 0.4:
        return 2
    return 1


def generate_world(
    out_dir,
    version: str = "v1.0-mini",
    n_scenes: int = 4,
    samples_per_scene: int = 16,
    image_size: tuple = (400, 225),
    seed: int = 0,
    lidar_sweeps: int = 0,
    scenarios=None,
    lidar_azimuths: int | None = None,
    jpeg_quality: int = 90,
    progress=None,
    town: str | None = None,
) -> WorldSummary:
    """Generate a world and write it as a nuScenes dataroot at ``out_dir`` (which must not exist or be empty).

    Files are written into ``<out_dir>.tmp-synth`` and renamed at the end. ``progress(done, total)`` is called
    after each sample. Returns the WorldSummary (truth + timing)."""
    t0 = time.time()
    out = FsPath(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"output folder {out} exists and is not empty: remove it or choose another --out")
    parent = out.parent if str(out.parent) else FsPath(".")
    check_writable(parent)
    summary = build_world(
        version,
        n_scenes,
        samples_per_scene,
        image_size,
        seed,
        lidar_sweeps,
        scenarios,
        lidar_azimuths,
        dataroot=out,
        town=town,
    )
    write_world(summary, out, jpeg_quality, progress)
    summary.seconds = time.time() - t0
    return summary


def write_world(summary: WorldSummary, out_dir, jpeg_quality: int = 90, progress=None) -> None:
    """Write a world's truth (``build_world``'s, or scenes assembled elsewhere, e.g. the closed loop's routes) as
    a nuScenes dataroot at ``out_dir`` (absent or empty): into ``<out_dir>.tmp-synth``, renamed at the end."""
    out = FsPath(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"output folder {out} exists and is not empty: remove it or choose another --out")
    parent = out.parent if str(out.parent) else FsPath(".")
    tmp = parent / (out.name + ".tmp-synth")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        _Writer(summary, tmp, jpeg_quality, progress).write()
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


class _Writer:
    def __init__(self, summary: WorldSummary, root: FsPath, jpeg_quality: int, progress):
        self.s = summary
        self.root = root
        self.q = jpeg_quality
        self.progress = progress
        self.tok = _Tokens(summary.seed)
        self.tables = {k: [] for k in TABLES}  # the 13 tables of a nuScenes version folder

    # ------------------------------------------------------------------------------------------ top level
    def write(self):
        for d in ["samples/" + c for c in CAMERAS + ("LIDAR_TOP",)] + [
            "sweeps/LIDAR_TOP",
            "maps/expansion",
            "can_bus",
            self.s.version,
        ]:
            (self.root / d).mkdir(parents=True, exist_ok=True)
        self._static_tables()
        total = sum(len(sc.world.key_times) for sc in self.s.scenes)
        done = 0
        for sc in self.s.scenes:
            self._scene(sc)
            done += len(sc.samples)
            if self.progress:
                self.progress(done, total)
        self._maps()
        for name, rows in self.tables.items():
            _dump(self.root / self.s.version / f"{name}.json", rows)

    def _static_tables(self):
        T = self.tables
        for name, desc in CATEGORY_DESCRIPTIONS.items():
            T["category"].append({"token": self.tok("category", name), "name": name, "description": desc})
        for name, desc in ATTRIBUTES.items():
            T["attribute"].append({"token": self.tok("attribute", name), "name": name, "description": desc})
        for token, level, desc in VISIBILITY_LEVELS:
            T["visibility"].append({"token": token, "level": level, "description": desc})
        for ch in CAMERAS + ("LIDAR_TOP",):
            T["sensor"].append(
                {
                    "token": self.tok("sensor", ch),
                    "channel": ch,
                    "modality": "lidar" if ch == "LIDAR_TOP" else "camera",
                }
            )

    # ------------------------------------------------------------------------------------------ one scene
    def _scene(self, sc: SceneTruth):
        T, tok, sw, rig = self.tables, self.tok, sc.world, sc.rig
        vehicle = "n008" if sc.location == "boston-seaport" else "n015"
        date = time.strftime("%Y-%m-%d-%H-%M-%S", time.gmtime(sw.start_us / 1e6))
        logfile = f"{vehicle}-{date}+0000"
        log_token = tok("log", sc.name)
        T["log"].append(
            {
                "token": log_token,
                "logfile": logfile,
                "vehicle": vehicle,
                "date_captured": date[:10],
                "location": sc.location,
            }
        )
        cs_tok = {}
        for ch in CAMERAS + ("LIDAR_TOP",):
            cs_tok[ch] = tok("calibrated_sensor", sc.name, ch)
            T2S = rig.lidar_to_ego if ch == "LIDAR_TOP" else rig.cam_to_ego[ch]
            T["calibrated_sensor"].append(
                {
                    "token": cs_tok[ch],
                    "sensor_token": tok("sensor", ch),
                    "translation": [float(x) for x in T2S[:3, 3]],
                    "rotation": matrix_to_quaternion(T2S[:3, :3]).tolist(),
                    "camera_intrinsic": [] if ch == "LIDAR_TOP" else rig.intrinsics[ch].tolist(),
                }
            )
        n = len(sw.key_times)
        sample_tokens = [tok("sample", sc.name, k) for k in range(n)]
        sd_chain = {ch: [] for ch in CAMERAS + ("LIDAR_TOP",)}  # sample_data rows in time order per channel
        inst_anns: dict = {}
        for k, t in enumerate(sw.key_times):
            st = self._sample(sc, k, float(t), sample_tokens, logfile, cs_tok, sd_chain)
            sc.samples.append(st)
            for ann in st.annotations:
                inst_anns.setdefault(ann.agent_index, []).append((k, ann))
        for k, stoken in enumerate(sample_tokens):
            T["sample"].append(
                {
                    "token": stoken,
                    "timestamp": sc.samples[k].timestamp,
                    "prev": sample_tokens[k - 1] if k > 0 else "",
                    "next": sample_tokens[k + 1] if k < n - 1 else "",
                    "scene_token": sc.token,
                }
            )
        for rows in sd_chain.values():
            for a, row in enumerate(rows):
                row["prev"] = rows[a - 1]["token"] if a > 0 else ""
                row["next"] = rows[a + 1]["token"] if a < len(rows) - 1 else ""
                T["sample_data"].append(row)
        agents = {a.index: a for a in sw.agents}
        for idx, kanns in sorted(inst_anns.items()):
            anns = [a for _, a in kanns]
            itoken = anns[0].instance_token
            T["instance"].append(
                {
                    "token": itoken,
                    "category_token": tok("category", agents[idx].kind.category),
                    "nbr_annotations": len(anns),
                    "first_annotation_token": anns[0].token,
                    "last_annotation_token": anns[-1].token,
                }
            )
            for a, (k, ann) in enumerate(kanns):
                T["sample_annotation"].append(
                    {
                        "token": ann.token,
                        "sample_token": sample_tokens[k],
                        "instance_token": itoken,
                        "visibility_token": str(ann.visibility),
                        "attribute_tokens": [tok("attribute", x) for x in ann.attributes],
                        "translation": [float(x) for x in ann.translation],
                        "size": [float(x) for x in ann.size],
                        "rotation": [float(x) for x in ann.rotation],
                        "prev": anns[a - 1].token if a > 0 else "",
                        "next": anns[a + 1].token if a < len(anns) - 1 else "",
                        "num_lidar_pts": int(ann.num_lidar_pts),
                        "num_radar_pts": 0,
                    }
                )
        T["scene"].append(
            {
                "token": sc.token,
                "log_token": log_token,
                "nbr_samples": n,
                "first_sample_token": sample_tokens[0],
                "last_sample_token": sample_tokens[-1],
                "name": sc.name,
                "description": scene_description(sc),
            }
        )
        self._can_bus(sc)

    def _sample(
        self, sc: SceneTruth, k: int, t: float, sample_tokens, logfile, cs_tok, sd_chain
    ) -> SampleTruth:
        sw, rig, tok, R = sc.world, sc.rig, self.tok, self.s.renderer
        W, H = rig.image_size
        stoken = sample_tokens[k]
        # intermediate LiDAR sweeps since the previous keyframe belong to this sample (like nuScenes' sweeps/)
        K = self.s.lidar_sweeps
        for j in range(K, 0, -1):
            ts_ = t - j * KEYFRAME_DT / (K + 1)
            self._lidar_sd(sc, ts_, stoken, logfile, cs_tok, sd_chain, key=False)
        lidar_token, pts, hit = self._lidar_sd(sc, t, stoken, logfile, cs_tok, sd_chain, key=True)
        cam_times = {c: t + camera_time_offset(c) for c in CAMERAS}
        cam_poses = {c: sw.ego_pose(cam_times[c]) for c in CAMERAS}
        frame = R.cameras(sw, [cam_times[c] for c in CAMERAS], cam_poses, rig)
        cam_tokens = {}
        for ci, ch in enumerate(CAMERAS):
            ts = sw.timestamp(cam_times[ch])
            sd = tok("sample_data", sc.name, ch, k)
            fname = f"samples/{ch}/{logfile}__{ch}__{ts}.jpg"
            ok, buf = cv2.imencode(
                ".jpg", cv2.cvtColor(frame.images[ci], cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, self.q]
            )
            (self.root / fname).write_bytes(buf.tobytes())
            self._ego_pose(sd, ts, cam_poses[ch])
            sd_chain[ch].append(
                {
                    "token": sd,
                    "sample_token": stoken,
                    "ego_pose_token": sd,
                    "calibrated_sensor_token": cs_tok[ch],
                    "timestamp": ts,
                    "fileformat": "jpg",
                    "is_key_frame": True,
                    "height": H,
                    "width": W,
                    "filename": fname,
                }
            )
            cam_tokens[ch] = sd
        ego = sw.ego_pose(t)
        st = SampleTruth(
            token=stoken,
            index=k,
            time=t,
            timestamp=sw.timestamp(t),
            ego_pose=ego,
            camera_times=cam_times,
            camera_poses=cam_poses,
            lidar_token=lidar_token,
            camera_tokens=cam_tokens,
        )
        # annotations: agents within range; visibility from the id buffers of the six cameras
        n_ids = max([a.index for a in sw.agents], default=0) + 1
        visible = np.bincount(np.clip(frame.ids.reshape(-1), 0, None), minlength=n_ids)
        lidar_counts = np.bincount(np.clip(hit, 0, None), minlength=n_ids)
        boxes = sw.boxes(t)
        for a_i, agent in enumerate(sw.agents):
            c = boxes["center"][a_i]
            if math.hypot(c[0] - ego[0, 3], c[1] - ego[1, 3]) > ANNOTATION_RANGE:
                continue
            proj = frame.projected.get(agent.index, 0)
            vis_px = int(visible[agent.index])
            if lidar_counts[agent.index] == 0 and vis_px == 0:
                continue  # seen by no sensor: nuScenes does not annotate it either
            frac = vis_px / proj if proj > 0 else 0.0
            yaw = float(boxes["yaw"][a_i])
            l_, w_, h_ = boxes["size"][a_i]
            m = ANNOTATION_MARGIN
            bottom = c[2] - h_ / 2 - FLOAT_GAP / 2
            top = c[2] + h_ / 2 + m
            c = np.array([c[0], c[1], (bottom + top) / 2])
            l_, w_, h_ = l_ + 2 * m, w_ + 2 * m, top - bottom
            attr = agent.attribute(t)
            st.annotations.append(
                AnnotationTruth(
                    token=tok("sample_annotation", sc.name, agent.index, k),
                    instance_token=tok("instance", sc.name, agent.index),
                    agent_index=agent.index,
                    category=agent.kind.category,
                    attributes=[attr] if attr else [],
                    translation=c.copy(),
                    size=np.array([w_, l_, h_]),
                    yaw=yaw,
                    rotation=yaw_quaternion(yaw),
                    velocity=boxes["velocity"][a_i],
                    visibility=visibility_level(frac),
                    visible_fraction=min(frac, 1.0),
                    num_lidar_pts=int(lidar_counts[agent.index]),
                )
            )
        return st

    def _lidar_sd(self, sc, t, stoken, logfile, cs_tok, sd_chain, key: bool):
        sw = sc.world
        ts = sw.timestamp(t)
        ego = sw.ego_pose(t)
        pts, hit = self.s.renderer.lidar(sw, t, ego, sc.rig)
        folder = "samples" if key else "sweeps"
        fname = f"{folder}/LIDAR_TOP/{logfile}__LIDAR_TOP__{ts}.pcd.bin"
        (self.root / fname).write_bytes(np.ascontiguousarray(pts, dtype=np.float32).tobytes())
        sd = self.tok("sample_data", sc.name, "LIDAR_TOP", ts)
        self._ego_pose(sd, ts, ego)
        sd_chain["LIDAR_TOP"].append(
            {
                "token": sd,
                "sample_token": stoken,
                "ego_pose_token": sd,
                "calibrated_sensor_token": cs_tok["LIDAR_TOP"],
                "timestamp": ts,
                "fileformat": "pcd",
                "is_key_frame": key,
                "height": 0,
                "width": 0,
                "filename": fname,
            }
        )
        return sd, pts, hit

    def _ego_pose(self, token, ts, pose):
        self.tables["ego_pose"].append(
            {
                "token": token,
                "timestamp": ts,
                "rotation": matrix_to_quaternion(pose[:3, :3]).tolist(),
                "translation": [float(x) for x in pose[:3, 3]],
            }
        )

    # ------------------------------------------------------------------------------------------ CAN bus
    def _can_bus(self, sc: SceneTruth):
        sw = sc.world
        t0, t1 = float(sw.key_times[0]) - 0.8, float(sw.key_times[-1]) + 0.8
        d = self.root / "can_bus"

        def state(hz):
            tt = np.arange(t0, t1, 1.0 / hz)
            return tt, sw.ego_state(tt)

        tt, st = state(50)
        yaw_rate = st["speed"] * st["curvature"]
        poses = []
        for k in range(len(tt)):
            v, a, yw = float(st["speed"][k]), float(st["accel"][k]), float(st["yaw"][k])
            P = ground_pose(st["xy"][k], yw, sw.ground)
            poses.append(
                {
                    "utime": sw.timestamp(tt[k]),
                    "pos": [float(x) for x in P[:3, 3]],
                    "orientation": matrix_to_quaternion(P[:3, :3]).tolist(),
                    "vel": [v, 0.0, 0.0],
                    "accel": [a, v * float(yaw_rate[k]), 9.81],
                    "rotation_rate": [0.0, 0.0, float(yaw_rate[k])],
                }
            )
        _dump(d / f"{sc.name}_pose.json", poses)
        tt, st = state(100)
        steer = STEERING_RATIO * np.arctan(
            WHEELBASE * st["curvature"]
        )  # steering wheel angle (rad), left > 0
        _dump(
            d / f"{sc.name}_steeranglefeedback.json",
            [{"utime": sw.timestamp(tt[k]), "value": float(steer[k])} for k in range(len(tt))],
        )
        yr = st["speed"] * st["curvature"]
        _dump(
            d / f"{sc.name}_ms_imu.json",
            [
                {
                    "utime": sw.timestamp(tt[k]),
                    "linear_accel": [float(st["accel"][k]), float(st["speed"][k] * yr[k]), 9.81],
                    "q": matrix_to_quaternion(
                        ground_pose(st["xy"][k], float(st["yaw"][k]), sw.ground)[:3, :3]
                    ).tolist(),
                    "rotation_rate": [0.0, 0.0, float(yr[k])],
                }
                for k in range(len(tt))
            ],
        )
        tt, st = state(2)
        steer = STEERING_RATIO * np.arctan(WHEELBASE * st["curvature"])
        vm = []
        for k in range(len(tt)):
            v, a = float(st["speed"][k]), float(st["accel"][k])
            rpm = v / (2 * math.pi * 0.3) * 60  # wheel radius 0.3 m
            vm.append(
                {
                    "utime": sw.timestamp(tt[k]),
                    "vehicle_speed": v * 3.6,
                    "steering": math.degrees(steer[k]),
                    "steering_speed": 0.0,
                    "yaw_rate": math.degrees(v * float(st["curvature"][k])),
                    "brake": int(max(0.0, -a) * 20),
                    "brake_switch": 1 + int(a < -0.3),
                    "throttle": int(max(0.0, a) * 100),
                    "gear_position": 7 if v > 0.05 else 0,
                    "left_signal": 0,
                    "right_signal": 0,
                    "rear_left_rpm": rpm,
                    "rear_right_rpm": rpm,
                    "available_distance": 150,
                    "battery_level": 80,
                    "odom": 0,
                    "odom_speed": v * 3.6,
                    "odom_time": 0,
                }
            )
        _dump(d / f"{sc.name}_vehicle_monitor.json", vm)
        route_s = np.arange(0.0, sw.ego.path.length, 5.0)
        route_xy, _, _ = sw.ego.path.at(route_s)
        _dump(d / f"{sc.name}_route.json", [[float(x), float(y)] for x, y in route_xy])
        _dump(
            d / f"{sc.name}_meta.json", {"synthetic": True, "scenario": sc.scenario, "location": sc.location}
        )

    # ------------------------------------------------------------------------------------------ maps
    def _maps(self):
        from .mapgeom import rasterize_polygons

        m = self.s.renderer.map
        T, tok = self.tables, self.tok
        logs_by_loc = {loc: [] for loc in LOCATIONS}
        for sc in self.s.scenes:
            logs_by_loc[sc.location].append(tok("log", sc.name))
        res = 0.1  # the devkit's MapMask default resolution
        npx = int(round(m.size / res))
        prior = rasterize_polygons(m.polygons("drivable_area"), (npx, npx), res, 255)[::-1]  # row 0 = north
        ok, png = cv2.imencode(".png", np.ascontiguousarray(prior))
        expansion = _map_expansion(m, tok)
        blob = json.dumps(expansion, separators=(",", ":")).encode()
        for loc in LOCATIONS:
            mtoken = tok("map", loc)
            (self.root / "maps" / f"{mtoken}.png").write_bytes(png.tobytes())
            T["map"].append(
                {
                    "token": mtoken,
                    "log_tokens": logs_by_loc[loc],
                    "category": "semantic_prior",
                    "filename": f"maps/{mtoken}.png",
                }
            )
            (self.root / "maps" / "expansion" / f"{loc}.json").write_bytes(blob)


def _map_expansion(m, tok) -> dict:
    """CityMap -> the map expansion v1.3 dictionary (every layer NuScenesMap reads; empty where none)."""
    nodes, lines, polygons = [], [], []

    def node(x, y):
        t = tok("map-node", len(nodes))
        nodes.append({"token": t, "x": float(x), "y": float(y)})
        return t

    def ring(coords):
        c = np.asarray(coords)[:-1]  # shapely closes rings; nuScenes does not repeat the first node
        return [node(x, y) for x, y in c[:, :2]]

    def polygon(g):
        t = tok("map-polygon", len(polygons))
        polygons.append(
            {
                "token": t,
                "exterior_node_tokens": ring(g.exterior.coords),
                "holes": [{"node_tokens": ring(h.coords)} for h in g.interiors],
            }
        )
        return t

    def line(coords):
        t = tok("map-line", len(lines))
        lines.append({"token": t, "node_tokens": [node(x, y) for x, y in np.asarray(coords)[:, :2]]})
        return t

    da_token = tok("map-drivable_area", 0)
    # the drivable area as the road segments and intersections that tile it (simple rectangles, as many small
    # polygons as in nuScenes): the devkit's rasterizer fills all exteriors, then clears all holes of a layer
    drivable = [{"token": da_token, "polygon_tokens": [polygon(r["geom"]) for r in m.road_segment]}]
    seg_tokens = [tok("map-road_segment", k) for k in range(len(m.road_segment))]
    road_segment = [
        {
            "token": seg_tokens[k],
            "polygon_token": polygon(r["geom"]),
            "is_intersection": bool(r["is_intersection"]),
            "drivable_area_token": da_token,
        }
        for k, r in enumerate(m.road_segment)
    ]
    lane_tokens = [tok("map-lane", k) for k in range(len(m.lane))]
    conn_tokens = [tok("map-lane_connector", k) for k in range(len(m.lane_connector))]
    block_tokens = [tok("map-road_block", k) for k in range(len(m.road_block))]
    lanes, arcs, conn = [], {}, {t: {"incoming": [], "outgoing": []} for t in lane_tokens + conn_tokens}
    for k, r in enumerate(m.lane):
        t = lane_tokens[k]
        (xa, ya), (xb, yb) = r["start"], r["end"]
        yaw_b = r.get("end_yaw", r["yaw"])
        across = np.array([-math.sin(r["yaw"]), math.cos(r["yaw"])]) * m.lane_width / 2
        across_b = np.array([-math.sin(yaw_b), math.cos(yaw_b)]) * m.lane_width / 2
        lanes.append(
            {
                "token": t,
                "polygon_token": polygon(r["geom"]),
                "lane_type": "CAR",
                "from_edge_line_token": line([np.array(r["start"]) - across, np.array(r["start"]) + across]),
                "to_edge_line_token": line([np.array(r["end"]) - across_b, np.array(r["end"]) + across_b]),
                "left_lane_divider_segments": [],
                "right_lane_divider_segments": [],
            }
        )
        if "pieces" in r:  # a bent lane: arcs along its centre line
            arcs[t] = [_arcline(*piece) for piece in r["pieces"]]
        else:
            arcs[t] = [_arcline("S", (xa, ya, r["yaw"]), math.hypot(xb - xa, yb - ya), None)]
    connectors = []
    for k, r in enumerate(m.lane_connector):
        t = conn_tokens[k]
        connectors.append({"token": t, "polygon_token": polygon(r["geom"])})
        arcs[t] = [_arcline(*piece) for piece in r["pieces"]]
        a_, b_ = lane_tokens[r["from_lane"]], lane_tokens[r["to_lane"]]
        conn[a_]["outgoing"].append(t)
        conn[t]["incoming"].append(a_)
        conn[t]["outgoing"].append(b_)
        conn[b_]["incoming"].append(t)
    blocks = []
    for k, r in enumerate(m.road_block):
        e_a, e_b = (np.asarray(e, np.float64) for e in r["edges"])
        blocks.append(
            {
                "token": block_tokens[k],
                "polygon_token": polygon(r["geom"]),
                "from_edge_line_token": line(e_a),
                "to_edge_line_token": line(e_b),
                "road_segment_token": seg_tokens[r["segment"]],
            }
        )
    carparks = [
        {
            "token": tok("map-carpark_area", k),
            "polygon_token": polygon(r["geom"]),
            "orientation": float(r["yaw"]),
            "road_block_token": block_tokens[r["block"]],
        }
        for k, r in enumerate(m.parking)
    ]
    lights = [
        {
            "token": tok("map-traffic_light", k),
            "line_token": line(r["geom"].coords),
            "traffic_light_type": "VERTICAL",
            "from_road_block_token": block_tokens[r["block"]],
            "items": [
                {
                    "color": c,
                    "shape": "CIRCLE",
                    "rel_pos": {"tx": 0.0, "ty": 0.0, "tz": 3.0 - 0.3 * i, "rx": 0.0, "ry": 0.0, "rz": 0.0},
                    "to_road_block_tokens": [],
                }
                for i, c in enumerate(("RED", "YELLOW", "GREEN"))
            ],
            "pose": {
                "tx": r["pose"][0],
                "ty": r["pose"][1],
                "tz": 3.0,
                "rx": 0.0,
                "ry": 0.0,
                "rz": r["pose"][2],
            },
        }
        for k, r in enumerate(m.traffic_light)
    ]
    ped_tokens = [tok("map-ped_crossing", k) for k in range(len(m.ped_crossing))]
    stops = [
        {
            "token": tok("map-stop_line", k),
            "polygon_token": polygon(r["geom"]),
            "stop_line_type": "TRAFFIC_LIGHT",
            "ped_crossing_tokens": [ped_tokens[r["crossing"]]],
            "traffic_light_tokens": [lights[r["light"]]["token"]],
            "road_block_token": block_tokens[r["block"]],
        }
        for k, r in enumerate(m.stop_line)
    ]
    ped = [
        {
            "token": ped_tokens[k],
            "polygon_token": polygon(r["geom"]),
            "road_segment_token": seg_tokens[r["segment"]],
        }
        for k, r in enumerate(m.ped_crossing)
    ]
    walk = [
        {"token": tok("map-walkway", k), "polygon_token": polygon(r["geom"])} for k, r in enumerate(m.walkway)
    ]
    road_div = [
        {
            "token": tok("map-road_divider", k),
            "line_token": line(r["geom"].coords),
            "road_segment_token": seg_tokens[r["segment"]],
        }
        for k, r in enumerate(m.road_divider)
    ]
    lane_div = []
    for k, r in enumerate(m.lane_divider):
        lt = line(r["geom"].coords)
        nts = lines[-1]["node_tokens"]
        lane_div.append(
            {
                "token": tok("map-lane_divider", k),
                "line_token": lt,
                "lane_divider_segments": [
                    {"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"} for n in nts
                ],
            }
        )
    return {
        "version": "1.3",
        "canvas_edge": [float(m.size), float(m.size)],
        "node": nodes,
        "line": lines,
        "polygon": polygons,
        "drivable_area": drivable,
        "road_segment": road_segment,
        "road_block": blocks,
        "lane": lanes,
        "ped_crossing": ped,
        "walkway": walk,
        "stop_line": stops,
        "carpark_area": carparks,
        "road_divider": road_div,
        "lane_divider": lane_div,
        "traffic_light": lights,
        "lane_connector": connectors,
        "arcline_path_3": arcs,
        "connectivity": conn,
    }


def _arcline(kind: str, start: tuple, length: float, radius) -> dict:
    """One devkit arcline path (map expansion v1.3 ``arcline_path_3``): a straight piece ("S", shape LSL with only
    its middle segment) or a quarter circle ("L" / "R": shape LSL / RSR with only its first segment)."""
    x, y, yaw = (float(v) for v in start)
    if kind == "S":
        end, shape, seg, rad = (
            (x + length * math.cos(yaw), y + length * math.sin(yaw), yaw),
            "LSL",
            [0.0, float(length), 0.0],
            999.999,
        )
    else:
        sgn = 1.0 if kind == "L" else -1.0
        yaw2 = yaw + sgn * length / radius
        cx, cy = x - sgn * radius * math.sin(yaw), y + sgn * radius * math.cos(yaw)  # the arc's centre
        end = (cx + sgn * radius * math.sin(yaw2), cy - sgn * radius * math.cos(yaw2), yaw2)
        shape, seg, rad = ("LSL" if kind == "L" else "RSR"), [float(length), 0.0, 0.0], float(radius)
    wrap = lambda a: (a + math.pi) % (2 * math.pi) - math.pi  # noqa: E731
    return {
        "start_pose": [x, y, wrap(yaw)],
        "end_pose": [float(end[0]), float(end[1]), wrap(end[2])],
        "shape": shape,
        "radius": rad,
        "segment_length": seg,
    }


def _dump(path: FsPath, obj) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, separators=(",", ":"))
