"""The synthetic world's static town and the objects a scene is made of: the road grid and its warp, lane routes,
motion along paths, agents, a scene's tracks (SceneWorld) and the graded ground, as continuous functions of time.
Which scene is drawn (the ego's route for a scenario and the traffic around it) is scenes.py's business.

World frame: x east, y north, z up, metres, origin at the south-west corner of the map canvas (all coordinates
positive, like nuScenes maps). Traffic drives on the right. Everything here is truth: the writer turns it into
nuScenes tables and the renderer draws it; tests compare both against these objects.

Road geometry (per road, across it from the centre line): ``City.lanes`` lanes of ``City.lane_width`` each way,
then a parking strip (drivable; some towns have none), then a sidewalk. A one-way road (``City.one_way``) has the
same width with all its 2 x ``lanes`` lanes in its one direction. The layout (road spacing, lane counts and
widths, closed segments, one-way roads, buildings, ground tint, sun) is drawn per town by ``sample_layout``.
Intersections are squares of the road's drivable width, with a zebra crossing on each open arm lying on the
sidewalk band's extension.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

LOCATIONS = ("boston-seaport", "singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown")

EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT, EGO_CENTER_AHEAD = 4.084, 1.85, 1.56, 1.44
DT = 0.05  # motion integration step (s)
FLOAT_GAP = 0.02  # objects stand this far above the ground (m): the annotation box's bottom lies in between
KEYFRAME_DT = 0.5


# ---------------------------------------------------------------------------------------------- categories


@dataclass(frozen=True)
class Kind:
    category: str
    size_mean: tuple  # (length, width, height)
    size_jitter: tuple
    colours: tuple  # RGB palette for the body


CAR = Kind(
    "vehicle.car",
    (4.5, 1.9, 1.6),
    (0.4, 0.1, 0.15),
    (
        (200, 30, 30),
        (30, 60, 200),
        (230, 200, 20),
        (20, 160, 60),
        (160, 40, 180),
        (240, 120, 20),
        (20, 180, 190),
        (120, 70, 30),
    ),
)
TRUCK = Kind(
    "vehicle.truck", (7.0, 2.5, 3.0), (0.8, 0.1, 0.3), ((250, 250, 250), (60, 90, 140), (180, 30, 90))
)
BUS = Kind("vehicle.bus.rigid", (11.0, 2.9, 3.3), (0.8, 0.05, 0.1), ((230, 60, 40), (40, 120, 220)))
PEDESTRIAN = Kind(
    "human.pedestrian.adult",
    (0.7, 0.65, 1.75),
    (0.1, 0.1, 0.1),
    ((255, 0, 128), (0, 200, 255), (255, 160, 0), (140, 255, 0), (110, 0, 255)),
)
BARRIER = Kind("movable_object.barrier", (0.5, 2.0, 1.0), (0.0, 0.2, 0.05), ((255, 90, 0), (255, 255, 80)))
CONE = Kind("movable_object.trafficcone", (0.4, 0.4, 0.75), (0.05, 0.05, 0.1), ((255, 110, 0),))

KINDS = {k.category: k for k in (CAR, TRUCK, BUS, PEDESTRIAN, BARRIER, CONE)}


@dataclass
class Building:
    center: np.ndarray  # (2,) world frame
    size: np.ndarray  # (3,) length (along yaw), width, height
    colour: tuple
    yaw: float = 0.0


@dataclass(frozen=True)
class Warp:
    """A smooth bend of the town: the road grid is laid out straight in grid coordinates, and a grid point p goes
    to the world point p + d(p) with d = (ax b(p) sin(2 pi y / lx + px), ay b(p) sin(2 pi x / ly + py)) and the
    bump b = sin(pi x / S) sin(pi y / S), zero on the canvas' border (roads still meet the edge where they did).
    Roads become gentle curves (radius of curvature >= ~250 m for the ranges sample_layout draws) and cross at up
    to ~10 degrees off square; lengths change by a few per cent. ax = ay = 0 is the identity."""

    size: float = 330.0
    ax: float = 0.0
    ay: float = 0.0
    lx: float = 300.0
    ly: float = 300.0
    px: float = 0.0
    py: float = 0.0

    @property
    def identity(self) -> bool:
        return self.ax == 0.0 and self.ay == 0.0

    def offset(self, xy: np.ndarray) -> np.ndarray:
        """d(p): grid points (..., 2) -> displacements (..., 2)."""
        xy = np.asarray(xy, np.float64)
        x, y = xy[..., 0], xy[..., 1]
        b = np.sin(np.pi * x / self.size) * np.sin(np.pi * y / self.size)
        dx = self.ax * b * np.sin(2 * np.pi * y / self.lx + self.px)
        dy = self.ay * b * np.sin(2 * np.pi * x / self.ly + self.py)
        return np.stack([dx, dy], -1)

    def __call__(self, xy) -> np.ndarray:
        """Grid points (..., 2) -> world points (..., 2)."""
        xy = np.asarray(xy, np.float64)
        return xy if self.identity else xy + self.offset(xy)

    def inverse(self, xy) -> np.ndarray:
        """World points (..., 2) -> grid points (..., 2): fixed-point iteration (d's slope is below ~0.2, so 30
        rounds leave an error far below a millimetre)."""
        xy = np.asarray(xy, np.float64)
        if self.identity:
            return xy
        g = xy.copy()
        for _ in range(30):
            g = xy - self.offset(g)
        return g

    def heading(self, xy, yaw) -> np.ndarray:
        """World heading (...,) of grid heading ``yaw`` (...,) at grid points xy (..., 2): the direction the
        warp's Jacobian turns it to."""
        xy, yaw = np.asarray(xy, np.float64), np.asarray(yaw, np.float64)
        if self.identity:
            return yaw
        e = 1e-3
        step = np.stack([np.cos(yaw), np.sin(yaw)], -1) * e
        d = self(xy + step) - self(xy - step)
        # unwrap against the grid heading, so that a heading sequence stays continuous
        return yaw + np.remainder(np.arctan2(d[..., 1], d[..., 0]) - yaw + np.pi, 2 * np.pi) - np.pi


# the ranges make_city draws a town's layout from (nuScenes' cities: Boston's 3.0-3.7 m lanes and one to three
# lanes per direction, Singapore's wider kerbs); blocks are long enough that two stop lines leave >= 30 m of lane
LAYOUT_RANGES = {
    "roads": (4, 6),  # roads per axis
    "block": (50.0, 90.0),  # m between neighbouring parallel roads
    "extent": (300.0, 420.0),  # m from the canvas edge to the far canvas edge along each axis
    "lanes": (1, 3),  # per direction
    "lane_width": (3.0, 3.7),
    "parking": (2.0, 2.6),  # when a town has parking strips
    "sidewalk": (2.8, 4.2),
    "closed": (0, 3),  # road segments between two intersections closed (each makes two T-junctions)
    "bend": (0.0, 6.0),  # m, the warp's amplitude per axis (a third of the towns stay straight)
    "bend_wavelength": (220.0, 420.0),  # m
    # whole roads carrying traffic one way (none in a share 1 - ONE_WAY_SHARE of the towns; fewer than drawn where
    # the directed network would not stay strongly connected)
    "one_way": (0, 2),
}
ONE_WAY_SHARE = 0.5  # share of the towns with one-way roads


@dataclass
class City:
    """A town: north-south roads at x = ``xs``, east-west roads at y = ``ys`` (irregular spacing), every road with
    ``lanes`` lanes per direction of ``lane_width``, then a ``parking`` strip (0 = none) and a ``sidewalk``; road
    segments between two intersections listed in ``closed`` are not built (the intersections at their ends become
    T-junctions). Roads listed in ``one_way`` carry traffic in one direction only, along their whole length: the
    same width as a two-way road, with its 2 x ``lanes`` lanes all in that direction (lane dividers between all of
    them, no road divider), parking strips on both kerbs. Roads run to the edge of the square canvas of side
    ``size``. Intersections are rectangles of the crossing roads' drivable width with a zebra crossing on each open
    arm.

    A road is (axis, index): axis 0 the east-west road y = ys[index], axis 1 the north-south road x = xs[index];
    ``one_way`` holds ((axis, index), direction) pairs, direction +1 (east / north) or -1 (west / south).

    Node (i, j) is the intersection of road x = xs[i] and road y = ys[j]; directions d = 0..3 are E, N, W, S. All of
    this is in grid coordinates; ``warp`` bends them into world coordinates (curved roads, skewed crossings), and
    everything the world hands out (paths, poses, map geometry, buildings) is in world coordinates."""

    xs: tuple = (45.0, 105.0, 165.0, 225.0, 285.0)
    ys: tuple = (45.0, 105.0, 165.0, 225.0, 285.0)
    size: float = 330.0
    lanes: int = 2
    lane_width: float = 3.5
    parking: float = 2.5
    sidewalk: float = 3.5
    closed: frozenset = frozenset()  # of sorted ((i, j), (i2, j2)) node pairs
    one_way: frozenset = frozenset()  # of ((axis, index), direction) pairs
    town: str = ""  # a named town (towns.py), or "seed-S" for the layout world seed S draws
    building_skip: float = 0.25  # share of building lots left empty
    building_height: tuple = (6.0, 22.0)
    grass_tint: tuple = (0, 0, 0)  # RGB added to the grass colour
    sun: tuple = (0.35, -0.45, 0.82)  # direction towards the sun (world frame), for the buildings' shading
    warp: Warp | None = None  # the bend from grid to world coordinates (None: straight roads)
    buildings: list = field(default_factory=list)

    @property
    def bend(self) -> Warp:
        """The town's warp (grid -> world), the identity for a straight town."""
        return self.warp if self.warp is not None else Warp(self.size)

    @property
    def half_width(self) -> float:
        """Drivable half width of a road (lanes + parking strip), m."""
        return self.lanes * self.lane_width + self.parking

    @property
    def crosswalk(self) -> float:
        """Width of a zebra crossing along the road: the sidewalk band's extension."""
        return self.sidewalk

    @property
    def stop_line(self) -> float:
        """Distance of an intersection's stop lines (the lanes' ends) from its centre."""
        return self.half_width + self.crosswalk

    @property
    def offsets(self) -> np.ndarray:
        """(lanes,) lane centre distances right of a two-way road's centre line, inner lane first."""
        return (np.arange(self.lanes) + 0.5) * self.lane_width

    def way(self, axis: int, index: int) -> int:
        """The traffic direction along its axis of road (axis, index): +1 / -1 on a one-way road, 0 on a two-way
        one."""
        for road, direction in self.one_way:
            if road == (axis, index):
                return int(direction)
        return 0

    @staticmethod
    def road(i: int, j: int, d: int) -> tuple:
        """The road (axis, index) through node (i, j) along direction d."""
        return (0, j) if d % 2 == 0 else (1, i)

    def allows(self, i: int, j: int, d: int) -> bool:
        """Whether traffic may head in direction d on the road through node (i, j)."""
        w = self.way(*self.road(i, j, d))
        return w == 0 or w == (1 if d in (0, 1) else -1)

    def lane_offsets(self, axis: int, index: int) -> np.ndarray:
        """Lane centre distances right of road (axis, index)'s centre line, looking along its traffic, from left to
        right: ``offsets`` (lanes,) on a two-way road; on a one-way road (2 lanes,), their mirror images left of
        the centre line first."""
        if self.way(axis, index) == 0:
            return self.offsets
        return np.concatenate([-self.offsets[::-1], self.offsets])

    @property
    def ego_offset(self) -> float:
        """The outer (kerb-side) lane, where the ego drives."""
        return float(self.offsets[-1])

    @property
    def inner_offset(self) -> float:
        return float(self.offsets[0])

    def turn_radius(self, offset: float, turn: str, offset_out: float | None = None) -> float:
        """Radius (m) of the lane connector turning ``turn`` ("L" / "R") from the lane at ``offset`` into the lane at
        ``offset_out`` (default: the same offset; offsets right of each road's centre line looking along its
        traffic, negative on a one-way road's left half): the map's connectors and the world's routes drive the
        same arcs. The arc must end before the corner the two lane lines meet at, which lies stop_line - offset
        (right turn; + for a left one) from the exit's stop line and stop_line - offset_out from the approach's."""
        if turn == "R":
            room = self.stop_line - offset
            if offset_out is not None:
                room = min(room, self.stop_line - offset_out)
            return float(min(room - 0.3, max(5.5, room - 1.75)))
        # a left turn sweeps the wider corner: half its room, at least 7 m where the room allows
        room = self.stop_line + offset
        if offset_out is not None:
            room = min(room, self.stop_line + offset_out)
        return float(max(0.5 * room, min(room - 0.5, 7.0)))

    @property
    def road_coords(self) -> tuple:
        """(xs, ys): x of the north-south roads, y of the east-west roads."""
        return np.asarray(self.xs, np.float64), np.asarray(self.ys, np.float64)

    @property
    def shape(self) -> tuple:
        return len(self.xs), len(self.ys)

    def intersection(self, i: int, j: int) -> np.ndarray:
        return np.array([self.xs[i], self.ys[j]], dtype=np.float64)

    def inside(self, i: int, j: int) -> bool:
        return 0 <= i < len(self.xs) and 0 <= j < len(self.ys)

    def linked(self, i: int, j: int, d: int) -> bool:
        """Whether a built road segment joins node (i, j) to its neighbour in direction d (both inside)."""
        ni, nj = i + int(DIRS[d][0]), j + int(DIRS[d][1])
        if not (self.inside(i, j) and self.inside(ni, nj)):
            return False
        return _edge((i, j), (ni, nj)) not in self.closed

    def arm_open(self, i: int, j: int, d: int) -> bool:
        """Whether node (i, j) has a road leaving it in direction d: a segment to a neighbour, or a stub to the
        canvas edge from a node on the grid's border."""
        ni, nj = i + int(DIRS[d][0]), j + int(DIRS[d][1])
        return self.linked(i, j, d) or (self.inside(i, j) and not self.inside(ni, nj))

    def leads(self, i: int, j: int, d: int) -> bool:
        """Whether a vehicle may drive from node (i, j) in direction d to the neighbouring node (a built segment
        whose traffic goes that way)."""
        return self.linked(i, j, d) and self.allows(i, j, d)

    def exit_open(self, i: int, j: int, d: int) -> bool:
        """Whether a vehicle may leave node (i, j) in direction d: along a built segment or a stub to the edge
        whose traffic goes that way."""
        return self.arm_open(i, j, d) and self.allows(i, j, d)

    def entry_open(self, i: int, j: int, d: int) -> bool:
        """Whether traffic comes into node (i, j) along its arm d (heading the opposite way)."""
        return self.arm_open(i, j, d) and self.allows(i, j, (d + 2) % 4)

    def next_stop(self, i: int, j: int, d: int) -> float:
        """The coordinate (along d's axis) of the next node from (i, j) in direction d, or the canvas edge."""
        ni, nj = i + int(DIRS[d][0]), j + int(DIRS[d][1])
        if self.inside(ni, nj):
            return float(self.xs[ni] if d % 2 == 0 else self.ys[nj])
        return float(self.size if d in (0, 1) else 0.0)

    def built_at(self, axis: int, road: int, along: float) -> bool:
        """Whether road ``road`` (axis 0: the east-west road y = ys[road]; 1: the north-south road x = xs[road]) is
        built at coordinate ``along`` on the canvas (not on a closed segment)."""
        cross = np.asarray(self.xs if axis == 0 else self.ys)
        k = int(np.searchsorted(cross, along)) - 1
        if k < 0 or k >= len(cross) - 1:
            return 0.0 <= along <= self.size  # a stub to the canvas edge
        node = (k, road) if axis == 0 else (road, k)
        return self.linked(*node, 0 if axis == 0 else 1)

    def open_run(self, i: int, j: int, axis: int) -> tuple:
        """(lo, hi): the stretch of the road through node (i, j) along ``axis`` (0 = x, 1 = y) that is built without
        a break, from the last closed segment (or the canvas edge) on one side to the next on the other."""
        ends = []
        for d in (2, 0) if axis == 0 else (3, 1):
            a, b = i, j
            while self.linked(a, b, d):
                a, b = a + int(DIRS[d][0]), b + int(DIRS[d][1])
            if self.arm_open(a, b, d):  # a stub to the edge
                ends.append(self.next_stop(a, b, d))
            else:
                ends.append(float(self.xs[a] if axis == 0 else self.ys[b]))
        return ends[0], ends[1]


def _edge(a: tuple, b: tuple) -> tuple:
    return tuple(sorted((tuple(a), tuple(b))))


def _connected(city: City) -> bool:
    """Whether every node reaches every other over built segments (the lane graph is then connected: every
    segment has lanes both ways)."""
    nx, ny = city.shape
    seen, todo = {(0, 0)}, [(0, 0)]
    while todo:
        i, j = todo.pop()
        for d in range(4):
            if city.linked(i, j, d):
                n = (i + int(DIRS[d][0]), j + int(DIRS[d][1]))
                if n not in seen:
                    seen.add(n)
                    todo.append(n)
    return len(seen) == nx * ny


def _strongly_connected(city: City) -> bool:
    """Whether the directed road network takes a vehicle (straight on or turning at the nodes, never back) from
    everywhere to everywhere, apart from the canvas edge. A state is a node left in a direction (a leg: a built
    segment driven one way, or an exit to the edge); with the world beyond the edge as one more state (exits lead
    there, entries lead from there), every state reaches every other; every node reaches every other along the
    legs (no node that cannot be left or entered but at the edge); and the legs out of and into every inner node
    (one not on the grid's border) are one strongly connected set without the world beyond the edge (no part of
    the town reached only from the edge; two-way towns have such legs only at border nodes next to a closed
    segment)."""
    nx, ny = city.shape
    outside = None

    def after(i, j, d):  # the states open to a vehicle that arrived at node (i, j) heading d
        return [(i, j, e) for e in (d, (d + 1) % 4, (d + 3) % 4) if city.exit_open(i, j, e)]

    succ: dict = {outside: []}
    for i in range(nx):
        for j in range(ny):
            for d in range(4):
                ni, nj = i + int(DIRS[d][0]), j + int(DIRS[d][1])
                if city.exit_open(i, j, d):
                    succ[(i, j, d)] = after(ni, nj, d) if city.linked(i, j, d) else [outside]
                if city.entry_open(i, j, d) and not city.inside(ni, nj):  # an entry from the edge along arm d
                    succ[outside] += after(i, j, (d + 2) % 4)
    pred: dict = {s: [] for s in succ}
    for s, nxt in succ.items():
        for t in nxt:
            pred[t].append(s)

    def reach(start, step, skip=()):
        seen, todo = {start}, [start]
        while todo:
            for t in step[todo.pop()]:
                if t not in seen and t not in skip:
                    seen.add(t)
                    todo.append(t)
        return seen

    if len(reach(outside, succ)) != len(succ) or len(reach(outside, pred)) != len(succ):
        return False
    # every node reaches every other along the legs (none is left only to the edge or entered only from it)
    hops: dict = {(i, j): [] for i in range(nx) for j in range(ny)}
    back: dict = {(i, j): [] for i in range(nx) for j in range(ny)}
    for i, j, d in succ.keys() - {outside}:
        if city.linked(i, j, d):
            hops[(i, j)].append((i + int(DIRS[d][0]), j + int(DIRS[d][1])))
            back[hops[(i, j)][-1]].append((i, j))
    if len(reach((0, 0), hops)) != nx * ny or len(reach((0, 0), back)) != nx * ny:
        return False
    inner = [(i, j) for i in range(1, nx - 1) for j in range(1, ny - 1)]
    if not inner:
        return True
    into: dict = {}  # node -> the legs arriving there
    for leg in succ:
        if leg is not outside and city.linked(*leg):
            into.setdefault((leg[0] + int(DIRS[leg[2]][0]), leg[1] + int(DIRS[leg[2]][1])), []).append(leg)
    for d in range(4):  # the strongly connected set of one of the first inner node's legs must hold them all
        if (*inner[0], d) not in succ:
            continue
        core = reach((*inner[0], d), succ, {outside}) & reach((*inner[0], d), pred, {outside})
        if all(
            any((i, j, e) in core for e in range(4)) and any(leg in core for leg in into.get((i, j), []))
            for i, j in inner
        ):
            return True
    return False


def _draw_one_way(city: City, rng: np.random.Generator) -> frozenset:
    """One-way roads for ``city`` (its ``one_way`` field) drawn from LAYOUT_RANGES and ONE_WAY_SHARE: whole roads,
    each kept only where the directed network stays strongly connected (``_strongly_connected``)."""
    if rng.random() >= ONE_WAY_SHARE:
        return frozenset()
    lo, hi = LAYOUT_RANGES["one_way"]
    want = int(rng.integers(max(lo, 1), hi + 1))
    nx, ny = city.shape
    roads = [(0, j) for j in range(ny)] + [(1, i) for i in range(nx)]
    chosen: dict = {}
    for k in rng.permutation(len(roads)):
        if len(chosen) >= want:
            break
        direction = 1 if rng.random() < 0.5 else -1
        trial = {**chosen, roads[int(k)]: direction}
        if _strongly_connected(
            City(**{**city.__dict__, "one_way": frozenset(trial.items()), "buildings": []})
        ):
            chosen = trial
    return frozenset(chosen.items())


def _road_positions(rng: np.random.Generator, n: int, block_lo: float, block_hi: float, extent: tuple):
    """n road coordinates with irregular spacing, the first ~45-60 m from the canvas edge, and the axis' extent
    (first road's margin + blocks + last margin) inside ``extent``; None when the draw does not fit."""
    blocks = rng.uniform(block_lo, block_hi, n - 1)
    m0, m1 = rng.uniform(45.0, 60.0, 2)
    total = m0 + blocks.sum() + m1
    if not (extent[0] <= total <= extent[1]):
        return None
    return m0 + np.concatenate([[0.0], np.cumsum(blocks)]), total


def sample_layout(rng: np.random.Generator, one_way: bool = True) -> City:
    """A town's road network drawn from LAYOUT_RANGES (no buildings yet); without ``one_way``, no one-way roads.
    The one-way roads come from a stream of their own (``rng.spawn``), so every other draw from ``rng``, here and
    in make_city, is what it is without them."""
    R = LAYOUT_RANGES
    lanes = int(rng.integers(R["lanes"][0], R["lanes"][1] + 1))
    lane_width = round(float(rng.uniform(*R["lane_width"])), 2)
    # one-lane streets always have a parking strip (room for the cut-in scenario's car pulling out)
    parking = round(float(rng.uniform(*R["parking"])), 2) if lanes == 1 or rng.random() < 0.7 else 0.0
    sidewalk = round(float(rng.uniform(*R["sidewalk"])), 2)
    stop = lanes * lane_width + parking + sidewalk
    block_lo = max(R["block"][0], 2 * stop + 30.0)
    for _ in range(1000):
        nx, ny = (int(v) for v in rng.integers(R["roads"][0], R["roads"][1] + 1, 2))
        ax = _road_positions(rng, nx, block_lo, R["block"][1], R["extent"])
        ay = _road_positions(rng, ny, block_lo, R["block"][1], R["extent"])
        if ax is not None and ay is not None:
            break
    else:
        raise RuntimeError("no road layout fits the extent range")
    size = round(max(ax[1], ay[1]), 2)
    city = City(
        xs=tuple(round(float(v), 2) for v in ax[0]),
        ys=tuple(round(float(v), 2) for v in ay[0]),
        size=size,
        lanes=lanes,
        lane_width=lane_width,
        parking=parking,
        sidewalk=sidewalk,
    )
    # closed segments: interior edges whose two nodes keep three arms each and the network stays connected
    edges = [((i, j), (i + 1, j)) for i in range(nx - 1) for j in range(ny)] + [
        ((i, j), (i, j + 1)) for i in range(nx) for j in range(ny - 1)
    ]
    want = int(rng.integers(R["closed"][0], R["closed"][1] + 1))
    closed: set = set()
    for k in rng.permutation(len(edges)):
        if len(closed) >= want:
            break
        e = _edge(*edges[k])
        trial = City(**{**city.__dict__, "closed": frozenset(closed | {e}), "buildings": []})
        arms = [sum(trial.arm_open(*node, d) for d in range(4)) for node in e]
        if min(arms) >= 3 and _connected(trial):
            closed.add(e)
    city.closed = frozenset(closed)
    if one_way:
        city.one_way = _draw_one_way(city, rng.spawn(1)[0])
    city.building_skip = float(rng.uniform(0.1, 0.5))
    lo = float(rng.uniform(4.0, 9.0))
    city.building_height = (lo, lo + float(rng.uniform(8.0, 30.0)))
    city.grass_tint = tuple(int(v) for v in rng.integers(-20, 21, 3))
    az, el = float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(0.5, 1.2))
    city.sun = (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))
    if rng.random() < 2 / 3:
        ax, ay = (round(float(v), 2) for v in rng.uniform(*R["bend"], 2))
        lx, ly = (round(float(v), 1) for v in rng.uniform(*R["bend_wavelength"], 2))
        px, py = (round(float(v), 3) for v in rng.uniform(-math.pi, math.pi, 2))
        city.warp = Warp(size, ax, ay, lx, ly, px, py)
    return city


def make_city(rng: np.random.Generator, layout: City | None = None, one_way: bool = True) -> City:
    """A town with a few buildings per block (static, not annotated: scenery for the cameras and LiDAR): the road
    network ``layout`` (default: drawn from ``rng`` by sample_layout, with one-way roads unless ``one_way`` is
    False), buildings drawn from ``rng``."""
    city = sample_layout(rng, one_way) if layout is None else City(**{**layout.__dict__, "buildings": []})
    xs, ys = city.road_coords
    edge = city.half_width + city.sidewalk + 2.0  # set back from the sidewalk
    lots = []
    for c in (xs, ys):
        lots.append(
            list(zip(np.concatenate([[edge], c + edge]), np.concatenate([c - edge, [city.size - edge]])))
        )
    for bx0, bx1 in lots[0]:
        for by0, by1 in lots[1]:
            # 2 x 2 buildings per block, with gaps so that streets are not canyons
            xg = np.linspace(bx0, bx1, 3)
            yg = np.linspace(by0, by1, 3)
            for a in range(2):
                for b in range(2):
                    if rng.random() < city.building_skip:
                        continue
                    w = (xg[a + 1] - xg[a]) * rng.uniform(0.55, 0.85)
                    d = (yg[b + 1] - yg[b]) * rng.uniform(0.55, 0.85)
                    cx = 0.5 * (xg[a] + xg[a + 1])
                    cy = 0.5 * (yg[b] + yg[b + 1])
                    g = int(rng.integers(120, 215))
                    tint = rng.integers(-25, 26, size=3)
                    col = tuple(int(np.clip(g + t, 0, 255)) for t in tint)
                    h = rng.uniform(*city.building_height)
                    c = np.array([cx, cy])
                    yaw = float(city.bend.heading(c, 0.0))  # the block's bend turns the building with it
                    city.buildings.append(Building(city.bend(c), np.array([w, d, h]), col, yaw))
    return city


# ---------------------------------------------------------------------------------------------- paths


class Path:
    """A planar curve sampled every ~0.2 m: positions (M, 2), cumulative arc length s (M,), heading (M,)."""

    def __init__(self, points: np.ndarray):
        pts = np.asarray(points, dtype=np.float64)
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])
        self.xy = pts[keep]
        d = np.diff(self.xy, axis=0)
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(d, axis=1))])
        head = np.arctan2(d[:, 1], d[:, 0])
        self.heading = np.unwrap(np.concatenate([head, head[-1:]]))
        # curvature per sample, used for speed limits and CAN bus steering
        dh = np.gradient(self.heading, self.s) if len(self.s) > 2 else np.zeros_like(self.s)
        self.curvature = dh

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Arc length s (T,) -> xy (T, 2), yaw (T,), curvature (T,); clamped to the path's ends."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        yaw = np.interp(s, self.s, self.heading)
        k = np.interp(s, self.s, self.curvature)
        return np.stack([x, y], -1), yaw, k


def fillet_polyline(corners: list, radii: list, step: float = 0.2) -> np.ndarray:
    """Polyline through ``corners`` (K, 2) with each interior corner replaced by a tangent arc of ``radii[k-1]``."""
    corners = [np.asarray(c, dtype=np.float64) for c in corners]
    out = [corners[0][None]]
    cur = corners[0]
    for k in range(1, len(corners) - 1):
        a, b, c = corners[k - 1], corners[k], corners[k + 1]
        d0 = (b - a) / np.linalg.norm(b - a)
        d1 = (c - b) / np.linalg.norm(c - b)
        turn = math.atan2(d0[0] * d1[1] - d0[1] * d1[0], float(d0 @ d1))
        R = radii[k - 1]
        tlen = R * math.tan(abs(turn) / 2)
        p0 = b - d0 * tlen
        out.append(segment_points(cur, p0, step))
        normal = np.array([-d0[1], d0[0]]) * np.sign(turn)  # towards the arc centre
        centre = p0 + normal * R
        a0 = math.atan2(p0[1] - centre[1], p0[0] - centre[0])
        n = max(2, int(abs(turn) * R / step) + 1)
        ang = a0 + np.linspace(0, turn, n)
        out.append(np.stack([centre[0] + R * np.cos(ang), centre[1] + R * np.sin(ang)], -1))
        cur = b + d1 * tlen
    out.append(segment_points(cur, corners[-1], step))
    return np.concatenate(out, 0)


def segment_points(a: np.ndarray, b: np.ndarray, step: float) -> np.ndarray:
    """Points (n, 2) from a to b, both included, at most ``step`` apart (at least two)."""
    n = max(2, int(np.linalg.norm(b - a) / step) + 1)
    return a[None] + (b - a)[None] * np.linspace(0, 1, n)[:, None]


DIRS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])  # E, N, W, S as grid steps


def lane_route(
    city: City,
    start: tuple,
    heading_dir: int,
    turns: list,
    offset: float,
    lead_in: float = 0.0,
    one_way_side: int = 1,
) -> tuple[Path, list]:
    """A lane-following path through the town.

    start = (i, j) intersection the vehicle leaves, heading_dir in 0..3 (E, N, W, S), turns = list of
    "S"/"L"/"R" decisions at the following intersections, offset = lane centre distance right of the road
    centre line (on one-way roads: right of it for ``one_way_side`` 1, left of it for -1, in the lanes of its
    left half); the turns have the map's lane connectors' radii (City.turn_radius). ``lead_in`` metres of the
    previous leg are prepended. Returns the path and the list of (i, j, decision) actually taken (a decision onto
    a closed segment, against a one-way road or off the grid is replaced by one that stays on built roads in
    their direction; the route ends on a stub to the canvas edge only when nothing else is left). RuntimeError
    when the start leaves on no road in its direction.
    """
    i, j = start
    d = heading_dir
    if not city.exit_open(i, j, d):
        raise RuntimeError(f"no road leaves node {start} heading {d}")
    nodes = [(i, j, d)]
    taken = []
    for t in turns:
        if not city.linked(i, j, d):
            break  # a stub to the edge: the last leg
        i, j = i + int(DIRS[d][0]), j + int(DIRS[d][1])
        options = {"S": d, "L": (d + 1) % 4, "R": (d + 3) % 4}
        order = [t] + [o for o in "SLR" if o != t]
        choice = next((o for o in order if city.leads(i, j, options[o])), None)
        if choice is None:
            choice = next((o for o in order if city.exit_open(i, j, options[o])), None)
        if choice is None:
            raise RuntimeError(f"node {(i, j)} is a dead end")
        taken.append((i, j, choice, d, options[choice]))
        d = options[choice]
        nodes.append((i, j, d))

    def lane(i, j, d):  # the path's offset on the road through node (i, j) along d
        return offset * one_way_side if city.way(*city.road(i, j, d)) else offset

    # one more leg to the next intersection (or the canvas edge) so the path does not end inside a turn
    corners = []
    radii = []
    first = city.intersection(*start)
    dvec = DIRS[heading_dir].astype(np.float64)
    right = np.array([dvec[1], -dvec[0]])
    corners.append(first - dvec * lead_in + right * lane(*start, heading_dir))
    for ii, jj, choice, d_in, d_out in taken:
        if choice == "S":
            continue
        c = city.intersection(ii, jj)
        dprev = DIRS[d_in].astype(np.float64)
        dnext = DIRS[d_out].astype(np.float64)
        rin = np.array([dprev[1], -dprev[0]])
        rout = np.array([dnext[1], -dnext[0]])
        o_in, o_out = lane(ii, jj, d_in), lane(ii, jj, d_out)
        # the lane lines before and after the turn meet at the corner: c + rin*o + dprev*a = c + rout*o' + dnext*b
        if o_in == o_out:
            ab = np.linalg.solve(np.stack([dprev, -dnext], 1), (rout - rin) * o_in)
            radii.append(city.turn_radius(o_in, choice))
        else:
            ab = np.linalg.solve(np.stack([dprev, -dnext], 1), rout * o_out - rin * o_in)
            radii.append(city.turn_radius(o_in, choice, o_out))
        corners.append(c + rin * o_in + dprev * ab[0])
    last_i, last_j, last_d = nodes[-1]
    dl = DIRS[last_d].astype(np.float64)
    rl = np.array([dl[1], -dl[0]])
    end = city.intersection(last_i, last_j) + rl * lane(last_i, last_j, last_d)
    end[last_d % 2] = city.next_stop(last_i, last_j, last_d)
    end = np.clip(end, 1.0, city.size - 1.0)
    corners.append(end)
    return Path(city.bend(fillet_polyline(corners, radii))), [t[:3] for t in taken]


def edge_start(city: City, d: int, rng: np.random.Generator) -> tuple:
    """A node on the grid's border from which a road leads inwards in direction d (an inner road where one is
    built and goes that way: the roads on the border run along the canvas' margin). RuntimeError when no road
    does (all of them one-way the other way or closed there)."""
    nx, ny = city.shape
    n_across = ny if d % 2 == 0 else nx
    ks = [k for k in range(1, n_across - 1)] or [0]
    node = {0: lambda k: (0, k), 1: lambda k: (k, 0), 2: lambda k: (nx - 1, k), 3: lambda k: (k, ny - 1)}[d]
    good = [k for k in ks if city.leads(*node(k), d)] or [
        k for k in range(n_across) if city.leads(*node(k), d)
    ]
    if not good:
        raise RuntimeError(f"no road leads inwards heading {d}")
    return node(int(rng.choice(good)))


def turn_site(city: City, rng: np.random.Generator, turn: str, tries: int = 200) -> tuple:
    """(start node, heading d, turn node) for a route that leaves ``start`` heading d, reaches the neighbouring
    node and turns ``turn`` ("S" / "L" / "R") there onto a built segment, both legs in their roads' direction.
    RuntimeError when none is found."""
    nx, ny = city.shape
    for _ in range(tries):
        i, j = int(rng.integers(nx)), int(rng.integers(ny))
        d = int(rng.integers(4))
        if not city.leads(i, j, d):
            continue
        ni, nj = i + int(DIRS[d][0]), j + int(DIRS[d][1])
        nd = {"S": d, "L": (d + 1) % 4, "R": (d + 3) % 4}[turn]
        if city.leads(ni, nj, nd):
            return (i, j), d, (ni, nj)
    raise RuntimeError(f"no intersection for a {turn} turn")


# ---------------------------------------------------------------------------------------------- motion


@dataclass
class Track:
    """Motion along a path: arc length sampled on the time grid ``times`` (s)."""

    path: Path
    times: np.ndarray  # (T,)
    s: np.ndarray  # (T,)

    def __post_init__(self):
        self.v_grid = np.gradient(self.s, self.times)
        self.a_grid = np.gradient(self.v_grid, self.times)

    def state(self, t) -> dict:
        """t (K,) seconds -> dict xy (K, 2), yaw (K,), speed (K,), accel (K,), curvature (K,)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        s = np.interp(t, self.times, self.s)
        xy, yaw, k = self.path.at(s)
        return {
            "xy": xy,
            "yaw": yaw,
            "speed": np.interp(t, self.times, self.v_grid),
            "accel": np.interp(t, self.times, self.a_grid),
            "curvature": k,
        }


def speed_profile(
    path: Path,
    times: np.ndarray,
    target: np.ndarray,
    s0: float,
    v0: float,
    a_acc: float = 1.5,
    a_dec: float = 2.5,
    a_lat: float = 2.0,
) -> np.ndarray:
    """Integrate speed along ``path`` on the time grid (T,) towards ``target`` (T,) m/s, limited by
    acceleration and by curvature ahead (v <= sqrt(a_lat / |k|), braking in time). Returns s (T,)."""
    ds = 0.25
    sg = np.arange(0.0, path.length + ds, ds)
    _, _, k = path.at(sg)
    vlim = np.sqrt(a_lat / np.maximum(np.abs(k), 1e-4))
    # braking envelope: limits are reachable with deceleration a_dec (backward recursion along s)
    for m in range(len(sg) - 2, -1, -1):
        vlim[m] = min(vlim[m], math.sqrt(vlim[m + 1] ** 2 + 2 * a_dec * ds))
    s = np.empty_like(times)
    s[0] = s0
    v = v0
    for n in range(1, len(times)):
        dt = times[n] - times[n - 1]
        lim = float(np.interp(s[n - 1], sg, vlim))
        goal = min(target[n - 1], lim)
        v = min(v + a_acc * dt, goal) if goal >= v else max(v - a_dec * dt, goal)
        v = max(v, 0.0)
        s[n] = s[n - 1] + v * dt
    return s


# ---------------------------------------------------------------------------------------------- agents


@dataclass
class Agent:
    """One annotated object. size = (length, width, height); ``track`` None for static objects."""

    index: int  # 1-based id in the id buffers
    kind: Kind
    size: np.ndarray
    colour: tuple
    track: Track | None = None
    static_xy: np.ndarray | None = None
    static_yaw: float = 0.0
    parked: bool = False

    def state(self, t) -> dict:
        """t (K,) -> xy (K, 2), yaw (K,), speed (K,) (speed 0 for static objects)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if self.track is None:
            return {
                "xy": np.repeat(self.static_xy[None], len(t), 0),
                "yaw": np.full(len(t), self.static_yaw),
                "speed": np.zeros(len(t)),
            }
        st = self.track.state(t)
        return {"xy": st["xy"], "yaw": st["yaw"], "speed": st["speed"]}

    def velocity(self, t) -> np.ndarray:
        """(K, 2) world-frame velocity."""
        st = self.state(t)
        return st["speed"][:, None] * np.stack([np.cos(st["yaw"]), np.sin(st["yaw"])], -1)

    def attribute(self, t: float) -> str:
        speed = float(self.state([t])["speed"][0])
        if self.kind is PEDESTRIAN:
            return "pedestrian.moving" if speed > 0.2 else "pedestrian.standing"
        if self.kind.category.startswith("vehicle"):
            if self.parked:
                return "vehicle.parked"
            return "vehicle.moving" if speed > 0.3 else "vehicle.stopped"
        return ""


def rect_overlap(c1, yaw1, half1, c2, yaw2, half2, margin: float) -> np.ndarray:
    """Separating-axis test of oriented rectangles over time: c (T, 2), yaw (T,), half (2,) -> (T,) bool."""
    axes = []
    for yaw in (yaw1, yaw2):
        axes.append(np.stack([np.cos(yaw), np.sin(yaw)], -1))
        axes.append(np.stack([-np.sin(yaw), np.cos(yaw)], -1))
    d = c2 - c1
    overlap = np.ones(len(d), dtype=bool)
    u1, v1, u2, v2 = axes
    for ax in axes:
        r1 = half1[0] * np.abs(np.sum(u1 * ax, -1)) + half1[1] * np.abs(np.sum(v1 * ax, -1))
        r2 = half2[0] * np.abs(np.sum(u2 * ax, -1)) + half2[1] * np.abs(np.sum(v2 * ax, -1))
        overlap &= np.abs(np.sum(d * ax, -1)) <= r1 + r2 + margin
    return overlap


# ---------------------------------------------------------------------------------------------- scenes


@dataclass
class SceneWorld:
    """One scene: the ego's track, the agents, keyframe times (s, relative) and absolute start (us)."""

    index: int
    name: str
    location: str
    scenario: str
    ego: Track
    agents: list
    key_times: np.ndarray  # (K,) seconds from scene start
    start_us: int
    decisions: list  # (i, j, "S"/"L"/"R") of the ego route
    event_time: float | None = None  # event scenarios: s from scene start when the hazard begins
    ground: tuple = (0.0, 0.0, 0.0)  # the road grade of the scene's location: z = gx x + gy y + z0 (Ground)
    _grid: tuple | None = field(default=None, repr=False)

    def ego_state(self, t) -> dict:
        return self.ego.state(t)

    def ground_z(self, xy) -> np.ndarray:
        """Ground height (...,) at world points xy (..., 2)."""
        return plane_z(self.ground, xy)

    def ego_pose(self, t: float) -> np.ndarray:
        """4x4 rear-axle ego -> world at time t (s): on the graded ground (z = ground height, z axis = ground
        normal, x axis = the heading projected onto the ground), so roll and pitch follow the grade."""
        st = self.ego.state([t])
        return ground_pose(st["xy"][0], float(st["yaw"][0]), self.ground)

    def timestamp(self, t: float) -> int:
        """Absolute microseconds of scene time t (s)."""
        return int(self.start_us + round(t * 1e6))

    def _agent_grid(self):
        """Agent states on the motion time grid, stacked: (A, T) x, y, yaw (unwrapped), speed; cached."""
        if getattr(self, "_grid", None) is None:
            times = self.ego.times
            sts = [a.state(times) for a in self.agents]
            self._grid = (
                times,
                np.array([s["xy"][:, 0] for s in sts]).reshape(-1, len(times)),
                np.array([s["xy"][:, 1] for s in sts]).reshape(-1, len(times)),
                np.array([np.unwrap(s["yaw"]) for s in sts]).reshape(-1, len(times)),
                np.array([s["speed"] for s in sts]).reshape(-1, len(times)),
            )
        return self._grid

    def boxes(self, t: float) -> dict:
        """All agents at time t (s, inside the motion grid): index (A,), center (A, 3) (z = half height),
        size (A, 3) as (l, w, h), yaw (A,), velocity (A, 2) world frame. Linear in time between grid steps
        of DT = 0.05 s (the renderer and the annotations both use this, so they agree exactly)."""
        times, X, Y, YAW, V = self._agent_grid()
        k = int(np.clip(np.searchsorted(times, t) - 1, 0, len(times) - 2))
        w = float(np.clip((t - times[k]) / (times[k + 1] - times[k]), 0.0, 1.0))

        def lerp(G):
            return G[:, k] * (1 - w) + G[:, k + 1] * w

        size = np.array([a.size for a in self.agents]).reshape(-1, 3)
        yaw = lerp(YAW)
        speed = lerp(V)
        xy = np.stack([lerp(X), lerp(Y)], 1)
        center = box_centers_on_ground(xy, yaw, size, self.ground)
        return {
            "index": np.array([a.index for a in self.agents], dtype=int),
            "center": center,
            "size": size,
            "yaw": yaw,
            "velocity": speed[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1),
        }


def box_centers_on_ground(
    xy: np.ndarray, yaw: np.ndarray, size: np.ndarray, ground=(0.0, 0.0, 0.0)
) -> np.ndarray:
    """Centres (A, 3) of upright boxes (footprint centres xy (A, 2), yaw (A,), size (A, 3) = l, w, h) standing on
    the plane z = gx x + gy y + z0: the bottom just above the highest corner of the footprint."""
    xy, yaw, size = np.asarray(xy, float).reshape(-1, 2), np.asarray(yaw, float), np.asarray(size, float)
    if not len(xy):
        return np.zeros((0, 3))
    c, s_ = np.cos(yaw), np.sin(yaw)
    corners = xy[:, None] + np.stack(
        [
            np.outer(c * size[:, 0] / 2, [1, 1, -1, -1]) - np.outer(s_ * size[:, 1] / 2, [1, -1, -1, 1]),
            np.outer(s_ * size[:, 0] / 2, [1, 1, -1, -1]) + np.outer(c * size[:, 1] / 2, [1, -1, -1, 1]),
        ],
        -1,
    )
    bottom = plane_z(ground, corners).max(1) + FLOAT_GAP
    return np.concatenate([xy, (bottom + size[:, 2] / 2)[:, None]], 1)


def plane_z(ground, xy) -> np.ndarray:
    """Height (...,) of the ground plane (gx, gy, z0), z = gx x + gy y + z0, at world points xy (..., 2)."""
    gx, gy, z0 = ground
    xy = np.asarray(xy, np.float64)
    return gx * xy[..., 0] + gy * xy[..., 1] + z0


def world_grades(seed: int) -> dict:
    """The road grades of the world ``stp3 synth --seed seed`` writes (location -> (gx, gy))."""
    return ground_grades(np.random.default_rng([seed, 4]))


def scene_ground(grades: dict | None, location: str, city_size: float) -> tuple:
    """The ground plane (gx, gy, z0) of a scene at ``location``: its location's grade, the canvas centre at z = 0."""
    gx, gy = (grades or {}).get(location, (0.0, 0.0))
    return (gx, gy, -(gx + gy) * city_size / 2)


def ground_grades(rng: np.random.Generator) -> dict:
    """Per location a gentle road grade: 1-3 % uphill in a random direction -> (gx, gy) slopes."""
    out = {}
    for loc in LOCATIONS:
        g, a = rng.uniform(0.01, 0.03), rng.uniform(-math.pi, math.pi)
        out[loc] = (float(g * math.cos(a)), float(g * math.sin(a)))
    return out


def ground_pose(xy, yaw: float, ground=(0.0, 0.0, 0.0)) -> np.ndarray:
    """4x4 of a frame standing on the ground plane z = gx x + gy y + z0 at xy, heading ``yaw`` (world, seen from
    above): z axis = the plane's normal, x axis = the heading direction lying in the plane."""
    gx, gy, _ = ground
    n = np.array([-gx, -gy, 1.0])
    n /= np.linalg.norm(n)
    h = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    h[2] = gx * h[0] + gy * h[1]  # climb along the heading: the heading vector lies in the plane
    x = h / np.linalg.norm(h)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, np.cross(n, x), n
    T[:3, 3] = [xy[0], xy[1], plane_z(ground, xy)]
    return T


def planar_pose(xy, yaw: float, z: float = 0.0) -> np.ndarray:
    """(x, y), yaw -> 4x4 with rotation about z."""
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3], T[1, 3], T[2, 3] = xy[0], xy[1], z
    return T
