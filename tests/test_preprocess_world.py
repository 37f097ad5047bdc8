"""Preprocess + dataset against the synthetic world's own truth (boxes, map polygons, poses, rendered depth)."""

import math

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon
from shapely.ops import unary_union

from stp3.data import cache
from stp3.data.dataset import SequenceDataset
from stp3.geometry import LEFT, RIGHT, BEVGrid, flat_pose_matrix, invert_pose, yaw_quaternion


def flat(T):
    """Truth 4x4 -> yaw-only pose (the synthetic world is planar already; this keeps the test frame-exact)."""
    return flat_pose_matrix(yaw_quaternion(math.atan2(T[1, 0], T[0, 0])), T[:3, 3])


def truth_footprint(ann, world_to_frame):
    """Shapely footprint of a truth annotation (world) in a frame. size is (width, length, height)."""
    w, length = ann.size[0], ann.size[1]
    c, s = math.cos(ann.yaw), math.sin(ann.yaw)
    local = np.array([[length / 2, w / 2], [-length / 2, w / 2], [-length / 2, -w / 2], [length / 2, -w / 2]])
    world = local @ np.array([[c, -s], [s, c]]).T + ann.translation[:2]
    pts = np.c_[world, np.zeros(4), np.ones(4)] @ world_to_frame.T
    return Polygon(pts[:, :2])


def cells_inside(grid: BEVGrid, geom):
    centres = grid.cell_centers()
    return shapely.contains_xy(geom, centres[..., 0], centres[..., 1])


def iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def is_vehicle(ann):
    return ann.category.startswith("vehicle.")


def fully_inside(grid, poly, margin=1.0):
    x0, y0, x1, y1 = poly.bounds
    return (
        x0 > grid.x_bound[0] + margin
        and x1 < grid.x_bound[1] - margin
        and y0 > grid.y_bound[0] + margin
        and y1 < grid.y_bound[1] - margin
    )


@pytest.fixture(scope="module")
def readers(synth_cache):
    m = cache.read_manifest(synth_cache.cache_dir)
    return {n: cache.SceneReader(synth_cache.cache_dir / s["file"]) for n, s in m["scenes"].items()}


def test_all_scenes_cached_and_checked(synth_cache, readers):
    world = synth_cache.world
    assert set(readers) == {s.name for s in world.scenes}
    for s in world.scenes:
        r = readers[s.name]
        assert r.n == len(s.samples) and r.attrs["split"] == s.split
        assert list(r.arrays["sample_token"]) == [x.token for x in s.samples]
    assert all(res.ok for res in cache.check_cache(synth_cache.cache_dir))


def test_vehicle_masks_match_truth_boxes_own_frame(synth_cache, readers):
    grid = BEVGrid.from_config(synth_cache.cfg.bev)
    n_checked = 0
    for s in synth_cache.world.scenes:
        r = readers[s.name]
        tok2id = {t: k + 1 for k, t in enumerate(r.arrays["instance_token"])}
        for i, st in enumerate(s.samples):
            w2e = invert_pose(flat(st.ego_pose))
            inst = r.raster("instance", i)
            polys = [(a, truth_footprint(a, w2e)) for a in st.annotations if is_vehicle(a)]
            for a, poly in polys:
                others = [p for b, p in polys if b is not a and p.intersects(poly)]
                if not fully_inside(grid, poly) or others:
                    continue
                truth = cells_inside(grid, poly)
                if truth.sum() < 4:
                    continue
                assert iou(inst == tok2id[a.instance_token], truth) >= 0.95, (s.name, i, a.instance_token)
                n_checked += 1
    assert n_checked >= 10


def test_window_labels_in_present_frame_match_truth(synth_cache):
    import copy

    cfg = copy.deepcopy(synth_cache.cfg)
    cfg.data.filter_invisible_vehicles = False  # compare every truth box
    ds = SequenceDataset(synth_cache.cache_dir, cfg, "train", planning=False)
    grid = BEVGrid.from_config(cfg.bev)
    world = synth_cache.world
    n_checked = n_windows = 0
    for idx in range(0, len(ds), 3):
        b = ds[idx]
        sc = next(s for s in world.scenes if s.name == b["scene"])
        p = next(k for k, st in enumerate(sc.samples) if st.token == b["sample_token"])
        w2p = invert_pose(flat(sc.samples[p].ego_pose))
        n_windows += 1
        for t in range(ds.S):
            st = sc.samples[p - ds.R + 1 + t]
            polys = [(a, truth_footprint(a, w2p)) for a in st.annotations if is_vehicle(a)]
            inst = b["instance"][t].numpy()
            union = np.zeros(grid.size, bool)
            for _, poly in polys:
                union |= cells_inside(grid, poly)
            assert iou(inst > 0, union) >= 0.95 or union.sum() == 0
            for a, poly in polys:
                if not fully_inside(grid, poly) or any(q.intersects(poly) for c, q in polys if c is not a):
                    continue
                truth = cells_inside(grid, poly)
                if truth.sum() < 4:
                    continue
                ids, counts = np.unique(inst[truth], return_counts=True)
                k = ids[np.argmax(counts)]
                assert k > 0 and iou(inst == k, truth) >= 0.95
                n_checked += 1
    assert n_windows >= 2 and n_checked >= 10


def test_instance_ids_stable_and_centre_flow(synth_cache):
    """In a window, one truth instance keeps one id; centerness peaks at its centre; centre + flow lands on the
    next frame's truth centre."""
    import copy

    cfg = copy.deepcopy(synth_cache.cfg)
    cfg.data.filter_invisible_vehicles = False
    ds = SequenceDataset(synth_cache.cache_dir, cfg, "train")
    grid = BEVGrid.from_config(cfg.bev)
    world = synth_cache.world
    checked_flow = checked_ids = 0
    for idx in range(0, len(ds), 4):
        b = ds[idx]
        sc = next(s for s in world.scenes if s.name == b["scene"])
        p = next(k for k, st in enumerate(sc.samples) if st.token == b["sample_token"])
        w2p = invert_pose(flat(sc.samples[p].ego_pose))
        frames = [sc.samples[p - ds.R + 1 + t] for t in range(ds.S)]
        by_inst: dict = {}
        for t, st in enumerate(frames):
            polys = [(a, truth_footprint(a, w2p)) for a in st.annotations if is_vehicle(a)]
            for a, poly in polys:
                if fully_inside(grid, poly, 2.0) and not any(
                    q.intersects(poly) for c, q in polys if c is not a
                ):
                    by_inst.setdefault(a.instance_token, {})[t] = poly
        for tok, seen in by_inst.items():
            ids = set()
            for t, poly in seen.items():
                truth = cells_inside(grid, poly)
                if truth.sum() < 4:
                    continue
                inst = b["instance"][t].numpy()
                vals, counts = np.unique(inst[truth], return_counts=True)
                ids.add(int(vals[np.argmax(counts)]))
                # centerness maximum over the instance's cells sits at its centre (within a cell)
                cen = b["centerness"][t, 0].numpy()
                m = inst == vals[np.argmax(counts)]
                peak = np.argwhere(m & (cen == cen[m].max()))[0]
                c = np.array(poly.centroid.coords[0])
                centre_cells = (c - grid.lower[:2]) / grid.resolution[:2] - 0.5
                assert np.abs(peak - centre_cells).max() <= 1.0
                if t + 1 in seen and t + 1 < ds.S:
                    cells = np.argwhere(m)
                    off = b["offset"][t].numpy()[:, m].T
                    flow = b["flow"][t].numpy()[:, m].T
                    nxt = np.array(seen[t + 1].centroid.coords[0])
                    nxt_cells = (nxt - grid.lower[:2]) / grid.resolution[:2] - 0.5
                    land = cells + off + flow
                    assert np.abs(land - nxt_cells).max() <= 1.0
                    checked_flow += 1
            if len(ids):
                assert len(ids) == 1, tok
                checked_ids += len(seen) > 1
    assert checked_ids >= 3 and checked_flow >= 5


def test_drivable_area_matches_map_polygons(synth_cache, readers):
    """A cell is drivable iff its centre lies in the truth polygons; cells whose centre is within 0.15 m of a
    polygon edge are not judged (the devkit rounds vertices to its canvas pixels)."""
    cfg = synth_cache.cfg
    grid = BEVGrid.from_config(cfg.bev)
    layer = cfg.data.hdmap_layers.index("drivable_area")
    drivable = unary_union(synth_cache.world.map_layer("drivable_area"))
    edges = drivable.boundary
    n_judged = 0
    for s in synth_cache.world.scenes[:2]:
        r = readers[s.name]
        for i in (0, len(s.samples) - 1):
            pose = flat(s.samples[i].ego_pose)
            c = grid.cell_centers().reshape(-1, 2)
            w = np.c_[c, np.zeros(len(c)), np.ones(len(c))] @ pose.T
            truth = shapely.contains_xy(drivable, w[:, 0], w[:, 1]).reshape(grid.size)
            judged = (shapely.distance(edges, shapely.points(w[:, 0], w[:, 1])) > 0.15).reshape(grid.size)
            got = r.hdmap(i)[layer].astype(bool)
            assert truth[judged].any() and (~truth[judged]).any()
            assert (got[judged] == truth[judged]).mean() >= 0.998, (s.name, i)
            assert iou(got, truth) >= 0.9
            n_judged += judged.sum()
    assert n_judged > 0.8 * 4 * grid.size[0] * grid.size[1]


def test_egomotion_composes_to_pose_difference(synth_cache, readers):
    s = synth_cache.world.scenes[0]
    r = readers[s.name]
    fe = r.arrays["future_egomotion"]
    acc = np.eye(4)
    for k in range(len(s.samples) - 1):
        acc = fe[k] @ acc
        truth = invert_pose(flat(s.samples[k + 1].ego_pose)) @ flat(s.samples[0].ego_pose)
        np.testing.assert_allclose(acc, truth, atol=1e-6)
    np.testing.assert_allclose(fe[-1], np.eye(4))


def test_extrinsics_fold_the_camera_pose(synth_cache, readers):
    """camera -> sample ego = inv(LiDAR ego pose) @ camera ego pose (own timestamp) @ calibration (truth rig)."""
    s = synth_cache.world.scenes[0]
    r = readers[s.name]
    for i in (0, 3):
        st = s.samples[i]
        for j, cam in enumerate(synth_cache.cfg.image.cameras):
            truth = invert_pose(flat(st.ego_pose)) @ st.camera_poses[cam] @ s.rig.cam_to_ego[cam]
            np.testing.assert_allclose(r.arrays["camera/extrinsics"][i, j], truth, atol=1e-4)


def test_trajectory_and_command_scenarios(synth_world_scenarios, tmp_path_factory):
    from data_tools.preprocess import PreprocessOptions, run_preprocess
    from stp3.config import load_config

    cfg = load_config("tiny")
    out = tmp_path_factory.mktemp("scen_cache")
    world = synth_world_scenarios.summary
    run_preprocess(
        cfg,
        PreprocessOptions(
            dataroot=str(world.dataroot),
            version=world.version,
            out=str(out),
            splits=("train", "val"),
            progress=False,
        ),
    )
    seen = {}
    for split in ("train", "val"):
        try:
            ds = SequenceDataset(out, cfg, split, planning=True, images="none")
        except Exception:
            continue
        for idx in range(len(ds)):
            b = ds[idx]
            sc = next(s for s in world.scenes if s.name == b["scene"])
            p = next(k for k, st in enumerate(sc.samples) if st.token == b["sample_token"])
            # truth trajectory from the world's own poses
            P = flat(sc.samples[p].ego_pose)
            truth = []
            for k in range(1, cfg.planning.horizon + 1):
                rel = invert_pose(P) @ flat(sc.samples[p + k].ego_pose)
                truth.append([rel[0, 3], rel[1, 3], math.atan2(rel[1, 0], rel[0, 0])])
            truth = np.array(truth)
            np.testing.assert_allclose(b["gt_trajectory"].numpy(), truth, atol=1e-3)
            seen.setdefault(sc.scenario, []).append((b, truth))
    straight = seen.get("straight", [])
    assert straight
    sc = next(s for s in world.scenes if s.scenario == "straight")
    for b, _ in straight:
        traj = b["gt_trajectory"].numpy()
        assert np.abs(traj[:, 1]).max() < 0.2 and np.abs(traj[:, 2]).max() < 0.02
        # spacing = distance driven between keyframes, from the world's own speed profile (trapezoid rule)
        p = next(k for k, st in enumerate(sc.samples) if st.token == b["sample_token"])
        times = np.array([sc.samples[p + k].time for k in range(cfg.planning.horizon + 1)])
        v = sc.world.ego_state(times)["speed"]
        expect = 0.5 * (v[1:] + v[:-1]) * np.diff(times)
        gaps = np.diff(np.r_[0.0, traj[:, 0]])
        np.testing.assert_allclose(gaps, expect, rtol=0.05, atol=0.05)
        assert int(b["command"]) == 1
    cmds = {sc: {int(b["command"]) for b, _ in v} for sc, v in seen.items()}
    assert LEFT in cmds.get("left_turn", set())
    assert RIGHT in cmds.get("right_turn", set())


def test_pseudo_depth_matches_rendered_surface(synth_cache, readers):
    world = synth_cache.world
    s = world.scenes[0]
    r = readers[s.name]
    st = s.samples[2]
    cams = synth_cache.cfg.image.cameras
    frame = world.renderer.cameras(s.world, [st.camera_times[c] for c in cams], st.camera_poses, s.rig, cams)
    n_ok = n_all = 0
    for j in range(len(cams)):
        uvd = r.depth_points(2, j)
        assert len(uvd) > 50
        truth = frame.depth[j]
        u, v = np.floor(uvd[:, 0]).astype(int), np.floor(uvd[:, 1]).astype(int)
        # skip depth edges (silhouettes), where a pixel mixes two surfaces
        pad = np.pad(truth, 1, mode="edge")
        nb = np.stack(
            [
                pad[1 + dy : 1 + dy + truth.shape[0], 1 + dx : 1 + dx + truth.shape[1]]
                for dy in (-1, 0, 1)
                for dx in (-1, 0, 1)
            ]
        )
        smooth = (nb.max(0) - nb.min(0)) <= 0.05 * np.maximum(truth, 1e-3)
        # and parallax: a point the roof LiDAR sees over an agent beside the ego that hides it from the camera (the
        # camera's pixel shows the agent, nearer than the point); the pseudo depth keeps such points, as nuScenes'
        hidden = (frame.ids[j][v, u] > 0) & (truth[v, u] < uvd[:, 2] * 0.98)
        keep = smooth[v, u] & (truth[v, u] > 0) & ~hidden
        rel = np.abs(uvd[keep, 2] - truth[v[keep], u[keep]]) / truth[v[keep], u[keep]]
        n_ok += int((rel <= 0.02).sum())
        n_all += int(keep.sum())
    assert n_all > 500 and n_ok / n_all >= 0.97


def test_scenario_label_survives_into_the_cache(synth_cache, readers):
    """preprocess copies the scene description and its scenario label into each scene file's attrs."""
    from stp3.metrics.breakdown import parse_description

    for s in synth_cache.world.scenes:
        attrs = readers[s.name].attrs
        assert attrs["scenario"] == s.scenario
        assert parse_description(attrs["description"])["scenario"] == s.scenario
