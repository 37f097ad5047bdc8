"""Pictures: BEV panels, camera panels with the planned trajectory, loss curves, videos.

Display orientation is decided here and only here: BEV panels show the ego heading *up* and the ego's left on the
*left*, i.e. display row = X - 1 - i (axis -2, x forward) and display column = Y - 1 - j (axis -1, y left).
Every array that enters is in the docs/design.md convention; images that leave are RGB uint8 (H, W, 3).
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
LABELS = {  # legend text of each colour
    "drivable": "drivable area",
    "lane": "lane divider",
    "vehicle_now": "vehicle (now)",
    "vehicle_future": "vehicle (future)",
    "pedestrian_now": "pedestrian (now)",
    "pedestrian_future": "pedestrian (future)",
    "ego": "ego car (arrow: heading)",
    "gt": "expert (GT) trajectory",
    "sampled": "sampled trajectories",
    "selected": "selected (lowest cost)",
    "refined": "refined (planned)",
}
BEV_PANEL_PX = 512  # BEV panels are upscaled to about this many pixels on their long side
FONT = 0.5  # cv2.FONT_HERSHEY_SIMPLEX scale of titles and labels


# ---------------------------------------------------------------------------------------------- BEV


def bev_to_display(grid: np.ndarray) -> np.ndarray:
    """(X, Y, ...) array in the BEV convention -> (X, Y, ...) display array (forward up, left on the left)."""
    return grid[::-1, ::-1]


def metric_to_display(
    xy: np.ndarray, x_bound: Sequence[float], y_bound: Sequence[float], scale: float = 1.0
) -> np.ndarray:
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


def panel_scale(X: int, Y: int) -> int:
    """Integer upscaling of an (X, Y) BEV grid to about BEV_PANEL_PX pixels on its long side."""
    return max(1, int(round(BEV_PANEL_PX / max(X, Y))))


def draw_ego(
    img: np.ndarray,
    x_bound: Sequence[float],
    y_bound: Sequence[float],
    scale: float,
    ego_size: tuple[float, float, float],
) -> None:
    """The ego footprint (filled, outlined) at the origin with a heading arrow, into a BEV panel (H, W, 3).

    ego_size: (length, width, rear_axle_to_center) m; the frame origin is the rear axle."""
    import cv2

    length, width, ahead = ego_size
    front, back = ahead + length / 2, ahead - length / 2
    corners = np.array([[front, width / 2], [front, -width / 2], [back, -width / 2], [back, width / 2]])
    pts = np.round(metric_to_display(corners, x_bound, y_bound, scale)).astype(np.int32)
    cv2.fillPoly(img, [pts], COLORS["ego"])
    cv2.polylines(img, [pts], True, (0, 0, 0), 1, cv2.LINE_AA)
    # heading: an arrow from the footprint centre to a car length ahead of its front
    a, b = metric_to_display(np.array([[ahead, 0.0], [front + length, 0.0]]), x_bound, y_bound, scale)
    cv2.arrowedLine(
        img,
        tuple(int(v) for v in np.round(a)),
        tuple(int(v) for v in np.round(b)),
        (0, 0, 0),
        2,
        cv2.LINE_AA,
        tipLength=0.35,
    )


def draw_scale_bar(img: np.ndarray, metres_per_pixel: float) -> None:
    """A metric scale bar (a round length, about a fifth of the panel width) in the bottom-left corner."""
    import cv2

    H, W = img.shape[:2]
    target = W / 5 * metres_per_pixel
    length = max((v for v in (1, 2, 5, 10, 20, 50, 100) if v <= target), default=1)
    px = int(round(length / metres_per_pixel))
    x0, y0 = 10, H - 12
    cv2.rectangle(img, (x0 - 5, y0 - 22), (x0 + px + 5, y0 + 6), (255, 255, 255), -1)
    cv2.line(img, (x0, y0), (x0 + px, y0), (0, 0, 0), 3)
    for x in (x0, x0 + px):
        cv2.line(img, (x, y0 - 5), (x, y0 + 4), (0, 0, 0), 2)
    cv2.putText(img, f"{length} m", (x0, y0 - 8), cv2.FONT_HERSHEY_SIMPLEX, FONT, (0, 0, 0), 1, cv2.LINE_AA)


def render_bev(
    x_bound: Sequence[float],
    y_bound: Sequence[float],
    *,
    drivable: Optional[np.ndarray] = None,
    lane: Optional[np.ndarray] = None,
    vehicles: Optional[np.ndarray] = None,
    pedestrians: Optional[np.ndarray] = None,
    trajectories: Optional[dict] = None,
    ego_size: tuple[float, float, float] = (4.084, 1.85, 1.44),
    scale: Optional[int] = None,
    title: Optional[str] = None,
) -> np.ndarray:
    """One BEV panel, RGB uint8 (X * scale, Y * scale, 3), forward up, with the ego car and a scale bar.

    drivable, lane: (X, Y) {0, 1}. vehicles, pedestrians: (S', X, Y) {0, 1} with index 0 = now and the rest the
    future (drawn lighter, behind). trajectories: name -> (T, 3) or (K, T, 3) metric (x, y, yaw) arrays; known
    names (sampled, selected, refined, gt) get their colours. ego_size: (length, width, rear_axle_to_center).
    scale: pixels per cell (None: :func:`panel_scale`).
    """
    import cv2

    X = int(round((x_bound[1] - x_bound[0]) / x_bound[2]))
    Y = int(round((y_bound[1] - y_bound[0]) / y_bound[2]))
    scale = scale or panel_scale(X, Y)
    img = np.full((X, Y, 3), COLORS["background"], dtype=np.uint8)
    if drivable is not None:
        _paint(img, bev_to_display(drivable > 0), COLORS["drivable"])
    if lane is not None:
        _paint(img, bev_to_display(lane > 0), COLORS["lane"])
    for arr, now_c, fut_c in (
        (vehicles, "vehicle_now", "vehicle_future"),
        (pedestrians, "pedestrian_now", "pedestrian_future"),
    ):
        if arr is None:
            continue
        arr = np.asarray(arr)
        if arr.ndim == 2:
            arr = arr[None]
        if arr.shape[0] > 1:
            _paint(img, bev_to_display(arr[1:].max(0) > 0), COLORS[fut_c], 0.8)
        _paint(img, bev_to_display(arr[0] > 0), COLORS[now_c])
    img = cv2.resize(img, (Y * scale, X * scale), interpolation=cv2.INTER_NEAREST)
    draw_ego(img, x_bound, y_bound, scale, ego_size)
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
                cv2.circle(img, (int(p[0]), int(p[1])), 3, color, -1)
    draw_scale_bar(img, x_bound[2] / scale)
    cv2.rectangle(
        img, (0, 0), (img.shape[1] - 1, img.shape[0] - 1), (160, 160, 160), 1
    )  # panel edge on white
    if title:
        _put_title(img, title)
    return img


def overlay_cost(
    cost: np.ndarray,
    scale: Optional[int] = None,
    title: Optional[str] = None,
    x_bound: Optional[Sequence[float]] = None,
    y_bound: Optional[Sequence[float]] = None,
    ego_size: tuple[float, float, float] = (4.084, 1.85, 1.44),
) -> np.ndarray:
    """Learned cost map (X, Y) -> RGB uint8 (X * scale, Y * scale, 3) panel, forward up, with a low -> high colour
    key; with the grid's ``x_bound`` / ``y_bound`` also the ego car and a scale bar."""
    import cv2

    rgb = bev_to_display(cost_to_rgb(cost))
    X, Y = rgb.shape[:2]
    scale = scale or panel_scale(X, Y)
    img = cv2.resize(np.ascontiguousarray(rgb), (Y * scale, X * scale), interpolation=cv2.INTER_NEAREST)
    if x_bound is not None and y_bound is not None:
        draw_ego(img, x_bound, y_bound, scale, ego_size)
        draw_scale_bar(img, x_bound[2] / scale)
    # colour key (2nd-98th percentile of this map)
    ramp = cost_to_rgb(np.linspace(0, 1, 128)[None].repeat(10, 0))
    W = img.shape[1]
    x0, y0 = W - 128 - 12, img.shape[0] - 34
    cv2.rectangle(img, (x0 - 6, y0 - 20), (W - 6, y0 + 16), (255, 255, 255), -1)
    img[y0 : y0 + 10, x0 : x0 + 128] = ramp
    cv2.putText(img, "low", (x0, y0 - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "high cost", (x0 + 60, y0 - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    if title:
        _put_title(img, title)
    return img


def _put_title(img: np.ndarray, text: str) -> None:
    import cv2

    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, FONT + 0.1, 1)
    cv2.rectangle(img, (0, 0), (w + 10, h + 12), (255, 255, 255), -1)
    cv2.putText(img, text, (5, h + 6), cv2.FONT_HERSHEY_SIMPLEX, FONT + 0.1, (0, 0, 0), 1, cv2.LINE_AA)


def legend(width: int, names: Sequence[str]) -> np.ndarray:
    """A legend strip RGB uint8 (h, width, 3): a swatch (layers) or a line (trajectories) per COLORS name, with
    its LABELS text, wrapped onto as many rows as needed."""
    import cv2

    lines = {"gt", "sampled", "selected", "refined"}
    items = []
    for n in names:
        (tw, _), _ = cv2.getTextSize(LABELS.get(n, n), cv2.FONT_HERSHEY_SIMPLEX, FONT, 1)
        items.append((n, 30 + tw + 24))
    rows, row, used = [], [], 10
    for n, w in items:
        if row and used + w > width:
            rows.append(row)
            row, used = [], 10
        row.append(n)
        used += w
    rows.append(row)
    row_h = 26
    img = np.full((row_h * len(rows) + 8, width, 3), 255, dtype=np.uint8)
    for r, names_r in enumerate(rows):
        x, yc = 10, 4 + r * row_h + row_h // 2
        for n in names_r:
            c = COLORS.get(n, (0, 0, 0))
            if n in lines:
                cv2.line(img, (x, yc), (x + 22, yc), c, 1 if n == "sampled" else 3, cv2.LINE_AA)
            else:
                cv2.rectangle(img, (x, yc - 8), (x + 22, yc + 8), c, -1)
                cv2.rectangle(img, (x, yc - 8), (x + 22, yc + 8), (90, 90, 90), 1)
            label = LABELS.get(n, n)
            cv2.putText(
                img, label, (x + 30, yc + 5), cv2.FONT_HERSHEY_SIMPLEX, FONT, (0, 0, 0), 1, cv2.LINE_AA
            )
            (tw, _), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, FONT, 1)
            x += 30 + tw + 24
    return img


# ---------------------------------------------------------------------------------------------- cameras


def project_ego_points(
    points: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray, min_depth: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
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


def draw_trajectory_on_camera(
    image: np.ndarray,
    trajectory: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    color=COLORS["refined"],
) -> np.ndarray:
    """Draw a trajectory (T, 3) (x, y, yaw in the ego frame, on the ground z = 0) into image (H, W, 3) uint8.

    The path starts at the ego origin; points behind the camera are dropped. Returns a new image.
    """
    import cv2

    img = np.ascontiguousarray(image.copy())
    traj = np.asarray(trajectory, dtype=np.float64)
    pts = np.concatenate([np.zeros((1, 3)), np.c_[traj[:, :2], np.zeros(len(traj))]], 0)
    # densify so that a segment partly behind the camera still draws its visible part
    dense = np.concatenate(
        [np.linspace(pts[k], pts[k + 1], 8, endpoint=False) for k in range(len(pts) - 1)] + [pts[-1:]], 0
    )
    uv, ok = project_ego_points(dense, intrinsics, extrinsics)
    uv = np.round(uv).astype(np.int32)
    for a in range(len(uv) - 1):
        if ok[a] and ok[a + 1]:
            cv2.line(img, tuple(map(int, uv[a])), tuple(map(int, uv[a + 1])), color, 2, cv2.LINE_AA)
    return img


def camera_grid(images: Sequence[np.ndarray], names: Sequence[str]) -> np.ndarray:
    """Six RGB uint8 (H, W, 3) camera images (docs/design.md order) -> a 2 x 3 mosaic (front row on top, back row
    below, each back image mirrored so that left stays left as seen from above)."""
    import cv2

    tiles = []
    for img, name in zip(images, names):
        tile = np.ascontiguousarray(img[:, ::-1] if name.startswith("CAM_BACK") else img)
        cv2.putText(
            tile,
            name.replace("CAM_", ""),
            (3, 11),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.35,
            (255, 255, 0),
            1,
            cv2.LINE_AA,
        )  # drawn at the tile's own resolution; the mosaic is scaled up afterwards
        tiles.append(tile)
    while len(tiles) % 3:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[r : r + 3], 1) for r in range(0, len(tiles), 3)]
    return np.concatenate(rows, 0)


def hstack_panels(panels: Sequence[np.ndarray], pad: int = 4) -> np.ndarray:
    """Side by side RGB uint8 panels, vertically centred on a white canvas."""
    H = max(p.shape[0] for p in panels)
    out = []
    for p in panels:
        top = (H - p.shape[0]) // 2
        canvas = np.full((H, p.shape[1] + pad, 3), 255, dtype=np.uint8)
        canvas[top : top + p.shape[0], : p.shape[1]] = p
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
