"""Windows of R past+present and F future samples of one scene, read from the HDF5 cache.

Batch keys and shapes (the one place they are documented; every module refers here). B = batch,
R = ``time.receptive_field`` (past + present; present = R-1), F = future frames of the window
(``cfg.future_frames(planning)``), S = R + F, N = number of cameras (``image.cameras`` order),
(H, W) = ``image.final_dim``, (H_e, W_e) = ``cfg.feature_size``, (X, Y) = ``cfg.bev_size``,
L = len(``data.hdmap_layers``), T = ``planning.horizon``. All BEV tensors are in the ego frame of the
present sample (index R-1), axis -2 = x (forward), axis -1 = y (left).

=====================  ==========================  =======  ===============================================
key                    shape                       dtype    meaning
=====================  ==========================  =======  ===============================================
image                  (B, R, N, 3, H, W)          uint8    RGB, resized + cropped, NOT normalized: the network
                                                            normalizes it on its device first
                                                            (stp3.data.images.normalize_images)
intrinsics             (B, R, N, 3, 3)             float32  after resize and crop
extrinsics             (B, R, N, 4, 4)             float32  camera -> that frame's flat ego frame
future_egomotion       (B, S, 4, 4)                float32  frame t -> frame t+1; identity after scene end
segmentation           (B, S, X, Y)                int64    vehicle mask {0, 1}
pedestrian             (B, S, X, Y)                int64    pedestrian mask {0, 1}
instance               (B, S, X, Y)                int64    vehicle instance ids, 0 = background, stable in
                                                            the window
centerness             (B, S, 1, X, Y)             float32  Gaussian around each instance centre, in [0, 1]
offset                 (B, S, 2, X, Y)             float32  (dx, dy) cells to the instance centre;
                                                            instance.ignore_index where undefined
flow                   (B, S, 2, X, Y)             float32  (dx, dy) cells from the centre at t to the same
                                                            instance's centre at t+1; ignore where undefined
hdmap                  (B, L, X, Y)                int64    present frame map layers {0, 1}
gt_trajectory          (B, T, 3)                   float32  future (x, y, yaw), present ego frame
gt_trajectory_mask     (B, T)                      bool     valid future points (scene may end; a recorded
                                                            drive: the expert drove from the present to it)
command                (B,)                        int64    LEFT 0, FORWARD 1, RIGHT 2
speed                  (B,)                        float32  m/s at the present sample
curvature              (B,)                        float32  1/m at the present sample (left positive)
depth                  (B, R, N, H_e, W_e)         int64    depth bin index; depth.ignore_index = no depth
                                                            (precomputed in the cache, see cache.py)
sample_token           list[str] of B                       present sample
scene                  list[str] of B                       scene name
=====================  ==========================  =======  ===============================================
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, default_collate

from stp3.config import Config, config_hash
from stp3.data import cache as cache_mod
from stp3.data.depth_bins import depth_bins_spec
from stp3.data.description import expert_drove, expert_intervals
from stp3.data.images import decode_jpeg_into, image_transform, read_image, resize_crop
from stp3.data.targets import depth_bin_targets, instance_targets, rasterize_boxes, visibility_keep
from stp3.errors import CacheError, UserError
from stp3.geometry import (
    BEVGrid,
    command_from_trajectory,
    intrinsics_after_resize_crop,
    invert_pose,
    matrix_yaw,
)

log = logging.getLogger(__name__)

# split names accepted by the dataset -> the devkit split names stored in the cache that they select
SPLIT_ALIASES = {"train": ("train", "mini_train"), "val": ("val", "mini_val"), "test": ("test",)}


# ---------------------------------------------------------------------------------------------- dataset


def resolve_split(split: str, available: Sequence[str]) -> set[str]:
    """Dataset split name ('train', 'val', 'test' or a devkit split name) -> the cache split names it selects."""
    names = set(SPLIT_ALIASES.get(split, ())) | {split}
    hit = names & set(available)
    known = sorted(set(SPLIT_ALIASES) | set(available))
    if split not in SPLIT_ALIASES and split not in available:
        raise UserError(f"unknown split '{split}'; this cache has {sorted(available)} (names: {known})")
    return hit


class SequenceDataset(Dataset):
    """Windows of R past+present and F future keyframes of one scene (the batch contract above, without B).

    Labels of all S frames are re-rasterized from the cached box tables directly in the PRESENT sample's ego
    frame: exact (no nearest-neighbour resampling of rasters), nothing lost at the grid edges, and the
    visibility filter is applied per box before painting. Windows whose S frames are not all inside the scene
    and valid (not skipped by preprocessing) are dropped, as FIERY does; so gt_trajectory_mask is all True
    whenever planning and F >= T, except in drives recorded in the closed loop (recovery data, their scene
    description's ``expert=`` intervals, stp3.data.description): there a future point is a target only when
    the expert drove all of the time from the present to it (the perturbation or the agent being trained is
    never imitated); the command then comes from the last such point, FORWARD when there is none.

    cache_dir: output of ``stp3 preprocess``, or a list of them (their scenes side by side: e.g. a world's cache
    and the cache of drives recorded in it); split: 'train' | 'val' | 'test' | a devkit split name;
    planning: F = cfg.future_frames(True); dataroot: where images are read when not cached (one per cache for
    several caches, or None); images: 'auto' (cached when usable, else dataroot) | 'cache' | 'dataroot' |
    'none' (no image key).
    """

    def __init__(
        self,
        cache_dir: str | Path | Sequence[str | Path],
        cfg: Config,
        split: str = "train",
        planning: bool = False,
        dataroot: str | Path | Sequence[str | Path | None] | None = None,
        images: str = "auto",
    ):
        many = isinstance(cache_dir, (list, tuple))
        self.cache_dirs = [Path(c) for c in cache_dir] if many else [Path(cache_dir)]
        if not self.cache_dirs:
            raise UserError("no cache given: name at least one stp3 preprocess output")
        self.cache_dir = self.cache_dirs[0]
        self.cfg = cfg
        self.planning = planning
        if isinstance(dataroot, (list, tuple)):
            if len(dataroot) != len(self.cache_dirs):
                raise UserError(
                    f"{len(dataroot)} dataroots for {len(self.cache_dirs)} caches: give one per cache"
                )
            self.dataroots = [Path(d) if d is not None else None for d in dataroot]
        elif dataroot is not None and len(self.cache_dirs) > 1:
            raise UserError("one dataroot for several caches: give one per cache (or cache the images)")
        else:
            self.dataroots = [Path(dataroot) if dataroot is not None else None] * len(self.cache_dirs)
        self.dataroot = self.dataroots[0]
        self.R = cfg.time.receptive_field
        self.F = cfg.future_frames(planning)
        self.S = self.R + self.F
        self.T = cfg.planning.horizon
        self.grid = BEVGrid.from_config(cfg.bev)
        self.scenes, self.scene_cache = [], []  # the readers, and which cache each one is from
        for ci, cdir in enumerate(self.cache_dirs):
            if not (cdir / cache_mod.MANIFEST).is_file():
                raise UserError(f"no {cache_mod.MANIFEST} in {cdir}; run `stp3 preprocess --out {cdir}`")
            manifest = cache_mod.read_manifest(cdir)
            splits = resolve_split(split, list(manifest["splits"]))
            names = sorted(n for n, s in manifest["scenes"].items() if s["split"] in splits)
            self.scenes += [cache_mod.SceneReader(cdir / manifest["scenes"][n]["file"]) for n in names]
            self.scene_cache += [ci] * len(names)
        self._check_compatible()
        self.expert = [self._expert_intervals(r) for r in self.scenes]
        self.images = self._image_source(images)
        spec = depth_bins_spec(cfg)
        self.depth_from_cache = all(r.attrs.get("depth_bins") == spec for r in self.scenes)
        if not self.depth_from_cache:
            log.warning(
                "cache %s has no depth bins for feature size %s, d_bound %s, ignore index %s: computing "
                "them from the sparse points at load time (slower; rerun stp3 preprocess to store them)",
                self.cache_dir,
                spec["feature_size"],
                spec["d_bound"],
                spec["ignore_index"],
            )
        self.windows: list[tuple[int, int]] = []
        for si, r in enumerate(self.scenes):
            valid = r.arrays["valid"]
            for p in range(self.R - 1, r.n - self.F):
                if valid[p - self.R + 1 : p + self.F + 1].all():
                    self.windows.append((si, p))
        if not self.windows:
            log.warning("split '%s' of %s has no complete window of %d frames", split, self.cache_dir, self.S)

    # -- set-up checks
    @staticmethod
    def _expert_intervals(r: cache_mod.SceneReader):
        """A scene's expert intervals (s from its first sample; None: the expert drove all of it)."""
        try:
            return expert_intervals(r.attrs.get("description"))
        except ValueError as e:
            raise CacheError(
                f"cache file {r.path}: its scene description's expert field is unreadable: {e}"
            ) from None

    def _check_compatible(self):
        for r in self.scenes:
            c = r.attrs["config"]
            if c["bev"] != {k: list(v) for k, v in vars(self.cfg.bev).items()}:
                raise UserError(
                    f"cache {r.path} was made for BEV grid {c['bev']}, the config asks for "
                    f"{vars(self.cfg.bev)}; rerun stp3 preprocess with this config"
                )
            cache_mod.check_label_convention(r.attrs, r.path, self.cfg.data.label_convention)
            missing = [x for x in self.cfg.data.hdmap_layers if x not in r.attrs["hdmap_layers"]]
            if missing:
                raise UserError(
                    f"cache {r.path} has no map layer(s) {missing}; rerun stp3 preprocess with "
                    f"data.hdmap_layers={self.cfg.data.hdmap_layers}"
                )
            cams = [x for x in self.cfg.image.cameras if x not in r.attrs["cameras"]]
            if cams:
                raise UserError(f"cache {r.path} has no camera(s) {cams}")
        if self.scenes:
            a = self.scenes[0].attrs
            self.layer_idx = [a["hdmap_layers"].index(x) for x in self.cfg.data.hdmap_layers]
            self.cam_idx = [a["cameras"].index(x) for x in self.cfg.image.cameras]

    def _cached_images_match(self) -> bool:
        ic = self.cfg.image
        return all(
            r.has_jpeg
            and list(r.attrs["image_final_dim"]) == list(ic.final_dim)
            and float(r.attrs["image_resize_scale"]) == float(ic.resize_scale)
            and int(r.attrs["image_top_crop"]) == int(ic.top_crop)
            for r in self.scenes
        )

    @property
    def image_provenance(self) -> dict:
        """How this dataset's images were made, for a checkpoint to record (the closed loop builds its camera
        frames the same way): {'images': 'cache', 'jpeg_quality': q} (resized + cropped JPEGs re-encoded by
        preprocessing at quality q), {'images': 'dataroot'} (the dataroot's files, resized + cropped on load) or
        {'images': 'none'}."""
        if self.images != "cache":
            return {"images": self.images}
        qualities = sorted({int(r.attrs["config"]["image"]["jpeg_quality"]) for r in self.scenes})
        return {"images": "cache", "jpeg_quality": qualities[0] if len(qualities) == 1 else qualities}

    def _image_source(self, images: str) -> str:
        if images not in ("auto", "cache", "dataroot", "none"):
            raise UserError(f"images must be auto, cache, dataroot or none, got '{images}'")
        cached = self._cached_images_match()
        if images == "cache" and not cached:
            raise UserError(
                f"cache {self.cache_dir} has no images at image.final_dim={self.cfg.image.final_dim}"
                " with this resize/crop; rerun stp3 preprocess --cache-images with this config"
            )
        if images == "auto":
            images = "cache" if cached else "dataroot"
        for d in self.dataroots if images == "dataroot" else ():
            if d is None or not d.is_dir():
                raise UserError(
                    "images are not cached for this config: pass the nuScenes dataroot "
                    f"(got {d}) or rerun stp3 preprocess --cache-images"
                )
        return images

    def __len__(self) -> int:
        return len(self.windows)

    def config_hash(self) -> str:
        return config_hash(self.cfg)

    # -- pieces of a window
    def _window_boxes(self, r: cache_mod.SceneReader, frames: np.ndarray, to_present: np.ndarray):
        """Boxes of the window's frames in the present frame. to_present: (S, 4, 4). Returns dict of (M,...)."""
        sl = [np.arange(r.box_start[f], r.box_stop[f]) for f in frames]
        rows = np.concatenate(sl) if sl else np.zeros(0, np.int64)
        t = np.repeat(np.arange(len(frames)), [len(s) for s in sl])
        A = r.arrays
        c = A["boxes/center"][rows].astype(np.float64)
        Rm = to_present[t, :2, :2]
        center = np.einsum("mij,mj->mi", Rm, c[:, :2]) + to_present[t, :2, 3]
        yaw = A["boxes/yaw"][rows] + matrix_yaw(to_present[t])
        return dict(
            t=t,
            center=center,
            size=A["boxes/size"][rows].astype(np.float64),
            yaw=yaw,
            inst=A["boxes/instance_id"][rows],
            cat=A["boxes/category"][rows],
            vis=A["boxes/visibility"][rows],
        )

    def _labels(self, b: dict, S: int) -> dict[str, np.ndarray]:
        """Window rasters from _window_boxes' (M, ...) columns: instance (S, X, Y) int64 (window ids 1..K),
        segmentation (S, X, Y) int64 in {0, 1}, pedestrian (S, X, Y) int64 in {0, 1}."""
        X, Y = self.grid.size
        keep = np.ones(len(b["t"]), dtype=bool)
        if self.cfg.data.filter_invisible_vehicles:
            keep = visibility_keep(b["vis"], b["t"], b["inst"], self.R, self.cfg.data.min_visibility)
        veh = keep & (b["cat"] == cache_mod.VEHICLE)
        ped = keep & (b["cat"] == cache_mod.PEDESTRIAN)
        # window instance ids 1..K in order of first appearance (boxes are in frame order)
        vid = b["inst"][veh]
        uniq, first = np.unique(vid, return_index=True)
        rank = np.empty(len(uniq), dtype=np.int64)
        rank[np.argsort(first, kind="stable")] = np.arange(1, len(uniq) + 1)
        win_id = rank[np.searchsorted(uniq, vid)] if len(vid) else np.zeros(0, np.int64)
        instance = np.zeros((S, X, Y), dtype=np.int64)
        pedestrian = np.zeros((S, X, Y), dtype=np.int64)
        # every frame's boxes painted in one call (each on its own frame's raster)
        conv = self.cfg.data.label_convention
        rasterize_boxes(
            self.grid,
            b["center"][veh],
            b["size"][veh],
            b["yaw"][veh],
            win_id,
            out=instance,
            frame=b["t"][veh],
            convention=conv,
        )
        rasterize_boxes(
            self.grid,
            b["center"][ped],
            b["size"][ped],
            b["yaw"][ped],
            np.ones(int(ped.sum()), np.int64),
            out=pedestrian,
            frame=b["t"][ped],
            convention=conv,
        )
        # ids are >= 0, so min(id, 1) is the vehicle mask (one pass, already int64)
        return {"instance": instance, "segmentation": np.minimum(instance, 1), "pedestrian": pedestrian}

    def _trajectory(self, r: cache_mod.SceneReader, p: int, expert=None):
        """Future ego (x, y, yaw) in the present frame p: traj (T, 3) float32, mask (T,) bool, command int.
        ``expert``: the scene's expert intervals (None: all of it): a point is masked unless the expert drove
        from the present to it."""
        poses = r.arrays["ego_pose"]
        T = self.T
        traj = np.zeros((T, 3), dtype=np.float32)
        mask = np.zeros(T, dtype=bool)
        k = np.arange(1, T + 1)
        ok = (p + k < r.n) & r.arrays["valid"][np.minimum(p + k, r.n - 1)]
        if expert is not None:
            ts = r.arrays["timestamp"]
            sec = (ts[np.minimum(p + k, r.n - 1)] - ts[0]) * 1e-6  # scene seconds of the future samples
            ok &= np.array(expert_drove((ts[p] - ts[0]) * 1e-6, sec, expert), dtype=bool)
        # the trajectory stops at the first missing future sample
        ok = np.logical_and.accumulate(ok)
        if ok.any():
            rel = invert_pose(poses[p])[None] @ poses[p + k[ok]]
            traj[ok, 0] = rel[:, 0, 3]
            traj[ok, 1] = rel[:, 1, 3]
            traj[ok, 2] = matrix_yaw(rel)
            mask[ok] = True
        last_y = float(traj[np.nonzero(mask)[0][-1], 1]) if mask.any() else 0.0
        command = command_from_trajectory(last_y, self.cfg.planning.command_threshold)
        return traj, mask, command

    def _camera(self, r: cache_mod.SceneReader, frames: np.ndarray):
        """frames (R,) -> intrinsics after resize/crop (R, N, 3, 3) float32, extrinsics (R, N, 4, 4) float32,
        scale (R*N,), crop (R*N, 2) (crop_top, crop_left)."""
        ci = self.cam_idx
        sizes = r.arrays["camera/size"][frames][:, ci]  # (R, N, 2)
        K = r.arrays["camera/intrinsics"][frames][:, ci]
        E = r.arrays["camera/extrinsics"][frames][:, ci]
        params = {}
        for hw in {tuple(x) for x in sizes.reshape(-1, 2).tolist()}:  # usually one size per camera model
            params[hw] = image_transform(hw, self.cfg.image)
        flat = sizes.reshape(-1, 2)
        scale = np.array([params[tuple(x)][0] for x in flat.tolist()])
        crop = np.array([params[tuple(x)][1:] for x in flat.tolist()], dtype=np.float64)
        Kf = np.stack(
            [
                intrinsics_after_resize_crop(k, s, int(c[0]), int(c[1]))
                for k, s, c in zip(K.reshape(-1, 3, 3), scale, crop)
            ]
        ).reshape(K.shape)
        return Kf.astype(np.float32), E.astype(np.float32), scale, crop

    def _images(
        self, r: cache_mod.SceneReader, frames: np.ndarray, dataroot: Path | None = None
    ) -> np.ndarray:
        """(R, N, 3, H, W) uint8 RGB of the consecutive ``frames`` (R,); ``dataroot``: the scene's (default the
        first cache's)."""
        dataroot = self.dataroot if dataroot is None else dataroot
        h, w = self.cfg.image.final_dim
        out = np.empty((len(frames), len(self.cam_idx), 3, h, w), dtype=np.uint8)
        if self.images == "cache":
            data, index = r.jpeg_bytes(int(frames[0]), int(frames[-1]) + 1)  # one read for the whole window
            for a in range(len(frames)):
                for b, c in enumerate(self.cam_idx):
                    st, n = index[a, c]
                    try:
                        decode_jpeg_into(data[st : st + n], out[a, b])
                    except UserError as e:  # which file and sample: the decoder only sees bytes
                        raise CacheError(
                            f"cache file {r.path}, sample {int(frames[a])} "
                            f"(token {r.arrays['sample_token'][frames[a]]}) camera {self.cfg.image.cameras[b]}: "
                            f"{e}"
                        ) from None
        else:
            for a, f in enumerate(frames):
                for b, c in enumerate(self.cam_idx):
                    img = resize_crop(read_image(dataroot / r.arrays["camera/path"][f, c]), self.cfg.image)
                    np.copyto(out[a, b], img.transpose(2, 0, 1))
        return out

    def _depth(
        self, r: cache_mod.SceneReader, frames: np.ndarray, scale: np.ndarray, crop: np.ndarray
    ) -> np.ndarray:
        """(R, N, H_e, W_e) int64 depth-bin targets of the consecutive ``frames`` (R,): the cache's precomputed
        bins when they were made for this config, else from the sparse points (scale (R*N,), crop (R*N, 2))."""
        if self.depth_from_cache:
            return r.depth_bins(int(frames[0]), int(frames[-1]) + 1)[:, self.cam_idx].astype(np.int64)
        pts = [r.depth_points(int(f), c) for f in frames for c in self.cam_idx]
        d = depth_bin_targets(
            pts,
            scale,
            crop,
            tuple(self.cfg.image.final_dim),
            self.cfg.feature_size,
            self.cfg.lift.d_bound,
            self.cfg.depth.ignore_index,
        )
        return d.reshape(len(frames), len(self.cam_idx), *d.shape[-2:])

    def __getitem__(self, idx: int) -> dict[str, Any]:
        si, p = self.windows[idx]
        r = self.scenes[si]
        frames = np.arange(p - self.R + 1, p + self.F + 1)
        poses = r.arrays["ego_pose"][frames]
        to_present = invert_pose(r.arrays["ego_pose"][p])[None] @ poses  # (S, 4, 4)
        labels = self._labels(self._window_boxes(r, frames, to_present), self.S)
        tg = instance_targets(
            labels["instance"], self.cfg.instance.center_sigma, self.cfg.instance.ignore_index
        )
        traj, mask, command = self._trajectory(r, p, self.expert[si])
        past = frames[: self.R]
        K, E, scale, crop = self._camera(r, past)
        out: dict[str, Any] = {}
        if self.images != "none":
            out["image"] = torch.from_numpy(self._images(r, past, self.dataroots[self.scene_cache[si]]))
        out.update(
            {
                "intrinsics": torch.from_numpy(K),
                "extrinsics": torch.from_numpy(E),
                "future_egomotion": torch.from_numpy(r.arrays["future_egomotion"][frames].astype(np.float32)),
                "segmentation": torch.from_numpy(labels["segmentation"]),
                "pedestrian": torch.from_numpy(labels["pedestrian"]),
                "instance": torch.from_numpy(labels["instance"]),
                "centerness": torch.from_numpy(tg["centerness"]),
                "offset": torch.from_numpy(tg["offset"]),
                "flow": torch.from_numpy(tg["flow"]),
                "hdmap": torch.from_numpy(r.hdmap(p)[self.layer_idx].astype(np.int64)),
                "gt_trajectory": torch.from_numpy(traj),
                "gt_trajectory_mask": torch.from_numpy(mask),
                "command": torch.tensor(command, dtype=torch.int64),
                "speed": torch.tensor(float(r.arrays["speed"][p]), dtype=torch.float32),
                "curvature": torch.tensor(float(r.arrays["curvature"][p]), dtype=torch.float32),
                "depth": torch.from_numpy(self._depth(r, past, scale, crop)),
                "sample_token": str(r.arrays["sample_token"][p]),
                "scene": str(r.attrs["scene_name"]),
            }
        )
        return out


def collate(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack a list of dataset items into the batch of the module docstring (strings become lists)."""
    return default_collate(items)


def move_to_device(batch: dict, device: torch.device) -> dict:
    """Tensors of a batch dict to ``device`` (lists of strings stay)."""
    return {
        k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()
    }


def seed_worker(worker_id: int) -> None:
    """DataLoader worker initialiser: numpy seeded from the worker's torch seed. (OpenCV's thread count is set
    in the parent by :func:`make_dataloader`: cv2.setNumThreads in a forked child deadlocks once the parent has
    used OpenCV's thread pool.)"""
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)


def make_dataloader(
    dataset,
    cfg: Config,
    shuffle: bool = False,
    sampler=None,
    batch_size: int | None = None,
    drop_last: bool = False,
    collate_fn=None,
    seed: int | None = None,
    device=None,
    num_workers: int | None = None,
) -> DataLoader:
    """The one DataLoader factory (training, validation, evaluation, inference).

    The config's workers (``data.num_workers``; ``num_workers`` overrides), each started by the worker initialiser
    (numpy seeded from the worker's torch seed; OpenCV single-threaded, set in this process before the workers
    fork and inherited by them), persistent across epochs when
    ``data.persistent_workers``, pinned memory when ``data.pin_memory`` and the batches go to a CUDA ``device``
    (None: whenever CUDA is available), and its own generator seeded with ``seed`` (default ``optim.seed``):
    the loader draws its worker seeds (and a shuffle) from it, never from the global RNG. Reseed
    ``loader.generator`` to make the next epoch's draws a function of the epoch.

    ``sampler``: a Sampler or a list of indices (e.g. an EpochSampler under DDP) instead of ``shuffle``;
    ``batch_size`` defaults to ``optim.batch_size``; ``collate_fn`` to :func:`collate`."""
    workers = int(cfg.data.num_workers if num_workers is None else num_workers)
    on_cuda = torch.cuda.is_available() if device is None else torch.device(device).type == "cuda"
    generator = torch.Generator().manual_seed(int(cfg.optim.seed if seed is None else seed))
    if workers > 0:
        # parallelism comes from the workers: OpenCV's own threads would only oversubscribe the cores
        cv2.setNumThreads(1)
    return DataLoader(
        dataset,
        batch_size=batch_size or cfg.optim.batch_size,
        shuffle=shuffle if sampler is None else False,
        sampler=sampler,
        num_workers=workers,
        collate_fn=collate_fn or collate,
        drop_last=drop_last,
        pin_memory=bool(cfg.data.pin_memory and on_cuda),
        persistent_workers=bool(cfg.data.persistent_workers and workers > 0),
        worker_init_fn=seed_worker if workers > 0 else None,
        generator=generator,
    )
