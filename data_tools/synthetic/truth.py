"""The truth records of a synthetic world (what ``build_world`` draws and the writer fills in as it writes): the
world summary, per scene its SceneWorld and sensor rig, per keyframe its sample and annotations; scene names and
splits from the devkit's lists; the tokens every table row is keyed by.

Tokens are 32 hex digits of a SHA-1 over (seed, table, key): deterministic per seed, unique per world.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path as FsPath

import numpy as np

from data_tools.check import CAN_BLACKLIST
from stp3.config import CAMERAS
from stp3.errors import UserError

from .render import Renderer, SensorRig, make_rig
from .scenarios import EVENT_SCENARIOS
from .scenes import SCENARIOS, make_world_scenes
from .towns import town_city
from .world import City, SceneWorld, world_grades

VERSIONS = ("v1.0-mini", "v1.0-trainval")


class Tokens:
    """The token of a table row: ``Tokens(seed)(table, *key)`` -> 32 hex digits."""

    def __init__(self, seed: int):
        self.prefix = f"stp3-synth/{seed}/"

    def __call__(self, *parts) -> str:
        return hashlib.sha1((self.prefix + "/".join(str(p) for p in parts)).encode()).hexdigest()[:32]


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
    # more key=value fields of the description, in order (a drive recorded in the closed loop: recovery, expert)
    fields: tuple = ()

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
    tok = Tokens(seed)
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
