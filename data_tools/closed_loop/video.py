"""Video frames of a route: an ego-centred BEV (ground materials, route, actors, ego, plan; forward up) next to
the front camera with the plan drawn in; one MP4 per route (stp3.viz.write_video) and the middle frame as PNG."""

from __future__ import annotations

import math

import cv2
import numpy as np

from stp3 import viz
from stp3.geometry import invert_pose, transform_points
from stp3.viz import COLORS

EXTENT = 64.0  # m across the BEV panel
PX = 320
# the agents in predict's palette (stp3.viz.COLORS), plus what only the closed loop draws
COLOURS = {
    "vehicle": COLORS["vehicle_now"],
    "pedestrian": COLORS["pedestrian_now"],
    "static": (240, 150, 0),
    "ego": COLORS["ego"],
    "route": (250, 250, 0),
    "plan": (255, 0, 255),
}


def _to_px(pts_ego: np.ndarray) -> np.ndarray:
    """Ego-frame points (K, 2) -> BEV panel pixels (K, 2) (u right = -y, v down = -x)."""
    m = PX / EXTENT
    return np.stack([PX / 2 - pts_ego[:, 1] * m, PX / 2 - pts_ego[:, 0] * m], -1)


def _box(c: np.ndarray, yaw: float, length: float, width: float) -> np.ndarray:
    u = np.array([math.cos(yaw), math.sin(yaw)])
    v = np.array([-u[1], u[0]])
    return np.array(
        [
            c + u * length / 2 + v * width / 2,
            c + u * length / 2 - v * width / 2,
            c - u * length / 2 - v * width / 2,
            c - u * length / 2 + v * width / 2,
        ]
    )


def bev_panel(info: dict) -> np.ndarray:
    """The BEV of a keyframe (the engine's frame_hook info) -> (PX, PX, 3) uint8 RGB."""
    world, route, pose = info["world"], info["route"], info["pose"]
    img = np.ascontiguousarray(world.map_patch(pose, EXTENT, PX))
    inv = invert_pose(pose)

    def ego_pts(xy):
        return transform_points(inv, np.c_[xy, np.zeros(len(xy))])[:, :2]

    route_px = np.round(_to_px(ego_pts(route.waypoints)) * 16).astype(np.int32)
    cv2.polylines(img, [route_px], False, COLOURS["route"], 1, cv2.LINE_AA, shift=4)
    xy, yaw = info["actors"]
    for a, p, y in zip(route.actors, xy, yaw):
        corners = _to_px(ego_pts(_box(p, float(y), a.size[0], a.size[1])))
        cv2.fillConvexPoly(
            img, np.round(corners * 16).astype(np.int32), COLOURS[a.kind], cv2.LINE_AA, shift=4
        )
    L, W, ahead = world.ego_size
    ego = _to_px(_box(np.array([ahead, 0.0]), 0.0, L, W))
    cv2.fillConvexPoly(img, np.round(ego * 16).astype(np.int32), COLOURS["ego"], cv2.LINE_AA, shift=4)
    plan = np.concatenate([np.zeros((1, 2)), info["plan"][:, :2]], 0)
    cv2.polylines(
        img, [np.round(_to_px(plan) * 16).astype(np.int32)], False, COLOURS["plan"], 2, cv2.LINE_AA, shift=4
    )
    names = ("LEFT", "FORWARD", "RIGHT")
    text = f"{route.name} t={info['time'] - route.t0:4.1f}s v={info['speed']:4.1f} {names[info['command']]}"
    cv2.putText(img, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    c = info["counts"]
    col = sum(v for k, v in c.items() if k.startswith("collision") and isinstance(v, int))
    cv2.putText(
        img,
        f"RC {info['completion']:5.1f}%  collisions {col}",
        (4, PX - 8),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.42,
        (255, 255, 255),
        1,
        cv2.LINE_AA,
    )
    return img


def front_panel(info: dict, cfg) -> np.ndarray:
    """The front camera as rendered (the model's own frame, or a CAM_FRONT render for camera-free agents) with
    the plan drawn in."""
    world, route = info["world"], info["route"]
    name = cfg.planning.front_camera
    t = info["time"]
    [tc] = world.camera_times(t, [name])
    raw = world.render(info["view"], [tc], [info["pose_at"](tc)], route.rig, [name])[0]
    K = route.rig.intrinsics[name]
    E = invert_pose(info["pose"]) @ info["pose_at"](tc) @ route.rig.cam_to_ego[name]
    return viz.draw_trajectory_on_camera(raw, info["plan"], K, E)


class VideoRecorder:
    """Collects one composed frame per keyframe (``hook`` is the engine's frame_hook)."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.frames: list = []

    def hook(self, info: dict) -> None:
        bev = bev_panel(info)
        cam = viz.fit_height(front_panel(info, self.cfg), PX)
        self.frames.append(viz.hstack_panels([bev, cam]))

    def write(self, mp4_path, png_path=None):
        if not self.frames:
            return None
        viz.write_video(self.frames, mp4_path, fps=2.0)
        if png_path is not None:
            viz.save_png(self.frames[len(self.frames) // 2], png_path)
        return mp4_path
