"""Check a nuScenes dataroot (real or synthetic) with the devkit: tables, sensor files, map expansion, CAN bus.

``check_dataset(dataroot, version) -> DatasetReport``; raises UserError when the dataset cannot be loaded at all
(missing folder, version or table, or the devkit fails), and lists everything else that is missing or broken in
``report.problems``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

from stp3.errors import UserError

log = logging.getLogger(__name__)

TABLES = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)
CAN_REQUIRED = ("pose", "steeranglefeedback", "vehicle_monitor")
# scenes the devkit itself lists as having no CAN bus data (NuScenesCanBus.can_blacklist)
CAN_BLACKLIST = {
    161,
    162,
    163,
    164,
    165,
    166,
    167,
    168,
    170,
    171,
    172,
    173,
    174,
    175,
    176,
    309,
    310,
    311,
    312,
    313,
    314,
}


JPEG_TAIL = 1024  # bytes searched for the end-of-image marker (tolerates padding or metadata after it)


def jpeg_problem(path) -> str | None:
    """Why an image file is unusable by its bytes alone, or None: empty, or a JPEG (start-of-image marker FFD8)
    without the end-of-image marker FFD9 among its last bytes, i.e. cut short. OpenCV decodes a truncated JPEG
    with grey rows and no error, so this is what finds truncation. Files that are not JPEGs by content are left
    to the decoder. Reads 2 + up to JPEG_TAIL bytes."""
    with open(path, "rb") as fh:
        head = fh.read(2)
        size = fh.seek(0, 2)
        fh.seek(max(0, size - JPEG_TAIL))
        tail = fh.read()
    if size == 0:
        return "empty file"
    if head == b"\xff\xd8" and b"\xff\xd9" not in tail:
        # FFD9 cannot occur inside entropy-coded data (an FF there is followed by 00 or a restart marker)
        return "truncated JPEG (no end-of-image marker)"
    return None


@dataclass
class DatasetReport:
    """Counts of what is present and missing; ``problems`` is empty when the dataset is complete."""

    dataroot: Path
    version: str
    tables: dict = field(default_factory=dict)  # table -> number of records
    images: dict = field(default_factory=lambda: {"present": 0, "missing": 0, "broken": 0})
    lidar: dict = field(default_factory=lambda: {"keyframes": 0, "sweeps": 0, "missing": 0, "broken": 0})
    maps: dict = field(default_factory=dict)  # location -> "ok" | reason
    map_masks: dict = field(default_factory=lambda: {"present": 0, "missing": 0})
    can_bus: dict = field(default_factory=lambda: {"complete": 0, "incomplete": 0, "no_data": 0})
    problems: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def lines(self) -> list[str]:
        """Human-readable summary, one item per line."""
        t = self.tables
        out = [
            f"dataroot   {self.dataroot}  version {self.version}",
            f"tables     {len(t)}/{len(TABLES)} present: {t.get('scene', 0)} scenes, {t.get('sample', 0)} samples, "
            f"{t.get('sample_data', 0)} sample_data, {t.get('sample_annotation', 0)} annotations",
            f"images     {self.images['present']} present, {self.images['missing']} missing, "
            f"{self.images['broken']} broken",
            f"lidar      {self.lidar['keyframes']} keyframes + {self.lidar['sweeps']} sweeps present, "
            f"{self.lidar['missing']} missing, {self.lidar['broken']} broken",
            "map exp.   " + (", ".join(f"{k} {v}" for k, v in sorted(self.maps.items())) or "no locations"),
            f"map masks  {self.map_masks['present']} present, {self.map_masks['missing']} missing",
            f"can bus    {self.can_bus['complete']} scenes complete ({', '.join(CAN_REQUIRED)}), "
            f"{self.can_bus['incomplete']} incomplete, {self.can_bus['no_data']} without CAN data (devkit list)",
        ]
        return out


def check_dataset(dataroot, version: str, verify_images: bool = False) -> DatasetReport:
    """Load ``dataroot``/``version`` with the devkit and check every file the tables refer to.

    verify_images: also decode every JPEG (slow on real data); otherwise only existence and non-zero size.
    Raises UserError when nothing can be loaded."""
    root = Path(dataroot)
    if not root.is_dir():
        raise UserError(
            f"dataroot {root} does not exist or is not a folder: pass --dataroot of a nuScenes dataset"
        )
    if not (root / version).is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        raise UserError(
            f"version {version} not found in {root} (found: {', '.join(found) or 'none'}): "
            "pass --version of one of those"
        )
    missing = [t for t in TABLES if not (root / version / f"{t}.json").is_file()]
    if missing:
        raise UserError(
            f"{version} in {root} lacks table(s) {', '.join(missing)}: the metadata download is incomplete"
        )
    from nuscenes.nuscenes import NuScenes

    try:
        nusc = NuScenes(version=version, dataroot=str(root), verbose=False)
    except Exception as e:  # the devkit asserts / raises on broken tables or map masks
        raise UserError(
            f"the nuScenes devkit cannot load {version} in {root}: {type(e).__name__}: {e}"
        ) from None
    rep = DatasetReport(dataroot=root, version=version, tables={t: len(getattr(nusc, t)) for t in TABLES})
    _check_sensor_files(nusc, root, rep, verify_images)
    _check_maps(nusc, root, rep)
    _check_can(nusc, root, rep)
    return rep


def _check_sensor_files(nusc, root: Path, rep: DatasetReport, verify_images: bool) -> None:
    first = {"camera": {}, "lidar": {}}  # modality -> "missing" | "broken" -> first such filename
    for sd in nusc.sample_data:
        modality = sd["sensor_modality"]
        if modality not in first:  # radar: not used by ST-P3
            continue
        d = rep.images if modality == "camera" else rep.lidar
        path = root / sd["filename"]
        size = path.stat().st_size if path.is_file() else -1
        if size < 0:
            d["missing"] += 1
            first[modality].setdefault("missing", sd["filename"])
            continue
        if modality == "camera":
            broken = size == 0
            if verify_images and not broken:
                import cv2
                import numpy as np

                broken = (
                    jpeg_problem(path) is not None
                    or cv2.imdecode(np.fromfile(str(path), np.uint8), cv2.IMREAD_COLOR) is None
                )
        else:
            broken = size == 0 or size % 20  # 5 float32 per point
        if broken:
            d["broken"] += 1
            first[modality].setdefault("broken", sd["filename"])
        elif modality == "camera":
            d["present"] += 1
        else:
            d["keyframes" if sd["is_key_frame"] else "sweeps"] += 1
    for modality, name, d in (("camera", "camera images", rep.images), ("lidar", "LiDAR files", rep.lidar)):
        if d["missing"]:
            rep.problems.append(f"{d['missing']} {name} missing (first: {first[modality]['missing']})")
        if d["broken"]:
            rep.problems.append(
                f"{d['broken']} {name} broken (empty or truncated; first: {first[modality]['broken']})"
            )


def _check_maps(nusc, root: Path, rep: DatasetReport) -> None:
    for m in nusc.map:
        ok = (root / m["filename"]).is_file()
        rep.map_masks["present" if ok else "missing"] += 1
    locations = sorted({lg["location"] for lg in nusc.log})
    from nuscenes.map_expansion.map_api import NuScenesMap

    for loc in locations:
        path = root / "maps" / "expansion" / f"{loc}.json"
        if not path.is_file():
            rep.maps[loc] = "missing"
            rep.problems.append(
                f"map expansion {path.relative_to(root)} missing: download the map expansion pack"
            )
            continue
        try:
            NuScenesMap(dataroot=str(root), map_name=loc)
            rep.maps[loc] = "ok"
        except Exception as e:
            rep.maps[loc] = "broken"
            rep.problems.append(f"map expansion {loc} cannot be loaded: {type(e).__name__}: {e}")


def _check_can(nusc, root: Path, rep: DatasetReport) -> None:
    can = root / "can_bus"
    if not can.is_dir():
        rep.can_bus["incomplete"] = len(nusc.scene)
        rep.problems.append(f"CAN bus folder {can} missing: download the CAN bus expansion")
        return
    bad = []
    for sc in nusc.scene:
        name = sc["name"]
        try:
            sid = int(name[-4:])
        except ValueError:
            sid = -1
        if sid in CAN_BLACKLIST:
            rep.can_bus["no_data"] += 1
            continue
        ok = True
        for msg in CAN_REQUIRED:
            f = can / f"{name}_{msg}.json"
            if not f.is_file():
                ok = False
                break
            try:
                with open(f) as fh:
                    json.load(fh)
            except (OSError, ValueError):
                ok = False
                break
        rep.can_bus["complete" if ok else "incomplete"] += 1
        if not ok:
            bad.append(name)
    if bad:
        rep.problems.append(
            f"CAN bus incomplete for {len(bad)} scene(s) (first: {bad[0]}; needs {', '.join(CAN_REQUIRED)})"
        )
