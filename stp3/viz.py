"""Pictures: BEV panels, camera panels with the planned trajectory, loss curves, videos.

Display orientation is decided here and only here: BEV panels show the ego heading *up* and the ego's left on the
*left*, i.e. display row = X - 1 - i (axis -2, x forward) and display column = Y - 1 - j (axis -1, y left).
Every array that enters is in the DESIGN.md convention; images that leave are RGB uint8 (H, W, 3).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from stp3.files import atomic_write
from stp3.geometry import invert_pose, transform_points

# RGB colours of the BEV layers
COLORS = {
    "background": (255, 255, 255),
    "drivable": (222, 222, 222),
    "lane": (120, 120, 120),
    "vehicle_now": (30, 90, 220),
    "vehicle_future": (150, 185, 245),
    "pedestrian_now": (230, 60, 30),
    "pedestrian_future": (245, 170, 150),
    "ego": (20, 170, 60),
    "sampled": (190, 190, 190),
    "selected": (250, 160, 0),
    "refined": (220, 0, 160),
    "gt": (0, 170, 0),
}


# ---------------------------------------------------------------------------------------------- BEV

def bev_to_display(grid: np.ndarray) -> np.ndarray:
    """(X, Y, ...) array in the BEV convention -> (X, Y, ...) display array (forward up, left on the left)."""
    return grid[::-1, ::-1]


def metric_to_display(xy: np.ndarray, x_bound: Sequence[float], y_bound: Sequence[float],
                      scale: float = 1.0) -> np.ndarray:
    """Metric points (..., 2) in the ego frame -> continuous display pixel coordinates (..., 2) = (col, row) of a
    panel of :func:`bev_to_display` upscaled by ``scale`` (cell (i, j) spans [i, i+1) x [j, j+1) cells)."""
    xy = np.asarray(xy, dtype=np.float64)
    X = (x_bound[1] - x_bound[0]) / x_bound[2]
    Y = (y_bound[1] - y_bound[0]) / y_bound[2]
    i = (xy[..., 0] - x_bound[0]) / x_bound[2]
    j = (xy[..., 1] - y_bound[0]) / y_bound[2]
    return np.stack([(Y - j) * scale, (X - i) * scale], -1)


def _paint(img: np.ndarray, mask: np.ndarray, color, alpha: float = 1.0) -> None:
    """Blend ``color`` into img (H, W, 3) uint8 where mask (H, W) bool is set."""
    if not mask.any():
        return
    c = np.asarray(color, dtype=np.float32)
    img[mask] = (alpha * c + (1 - alpha) * img[mask].astype(np.float32)).astype(np.uint8)


def cost_to_rgb(cost: np.ndarray) -> np.ndarray:
    """Cost map (X, Y) float -> (X, Y, 3) uint8 heat map in the BEV convention (robust 2-98 % range)."""
    import cv2

    c = np.nan_to_num(np.asarray(cost, dtype=np.float32))
    lo, hi = np.percentile(c, 2), np.percentile(c, 98)
    u8 = (255 * np.clip((c - lo) / max(hi - lo, 1e-6), 0, 1)).astype(np.uint8)
    return cv2.applyColorMap(u8, cv2.COLORMAP_VIRIDIS)[..., ::-1].copy()


def render_bev(x_bound: Sequence[float], y_bound: Sequence[float], *, drivable: Optional[np.ndarray] = None,
               lane: Optional[np.ndarray] = None, vehicles: Optional[np.ndarray] = None,
               pedestrians: Optional[np.ndarray] = None, trajectories: Optional[dict] = None,
               ego_size: tuple[float, float, float] = (4.084, 1.85, 1.44), scale: int = 4,
               title: Optional[str] = None) -> np.ndarray:
    """One BEV panel, RGB uint8 (X * scale, Y * scale, 3), forward up.

    drivable, lane: (X, Y) {0, 1}. vehicles, pedestrians: (S', X, Y) {0, 1} with index 0 = now and the rest the
    future (drawn lighter, behind). trajectories: name -> (T, 3) or (K, T, 3) metric (x, y, yaw) arrays; known
    names (sampled, selected, refined, gt) get their colours. ego_size: (length, width, rear_axle_to_center).
    """
    import cv2

    X = int(round((x_bound[1] - x_bound[0]) / x_bound[2]))
    Y = int(round((y_bound[1] - y_bound[0]) / y_bound[2]))
    img = np.full((X, Y, 3), COLORS["background"], dtype=np.uint8)
    if drivable is not None:
        _paint(img, bev_to_display(drivable > 0), COLORS["drivable"])
    if lane is not None:
        _paint(img, bev_to_display(lane > 0), COLORS["lane"])
    for arr, now_c, fut_c in ((vehicles, "vehicle_now", "vehicle_future"),
                              (pedestrians, "pedestrian_now", "pedestrian_future")):
        if arr is None:
            continue
        arr = np.asarray(arr)
        if arr.ndim == 2:
            arr = arr[None]
        if arr.shape[0] > 1:
            _paint(img, bev_to_display(arr[1:].max(0) > 0), COLORS[fut_c], 0.8)
        _paint(img, bev_to_display(arr[0] > 0), COLORS[now_c])
    img = cv2.resize(img, (Y * scale, X * scale), interpolation=cv2.INTER_NEAREST)
    # ego footprint at the origin, heading up
    length, width, ahead = ego_size
    corners = np.array([[ahead + length / 2, width / 2], [ahead + length / 2, -width / 2],
                        [ahead - length / 2, -width / 2], [ahead - length / 2, width / 2]])
    pts = np.round(metric_to_display(corners, x_bound, y_bound, scale)).astype(np.int32)
    cv2.fillPoly(img, [pts], COLORS["ego"])
    for name, traj in (trajectories or {}).items():
        if traj is None:
            continue
        traj = np.asarray(traj, dtype=np.float64)
        if traj.ndim == 2:
            traj = traj[None]
        color = COLORS.get(name, (0, 0, 0))
        thick = 1 if name == "sampled" else 2
        # each polyline starts at the ego origin (rear axle, t = 0)
        paths = np.concatenate([np.zeros((traj.shape[0], 1, 2)), traj[..., :2]], 1)
        px = np.round(metric_to_display(paths, x_bound, y_bound, scale)).astype(np.int32)
        cv2.polylines(img, list(px), False, color, thick, cv2.LINE_AA)
        if name != "sampled":
            for p in px.reshape(-1, 2)[1:]:
                cv2.circle(img, (int(p[0]), int(p[1])), 2, color, -1)
    if title:
        _put_title(img, title)
    return img


def overlay_cost(cost: np.ndarray, scale: int = 4, title: Optional[str] = None) -> np.ndarray:
    """Learned cost map (X, Y) -> RGB uint8 (X * scale, Y * scale, 3) panel, forward up."""
    import cv2

    rgb = bev_to_display(cost_to_rgb(cost))
    X, Y = rgb.shape[:2]
    img = cv2.resize(np.ascontiguousarray(rgb), (Y * scale, X * scale), interpolation=cv2.INTER_NEAREST)
    if title:
        _put_title(img, title)
    return img


def _put_title(img: np.ndarray, text: str) -> None:
    import cv2

    cv2.putText(img, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)


# ---------------------------------------------------------------------------------------------- cameras

def project_ego_points(points: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray,
                       min_depth: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Points (P, 3) in the ego frame -> pixels (P, 2) (u, v) and a visibility mask (P,) (in front of the camera).

    intrinsics (3, 3) after resize/crop; extrinsics (4, 4) camera -> ego.
    """
    ego_to_cam = invert_pose(np.asarray(extrinsics, dtype=np.float64))
    cam = transform_points(ego_to_cam, np.asarray(points, dtype=np.float64))
    depth = cam[:, 2]
    ok = depth > min_depth
    uvw = cam @ np.asarray(intrinsics, dtype=np.float64).T
    uv = uvw[:, :2] / np.where(ok, depth, 1.0)[:, None]
    return uv, ok


def draw_trajectory_on_camera(image: np.ndarray, trajectory: np.ndarray, intrinsics: np.ndarray,
                              extrinsics: np.ndarray, color=COLORS["refined"]) -> np.ndarray:
    """Draw a trajectory (T, 3) (x, y, yaw in the ego frame, on the ground z = 0) into image (H, W, 3) uint8.

    The path starts at the ego origin; points behind the camera are dropped. Returns a new image.
    """
    import cv2

    img = np.ascontiguousarray(image.copy())
    traj = np.asarray(trajectory, dtype=np.float64)
    pts = np.concatenate([np.zeros((1, 3)), np.c_[traj[:, :2], np.zeros(len(traj))]], 0)
    # densify so that a segment partly behind the camera still draws its visible part
    dense = np.concatenate([np.linspace(pts[k], pts[k + 1], 8, endpoint=False) for k in range(len(pts) - 1)]
                           + [pts[-1:]], 0)
    uv, ok = project_ego_points(dense, intrinsics, extrinsics)
    uv = np.round(uv).astype(np.int32)
    for a in range(len(uv) - 1):
        if ok[a] and ok[a + 1]:
            cv2.line(img, tuple(map(int, uv[a])), tuple(map(int, uv[a + 1])), color, 2, cv2.LINE_AA)
    return img


def camera_grid(images: Sequence[np.ndarray], names: Sequence[str]) -> np.ndarray:
    """Six RGB uint8 (H, W, 3) camera images (DESIGN.md order) -> a 2 x 3 mosaic (front row on top, back row
    below, each back image mirrored so that left stays left as seen from above)."""
    import cv2

    tiles = []
    for img, name in zip(images, names):
        tile = np.ascontiguousarray(img[:, ::-1] if name.startswith("CAM_BACK") else img)
        cv2.putText(tile, name.replace("CAM_", ""), (3, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 0), 1,
                    cv2.LINE_AA)
        tiles.append(tile)
    while len(tiles) % 3:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[r:r + 3], 1) for r in range(0, len(tiles), 3)]
    return np.concatenate(rows, 0)


def hstack_panels(panels: Sequence[np.ndarray], pad: int = 4) -> np.ndarray:
    """Side by side RGB uint8 panels, vertically centred on a white canvas."""
    H = max(p.shape[0] for p in panels)
    out = []
    for p in panels:
        top = (H - p.shape[0]) // 2
        canvas = np.full((H, p.shape[1] + pad, 3), 255, dtype=np.uint8)
        canvas[top:top + p.shape[0], :p.shape[1]] = p
        out.append(canvas)
    return np.concatenate(out, 1)


def fit_height(img: np.ndarray, height: int) -> np.ndarray:
    """Resize an RGB image (H, W, 3) to the given height, keeping the aspect ratio."""
    import cv2

    w = max(1, int(round(img.shape[1] * height / img.shape[0])))
    return cv2.resize(img, (w, height), interpolation=cv2.INTER_AREA)


# ---------------------------------------------------------------------------------------------- files

def save_png(img: np.ndarray, path: str | Path) -> Path:
    """Write RGB uint8 (H, W, 3) as PNG, atomically."""
    import cv2

    path = Path(path)
    with atomic_write(path, keep_suffix=True) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(img[..., ::-1])):
            raise OSError(f"cannot write {path}")
    return path


def write_video(frames: Sequence[np.ndarray | str | Path], path: str | Path, fps: float = 2.0) -> Path:
    """Frames (RGB uint8 (H, W, 3) arrays or PNG paths) -> MP4 (mp4v) with cv2.VideoWriter, atomically.

    Frames of other sizes are resized to the first one's."""
    import cv2

    path = Path(path)
    with atomic_write(path, keep_suffix=True) as tmp:
        writer = None
        try:
            for f in frames:
                img = cv2.imread(str(f)) if isinstance(f, (str, Path)) else np.ascontiguousarray(f[..., ::-1])
                if writer is None:
                    h, w = img.shape[:2]
                    h, w = h - h % 2, w - w % 2  # most codecs want even sizes
                    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
                    if not writer.isOpened():
                        raise OSError(f"cv2.VideoWriter cannot open {tmp}")
                if img.shape[:2] != (h, w):
                    img = cv2.resize(img, (w, h))
                writer.write(img)
        finally:
            if writer is not None:
                writer.release()
        if writer is None:
            raise ValueError("write_video: no frames")
    return path


def plot_loss_curve(metrics_jsonl: str | Path, png: str | Path) -> Optional[Path]:
    """Train loss per logged step (and val loss where present) from a metrics.jsonl -> PNG (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics_jsonl, png = Path(metrics_jsonl), Path(png)
    if not metrics_jsonl.exists():
        return None
    rows = [json.loads(ln) for ln in metrics_jsonl.read_text().splitlines() if ln.strip()]
    train = [(r["step"], r.get("loss_avg", r.get("loss"))) for r in rows if r.get("split") == "train"]
    val = [(r["step"], r["total"]) for r in rows if r.get("split") == "val" and "total" in r]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    if train:
        ax.plot(*zip(*train), label="train (mean over log window)")
    if val:
        ax.plot(*zip(*val), "o-", label="val")
    ax.set_xlabel("step")
    ax.set_ylabel("total loss")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with atomic_write(png, keep_suffix=True) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return png
