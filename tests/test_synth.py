"""The synthetic world against the official devkit and against its own truth (data_tools/synthetic)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from fixtures_world import drivable_truth, grid_tolerance
from nuscenes.can_bus.can_bus_api import NuScenesCanBus
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.geometry_utils import BoxVisibility, points_in_box, transform_matrix, view_points
from nuscenes.utils.splits import create_splits_scenes
from pyquaternion import Quaternion

from data_tools.synthetic import generate_world, visibility_level
from stp3.config import CAMERAS

# official nuScenes names (from the nuScenes taxonomy), typed here as independent truth
OFFICIAL_CATEGORIES = {
    "animal",
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer",
    "human.pedestrian.stroller",
    "human.pedestrian.wheelchair",
    "movable_object.barrier",
    "movable_object.debris",
    "movable_object.pushable_pullable",
    "movable_object.trafficcone",
    "static_object.bicycle_rack",
    "vehicle.bicycle",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.car",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
    "vehicle.motorcycle",
    "vehicle.trailer",
    "vehicle.truck",
}
OFFICIAL_ATTRIBUTES = {
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "pedestrian.moving",
}


@pytest.fixture(scope="module")
def nusc(synth_world):
    return NuScenes(synth_world.version, str(synth_world.dataroot), verbose=False)


def _pose(rec) -> np.ndarray:
    return transform_matrix(rec["translation"], Quaternion(rec["rotation"]))


def test_devkit_loads_tables_and_links(nusc, synth_world):
    summary = synth_world.summary
    assert len(nusc.scene) == 4 and len(nusc.sample) == 64
    splits = create_splits_scenes()
    names = [s["name"] for s in nusc.scene]
    assert all(n in splits["mini_train"] or n in splits["mini_val"] for n in names)
    assert sum(n in splits["mini_val"] for n in names) == 1
    for sc in nusc.scene:
        tok, seen, prev_ts = sc["first_sample_token"], 0, -1
        while tok:
            sample = nusc.get("sample", tok)
            assert sample["scene_token"] == sc["token"] and sample["timestamp"] > prev_ts
            assert set(sample["data"]) == set(CAMERAS) | {"LIDAR_TOP"}
            prev_ts, tok, seen = sample["timestamp"], sample["next"], seen + 1
        assert seen == sc["nbr_samples"] == 16
        assert nusc.get("sample", sc["last_sample_token"])["next"] == ""
    # instance chains: first -> ... -> last with nbr_annotations links, one instance, one category
    for inst in nusc.instance:
        tok, n = inst["first_annotation_token"], 0
        while tok:
            ann = nusc.get("sample_annotation", tok)
            assert ann["instance_token"] == inst["token"]
            last, tok, n = tok, ann["next"], n + 1
        assert n == inst["nbr_annotations"] and last == inst["last_annotation_token"]
    assert {c["name"] for c in nusc.category} <= OFFICIAL_CATEGORIES
    assert {"vehicle.car", "human.pedestrian.adult"} <= {a["category_name"] for a in nusc.sample_annotation}
    assert {a["name"] for a in nusc.attribute} <= OFFICIAL_ATTRIBUTES
    assert {v["token"] for v in nusc.visibility} == {"1", "2", "3", "4"}
    assert sum(len(st.annotations) for sc in summary.scenes for st in sc.samples) == len(
        nusc.sample_annotation
    )
    # ego_pose tokens: every sample_data has its own pose at its own timestamp, standing on the scene's graded
    # ground plane (z = gx x + gy y + z0): height on the plane, z axis along its normal, so roll / pitch follow it
    truth = {sc.token: sc.world for sc in summary.scenes}
    tilts = []
    for sd in nusc.sample_data:
        ep = nusc.get("ego_pose", sd["ego_pose_token"])
        gx, gy, z0 = truth[nusc.get("sample", sd["sample_token"])["scene_token"]].ground
        x, y, z = ep["translation"]
        assert ep["timestamp"] == sd["timestamp"] and abs(z - (gx * x + gy * y + z0)) < 1e-9
        R = Quaternion(ep["rotation"]).rotation_matrix
        np.testing.assert_allclose(
            R[:, 2], np.array([-gx, -gy, 1.0]) / np.hypot(np.hypot(gx, gy), 1.0), atol=1e-9
        )
        tilts.append(np.degrees(np.arccos(R[2, 2])))
    # gentle grades (1-3 %), never flat
    assert 0.5 < min(tilts) and max(tilts) < 1.8


def test_calibration_frames(nusc):
    sample = nusc.sample[5]
    lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    cs = nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"])
    assert abs(cs["translation"][2] - 1.84) < 0.05
    yaws = {}
    for ch in CAMERAS:
        sd = nusc.get("sample_data", sample["data"][ch])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        R = Quaternion(cs["rotation"]).rotation_matrix
        # nuScenes camera frame: z forward (horizontal), y down
        assert abs(R[2, 2]) < 1e-6 and np.allclose(R[:, 1], [0, 0, -1], atol=1e-6)
        yaws[ch] = np.degrees(np.arctan2(R[1, 2], R[0, 2]))
        assert 1.4 < cs["translation"][2] < 1.7
        K = np.array(cs["camera_intrinsic"])
        f_expected = (809.2 if ch == "CAM_BACK" else 1266.4) * sd["width"] / 1600
        assert abs(K[0, 0] - f_expected) < 1e-6 and (sd["width"], sd["height"]) == (400, 225)
        # cameras fire a few tens of ms around the LiDAR keyframe, with their own ego pose
        dt = sd["timestamp"] - lidar["timestamp"]
        assert 0 < abs(dt) < 60_000
    expected = {
        "CAM_FRONT_LEFT": 55,
        "CAM_FRONT": 0,
        "CAM_FRONT_RIGHT": -55,
        "CAM_BACK_LEFT": 110,
        "CAM_BACK": 180,
        "CAM_BACK_RIGHT": -110,
    }
    for ch, y in expected.items():
        assert abs((yaws[ch] - y + 180) % 360 - 180) < 1.0


def test_map_expansion_masks_match_the_city(synth_world, nusc):
    summary = synth_world.summary
    city = summary.city
    roads_x, roads_y = city.road_coords
    hw, lw = city.half_width, city.lane_width
    for loc in {lg["location"] for lg in nusc.log}:
        nmap = NuScenesMap(str(synth_world.dataroot), loc)
        assert nmap.version >= "1.3"
        ego = summary.scenes[0].samples[3].ego_pose
        cx, cy = ego[0, 3], ego[1, 3]
        masks = nmap.get_map_mask((cx, cy, 100.0, 100.0), 0.0, ["drivable_area", "lane_divider"], (200, 200))
        assert masks.shape == (2, 200, 200)
        # cell centres: rows along y, columns along x (devkit convention for patch_angle 0)
        ys = cy - 50 + (np.arange(200) + 0.5) * 0.5
        xs = cx - 50 + (np.arange(200) + 0.5) * 0.5
        X, Y = np.meshgrid(xs, ys)
        # the town's roads are straight in grid coordinates: compare there (its warp bends them into the world)
        G = city.bend.inverse(np.stack([X, Y], -1))
        X, Y = G[..., 0], G[..., 1]
        dx = np.min(np.abs(X[..., None] - roads_x), -1)
        dy = np.min(np.abs(Y[..., None] - roads_y), -1)
        S = city.size  # the map ends at the canvas edge
        inside = (X >= 0) & (X <= S) & (Y >= 0) & (Y <= S)
        truth = drivable_truth(city, X, Y) & inside
        edge = np.minimum(np.minimum(np.abs(X), np.abs(X - S)), np.minimum(np.abs(Y), np.abs(Y - S)))
        # away from the drivable area's edges: road sides, and the ends of closed segments at the nodes
        near_y = np.min(np.abs(Y[..., None] - roads_y), -1)
        near_x = np.min(np.abs(X[..., None] - roads_x), -1)
        m_tol = grid_tolerance(city, 0.75)
        margin = (
            (np.minimum(np.abs(dx - hw), np.abs(dy - hw)) > m_tol)
            & (np.abs(near_y - hw) > m_tol)
            & (np.abs(near_x - hw) > m_tol)
            & (edge > m_tol)
        )
        assert truth[margin].any() and (~truth[margin]).any()
        assert np.array_equal(masks[0].astype(bool)[margin], truth[margin])
        # lane dividers: k lane widths from a road centre line (k = 1 .. lanes - 1), outside intersections
        lane = masks[1].astype(bool)
        if city.lanes == 1:
            assert lane.sum() == 0
        else:
            assert lane.sum() > 100
        offs = lw * np.arange(1, city.lanes)[None, None]
        tol = grid_tolerance(city, 0.75)  # 0.75 m in the world: half a cell's diagonal and a little more
        on_x = (np.min(np.abs(dx[..., None] - offs), -1, initial=9.0) < tol) & (dy > hw - tol)
        on_y = (np.min(np.abs(dy[..., None] - offs), -1, initial=9.0) < tol) & (dx > hw - tol)
        assert (lane & ~(on_x | on_y)).sum() == 0
        break


def test_can_bus_consistent_with_ego_poses(synth_world, nusc):
    can = NuScenesCanBus(str(synth_world.dataroot))
    for sc in nusc.scene:
        pose = can.get_messages(sc["name"], "pose")
        steer = can.get_messages(sc["name"], "steeranglefeedback")
        vm = can.get_messages(sc["name"], "vehicle_monitor")
        assert len(pose) > 300 and len(steer) > 600 and len(vm) > 10
        ut = np.array([m["utime"] for m in pose])
        pos = np.array([m["pos"] for m in pose])
        vel = np.array([m["vel"][0] for m in pose])
        recs = [
            nusc.get("ego_pose", nusc.get("sample_data", s["data"]["LIDAR_TOP"])["ego_pose_token"])
            for s in nusc.sample
            if s["scene_token"] == sc["token"]
        ]
        ts = np.array([r["timestamp"] for r in recs])
        xy = np.array([r["translation"][:2] for r in recs])
        for d in range(2):
            assert np.allclose(np.interp(ts, ut, pos[:, d]), xy[:, d], atol=0.05)
        # speed: the distance between keyframes over 0.5 s (mid-interval CAN speed)
        mid = 0.5 * (ts[1:] + ts[:-1])
        speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / (np.diff(ts) * 1e-6)
        assert np.allclose(np.interp(mid, ut, vel), speed, atol=0.3)


def test_box_corners_land_on_the_object(synth_world, nusc):
    """Static boxes projected with the devkit's calibration (camera's own ego pose) cover the pixels the world
    renders for that object, and the JPEG there has the object's colour."""
    summary = synth_world.summary
    truth = {a.token: (sc, st, a) for sc in summary.scenes for st in sc.samples for a in st.annotations}
    agents = {(sc.name, ag.index): ag for sc in summary.scenes for ag in sc.world.agents}
    checked = 0
    for sample in nusc.sample[::3]:
        for ch in CAMERAS:
            sd_token = sample["data"][ch]
            path, boxes, K = nusc.get_sample_data(sd_token, box_vis_level=BoxVisibility.ALL)
            sd = nusc.get("sample_data", sd_token)
            image = cv2.cvtColor(cv2.imread(path), cv2.COLOR_BGR2RGB)
            for box in boxes:
                sc, st, ann = truth[box.token]
                agent = agents[(sc.name, ann.agent_index)]
                if np.linalg.norm(ann.velocity) > 0 or ann.visible_fraction < 0.97:
                    continue  # moving objects move between the LiDAR and camera timestamps; occluded ones are hidden
                corners = view_points(box.corners(), K, normalize=True)[:2].T  # (8, 2)
                hull = cv2.convexHull(corners.astype(np.float32)).reshape(-1, 2)
                if cv2.contourArea(hull) < 150:
                    continue
                ego = _pose(nusc.get("ego_pose", sd["ego_pose_token"]))
                frame = summary.render(sc.name, st.camera_times[ch], {ch: ego}, channels=[ch])
                ids = frame.ids[0]
                # every pixel of the object lies inside the projected hull (1.5 px tolerance) ...
                rr, cc = np.nonzero(ids == agent.index)
                assert len(rr) > 0
                dist = np.array(
                    [cv2.pointPolygonTest(hull, (float(c), float(r)), True) for r, c in zip(rr[::7], cc[::7])]
                )
                assert dist.min() > -1.5
                # ... and pixels well inside the hull (shrunk 20 % to its centroid) mostly show the object
                centre = hull.mean(0)
                inner = (centre + 0.8 * (hull - centre)).astype(np.int32)
                mask = np.zeros(ids.shape, np.uint8)
                cv2.fillConvexPoly(mask, inner, 1)
                inside = mask.astype(bool)
                assert (ids[inside] == agent.index).mean() > 0.8
                # JPEG colour: chromaticity of the object's pixels matches its base colour (shading scales it)
                px = image[inside & (ids == agent.index)].astype(np.float64)
                chroma = px.mean(0) / max(px.mean(0).sum(), 1)
                base = np.array(agent.colour, np.float64)
                assert np.abs(chroma - base / base.sum()).max() < 0.06
                checked += 1
    assert checked >= 5


def test_lidar_points_project_onto_the_same_surface(synth_world, nusc):
    summary = synth_world.summary
    checked = 0
    for sc in summary.scenes[:2]:
        st = sc.samples[4]
        lidar_sd = nusc.get("sample_data", st.lidar_token)
        pc = LidarPointCloud.from_file(str(synth_world.dataroot / lidar_sd["filename"]))
        raw = np.fromfile(str(synth_world.dataroot / lidar_sd["filename"]), np.float32).reshape(-1, 5)
        assert set(np.unique(raw[:, 4])) <= set(range(32))
        # the same sweep, re-cast from the truth, tells which surface each point hit
        pts, hit = summary.lidar(sc.name, st.time, st.ego_pose)
        assert np.array_equal(pts, raw)
        cs = nusc.get("calibrated_sensor", lidar_sd["calibrated_sensor_token"])
        l2w = _pose(nusc.get("ego_pose", lidar_sd["ego_pose_token"])) @ _pose(cs)
        world = l2w[:3, :3] @ pc.points[:3] + l2w[:3, 3:4]
        ground = hit == 0
        gx, gy, z0 = sc.world.ground
        assert np.abs(world[2, ground] - (gx * world[0, ground] + gy * world[1, ground] + z0)).max() < 1e-3
        for ch in CAMERAS:
            sd = nusc.get("sample_data", st.camera_tokens[ch])
            ccs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            ego = _pose(nusc.get("ego_pose", sd["ego_pose_token"]))
            w2c = np.linalg.inv(ego @ _pose(ccs))
            cam = w2c[:3, :3] @ world + w2c[:3, 3:4]
            uv = view_points(cam, np.array(ccs["camera_intrinsic"]), normalize=True)[:2]
            W, H = sd["width"], sd["height"]
            u, v = np.round(uv).astype(int)
            static = np.array([hit_i <= 0 or not _moving(sc, hit_i) for hit_i in hit])
            ok = (cam[2] > 1.0) & (u >= 0) & (u < W) & (v >= 0) & (v < H) & static
            frame = summary.render(sc.name, st.camera_times[ch], {ch: ego}, channels=[ch])
            # points hidden from the camera's other viewpoint (a closer surface at their pixel) are not compared
            seen = np.zeros_like(ok)
            seen[ok] = frame.depth[0][v[ok], u[ok]] > 0.97 * cam[2, ok]
            # most of the rest must be seen: all but those behind an agent next to the ego (a car beside the
            # camera hides what the roof LiDAR sees over it)
            behind_agent = np.zeros_like(ok)
            behind_agent[ok] = (frame.ids[0][v[ok], u[ok]] > 0) & ~seen[ok]
            assert seen.sum() > 0.7 * (ok & ~behind_agent).sum()
            ok &= seen
            d_img = frame.depth[0][v[ok], u[ok]]
            id_img = frame.ids[0][v[ok], u[ok]]
            same = id_img == hit[ok]
            rel = np.abs(d_img - cam[2, ok]) / cam[2, ok]
            # points can be hidden from the camera (other viewpoint) or sit on a pixel edge: most agree exactly
            assert same.mean() > 0.85
            assert np.median(rel[same]) < 0.01 and (rel[same] < 0.05).mean() > 0.9
            checked += int(ok.sum())
    assert checked > 5000


def _moving(sc, index: int) -> bool:
    return any(a.index == index and a.track is not None for a in sc.world.agents)


def test_lidar_returns_inside_annotated_boxes(synth_world, nusc):
    summary = synth_world.summary
    n_boxes = n_points = 0
    for sc in summary.scenes:
        for st in sc.samples[::4]:
            sd = nusc.get("sample_data", st.lidar_token)
            path, boxes, _ = nusc.get_sample_data(st.lidar_token)
            pts = LidarPointCloud.from_file(path).points[:3]
            _, hit = summary.lidar(sc.name, st.time, st.ego_pose)
            index = {a.token: a.agent_index for a in st.annotations}
            nbr = {a.token: a.num_lidar_pts for a in st.annotations}
            for box in boxes:
                own = hit == index[box.token]
                assert own.sum() == nbr[box.token]
                # the devkit counts exactly the object's own returns in its (slightly larger) annotated box
                inside = points_in_box(box, pts)
                assert np.array_equal(inside, own), (int(inside.sum()), int(own.sum()))
                n_boxes += 1
                n_points += int(own.sum())
            del sd
    assert n_boxes > 30 and n_points > 1000


def test_visibility_levels():
    assert [visibility_level(f) for f in (0.0, 0.39, 0.4, 0.41, 0.6, 0.61, 0.8, 0.81, 1.0)] == [
        1,
        1,
        1,
        2,
        2,
        3,
        3,
        4,
        4,
    ]


def test_visibility_from_what_cameras_see(synth_world, nusc):
    """Objects with visibility 4 are mostly unoccluded in the id buffers of the six cameras; objects nobody sees
    have visibility 1; per-annotation num_radar_pts is 0 (no radar is simulated)."""
    summary = synth_world.summary
    levels = [a.visibility for sc in summary.scenes for st in sc.samples for a in st.annotations]
    assert {1, 4} <= set(levels)
    for ann in nusc.sample_annotation:
        assert ann["num_radar_pts"] == 0
    sc = summary.scenes[1]
    st = sc.samples[6]
    frame = summary.render(sc.name, [st.camera_times[c] for c in CAMERAS], st.camera_poses)
    counts = np.bincount(np.clip(frame.ids.ravel(), 0, None), minlength=200)
    for a in st.annotations:
        seen = counts[a.agent_index]
        proj = frame.projected.get(a.agent_index, 0)
        if seen == 0:
            assert a.visibility == 1
        assert a.visibility == visibility_level(seen / proj if proj else 0.0)


def test_scenarios_and_lidar_sweeps(synth_world_scenarios):
    w = synth_world_scenarios
    nusc = NuScenes(w.version, str(w.dataroot), verbose=False)
    by_name = {s.name: s for s in w.summary.scenes}
    for sc in nusc.scene:
        truth = by_name[sc["name"]]
        samples = [s for s in nusc.sample if s["scene_token"] == sc["token"]]
        assert len(samples) == 12
        poses = [
            nusc.get("ego_pose", nusc.get("sample_data", s["data"]["LIDAR_TOP"])["ego_pose_token"])
            for s in samples
        ]
        first = _pose(poses[0])
        local = np.array([(np.linalg.inv(first) @ np.r_[p["translation"], 1])[:3] for p in poses])
        yaw_end = (
            Quaternion(poses[-1]["rotation"]).yaw_pitch_roll[0]
            - Quaternion(poses[0]["rotation"]).yaw_pitch_roll[0]
        )
        yaw_end = (yaw_end + np.pi) % (2 * np.pi) - np.pi
        # the grid's own headings (the town's warp bends roads and skews crossings in the world): the directions
        # of the first and the last keyframe step in grid coordinates
        g = w.summary.city.bend.inverse(np.array([p["translation"][:2] for p in poses]))
        h0, h1 = (np.arctan2(*(b - a)[::-1]) for a, b in ((g[0], g[1]), (g[-2], g[-1])))
        yaw_end = (h1 - h0 + np.pi) % (2 * np.pi) - np.pi
        if truth.scenario == "straight":
            # straight along a road of the grid: a line in grid coordinates
            d = (g[-1] - g[0]) / np.linalg.norm(g[-1] - g[0])
            lateral = (g - g[0]) @ np.array([-d[1], d[0]])
            assert np.abs(lateral).max() < 0.05 and min(np.abs(d)) < 1e-6  # along an axis of the grid
            steps = np.linalg.norm(np.diff(local, axis=0), axis=1)
            assert np.allclose(steps, steps[0], atol=1e-3) and steps[0] > 1.0  # constant speed, no stop
        elif truth.scenario == "left_turn":
            assert abs(yaw_end - np.pi / 2) < 0.05 and local[-1, 1] > 5
        else:
            assert abs(yaw_end + np.pi / 2) < 0.05 and local[-1, 1] < -5
        # one intermediate sweep per keyframe interval, with its own ego pose, linked in time order
        lidar = [
            sd
            for sd in nusc.sample_data
            if sd["channel"] == "LIDAR_TOP"
            and nusc.get("sample", sd["sample_token"])["scene_token"] == sc["token"]
        ]
        assert len(lidar) == 24 and sum(not sd["is_key_frame"] for sd in lidar) == 12
        tok = nusc.get("sample", sc["first_sample_token"])["data"]["LIDAR_TOP"]
        while nusc.get("sample_data", tok)["prev"]:
            tok = nusc.get("sample_data", tok)["prev"]
        chain, prev_ts = 0, -1
        while tok:
            sd = nusc.get("sample_data", tok)
            assert sd["timestamp"] > prev_ts and (w.dataroot / sd["filename"]).stat().st_size % 20 == 0
            ep = nusc.get("ego_pose", sd["ego_pose_token"])
            assert ep["timestamp"] == sd["timestamp"]
            prev_ts, tok, chain = sd["timestamp"], sd["next"], chain + 1
            if not sd["is_key_frame"]:
                assert sd["filename"].startswith("sweeps/LIDAR_TOP/")
        assert chain == 24


def test_determinism(tmp_path):
    """Two generations with the same seed write the same bytes; another seed differs."""
    kw = dict(
        version="v1.0-mini",
        n_scenes=2,
        samples_per_scene=2,
        image_size=(160, 90),
        lidar_sweeps=1,
        lidar_azimuths=256,
    )
    t0 = time.time()
    generate_world(tmp_path / "a", seed=3, **kw)
    generate_world(tmp_path / "b", seed=3, **kw)
    generate_world(tmp_path / "c", seed=4, **kw)
    print(f"\n3 tiny worlds in {time.time() - t0:.1f} s")
    files_a = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) > 30
    for rel in files_a:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    assert (tmp_path / "a" / "v1.0-mini" / "sample.json").read_bytes() != (
        tmp_path / "c" / "v1.0-mini" / "sample.json"
    ).read_bytes()
    assert not (tmp_path / "a.tmp-synth").exists()


def test_lane_graph_with_the_devkit(synth_world, synth_world_scenarios):
    """Lanes end at the stop lines; lane connectors run through every intersection; the devkit's lane API works
    on them, and the ego drives on the lane graph: every keyframe pose lies on a lane or connector whose centre
    line passes through it with the ego's heading."""
    from nuscenes.map_expansion import arcline_path_utils
    from nuscenes.map_expansion.utils import get_disconnected_lanes
    from shapely.geometry import Point

    city = synth_world.summary.city
    nx, ny = city.shape
    L = city.lanes
    nmap = NuScenesMap(str(synth_world.dataroot), "boston-seaport")
    # by hand: nx + ny roads, each cut by the other axis' roads into segments (two stubs to the edge), minus the
    # closed ones, 2 x lanes lanes per segment; per intersection and open arm an approach with a stop line and a
    # light, and per approach: each lane into each open exit (straight, left, right), plus a left turn into
    # the next lane out and a right turn into the next lane in; a road block (and parking strip) per segment side
    segments = nx * (ny + 1) + ny * (nx + 1) - len(city.closed)
    arms = {(i, j): [city.arm_open(i, j, d) for d in range(4)] for i in range(nx) for j in range(ny)}
    approaches = connectors = 0
    for a in arms.values():
        for d in range(4):  # heading d: the vehicle comes in from side (d + 2) % 4
            if not a[(d + 2) % 4]:
                continue
            exits = {t: a[(d + k) % 4] for t, k in (("S", 0), ("L", 1), ("R", 3))}
            approaches += 1
            connectors += L * sum(exits.values()) + (L - 1) * (exits["L"] + exits["R"])
    assert len(nmap.lane) == 2 * L * segments and len(nmap.lane_connector) == connectors
    assert len(nmap.stop_line) == len(nmap.traffic_light) == approaches
    assert len(nmap.road_block) == 2 * segments
    assert len(nmap.carpark_area) == (2 * segments if city.parking > 0 else 0)
    assert set(nmap.connectivity) == {r["token"] for r in nmap.lane + nmap.lane_connector}
    assert get_disconnected_lanes(nmap) == []
    for st in nmap.stop_line:
        assert st["stop_line_type"] == "TRAFFIC_LIGHT" and len(st["cue"]) == 1
    # every connector continues its incoming lane's end pose and ends where its outgoing lane starts
    for rec in nmap.lane_connector[::7]:
        poses = np.array(nmap.discretize_lanes([rec["token"]], 0.25)[rec["token"]])
        (inc,), (out,) = nmap.get_incoming_lane_ids(rec["token"]), nmap.get_outgoing_lane_ids(rec["token"])
        end = nmap.get_arcline_path(inc)[-1]["end_pose"]
        start = nmap.get_arcline_path(out)[0]["start_pose"]
        assert np.hypot(*(poses[0, :2] - end[:2])) < 1e-6 and np.hypot(*(poses[-1, :2] - start[:2])) < 0.05
        # exact on a straight town; a bent one's lanes are chains of circular arcs through the bent centre line,
        # whose end headings agree to the arcs' second-order error
        tol = 1e-6 if city.warp is None else 1e-4
        assert abs((poses[-1, 2] - start[2] + np.pi) % (2 * np.pi) - np.pi) < tol
        assert rec["token"] in nmap.get_outgoing_lane_ids(inc)
    checked = 0
    for w in (synth_world, synth_world_scenarios):
        nmap = NuScenesMap(str(w.dataroot), "boston-seaport")  # each world its own town
        for sc in w.summary.scenes:
            for st in sc.samples:
                x, y = st.ego_pose[:2, 3]
                yaw = np.arctan2(st.ego_pose[1, 0], st.ego_pose[0, 0])
                near = nmap.get_records_in_patch(
                    (x - 0.5, y - 0.5, x + 0.5, y + 0.5), ["lane", "lane_connector"]
                )
                toks = [
                    t
                    for layer, ts in near.items()
                    for t in ts
                    if nmap.extract_polygon(nmap.get(layer, t)["polygon_token"]).covers(Point(x, y))
                ]
                assert toks, (
                    sc.name,
                    st.index,
                    x,
                    y,
                )  # on a lane or a connector (boundary: where a lane ends)
                # ... whose centre line passes through the pose with the ego's heading
                best = []
                for tok in toks:
                    poses = np.array(arcline_path_utils.discretize_lane(nmap.get_arcline_path(tok), 0.1))
                    k = np.argmin(np.hypot(poses[:, 0] - x, poses[:, 1] - y))
                    best.append(
                        (
                            np.hypot(poses[k, 0] - x, poses[k, 1] - y),
                            abs((poses[k, 2] - yaw + np.pi) % (2 * np.pi) - np.pi),
                        )
                    )
                assert any(d < 0.1 and a < 0.03 for d, a in best), (sc.name, st.index, best)
                checked += 1
    assert checked == 4 * 16 + 3 * 12
