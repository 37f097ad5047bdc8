"""Data throughput: dataset from the cache (with / without cached images) vs the reference code's on-the-fly
devkit path, and JPEG decoding alone. Prints a table of medians over several runs.

    .venv/bin/python benchmarks/data.py [--quick] [--work DIR] [--repeats 5]

A synthetic world at 1600x900 is generated (data_tools.synthetic) and preprocessed with the `paper` BEV and
image settings (--cache-images). One process, no DataLoader workers, so the numbers are per core.

Rows: the dataset from the cache (uint8 images decoded from cached JPEGs straight into the batch layout, or
decoded + resized from the 1600x900 files; labels, targets, map, trajectory, precomputed depth bins); the same
without images; the on-the-fly devkit path (the reference code's way, conservatively: it computes neither the
instance targets nor the image normalisation that the reference code also does per sample); and the decode
limits: bare ``cv2.imdecode`` of the same R x N cached JPEGs, and of the R x N 1600x900 files. The last row is
what normalising a window's images on the CPU would cost; the network does it on its device instead
(stp3.data.images.normalize_images).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np


def onthefly_window(nusc, maps, cfg, samples, p, R, F, dataroot):
    """One window the way the reference code builds it, per sample in the loop: devkit box queries and polygon
    rasterization for every frame in the present frame, get_map_mask for the present frame, and image decode
    + resize + crop for the R input frames."""
    from pyquaternion import Quaternion

    from data_tools import nuscenes as nu
    from data_tools.labels import map_layers
    from stp3.data.images import read_image, resize_crop
    from stp3.geometry import BEVGrid

    grid = BEVGrid.from_config(cfg.bev)
    X, Y = grid.size
    present = samples[p]
    pose_p = nu.sample_ego_pose(nusc, present)
    yaw_p = np.arctan2(pose_p[1, 0], pose_p[0, 0])
    seg = np.zeros((R + F, X, Y), np.uint8)
    for t, s in enumerate(samples[p - R + 1 : p + F + 1]):
        for box in nusc.get_boxes(s["data"]["LIDAR_TOP"]):
            if not box.name.startswith(("vehicle.", "human.pedestrian.")):
                continue
            box.translate(-pose_p[:3, 3])
            box.rotate(Quaternion(axis=[0, 0, 1], angle=-yaw_p))
            pts = box.bottom_corners()[:2].T  # (4, 2) metres, present frame
            cells = (pts - grid.lower[:2]) / grid.resolution[:2]
            cv2.fillPoly(seg[t], [np.round(cells[:, ::-1]).astype(np.int32)], 1)
    log = nusc.get("log", nusc.get("scene", present["scene_token"])["log_token"])
    hd = map_layers(maps[log["location"]], pose_p, grid, cfg.data.hdmap_layers)
    imgs = []
    for s in samples[p - R + 1 : p + 1]:
        for cam in cfg.image.cameras:
            sd = nusc.get("sample_data", s["data"][cam])
            imgs.append(resize_crop(read_image(Path(dataroot) / sd["filename"]), cfg.image))
    return seg, hd, np.stack(imgs)


def timed(fn, n):
    t0 = time.perf_counter()
    for i in range(n):
        fn(i)
    return n / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="1 scene x 12 samples, 2 repeats")
    ap.add_argument("--work", default=None, help="folder for the world and the cache (default: a temp dir)")
    ap.add_argument("--repeats", type=int, default=None)
    args = ap.parse_args()

    from data_tools import nuscenes as nu
    from data_tools.preprocess import PreprocessOptions, run_preprocess
    from data_tools.synthetic import generate_world
    from stp3.config import load_config
    from stp3.data.dataset import SequenceDataset
    from stp3.data.images import normalize_images, read_image

    n_scenes, n_samples = (1, 12) if args.quick else (2, 16)
    repeats = args.repeats or (2 if args.quick else 5)
    work = Path(args.work or tempfile.mkdtemp(prefix="stp3-bench-data-"))
    root = work / "world"
    t0 = time.perf_counter()
    if not root.exists():
        generate_world(root, "v1.0-mini", n_scenes, n_samples, (1600, 900), seed=0)
    t_world = time.perf_counter() - t0
    cfg = load_config("paper")
    cache_dir = work / "cache"
    summ = run_preprocess(
        cfg,
        PreprocessOptions(
            dataroot=str(root),
            version="v1.0-mini",
            out=str(cache_dir),
            splits=("train", "val"),
            cache_images=True,
            progress=False,
        ),
    )
    split = "train"
    ds_c = SequenceDataset(cache_dir, cfg, split, images="cache")
    ds_d = SequenceDataset(cache_dir, cfg, split, images="dataroot", dataroot=root)
    ds_n = SequenceDataset(cache_dir, cfg, split, images="none")
    n = len(ds_c)
    R, F, N = ds_c.R, ds_c.F, len(cfg.image.cameras)
    nusc = nu.open_dataset(root, "v1.0-mini")
    scenes = nu.select_scenes(nusc, [split])
    maps = {
        loc: nu.open_map(root, loc)
        for loc in {nusc.get("log", s["log_token"])["location"] for s, _ in scenes}
    }
    scene_samples = {s["name"]: nu.scene_samples(nusc, s) for s, _ in scenes}
    windows = [(ds_c.scenes[si].attrs["scene_name"], p) for si, p in ds_c.windows]
    jpegs = [b for si, p in ds_c.windows for f in range(p - R + 1, p + 1) for b in ds_c.scenes[si].jpeg(f)]
    raw_paths = [
        root / ds_c.scenes[si].arrays["camera/path"][f, c]
        for si, p in ds_c.windows
        for f in range(p - R + 1, p + 1)
        for c in range(N)
    ]
    per_window = R * N
    h, w = cfg.image.final_dim
    uint8_window = ds_c[0]["image"]  # (R, N, 3, H, W) uint8

    def decode(i):
        for b in jpegs[(i % n) * per_window : (i % n + 1) * per_window]:
            cv2.imdecode(b, cv2.IMREAD_COLOR)

    limit = f"JPEG decode alone, {per_window} x {w}x{h}"
    runs = {
        "cache, cached images": lambda i: ds_c[i % n],
        "cache, images from dataroot": lambda i: ds_d[i % n],
        "cache, no images": lambda i: ds_n[i % n],
        "on the fly (devkit)": lambda i: onthefly_window(
            nusc, maps, cfg, scene_samples[windows[i % n][0]], windows[i % n][1], R, F, root
        ),
        limit: decode,
        f"JPEG decode alone, {per_window} x 1600x900": lambda i: [
            read_image(p) for p in raw_paths[(i % n) * per_window : (i % n + 1) * per_window]
        ],
        "(normalize_images of a window on the CPU)": lambda i: normalize_images(
            uint8_window, cfg.image.mean, cfg.image.std
        ),
    }
    for fn in runs.values():
        fn(0)  # warm-up: file handles, caches
    # repeats interleaved over the paths, so that a change of load on a shared machine hits all of them alike
    samples = {name: [] for name in runs}
    for _ in range(repeats):
        for name, fn in runs.items():
            k = n if "devkit" in name or "1600" in name or "dataroot" in name else 4 * n
            samples[name].append(timed(fn, k))
    rows = {name: statistics.median(v) for name, v in samples.items()}
    dev = rows["on the fly (devkit)"]
    lim = rows[limit]
    print(
        f"world: {n_scenes} scene(s) x {n_samples} samples at 1600x900 ({t_world:.0f} s); preprocess "
        f"{summ.samples} samples in {summ.seconds:.1f} s ({summ.samples_per_s:.2f} samples/s, "
        f"{summ.bytes_on_disk / 2**20:.1f} MiB); windows R={R} F={F}, {n} windows, BEV {cfg.bev_size}, "
        f"images {cfg.image.final_dim}, median of {repeats} runs, 1 process"
    )
    print(f"{'path':44s} {'windows/s':>10s} {'ms/window':>10s} {'vs devkit':>10s} {'vs decode':>10s}")
    for name, v in rows.items():
        print(f"{name:44s} {v:10.2f} {1000 / v:10.1f} {v / dev:9.1f}x {v / lim:9.2f}x")
    c = rows["cache, cached images"]
    print(
        f"goals: cache / devkit = {c / dev:.1f}x (>= 10x: {'met' if c / dev >= 10 else 'NOT met'}); "
        f"cache / decode limit = {c / lim:.2f}x (>= 0.5x: {'met' if c / lim >= 0.5 else 'NOT met'})"
    )


if __name__ == "__main__":
    main()
