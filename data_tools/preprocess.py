"""`stp3 preprocess`: nuScenes -> one HDF5 file per scene + manifest.json (schema in stp3/data/cache.py).

Orchestration: scene selection by split and shard, resume (complete files of the same config hash are skipped,
partial ones redone), worker processes (forked after the devkit tables and maps are loaded, so they share them),
per-sample skipping of missing / corrupt inputs, and the final summary.
"""

from __future__ import annotations

import copy
import logging
import multiprocessing as mp
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from data_tools import depth as depth_mod
from data_tools import labels as labels_mod
from data_tools import nuscenes as nu
from data_tools.check import jpeg_problem
from stp3.config import Config, config_hash, config_to_dict
from stp3.data import cache
from stp3.data.depth_bins import check_depth_bins_config, depth_bins_spec, sample_depth_bins
from stp3.data.images import encode_jpeg, read_image, resize_crop
from stp3.errors import UserError, check_writable
from stp3.files import LockHeld, check_outside_inputs, hold_lock, lock_owners
from stp3.geometry import BEVGrid, egomotion
from stp3.metrics.breakdown import scenario_label

log = logging.getLogger(__name__)


@dataclass
class PreprocessOptions:
    dataroot: str
    version: str
    out: str
    splits: tuple[str, ...] = ("train", "val")
    workers: int = 0  # 0 or 1: in this process
    shard: tuple[int, int] = (0, 1)  # (k, n), 0 <= k < n: scenes k, k + n, k + 2n, ...
    sweeps: int | None = None  # None: cfg.depth.sweeps
    cache_images: bool | None = None  # None: cfg.data.cache_images
    progress: bool = True


@dataclass
class Summary:
    scenes_total: int = 0
    scenes_done: int = 0
    scenes_skipped_complete: int = 0
    samples: int = 0
    samples_skipped: int = 0
    seconds: float = 0.0
    bytes_on_disk: int = 0
    speed_sources: dict[str, int] = field(default_factory=dict)

    @property
    def samples_per_s(self) -> float:
        return self.samples / self.seconds if self.seconds > 0 else 0.0


def parse_shard(text: str) -> tuple[int, int]:
    """'k/n' -> (k, n) with 0 <= k < n."""
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise UserError(f"--shard must be k/n with integers 0 <= k < n, got '{text}'") from None
    if not (n >= 1 and 0 <= k < n):
        raise UserError(f"--shard must be k/n with 0 <= k < n, got '{text}'")
    return k, n


def effective_config(cfg: Config, opts: PreprocessOptions) -> Config:
    """The config with the run's options folded in, so that the cache's config hash covers them."""
    cfg = copy.deepcopy(cfg)
    if opts.sweeps is not None:
        cfg.depth.sweeps = int(opts.sweeps)
    if opts.cache_images is not None:
        cfg.data.cache_images = bool(opts.cache_images)
    if cfg.depth.sweeps < 1:
        raise UserError(f"--sweeps must be >= 1, got {cfg.depth.sweeps}")
    check_depth_bins_config(cfg)
    return cfg


def cache_config_hash(cfg: Config, version: str) -> str:
    d = {k: config_to_dict(cfg)[k] for k in cache.CACHE_CONFIG_SECTIONS}
    d["version"] = version
    d["schema_version"] = cache.SCHEMA_VERSION
    return config_hash(d)


# ---------------------------------------------------------------------------------------------- one scene


class SceneBuilder:
    """Everything needed to turn scenes into cache files; built once, shared by forked workers."""

    def __init__(self, nusc, cfg: Config, opts: PreprocessOptions, maps: dict, can, chash: str):
        self.nusc, self.cfg, self.opts, self.maps, self.can, self.chash = nusc, cfg, opts, maps, can, chash
        self.grid = BEVGrid.from_config(cfg.bev)
        self.cameras = list(cfg.image.cameras)
        self.dataroot = Path(opts.dataroot)

    def _sample_inputs(self, sample: dict, cams: list[nu.CameraInfo]):
        """Images (JPEG bytes or None) and sparse depth per camera; UserError for a missing / corrupt file."""
        cfg = self.cfg
        jpegs = []
        for cam in cams:
            p = self.dataroot / cam.path
            why = jpeg_problem(p) if p.is_file() else None  # OpenCV decodes a truncated JPEG without a word
            if why:
                raise UserError(f"image {p} is unusable: {why}")
            img = read_image(p)  # full decode: missing or undecodable files
            if img.shape[:2] != cam.size:
                raise UserError(
                    f"image {p} is {img.shape[1]}x{img.shape[0]}, sample_data says "
                    f"{cam.size[1]}x{cam.size[0]}"
                )
            jpegs.append(
                encode_jpeg(resize_crop(img, cfg.image), cfg.image.jpeg_quality)
                if cfg.data.cache_images
                else None
            )
        pts_world = None
        uvd = []
        for name, cam in zip(self.cameras, cams):
            dense = (
                depth_mod.released_dense_path(self.dataroot, name, cam.path)
                if cfg.depth.use_released_dense
                else None
            )
            if dense is not None and dense.is_file():
                try:
                    uvd.append(depth_mod.dense_to_sparse(np.load(dense), cam.size))
                except (OSError, ValueError) as e:
                    raise UserError(f"dense depth map {dense} is corrupt ({e})") from None
                continue
            if pts_world is None:
                pts_world = depth_mod.sweeps_to_world(nu.lidar_sweeps(self.nusc, sample, cfg.depth.sweeps))
            uvd.append(depth_mod.project_to_camera(pts_world, cam.cam_to_world, cam.K, cam.size))
        source = "released_dense" if cfg.depth.use_released_dense and pts_world is None else "lidar"
        return jpegs, uvd, source

    def build(self, scene: dict, split: str, on_sample=None) -> tuple[cache.SceneData, list[dict]]:
        nusc, cfg, grid = self.nusc, self.cfg, self.grid
        samples = nu.scene_samples(nusc, scene)
        n, N = len(samples), len(self.cameras)
        X, Y = grid.size
        L = len(cfg.data.hdmap_layers)
        log_rec = nusc.get("log", scene["log_token"])
        nmap = self.maps[log_rec["location"]]
        A: dict[str, Any] = {
            "sample_token": [s["token"] for s in samples],
            "timestamp": np.array([s["timestamp"] for s in samples], dtype=np.int64),
            "valid": np.ones(n, dtype=bool),
            "ego_pose": np.zeros((n, 4, 4)),
            "camera/intrinsics": np.zeros((n, N, 3, 3), np.float32),
            "camera/extrinsics": np.zeros((n, N, 4, 4), np.float32),
            "camera/size": np.zeros((n, N, 2), np.int32),
            "camera/path": [[""] * N for _ in range(n)],
            "labels/segmentation": np.zeros((n, X, Y), np.uint8),
            "labels/pedestrian": np.zeros((n, X, Y), np.uint8),
            "labels/instance": np.zeros((n, X, Y), np.int32),
            "hdmap": np.zeros((n, L, X, Y), np.uint8),
            "depth/index": np.zeros((n, N, 2), np.int64),
            "depth/bins": np.full((n, N, *cfg.feature_size), cfg.depth.ignore_index, np.uint8),
        }
        inst_ids: dict[str, int] = {}
        box_cols: dict[str, list] = {
            k: [] for k in ("sample_index", "instance_id", "category", "visibility", "center", "size", "yaw")
        }
        uvd_all: list[np.ndarray] = []
        n_pts = 0
        jpeg = [[b""] * N for _ in range(n)] if cfg.data.cache_images else None
        skipped: list[dict] = []
        depth_sources = set()
        for i, s in enumerate(samples):
            pose = nu.sample_ego_pose(nusc, s)
            A["ego_pose"][i] = pose
            cams = nu.sample_cameras(nusc, s, self.cameras, pose)
            for j, c in enumerate(cams):
                A["camera/intrinsics"][i, j] = c.K
                A["camera/extrinsics"][i, j] = c.extrinsics
                A["camera/size"][i, j] = c.size
                A["camera/path"][i][j] = c.path
            anns = [a for a in nu.sample_annotations(nusc, s) if labels_mod.category_class(a.category)]
            for a in anns:  # scene instance ids in order of first appearance
                inst_ids.setdefault(a.instance_token, len(inst_ids) + 1)
            if anns:
                center, yaw = labels_mod.boxes_to_ego(
                    np.stack([a.translation for a in anns]), np.array([a.yaw for a in anns]), pose
                )
                size = np.stack([a.size for a in anns])
                cat = np.array([labels_mod.category_class(a.category) for a in anns], np.uint8)
                ids = np.array([inst_ids[a.instance_token] for a in anns], np.int32)
                vis = np.array([a.visibility for a in anns], np.uint8)
            else:
                center, size = np.zeros((0, 3)), np.zeros((0, 3))
                yaw, cat, ids, vis = (
                    np.zeros(0),
                    np.zeros(0, np.uint8),
                    np.zeros(0, np.int32),
                    np.zeros(0, np.uint8),
                )
            for k, v in zip(
                ("sample_index", "instance_id", "category", "visibility", "center", "size", "yaw"),
                (np.full(len(anns), i, np.int32), ids, cat, vis, center, size, yaw),
            ):
                box_cols[k].append(v)
            r = labels_mod.label_rasters(grid, center, size, yaw, cat, ids, cfg.data.label_convention)
            for k in ("segmentation", "pedestrian", "instance"):
                A[f"labels/{k}"][i] = r[k]
            if L:
                A["hdmap"][i] = labels_mod.map_layers(
                    nmap, pose, grid, cfg.data.hdmap_layers, cfg.data.label_convention
                )
            try:
                jp, uvd, src = self._sample_inputs(s, cams)
                depth_sources.add(src)
            except UserError as e:
                # never a silently wrong sample: mark it, keep its (correct) pose for the time axis
                log.warning("skipping sample %s of %s: %s", s["token"], scene["name"], e)
                skipped.append({"sample_token": s["token"], "reason": str(e)})
                A["valid"][i] = False
                jp, uvd = [b""] * N, [np.zeros((0, 3), np.float32)] * N
            # the targets at the feature resolution, so that loading never bins points (sparse points kept too)
            A["depth/bins"][i] = sample_depth_bins(uvd, A["camera/size"][i], cfg)
            for j, p in enumerate(uvd):
                A["depth/index"][i, j] = (n_pts, len(p))
                n_pts += len(p)
                uvd_all.append(p)
            if jpeg is not None:
                jpeg[i] = jp
            if on_sample is not None:
                on_sample()
        A["depth/uvd"] = np.concatenate(uvd_all, 0) if uvd_all else np.zeros((0, 3), np.float32)
        A["future_egomotion"] = np.tile(np.eye(4), (n, 1, 1))
        # invert_pose is batched, so all consecutive pairs at once; the last frame keeps the identity
        A["future_egomotion"][:-1] = egomotion(A["ego_pose"][:-1], A["ego_pose"][1:])
        can = nu.can_speed_curvature(self.can, scene["name"], A["timestamp"])
        speed_source = "can_bus" if can is not None else "ego_pose"
        if can is None:
            can = nu.pose_speed_curvature(A["ego_pose"], A["timestamp"])
        A["speed"] = np.asarray(can[0], np.float32)
        A["curvature"] = np.asarray(can[1], np.float32)
        A["boxes/center"] = np.concatenate(box_cols["center"]).astype(np.float32).reshape(-1, 3)
        A["boxes/size"] = np.concatenate(box_cols["size"]).astype(np.float32).reshape(-1, 3)
        for k, dt in (
            ("sample_index", np.int32),
            ("instance_id", np.int32),
            ("category", np.uint8),
            ("visibility", np.uint8),
            ("yaw", np.float32),
        ):
            A[f"boxes/{k}"] = np.concatenate(box_cols[k]).astype(dt)
        A["instance_token"] = list(inst_ids)
        attrs = {
            "scene_name": scene["name"],
            "scene_token": scene["token"],
            "split": split,
            "location": log_rec["location"],
            "config": config_to_dict(cfg),
            "config_hash": self.chash,
            "devkit_version": nu.devkit_version(),
            "version": self.opts.version,
            "speed_source": speed_source,
            "hdmap_layers": list(cfg.data.hdmap_layers),
            "cameras": self.cameras,
            "images_cached": bool(cfg.data.cache_images),
            "image_final_dim": list(cfg.image.final_dim),
            "image_resize_scale": float(cfg.image.resize_scale),
            "image_top_crop": int(cfg.image.top_crop),
            "sweeps": int(cfg.depth.sweeps),
            "depth_source": ",".join(sorted(depth_sources)) or "none",
            "depth_bins": depth_bins_spec(cfg),
            "label_convention": cfg.data.label_convention,  # also in config_hash (data section)
            "skipped": skipped,
            # the scene's own label (synthetic scenario scenes: "scenario=..." in the description), for breakdowns
            "description": scene.get("description", ""),
            "scenario": scenario_label(scene.get("description")) or "",
        }
        arrays = {k: (np.asarray(v) if not isinstance(v, list) else v) for k, v in A.items()}
        return cache.SceneData(arrays=arrays, attrs=attrs, jpeg=jpeg), skipped

    def run_scene(self, scene: dict, split: str, on_sample=None) -> dict[str, Any]:
        out = Path(self.opts.out)
        final = cache.scene_file(out, scene["name"])
        remove_stale_temps(final)  # left by a killed run of this scene
        data, skipped = self.build(scene, split, on_sample)
        cache.write_scene(final, data)
        return {
            "scene": scene["name"],
            "n": len(data.arrays["sample_token"]),
            "skipped": len(skipped),
            "speed_source": data.attrs["speed_source"],
        }


# ---------------------------------------------------------------------------------------------- concurrency


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, another user's
        return True
    return True


def remove_stale_temps(final: Path) -> list[Path]:
    """Remove the temporary files of ``final`` whose writer is dead (a pid of this host that no longer runs);
    keep those of live writers (a concurrent run) and of other hosts (their pid means nothing here).
    Returns the removed paths."""
    final = Path(final)
    here = cache.temp_owner(cache.temp_path(final, 0))[0]
    removed = []
    for tmp in final.parent.glob(f"{final.name}.tmp-*"):
        host, pid = cache.temp_owner(tmp)
        if pid is None or host not in (None, here) or pid == os.getpid() or _pid_alive(pid):
            continue
        tmp.unlink(missing_ok=True)
        removed.append(tmp)
    return removed


def _lock(path: Path, exclusive: bool, out: Path):
    try:
        return hold_lock(path, exclusive)
    except LockHeld as e:
        owner = e.owner
        if exclusive and path.name == ".preprocess.lock":  # held shared: by shard runs
            owner = ", ".join(lock_owners(sorted(out.glob(".preprocess-*-of-*.lock")))) or owner
        raise UserError(
            f"another stp3 preprocess (pid {owner or 'unknown'}) is writing {out}; wait for it to finish "
            "or choose another --out"
        ) from None


@contextmanager
def preprocess_lock(out: Path, shard: tuple[int, int] = (0, 1)):
    """Refuse a second preprocess writing the same scenes into ``out`` (flock, released when the process ends,
    however it ends). A whole run locks ``.preprocess.lock`` exclusively; shard k/n locks it shared (shards of
    one folder run side by side) plus ``.preprocess-k-of-n.lock`` exclusively. Overlapping shard schemes
    (0/2 next to 0/3) are not detected; they only redo work: temp files are per process and renames atomic."""
    out = Path(out)
    k, n = shard
    held = []
    try:
        if n == 1:
            held.append(_lock(out / ".preprocess.lock", True, out))
        else:
            held.append(_lock(out / f".preprocess-{k}-of-{n}.lock", True, out))
            held.append(_lock(out / ".preprocess.lock", False, out))
        yield
    finally:
        for fh in held:  # not unlinked: removing a lock file races with a process about to lock it
            fh.close()


# ---------------------------------------------------------------------------------------------- workers

_BUILDER: SceneBuilder | None = None


def _worker(job: tuple[dict, str]) -> dict[str, Any]:
    assert _BUILDER is not None
    return _BUILDER.run_scene(*job)


def run_preprocess(cfg: Config, opts: PreprocessOptions) -> Summary:
    """Preprocess the chosen splits / shard of a nuScenes dataroot into ``opts.out``. Returns the summary."""
    t0 = time.perf_counter()
    check_outside_inputs(opts.out, {"dataroot": opts.dataroot})
    cfg = effective_config(cfg, opts)
    labels_mod.check_layers(cfg.data.hdmap_layers)
    nusc = nu.open_dataset(opts.dataroot, opts.version)
    scenes = nu.select_scenes(nusc, list(opts.splits))
    if not scenes:
        raise UserError(f"no scene of split(s) {list(opts.splits)} in {opts.dataroot}/{opts.version}")
    k, n = opts.shard
    scenes = scenes[k::n]
    out = Path(opts.out)
    check_writable(out)
    with preprocess_lock(out, opts.shard):
        return _run_locked(cfg, opts, nusc, scenes, out, t0)


def _run_locked(cfg: Config, opts: PreprocessOptions, nusc, scenes, out: Path, t0: float) -> Summary:
    global _BUILDER
    locations = sorted({nusc.get("log", s["log_token"])["location"] for s, _ in scenes})
    maps = (
        {loc: nu.open_map(opts.dataroot, loc) for loc in locations}
        if cfg.data.hdmap_layers
        else {loc: None for loc in locations}
    )
    can = nu.open_can_bus(opts.dataroot)
    chash = cache_config_hash(cfg, opts.version)
    summary = Summary(scenes_total=len(scenes))
    todo = []
    for s, sp in scenes:
        # verified as `stp3 preprocess --check` does: a file it condemns (e.g. a damaged JPEG) is redone
        if cache.is_complete(cache.scene_file(out, s["name"]), chash, verify=True):
            summary.scenes_skipped_complete += 1
        else:
            todo.append((s, sp))
    n_todo = sum(s["nbr_samples"] for s, _ in todo)
    builder = SceneBuilder(nusc, cfg, opts, maps, can, chash)
    bar = tqdm(total=n_todo, unit="sample", desc="preprocess", disable=not opts.progress)
    results = []
    try:
        if opts.workers > 1 and len(todo) > 1:
            _BUILDER = builder  # inherited by the forked workers: the devkit tables are not reloaded
            ctx = mp.get_context("fork")
            with ctx.Pool(min(opts.workers, len(todo))) as pool:
                for r in pool.imap_unordered(_worker, todo):
                    bar.update(r["n"])
                    results.append(r)
        else:
            for s, sp in todo:
                results.append(builder.run_scene(s, sp, on_sample=lambda: bar.update(1)))
    finally:
        bar.close()
        _BUILDER = None
    cache.write_manifest(
        out,
        extra={
            "version": opts.version,
            "dataroot": str(Path(opts.dataroot).resolve()),
            "devkit_version": nu.devkit_version(),
            "config": config_to_dict(cfg),
        },
    )
    summary.scenes_done = len(results)
    summary.samples = sum(r["n"] for r in results)
    summary.samples_skipped = sum(r["skipped"] for r in results)
    for r in results:
        summary.speed_sources[r["speed_source"]] = summary.speed_sources.get(r["speed_source"], 0) + 1
    summary.seconds = time.perf_counter() - t0
    summary.bytes_on_disk = sum(p.stat().st_size for p in out.glob("*.h5"))
    return summary


def check(cache_dir: str | Path) -> list[cache.CheckResult]:
    """Validate every scene file of a cache (stp3 preprocess --check)."""
    cache_dir = Path(cache_dir)
    if not cache_dir.is_dir():
        raise UserError(f"cache folder {cache_dir} does not exist")
    res = cache.check_cache(cache_dir)
    if not res:
        raise UserError(f"no scene files (*.h5) in {cache_dir}; run stp3 preprocess --out {cache_dir}")
    return res


def preprocess_one_scene(
    cfg: Config, dataroot: str | Path, version: str, scene: str, out: str | Path
) -> Path:
    """Preprocess the scene named ``scene`` of a dataroot into the cache folder ``out`` (images not cached: they
    are read from the dataroot), with ``cfg`` (e.g. a checkpoint's config). Returns ``out``; UserError when the
    dataroot has no such scene."""
    cfg = copy.deepcopy(cfg)
    cfg.data.cache_images = False
    opts = PreprocessOptions(dataroot=str(dataroot), version=version, out=str(out), progress=False)
    cfg = effective_config(cfg, opts)
    nusc = nu.open_dataset(opts.dataroot, opts.version)
    record = next((s for s in nusc.scene if s["name"] == scene), None)
    if record is None:
        raise UserError(f"scene '{scene}' is not in {dataroot}/{version}")
    split = next((sp for s, sp in nu.select_scenes(nusc, list(nu.SPLITS)) if s["name"] == scene), "unknown")
    location = nusc.get("log", record["log_token"])["location"]
    maps = {location: nu.open_map(opts.dataroot, location) if cfg.data.hdmap_layers else None}
    builder = SceneBuilder(
        nusc, cfg, opts, maps, nu.open_can_bus(opts.dataroot), cache_config_hash(cfg, version)
    )
    builder.run_scene(record, split)
    cache.write_manifest(
        Path(out),
        extra={"version": version, "dataroot": str(Path(dataroot).resolve()), "config": config_to_dict(cfg)},
    )
    return Path(out)
