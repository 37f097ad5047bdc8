"""BEV labels of one sample in its own flat ego frame: box tables, vehicle / pedestrian / instance rasters,
and HD-map layers through ``NuScenesMap.get_map_mask``."""

from __future__ import annotations

import numpy as np

from stp3.data.cache import PEDESTRIAN, VEHICLE
from stp3.data.targets import rasterize_boxes
from stp3.errors import UserError
from stp3.geometry import BEVGrid, invert_pose, matrix_yaw, transform_points

POLYGON_LAYERS = (
    "drivable_area",
    "road_segment",
    "road_block",
    "lane",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
)
LINE_LAYERS = ("road_divider", "lane_divider")


def category_class(name: str) -> int:
    """nuScenes category -> VEHICLE (any 'vehicle.*', as FIERY), PEDESTRIAN ('human.pedestrian.*') or 0."""
    if name.startswith("vehicle."):
        return VEHICLE
    if name.startswith("human.pedestrian."):
        return PEDESTRIAN
    return 0


def boxes_to_ego(translation: np.ndarray, yaw: np.ndarray, ego_to_world: np.ndarray):
    """World boxes -> the flat ego frame. translation: (M, 3), yaw: (M,), ego_to_world: (4, 4) flat.
    Returns center (M, 3) and yaw (M,) in the ego frame."""
    center = transform_points(invert_pose(ego_to_world), translation)
    ego_yaw = matrix_yaw(ego_to_world)
    return center, np.angle(np.exp(1j * (yaw - ego_yaw)))


def label_rasters(
    grid: BEVGrid,
    center: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
    category: np.ndarray,
    instance_id: np.ndarray,
    convention: str = "centre",
) -> dict[str, np.ndarray]:
    """Own-frame rasters without any visibility filter, under ``data.label_convention`` (targets.rasterize_boxes).

    center (M, 3), size (M, 3), yaw (M,), category (M,), instance_id (M,). Returns segmentation (X, Y) uint8,
    pedestrian (X, Y) uint8, instance (X, Y) int32."""
    veh = category == VEHICLE
    ped = category == PEDESTRIAN
    inst = rasterize_boxes(grid, center[veh], size[veh], yaw[veh], instance_id[veh], convention=convention)
    pmask = rasterize_boxes(
        grid, center[ped], size[ped], yaw[ped], np.ones(int(ped.sum()), np.int64), convention=convention
    )
    return {
        "segmentation": (inst > 0).astype(np.uint8),
        "pedestrian": pmask.astype(np.uint8),
        "instance": inst.astype(np.int32),
    }


def check_layers(layers: list[str]) -> None:
    bad = [x for x in layers if x not in POLYGON_LAYERS + LINE_LAYERS]
    if bad:
        raise UserError(
            f"config key 'data.hdmap_layers': unknown map layer(s) {bad}; "
            f"choose from {POLYGON_LAYERS + LINE_LAYERS}"
        )


def _robust_get_map_mask(nusc_map, patch_box, patch_angle, layers, canvas_size):
    """``get_map_mask``, retried with the patch moved by 0.1 mm when the devkit trips over a patch edge that
    coincides with a polygon edge (the intersection then holds a LineString, which its rasterizer rejects)."""
    x, y, h, w = patch_box
    for k in range(4):
        try:
            return nusc_map.get_map_mask((x + 1e-4 * k, y + 1e-4 * k, h, w), patch_angle, layers, canvas_size)
        except AttributeError:
            if k == 3:
                raise
    raise AssertionError  # unreachable


def _mask_at_cell_centres(
    nusc_map, ego_to_world: np.ndarray, grid: BEVGrid, layers: list[str], supersample: int
) -> np.ndarray:
    """get_map_mask on a canvas ``supersample`` times finer than the grid, read at the cell centres.

    The devkit rounds polygon vertices to integer pixels and puts pixel k at patch coordinate k; so with the patch
    centred on the grid centre, fine pixel k sits at x_min + k * res / s, and fine pixel i * s + s // 2 at the centre
    of cell i (s even). With s = 1 the patch is shifted by half a cell and padded by one cell instead."""
    X, Y = grid.size
    rx, ry = grid.resolution[:2]
    s = supersample
    get = _robust_get_map_mask
    yaw = np.degrees(matrix_yaw(ego_to_world))
    if s == 1:
        mid = np.array(
            [
                (grid.x_bound[0] + grid.x_bound[1]) / 2 + rx / 2,
                (grid.y_bound[0] + grid.y_bound[1]) / 2 + ry / 2,
                0.0,
                1.0,
            ]
        )
        centre = ego_to_world @ mid
        mask = get(
            nusc_map, (centre[0], centre[1], (Y + 2) * ry, (X + 2) * rx), yaw, list(layers), (Y + 2, X + 2)
        )
        return mask[:, 1:-1, 1:-1]
    mid = np.array(
        [(grid.x_bound[0] + grid.x_bound[1]) / 2, (grid.y_bound[0] + grid.y_bound[1]) / 2, 0.0, 1.0]
    )
    centre = ego_to_world @ mid
    mask = get(nusc_map, (centre[0], centre[1], Y * ry, X * rx), yaw, list(layers), (Y * s, X * s))
    return mask[:, s // 2 :: s, s // 2 :: s]


def _reference_map_mask(nusc_map, ego_to_world: np.ndarray, grid: BEVGrid, layers: list[str]) -> np.ndarray:
    """ST-P3's map layers (``NuscenesData.voxelize_hd_map``): one ``get_map_mask`` at the grid's own resolution,
    the patch centred on the grid centre (the ego origin for symmetric bounds, as the reference assumes), so that
    pixel k sits at x_min + k res. ego_to_world: (4, 4) flat. Returns (L, X, Y) uint8."""
    X, Y = grid.size
    rx, ry = grid.resolution[:2]
    mid = np.array(
        [(grid.x_bound[0] + grid.x_bound[1]) / 2, (grid.y_bound[0] + grid.y_bound[1]) / 2, 0.0, 1.0]
    )
    centre = ego_to_world @ mid
    yaw = np.degrees(matrix_yaw(ego_to_world))
    mask = _robust_get_map_mask(nusc_map, (centre[0], centre[1], Y * ry, X * rx), yaw, list(layers), (Y, X))
    return np.ascontiguousarray(mask.transpose(0, 2, 1)).astype(
        np.uint8
    )  # (L, rows = y, cols = x) -> (L, X, Y)


def map_layers(
    nusc_map, ego_to_world: np.ndarray, grid: BEVGrid, layers: list[str], convention: str = "centre"
) -> np.ndarray:
    """HD-map layers on the BEV grid of the flat ego frame, from ``get_map_mask``.

    convention "centre" (ours): polygon layers (drivable_area, ped_crossing, ...) are rasterized on a canvas
    about 8 cells per metre and read at the cell centres, so that a cell is set when its centre lies in the
    polygon (the devkit's own rounding of vertices to whole pixels would otherwise shift edges by up to half a
    cell). Line layers (lane_divider, road_divider) keep the devkit's 2-pixel-wide lines at the grid's own
    resolution, as ST-P3, centred on the cells. Convention "reference": :func:`_reference_map_mask`, every layer.
    ego_to_world: (4, 4) flat. Returns (L, X, Y) uint8."""
    X, Y = grid.size
    if convention == "reference":
        return (
            _reference_map_mask(nusc_map, ego_to_world, grid, layers)
            if layers
            else np.zeros((0, X, Y), np.uint8)
        )
    out = np.zeros((len(layers), X, Y), np.uint8)
    poly = [k for k, name in enumerate(layers) if name in POLYGON_LAYERS]
    line = [k for k, name in enumerate(layers) if name not in POLYGON_LAYERS]
    res = float(grid.resolution[:2].max())
    s = 2 * max(1, int(np.ceil(res / 0.25)))  # fine pixels of <= 0.125 m
    for idx, ss in ((poly, s), (line, 1)):
        if idx:
            m = _mask_at_cell_centres(nusc_map, ego_to_world, grid, [layers[k] for k in idx], ss)
            # (L, rows = y, cols = x) -> (L, X, Y)
            out[idx] = m.transpose(0, 2, 1)
    return out
