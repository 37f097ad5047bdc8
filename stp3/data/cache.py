"""The preprocessing cache: one HDF5 file per scene plus ``manifest.json`` (reader AND writer of the schema).

Layout of ``<scene-name>.h5`` (n = keyframe samples of the scene in time order, N = cameras in
``image.cameras`` order, (X, Y) = BEV grid, L = map layers, M = boxes over all samples, K = instances):

====================  ==============  =========  ===========================================================
dataset               shape           dtype      meaning
====================  ==============  =========  ===========================================================
sample_token          (n,)            str        keyframe sample tokens
timestamp             (n,)            int64      LIDAR_TOP timestamp (us)
valid                 (n,)            bool       False: sample skipped (missing / corrupt input, see attrs)
ego_pose              (n, 4, 4)       float64    flat ego -> world (LIDAR_TOP ego pose, yaw only)
future_egomotion      (n, 4, 4)       float64    ego frame t -> t+1; identity for the last sample
speed                 (n,)            float32    m/s (attrs speed_source: can_bus | ego_pose)
curvature             (n,)            float32    1/m, left positive
camera/intrinsics     (n, N, 3, 3)    float32    original image intrinsics
camera/extrinsics     (n, N, 4, 4)    float32    camera -> the sample's flat ego frame
camera/size           (n, N, 2)       int32      original (H, W) from sample_data
camera/path           (n, N)          str        image path relative to the dataroot
camera/jpeg_index     (n, N, 2)       int64      optional: (start, count) of each image's bytes in jpeg_data
camera/jpeg_data      (J,)            uint8      optional: resized + cropped JPEGs at image.final_dim, one after
                                                 the other in (sample, camera) order
camera/jpeg_crc32     (n, N)          uint32     optional: CRC-32 of each image's bytes as written (files
                                                 written before it existed have none)
labels/segmentation   (n, X, Y)       uint8      vehicles, own frame, no visibility filter
labels/pedestrian     (n, X, Y)       uint8      pedestrians, own frame, no visibility filter
labels/instance       (n, X, Y)       int32      scene instance ids (0 = background), own frame
hdmap                 (n, L, X, Y)    uint8      map layers (attrs hdmap_layers), own frame
boxes/sample_index    (M,)            int32      sample of each box
boxes/instance_id     (M,)            int32      scene instance id, 1-based (instance_token[id - 1])
boxes/category        (M,)            uint8      1 vehicle, 2 pedestrian
boxes/visibility      (M,)            uint8      nuScenes visibility level 1..4
boxes/center          (M, 3)          float32    box centre in its sample's flat ego frame (m)
boxes/size            (M, 3)          float32    (width, length, height) m, nuScenes order
boxes/yaw             (M,)            float32    rad, in its sample's flat ego frame
instance_token        (K,)            str        nuScenes instance tokens
depth/index           (n, N, 2)       int64      (start, count) into depth/uvd
depth/uvd             (P, 3)          float32    LiDAR points: (u, v) original pixels, d = camera z (m)
depth/bins            (n, N, He, We)  uint8      depth-bin targets at the feature resolution (attrs depth_bins:
                                                 feature_size, d_bound, ignore_index; targets.depth_bin_targets)
====================  ==============  =========  ===========================================================

Attributes: schema_version, scene_name, scene_token, split, location, config (JSON), config_hash,
devkit_version, speed_source, hdmap_layers (JSON), cameras (JSON), images_cached, image_final_dim (JSON),
image_resize_scale, image_top_crop, sweeps, depth_source, depth_bins (JSON), label_convention ("centre" |
"reference": how the label rasters and map layers were rasterized, ``data.label_convention``; files without it
were made before it existed, with "centre"), skipped (JSON list of {sample_token, reason}).

Schema 2 (from 1): JPEGs in one flat byte array with an index instead of a variable-length dataset (one read per
window instead of one per sample), and the depth-bin targets precomputed (the sparse points are kept).

A file exists under its final name only when complete: :func:`write_scene` writes ``<name>.h5.tmp-<host>-<pid>``
and renames it. ``manifest.json`` is rebuilt from the complete files' attributes (:func:`write_manifest`), so shards
on several machines never race on it.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import socket
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from stp3.errors import CacheError, UserError
from stp3.files import atomic_write

log = logging.getLogger(__name__)

SCHEMA_VERSION = 2
MANIFEST = "manifest.json"
VEHICLE, PEDESTRIAN = 1, 2

# Sections of the config whose change makes a cache stale (the others only matter for training).
CACHE_CONFIG_SECTIONS = ["bev", "image", "data", "depth", "planning"]

_STR = h5py.string_dtype("utf-8")
_COMPRESS = dict(compression="gzip", compression_opts=4, shuffle=True)

# name -> (dtype kind, trailing shape spec) used by check(); spec entries: int, or a symbol resolved per file
SCHEMA: dict[str, tuple[str, tuple]] = {
    "sample_token": ("str", ("n",)),
    "timestamp": ("int64", ("n",)),
    "valid": ("bool", ("n",)),
    "ego_pose": ("float64", ("n", 4, 4)),
    "future_egomotion": ("float64", ("n", 4, 4)),
    "speed": ("float32", ("n",)),
    "curvature": ("float32", ("n",)),
    "camera/intrinsics": ("float32", ("n", "N", 3, 3)),
    "camera/extrinsics": ("float32", ("n", "N", 4, 4)),
    "camera/size": ("int32", ("n", "N", 2)),
    "camera/path": ("str", ("n", "N")),
    "labels/segmentation": ("uint8", ("n", "X", "Y")),
    "labels/pedestrian": ("uint8", ("n", "X", "Y")),
    "labels/instance": ("int32", ("n", "X", "Y")),
    "hdmap": ("uint8", ("n", "L", "X", "Y")),
    "boxes/sample_index": ("int32", ("M",)),
    "boxes/instance_id": ("int32", ("M",)),
    "boxes/category": ("uint8", ("M",)),
    "boxes/visibility": ("uint8", ("M",)),
    "boxes/center": ("float32", ("M", 3)),
    "boxes/size": ("float32", ("M", 3)),
    "boxes/yaw": ("float32", ("M",)),
    "instance_token": ("str", ("K",)),
    "depth/index": ("int64", ("n", "N", 2)),
    "depth/uvd": ("float32", ("P", 3)),
    "depth/bins": ("uint8", ("n", "N", "He", "We")),
}
OPTIONAL = {
    "camera/jpeg_index": ("int64", ("n", "N", 2)),
    "camera/jpeg_data": ("uint8", ("J",)),
    "camera/jpeg_crc32": ("uint32", ("n", "N")),
}


@dataclass
class SceneData:
    """Everything one scene file holds, as numpy arrays (shapes in the module docstring)."""

    arrays: dict[str, np.ndarray]
    attrs: dict[str, Any]
    jpeg: list[list[bytes]] | None = None  # (n, N) JPEG bytes when images are cached


def pack_jpegs(jpeg: list[list[bytes]]) -> tuple[np.ndarray, np.ndarray]:
    """(n, N) JPEG byte strings -> (index (n, N, 2) int64 (start, count), data (J,) uint8), (sample, camera)
    order, so that consecutive samples are one contiguous byte range."""
    n, N = len(jpeg), len(jpeg[0]) if jpeg else 0
    counts = np.array([[len(b) for b in row] for row in jpeg], dtype=np.int64).reshape(n, N)
    starts = np.cumsum(counts.ravel()) - counts.ravel()
    data = np.frombuffer(b"".join(b for row in jpeg for b in row), dtype=np.uint8)
    return np.stack([starts.reshape(n, N), counts], -1), data


def scene_file(cache_dir: str | Path, scene_name: str) -> Path:
    return Path(cache_dir) / f"{scene_name}.h5"


def _host() -> str:
    return socket.gethostname().replace("-", "_") or "localhost"


def temp_path(path: str | Path, pid: int | None = None) -> Path:
    """``<name>.tmp-<host>-<pid>``: the temporary name :func:`write_scene` writes ``path`` under, so that a
    cleanup can tell whose it is (:func:`temp_owner`)."""
    path = Path(path)
    return path.with_name(f"{path.name}.tmp-{_host()}-{os.getpid() if pid is None else pid}")


def temp_owner(tmp: str | Path) -> tuple[str | None, int | None]:
    """(host, pid) of a temporary scene file; host None for the older ``.tmp-<pid>`` names (this host), pid
    None when the name does not parse."""
    tail = Path(tmp).name.rsplit(".tmp-", 1)[-1]
    host, _, pid = tail.rpartition("-")
    return (host or None), (int(pid) if pid.isdigit() else None)


def write_scene(path: str | Path, data: SceneData) -> Path:
    """Write one scene atomically: a temporary name (:func:`temp_path`), then rename. Returns the final path."""
    path = Path(path)
    with atomic_write(path, tmp=temp_path(path)) as tmp:
        # track_times=False keeps identical content byte-comparable across runs
        with h5py.File(tmp, "w", track_order=True) as f:
            for name, arr in data.arrays.items():
                kind = SCHEMA[name][0]
                if kind == "str":
                    f.create_dataset(name, data=np.asarray(arr, dtype=object), dtype=_STR, track_times=False)
                elif arr.ndim >= 3 and arr.size > 4096:
                    chunks = (1,) + arr.shape[1:]  # one sample per chunk: the dataset reads per sample
                    f.create_dataset(name, data=arr, chunks=chunks, track_times=False, **_COMPRESS)
                else:
                    f.create_dataset(name, data=arr, track_times=False)
            if data.jpeg is not None:
                index, jdata = pack_jpegs(data.jpeg)
                f.create_dataset("camera/jpeg_index", data=index, track_times=False)
                # uncompressed: JPEG bytes do not compress, and a window's images are one plain slice read
                f.create_dataset("camera/jpeg_data", data=jdata, track_times=False)
                # damage that still decodes (zeros inside the compressed data) shows only against a checksum
                crc = np.array([[zlib.crc32(b) for b in row] for row in data.jpeg], dtype=np.uint32)
                f.create_dataset("camera/jpeg_crc32", data=crc.reshape(index.shape[:2]), track_times=False)
            for k, v in data.attrs.items():
                f.attrs[k] = json.dumps(v) if isinstance(v, (dict, list)) else v
            f.attrs["schema_version"] = SCHEMA_VERSION
    return path


def _attr(v):
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, np.generic):
        v = v.item()
    return v


# h5py reports a truncated or corrupt file as OSError (open, data) or RuntimeError (metadata checksums)
H5_ERRORS = (OSError, RuntimeError)


def unreadable(path: str | Path, err: BaseException | str) -> CacheError:
    """The one message for a scene file that cannot be read: its name, h5py's reason, what to run."""
    path = Path(path)
    why = str(err).splitlines()[0] if str(err) else type(err).__name__
    return CacheError(
        f"cache file {path} cannot be read (truncated or corrupt HDF5: {why}); run "
        f"`stp3 preprocess --check {path.parent}` and rerun stp3 preprocess to redo it"
    )


def open_scene(path: str | Path) -> h5py.File:
    """Open a scene file for reading: every reader of the cache opens through here, so that a missing, truncated
    or corrupt file always gives the same one-line CacheError naming it."""
    path = Path(path)
    if not path.is_file():
        raise CacheError(f"cache file {path} is missing; rerun stp3 preprocess (the manifest lists it)")
    try:
        return h5py.File(path, "r")
    except H5_ERRORS as e:
        raise unreadable(path, e) from None


def _decode_attrs(f: h5py.File) -> dict[str, Any]:
    try:
        out = {k: _attr(v) for k, v in f.attrs.items()}
    except H5_ERRORS as e:
        raise unreadable(f.filename, e) from None
    for k in ("config", "hdmap_layers", "cameras", "image_final_dim", "skipped", "depth_bins"):
        if k in out and isinstance(out[k], str):
            out[k] = json.loads(out[k])
    return out


def read_attrs(path: str | Path) -> dict[str, Any]:
    """Attributes of a scene file, JSON ones decoded."""
    with open_scene(path) as f:
        return _decode_attrs(f)


def is_complete(path: str | Path, config_hash: str | None = None, verify: bool = False) -> bool:
    """True when ``path`` is a readable scene file of this schema (and of this config hash, if given). With
    ``verify`` also every check of :func:`check_scene` (``stp3 preprocess --check``: all data read, every cached JPEG
    decoded), so that a file the check condemns counts as not done."""
    path = Path(path)
    if not path.is_file():
        return False
    try:
        attrs = read_attrs(path)
    except CacheError:
        return False
    if attrs.get("schema_version") != SCHEMA_VERSION:
        return False
    if config_hash is not None and attrs.get("config_hash") != config_hash:
        return False
    if verify:
        res = check_scene(path)
        if not res.ok:
            log.warning("%s fails the cache check (%s): redone", path, "; ".join(res.problems[:2]))
        return res.ok
    return True


def _identity(f: h5py.File) -> tuple[int, int, int, int]:
    """(device, inode, size, mtime) of an open file: which version of the path it is."""
    try:
        st = os.fstat(f.id.get_vfd_handle())
    except (OSError, TypeError, ValueError):  # a driver without a descriptor: the path is the best we have
        st = os.stat(f.filename)
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns


class _PositionalReader(io.RawIOBase):
    """A read-only file object that owns a descriptor, keeps its own position and reads with os.pread, so that
    processes sharing the open file (a parent and its forked workers) never move each other's offset."""

    def __init__(self, fd: int, size: int):
        super().__init__()
        self._fd, self._size, self._pos = fd, size, 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self._size}[whence]
        self._pos = base + offset
        return self._pos

    def readinto(self, b) -> int:
        view = memoryview(b).cast("B")
        data = os.pread(self._fd, len(view), self._pos)
        view[: len(data)] = data
        self._pos += len(data)
        return len(data)

    def close(self) -> None:
        if not self.closed:
            os.close(self._fd)
        super().close()


class SceneReader:
    """Read access to one scene file. Small arrays (poses, calibration, box tables, indices) are loaded once;
    rasters, depth bins and JPEG bytes are read per window, the R or S frames of a window in one slice read.

    Keeps the HDF5 file open and its dataset handles (an h5py name lookup costs more than a small read), and
    reopens it in another process (h5py handles must not cross processes). The reopened file must be the version
    the index was read from: ``stp3 preprocess`` may have renamed a new file over the path meanwhile (identity:
    inode, size, mtime). Then a forked DataLoader worker reads the old version through the descriptor it
    inherited from this process; where there is none (a spawned worker, a closed reader) the file is refused
    with a CacheError instead of being read against the old index. The sparse depth points are not
    loaded (they are the largest array and the dataset uses the precomputed bins); :meth:`depth_points` reads
    them.
    """

    SMALL = [
        "sample_token",
        "timestamp",
        "valid",
        "ego_pose",
        "future_egomotion",
        "speed",
        "curvature",
        "camera/intrinsics",
        "camera/extrinsics",
        "camera/size",
        "camera/path",
        "boxes/sample_index",
        "boxes/instance_id",
        "boxes/category",
        "boxes/visibility",
        "boxes/center",
        "boxes/size",
        "boxes/yaw",
        "instance_token",
        "depth/index",
    ]

    def __init__(self, path: str | Path):
        self.path = Path(path)
        # attributes, index arrays and the kept handle all come from one open: one version of the file
        f = open_scene(self.path)
        self._file, self._pid, self._ds = f, os.getpid(), {}
        self._ident = _identity(f)
        try:
            self._fd: int | None = f.id.get_vfd_handle()
        except (TypeError, ValueError):
            self._fd = None
        self.attrs = _decode_attrs(f)
        version = self.attrs.get("schema_version")
        if version != SCHEMA_VERSION:  # another layout read as this one would give wrong data, not an error
            f.close()
            raise CacheError(
                f"cache file {self.path} has schema_version {version}, this toolkit reads {SCHEMA_VERSION}; rerun "
                f"`stp3 preprocess --out {self.path.parent}` to redo it"
            )
        self.arrays: dict[str, np.ndarray] = {}
        try:
            for name in self.SMALL:
                arr = f[name][()]
                if SCHEMA[name][0] == "str":
                    arr = np.array(
                        [[_attr(x) for x in row] for row in arr]
                        if arr.ndim == 2
                        else [_attr(x) for x in arr],
                        dtype=object,
                    )
                self.arrays[name] = arr
            self.has_jpeg = "camera/jpeg_index" in f and "camera/jpeg_data" in f
            if self.has_jpeg:
                self.arrays["camera/jpeg_index"] = f["camera/jpeg_index"][()]
        except KeyError as e:
            raise CacheError(
                f"cache file {self.path} lacks {e}; run `stp3 preprocess --check {self.path.parent}` "
                "and rerun stp3 preprocess"
            ) from None
        except H5_ERRORS as e:
            raise unreadable(self.path, e) from None
        self.n = len(self.arrays["sample_token"])
        # boxes grouped by sample: start/stop per sample (boxes are written sorted by sample)
        si = self.arrays["boxes/sample_index"]
        self.box_start = np.searchsorted(si, np.arange(self.n), side="left")
        self.box_stop = np.searchsorted(si, np.arange(self.n), side="right")

    def _reopen(self) -> h5py.File:
        """This version of the file in a new process (see the class docstring)."""
        f = open_scene(self.path)
        if _identity(f) == self._ident:
            return f
        f.close()
        old = self._inherited()
        if old is not None:
            log.warning(
                "cache file %s was replaced while this run reads it; reading the version it started with "
                "(a new run will see the new one)",
                self.path,
            )
            return old
        raise CacheError(
            f"cache file {self.path} changed while reading (replaced, e.g. by another stp3 preprocess, "
            "after this run read its index); rerun once preprocessing has finished"
        )

    def _inherited(self) -> h5py.File | None:
        """The version we indexed through the descriptor a forked process inherited, or None when that descriptor
        is gone or now names another file. HDF5 cannot reopen a deleted file by name, so it reads a duplicate of the
        descriptor; that shares its file offset with the parent and every sibling worker (a seek-then-read through
        it raced theirs: wrong bytes), hence positional reads (os.pread) that never use the shared offset."""
        if self._fd is None:
            return None
        try:
            st = os.fstat(self._fd)
        except OSError:
            return None
        if (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns) != self._ident:
            return None
        fd = os.dup(
            self._fd
        )  # ours: closing the forked copy of the parent's h5py file closes the inherited one
        try:
            return h5py.File(_PositionalReader(fd, st.st_size), "r")
        except H5_ERRORS as e:
            os.close(fd)
            raise unreadable(self.path, e) from None

    def _h5(self) -> h5py.File:
        if self._file is None or self._pid != os.getpid():
            self._file = self._reopen()
            self._pid = os.getpid()
            self._ds = {}
        return self._file

    def _dataset(self, name: str) -> h5py.Dataset:
        f = self._h5()
        ds = self._ds.get(name)
        if ds is None:
            try:
                ds = self._ds[name] = f[name]
            except KeyError:
                raise CacheError(
                    f"cache file {self.path} lacks dataset {name}; run `stp3 preprocess --check "
                    f"{self.path.parent}` and rerun stp3 preprocess"
                ) from None
        return ds

    def _read(self, name: str, sel) -> np.ndarray:
        """``dataset[sel]``; a truncated or corrupt chunk becomes the one CacheError naming the file."""
        ds = self._dataset(name)
        try:
            return ds[sel]
        except H5_ERRORS as e:
            raise unreadable(self.path, e) from None

    def __getstate__(
        self,
    ):  # picklable for DataLoader workers: drop the handles (the descriptor number stays)
        d = dict(self.__dict__)
        d["_file"] = None
        d["_pid"] = None
        d["_ds"] = {}
        return d

    def hdmap(self, i: int) -> np.ndarray:
        """(L, X, Y) uint8 map layers of sample i."""
        return self._read("hdmap", i)

    def raster(self, name: str, i: int) -> np.ndarray:
        """(X, Y) own-frame label raster ``labels/<name>`` of sample i."""
        return self._read(f"labels/{name}", i)

    def depth_bins(self, start: int, stop: int) -> np.ndarray:
        """(stop - start, N, He, We) uint8 precomputed depth-bin targets of samples start..stop-1 (attrs
        ``depth_bins`` says for which feature size, d_bound and ignore index)."""
        return self._read("depth/bins", slice(start, stop))

    def jpeg_bytes(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """Encoded JPEGs of samples start..stop-1 in one read: (data (J,) uint8, index (stop - start, N, 2)
        (offset into data, count))."""
        idx = self.arrays["camera/jpeg_index"][start:stop]
        lo = int(idx[0, 0, 0])
        hi = int(idx[-1, -1, 0] + idx[-1, -1, 1])
        data = self._read("camera/jpeg_data", slice(lo, hi))
        return data, idx - np.array([lo, 0])

    def jpeg(self, i: int) -> list[np.ndarray]:
        """N encoded JPEGs (1-D uint8 arrays) of sample i."""
        data, idx = self.jpeg_bytes(i, i + 1)
        return [data[s : s + c] for s, c in idx[0]]

    def boxes(self, i: int) -> dict[str, np.ndarray]:
        """Box table rows of sample i (keys without the ``boxes/`` prefix)."""
        s, e = self.box_start[i], self.box_stop[i]
        return {k[6:]: v[s:e] for k, v in self.arrays.items() if k.startswith("boxes/")}

    def depth_points(self, i: int, cam: int) -> np.ndarray:
        """(P_i, 3) (u, v, d) LiDAR points of sample i in camera ``cam`` (original pixels, metres)."""
        s, c = self.arrays["depth/index"][i, cam]
        return self._read("depth/uvd", slice(s, s + c))

    def close(self):
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file = None
        self._fd = None  # the number may be reused by another file now
        self._ds = {}


# ---------------------------------------------------------------------------------------------- label convention

DEFAULT_LABEL_CONVENTION = "centre"  # what files without the attribute were made with


def label_convention_of(attrs: dict[str, Any]) -> str:
    """The ``data.label_convention`` a scene file's labels and map layers were rasterized with."""
    return str(attrs.get("label_convention", DEFAULT_LABEL_CONVENTION))


def check_label_convention(attrs: dict[str, Any], path: str | Path, wanted: str) -> None:
    """UserError (one line) unless the scene file at ``path`` (attributes ``attrs``) was made with ``wanted``."""
    from stp3.errors import UserError

    have = label_convention_of(attrs)
    if have != wanted:
        raise UserError(
            f"cache {path} was made with data.label_convention={have}, the config asks for {wanted}; "
            f"preprocess another cache with --set data.label_convention={wanted} or set "
            f"data.label_convention={have}"
        )


# ---------------------------------------------------------------------------------------------- manifest


def write_manifest(cache_dir: str | Path, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Rebuild ``manifest.json`` from the complete scene files in ``cache_dir`` (atomic write)."""
    cache_dir = Path(cache_dir)
    scenes: dict[str, Any] = {}
    skipped: list[dict[str, Any]] = []
    hashes = set()
    for p in sorted(cache_dir.glob("*.h5")):
        if not is_complete(p):
            continue
        with open_scene(p) as f:
            a = _decode_attrs(f)
            valid = f["valid"][()]
        scenes[a["scene_name"]] = {
            "file": p.name,
            "split": a["split"],
            "n_samples": int(len(valid)),
            "n_valid": int(valid.sum()),
            "speed_source": a["speed_source"],
            "images_cached": bool(a["images_cached"]),
            "config_hash": a["config_hash"],
            "label_convention": label_convention_of(a),
        }
        skipped += [dict(s, scene=a["scene_name"]) for s in a.get("skipped", [])]
        hashes.add(a["config_hash"])
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "config_hash": sorted(hashes)[0] if len(hashes) == 1 else sorted(hashes),
        "label_convention": sorted({s["label_convention"] for s in scenes.values()}),
        "n_scenes": len(scenes),
        "n_samples": sum(s["n_samples"] for s in scenes.values()),
        "splits": {
            sp: sorted(n for n, s in scenes.items() if s["split"] == sp)
            for sp in sorted({s["split"] for s in scenes.values()})
        },
        "scenes": scenes,
        "skipped": skipped,
    }
    if extra:
        manifest.update(extra)
    with atomic_write(cache_dir / MANIFEST) as tmp:
        tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True))
    return manifest


def read_manifest(cache_dir: str | Path) -> dict[str, Any]:
    p = Path(cache_dir) / MANIFEST
    return json.loads(p.read_text())


def check_manifest(cache_dir: str | Path) -> dict:
    """The cache's manifest, after checking that it exists, is readable, has scenes and has this toolkit's schema
    version (SCHEMA_VERSION); otherwise a one-line UserError saying what to rerun."""
    cache_dir = Path(cache_dir)
    if not cache_dir.is_dir():
        raise UserError(f"cache not found: {cache_dir}; run `stp3 preprocess --out {cache_dir}` first")
    path = cache_dir / MANIFEST
    if not path.is_file():
        raise UserError(
            f"cache {cache_dir} is empty or incomplete (no {MANIFEST}); run "
            f"`stp3 preprocess --out {cache_dir}`"
        )
    try:
        manifest = read_manifest(cache_dir)
    except (OSError, ValueError) as e:
        raise UserError(f"cache manifest {path} cannot be read ({e}); rerun stp3 preprocess") from None
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise UserError(
            f"cache {cache_dir} has schema version {version}, this toolkit reads version "
            f"{SCHEMA_VERSION}: rerun `stp3 preprocess --out {cache_dir}` (stale cache)"
        )
    if not manifest.get("scenes"):
        raise UserError(f"cache {cache_dir} holds no scene; rerun `stp3 preprocess --out {cache_dir}`")
    return manifest


# ---------------------------------------------------------------------------------------------- check / hash


@dataclass
class CheckResult:
    scene_file: str
    ok: bool
    problems: list[str] = field(default_factory=list)
    n_samples: int = 0


def check_scene(path: str | Path) -> CheckResult:
    """Validate one scene file: opens, schema version, every dataset present with the right dtype and
    consistent shapes, finite floats, box / depth / JPEG indices in range, depth bins in [0, D) or the ignore
    index of the file's ``depth_bins`` attribute, the feature size of that attribute."""
    path = Path(path)
    res = CheckResult(path.name, True)
    try:
        f = open_scene(path)
    except CacheError as e:
        return CheckResult(path.name, False, [f"cannot open: {e}"])
    try:
        with f:
            v = _attr(f.attrs.get("schema_version"))
            if v != SCHEMA_VERSION:
                res.problems.append(f"schema_version {v}, expected {SCHEMA_VERSION}")
            sizes: dict[str, int] = {}
            data: dict[str, np.ndarray] = {}
            for name, (kind, spec) in {**SCHEMA, **OPTIONAL}.items():
                if name not in f:
                    if name not in OPTIONAL:
                        res.problems.append(f"missing dataset {name}")
                    continue
                try:
                    ds = f[name]
                    shape, dtype = ds.shape, ds.dtype
                    if len(shape) != len(spec):
                        res.problems.append(f"{name}: shape {shape}, expected {spec}")
                        continue
                    for dim, sp in zip(shape, spec):
                        if isinstance(sp, int):
                            if dim != sp:
                                res.problems.append(f"{name}: shape {shape}, expected {spec}")
                        elif sizes.setdefault(sp, dim) != dim:
                            res.problems.append(f"{name}: size {sp}={dim}, elsewhere {sizes[sp]}")
                    ok_dtype = (
                        h5py.check_string_dtype(dtype) is not None
                        if kind == "str"
                        else dtype == np.dtype(kind)
                    )
                    if not ok_dtype:
                        res.problems.append(f"{name}: dtype {dtype}, expected {kind}")
                    arr = ds[()]  # reading everything also catches truncated chunks
                    if kind.startswith("float") and not np.isfinite(arr).all():
                        res.problems.append(f"{name}: non-finite values")
                    if name in (
                        "depth/index",
                        "boxes/sample_index",
                        "camera/jpeg_index",
                        "camera/jpeg_data",
                        "camera/jpeg_crc32",
                        "depth/bins",
                        "valid",
                        "sample_token",
                    ):
                        data[name] = arr
                except (OSError, RuntimeError, KeyError) as e:
                    res.problems.append(f"{name}: unreadable ({str(e).splitlines()[0]})")
            res.problems += _check_indices(f, data, sizes)
            if not res.problems:  # the JPEGs, once their index is known to be sound
                res.problems += _check_jpegs(f, data)
            res.n_samples = sizes.get("n", 0)
    except (OSError, RuntimeError) as e:
        res.problems.append(f"unreadable: {str(e).splitlines()[0]}")
    res.ok = not res.problems
    return res


def _check_indices(f: h5py.File, data: dict[str, np.ndarray], sizes: dict[str, int]) -> list[str]:
    """Cross-dataset checks of :func:`check_scene` on the index arrays it read."""
    out = []
    d = data.get("depth/index")
    if d is not None and d.size and ((d[..., 0] + d[..., 1]).max() > sizes.get("P", 0) or d.min() < 0):
        out.append("depth/index: out of range of depth/uvd")
    b = data.get("boxes/sample_index")
    if b is not None and b.size and (b.min() < 0 or b.max() >= sizes.get("n", 0) or np.any(np.diff(b) < 0)):
        out.append("boxes/sample_index: out of range or unsorted")
    if ("camera/jpeg_index" in f) != ("camera/jpeg_data" in f):
        out.append("camera/jpeg_index and camera/jpeg_data: only one of the two is present")
    j = data.get("camera/jpeg_index")
    if j is not None and j.size:
        flat = j.reshape(-1, 2)
        if (
            flat.min() < 0
            or (flat[:, 0] + flat[:, 1]).max() > sizes.get("J", 0)
            or np.any(flat[1:, 0] != flat[:-1, 0] + flat[:-1, 1])
        ):
            out.append("camera/jpeg_index: out of range of camera/jpeg_data or not contiguous")
    bins = data.get("depth/bins")
    if bins is not None:
        meta = _attr(f.attrs.get("depth_bins"))
        try:
            meta = json.loads(meta)
            lo, hi, step = meta["d_bound"]
            D, ignore = int(round((hi - lo) / step)), int(meta["ignore_index"])
            if list(bins.shape[2:]) != list(meta["feature_size"]):
                out.append(
                    f"depth/bins: feature size {list(bins.shape[2:])}, attrs say {meta['feature_size']}"
                )
            if bins.size and np.any((bins >= D) & (bins != ignore)):
                out.append(f"depth/bins: values outside [0, {D}) and != ignore index {ignore}")
        except (TypeError, ValueError, KeyError):
            out.append("depth/bins: attribute depth_bins missing or malformed")
    return out


# problems listed per file before the rest is only counted
_MAX_JPEG_PROBLEMS = 3


def _check_jpegs(f: h5py.File, data: dict[str, np.ndarray]) -> list[str]:
    """Every cached JPEG of a valid sample has the CRC-32 it was written with (when the file stores them), and
    decodes to the file's image size (attrs ``image_final_dim``) with its start (FFD8) and end (FFD9) markers:
    OpenCV decodes a JPEG cut short or partly overwritten by filling in what is missing, so the markers are checked
    as well. Problems name the sample (index and token) and the camera."""
    import cv2

    index, blob = data.get("camera/jpeg_index"), data.get("camera/jpeg_data")
    if index is None or blob is None:
        return []
    valid = data.get("valid")
    tokens = data.get("sample_token")
    crc = data.get("camera/jpeg_crc32")
    if crc is not None and crc.shape != index.shape[:2]:
        return [f"camera/jpeg_crc32: shape {crc.shape}, expected {index.shape[:2]}"]
    try:
        cams = json.loads(_attr(f.attrs.get("cameras")))
    except (TypeError, ValueError):
        cams = []
    try:
        h, w = (int(x) for x in json.loads(_attr(f.attrs.get("image_final_dim"))))
    except (TypeError, ValueError):
        h = w = None
    problems, count = [], 0
    for i in range(index.shape[0]):
        if valid is not None and not bool(valid[i]):
            continue  # a skipped sample holds no image (never read: no window uses it)
        for c in range(index.shape[1]):
            start, n = (int(x) for x in index[i, c])
            buf = blob[start : start + n]
            why = None
            if n < 4 or buf[0] != 0xFF or buf[1] != 0xD8:
                why = "no JPEG start marker"
            elif buf[-1024:].tobytes().find(b"\xff\xd9") < 0:
                why = "no JPEG end marker (cut short)"
            elif crc is not None and zlib.crc32(buf.tobytes()) != int(crc[i, c]):
                why = "bytes differ from those written (CRC-32 mismatch)"
            else:
                img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
                if img is None:
                    why = "cannot be decoded"
                elif h is not None and img.shape[:2] != (h, w):
                    why = f"decodes to {img.shape[1]}x{img.shape[0]}, not {w}x{h}"
            if why:
                count += 1
                if count <= _MAX_JPEG_PROBLEMS:
                    token = _attr(tokens[i]) if tokens is not None and i < len(tokens) else "?"
                    cam = cams[c] if c < len(cams) else f"camera {c}"
                    problems.append(f"sample {i} (token {token}) {cam}: cached JPEG {why}")
    if count > _MAX_JPEG_PROBLEMS:
        problems.append(f"{count - _MAX_JPEG_PROBLEMS} more cached JPEGs with problems")
    return problems


def check_cache(cache_dir: str | Path) -> list[CheckResult]:
    """:func:`check_scene` on every ``*.h5`` of the cache, plus leftover temporary files."""
    cache_dir = Path(cache_dir)
    out = [check_scene(p) for p in sorted(cache_dir.glob("*.h5"))]
    for p in sorted(cache_dir.glob("*.h5.tmp-*")):
        out.append(
            CheckResult(p.name, False, ["incomplete temporary file (an interrupted run; rerun preprocess)"])
        )
    return out


def hash_scene(path: str | Path) -> str:
    """SHA-1 over every dataset's name, shape, dtype and content (not HDF5 bytes, which hold timestamps)."""
    h = hashlib.sha1()
    with open_scene(path) as f:
        names: list[str] = []
        f.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
        for name in sorted(names):
            ds = f[name]
            h.update(f"{name}{ds.shape}{ds.dtype}".encode())
            if h5py.check_string_dtype(ds.dtype) is not None:
                h.update("\x00".join(_attr(x) for x in np.asarray(ds[()]).ravel()).encode())
            else:
                h.update(np.ascontiguousarray(ds[()]).tobytes())
    return h.hexdigest()
