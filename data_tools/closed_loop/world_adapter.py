"""The one module of the closed loop that knows the synthetic world's internals (data_tools.synthetic: City,
Path, Track, Agent, make_scene, Renderer, make_rig, CityMap, the writer's camera timing, the truth's tokens).

Everything else in data_tools.closed_loop sees only what is defined here: :class:`DriveWorld` (static map
geometry, rendering), :class:`Route` (start, goal, waypoints, command sequence, the expert's script, the other
actors) and :class:`Actor` / :class:`Polyline`. When the world grows a lane graph (stop lines, lane connectors),
only this file changes: ``DriveWorld.stop_lines`` is None while the map has no stop-line layer, and the scores then
report stop-sign infractions as unavailable.

World specs (``open_world``):

- ``synthetic``, ``synthetic:SEED`` or ``synthetic:SEED:TOWN``: the world that ``stp3 synth --seed SEED
  [--town TOWN]`` builds (default SEED 0, the town of the seed's own layout); cameras at ``image_size`` (default
  400x225, the synth default of ``generate_world``).
- a dataroot written by ``stp3 synth``: its seed is recovered from its tokens (writer.py: every token is a SHA-1
  over ``stp3-synth/<seed>/<table>/<key>``; seeds 0..2**20 are tried against the map table's token and the match
  is checked against the map expansion's canvas size), its town from the scene descriptions (``town=``), its
  camera size from sample_data. A dataroot
  without ``maps/expansion/*.json`` is refused (no map, no off-road or lane events).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import cv2
import numpy as np

from stp3.errors import UserError
from stp3.geometry import command_from_trajectory

HISTORY_FRAMES = 4  # keyframes (2 s) the expert drives before the agent takes over: the past the network sees
MAX_SEED_SEARCH = 2**20
RASTER_RES = 0.25  # m per pixel of the off-road / lane-direction rasters
OUTSIDE_TOLERANCE = 1.3  # OutsideRouteLanesTest.ALLOWED_OUT_DISTANCE (m beyond the lane edge)


class WorldError(UserError):
    """A world spec that cannot be opened or rebuilt."""


# ---------------------------------------------------------------------------------------------- plain types


class Polyline:
    """A planar curve: xy (M, 2), cumulative arc length s (M,), heading (M,) (unwrapped)."""

    def __init__(self, xy: np.ndarray, s: np.ndarray, heading: np.ndarray):
        self.xy, self.s, self.heading = (
            np.asarray(xy, float),
            np.asarray(s, float),
            np.asarray(heading, float),
        )

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s) -> tuple[np.ndarray, np.ndarray]:
        """Arc length (K,) -> xy (K, 2), yaw (K,); clamped to the ends."""
        s = np.clip(np.atleast_1d(np.asarray(s, dtype=np.float64)), 0.0, self.length)
        xy = np.stack([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])], -1)
        return xy, np.interp(s, self.s, self.heading)

    def project(self, p: np.ndarray, s_lo: float, s_hi: float) -> tuple[float, float]:
        """Closest sample to p (2,) with s in [s_lo, s_hi] -> (its s, distance)."""
        a, b = np.searchsorted(self.s, [s_lo, s_hi])
        a, b = int(max(a - 1, 0)), int(min(b + 1, len(self.s)))
        d = np.linalg.norm(self.xy[a:b] - p, axis=1)
        k = int(np.argmin(d))
        return float(self.s[a + k]), float(d[k])


@dataclass
class Actor:
    """Another road user or object. kind: 'vehicle' | 'pedestrian' | 'static'; size (3,) = (length, width,
    height); ``lane``: the path a moving vehicle follows (None for static objects, parked cars, pedestrians);
    ``script(t (K,)) -> (xy (K, 2), yaw (K,), speed (K,))`` its scripted motion, extrapolated along its path at its
    last speed after the world's time grid ends."""

    id: int
    kind: str
    category: str
    size: np.ndarray
    colour: tuple
    script: Callable
    lane: Optional[Polyline] = None
    lane_s: Optional[Callable] = None  # t (K,) -> scripted arc length along ``lane`` (K,)


@dataclass
class Route:
    """One route. Times are scene seconds; the agent drives from ``t0`` (after HISTORY_FRAMES keyframes of the
    expert) and the expert reaches the goal at ``t_end``; the route times out at ``timeout``.

    path: the rear-axle route from the start to the goal (waypoints every ~1 m: ``waypoints`` (M, 2),
    ``headings`` (M,)); ``command_rule(s)``: the command (LEFT 0, FORWARD 1, RIGHT 2) at arc length s;
    ``expert_track(t)``: the expert's (x, y, yaw unwrapped, speed, curvature, acceleration) at time t, of which
    ``expert_pose`` and ``expert_state`` are views; ``rig``: the calibration (render.SensorRig) of this route;
    ``ground``: its road grade (gx, gy, z0), as ``stp3 synth`` tilts a scene of its location; ``scene``: the
    world's scene it was made from (what the synthetic writer writes as a dataroot)."""

    index: int
    name: str
    scenario: str
    t0: float
    t_end: float
    timeout: float
    path: Polyline
    waypoints: np.ndarray
    headings: np.ndarray
    command_rule: Callable
    expert_track: Callable
    actors: list
    rig: object
    start_us: int
    ground: tuple = (0.0, 0.0, 0.0)
    scene: object = None

    def command_at(self, s: float) -> int:
        """The route's command at arc length s (m from the start)."""
        return int(self.command_rule(s))

    def expert_pose(self, t: float) -> np.ndarray:
        """4x4 flat (yaw only) rear-axle pose of the expert at time t."""
        from data_tools.synthetic.world import planar_pose

        x, y, yaw = self.expert_track(t)[:3]
        return planar_pose((x, y), yaw)

    def expert_state(self, t: float) -> tuple[float, float]:
        """(speed m/s, curvature 1/m) of the expert at time t."""
        return self.expert_track(t)[3:5]

    def script(self):
        """The expert's script as arrays (recovery.Script: its path and its arc length over time), what the
        recovering expert plans on."""
        from .recovery import Script

        return Script.from_track(self.scene.ego)

    @property
    def start_pose(self) -> np.ndarray:
        return self.expert_pose(self.t0)

    @property
    def goal(self) -> np.ndarray:
        return self.waypoints[-1]


# ---------------------------------------------------------------------------------------------- the world


@dataclass
class DriveWorld:
    """Static side of a world: map geometry for the events, rendering, and the route factory's inputs."""

    spec: str
    seed: int
    image_size: tuple  # (W, H) of the rendered cameras (before the config's resize / crop)
    city: object
    ego_size: tuple  # (length, width, rear axle -> box centre) of the rendered ego
    lane_half_width: float
    outside_raster: np.ndarray  # (rows=y, cols=x) bool: more than 1.3 m outside the drivable area
    lane_dir_raster: np.ndarray  # (rows, cols) uint8: 0 none / junction, 1 +x, 2 -x, 3 +y, 4 -y
    lane_dividers: np.ndarray  # (K, 2, 2) segments between same-direction lanes
    road_dividers: np.ndarray  # (K, 2, 2) centre lines between opposite directions
    buildings: tuple  # (centres (B, 2), half sizes (B, 2), yaws (B,))
    grades: dict = field(
        default_factory=dict
    )  # location -> (gx, gy): the road grades stp3 synth gives its scenes
    stop_lines: Optional[np.ndarray] = (
        None  # (L, 2, 2) segments + approach headings, None: no stop-line layer
    )
    stop_headings: Optional[np.ndarray] = None
    scenarios: tuple = field(default_factory=tuple)
    city_map: object = field(default=None, repr=False)  # the mapgeom.CityMap the rasters came from
    _renderer: object = field(default=None, repr=False)

    @property
    def renderer(self):
        """The world's Renderer, built on first use (its ground texture is most of a world's set-up time, and
        camera-free agents without --video never render)."""
        if self._renderer is None:
            from data_tools.synthetic.render import Renderer

            self._renderer = Renderer(self.city, seed=self.seed, city_map=self.city_map)
        return self._renderer

    # ---- per-point map queries (the event detectors')
    def _pixel(self, xy: np.ndarray) -> tuple[int, int]:
        n = self.outside_raster.shape[0]
        c = int(np.clip(xy[0] / RASTER_RES, 0, n - 1))
        r = int(np.clip(xy[1] / RASTER_RES, 0, n - 1))
        return r, c

    def outside_lanes(self, xy: np.ndarray) -> bool:
        """True when the point (2,) is more than 1.3 m outside the drivable area (lanes + parking strips), the
        analogue of OutsideRouteLanesTest._is_outside_driving_lanes; points off the canvas are outside."""
        if not (0 <= xy[0] < self.city.size and 0 <= xy[1] < self.city.size):
            return True
        return bool(self.outside_raster[self._pixel(xy)])

    def lane_direction(self, xy: np.ndarray) -> Optional[np.ndarray]:
        """Unit travel direction (2,) of the lane under the point, None at junctions / off the lanes."""
        if not (0 <= xy[0] < self.city.size and 0 <= xy[1] < self.city.size):
            return None
        code = int(self.lane_dir_raster[self._pixel(xy)])
        return None if code == 0 else _DIRS[code]

    # ---- sensors
    def camera_times(self, t: float, cameras) -> list[float]:
        """Exposure times (s) of the cameras around the LIDAR_TOP keyframe at t, as the dataset writer fires them."""
        from data_tools.synthetic.writer import camera_time_offset

        return [t + camera_time_offset(c) for c in cameras]

    def render(self, view: "SceneView", times, poses, rig, channels):
        """Cameras ``channels`` at per-camera times (list) from per-camera ego poses (list of 4x4) -> (N, H, W, 3)
        uint8 RGB, with the actors where ``view`` says they are."""
        return self.renderer.cameras(view, list(times), list(poses), rig, tuple(channels)).images

    def map_patch(self, pose: np.ndarray, extent: float, px: int) -> np.ndarray:
        """Ego-centred top view of the ground materials: (px, px, 3) uint8 RGB, forward up, ``extent`` m wide."""
        from data_tools.synthetic.mapgeom import MATERIAL_COLOURS

        res = self.renderer.res
        m = px / extent  # output px per metre
        c, s = pose[0, 0], pose[1, 0]
        x0, y0 = pose[0, 3], pose[1, 3]
        # output (u right = -y_ego, v down = -x_ego) -> texture (col = x / res, row = y / res)
        ego_from_uv = np.array([[0.0, -1.0 / m, extent / 2], [-1.0 / m, 0.0, extent / 2]])
        world = np.array([[c, -s, x0], [s, c, y0]]) @ np.vstack([ego_from_uv, [0, 0, 1]])
        M = world / res
        M[:, 2] -= 0.5
        mat = cv2.warpAffine(
            self.renderer.materials,
            M,
            (px, px),
            flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        return MATERIAL_COLOURS[mat].astype(np.uint8)


_DIRS = {1: np.array([1.0, 0.0]), 2: np.array([-1.0, 0.0]), 3: np.array([0.0, 1.0]), 4: np.array([0.0, -1.0])}


class SceneView:
    """What the renderer needs of a scene (``boxes(t)``, ``agents`` with colours, the ground plane (gx, gy, z0)),
    with the actors where the loop put them: ``state_at(t) -> (xy (A, 2), yaw (A,))``."""

    def __init__(self, actors: list, state_at: Callable, ground: tuple = (0.0, 0.0, 0.0)):
        self.agents = [_Colour(a.colour) for a in actors]
        self._ids = np.array([a.id for a in actors], dtype=int)
        self._size = np.array([a.size for a in actors], dtype=np.float64).reshape(-1, 3)
        self._state_at = state_at
        self.ground = tuple(float(g) for g in ground)

    def ground_z(self, xy) -> np.ndarray:
        """Ground height (...,) at world points xy (..., 2)."""
        from data_tools.synthetic.world import plane_z

        return plane_z(self.ground, xy)

    def boxes(self, t: float) -> dict:
        from data_tools.synthetic.world import box_centers_on_ground

        xy, yaw = self._state_at(float(t))
        center = box_centers_on_ground(xy, yaw, self._size, self.ground)
        return {
            "index": self._ids,
            "center": center,
            "size": self._size,
            "yaw": yaw,
            "velocity": np.zeros((len(self._ids), 2)),
        }


@dataclass
class _Colour:
    colour: tuple


def parse_world_spec(spec: str) -> tuple[str, Optional[int], Optional[Path], Optional[str]]:
    """'synthetic[:SEED[:TOWN]]' -> ('synthetic', seed, None, town or None); anything else is a dataroot path:
    ('dataroot', None, path, None)."""
    if spec == "synthetic" or spec.startswith("synthetic:"):
        parts = spec.split(":")
        if len(parts) > 3:
            raise WorldError(f"--world {spec!r}: use synthetic, synthetic:SEED or synthetic:SEED:TOWN")
        try:
            seed = int(parts[1]) if len(parts) > 1 else 0
        except ValueError:
            raise WorldError(f"--world {spec!r}: the seed after 'synthetic:' must be an integer") from None
        if seed < 0:  # numpy's generators take no negative seeds
            raise WorldError(f"--world {spec!r}: the seed after 'synthetic:' must be 0 or more")
        town = None
        if len(parts) == 3:
            from data_tools.synthetic.towns import check_town

            try:
                town = check_town(parts[2])
            except UserError as e:
                raise WorldError(f"--world {spec!r}: {e}") from None
        return "synthetic", seed, None, town
    return "dataroot", None, Path(spec), None


def open_world(spec: str, image_size: Optional[tuple] = None) -> DriveWorld:
    """Build the DriveWorld of a world spec (module docstring); WorldError naming the problem otherwise."""
    kind, seed, root, town = parse_world_spec(spec)
    if kind == "dataroot":
        seed, size, town = _dataroot_world(root)
        image_size = image_size or size
    image_size = tuple(image_size or (400, 225))
    W, H = image_size
    if not (16 <= W <= 4000 and 16 <= H <= 4000):
        raise WorldError(f"image size {W}x{H} out of range: use e.g. 400x225")
    return _build(spec, seed, image_size, town)


def _dataroot_world(root: Path) -> tuple[int, tuple, Optional[str]]:
    if not root.is_dir():
        raise WorldError(f"--world {root}: not 'synthetic[:SEED]' and not a folder")
    versions = sorted(p for p in root.glob("v1.0-*") if (p / "map.json").is_file())
    if not versions:
        raise WorldError(f"--world {root}: no v1.0-*/map.json; not a nuScenes dataroot written by stp3 synth")
    expansions = sorted((root / "maps" / "expansion").glob("*.json"))
    if not expansions:
        raise WorldError(
            f"--world {root} has no map (maps/expansion/*.json): the closed loop needs the map for "
            "the off-road and lane events; regenerate the world with stp3 synth"
        )
    from data_tools.synthetic.truth import Tokens
    from data_tools.synthetic.world import LOCATIONS

    maps = json.loads((versions[0] / "map.json").read_text())
    exp = json.loads(expansions[0].read_text())
    loc = expansions[0].stem
    if loc not in LOCATIONS:
        raise WorldError(f"--world {root}: map location {loc!r} is not one of the synthetic world's")
    want = {m["token"] for m in maps}
    suffix = f"/map/{loc}".encode()
    seed = None
    for cand in range(MAX_SEED_SEARCH):  # SHA-1 per candidate: ~1 s for the whole range
        if hashlib.sha1(f"stp3-synth/{cand}".encode() + suffix).hexdigest()[:32] in want:
            seed = cand
            break
    if seed is None or Tokens(seed)("map", loc) not in want:
        raise WorldError(
            f"--world {root}: no seed in 0..{MAX_SEED_SEARCH - 1} matches its tokens; not a world "
            "written by stp3 synth (use --world synthetic:SEED for other seeds)"
        )
    size = _image_size(versions[0])
    town = _dataroot_town(versions[0], seed)
    # the rebuilt city must be the one on disk
    from data_tools.synthetic.towns import town_city

    city = town_city(seed, town)
    if abs(float(exp.get("canvas_edge", [0])[0]) - city.size) > 1e-6:
        raise WorldError(
            f"--world {root}: the map's canvas ({exp.get('canvas_edge')}) is not the city that seed "
            f"{seed} builds ({city.size} m); was it written by another version of stp3 synth?"
        )
    return seed, size, town


def _dataroot_town(version_dir: Path, seed: int) -> Optional[str]:
    """The named town of a dataroot's scenes (their descriptions' ``town=`` field), None for the seed's own layout
    ("seed-S" with the seed the tokens gave)."""
    from data_tools.synthetic.towns import check_town, seed_town
    from stp3.metrics.breakdown import parse_description

    scenes = json.loads((version_dir / "scene.json").read_text())
    towns = {parse_description(s.get("description")).get("town") or seed_town(seed) for s in scenes}
    if len(towns) > 1:
        raise WorldError(f"{version_dir}: scenes of several towns ({', '.join(sorted(towns))})")
    town = towns.pop() if towns else seed_town(seed)
    if town == seed_town(seed):
        return None
    try:
        return check_town(town)
    except UserError as e:
        raise WorldError(f"{version_dir}: {e}") from None


def _image_size(version_dir: Path) -> tuple:
    sd = json.loads((version_dir / "sample_data.json").read_text())
    for rec in sd:
        if rec.get("fileformat") == "jpg" and "CAM_FRONT" in rec.get("filename", ""):
            return int(rec["width"]), int(rec["height"])
    raise WorldError(f"{version_dir}: no camera sample_data to read the image size from")


def _build(spec: str, seed: int, image_size: tuple, town: Optional[str] = None) -> DriveWorld:
    from data_tools.synthetic import world as W
    from data_tools.synthetic.mapgeom import build_map, rasterize_polygons
    from data_tools.synthetic.scenes import SCENARIOS
    from data_tools.synthetic.towns import town_city

    city = town_city(seed, town)  # as writer.build_world
    m = build_map(city)  # what the renderer draws its ground from (handed to it: built once)
    n = int(round(city.size / RASTER_RES))
    drivable = rasterize_polygons(m.polygons("drivable_area"), (n, n), RASTER_RES)
    dist = cv2.distanceTransform((drivable == 0).astype(np.uint8), cv2.DIST_L2, 5) * RASTER_RES
    lane_dir = np.zeros((n, n), np.uint8)
    by_code: dict = {}
    for rec in m.lane:
        code = (1 if rec["direction"] > 0 else 2) if rec["axis"] == 0 else (3 if rec["direction"] > 0 else 4)
        by_code.setdefault(code, []).append(rec["geom"])
    for code, geoms in sorted(by_code.items()):  # lanes of one direction never overlap another's
        rasterize_polygons(geoms, (n, n), RASTER_RES, code, lane_dir)
    stop_lines, stop_headings = _stop_lines(m, lane_dir)
    b = city.buildings
    buildings = (
        np.array([x.center[:2] for x in b]).reshape(-1, 2),
        np.array([x.size[:2] / 2 for x in b]).reshape(-1, 2),
        np.array([x.yaw for x in b], dtype=np.float64),
    )
    return DriveWorld(
        spec=spec,
        seed=seed,
        image_size=tuple(int(v) for v in image_size),
        city=city,
        city_map=m,
        ego_size=(W.EGO_LENGTH, W.EGO_WIDTH, W.EGO_CENTER_AHEAD),
        lane_half_width=city.lane_width / 2,
        outside_raster=dist > OUTSIDE_TOLERANCE,
        lane_dir_raster=lane_dir,
        lane_dividers=_segments(m.polygons("lane_divider")),
        road_dividers=_segments(m.polygons("road_divider")),
        buildings=buildings,
        grades=W.world_grades(seed),
        stop_lines=stop_lines,
        stop_headings=stop_headings,
        scenarios=tuple(SCENARIOS),
    )


def _segments(lines: list) -> np.ndarray:
    """Shapely LineStrings -> (K, 2, 2) consecutive point pairs."""
    segs = [np.stack([c[:-1], c[1:]], 1) for c in (np.asarray(g.coords)[:, :2] for g in lines) if len(c) > 1]
    return np.concatenate(segs, 0) if segs else np.zeros((0, 2, 2))


def _stop_segment(geom) -> np.ndarray:
    """A stop line's geometry -> its (2, 2) segment across the lane. The map stores stop lines as thin polygons
    (as nuScenes does): their centre line along the long side; a LineString is taken as it is."""
    if geom.geom_type != "Polygon":
        return np.asarray(geom.coords)[:, :2]
    r = np.asarray(geom.minimum_rotated_rectangle.exterior.coords)[:4, :2]
    if np.linalg.norm(r[1] - r[0]) >= np.linalg.norm(r[2] - r[1]):
        return np.stack([(r[0] + r[3]) / 2, (r[1] + r[2]) / 2])
    return np.stack([(r[0] + r[1]) / 2, (r[3] + r[2]) / 2])


def _stop_lines(m, lane_dir: np.ndarray):
    """Stop lines of the map's lane graph, when it has a ``stop_line`` layer: segments (L, 2, 2) and the travel
    heading of the lane each one stops (from the lane under its midpoint, 1.5 m back along either normal)."""
    # a stop line at a traffic light is a red-light check in the leaderboard's terms, and the world simulates no
    # signal states: only stop lines of their own (stop signs) count
    recs = [r for r in getattr(m, "stop_line", None) or [] if r.get("light") is None]
    if not recs:
        return None, None
    segs, heads = [], []
    n = lane_dir.shape[0]
    for rec in recs:
        c = _stop_segment(rec["geom"])
        if "heading" in rec:
            h = float(rec["heading"])
        else:
            mid = c.mean(0)
            d = c[-1] - c[0]
            nrm = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9)
            h = None
            for p in (mid - 1.5 * nrm, mid + 1.5 * nrm):
                code = int(
                    lane_dir[
                        int(np.clip(p[1] / RASTER_RES, 0, n - 1)), int(np.clip(p[0] / RASTER_RES, 0, n - 1))
                    ]
                )
                if code:
                    v = _DIRS[code]
                    h = math.atan2(v[1], v[0])
                    break
            if h is None:
                continue
        segs.append([c[0], c[-1]])
        heads.append(h)
    return np.array(segs, float).reshape(-1, 2, 2), np.array(heads, float)


# ---------------------------------------------------------------------------------------------- routes


def write_scenes(world: DriveWorld, scenes: list, out_dir, version: str, progress=None) -> None:
    """Write ``scenes`` (data_tools.synthetic.truth.SceneTruth, driven in ``world``) as a nuScenes dataroot at
    ``out_dir`` with the synthetic writer: the world's seed, image size, town and renderer, no LiDAR sweeps."""
    from data_tools.synthetic.truth import WorldSummary
    from data_tools.synthetic.writer import write_world

    summary = WorldSummary(
        dataroot=Path(out_dir),
        version=version,
        seed=world.seed,
        image_size=world.image_size,
        lidar_sweeps=0,
        city=world.city,
        renderer=world.renderer,
        scenes=scenes,
    )
    write_world(summary, out_dir, progress=progress)


def check_route_seconds(seconds: float) -> None:
    """UserError unless ``seconds`` (of expert driving per route) is a number in 1..300."""
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and 1.0 <= seconds <= 300.0):
        raise UserError(f"route duration {seconds} s out of range: use 1..300 s")


def make_route(
    world: DriveWorld,
    index: int,
    seed: int,
    seconds: float,
    horizon: int,
    dt: float,
    command_threshold: float,
    scenario: Optional[str] = None,
) -> Route:
    """Route ``index`` of a run with ``seed``: a scene of the world's own generator (its ego drive is the expert's
    script, its agents the traffic), cycling through the world's scenarios; deterministic per (seed, index).

    ``seconds`` of expert driving after HISTORY_FRAMES keyframes; the command at arc length s is the design's rule
    applied to the route point the expert reaches ``horizon * dt`` seconds after passing s, in the route's frame at
    s (the same rule as the dataset's command, on the route instead of the driven future)."""
    from data_tools.synthetic import world as W
    from data_tools.synthetic.render import make_rig
    from data_tools.synthetic.scenes import SCENE_ATTEMPTS, make_scene

    check_route_seconds(seconds)
    scen = scenario or world.scenarios[index % len(world.scenarios)]
    name = f"route-{index:03d}"
    n_samples = HISTORY_FRAMES + int(round(seconds / W.KEYFRAME_DT)) + 1
    rng = np.random.default_rng([seed, 17, index])
    start_us = 1_533_151_603_547_590 + index * 3_600_000_000
    for attempt in range(SCENE_ATTEMPTS):
        try:
            sw = make_scene(
                world.city, rng, index, name, W.LOCATIONS[index % len(W.LOCATIONS)], n_samples, scen, start_us
            )
            break
        except RuntimeError:
            if attempt == SCENE_ATTEMPTS - 1:
                raise UserError(
                    f"route {index}: the world's {scen} scenario does not fit {seconds} s in this city; "
                    "use shorter routes (--seconds)"
                ) from None
    sw.ground = W.scene_ground(world.grades, sw.location, world.city.size)  # graded as in stp3 synth
    rig = make_rig(world.image_size, np.random.default_rng([world.seed, 3, index]))  # as writer.build_world
    return scene_route(world, sw, rig, index, name, scen, start_us, horizon, dt, command_threshold)


def scene_route(
    world: DriveWorld,
    sw,
    rig,
    index: int,
    name: str,
    scenario: str,
    start_us: int,
    horizon: int,
    dt: float,
    command_threshold: float,
) -> Route:
    """The route of a world scene ``sw`` (a synthetic.world.SceneWorld, e.g. one of ``stp3 synth``'s) with its
    sensor rig: the expert drives HISTORY_FRAMES keyframes, then the route runs to the scene's last keyframe."""
    from data_tools.synthetic import world as W

    track = sw.ego
    t0 = HISTORY_FRAMES * W.KEYFRAME_DT
    t_end = float(sw.key_times[-1])
    s0, s1 = (float(x) for x in np.interp([t0, t_end], track.times, track.s))
    full = _polyline(track.path)
    m = max(2, int(math.ceil((s1 - s0) / 1.0)) + 1)
    wp_s = np.linspace(s0, s1, m)
    wp, hd = full.at(wp_s)
    path = Polyline(wp, wp_s - s0, hd)

    def expert_track(t):
        st = track.state([float(t)])  # the path's heading is unwrapped
        xy = st["xy"][0]
        return tuple(
            float(v) for v in (xy[0], xy[1], st["yaw"][0], st["speed"][0], st["curvature"][0], st["accel"][0])
        )

    rule = _command_rule(track, full, s0, horizon * dt, command_threshold)
    actors = [_actor(a) for a in sw.agents]
    D = t_end - t0
    return Route(
        index=index,
        name=name,
        scenario=scenario,
        t0=t0,
        t_end=t_end,
        timeout=t_end + max(10.0, D),
        path=path,
        waypoints=wp,
        headings=hd,
        command_rule=rule,
        expert_track=expert_track,
        actors=actors,
        rig=rig,
        start_us=start_us,
        ground=sw.ground,
        scene=sw,
    )


def config_route(world: DriveWorld, index: int, seed: int, seconds: float, cfg) -> Route:
    """``make_route`` with the planning horizon, keyframe interval and command threshold of config ``cfg``."""
    return make_route(
        world,
        index,
        seed,
        seconds,
        int(cfg.planning.horizon),
        float(cfg.time.dt),
        float(cfg.planning.command_threshold),
    )


def _polyline(p) -> Polyline:
    return Polyline(p.xy, p.s, p.heading)


def _first_pass_times(track, s: np.ndarray) -> np.ndarray:
    """The time (s) the expert first reaches arc length s (K,) along its track (non-decreasing s: stops make
    plateaus), linear between its motion steps."""
    i = np.clip(np.searchsorted(track.s, s, side="left"), 1, len(track.s) - 1)
    s_a, s_b = track.s[i - 1], track.s[i]
    w = np.clip((s - s_a) / np.where(s_b > s_a, s_b - s_a, 1.0), 0.0, 1.0)
    return track.times[i - 1] + w * (track.times[i] - track.times[i - 1])


def _command_rule(track, full: Polyline, s0: float, lookahead_s: float, threshold: float) -> Callable:
    """s (m from the route's start) -> command: the design's rule on the point the expert reaches ``lookahead_s``
    after first passing s, as lateral offset in the route's frame at s."""

    def command(s_rel: float) -> int:
        ss = np.array([s0 + float(s_rel)])
        s_ahead = np.interp(_first_pass_times(track, ss) + lookahead_s, track.times, track.s)
        p, yaw = full.at(ss)
        q, _ = full.at(s_ahead)
        d = q - p
        y = -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]  # lateral offset in the route's frame at s
        return command_from_trajectory(float(y[0]), threshold)

    return command


def _actor(a) -> Actor:
    cat = a.kind.category
    kind = "vehicle" if cat.startswith("vehicle") else "pedestrian" if cat.startswith("human") else "static"
    if a.track is None:
        xy, yaw = np.asarray(a.static_xy, float), float(a.static_yaw)

        def script(t, xy=xy, yaw=yaw):
            t = np.atleast_1d(t)
            return np.repeat(xy[None], len(t), 0), np.full(len(t), yaw), np.zeros(len(t))

        return Actor(a.index, kind, cat, np.asarray(a.size, float), tuple(a.colour), script)
    tr = a.track
    line = _polyline(tr.path)
    t_last, s_last, v_last = float(tr.times[-1]), float(tr.s[-1]), float(tr.v_grid[-1])

    def lane_s(t, tr=tr):
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        s = np.interp(t, tr.times, tr.s)
        # past the world's time grid: on along the path at the last speed (never frozen in the road)
        return np.where(t > t_last, np.minimum(s_last + v_last * (t - t_last), line.length), s)

    def script(t):
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        xy, yaw = line.at(lane_s(t))
        speed = np.where(t > t_last, v_last, np.interp(t, tr.times, tr.v_grid))
        return xy, yaw, speed

    moving = kind == "vehicle" and not getattr(a, "parked", False)
    return Actor(
        a.index,
        kind,
        cat,
        np.asarray(a.size, float),
        tuple(a.colour),
        script,
        lane=line if moving else None,
        lane_s=lane_s if moving else None,
    )


def stopped_vehicle(
    world: DriveWorld,
    route: Route,
    gap: float,
    length: float = 4.5,
    width: float = 1.9,
    height: float = 1.6,
    actor_id: Optional[int] = None,
) -> Actor:
    """A vehicle standing on the route, ``gap`` m (along the route) ahead of the ego's front bumper at the
    takeover time; for scenario tests (a static vehicle, so never reactive)."""
    L, _, ahead = world.ego_size
    s_centre = ahead + L / 2 + gap + length / 2
    xy, yaw = route.path.at([s_centre])
    ident = actor_id if actor_id is not None else 1 + max([a.id for a in route.actors], default=0)

    def script(t, xy=xy[0], yaw=float(yaw[0])):
        t = np.atleast_1d(t)
        return np.repeat(xy[None], len(t), 0), np.full(len(t), yaw), np.zeros(len(t))

    return Actor(ident, "vehicle", "vehicle.car", np.array([length, width, height]), (200, 30, 30), script)
