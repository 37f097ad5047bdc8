"""data.label_convention: ours ("centre") vs ST-P3's rasterization ("reference"), on boxes near cell edges worked
out by hand, on the synthetic world's map, and as part of what a cache was made with."""

import copy

import numpy as np
import pytest
import shapely

from stp3.config import ConfigError, load_config
from stp3.data.targets import rasterize_boxes
from stp3.errors import UserError
from stp3.geometry import BEVGrid

GRID = BEVGrid((-4.0, 4.0, 1.0), (-4.0, 4.0, 1.0), (-10.0, 10.0, 20.0))  # 8 x 8, cell i spans [i - 4, i - 3)


def cells(centre, width, length, yaw, convention):
    out = rasterize_boxes(
        GRID,
        np.array([centre], float),
        np.array([[width, length]], float),
        np.array([yaw]),
        np.array([1]),
        convention=convention,
    )
    return {tuple(c) for c in np.argwhere(out == 1).tolist()}


def block(rows, cols):
    return {(i, j) for i in rows for j in cols}


# Hand-computed. "centre": cells whose centre (i - 3.5, j - 3.5) lies in the closed box. "reference" (ST-P3
# NuscenesData._get_poly_region_in_image + cv2.fillPoly): corners rounded to grid points, point k = x_min + k res =
# k - 4 (np.round: halves to even), and the integer rectangle filled, its boundary included.
CASES = [
    # x in [-0.45, 1.45], y in [0.05, 0.95]: centre 0.5 only along both axes; points round(3.55)..round(5.45) = 4..5
    # and round(4.05)..round(4.95) = 4..5
    ((0.5, 0.5), 0.9, 1.9, 0.0, block([4], [4]), block([4, 5], [4, 5])),
    # x in [-1.1, 1.1], y in [-0.6, 0.6]: centres -0.5, 0.5 (i, j = 3, 4); points 3..5 on both axes
    ((0.0, 0.0), 1.2, 2.2, 0.0, block([3, 4], [3, 4]), block([3, 4, 5], [3, 4, 5])),
    # x in [-0.5, 0.5] (edges on the centres -0.5, 0.5), y in [0.1, 0.4] (no centre): nothing for "centre";
    # round(3.5) = round(4.5) = 4 and round(4.1) = round(4.4) = 4: the degenerate polygon is the one point (4, 4)
    ((0.0, 0.25), 0.3, 1.0, 0.0, set(), block([4], [4])),
    # x in [-0.5, 2.5], y in [-1.5, 0.5]: centres i = 3..6, j = 2..4; points round(3.5) = 4 .. round(6.5) = 6 and
    # round(2.5) = 2 .. round(4.5) = 4 (both halves to even)
    ((1.0, -0.5), 2.0, 3.0, 0.0, block(range(3, 7), range(2, 5)), block(range(4, 7), range(2, 5))),
    # yaw 90 deg: length 2.9 along y (y in [-0.95, 1.95]), width 0.9 along x (x in [0.05, 0.95]): centres i = 4,
    # j = 3, 4, 5; points 4..5 along x, round(3.05) = 3 .. round(5.95) = 6 along y
    ((0.5, 0.5), 0.9, 2.9, np.pi / 2, block([4], [3, 4, 5]), block([4, 5], [3, 4, 5, 6])),
]


@pytest.mark.parametrize("centre,width,length,yaw,want_centre,want_reference", CASES)
def test_boxes_near_cell_edges_under_both_conventions(
    centre, width, length, yaw, want_centre, want_reference
):
    assert cells(centre, width, length, yaw, "centre") == want_centre
    assert cells(centre, width, length, yaw, "reference") == want_reference


def test_reference_convention_frames_and_overwrite_order():
    """All frames in one call, each box on its own frame; later boxes win where they overlap, as fillPoly does."""
    out = np.zeros((2, 8, 8), np.int64)
    centre = np.array([[0.0, 0.0], [0.5, 0.5], [0.0, 0.0]])
    size = np.array([[1.2, 2.2], [0.9, 1.9], [0.9, 1.9]])
    rasterize_boxes(
        GRID,
        centre,
        size,
        np.zeros(3),
        np.array([1, 2, 3]),
        out=out,
        frame=np.array([0, 0, 1]),
        convention="reference",
    )
    expect0 = np.zeros((8, 8), np.int64)
    expect0[3:6, 3:6] = 1
    expect0[4:6, 4:6] = 2
    np.testing.assert_array_equal(out[0], expect0)
    # (0, 0), width 0.9, length 1.9: x in [-0.95, 0.95] -> points round(3.05) = 3 .. round(4.95) = 5,
    # y in [-0.45, 0.45] -> round(3.55) = 4 .. round(4.45) = 4
    expect1 = np.zeros((8, 8), np.int64)
    expect1[3:6, 4] = 3
    np.testing.assert_array_equal(out[1], expect1)


def test_unknown_convention_is_a_config_error():
    with pytest.raises(ConfigError, match="data.label_convention"):
        load_config("tiny", ["data.label_convention=corner"])
    assert load_config("tiny").data.label_convention == "centre"
    assert load_config("paper").data.label_convention == "centre"


class RecordingMap:
    """Stands in for NuScenesMap: records the get_map_mask call and returns a mask with one pixel set."""

    def __init__(self):
        self.calls = []

    def get_map_mask(self, patch_box, patch_angle, layer_names, canvas_size):
        self.calls.append((patch_box, patch_angle, list(layer_names), canvas_size))
        m = np.zeros((len(layer_names), *canvas_size), np.uint8)
        m[:, 1, 5] = 1  # row 1 = y index, col 5 = x index
        return m


def test_reference_map_layers_are_one_get_map_mask_at_grid_resolution():
    from data_tools.labels import map_layers

    grid = BEVGrid((-4.0, 4.0, 1.0), (-2.0, 6.0, 1.0), (-10.0, 10.0, 20.0))  # grid centre (0, 2)
    yaw = np.pi / 6
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:3, 3] = [10.0, 20.0, 0.0]
    m = RecordingMap()
    out = map_layers(m, pose, grid, ["drivable_area", "lane_divider"], convention="reference")
    ((box, angle, layers, canvas),) = m.calls
    centre = pose @ np.array([0.0, 2.0, 0.0, 1.0])  # the grid centre in the world
    np.testing.assert_allclose(box, (centre[0], centre[1], 8.0, 8.0))
    assert angle == pytest.approx(30.0) and layers == ["drivable_area", "lane_divider"] and canvas == (8, 8)
    assert out.shape == (2, 8, 8) and out.dtype == np.uint8
    assert out[:, 5, 1].tolist() == [1, 1] and out.sum() == 2  # (rows = y, cols = x) -> (X, Y)


def test_reference_map_layers_sample_the_cell_corners(synth_world):
    """On the synthetic world's map: with the reference convention, cell (i, j) of drivable_area is set when the
    point (x_min + i res, y_min + j res) lies in the truth polygons (points within 0.75 m of an edge are not judged:
    the devkit rounds vertices to whole 1 m pixels)."""
    from data_tools import nuscenes as nu
    from data_tools.labels import map_layers

    cfg = load_config("tiny")
    grid = BEVGrid.from_config(cfg.bev)
    world = synth_world.summary
    drivable = shapely.union_all(world.map_layer("drivable_area"))
    sc = world.scenes[0]
    nmap = nu.open_map(synth_world.dataroot, sc.location)
    pose = np.asarray(sc.samples[0].ego_pose, float)
    pose = pose.copy()
    yaw = np.arctan2(pose[1, 0], pose[0, 0])  # flat, as the cache's ego poses
    pose[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    got = map_layers(nmap, pose, grid, ["drivable_area"], convention="reference")[0].astype(bool)
    ii, jj = np.meshgrid(np.arange(grid.size[0]), np.arange(grid.size[1]), indexing="ij")
    pts = np.stack([grid.lower[0] + ii * grid.resolution[0], grid.lower[1] + jj * grid.resolution[1]], -1)
    w = np.c_[pts.reshape(-1, 2), np.zeros(ii.size), np.ones(ii.size)] @ pose.T
    truth = shapely.contains_xy(drivable, w[:, 0], w[:, 1]).reshape(grid.size)
    judged = (shapely.distance(drivable.boundary, shapely.points(w[:, 0], w[:, 1])) > 0.75).reshape(grid.size)
    assert truth[judged].any() and (~truth[judged]).any()
    assert (got[judged] == truth[judged]).all()
    centre = map_layers(nmap, pose, grid, ["drivable_area"])[0].astype(bool)
    assert (centre != got).any()  # the two conventions differ by half a cell along edges


@pytest.fixture(scope="module")
def reference_cache(synth_world, tmp_path_factory):
    from data_tools.preprocess import PreprocessOptions, run_preprocess

    cfg = load_config("tiny", ["data.label_convention=reference"])
    out = tmp_path_factory.mktemp("cache_reference")
    run_preprocess(
        cfg,
        PreprocessOptions(
            dataroot=str(synth_world.dataroot),
            version=synth_world.version,
            out=str(out),
            splits=("val",),
            cache_images=False,
            progress=False,
        ),
    )
    return out, cfg


def test_cache_records_its_convention_and_refuses_the_other(reference_cache):
    from data_tools.preprocess import cache_config_hash
    from stp3.data import cache
    from stp3.data.dataset import SequenceDataset

    out, cfg = reference_cache
    manifest = cache.read_manifest(out)
    assert manifest["label_convention"] == ["reference"]
    assert all(s["label_convention"] == "reference" for s in manifest["scenes"].values())
    # the convention is part of the hash that preprocess resumes by
    assert cache_config_hash(cfg, "v1.0-mini") != cache_config_hash(load_config("tiny"), "v1.0-mini")
    assert manifest["config_hash"] == cache_config_hash(cfg, "v1.0-mini")
    ds = SequenceDataset(out, cfg, "val", images="none")
    assert len(ds) > 0
    with pytest.raises(UserError, match="label_convention=reference, the config asks for centre") as e:
        SequenceDataset(out, load_config("tiny"), "val", images="none")
    assert "\n" not in str(e.value)


def test_reference_cache_labels_follow_the_reference_rasterization(reference_cache):
    """The dataset's window labels of a reference cache are the boxes rasterized by the reference rule (boxes
    read back from the cache, painted independently here with corners rounded to grid points and cv2.fillPoly)."""
    import cv2

    from stp3.data.cache import VEHICLE, SceneReader
    from stp3.data.dataset import SequenceDataset

    out, cfg = reference_cache
    cfg = copy.deepcopy(cfg)
    cfg.data.filter_invisible_vehicles = False
    ds = SequenceDataset(out, cfg, "val", images="none")
    grid = BEVGrid.from_config(cfg.bev)
    si, p = ds.windows[0]
    r: SceneReader = ds.scenes[si]
    b = r.boxes(p)
    veh = b["category"] == VEHICLE
    expect = np.zeros(grid.size, np.float64)
    for c, s, y in zip(
        b["center"][veh].astype(float), b["size"][veh].astype(float), b["yaw"][veh].astype(float)
    ):
        hl, hw = s[1] / 2, s[0] / 2
        loc = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        rot = np.array([[np.cos(y), -np.sin(y)], [np.sin(y), np.cos(y)]])
        pts = loc @ rot.T + c[:2]
        idx = np.round((pts - grid.lower[:2]) / grid.resolution[:2]).astype(np.int32)
        cv2.fillPoly(expect, [idx[:, ::-1].copy()], 1.0)
    assert expect.sum() > 0
    np.testing.assert_array_equal(ds[0]["segmentation"][cfg.time.receptive_field - 1].numpy(), expect)
