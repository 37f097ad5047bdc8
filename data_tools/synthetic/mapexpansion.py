"""The map expansion v1.3 JSON of a synthetic town (``maps/expansion/<location>.json``): every layer the devkit's
NuScenesMap reads, from the town's CityMap (mapgeom.py), with the lanes' and connectors' arcline paths.
"""

from __future__ import annotations

import math

import numpy as np


def map_expansion(m, tok) -> dict:
    """CityMap -> the map expansion v1.3 dictionary (every layer NuScenesMap reads; empty where none)."""
    nodes, lines, polygons = [], [], []

    def node(x, y):
        t = tok("map-node", len(nodes))
        nodes.append({"token": t, "x": float(x), "y": float(y)})
        return t

    def ring(coords):
        c = np.asarray(coords)[:-1]  # shapely closes rings; nuScenes does not repeat the first node
        return [node(x, y) for x, y in c[:, :2]]

    def polygon(g):
        t = tok("map-polygon", len(polygons))
        polygons.append(
            {
                "token": t,
                "exterior_node_tokens": ring(g.exterior.coords),
                "holes": [{"node_tokens": ring(h.coords)} for h in g.interiors],
            }
        )
        return t

    def line(coords):
        t = tok("map-line", len(lines))
        lines.append({"token": t, "node_tokens": [node(x, y) for x, y in np.asarray(coords)[:, :2]]})
        return t

    da_token = tok("map-drivable_area", 0)
    # the drivable area as the road segments and intersections that tile it (simple rectangles, as many small
    # polygons as in nuScenes): the devkit's rasterizer fills all exteriors, then clears all holes of a layer
    drivable = [{"token": da_token, "polygon_tokens": [polygon(r["geom"]) for r in m.road_segment]}]
    seg_tokens = [tok("map-road_segment", k) for k in range(len(m.road_segment))]
    road_segment = [
        {
            "token": seg_tokens[k],
            "polygon_token": polygon(r["geom"]),
            "is_intersection": bool(r["is_intersection"]),
            "drivable_area_token": da_token,
        }
        for k, r in enumerate(m.road_segment)
    ]
    lane_tokens = [tok("map-lane", k) for k in range(len(m.lane))]
    conn_tokens = [tok("map-lane_connector", k) for k in range(len(m.lane_connector))]
    block_tokens = [tok("map-road_block", k) for k in range(len(m.road_block))]
    lanes, arcs, conn = [], {}, {t: {"incoming": [], "outgoing": []} for t in lane_tokens + conn_tokens}
    for k, r in enumerate(m.lane):
        t = lane_tokens[k]
        yaw_b = r["end_yaw"]
        across = np.array([-math.sin(r["yaw"]), math.cos(r["yaw"])]) * m.lane_width / 2
        across_b = np.array([-math.sin(yaw_b), math.cos(yaw_b)]) * m.lane_width / 2
        lanes.append(
            {
                "token": t,
                "polygon_token": polygon(r["geom"]),
                "lane_type": "CAR",
                "from_edge_line_token": line([np.array(r["start"]) - across, np.array(r["start"]) + across]),
                "to_edge_line_token": line([np.array(r["end"]) - across_b, np.array(r["end"]) + across_b]),
                "left_lane_divider_segments": [],
                "right_lane_divider_segments": [],
            }
        )
        arcs[t] = [arcline(*piece) for piece in r["pieces"]]
    connectors = []
    for k, r in enumerate(m.lane_connector):
        t = conn_tokens[k]
        connectors.append({"token": t, "polygon_token": polygon(r["geom"])})
        arcs[t] = [arcline(*piece) for piece in r["pieces"]]
        a_, b_ = lane_tokens[r["from_lane"]], lane_tokens[r["to_lane"]]
        conn[a_]["outgoing"].append(t)
        conn[t]["incoming"].append(a_)
        conn[t]["outgoing"].append(b_)
        conn[b_]["incoming"].append(t)
    blocks = []
    for k, r in enumerate(m.road_block):
        e_a, e_b = (np.asarray(e, np.float64) for e in r["edges"])
        blocks.append(
            {
                "token": block_tokens[k],
                "polygon_token": polygon(r["geom"]),
                "from_edge_line_token": line(e_a),
                "to_edge_line_token": line(e_b),
                "road_segment_token": seg_tokens[r["segment"]],
            }
        )
    carparks = [
        {
            "token": tok("map-carpark_area", k),
            "polygon_token": polygon(r["geom"]),
            "orientation": float(r["yaw"]),
            "road_block_token": block_tokens[r["block"]],
        }
        for k, r in enumerate(m.parking)
    ]
    lights = [
        {
            "token": tok("map-traffic_light", k),
            "line_token": line(r["geom"].coords),
            "traffic_light_type": "VERTICAL",
            "from_road_block_token": block_tokens[r["block"]],
            "items": [
                {
                    "color": c,
                    "shape": "CIRCLE",
                    "rel_pos": {"tx": 0.0, "ty": 0.0, "tz": 3.0 - 0.3 * i, "rx": 0.0, "ry": 0.0, "rz": 0.0},
                    "to_road_block_tokens": [],
                }
                for i, c in enumerate(("RED", "YELLOW", "GREEN"))
            ],
            "pose": {
                "tx": r["pose"][0],
                "ty": r["pose"][1],
                "tz": 3.0,
                "rx": 0.0,
                "ry": 0.0,
                "rz": r["pose"][2],
            },
        }
        for k, r in enumerate(m.traffic_light)
    ]
    ped_tokens = [tok("map-ped_crossing", k) for k in range(len(m.ped_crossing))]
    stops = [
        {
            "token": tok("map-stop_line", k),
            "polygon_token": polygon(r["geom"]),
            "stop_line_type": "TRAFFIC_LIGHT",
            "ped_crossing_tokens": [ped_tokens[r["crossing"]]],
            "traffic_light_tokens": [lights[r["light"]]["token"]],
            "road_block_token": block_tokens[r["block"]],
        }
        for k, r in enumerate(m.stop_line)
    ]
    ped = [
        {
            "token": ped_tokens[k],
            "polygon_token": polygon(r["geom"]),
            "road_segment_token": seg_tokens[r["segment"]],
        }
        for k, r in enumerate(m.ped_crossing)
    ]
    walk = [
        {"token": tok("map-walkway", k), "polygon_token": polygon(r["geom"])} for k, r in enumerate(m.walkway)
    ]
    road_div = [
        {
            "token": tok("map-road_divider", k),
            "line_token": line(r["geom"].coords),
            "road_segment_token": seg_tokens[r["segment"]],
        }
        for k, r in enumerate(m.road_divider)
    ]
    lane_div = []
    for k, r in enumerate(m.lane_divider):
        lt = line(r["geom"].coords)
        nts = lines[-1]["node_tokens"]
        lane_div.append(
            {
                "token": tok("map-lane_divider", k),
                "line_token": lt,
                "lane_divider_segments": [
                    {"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"} for n in nts
                ],
            }
        )
    return {
        "version": "1.3",
        "canvas_edge": [float(m.size), float(m.size)],
        "node": nodes,
        "line": lines,
        "polygon": polygons,
        "drivable_area": drivable,
        "road_segment": road_segment,
        "road_block": blocks,
        "lane": lanes,
        "ped_crossing": ped,
        "walkway": walk,
        "stop_line": stops,
        "carpark_area": carparks,
        "road_divider": road_div,
        "lane_divider": lane_div,
        "traffic_light": lights,
        "lane_connector": connectors,
        "arcline_path_3": arcs,
        "connectivity": conn,
    }


def arcline(kind: str, start: tuple, length: float, radius) -> dict:
    """One devkit arcline path (map expansion v1.3 ``arcline_path_3``): a straight piece ("S", shape LSL with only
    its middle segment) or a quarter circle ("L" / "R": shape LSL / RSR with only its first segment)."""
    x, y, yaw = (float(v) for v in start)
    if kind == "S":
        end, shape, seg, rad = (
            (x + length * math.cos(yaw), y + length * math.sin(yaw), yaw),
            "LSL",
            [0.0, float(length), 0.0],
            999.999,
        )
    else:
        sgn = 1.0 if kind == "L" else -1.0
        yaw2 = yaw + sgn * length / radius
        cx, cy = x - sgn * radius * math.sin(yaw), y + sgn * radius * math.cos(yaw)  # the arc's centre
        end = (cx + sgn * radius * math.sin(yaw2), cy - sgn * radius * math.cos(yaw2), yaw2)
        shape, seg, rad = ("LSL" if kind == "L" else "RSR"), [float(length), 0.0, 0.0], float(radius)
    wrap = lambda a: (a + math.pi) % (2 * math.pi) - math.pi  # noqa: E731
    return {
        "start_pose": [x, y, wrap(yaw)],
        "end_pose": [float(end[0]), float(end[1]), wrap(end[2])],
        "shape": shape,
        "radius": rad,
        "segment_length": seg,
    }
