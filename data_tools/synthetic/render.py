"""Library renderer: world state at time t + ego pose -> six camera images with depth and object-id buffers, and
-> a LIDAR_TOP sweep.

Cameras: the ground is one homography per camera (pixel -> the scene's ground plane, z = gx x + gy y + z0: a
gentle grade per location) sampling the city's ground
texture with cv2.warpPerspective; cuboids (agents and buildings) are back-face culled, clipped at a near plane,
filled with cv2.fillConvexPoly and depth-tested per pixel against the exact plane depth of each face. Pixel
(row r, col c) is the ray through image coordinates (u, v) = (c, r) (OpenCV convention: integer coordinates are
pixel centres). LiDAR: 32 rings ray-cast against the ground plane and the same cuboids (slab test).

Id buffers: 0 = ground or sky, k >= 1 = agent with ``Agent.index`` k, -1 - b = building b.
Depth buffers: camera z (m) along the optical axis, 0 where nothing is hit (sky).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from stp3.config import CAMERAS

from .mapgeom import MATERIAL_INTENSITY, build_map, ground_texture, material_raster
from .world import PEDESTRIAN, City, SceneWorld

# nuScenes-like rig: translation in the ego frame (m), yaw (deg), focal length at 1600 px width
CAMERA_SPECS = {
    "CAM_FRONT_LEFT": ((1.52, 0.49, 1.51), 55.0, 1266.4),
    "CAM_FRONT": ((1.70, 0.02, 1.51), 0.0, 1266.4),
    "CAM_FRONT_RIGHT": ((1.50, -0.49, 1.52), -55.0, 1266.4),
    "CAM_BACK_LEFT": ((1.04, 0.48, 1.56), 110.0, 1266.4),
    "CAM_BACK": ((0.03, 0.00, 1.57), 180.0, 809.2),
    "CAM_BACK_RIGHT": ((1.03, -0.48, 1.55), -110.0, 1266.4),
}
LIDAR_TRANSLATION = (0.94, 0.0, 1.84)
LIDAR_YAW = -90.0  # like nuScenes: the LiDAR's x axis points to the ego's right, y forward
LIDAR_ELEVATIONS = np.linspace(-30.67, 10.67, 32)  # HDL-32E-like rings (deg), ring 0 lowest
LIDAR_RANGE = 80.0
NEAR = 0.2  # camera near plane (m)

# columns: camera axes (x right, y down, z forward) in the ego frame, for a camera looking along ego x
CAM_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
# box corners (unit), faces as corner indices counter-clockwise seen from outside, and outward normals (box frame)
_CORNERS = np.array(
    [[1, 1, 0], [1, -1, 0], [-1, -1, 0], [-1, 1, 0], [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]],
    dtype=np.float64,
)
_FACES = np.array([[0, 1, 5, 4], [2, 3, 7, 6], [3, 0, 4, 7], [1, 2, 6, 5], [4, 5, 6, 7], [0, 3, 2, 1]])
_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)


def rotz(yaw_deg: float) -> np.ndarray:
    a = math.radians(yaw_deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])


@dataclass
class SensorRig:
    """Calibration of one scene: cam_to_ego / intrinsics per camera name, lidar_to_ego, image (width, height)."""

    image_size: tuple
    cam_to_ego: dict
    intrinsics: dict
    lidar_to_ego: np.ndarray
    lidar_azimuths: int = 1084


def make_rig(
    image_size: tuple, rng: np.random.Generator | None = None, lidar_azimuths: int = 1084
) -> SensorRig:
    """nuScenes-like rig for (width, height); with ``rng``, small per-scene calibration differences (few cm,
    few tenths of a degree of yaw) like nuScenes' per-log calibrations."""
    W, H = image_size
    cam_to_ego, intr = {}, {}
    for name in CAMERAS:
        t, yaw, f1600 = CAMERA_SPECS[name]
        t = np.array(t, dtype=np.float64)
        if rng is not None:
            t = t + rng.uniform(-0.02, 0.02, 3)
            yaw = yaw + rng.uniform(-0.3, 0.3)
        T = np.eye(4)
        T[:3, :3] = rotz(yaw) @ CAM_AXES  # columns: camera x, y, z axes in the ego frame
        T[:3, 3] = t
        cam_to_ego[name] = T
        f = f1600 * W / 1600.0
        intr[name] = np.array([[f, 0, (W - 1) / 2.0], [0, f, (H - 1) / 2.0], [0, 0, 1.0]])
    L = np.eye(4)
    L[:3, :3] = rotz(LIDAR_YAW)
    L[:3, 3] = LIDAR_TRANSLATION
    return SensorRig((int(W), int(H)), cam_to_ego, intr, L, lidar_azimuths)


@dataclass
class CameraFrame:
    """images (N, H, W, 3) uint8 RGB, depth (N, H, W) float32, ids (N, H, W) int32, in ``CAMERAS`` order;
    projected: dict agent index -> pixels of its unoccluded silhouette summed over the cameras."""

    images: np.ndarray
    depth: np.ndarray
    ids: np.ndarray
    projected: dict


class Renderer:
    """Static part of the world (ground texture, buildings) prepared once; render any scene state from any pose."""

    def __init__(self, city: City, seed: int = 0, texture_res: float = 0.1, city_map=None):
        self.city = city
        self.map = city_map if city_map is not None else build_map(city)  # a caller may hand in its own build
        self.res = texture_res
        self.materials = material_raster(self.map, texture_res)
        self.texture = ground_texture(self.materials, seed, city.grass_tint)
        self.sun = np.asarray(city.sun, np.float64) / np.linalg.norm(city.sun)  # towards the sun, world frame
        b = city.buildings
        self.bld_center = np.array([[x.center[0], x.center[1], 0.0] for x in b]).reshape(-1, 3)
        self.bld_size = np.array([x.size for x in b]).reshape(-1, 3)
        self.bld_yaw = np.array([x.yaw for x in b], dtype=np.float64)
        self.bld_colour = np.array([x.colour for x in b], dtype=np.float32).reshape(-1, 3)
        self._sky_cache: dict = {}

    # ------------------------------------------------------------------------------------------ scene boxes
    def _boxes(self, scene: SceneWorld, t: float, centre_xy: np.ndarray, radius: float):
        """All cuboids near ``centre_xy``: bottom centres (B, 3), sizes (B, 3) (l, w, h), yaws (B,),
        colours (B, 3), ids (B,)."""
        bx = scene.boxes(t)
        ctr = bx["center"].copy()
        ctr[:, 2] -= bx["size"][:, 2] / 2  # bottom centres
        cols = np.array([a.colour for a in scene.agents], dtype=np.float32).reshape(-1, 3)
        # buildings reach down to the lowest corner of their footprint on the graded ground
        half = self.bld_size[:, :2] / 2
        lows = [
            scene.ground_z(self.bld_center[:, :2] + half * np.array(sgn))
            for sgn in ((1, 1), (1, -1), (-1, 1), (-1, -1))
        ]
        bld = self.bld_center.copy()
        bsize = self.bld_size.copy()
        if len(bld):
            bld[:, 2] = np.min(lows, 0)
            bsize[:, 2] += np.max(lows, 0) - np.min(lows, 0)  # the nominal height above the highest corner
        centers = np.concatenate([ctr, bld])
        sizes = np.concatenate([bx["size"], bsize])
        yaws = np.concatenate([bx["yaw"], self.bld_yaw])
        colours = np.concatenate([cols, self.bld_colour])
        ids = np.concatenate([bx["index"], -1 - np.arange(len(self.bld_center))]).astype(np.int32)
        reach = np.hypot(sizes[:, 0], sizes[:, 1]) / 2
        keep = np.hypot(*(centers[:, :2] - centre_xy).T) < radius + reach
        return centers[keep], sizes[keep], yaws[keep], colours[keep], ids[keep]

    @staticmethod
    def _corners(centers, sizes, yaws) -> np.ndarray:
        """(B, 8, 3) world corners of bottom-centred boxes."""
        half = sizes * np.array([0.5, 0.5, 1.0])
        local = _CORNERS[None] * half[:, None]
        c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
        x = local[..., 0] * c - local[..., 1] * s
        y = local[..., 0] * s + local[..., 1] * c
        return np.stack([x, y, local[..., 2]], -1) + centers[:, None]

    # ------------------------------------------------------------------------------------------ cameras
    def cameras(self, scene: SceneWorld, t, ego_pose, rig: SensorRig, channels=CAMERAS) -> CameraFrame:
        """Render ``channels`` at scene time t (s) from ego_pose (4x4 ego -> world, or one per channel as a
        dict/list), with the scene's agents at time t (a float, or one per channel)."""
        W, H = rig.image_size
        n = len(channels)
        times = list(t) if np.ndim(t) else [float(t)] * n
        poses = (
            [ego_pose[c] for c in channels]
            if isinstance(ego_pose, dict)
            else (list(ego_pose) if np.ndim(ego_pose) == 3 else [ego_pose] * n)
        )
        images = np.empty((n, H, W, 3), np.uint8)
        depth = np.empty((n, H, W), np.float32)
        ids = np.empty((n, H, W), np.int32)
        projected: dict = {}
        cache = {}
        for k, name in enumerate(channels):
            key = times[k]
            if key not in cache:
                cache[key] = self._boxes(scene, times[k], poses[k][:2, 3], 250.0)
            cam_to_world = poses[k] @ rig.cam_to_ego[name]
            img, dep, idb = self._render_one(
                cam_to_world, rig.intrinsics[name], (W, H), cache[key], projected, scene.ground
            )
            images[k], depth[k], ids[k] = img, dep, idb
        return CameraFrame(images, depth, ids, projected)

    def _ground_sky(self, cam_to_world, K, size, ground=(0.0, 0.0, 0.0)):
        """Per-pixel ground depth tg (H, W), and the affine blend (a, b) with image = texture * a + b: haze on the
        ground, a sky gradient above the horizon (elevation measured from the ground plane). These depend on the
        camera's height above the ground plane, its tilt against it and the intrinsics only, not on the ego's
        position or yaw (the ego stands on the plane), so they are cached."""
        W, H = size
        n = np.array([-ground[0], -ground[1], 1.0])
        nn = np.linalg.norm(n)
        M = cam_to_world[:3, :3] @ _inv_intrinsics(K)
        C = cam_to_world[:3, 3]
        dn = (n / nn) @ M  # (3,): the ray's component along the plane normal per unit camera depth, per pixel
        hc = float(n @ C - ground[2]) / nn  # camera height above the plane
        key = (W, H, tuple(np.round(dn, 7)), round(hc, 7), tuple(np.round(K.ravel(), 9)))
        hit = self._sky_cache.get(key)
        if hit is not None:
            return hit
        u = np.arange(W, dtype=np.float64)[None, :]
        v = np.arange(H, dtype=np.float64)[:, None]
        dz = dn[0] * u + dn[1] * v + dn[2]
        with np.errstate(divide="ignore"):
            tg = np.where(dz < -1e-9, -hc / dz, np.inf)
        ground_px = tg < 1500.0
        tg = np.where(ground_px, tg, np.inf).astype(np.float32)
        Ki = _inv_intrinsics(K)  # |M p| = |K^-1 p|: the rotation keeps lengths
        norm = np.sqrt((Ki[0, 0] * u + Ki[0, 2]) ** 2 + (Ki[1, 1] * v + Ki[1, 2]) ** 2 + 1.0)
        elev = np.clip(dz / norm, 0, 1)[..., None]
        horizon = np.array([205, 215, 225], np.float32)
        sky = horizon * (1 - elev) + np.array([80, 130, 205], np.float32) * elev
        haze = (1 - np.exp(-np.where(ground_px, tg, 0) / 300.0))[..., None]
        a = np.where(ground_px[..., None], 1 - haze, 0).astype(np.float32)
        b = np.where(ground_px[..., None], horizon * haze, sky).astype(np.float32)
        if len(self._sky_cache) > 64:
            self._sky_cache.clear()
        self._sky_cache[key] = (tg, a, b)
        return tg, a, b

    def _render_one(self, cam_to_world, K, size, boxes, projected, ground=(0.0, 0.0, 0.0)):
        W, H = size
        R = cam_to_world[:3, :3]
        C = cam_to_world[:3, 3]
        M = R @ _inv_intrinsics(K)  # pixel (u, v, 1) -> world ray direction (camera z component = 1)
        # ground: intersection of the ray C + t M p with the plane n . X = z0, n = (-gx, -gy, 1), as a homography
        # pixel -> ground (x, y) -> texture (col, row): X_xy = (C_xy (n M p) + (z0 - n . C) M_xy p) / (n M p)
        n = np.array([-ground[0], -ground[1], 1.0])
        nM = n @ M
        h = ground[2] - n @ C
        G = np.stack([C[0] * nM + h * M[0], C[1] * nM + h * M[1], nM])
        # texel (c, r) covers x in [c res, (c + 1) res): its centre is at texture coordinate c
        A = np.array([[1.0 / self.res, 0, -0.5], [0, 1.0 / self.res, -0.5], [0, 0, 1.0]])
        tex = cv2.warpPerspective(
            self.texture,
            A @ G,
            (W, H),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(86, 125, 60),
        )
        tg, a, b = self._ground_sky(cam_to_world, K, size, ground)
        img = tex * a + b
        zbuf = tg.copy()
        idbuf = np.zeros((H, W), np.int32)
        self._draw_boxes(cam_to_world, K, (W, H), boxes, img, zbuf, idbuf, projected)
        depth = np.where(np.isfinite(zbuf), zbuf, 0).astype(np.float32)
        return cv2.convertScaleAbs(img), depth, idbuf  # img >= 0; saturates at 255

    def _draw_boxes(self, cam_to_world, K, size, boxes, img, zbuf, idbuf, projected):
        W, H = size
        centers, sizes, yaws, colours, ids = boxes
        if len(ids) == 0:
            return
        world_to_cam = _inv_rigid(cam_to_world)
        corners = self._corners(centers, sizes, yaws)  # (B, 8, 3)
        cc = corners @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
        in_front = (cc[..., 2] > NEAR).any(1)
        # frustum rejection on the projected x/z, y/z of corners in front (conservative)
        fx, cx = K[0, 0], K[0, 2]
        fy, cy = K[1, 1], K[1, 2]
        z = np.maximum(cc[..., 2], NEAR)
        uu = fx * cc[..., 0] / z + cx
        vv = fy * cc[..., 1] / z + cy
        behind = cc[..., 2] <= NEAR
        left = ((uu < 0) & ~behind).all(1) & ~behind.any(1)
        right = ((uu >= W) & ~behind).all(1) & ~behind.any(1)
        top = ((vv < 0) & ~behind).all(1) & ~behind.any(1)
        bottom = ((vv >= H) & ~behind).all(1) & ~behind.any(1)
        cand = np.nonzero(in_front & ~left & ~right & ~top & ~bottom)[0]
        if len(cand) == 0:
            return
        # face normals in world (rotate box-frame normals by yaw), shading from the sun
        Kinv = _inv_intrinsics(K)
        for b in cand:
            c, s = math.cos(yaws[b]), math.sin(yaws[b])
            Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
            nw = _NORMALS @ Rz.T  # (6, 3)
            shade = 0.55 + 0.45 * np.clip(nw @ self.sun, 0, 1)
            nc = nw @ world_to_cam[:3, :3].T  # normals in camera frame
            pts = cc[b]
            # a face is visible when the camera is on its outer side
            facing = np.einsum("fk,fk->f", nc, pts[_FACES[:, 0]]) < 0
            obj_mask = None
            for f in np.nonzero(facing)[0]:
                poly = _clip_near(pts[_FACES[f]])
                if poly is None:
                    continue
                uv = poly[:, :2] / poly[:, 2:3] * [fx, fy] + [cx, cy]
                x0 = int(max(math.floor(uv[:, 0].min()), 0))
                x1 = int(min(math.ceil(uv[:, 0].max()), W - 1))
                y0 = int(max(math.floor(uv[:, 1].min()), 0))
                y1 = int(min(math.ceil(uv[:, 1].max()), H - 1))
                if x1 < x0 or y1 < y0:
                    continue
                local = np.zeros((y1 - y0 + 1, x1 - x0 + 1), np.uint8)
                pix = np.round((uv - [x0, y0]) * 16).astype(np.int64)
                pix = np.clip(pix, -(2**26), 2**26).astype(np.int32)
                cv2.fillConvexPoly(local, pix, 1, lineType=cv2.LINE_8, shift=4)
                m = local.astype(bool)
                if not m.any():
                    continue
                # exact depth of the face plane n . X = d along each pixel's ray X = z K^-1 (u, v, 1)
                nrm = nc[f]
                d = float(nrm @ pts[_FACES[f][0]])
                q = Kinv.T @ nrm
                uu_ = np.arange(x0, x1 + 1, dtype=np.float64)[None]
                vv_ = np.arange(y0, y1 + 1, dtype=np.float64)[:, None]
                den = q[0] * uu_ + q[1] * vv_ + q[2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    zf = (d / den).astype(np.float32)
                m &= np.isfinite(zf) & (zf > NEAR * 0.5)
                if ids[b] > 0:
                    obj_mask = [] if obj_mask is None else obj_mask
                    obj_mask.append((y0, x0, m.copy()))
                zb = zbuf[y0 : y1 + 1, x0 : x1 + 1]
                win = m & (zf < zb)
                zb[win] = zf[win]
                idbuf[y0 : y1 + 1, x0 : x1 + 1][win] = ids[b]
                img[y0 : y1 + 1, x0 : x1 + 1][win] = colours[b] * shade[f]
            if obj_mask is not None:
                # unoccluded silhouette: union of the front faces (they share edge pixels, so OR, not add)
                oy = min(y for y, _, _ in obj_mask)
                ox = min(x for _, x, _ in obj_mask)
                sh = max(y + m.shape[0] for y, _, m in obj_mask) - oy
                sw = max(x + m.shape[1] for _, x, m in obj_mask) - ox
                sil = np.zeros((sh, sw), bool)
                for y0, x0, m in obj_mask:
                    sil[y0 - oy : y0 - oy + m.shape[0], x0 - ox : x0 - ox + m.shape[1]] |= m
                projected[int(ids[b])] = projected.get(int(ids[b]), 0) + int(sil.sum())

    # ------------------------------------------------------------------------------------------ LiDAR
    def lidar(
        self, scene: SceneWorld, t: float, ego_pose: np.ndarray, rig: SensorRig
    ) -> tuple[np.ndarray, np.ndarray]:
        """One sweep at scene time t from ego_pose (4x4). Returns points (P, 5) float32 in the LiDAR frame
        (x, y, z, intensity, ring) and ids (P,) int32 of the surface hit (0 = ground)."""
        L2W = ego_pose @ rig.lidar_to_ego
        el = np.radians(LIDAR_ELEVATIONS)
        az = np.linspace(-np.pi, np.pi, rig.lidar_azimuths, endpoint=False)
        ce, se = np.cos(el)[:, None], np.sin(el)[:, None]
        d_l = np.stack(
            [ce * np.cos(az)[None], ce * np.sin(az)[None], np.broadcast_to(se, (len(el), len(az)))], -1
        )
        ring = np.broadcast_to(np.arange(len(el))[:, None], (len(el), len(az))).reshape(-1)
        d_l = d_l.reshape(-1, 3)
        d_w = d_l @ L2W[:3, :3].T
        o = L2W[:3, 3]
        tbest = np.full(len(d_w), np.inf)
        n = np.array([-scene.ground[0], -scene.ground[1], 1.0])  # the ground plane n . X = z0
        dn = d_w @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            tg = np.where(dn < -1e-9, (scene.ground[2] - n @ o) / dn, np.inf)
        tbest = np.minimum(tbest, tg)
        hit_id = np.zeros(len(d_w), np.int32)
        centers, sizes, yaws, _, ids = self._boxes(scene, t, o[:2], LIDAR_RANGE)
        refl = np.where(ids > 0, 40.0, 25.0)
        peds = {a.index for a in scene.agents if a.kind is PEDESTRIAN}
        refl = np.where(np.isin(ids, list(peds)), 15.0, refl)
        intensity_box = np.zeros(len(d_w), np.float32)
        E, A = len(el), len(az)
        yaw_l = math.atan2(L2W[1, 0], L2W[0, 0])  # the LiDAR's heading (it is tilted by the grade only)
        corners = self._corners(centers, sizes, yaws)[:, :4, :2] - o[:2]  # (B, 4, 2) footprint rel. to sensor
        ang = np.arctan2(corners[..., 1], corners[..., 0])
        ctr_ang = np.arctan2(centers[:, 1] - o[1], centers[:, 0] - o[0])
        rel = (ang - ctr_ang[:, None] + np.pi) % (2 * np.pi) - np.pi
        step = 2 * np.pi / A
        # each box is tested only against the ray columns inside its azimuth interval (a few percent of rays)
        # (widened by a few columns: the grade's tilt shifts the azimuth of inclined rays by up to ~0.02 rad)
        i_lo = np.ceil((ctr_ang + rel.min(1) - yaw_l + np.pi) / step).astype(np.int64) - 4
        i_hi = np.floor((ctr_ang + rel.max(1) - yaw_l + np.pi) / step).astype(np.int64) + 4
        rows = np.arange(E)[:, None] * A
        for b in range(len(ids)):
            if i_hi[b] < i_lo[b]:
                continue
            cols = np.arange(i_lo[b], i_hi[b] + 1) % A
            sel = (rows + cols[None]).reshape(-1)
            t_hit = _ray_box(o, d_w[sel], centers[b], sizes[b], yaws[b])
            closer = t_hit < tbest[sel]
            if closer.any():
                s_ = sel[closer]
                tbest[s_] = t_hit[closer]
                hit_id[s_] = ids[b]
                intensity_box[s_] = refl[b]
        ok = tbest <= LIDAR_RANGE
        pts_w = o + d_w * np.where(ok, tbest, 0)[:, None]
        ground_hit = ok & (hit_id == 0)
        inten = intensity_box.copy()
        if ground_hit.any():
            col = np.clip((pts_w[ground_hit, 0] / self.res).astype(np.int64), 0, self.materials.shape[1] - 1)
            row = np.clip((pts_w[ground_hit, 1] / self.res).astype(np.int64), 0, self.materials.shape[0] - 1)
            inten[ground_hit] = MATERIAL_INTENSITY[self.materials[row, col]]
        p_l = d_l[ok] * tbest[ok, None]
        out = np.concatenate([p_l, inten[ok, None], ring[ok, None]], 1).astype(np.float32)
        return out, hit_id[ok].astype(np.int32)


def _inv_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 (closed form: cheaper and thread-free compared with np.linalg.inv)."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _inv_intrinsics(K: np.ndarray) -> np.ndarray:
    """Inverse of a 3x3 pinhole matrix without skew."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return np.array([[1 / fx, 0, -cx / fx], [0, 1 / fy, -cy / fy], [0, 0, 1.0]])


def _ray_box(o: np.ndarray, d: np.ndarray, center: np.ndarray, size: np.ndarray, yaw: float) -> np.ndarray:
    """Entry distance of rays o + t d (o (3,), d (R, 3)) into a bottom-centred box rotated by yaw about z
    (slab test); inf where missed. (R,)"""
    c, s = math.cos(yaw), math.sin(yaw)
    ox, oy = o[0] - center[0], o[1] - center[1]
    lo = np.array([c * ox + s * oy, -s * ox + c * oy, o[2] - center[2]])
    ld = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
    bmin = np.array([-size[0] / 2, -size[1] / 2, 0.0])
    bmax = np.array([size[0] / 2, size[1] / 2, size[2]])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (bmin - lo) / ld
        t2 = (bmax - lo) / ld
    # a ray parallel to a slab: inside the slab -> no constraint, outside -> miss
    inside = (lo >= bmin) & (lo <= bmax)
    par = ld == 0
    tmin = np.where(par, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2)).max(1)
    tmax = np.where(par, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2)).min(1)
    return np.where((tmin <= tmax) & (tmin > 0.05), tmin, np.inf)


def _clip_near(poly: np.ndarray) -> np.ndarray | None:
    """Clip a camera-frame polygon (V, 3) to z >= NEAR (Sutherland-Hodgman against one plane)."""
    z = poly[:, 2]
    if (z >= NEAR).all():
        return poly
    if (z < NEAR).all():
        return None
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            w = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + w * (b - a))
    return np.array(out) if len(out) >= 3 else None
