"""One-way roads: seeds draw them at the rate LAYOUT_RANGES says without changing anything else of a layout; a town
with one-way roads is read back through the devkit's map API with all lanes of such a road in its direction, no
connector into it against that direction, every open arm reached by the directed lane graph and no part of the
town reached only from the canvas edge; the ego's routes in every scenario and all the traffic keep to the
directions, and the expert drives routes along one-way roads with a full score.

The truth here is the town's ``one_way`` field and its road grid alone (the map and the routes are read back and
compared with it in grid coordinates, where the roads are straight)."""

from __future__ import annotations

import json
from unittest import mock

import cv2
import numpy as np
import pytest
from fixtures_world import drivable_truth, grid_tolerance
from nuscenes.map_expansion.map_api import NuScenesMap, NuScenesMapExplorer
from nuscenes.map_expansion.utils import get_disconnected_lanes

from data_tools.closed_loop.agents import make_agent
from data_tools.closed_loop.engine import run_route
from data_tools.closed_loop.world_adapter import make_route, open_world
from data_tools.synthetic.mapexpansion import map_expansion
from data_tools.synthetic.mapgeom import build_map
from data_tools.synthetic.scenarios import _stream_candidates
from data_tools.synthetic.scenes import SCENARIOS, SCENE_ATTEMPTS, make_scene
from data_tools.synthetic.towns import TOWNS, town_city
from data_tools.synthetic.truth import Tokens
from data_tools.synthetic.world import LAYOUT_RANGES, ONE_WAY_SHARE, lane_route, sample_layout
from stp3.config import load_config

STEP = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])  # directions 0..3 = E, N, W, S as grid steps


def _way(city, axis: int, index: int) -> int:
    return dict(city.one_way).get((axis, index), 0)


def _heading_allowed(city, i: int, j: int, d: int) -> bool:
    """Traffic may head d (0..3) on the road through node (i, j): from ``one_way`` alone."""
    w = _way(city, 0, j) if d % 2 == 0 else _way(city, 1, i)
    return w == 0 or w == (1 if d in (0, 1) else -1)


def _reach(start, step: dict) -> set:
    seen, todo = set(start), list(start)
    while todo:
        for t in step[todo.pop()]:
            if t not in seen:
                seen.add(t)
                todo.append(t)
    return seen


def _nodes_strongly_connected(city) -> bool:
    """Every node reaches every other along built segments driven in their direction (a directed node graph)."""
    nx, ny = city.shape
    succ = {(i, j): [] for i in range(nx) for j in range(ny)}
    for i, j in succ:
        for d in range(4):
            n = (i + int(STEP[d][0]), j + int(STEP[d][1]))
            if city.linked(i, j, d) and _heading_allowed(city, i, j, d):
                succ[(i, j)].append(n)
    pred = {n: [] for n in succ}
    for a, bs in succ.items():
        for b in bs:
            pred[b].append(a)
    return len(_reach([(0, 0)], succ)) == len(succ) == len(_reach([(0, 0)], pred))


def test_seeds_draw_one_way_roads_at_the_rate_the_ranges_say():
    lo, hi = LAYOUT_RANGES["one_way"]
    counts, dirs = [], set()
    for seed in range(80):
        city = sample_layout(np.random.default_rng([seed, 1]))
        plain = sample_layout(np.random.default_rng([seed, 1]), one_way=False)
        # the one-way roads come from a stream of their own: everything else is the layout drawn without them
        assert {**city.__dict__, "one_way": frozenset()} == plain.__dict__, seed
        assert lo <= len(city.one_way) <= hi and len(dict(city.one_way)) == len(city.one_way)
        nx, ny = city.shape
        for (axis, index), w in city.one_way:
            assert w in (-1, 1) and 0 <= index < (ny if axis == 0 else nx)
            dirs.add((axis, w))
        assert _nodes_strongly_connected(city), seed
        counts.append(len(city.one_way))
    share = np.mean(np.array(counts) > 0)
    assert abs(share - ONE_WAY_SHARE) < 0.15, share  # 80 draws: the binomial's sd is 0.056
    assert 2 in counts and dirs == {(0, -1), (0, 1), (1, -1), (1, 1)}


def test_named_towns_with_one_way_roads():
    one_way = {t for t in TOWNS if town_city(0, t).one_way}
    assert any(TOWNS[t].split == "train" for t in one_way) and any(
        TOWNS[t].split == "heldout" for t in one_way
    )
    for t in set(TOWNS) - one_way:
        assert not TOWNS[t].one_way


# ---------------------------------------------------------------------------------------------- the map


def _devkit_map(city, root) -> NuScenesMap:
    (root / "maps" / "expansion").mkdir(parents=True)
    blob = map_expansion(build_map(city), Tokens(0))
    (root / "maps" / "expansion" / "boston-seaport.json").write_text(json.dumps(blob))
    return NuScenesMap(str(root), "boston-seaport")


def _grid(city, xy) -> np.ndarray:
    """World points or poses (..., 2 or 3) -> grid points (..., 2), where the town's roads are straight."""
    return city.bend.inverse(np.asarray(xy, np.float64)[..., :2])


def _lane_place(city, start, end) -> dict:
    """Where a lane (grid start / end points (2,)) lies: its road (axis, index), direction along the axis, offset
    right of the road's centre line looking along the lane."""
    xs, ys = city.road_coords
    axis = 0 if abs(end[0] - start[0]) > abs(end[1] - start[1]) else 1
    direction = int(np.sign(end[axis] - start[axis]))
    index = int(np.argmin(np.abs((ys if axis == 0 else xs) - start[1 - axis])))
    lateral = start[1 - axis] - (ys if axis == 0 else xs)[index]
    offset = (-lateral if axis == 0 else lateral) * direction
    return {"road": (axis, index), "direction": direction, "offset": offset}


def _arm_of(city, p) -> tuple | None:
    """The node and arm (0..3) whose stop line the grid point p (2,) lies on, None for the canvas edge."""
    xs, ys = city.road_coords
    i, j = int(np.argmin(np.abs(xs - p[0]))), int(np.argmin(np.abs(ys - p[1])))
    rel = p - np.array([xs[i], ys[j]])
    for d in range(4):
        along = rel @ STEP[d]
        if abs(along - city.stop_line) < 0.05 and abs(rel @ STEP[(d + 1) % 4]) < city.half_width:
            return (i, j), d
    return None


@pytest.mark.parametrize("town", ["glenmoor", pytest.param("carrow", marks=pytest.mark.slow)])
def test_one_way_roads_in_the_devkit_map(town, tmp_path):
    """The town's map read back with NuScenesMap: lanes, connectors, arms, the directed lane graph, dividers."""
    city = town_city(0, town)
    assert city.one_way
    nmap = _devkit_map(city, tmp_path)
    assert get_disconnected_lanes(nmap) == []
    S, lw, n_lanes = city.size, city.lane_width, city.lanes
    xs, ys = city.road_coords
    lanes = {}
    for rec in nmap.lane:
        arc = nmap.get_arcline_path(rec["token"])
        a, b = _grid(city, arc[0]["start_pose"]), _grid(city, arc[-1]["end_pose"])
        lanes[rec["token"]] = {**_lane_place(city, a, b), "start": a, "end": b}
    # every lane of a one-way road goes its way, in 2 x lanes lanes across the road (both sides of the centre
    # line); every lane of a two-way road keeps to the right
    per_segment: dict = {}
    for tok, ln in lanes.items():
        w = _way(city, *ln["road"])
        if w:
            assert ln["direction"] == w, (tok, ln)
            mid = round(float((ln["start"] + ln["end"])[ln["road"][0]] / 2), 1)
            per_segment.setdefault((ln["road"], mid), []).append(ln["offset"])
        else:
            assert ln["offset"] > 0, (tok, ln)
    want = np.concatenate([-(np.arange(n_lanes)[::-1] + 0.5), np.arange(n_lanes) + 0.5]) * lw
    assert per_segment and all(np.allclose(sorted(o), want, atol=1e-3) for o in per_segment.values())
    # no connector enters (or leaves) a road against its direction: its end heading, read off its discretized
    # centre line, points along the road it enters
    poses = nmap.discretize_lanes([r["token"] for r in nmap.lane_connector], 0.25)
    into_one_way = 0
    for rec in nmap.lane_connector:
        p = _grid(city, np.array(poses[rec["token"]]))
        ends = (
            (p[-2:], lanes[nmap.get_outgoing_lane_ids(rec["token"])[0]], True),
            (p[:2], lanes[nmap.get_incoming_lane_ids(rec["token"])[0]], False),
        )
        for end, ref, entering in ends:
            w = _way(city, *ref["road"])
            if w:
                heading = (end[1] - end[0]) / np.linalg.norm(end[1] - end[0])
                assert heading[ref["road"][0]] * w > 0.99, (rec["token"], heading, ref)
                into_one_way += entering
    assert into_one_way > 0
    # the arms lanes leave and enter the nodes by are exactly the open arms in their roads' direction
    nx, ny = city.shape
    exits = {_arm_of(city, ln["start"]) for ln in lanes.values()} - {None}
    entries = {_arm_of(city, ln["end"]) for ln in lanes.values()} - {None}
    arms = [((i, j), d) for i in range(nx) for j in range(ny) for d in range(4) if city.arm_open(i, j, d)]
    assert exits == {((i, j), d) for (i, j), d in arms if _heading_allowed(city, i, j, d)}
    assert entries == {((i, j), d) for (i, j), d in arms if _heading_allowed(city, i, j, (d + 2) % 4)}
    # the directed lane graph: from the canvas edge's entries every lane and connector is reached, and from each
    # of them an exit to the edge; the lanes between two inner nodes are one strongly connected set by themselves
    conn = nmap.connectivity
    succ = {t: list(c["outgoing"]) for t, c in conn.items()}
    pred = {t: list(c["incoming"]) for t, c in conn.items()}

    def at_edge(p):
        return min(p[0], p[1], S - p[0], S - p[1]) < 1e-3

    sources = [t for t, ln in lanes.items() if at_edge(ln["start"])]
    sinks = [t for t, ln in lanes.items() if at_edge(ln["end"])]
    assert _reach(sources, succ) == set(conn) == _reach(sinks, pred)

    def inner_node(p):  # p lies on a stop line of a node off the grid's border
        arm = _arm_of(city, p)
        return arm is not None and 0 < arm[0][0] < nx - 1 and 0 < arm[0][1] < ny - 1

    inner = [t for t, ln in lanes.items() if inner_node(ln["start"]) and inner_node(ln["end"])]
    core = _reach(inner[:1], succ) & _reach(inner[:1], pred)
    assert set(inner) <= core and any(_way(city, *lanes[t]["road"]) for t in inner)
    # dividers: none between the directions of a one-way road, a lane divider on its centre line instead
    on_centre = {"road_divider": 0, "lane_divider": 0}
    for layer in on_centre:
        for rec in getattr(nmap, layer):
            line = _grid(city, np.array(nmap.extract_line(rec["line_token"]).coords))
            for (axis, index), _w in city.one_way:
                centre = (ys if axis == 0 else xs)[index]
                on_centre[layer] += int(np.all(np.abs(line[:, 1 - axis] - centre) < 0.05))
    assert on_centre["road_divider"] == 0 and on_centre["lane_divider"] > 0


def _mask_for_lines(lines, mask: np.ndarray) -> np.ndarray:
    """NuScenesMapExplorer.mask_for_lines for a LineString or a MultiLineString: each piece into the (H, W) uint8
    mask as a polyline 2 pixels wide."""
    for line in getattr(lines, "geoms", [lines]):
        cv2.polylines(mask, [np.asarray(list(line.coords), np.int32).reshape((-1, 2))], False, 1, 2)
    return mask


def check_map_masks(city, nmap, centre: tuple) -> None:
    """The devkit's drivable_area, road_divider and lane_divider masks of a 100 m patch around the world point
    ``centre`` against the town's definition: drivable where a road is built; road dividers on the centre lines
    of two-way roads only; lane dividers k lane widths from a road's centre line (k = 1 .. lanes - 1; on a one-way
    road also k = 0), outside the intersections. The one-way-aware form of test_synth's mask check."""
    cx, cy = centre
    layers = ["drivable_area", "road_divider", "lane_divider"]
    # the devkit iterates a line that the patch cuts in two (a MultiLineString), which shapely 2 does not allow:
    # its own drawing, piece by piece (a bent road's divider can leave and re-enter the patch)
    with mock.patch.object(NuScenesMapExplorer, "mask_for_lines", staticmethod(_mask_for_lines)):
        masks = nmap.get_map_mask((cx, cy, 100.0, 100.0), 0.0, layers, (200, 200)).astype(bool)
    X, Y = np.meshgrid(cx - 50 + (np.arange(200) + 0.5) * 0.5, cy - 50 + (np.arange(200) + 0.5) * 0.5)
    G = city.bend.inverse(np.stack([X, Y], -1))
    X, Y = G[..., 0], G[..., 1]
    xs, ys = city.road_coords
    hw, lw, S = city.half_width, city.lane_width, city.size
    tol = grid_tolerance(city, 0.75)
    inside = (X >= 0) & (X <= S) & (Y >= 0) & (Y <= S)
    truth = drivable_truth(city, X, Y) & inside
    dx = np.abs(X[..., None] - xs)  # (..., roads) distance to each north-south road's centre line
    dy = np.abs(Y[..., None] - ys)
    edge = np.minimum(np.minimum(np.abs(X), np.abs(X - S)), np.minimum(np.abs(Y), np.abs(Y - S)))
    margin = (np.abs(dx.min(-1) - hw) > tol) & (np.abs(dy.min(-1) - hw) > tol) & (edge > tol)
    assert np.array_equal(masks[0][margin], truth[margin])
    # per road, the offsets of its dividers; a cell counts as on a road's divider away from the crossing roads
    allowed = {"road_divider": np.zeros(X.shape, bool), "lane_divider": np.zeros(X.shape, bool)}
    for axis, dist, other in ((1, dx, dy), (0, dy, dx)):
        for k in range(dist.shape[-1]):
            one_way = _way(city, axis, k) != 0
            offs = lw * np.arange(0 if one_way else 1, city.lanes)
            off_node = other.min(-1) > hw - tol
            if offs.size:
                allowed["lane_divider"] |= (np.min(np.abs(dist[..., k, None] - offs), -1) < tol) & off_node
            if not one_way:
                allowed["road_divider"] |= (dist[..., k] < tol) & off_node
    for n, layer in enumerate(layers[1:], 1):
        assert (masks[n] & ~allowed[layer]).sum() == 0, layer


def test_one_way_map_masks(tmp_path):
    """Glenmoor's masks round its two crossing one-way roads (one lane each way elsewhere: lane dividers only on
    the one-way roads' centre lines)."""
    city = town_city(0, "glenmoor")
    nmap = _devkit_map(city, tmp_path)
    xs, ys = city.road_coords
    (a0, i0), (a1, i1) = sorted(r for r, _ in city.one_way)
    node = (xs[i1], ys[i0]) if (a0, a1) == (0, 1) else (xs[i0], ys[i1])
    centre = city.bend(np.array(node, np.float64))
    check_map_masks(city, nmap, (float(centre[0]), float(centre[1])))
    lane = nmap.get_map_mask((*centre, 100.0, 100.0), 0.0, ["lane_divider"], (200, 200))[0]
    assert lane.sum() > 100  # a one-lane town's lane dividers: on its one-way roads


# ---------------------------------------------------------------------------------------------- routes


def _along_one_way(city, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The samples of a path through world points xy (M, 2) on a one-way road's segments (between its stop
    lines), in grid coordinates: their heading's component along the road's direction (K,) and their
    offset right of its centre line looking along its direction (K,). Every fourth point is enough (paths are
    sampled every 0.2 m, tracks every 0.05 s)."""
    g = _grid(city, xy[::4])
    step = np.diff(g, axis=0)
    length = np.linalg.norm(step, axis=1)
    keep = length > 1e-3
    g, step = g[:-1][keep], step[keep] / length[keep, None]
    xs, ys = city.road_coords
    along, offset = [], []
    for (axis, index), w in city.one_way:
        centre, cross = (ys[index], xs) if axis == 0 else (xs[index], ys)
        lateral = g[:, 1 - axis] - centre
        # between the stop lines (a turn's arc may reach into the zebra crossing)
        between = np.min(np.abs(g[:, axis, None] - cross), -1) > city.stop_line
        here = (np.abs(lateral) < city.half_width) & between
        along.append(step[here, axis] * w)
        offset.append(lateral[here] * (w if axis == 1 else -w))
    return np.concatenate(along), np.concatenate(offset)


def _against(city, xy: np.ndarray) -> tuple[int, int]:
    """(samples heading against a one-way road, samples on one) of a path through world points xy (M, 2)."""
    along, _ = _along_one_way(city, xy)
    return int((along < 0.5).sum()), len(along)


@pytest.mark.parametrize("town", ["glenmoor", pytest.param("carrow", marks=pytest.mark.slow)])
def test_routes_and_traffic_keep_to_one_way_roads(town):
    """Every scenario's ego route and every moving vehicle (background traffic, the scenario's actors, the
    intersection streams) on several draws: nothing drives against a one-way road; the ego and the traffic do
    drive along them, the traffic on both halves; parked cars face the road's direction on both kerbs."""
    city = town_city(0, town)
    rng = np.random.default_rng([town == "carrow", 42])
    xs, ys = city.road_coords
    ego_on = traffic_on = left_half = parked = 0
    for k, scenario in enumerate(SCENARIOS * 2):
        for _ in range(SCENE_ATTEMPTS):
            try:
                scene = make_scene(city, rng, k, "s", "boston-seaport", 12, scenario, 0)
                break
            except RuntimeError:
                continue
        else:
            raise AssertionError(f"no {scenario} scene on {town}")
        bad, on = _against(city, scene.ego.path.xy)
        assert bad == 0, (scenario, "ego")
        ego_on += on
        # ... in a lane of the one-way road (its kerb-side lane on the right)
        offset = _along_one_way(city, scene.ego.path.xy)[1]
        assert np.allclose(offset, city.ego_offset, atol=0.05), scenario
        for ag in scene.agents:
            if not ag.kind.category.startswith("vehicle"):
                continue
            if ag.track is None:  # parked: along the direction of the road it stands on
                g = _grid(city, ag.static_xy)
                h = np.array([np.cos(ag.static_yaw), np.sin(ag.static_yaw)])
                for (axis, index), w in city.one_way:
                    if abs(g[1 - axis] - (ys if axis == 0 else xs)[index]) < city.half_width:
                        assert h[axis] * w > 0.9, (scenario, ag.index)
                        parked += 1
                continue
            xy = ag.state(scene.ego.times)["xy"]
            bad, on = _against(city, xy)
            assert bad == 0, (scenario, ag.index)
            traffic_on += on
            left_half += int((_along_one_way(city, xy)[1] < 0).sum())
    assert ego_on > 25 and traffic_on > 250 and left_half > 25
    if city.parking > 0:
        assert parked > 0
    # every route lane_route draws from every leg of the town (turning left, right, at random, straight on where
    # a turn is not allowed; the ego's lane and the traffic's on either half of a one-way road) keeps to the
    # directions
    nx, ny = city.shape
    for i in range(nx):
        for j in range(ny):
            for d in range(4):
                if not (city.linked(i, j, d) and _heading_allowed(city, i, j, d)):
                    continue
                for turns in ("L" * 4, "R" * 4, "".join(rng.choice(list("SLR"), 4))):
                    for offset, side in ((city.ego_offset, 1), (city.inner_offset, -1)):
                        path, _ = lane_route(city, (i, j), d, list(turns), offset, one_way_side=side)
                        assert _against(city, path.xy)[0] == 0, ((i, j), d, turns, side)
    # the intersection scenarios' streams through the nodes of a one-way road, whichever way the ego comes in
    for (axis, index), _w in city.one_way:
        for k in range(ny if axis == 1 else nx):
            node = (index, k) if axis == 1 else (k, index)
            for ego_dir in range(4):
                for actor in _stream_candidates(city, rng, node, ego_dir, 0.0, 6.0, scene.ego.times, 20):
                    assert _against(city, actor.track.state(scene.ego.times)["xy"])[0] == 0, (node, ego_dir)


def test_expert_scores_100_along_one_way_roads():
    """The routes of glenmoor (stp3 drive --world synthetic:0:glenmoor, route seed 5) that drive along its one-way
    roads: the expert completes them with a full score, never in a lane against its direction."""
    world = open_world("synthetic:0:glenmoor", (64, 36))
    expert = make_agent("expert", cfg=load_config("tiny"))
    driven = []
    for i in range(len(world.scenarios)):
        route = make_route(world, i, 5, 8.0, 6, 0.5, 2.0)
        if _against(world.city, route.waypoints)[1] == 0:
            continue  # not along a one-way road
        res = run_route(world, route, expert)
        assert res["termination"] == "completed", (route.scenario, res["events"])
        assert res["scores"]["driving_score"] == 100.0, (route.scenario, res["events"])
        assert res["infractions"]["outside_route_lanes"] == 0.0
        driven.append(route.scenario)
    assert len(driven) >= 3, driven
