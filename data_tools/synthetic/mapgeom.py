"""The city's HD map as shapely geometry per nuScenes map-expansion layer, and its ground-material raster.

Both the map expansion JSON (writer.py) and the ground texture the cameras see (render.py) come from these
geometries, so that map layers and images agree by construction.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from shapely.geometry import LineString, MultiPolygon, Polygon, box
from shapely.ops import unary_union

from .world import CROSSWALK, HALF_WIDTH, LANE_WIDTH, N_LANES, PARKING, SIDEWALK, City

# ground materials (raster values)
GRASS, SIDEWALK_MAT, ROAD, PARKING_MAT, CROSSING, MARKING_WHITE, MARKING_YELLOW = range(7)
MATERIAL_COLOURS = np.array([
    (86, 125, 60),  # grass
    (175, 172, 165),  # sidewalk concrete
    (82, 82, 86),  # asphalt
    (96, 94, 92),  # parking strip
    (235, 235, 230),  # crossing paint
    (240, 240, 240),  # white lane marking
    (235, 190, 40),  # yellow centre line
], dtype=np.float32)
MATERIAL_INTENSITY = np.array([6, 20, 10, 12, 70, 80, 60], dtype=np.float32)  # LiDAR reflectance per material


@dataclass
class CityMap:
    """Geometry per layer. Polygons: list of dicts with "geom" (shapely Polygon) and extra fields; lines: "geom"
    (LineString)."""

    size: float
    drivable_area: list = field(default_factory=list)
    road_segment: list = field(default_factory=list)
    lane: list = field(default_factory=list)
    ped_crossing: list = field(default_factory=list)
    walkway: list = field(default_factory=list)
    road_divider: list = field(default_factory=list)
    lane_divider: list = field(default_factory=list)
    parking: list = field(default_factory=list)  # parking strips (drivable, not lanes); not a nuScenes layer

    def polygons(self, layer: str) -> list:
        """Shapely geometries of a layer (polygon or line layers)."""
        return [r["geom"] for r in getattr(self, layer)]


def build_map(city: City) -> CityMap:
    c = city.road_coords
    S = city.size
    hw = HALF_WIDTH
    m = CityMap(size=S)
    roads = [box(x - hw, 0, x + hw, S) for x in c] + [box(0, y - hw, S, y + hw) for y in c]
    drivable = unary_union(roads)
    geoms = list(drivable.geoms) if isinstance(drivable, MultiPolygon) else [drivable]
    m.drivable_area = [{"geom": g} for g in geoms]
    # road segments between intersections (and the stubs to the canvas edge), per orientation
    stops = np.concatenate([[0.0], np.repeat(c, 2) + np.tile([-hw, hw], len(c)), [S]]).reshape(-1, 2)
    for x in c:
        for a, b in stops:
            m.road_segment.append({"geom": box(x - hw, a, x + hw, b), "is_intersection": False,
                                   "axis": 1, "centre": x, "span": (a, b)})
    for y in c:
        for a, b in stops:
            m.road_segment.append({"geom": box(a, y - hw, b, y + hw), "is_intersection": False,
                                   "axis": 0, "centre": y, "span": (a, b)})
    for x in c:
        for y in c:
            m.road_segment.append({"geom": box(x - hw, y - hw, x + hw, y + hw), "is_intersection": True})
    # lanes, dividers and parking strips of each non-intersection segment
    lw = LANE_WIDTH
    for seg_id, seg in enumerate(m.road_segment):
        if seg["is_intersection"]:
            continue
        a, b = seg["span"]
        cc = seg["centre"]
        for side in (-1, 1):
            for k in range(N_LANES):
                lo, hi = sorted((cc + side * k * lw, cc + side * (k + 1) * lw))
                # right-hand traffic: heading +x keeps y below the centre; heading +y keeps x above it
                direction = (1 if side < 0 else -1) if seg["axis"] == 0 else (1 if side > 0 else -1)
                g = box(a, lo, b, hi) if seg["axis"] == 0 else box(lo, a, hi, b)
                m.lane.append({"geom": g, "segment": seg_id, "direction": direction, "axis": seg["axis"]})
            lo, hi = sorted((cc + side * N_LANES * lw, cc + side * (N_LANES * lw + PARKING)))
            m.parking.append({"geom": box(a, lo, b, hi) if seg["axis"] == 0 else box(lo, a, hi, b)})
            for k in range(1, N_LANES):
                off = cc + side * k * lw
                pts = [(a, off), (b, off)] if seg["axis"] == 0 else [(off, a), (off, b)]
                m.lane_divider.append({"geom": LineString(pts), "segment": seg_id})
        pts = [(a, cc), (b, cc)] if seg["axis"] == 0 else [(cc, a), (cc, b)]
        m.road_divider.append({"geom": LineString(pts), "segment": seg_id})
    # zebra crossings on the four arms of every intersection, on the sidewalk band's extension
    for i, x in enumerate(c):
        for j, y in enumerate(c):
            inter = len(m.road_segment) - len(c) ** 2 + i * len(c) + j
            for g in (box(x + hw, y - hw, x + hw + CROSSWALK, y + hw), box(x - hw - CROSSWALK, y - hw, x - hw, y + hw),
                      box(x - hw, y + hw, x + hw, y + hw + CROSSWALK), box(x - hw, y - hw - CROSSWALK, x + hw, y - hw)):
                m.ped_crossing.append({"geom": g, "segment": inter})
    # sidewalks: a ring of SIDEWALK metres inside every block (outer blocks included)
    blocks = box(0, 0, S, S).difference(drivable)
    for blk in (blocks.geoms if isinstance(blocks, MultiPolygon) else [blocks]):
        ring = blk.difference(blk.buffer(-SIDEWALK, join_style=2))
        for g in (ring.geoms if isinstance(ring, MultiPolygon) else [ring]):
            if isinstance(g, Polygon) and g.area > 1.0:
                m.walkway.append({"geom": g})
    return m


def _poly_px(geom: Polygon, res: float) -> list:
    """Shapely polygon -> list of int32 pixel rings (exterior first), (col=x/res, row=y/res)."""
    rings = [geom.exterior] + list(geom.interiors)
    # shift=4 sub-pixel coordinates; -0.5 moves pixel centres to integer coordinates for cv2
    return [np.round((np.asarray(r.coords)[:, :2] / res - 0.5) * 16).astype(np.int32) for r in rings]


def rasterize_polygons(geoms: list, shape: tuple, res: float, value: int = 1, out: np.ndarray = None) -> np.ndarray:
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
    """(rows=y, cols=x) uint8 ground materials at ``res`` m per pixel; row r covers y in [r res, (r+1) res)."""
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
            _thick_line(mat, np.array([xa, ya]) + nrm * off, np.array([xb, yb]) + nrm * off, 0.12, res,
                        MARKING_YELLOW)
    return mat


def _thick_line(mat: np.ndarray, p0, p1, width: float, res: float, value: int) -> None:
    d = (np.asarray(p1) - p0)
    d = d / max(np.linalg.norm(d), 1e-9)
    nrm = np.array([-d[1], d[0]]) * width / 2
    quad = np.array([p0 - nrm, p1 - nrm, p1 + nrm, p0 + nrm]) / res - 0.5
    cv2.fillConvexPoly(mat, np.round(quad * 16).astype(np.int32), int(value), lineType=cv2.LINE_8, shift=4)


def ground_texture(mat: np.ndarray, seed: int) -> np.ndarray:
    """(rows, cols, 3) uint8 RGB ground colours from materials, with deterministic low-contrast noise so that
    surfaces have texture."""
    rng = np.random.default_rng(seed)
    n0, n1 = mat.shape
    # fine grain: a blurred 256 x 256 tile repeated; coarse blotches: noise at 1/16 resolution, upsampled
    tile = np.pad(rng.standard_normal((256, 256)).astype(np.float32), 8, mode="wrap")
    tile = cv2.GaussianBlur(tile, (0, 0), 1.0)[8:-8, 8:-8]  # blurred with wrap-around so tiles join seamlessly
    fine = np.tile(tile, (n0 // 256 + 1, n1 // 256 + 1))[:n0, :n1]
    coarse = cv2.GaussianBlur(rng.standard_normal((n0 // 16 + 1, n1 // 16 + 1)).astype(np.float32), (0, 0), 1.0)
    coarse = cv2.resize(coarse, (n1, n0), interpolation=cv2.INTER_LINEAR)
    noise = fine * 5.0 + coarse * 18.0
    amp = np.array([1.6, 0.6, 0.7, 0.7, 0.3, 0.2, 0.3], np.float32)
    def lut(values):  # cv2.LUT: a 256-entry table lookup, ~10x faster than np.take on 10M pixels
        table = np.zeros(256, np.float32)
        table[:len(values)] = values
        return cv2.LUT(mat, table)

    na = cv2.multiply(noise, lut(amp))
    chans = [cv2.add(lut(MATERIAL_COLOURS[:, c]), na) for c in range(3)]
    return cv2.convertScaleAbs(cv2.max(cv2.merge(chans), 0.0))  # saturating float -> uint8
