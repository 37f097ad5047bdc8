"""The city's HD map as shapely geometry per nuScenes map-expansion layer, and its ground-material raster.

Both the map expansion JSON (writer.py) and the ground texture the cameras see (render.py) come from these
geometries, so that map layers and images agree by construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Polygon, box
from shapely.ops import unary_union

from .world import DIRS, City, fillet_polyline

# ground materials (raster values)
GRASS, SIDEWALK_MAT, ROAD, PARKING_MAT, CROSSING, MARKING_WHITE, MARKING_YELLOW = range(7)
MATERIAL_COLOURS = np.array(
    [
        (86, 125, 60),  # grass
        (175, 172, 165),  # sidewalk concrete
        (82, 82, 86),  # asphalt
        (96, 94, 92),  # parking strip
        (235, 235, 230),  # crossing paint
        (240, 240, 240),  # white lane marking
        (235, 190, 40),  # yellow centre line
    ],
    dtype=np.float32,
)
MATERIAL_INTENSITY = np.array([6, 20, 10, 12, 70, 80, 60], dtype=np.float32)  # LiDAR reflectance per material


@dataclass
class CityMap:
    """Geometry per layer. Polygons: list of dicts with "geom" (shapely Polygon) and extra fields; lines: "geom"
    (LineString)."""

    size: float
    lane_width: float = 3.5
    drivable_area: list = field(default_factory=list)
    road_segment: list = field(default_factory=list)
    lane: list = field(default_factory=list)
    ped_crossing: list = field(default_factory=list)
    walkway: list = field(default_factory=list)
    road_divider: list = field(default_factory=list)
    lane_divider: list = field(default_factory=list)
    parking: list = field(
        default_factory=list
    )  # parking strips (drivable, not lanes): the carpark_area layer
    lane_connector: list = field(default_factory=list)  # "geom", "pieces" (arcline), "from_lane", "to_lane"
    road_block: list = field(default_factory=list)  # the lanes of one direction of a road segment
    stop_line: list = field(default_factory=list)  # "geom", "lanes", "crossing" (ped_crossing index), "light"
    traffic_light: list = field(default_factory=list)  # "geom" (LineString), "pose" (x, y, yaw)

    grid: "CityMap | None" = None  # the same map in grid coordinates, when this one is bent
    warp: object = None  # world.Warp of a bent map

    def polygons(self, layer: str) -> list:
        """Shapely geometries of a layer (polygon or line layers)."""
        return [r["geom"] for r in getattr(self, layer)]


def build_map(city: City) -> CityMap:
    """The town's map in world coordinates: the grid map (``grid_map``) bent by the town's warp. The result keeps
    the grid map as ``.grid`` (the ground texture is drawn from it) and the warp as ``.warp``."""
    m = grid_map(city)
    if city.bend.identity:
        return m
    return _warp_map(m, city.bend)


def grid_map(city: City) -> CityMap:
    """The town's map layers in grid coordinates (straight roads): roads as segments between intersections (closed segments left out), lanes per
    direction ending at the stop lines, parking strips, dividers, zebra crossings on each open arm, sidewalks round
    every block, and the lane graph (connectors, stop lines, traffic lights)."""
    xs, ys = city.road_coords
    S = city.size
    hw = city.half_width
    lw = city.lane_width
    nx, ny = city.shape
    m = CityMap(size=S, lane_width=lw)
    # road segments between intersections (and the stubs to the canvas edge), per orientation: axis 0 = along x
    spans = []  # (axis, road index, centre, a, b)
    for axis, roads, cross in ((1, xs, ys), (0, ys, xs)):
        stops = np.concatenate([[0.0], np.repeat(cross, 2) + np.tile([-hw, hw], len(cross)), [S]]).reshape(
            -1, 2
        )
        for r, cc in enumerate(roads):
            for k, (a, b) in enumerate(stops):
                if 0 < k < len(cross):  # between node k-1 and node k of this road
                    node = (r, k - 1) if axis == 1 else (k - 1, r)
                    if not city.linked(*node, 1 if axis == 1 else 0):
                        continue
                spans.append((axis, r, float(cc), float(a), float(b)))
    for axis, road, cc, a, b in spans:
        geom = box(cc - hw, a, cc + hw, b) if axis == 1 else box(a, cc - hw, b, cc + hw)
        m.road_segment.append(
            {
                "geom": geom,
                "is_intersection": False,
                "axis": axis,
                "centre": cc,
                "span": (a, b),
                "one_way": city.way(axis, road),  # its traffic's direction along the axis, 0: both ways
            }
        )
    first_node = len(m.road_segment)
    for x in xs:  # node (i, j) is intersection first_node + i * ny + j
        for y in ys:
            m.road_segment.append({"geom": box(x - hw, y - hw, x + hw, y + hw), "is_intersection": True})
    drivable = unary_union([r["geom"] for r in m.road_segment])
    geoms = list(drivable.geoms) if isinstance(drivable, MultiPolygon) else [drivable]
    m.drivable_area = [{"geom": g} for g in geoms]
    # lanes (ending at the stop lines, stop_line from an intersection's centre: the zebra crossing and the
    # intersection belong to the lane connectors), road blocks, dividers and parking strips of each segment
    for seg_id, seg in enumerate(m.road_segment):
        if seg["is_intersection"]:
            continue
        a, b = seg["span"]
        a2 = a + city.crosswalk if a > 0 else a
        b2 = b - city.crosswalk if b < S else b
        cc = seg["centre"]
        one_way = seg["one_way"]
        if one_way:  # one road block: all the lanes go one way
            block = len(m.road_block)
            lo, hi = cc - city.lanes * lw, cc + city.lanes * lw
            m.road_block.append(_road_block(seg_id, seg["axis"], one_way, a2, b2, lo, hi))
        for side in (-1, 1):
            # right-hand traffic: heading +x keeps y below the centre; heading +y keeps x above it
            direction = (1 if side < 0 else -1) if seg["axis"] == 0 else (1 if side > 0 else -1)
            # a one-way road's lanes on the side that would carry the other direction go its way too, left of
            # its centre line looking along the traffic
            left = bool(one_way) and direction != one_way
            direction = one_way or direction
            if not one_way:
                block = len(m.road_block)
            for k in range(city.lanes):
                lo, hi = sorted((cc + side * k * lw, cc + side * (k + 1) * lw))
                g = box(a2, lo, b2, hi) if seg["axis"] == 0 else box(lo, a2, hi, b2)
                mid = cc + side * (k + 0.5) * lw
                u0, u1 = (a2, b2) if direction > 0 else (b2, a2)
                start, end = ((u0, mid), (u1, mid)) if seg["axis"] == 0 else ((mid, u0), (mid, u1))
                yaw = math.atan2(end[1] - start[1], end[0] - start[0])
                m.lane.append(
                    {
                        "geom": g,
                        "segment": seg_id,
                        "direction": direction,
                        "axis": seg["axis"],
                        "start": start,
                        "end": end,
                        "yaw": yaw,
                        "end_yaw": yaw,
                        # the centre line as arcline pieces (one straight; a bent map's are arcs)
                        "pieces": [("S", (*start, yaw), abs(u1 - u0), None)],
                        # right of the road's centre line looking along the lane (City.lane_offsets)
                        "offset": -(k + 0.5) * lw if left else (k + 0.5) * lw,
                        "block": block,
                    }
                )
            if not one_way:
                lo, hi = sorted((cc, cc + side * city.lanes * lw))
                m.road_block.append(_road_block(seg_id, seg["axis"], direction, a2, b2, lo, hi))
            if city.parking > 0:
                lo, hi = sorted((cc + side * city.lanes * lw, cc + side * hw))
                m.parking.append(
                    {
                        "geom": box(a, lo, b, hi) if seg["axis"] == 0 else box(lo, a, hi, b),
                        "yaw": (0.0 if direction > 0 else math.pi)
                        if seg["axis"] == 0
                        else (math.pi / 2 if direction > 0 else -math.pi / 2),
                        "block": block,
                    }
                )
            for k in range(1, city.lanes):
                off = cc + side * k * lw
                pts = [(a, off), (b, off)] if seg["axis"] == 0 else [(off, a), (off, b)]
                m.lane_divider.append({"geom": LineString(pts), "segment": seg_id})
        pts = [(a, cc), (b, cc)] if seg["axis"] == 0 else [(cc, a), (cc, b)]
        # a one-way road has lanes of one direction on both sides of its centre line: a lane divider there
        (m.lane_divider if one_way else m.road_divider).append({"geom": LineString(pts), "segment": seg_id})
    # zebra crossings on the open arms of every intersection, on the sidewalk band's extension
    cw = city.crosswalk
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            inter = first_node + i * ny + j
            arms = (
                box(x + hw, y - hw, x + hw + cw, y + hw),  # E
                box(x - hw, y + hw, x + hw, y + hw + cw),  # N
                box(x - hw - cw, y - hw, x - hw, y + hw),  # W
                box(x - hw, y - hw - cw, x + hw, y - hw),  # S
            )
            for d, g in enumerate(arms):
                if city.arm_open(i, j, d):
                    m.ped_crossing.append({"geom": g, "segment": inter, "node": (i, j)})
    # sidewalks: a ring of sidewalk width inside every block (outer blocks included)
    blocks = box(0, 0, S, S).difference(drivable)
    for blk in blocks.geoms if isinstance(blocks, MultiPolygon) else [blocks]:
        ring = blk.difference(blk.buffer(-city.sidewalk, join_style=2))
        for g in ring.geoms if isinstance(ring, MultiPolygon) else [ring]:
            if isinstance(g, Polygon) and g.area > 1.0:
                m.walkway.append({"geom": g})
    _lane_graph(m, city)
    return m


def _road_block(seg_id: int, axis: int, direction: int, a2: float, b2: float, lo: float, hi: float) -> dict:
    """The road block of a segment's lanes of one direction: along ``axis`` from a2 to b2 (the lanes' ends),
    across it from lo to hi."""
    return {
        "geom": box(a2, lo, b2, hi) if axis == 0 else box(lo, a2, hi, b2),
        "segment": seg_id,
        "axis": axis,
        "direction": direction,
        "span": (a2, b2) if direction > 0 else (b2, a2),
        # the block's two edges across the road (where its lanes start and end)
        "edges": [
            [(u, lo), (u, hi)] if axis == 0 else [(lo, u), (hi, u)]
            for u in ((a2, b2) if direction > 0 else (b2, a2))
        ],
    }


def _arc_pieces(entry, d_in, d_out, corner, R) -> list:
    """A connector's centre line as arcline pieces: (kind, start (x, y, yaw), length, radius) with kind "S"
    (straight), "L" or "R" (quarter circle of radius R around the ``corner`` of the two lane lines)."""
    yaw_in, yaw_out = math.atan2(d_in[1], d_in[0]), math.atan2(d_out[1], d_out[0])
    if corner is None:
        return [("S", (entry[0], entry[1], yaw_in), None, None)]
    p0 = corner - d_in * R
    p1 = corner + d_out * R
    turn = "L" if d_in[0] * d_out[1] - d_in[1] * d_out[0] > 0 else "R"
    pieces = []
    if np.linalg.norm(p0 - entry) > 1e-6:
        pieces.append(("S", (entry[0], entry[1], yaw_in), float(np.linalg.norm(p0 - entry)), None))
    pieces.append((turn, (p0[0], p0[1], yaw_in), R * math.pi / 2, R))
    pieces.append(("S", (p1[0], p1[1], yaw_out), None, None))  # length filled in by the caller
    return pieces


def _exit_offsets(offset: float, same_kind: bool, one_way: bool) -> list:
    """The offsets of the exit lanes a connector joins the approach lane at ``offset`` to: the same offset between
    roads of one kind (two-way or one-way); from a two-way road into a one-way one also its mirror image, from a
    one-way road into a two-way one the two-way lane on the same side of the centre line as one of them."""
    if same_kind:
        return [offset]
    return [abs(offset)] if one_way else [offset, -offset]


def _lane_graph(m: CityMap, city: City) -> None:
    """Lane connectors through every intersection (from each incoming lane straight on, left and right into the
    outgoing lane of the same offset), stop lines across each approach, and a traffic light per approach.

    One-way roads: no approach comes in against their direction and no connector leaves into one against it.
    Between a two-way and a one-way road a turn also joins each lane to the lane of the mirrored offset on the
    other side of the one-way road's centre line (two-way lane o into one-way lanes o and -o, one-way lanes o and
    -o into two-way lane o), so that every lane of both is entered and left; the world's routes on either half of
    a one-way road (world.lane_route's one_way_side) drive these connectors."""
    key = lambda p: (round(float(p[0]), 3), round(float(p[1]), 3))  # noqa: E731
    ends = {key(r["end"]): k for k, r in enumerate(m.lane)}
    starts = {key(r["start"]): k for k, r in enumerate(m.lane)}
    crossings = {
        (r["node"], r["geom"].centroid.x, r["geom"].centroid.y): k for k, r in enumerate(m.ped_crossing)
    }
    xs, ys = city.road_coords
    stop, lw, hw = city.stop_line, city.lane_width, city.half_width
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            c = np.array([x, y])
            for d in range(4):
                if not city.entry_open(i, j, (d + 2) % 4):
                    continue  # no road comes in from that side (or its traffic goes the other way)
                d_in = DIRS[d].astype(np.float64)
                r_in = np.array([d_in[1], -d_in[0]])
                one_way = bool(city.way(*city.road(i, j, d)))
                offsets = [float(o) for o in city.lane_offsets(*city.road(i, j, d))]
                approach = [ends[key(c - d_in * stop + r_in * o)] for o in offsets]
                exits = {t: (d + k) % 4 for t, k in (("S", 0), ("L", 1), ("R", 3))}
                same = {t: bool(city.way(*city.road(i, j, e))) == one_way for t, e in exits.items()}

                # each lane straight on and both turns into the lane of the same offset; besides, left into the
                # next lane out and right into the next lane in (so that the lanes of a road are one network);
                # only onto open arms in their roads' direction
                moves = [
                    (o, t, o2) for o in offsets for t in "SLR" for o2 in _exit_offsets(o, same[t], one_way)
                ]
                moves += [(o, "L", o2) for o, o2 in zip(offsets[:-1], offsets[1:]) if same["L"]]
                moves += [(o2, "R", o) for o, o2 in zip(offsets[:-1], offsets[1:]) if same["R"]]
                for o, turn, o2 in moves:
                    d2 = exits[turn]
                    if not city.exit_open(i, j, d2):
                        continue
                    entry = c - d_in * stop + r_in * o
                    k_in = ends[key(entry)]
                    d_out = DIRS[d2].astype(np.float64)
                    r_out = np.array([d_out[1], -d_out[0]])
                    exit_ = c + d_out * stop + r_out * o2
                    corner, R = None, None
                    if turn != "S":
                        # the lane lines meet at the corner: entry + d_in a = exit - d_out b
                        ab = np.linalg.solve(np.stack([d_in, d_out], 1), exit_ - entry)
                        corner = entry + d_in * ab[0]
                        R = city.turn_radius(o, turn) if o2 == o else city.turn_radius(o, turn, o2)
                        assert ab[0] >= R - 1e-9 and ab[1] >= R - 1e-9, (
                            "turn radius does not fit the intersection"
                        )
                        line = fillet_polyline([entry, corner, exit_], [R], 0.2)
                    else:
                        line = np.stack([entry, exit_])
                    pieces = _arc_pieces(entry, d_in, d_out, corner, R)
                    last = pieces[-1]
                    pieces[-1] = (
                        last[0],
                        last[1],
                        float(np.linalg.norm(exit_ - np.array(last[1][:2]))),
                        None,
                    )
                    pieces = [p for p in pieces if p[2] > 1e-6]
                    geom = LineString(line).buffer(lw / 2, cap_style="flat")
                    m.lane_connector.append(
                        {
                            "geom": geom,
                            "pieces": pieces,
                            "line": line,
                            "from_lane": k_in,
                            "to_lane": starts[key(exit_)],
                            "turn": turn,
                            "node": (i, j),
                        }
                    )
                # stop line: 0.3 m across the incoming lanes, just before the zebra crossing
                a = c - d_in * stop
                if one_way:  # the lanes span the road's width
                    a = a - r_in * city.lanes * lw
                    q = [
                        a,
                        a - d_in * 0.3,
                        a - d_in * 0.3 + r_in * 2 * city.lanes * lw,
                        a + r_in * 2 * city.lanes * lw,
                    ]
                else:
                    q = [
                        a,
                        a - d_in * 0.3,
                        a - d_in * 0.3 + r_in * city.lanes * lw,
                        a + r_in * city.lanes * lw,
                    ]
                zebra = c - d_in * (hw + city.crosswalk / 2)
                cross = next(
                    k
                    for (node, cx, cy), k in crossings.items()
                    if node == (i, j) and abs(cx - zebra[0]) + abs(cy - zebra[1]) < 1e-6
                )
                # the signal head stands at the far right corner of the intersection, facing the approach
                pole = c + d_in * hw + r_in * (hw + 0.5)
                m.traffic_light.append(
                    {
                        "geom": LineString([pole, pole + r_in * 0.6]),
                        "pose": (float(pole[0]), float(pole[1]), math.atan2(-d_in[1], -d_in[0])),
                        "block": m.lane[approach[0]]["block"],
                    }
                )
                m.stop_line.append(
                    {
                        "geom": Polygon(q),
                        "lanes": approach,
                        "crossing": cross,
                        "light": len(m.traffic_light) - 1,
                        "block": m.lane[approach[0]]["block"],
                    }
                )


def _warp_geom(geom, warp, step: float = 1.0):
    """A shapely geometry bent by ``warp`` (densified to ``step`` m first, so that straight edges follow the bend)."""
    return shapely.transform(shapely.segmentize(geom, step), lambda xy: warp(xy))


def _sample_pieces(pieces: list, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Arcline pieces (kind, start (x, y, yaw), length, radius) sampled every at most ``step`` m along each piece
    (each piece's own ends included, so no interval spans two pieces): points (N, 2) and exact tangents (N,),
    consecutive pieces' shared point once."""
    pts, tan = [], []
    for kind, (x, y, yaw), length, radius in pieces:
        u = np.linspace(0.0, length, max(1, int(math.ceil(length / step))) + 1)
        if kind == "S":
            p = np.stack([x + u * math.cos(yaw), y + u * math.sin(yaw)], -1)
            t = np.full(len(u), yaw)
        else:
            sgn = 1.0 if kind == "L" else -1.0
            cx, cy = x - sgn * radius * math.sin(yaw), y + sgn * radius * math.cos(yaw)
            t = yaw + sgn * u / radius
            p = np.stack([cx + sgn * radius * np.sin(t), cy - sgn * radius * np.cos(t)], -1)
        first = 1 if pts else 0
        pts.append(p[first:])
        tan.append(t[first:])
    return np.concatenate(pts), np.concatenate(tan)


def bent_pieces(pieces: list, warp, step: float) -> tuple[list, np.ndarray, np.ndarray]:
    """Grid arcline pieces (kind, start (x, y, yaw), length, radius) bent by ``warp``, as world arcline pieces: per
    sample interval of at most ``step`` m (never spanning two grid pieces), the circular arc (or straight) that
    leaves its sample with the bent line's heading there and ends on the next sample. Returns the pieces, the bent
    samples (M, 2) and their world headings (M,)."""
    g, tangents = _sample_pieces(pieces, step)
    w = warp(g)
    h = warp.heading(g, tangents)
    c = np.diff(w, axis=0)
    chord = np.hypot(c[:, 0], c[:, 1])
    delta = np.remainder(np.arctan2(c[:, 1], c[:, 0]) - h[:-1] + np.pi, 2 * np.pi) - np.pi
    with np.errstate(divide="ignore"):
        radius = chord / (2 * np.abs(np.sin(delta)))
    out = []
    for k in np.nonzero(chord > 1e-9)[0]:
        start = (float(w[k, 0]), float(w[k, 1]), float(h[k]))
        if abs(delta[k]) < 1e-7:
            out.append(("S", start, float(chord[k]), None))
        else:
            R = float(radius[k])
            out.append(("L" if delta[k] > 0 else "R", start, R * 2 * abs(float(delta[k])), R))
    return out, w, h


def _warp_map(g: CityMap, warp) -> CityMap:
    """The grid map ``g`` in world coordinates: every geometry bent, lane and connector centre lines as arcline
    pieces along the bent lines, poses and orientations turned with the bend."""
    m = CityMap(size=g.size, lane_width=g.lane_width, grid=g, warp=warp)
    for layer in ("drivable_area", "road_segment", "ped_crossing", "walkway", "road_divider", "lane_divider"):
        setattr(m, layer, [{**r, "geom": _warp_geom(r["geom"], warp)} for r in getattr(g, layer)])
    m.stop_line = [{**r, "geom": _warp_geom(r["geom"], warp, 0.2)} for r in g.stop_line]
    for r in g.lane:
        pieces, w, h = bent_pieces(r["pieces"], warp, 2.0)
        m.lane.append(
            {
                **r,
                "geom": _warp_geom(r["geom"], warp),
                "start": tuple(w[0]),
                "end": tuple(w[-1]),
                "yaw": float(h[0]),
                "end_yaw": float(h[-1]),
                "pieces": pieces,
            }
        )
    for r in g.lane_connector:
        pieces, w, _ = bent_pieces(r["pieces"], warp, 2.0 if r["turn"] == "S" else 0.5)  # turns: short pieces
        m.lane_connector.append({**r, "geom": _warp_geom(r["geom"], warp, 0.5), "pieces": pieces, "line": w})
    for r in g.road_block:
        edges = [warp(np.asarray(e, np.float64)) for e in r["edges"]]
        m.road_block.append({**r, "geom": _warp_geom(r["geom"], warp), "edges": edges})
    for r in g.parking:
        c = np.array(r["geom"].centroid.coords[0])
        m.parking.append({**r, "geom": _warp_geom(r["geom"], warp), "yaw": float(warp.heading(c, r["yaw"]))})
    for r in g.traffic_light:
        x, y, yaw = r["pose"]
        p = warp(np.array([x, y]))
        m.traffic_light.append(
            {
                **r,
                "geom": _warp_geom(r["geom"], warp, 0.2),
                "pose": (float(p[0]), float(p[1]), float(warp.heading(np.array([x, y]), yaw))),
            }
        )
    return m


def warp_raster(grid_raster: np.ndarray, warp, res: float) -> np.ndarray:
    """A (rows=y, cols=x) raster drawn in grid coordinates, resampled onto world coordinates (nearest cell: the
    raster holds material codes). The inverse warp is solved on a ~2 m lattice and interpolated (it is smooth)."""
    n0, n1 = grid_raster.shape
    m0, m1 = max(2, int(math.ceil(n0 * res / 2.0))), max(2, int(math.ceil(n1 * res / 2.0)))
    c0, c1 = n0 * res / m0, n1 * res / m1  # lattice spacing (m) per axis: m nodes span the n pixels exactly
    # node k at world (k + 0.5) c: cv2.resize to n pixels then puts pixel j's centre, (j + 0.5) res, on it
    X, Y = np.meshgrid((np.arange(m1) + 0.5) * c1, (np.arange(m0) + 0.5) * c0)
    G = warp.inverse(np.stack([X, Y], -1)).astype(np.float32)
    gx = cv2.resize(np.ascontiguousarray(G[..., 0]), (n1, n0), interpolation=cv2.INTER_LINEAR)
    gy = cv2.resize(np.ascontiguousarray(G[..., 1]), (n1, n0), interpolation=cv2.INTER_LINEAR)
    return cv2.remap(
        grid_raster, gx / res - 0.5, gy / res - 0.5, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE
    )


def _poly_px(geom: Polygon, res: float) -> list:
    """Shapely polygon -> list of int32 pixel rings (exterior first), (col=x/res, row=y/res)."""
    rings = [geom.exterior] + list(geom.interiors)
    # shift=4 sub-pixel coordinates; -0.5 moves pixel centres to integer coordinates for cv2
    return [np.round((np.asarray(r.coords)[:, :2] / res - 0.5) * 16).astype(np.int32) for r in rings]


def rasterize_polygons(
    geoms: list, shape: tuple, res: float, value: int = 1, out: np.ndarray = None
) -> np.ndarray:
    """Fill polygons (holes kept empty: cv2.fillPoly's even-odd rule over a polygon's rings) into a
    (rows=y, cols=x) raster of ``shape`` at ``res`` m/px; pixel (r, c) is filled when its centre
    ((c + 0.5) res, (r + 0.5) res) lies inside."""
    out = np.zeros(shape, np.uint8) if out is None else out
    mask = np.zeros(shape, np.uint8)
    for g in geoms:
        cv2.fillPoly(mask, _poly_px(g, res), 1, lineType=cv2.LINE_8, shift=4)
    out[mask > 0] = value
    return out


def material_raster(m: CityMap, res: float = 0.1) -> np.ndarray:
    """(rows=y, cols=x) uint8 ground materials at ``res`` m per pixel; row r covers y in [r res, (r+1) res). A bent
    map's materials are drawn on its grid map (straight markings, zebra bars) and resampled through the warp."""
    if m.grid is not None:
        return warp_raster(material_raster(m.grid, res), m.warp, res)
    n = int(round(m.size / res))
    mat = np.full((n, n), GRASS, np.uint8)
    rasterize_polygons(m.polygons("walkway"), mat.shape, res, SIDEWALK_MAT, mat)
    rasterize_polygons(m.polygons("drivable_area"), mat.shape, res, ROAD, mat)
    rasterize_polygons(m.polygons("parking"), mat.shape, res, PARKING_MAT, mat)
    # zebra bars parallel to the traffic, 0.5 m wide with 0.5 m gaps, across the crossing band
    bars = []
    for rec in m.ped_crossing:
        x0, y0, x1, y1 = rec["geom"].bounds
        across_x = (x1 - x0) > (y1 - y0)  # the long side spans the road
        lo, hi = (x0, x1) if across_x else (y0, y1)
        for a in np.arange(lo + 0.25, hi - 0.25, 1.0):
            g = box(a, y0 + 0.2, a + 0.5, y1 - 0.2) if across_x else box(x0 + 0.2, a, x1 - 0.2, a + 0.5)
            bars.append(g)
    rasterize_polygons(bars, mat.shape, res, CROSSING, mat)
    # dashed white lane dividers (3 m painted, 6 m gap), 0.15 m wide
    for g in m.polygons("lane_divider"):
        (xa, ya), (xb, yb) = np.asarray(g.coords)
        L = float(np.hypot(xb - xa, yb - ya))
        for s0 in np.arange(1.0, L - 1.0, 9.0):
            s1 = min(s0 + 3.0, L - 1.0)
            p0 = np.array([xa, ya]) + (np.array([xb, yb]) - [xa, ya]) * s0 / L
            p1 = np.array([xa, ya]) + (np.array([xb, yb]) - [xa, ya]) * s1 / L
            _thick_line(mat, p0, p1, 0.15, res, MARKING_WHITE)
    # double solid yellow centre lines
    for g in m.polygons("road_divider"):
        (xa, ya), (xb, yb) = np.asarray(g.coords)
        d = np.array([xb - xa, yb - ya]) / np.hypot(xb - xa, yb - ya)
        nrm = np.array([-d[1], d[0]])
        for off in (-0.15, 0.15):
            _thick_line(
                mat, np.array([xa, ya]) + nrm * off, np.array([xb, yb]) + nrm * off, 0.12, res, MARKING_YELLOW
            )
    return mat


def _thick_line(mat: np.ndarray, p0, p1, width: float, res: float, value: int) -> None:
    d = np.asarray(p1) - p0
    d = d / max(np.linalg.norm(d), 1e-9)
    nrm = np.array([-d[1], d[0]]) * width / 2
    quad = np.array([p0 - nrm, p1 - nrm, p1 + nrm, p0 + nrm]) / res - 0.5
    cv2.fillConvexPoly(mat, np.round(quad * 16).astype(np.int32), int(value), lineType=cv2.LINE_8, shift=4)


def ground_texture(mat: np.ndarray, seed: int, grass_tint=(0, 0, 0)) -> np.ndarray:
    """(rows, cols, 3) uint8 RGB ground colours from materials (the grass shifted by the town's ``grass_tint``),
    with deterministic low-contrast noise so that surfaces have texture."""
    rng = np.random.default_rng(seed)
    n0, n1 = mat.shape
    # fine grain: a blurred 256 x 256 tile repeated; coarse blotches: noise at 1/16 resolution, upsampled
    tile = np.pad(rng.standard_normal((256, 256)).astype(np.float32), 8, mode="wrap")
    tile = cv2.GaussianBlur(tile, (0, 0), 1.0)[
        8:-8, 8:-8
    ]  # blurred with wrap-around so tiles join seamlessly
    fine = np.tile(tile, (n0 // 256 + 1, n1 // 256 + 1))[:n0, :n1]
    coarse = cv2.GaussianBlur(
        rng.standard_normal((n0 // 16 + 1, n1 // 16 + 1)).astype(np.float32), (0, 0), 1.0
    )
    coarse = cv2.resize(coarse, (n1, n0), interpolation=cv2.INTER_LINEAR)
    noise = fine * 5.0 + coarse * 18.0
    amp = np.array([1.6, 0.6, 0.7, 0.7, 0.3, 0.2, 0.3], np.float32)

    def lut(values):  # cv2.LUT: a 256-entry table lookup, ~10x faster than np.take on 10M pixels
        table = np.zeros(256, np.float32)
        table[: len(values)] = values
        return cv2.LUT(mat, table)

    na = cv2.multiply(noise, lut(amp))
    colours = MATERIAL_COLOURS.copy()
    colours[GRASS] += np.asarray(grass_tint, np.float32)
    chans = [cv2.add(lut(colours[:, c]), na) for c in range(3)]
    return cv2.convertScaleAbs(cv2.max(cv2.merge(chans), 0.0))  # saturating float -> uint8
