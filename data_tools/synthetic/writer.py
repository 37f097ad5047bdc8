"""Write a synthetic world as a nuScenes dataroot: the 13 tables, camera JPEGs, LIDAR_TOP .pcd.bin (keyframes and
optional intermediate sweeps), the maps (raster masks and, from mapexpansion.py, the map expansion v1.3 for the four
locations) and the CAN bus (canbus.py). The world's truth comes from truth.build_world; the writer fills in each
scene's samples and annotations as it writes them.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
from pathlib import Path as FsPath

import cv2
import numpy as np

from data_tools.check import TABLES
from stp3.config import CAMERAS
from stp3.errors import UserError, check_writable
from stp3.geometry import matrix_to_quaternion, yaw_quaternion

from .canbus import can_bus_messages
from .mapexpansion import map_expansion
from .render import CAMERA_SPECS
from .truth import (
    VERSIONS,
    AnnotationTruth,
    SampleTruth,
    SceneTruth,
    Tokens,
    WorldSummary,
    build_world,
    scene_names,
)
from .world import BARRIER, BUS, CAR, CONE, FLOAT_GAP, KEYFRAME_DT, LOCATIONS, PEDESTRIAN, TRUCK

__all__ = [
    "VERSIONS",
    "AnnotationTruth",
    "SampleTruth",
    "SceneTruth",
    "Tokens",
    "WorldSummary",
    "build_world",
    "camera_time_offset",
    "generate_world",
    "scene_description",
    "scene_names",
    "visibility_level",
    "write_world",
]

log = logging.getLogger(__name__)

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


def camera_time_offset(name: str) -> float:
    """Seconds from the LIDAR_TOP keyframe to a camera's exposure: cameras fire as the spinning LiDAR sweeps past
    their yaw (nuScenes: a few tens of ms)."""
    yaw = CAMERA_SPECS[name][1]
    a = (-yaw + 180.0) % 360.0 - 180.0  # clockwise angle from the front, (-180, 180]
    return 0.005 + 0.04 * a / 180.0


# ---------------------------------------------------------------------------------------------- tables


def scene_description(sc: SceneTruth) -> str:
    """The scene table's description: machine-readable ``key=value`` fields first, separated by "; ", then prose,
    e.g. "scenario=lead_brake; event_t=8.75; town=eastleigh; synthetic lead_brake drive, boston-seaport" (event_t:
    seconds from the first keyframe to the event, event scenarios only; town: a named town or "seed-S", the
    layout of world seed S), then the scene's own ``fields`` (a recorded drive: "recovery=perturb;
    expert=0.00-6.00,7.50-19.90; ...", docs/closed_loop.md). stp3.data.description.parse_description reads it."""
    fields = [f"scenario={sc.scenario}"]
    if sc.world.event_time is not None:
        fields.append(f"event_t={sc.world.event_time:.2f}")
    if sc.town:
        fields.append(f"town={sc.town}")
    fields += [f"{k}={v}" for k, v in sc.fields]
    return "; ".join(fields + [f"synthetic {sc.scenario} drive, {sc.location}"])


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
        self.tok = Tokens(summary.seed)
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
        d = self.root / "can_bus"
        for name, rows in can_bus_messages(sc).items():
            _dump(d / f"{sc.name}_{name}.json", rows)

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
        expansion = map_expansion(m, tok)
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


def _dump(path: FsPath, obj) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, separators=(",", ":"))
