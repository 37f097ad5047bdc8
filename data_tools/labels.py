"""BEV labels of one sample in its own flat ego frame: box tables, vehicle / pedestrian / instance rasters,
and HD-map layers through ``NuScenesMap.get_map_mask``."""

from __future__ import annotations

import numpy as np

from stp3.data.cache import PEDESTRIAN, VEHICLE
from stp3.data.targets import rasterize_boxes
from stp3.errors import UserError
from stp3.geometry import BEVGrid, invert_pose

POLYGON_LAYERS = ("drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway", "stop_line",
                  "carpark_area")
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
    w2e = invert_pose(ego_to_world)
    center = translation @ w2e[:3, :3].T + w2e[:3, 3]
    ego_yaw = np.arctan2(ego_to_world[1, 0], ego_to_world[0, 0])
    return center, np.angle(np.exp(1j * (yaw - ego_yaw)))


def label_rasters(grid: BEVGrid, center: np.ndarray, size: np.ndarray, yaw: np.ndarray, category: np.ndarray,
                  instance_id: np.ndarray) -> dict[str, np.ndarray]:
    """Own-frame rasters without any visibility filter.

    center (M, 3), size (M, 3), yaw (M,), category (M,), instance_id (M,). Returns segmentation (X, Y) uint8,
    pedestrian (X, Y) uint8, instance (X, Y) int32."""
    veh = category == VEHICLE
    ped = category == PEDESTRIAN
    inst = rasterize_boxes(grid, center[veh], size[veh], yaw[veh], instance_id[veh])
    pmask = rasterize_boxes(grid, center[ped], size[ped], yaw[ped], np.ones(int(ped.sum()), np.int64))
    return {"segmentation": (inst > 0).astype(np.uint8), "pedestrian": pmask.astype(np.uint8),
            "instance": inst.astype(np.int32)}


def check_layers(layers: list[str]) -> None:
    bad = [x for x in layers if x not in POLYGON_LAYERS + LINE_LAYERS]
    if bad:
        raise UserError(f"config key 'data.hdmap_layers': unknown map layer(s) {bad}; "
                        f"choose from {POLYGON_LAYERS + LINE_LAYERS}")


def map_layers(nusc_map, ego_to_world: np.ndarray, grid: BEVGrid, layers: list[str]) -> np.ndarray:
    """HD-map layers on the BEV grid of the flat ego frame, from ``get_map_mask``.

    The devkit's rasterizer puts pixel k at patch coordinate k (its polygons are rounded to integer pixels), so
    the patch is centred half a cell off the grid centre to sample every cell at its centre, and padded by one
    cell on each side so that the border cells see their polygons unclipped.
    ego_to_world: (4, 4) flat. Returns (L, X, Y) uint8."""
    X, Y = grid.size
    rx, ry = grid.resolution[:2]
    mid = np.array([(grid.x_bound[0] + grid.x_bound[1]) / 2 + rx / 2,
                    (grid.y_bound[0] + grid.y_bound[1]) / 2 + ry / 2, 0.0, 1.0])
    centre = ego_to_world @ mid
    yaw = np.degrees(np.arctan2(ego_to_world[1, 0], ego_to_world[0, 0]))
    w, h = (X + 2) * rx, (Y + 2) * ry  # patch width along ego x, height along ego y
    mask = nusc_map.get_map_mask((centre[0], centre[1], h, w), yaw, list(layers), canvas_size=(Y + 2, X + 2))
    # (L, rows = y, cols = x) -> (L, X, Y), padding removed
    return np.ascontiguousarray(mask[:, 1:-1, 1:-1].transpose(0, 2, 1)).astype(np.uint8)
