"""Towns differ: every world seed draws its own road layout, named towns are fixed layouts split into training and
held-out ones, and every town is a valid nuScenes map (the devkit's loaders, a connected lane graph, masks equal
to the town's own definition of its roads) on which the expert drives every scenario with a full score."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from fixtures_world import drivable_truth, grid_tolerance
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.map_expansion.utils import get_disconnected_lanes

from data_tools.closed_loop.agents import make_agent
from data_tools.closed_loop.engine import run_route
from data_tools.closed_loop.world_adapter import WorldError, make_route, open_world, parse_world_spec
from data_tools.synthetic.mapexpansion import map_expansion
from data_tools.synthetic.mapgeom import build_map, rasterize_polygons
from data_tools.synthetic.towns import (
    HELDOUT_TOWNS,
    TOWNS,
    TRAIN_TOWNS,
    check_held_out,
    check_town,
    town_city,
)
from data_tools.synthetic.truth import Tokens
from data_tools.synthetic.world import LAYOUT_RANGES
from stp3.config import load_config
from stp3.errors import UserError

RES = 0.5
ROOT = Path(__file__).resolve().parents[1]


def _drivable(city, size: float) -> np.ndarray:
    """The map's drivable area rasterised on a common canvas of side ``size`` (rows = y)."""
    n = int(round(size / RES))
    return rasterize_polygons(build_map(city).polygons("drivable_area"), (n, n), RES).astype(bool)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def test_world_seeds_draw_different_towns():
    cities = [town_city(seed) for seed in range(6)]
    size = max(c.size for c in cities)
    masks = [_drivable(c, size) for c in cities]
    for a in range(len(cities)):
        for b in range(a + 1, len(cities)):
            assert _iou(masks[a], masks[b]) < 0.8, (a, b)
    assert len({c.lanes for c in cities}) >= 2
    assert len({c.shape for c in cities}) >= 2 and len({c.lane_width for c in cities}) == len(cities)
    # within the documented ranges; some towns have closed segments (T-junctions), some no parking strips
    R = LAYOUT_RANGES
    for c in cities:
        assert R["lanes"][0] <= c.lanes <= R["lanes"][1]
        assert all(R["roads"][0] <= n <= R["roads"][1] for n in c.shape)
        blocks = np.concatenate([np.diff(c.xs), np.diff(c.ys)])
        assert blocks.min() >= R["block"][0] - 1e-6 and blocks.max() <= R["block"][1] + 1e-6
        assert len(np.unique(blocks.round(1))) > 1  # irregular spacing
    assert any(c.closed for c in cities)


def test_named_towns_are_fixed_and_the_held_out_ones_are_new():
    assert set(TRAIN_TOWNS) | set(HELDOUT_TOWNS) == set(TOWNS) and not set(TRAIN_TOWNS) & set(HELDOUT_TOWNS)
    a, b = town_city(0, "eastleigh"), town_city(7, "eastleigh")  # the world seed does not move the roads
    assert (a.xs, a.ys, a.lanes, a.closed) == (b.xs, b.ys, b.lanes, b.closed) and a.town == "eastleigh"
    assert [x.center.tolist() for x in a.buildings] == [x.center.tolist() for x in b.buildings]
    cities = {t: town_city(0, t) for t in TOWNS}
    size = max(c.size for c in cities.values())
    masks = {t: _drivable(c, size) for t, c in cities.items()}
    for h in HELDOUT_TOWNS:
        for t in TRAIN_TOWNS:
            assert _iou(masks[h], masks[t]) < 0.8, (h, t)
    assert {cities[t].lanes for t in TRAIN_TOWNS} == {1, 2, 3}  # training covers every lane count
    assert check_town("Eastleigh") == "eastleigh" and check_town(None) is None
    with pytest.raises(UserError, match="unknown town 'atlantis'"):
        check_town("atlantis")
    check_held_out(["ashford", "brookfield"], ["eastleigh"])
    with pytest.raises(UserError, match="ashford"):
        check_held_out(["ashford"], ["eastleigh", "ashford"])


def test_world_spec_names_a_town():
    assert parse_world_spec("synthetic:3:fairhaven") == ("synthetic", 3, None, "fairhaven")
    assert parse_world_spec("synthetic:3") == ("synthetic", 3, None, None)
    with pytest.raises(WorldError, match="unknown town"):
        parse_world_spec("synthetic:3:atlantis")
    with pytest.raises(WorldError, match="synthetic:SEED:TOWN"):
        parse_world_spec("synthetic:3:fairhaven:x")


@pytest.mark.parametrize("town", list(TOWNS))
def test_every_town_is_a_valid_map_for_the_devkit(town, tmp_path):
    city = town_city(0, town)
    m = build_map(city)
    (tmp_path / "maps" / "expansion").mkdir(parents=True)
    blob = map_expansion(m, Tokens(0))
    (tmp_path / "maps" / "expansion" / "boston-seaport.json").write_text(json.dumps(blob))
    nmap = NuScenesMap(str(tmp_path), "boston-seaport")
    assert get_disconnected_lanes(nmap) == []
    tokens = [r["token"] for r in nmap.lane + nmap.lane_connector]
    assert set(nmap.connectivity) == set(tokens)
    poses = nmap.discretize_lanes(tokens, 0.5)
    assert all(len(p) >= 2 for p in poses.values())
    # every lane continues into a connector and every connector into a lane: no dead ends but the canvas edge
    S = city.size

    def at_edge(pose):
        return min(pose[0], pose[1], S - pose[0], S - pose[1]) < 1e-6

    for rec in nmap.lane + nmap.lane_connector:
        arc = nmap.get_arcline_path(rec["token"])
        if not at_edge(arc[-1]["end_pose"]):
            assert nmap.get_outgoing_lane_ids(rec["token"]), rec["token"]
        if not at_edge(arc[0]["start_pose"]):
            assert nmap.get_incoming_lane_ids(rec["token"]), rec["token"]
    # the devkit's drivable mask equals the town's own definition of its roads, away from the edges
    xs, ys = city.road_coords
    c = (float(xs[1]), float(ys[1]))
    mask = nmap.get_map_mask((c[0], c[1], 120.0, 120.0), 0.0, ["drivable_area"], (240, 240))[0].astype(bool)
    gx = c[0] - 60 + (np.arange(240) + 0.5) * 0.5
    gy = c[1] - 60 + (np.arange(240) + 0.5) * 0.5
    X, Y = np.meshgrid(gx, gy)
    G = city.bend.inverse(np.stack([X, Y], -1))  # the roads are straight in grid coordinates
    X, Y = G[..., 0], G[..., 1]
    truth = drivable_truth(city, X, Y)
    dx = np.min(np.abs(X[..., None] - xs), -1)
    dy = np.min(np.abs(Y[..., None] - ys), -1)
    hw = city.half_width
    tol = grid_tolerance(city, 0.75)
    margin = (np.abs(dx - hw) > tol) & (np.abs(dy - hw) > tol)
    assert np.array_equal(mask[margin], truth[margin])


def test_bent_towns_have_curved_roads_crossing_off_square(tmp_path):
    """Read back through the devkit: a bent town's lanes turn along their length (curved roads) and two crossing
    roads meet off 90 degrees; a straight town's lanes do not turn. The warp is invertible and fixes the border."""
    bent = [t for t in TOWNS if town_city(0, t).warp is not None]
    straight = [t for t in TOWNS if town_city(0, t).warp is None]
    assert bent and straight  # both kinds among the named towns
    for town, want_bent in ((bent[0], True), (straight[0], False)):
        city = town_city(0, town)
        root = tmp_path / town
        (root / "maps" / "expansion").mkdir(parents=True)
        blob = map_expansion(build_map(city), Tokens(0))
        (root / "maps" / "expansion" / "boston-seaport.json").write_text(json.dumps(blob))
        nmap = NuScenesMap(str(root), "boston-seaport")
        poses = nmap.discretize_lanes([r["token"] for r in nmap.lane], 0.5)
        turn = [
            abs(np.unwrap(np.array(p)[:, 2])[-1] - np.array(p)[0, 2]) for p in poses.values() if len(p) > 20
        ]
        if want_bent:
            assert max(turn) > np.radians(2.0), town
        else:
            assert max(turn) < 1e-6, town
        # crossing angles: heading of every lane near each inner node, folded onto [0, 90) degrees
        heads = np.array([p[0][2] for p in poses.values()])
        fold = np.degrees(np.remainder(heads, np.pi / 2))
        off = np.minimum(fold, 90 - fold)
        assert (off.max() > 1.0) == want_bent, town
    w = town_city(0, bent[0]).bend
    rng = np.random.default_rng(0)
    p = rng.uniform(0, w.size, (500, 2))
    assert np.abs(w.inverse(w(p)) - p).max() < 1e-6
    edge = np.array([[0.0, 50.0], [w.size, 80.0], [120.0, 0.0], [200.0, w.size]])
    assert np.abs(w(edge) - edge).max() < 1e-9


@pytest.mark.parametrize(
    "town", [pytest.param(t, marks=[] if t == "fairhaven" else pytest.mark.slow) for t in TOWNS]
)
def test_expert_scores_100_on_every_scenario_of_every_town(town):
    world = open_world(f"synthetic:0:{town}", (64, 36))
    assert world.city.town == town
    cfg = load_config("tiny")
    expert = make_agent("expert", cfg=cfg)
    for i in range(len(world.scenarios)):
        route = make_route(world, i, 5, 8.0, 6, 0.5, 2.0)
        res = run_route(world, route, expert)
        assert res["termination"] == "completed", (town, route.scenario, res["events"])
        assert res["scores"]["driving_score"] == 100.0, (town, route.scenario, res["events"])
        assert res["infractions"]["outside_route_lanes"] == 0.0


def test_checkpoints_record_their_training_towns_and_the_benchmark_refuses_those(tmp_path, capsys):
    from types import SimpleNamespace

    from test_training_unit import ToyData, ToyLoss, ToyModel
    from torch.utils.data.dataloader import default_collate

    from stp3.checkpoint import save_checkpoint
    from stp3.training import Trainer

    data = ToyData()
    data.scenes = [
        SimpleNamespace(attrs={"description": d})
        for d in ("scenario=random; town=ashford; synthetic", "town=seed-3; synthetic", "Rain, parked")
    ]
    spec = importlib.util.spec_from_file_location("closed_loop_bench", ROOT / "benchmarks" / "closed_loop.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    check_unseen, parse_worlds = bench.check_unseen, bench.parse_worlds
    tr = Trainer(
        load_config("tiny"),
        "perception",
        tmp_path / "run",
        ToyModel(),
        ToyLoss(),
        data,
        None,
        default_collate,
        progress=False,
    )
    src = tr.state_dict()["data_source"]
    assert src["towns"] == ["ashford", "seed-3"]
    ckpt = tmp_path / "trained.pt"
    save_checkpoint(ckpt, {"model": {}, "config": {}, "data_source": src})
    worlds = parse_worlds("0:Eastleigh, 3")
    assert worlds == [
        {"spec": "synthetic:0:eastleigh", "seed": 0, "town": "eastleigh"},
        {"spec": "synthetic:3", "seed": 3, "town": "seed-3"},
    ]
    with pytest.raises(UserError, match="seed-3"):  # seed 3's own layout was trained on
        check_unseen([("stp3", "model", str(ckpt))], worlds)
    check_unseen([("stp3", "model", str(ckpt))], parse_worlds("0:eastleigh,1:fairhaven"))
    check_unseen([("cv", "constant-velocity", None)], worlds)  # no checkpoint, nothing to check
    with pytest.raises(UserError, match="not SEED or SEED:TOWN"):
        parse_worlds("x:eastleigh")
    with pytest.raises(UserError, match="unknown town"):
        parse_worlds("0:atlantis")


@pytest.mark.parametrize(
    "town", [pytest.param(t, marks=[] if t == "fairhaven" else pytest.mark.slow) for t in TOWNS]
)
def test_every_town_passes_the_worlds_self_checks(town, tmp_path):
    """A small world of each town, written and read back with the devkit: the dataset check finds nothing, and the
    synthetic world's own consistency checks hold there (map masks vs the town's roads, box corners vs the
    cameras' object ids, LiDAR vs camera surfaces, LiDAR inside the annotated boxes, visibility levels)."""
    import test_synth as checks
    from fixtures_world import SynthWorld
    from nuscenes.nuscenes import NuScenes

    from data_tools.check import check_dataset
    from data_tools.synthetic import generate_world

    root = tmp_path / "world"
    summary = generate_world(
        root, version="v1.0-mini", n_scenes=2, samples_per_scene=8, image_size=(400, 225), seed=0, town=town
    )
    assert summary.city.town == town
    assert not check_dataset(root, "v1.0-mini").problems
    world = SynthWorld(root, "v1.0-mini", summary)
    nusc = NuScenes("v1.0-mini", str(root), verbose=False)
    if summary.city.one_way:  # a lane divider on a one-way road's centre line: the one-way-aware mask check
        from test_one_way import check_map_masks

        ego = summary.scenes[0].samples[3].ego_pose
        check_map_masks(summary.city, NuScenesMap(str(root), "boston-seaport"), (ego[0, 3], ego[1, 3]))
    else:
        checks.test_map_expansion_masks_match_the_city(world, nusc)
    checks.test_box_corners_land_on_the_object(world, nusc)
    checks.test_lidar_points_project_onto_the_same_surface(world, nusc)
    checks.test_lidar_returns_inside_annotated_boxes(world, nusc)
    checks.test_visibility_from_what_cameras_see(world, nusc)
