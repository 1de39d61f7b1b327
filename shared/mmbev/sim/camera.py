"""Rendering the six cameras with OpenCV + numpy: ground (roads, markings), sky, and oriented boxes as shaded,
textured, occluding solids with a real z-buffer.

Geometry is exact w.r.t. the calibration: every pixel (u, v) has the camera-frame ray (x, y, 1) =
K^-1 (u, v, 1), so a plane n.p = d is met at camera depth z = d / (n . ray). Faces are rasterised with
cv2.fillConvexPoly (sub-pixel vertices) over their bounding rectangle and depth-tested per pixel against the ground
plane's depth, which is fixed per camera because the ground is the plane z = 0 of the (yaw-only, z = 0) ego frame.
Pixel centres sit at integer (u, v), as geometry.project_to_image assumes.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mmbev.core.geometry import box_corners
from mmbev.core.sensors import SensorCalib
from mmbev.sim.layout import (KIND_BUILDING, KIND_CANOPY, KIND_POLE, KIND_TRUNK, KIND_WALL, Ground, Solids, _hash01)

NEAR_M = 0.1
GROUND_FAR_M = 400.0  # beyond this the ground melts into the horizon haze (depth 0, like the sky)
RENDER_FAR_M = 160.0  # solids farther than this are not drawn
SUBPIXEL_BITS = 4
NOISE_EXTRA_ROWS = 97

# Faces of geometry.box_corners' 8 corners, vertices in cyclic order, with their box-local outward normals.
FACES = (
    ((0, 1, 2, 3), (1, 0, 0)), ((5, 4, 7, 6), (-1, 0, 0)), ((4, 0, 3, 7), (0, 1, 0)),
    ((1, 5, 6, 2), (0, -1, 0)), ((0, 4, 5, 1), (0, 0, 1)), ((3, 2, 6, 7), (0, 0, -1)),
)


@dataclass
class Lighting:
    sun_dir: np.ndarray  # (3,) unit vector towards the sun, global frame
    ambient: float
    exposure: float
    tint: np.ndarray  # (3,) BGR white balance
    noise_std: float
    sky_zenith: np.ndarray  # (3,) BGR 0..1
    sky_horizon: np.ndarray  # (3,) BGR 0..1


def scaled_intrinsic(calib: SensorCalib, width: int, height: int) -> np.ndarray:
    """The calibration's K for an image of width x height (nuScenes K is for 1600 x 900)."""
    k = np.array(calib.intrinsic, float)
    k[0] *= width / calib.width
    k[1] *= height / calib.height
    return k


def clip_polygon_near(poly: np.ndarray, near: float = NEAR_M) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (N, 3) against the plane z = near."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        a_in, b_in = a[2] >= near, b[2] >= near
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


class CameraModel:
    """Everything about one camera that does not change with time: rays, the ground's depth and position."""

    def __init__(self, calib: SensorCalib, width: int, height: int, lighting: Lighting, noise_seed: int):
        self.channel = calib.channel
        self.width, self.height = width, height
        self.K = scaled_intrinsic(calib, width, height)
        self.cam_to_ego = calib.sensor_to_ego
        self.ego_to_cam = calib.ego_to_sensor
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        u = np.arange(width, dtype=np.float32)
        v = np.arange(height, dtype=np.float32)
        self.rx = np.broadcast_to(((u - cx) / fx)[None, :], (height, width))
        self.ry = np.broadcast_to(((v - cy) / fy)[:, None], (height, width))
        rot = self.cam_to_ego[:3, :3]
        self.cam_pos_ego = self.cam_to_ego[:3, 3]
        self.up_in_cam = rot[2].astype(np.float32)  # ego z axis in camera coordinates
        ray_e = [(rot[i, 0] * self.rx + rot[i, 1] * self.ry + rot[i, 2]).astype(np.float32) for i in range(3)]
        gz = ray_e[2]
        with np.errstate(divide="ignore"):
            depth = np.where(gz < -1e-6, -self.cam_pos_ego[2] / gz, np.inf).astype(np.float32)
        self.ground_mask = depth < GROUND_FAR_M
        self.ground_depth = np.where(self.ground_mask, depth, np.inf).astype(np.float32)
        # Ground colour is computed on a half-resolution grid and upsampled (markings stay sharp enough, 4x cheaper).
        self.half_shape = ((height + 1) // 2, (width + 1) // 2)
        hs = (slice(None, None, 2), slice(None, None, 2))
        half_depth = depth[hs]
        self.half_mask = half_depth < GROUND_FAR_M
        hd = half_depth[self.half_mask]
        self.half_ground_ego = np.stack([self.cam_pos_ego[0] + hd * ray_e[0][hs][self.half_mask],
                                         self.cam_pos_ego[1] + hd * ray_e[1][hs][self.half_mask]], 1)
        self.half_fog = (1.0 - np.exp(-hd / 180.0)).astype(np.float32)[:, None]
        # Sky: a gradient by elevation of the pixel ray (fixed per camera, the ego only yaws).
        elev = np.arctan2(gz, np.hypot(ray_e[0], ray_e[1]))
        s = np.clip(elev / np.radians(35.0), 0, 1)[..., None] ** 0.6
        self.sky = ((1 - s) * lighting.sky_horizon + s * lighting.sky_zenith).astype(np.float32)
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
        r2 = ((xx - cx) / width) ** 2 + ((yy - cy) / height) ** 2
        vignette = (1.0 - 0.35 * r2).astype(np.float32)[..., None]
        # Vignetting, exposure and white balance folded into one per-pixel gain.
        self.gain = (vignette * (lighting.exposure * 255.0) * lighting.tint).astype(np.float32)
        self.sky_mask = ~self.ground_mask[..., None]
        rng = np.random.default_rng(noise_seed)
        # Sensor noise: a fixed field taller than the image, a different window of it per frame (no per-frame RNG).
        self.noise_rows = NOISE_EXTRA_ROWS
        self.noise = (rng.standard_normal((height + NOISE_EXTRA_ROWS, width, 3)) * lighting.noise_std
                      ).astype(np.float32)
        self.lighting = lighting


def _pattern(kind: int, hf: np.ndarray, a: np.ndarray, h: np.ndarray, face_axis: int, main, second):
    """Per-pixel colour (n, 3) of a face from its texture coordinates: hf fraction of object height, a metres along
    the face, h metres above ground. face_axis: 0 front/back, 1 side, 2 top/bottom."""
    n = hf.shape[0]
    col = np.empty((n, 3), np.float32)
    col[:] = main
    vertical = face_axis != 2
    if kind == 0:  # car: glass greenhouse, dark wheel strip
        if vertical:
            col[(hf > 0.58) & (hf < 0.93)] = second
            col[hf < 0.22] *= 0.3
    elif kind in (1, 2):  # truck / construction vehicle: windscreen on the front face, dark chassis
        if face_axis == 0:
            col[(hf > 0.6) & (hf < 0.88)] = second
        if vertical:
            col[hf < 0.2] *= 0.3
    elif kind == 3:  # bus: window band with pillars
        if vertical:
            band = (hf > 0.45) & (hf < 0.85) & ((a % 1.3) > 0.15)
            col[band] = second
            col[hf < 0.12] *= 0.3
    elif kind == 4:  # trailer: ribbed container on a dark chassis
        if vertical:
            col[(a % 0.6) < 0.06] *= 0.75
            col[hf < 0.22] *= 0.25
    elif kind == 5:  # barrier: striped or concrete
        if vertical and main[2] > 0.5 and main[0] < 0.4:
            col[(a % 1.0) < 0.5] = second
    elif kind in (6, 7):  # motorcycle / bicycle: dark frame below, rider above, helmet/head on top
        lower = hf < 0.5
        col[lower] = np.asarray(main) * 0.6
        col[~lower] = second
        col[hf > 0.88] = (0.1, 0.1, 0.1) if kind == 6 else (0.45, 0.6, 0.8)
    elif kind == 8:  # pedestrian: trousers, shirt, head
        col[hf < 0.47] = second
        col[hf > 0.86] = (0.45, 0.58, 0.78)
        col[hf > 0.95] = (0.1, 0.12, 0.15)
    elif kind == 9:  # traffic cone: white reflective band, black base
        col[(hf > 0.45) & (hf < 0.68)] = second
        col[hf < 0.07] = (0.05, 0.05, 0.05)
    elif kind == KIND_BUILDING:
        if vertical:
            win = ((a % 3.0) > 0.7) & ((a % 3.0) < 2.3) & ((h % 3.2) > 1.0) & ((h % 3.2) < 2.4)
            col[win] = second
        else:
            col *= 0.8
    elif kind == KIND_CANOPY:
        col *= (0.7 + 0.6 * _hash01(np.floor(a * 3), np.floor(h * 3), 5))[:, None]
    elif kind in (KIND_WALL, KIND_TRUNK, KIND_POLE):
        col *= (0.9 + 0.2 * _hash01(np.floor(a * 4), np.floor(h * 4), 6))[:, None]
    return col


SHADOW_RANGE_M = 60.0
SHADOW_DARKEN = 0.55
ACTOR_KINDS_MAX = 9  # kinds 0..9 are the ten classes


def _contact_shadows(cam: CameraModel, img: np.ndarray, solids: Solids, g2c: np.ndarray) -> None:
    """Darken the ground under and down-sun of each actor: its footprint swept a little away from the sun."""
    sun = cam.lighting.sun_dir
    push = -sun[:2] / max(sun[2], 0.25)  # ground shift per metre of height, away from the sun
    h, w = cam.height, cam.width
    for i in np.nonzero(solids.kind <= ACTOR_KINDS_MAX)[0]:
        size = solids.size_wlh[i]
        foot = box_corners(solids.center[i], size + [0.1, 0.1, 0.0], float(solids.yaw[i]))
        foot = foot[foot[:, 2] < solids.center[i, 2]]  # the bottom four
        foot[:, 2] = 0.0
        shifted = foot.copy()
        shifted[:, :2] += push * min(size[2], 2.0) * 0.5
        pts_g = np.concatenate([foot, shifted])
        pts_c = pts_g @ g2c[:3, :3].T + g2c[:3, 3]
        if pts_c[:, 2].max() < NEAR_M or np.linalg.norm(pts_c.mean(0)) > SHADOW_RANGE_M:
            continue
        if pts_c[:, 2].min() < NEAR_M:
            continue  # too close to clip cleanly; the body covers it anyway
        uv = pts_c[:, :2] / pts_c[:, 2:3] @ cam.K[:2, :2].T + cam.K[:2, 2]
        hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2)
        x0, y0 = max(int(np.floor(hull[:, 0].min())), 0), max(int(np.floor(hull[:, 1].min())), 0)
        x1, y1 = min(int(np.ceil(hull[:, 0].max())) + 1, w), min(int(np.ceil(hull[:, 1].max())) + 1, h)
        if x0 >= x1 or y0 >= y1:
            continue
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        pts = np.round((hull - [x0, y0]) * (1 << SUBPIXEL_BITS)).astype(np.int32)
        cv2.fillConvexPoly(mask, pts, 1, lineType=cv2.LINE_AA, shift=SUBPIXEL_BITS)
        sel = (mask > 0) & cam.ground_mask[y0:y1, x0:x1]
        img[y0:y1, x0:x1][sel] *= SHADOW_DARKEN


def render(cam: CameraModel, ground: Ground, solids: Solids, global_to_ego: np.ndarray, ego_yaw: float,
           ego_xy: np.ndarray, frame_seed: int, want_depth: bool):
    """One image (H, W, 3) uint8 BGR and optionally the depth map (H, W) float32 (camera z, 0 = sky/none)."""
    lt = cam.lighting
    h, w = cam.height, cam.width
    # Ground: colour at half resolution in the global frame, fogged toward the horizon haze, then upsampled.
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    ge = cam.half_ground_ego
    gx = ego_xy[0] + c * ge[:, 0] - s * ge[:, 1]
    gy = ego_xy[1] + s * ge[:, 0] + c * ge[:, 1]
    gcol, _ = ground.appearance(gx, gy)
    ground_light = lt.ambient + (1 - lt.ambient) * max(lt.sun_dir[2], 0.0)
    gcol = gcol * ground_light * (1 - cam.half_fog) + lt.sky_horizon * cam.half_fog
    half = np.empty(cam.half_shape + (3,), np.float32)
    half[:] = lt.sky_horizon
    half[cam.half_mask] = gcol
    img = cv2.resize(half, (w, h), interpolation=cv2.INTER_LINEAR)
    np.copyto(img, cam.sky, where=cam.sky_mask)
    zbuf = cam.ground_depth.copy()
    if len(solids):
        _contact_shadows(cam, img, solids, cam.ego_to_cam @ global_to_ego)

    # Solids: camera-frame corners of every box at once, then face by face.
    if len(solids):
        g2c = cam.ego_to_cam @ global_to_ego
        centers_cam = solids.center @ g2c[:3, :3].T + g2c[:3, 3]
        dist = np.linalg.norm(centers_cam, axis=1)
        radius = np.linalg.norm(solids.size_wlh, axis=1) / 2
        # Cull: too far, or entirely behind the image plane.
        keep = (dist - radius < RENDER_FAR_M) & (centers_cam[:, 2] + radius > NEAR_M)
        order = np.nonzero(keep)[0]
        order = order[np.argsort(dist[order])]  # near first: later faces mostly fail the depth test early
        up = cam.up_in_cam
        cam_h = cam.cam_pos_ego[2]
        for i in order:
            yaw = float(solids.yaw[i])
            corners_g = box_corners(solids.center[i], solids.size_wlh[i], yaw)
            corners = corners_g @ g2c[:3, :3].T + g2c[:3, 3]
            cy_, sy_ = np.cos(yaw), np.sin(yaw)
            local_to_global = np.array([[cy_, -sy_, 0], [sy_, cy_, 0], [0, 0, 1]])
            bottom_z = solids.center[i, 2] - solids.size_wlh[i, 2] / 2
            height = solids.size_wlh[i, 2]
            for verts, n_local in FACES:
                n_g = local_to_global @ np.array(n_local, float)
                n_c = g2c[:3, :3] @ n_g
                poly = corners[list(verts)]
                d_plane = float(n_c @ poly[0])
                if d_plane >= 0:  # the camera is behind this face (back-face)
                    continue
                clipped = clip_polygon_near(poly)
                if len(clipped) < 3:
                    continue
                uv = clipped[:, :2] / clipped[:, 2:3]
                uv = uv @ cam.K[:2, :2].T + cam.K[:2, 2]
                x0 = max(int(np.floor(uv[:, 0].min())), 0)
                x1 = min(int(np.ceil(uv[:, 0].max())) + 1, w)
                y0 = max(int(np.floor(uv[:, 1].min())), 0)
                y1 = min(int(np.ceil(uv[:, 1].max())) + 1, h)
                if x0 >= x1 or y0 >= y1:
                    continue
                mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
                pts = np.round((uv - [x0, y0]) * (1 << SUBPIXEL_BITS)).astype(np.int32)
                cv2.fillConvexPoly(mask, pts, 1, lineType=cv2.LINE_8, shift=SUBPIXEL_BITS)
                rx = cam.rx[y0:y1, x0:x1]
                ry = cam.ry[y0:y1, x0:x1]
                denom = n_c[0] * rx + n_c[1] * ry + n_c[2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    z = d_plane / denom
                sel = (mask > 0) & (z > NEAR_M) & (z < zbuf[y0:y1, x0:x1])
                if not sel.any():
                    continue
                zs = z[sel]
                rxs, rys = rx[sel], ry[sel]
                h_pix = cam_h + zs * (up[0] * rxs + up[1] * rys + up[2])
                hf = (h_pix - bottom_z) / height
                axis = int(np.argmax(np.abs(n_local)))
                tangent_local = np.array([0.0, 1.0, 0.0]) if axis == 0 else np.array([1.0, 0.0, 0.0])
                t_c = g2c[:3, :3] @ (local_to_global @ tangent_local)
                a = zs * (t_c[0] * rxs + t_c[1] * rys + t_c[2]) - float(t_c @ corners[verts[0]])
                a = np.abs(a)
                col = _pattern(int(solids.kind[i]), hf, a, h_pix, axis, solids.color[i], solids.color2[i])
                light = lt.ambient + (1 - lt.ambient) * max(float(n_g @ lt.sun_dir), 0.0)
                img[y0:y1, x0:x1][sel] = col * light
                zbuf[y0:y1, x0:x1][sel] = zs

    img *= cam.gain
    off = int(frame_seed % cam.noise_rows)
    img += cam.noise[off:off + h]
    np.clip(img, 0, 255, out=img)
    out = img.astype(np.uint8)
    depth = None
    if want_depth:
        depth = np.where(np.isfinite(zbuf), zbuf, 0.0).astype(np.float32)
    return out, depth
