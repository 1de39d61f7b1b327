"""Rendering the six cameras: ground (roads, markings), sky, and oriented boxes as shaded, textured, occluding
solids with a real z-buffer.

Geometry is exact w.r.t. the calibration: every pixel (u, v) has the camera-frame ray (x, y, 1) =
K^-1 (u, v, 1), so a plane n.p = d is met at camera depth z = d / (n . ray). The ground's depth is fixed per camera
(the ground is the plane z = 0 of the yaw-only, z = 0 ego frame); the solids are culled against the view frustum
here and rasterised, z-tested and shaded per pixel by the compiled kernels (mmbev.sim.kernels): a pixel belongs to a
face when its centre lies inside the face's projection. Pixel centres sit at integer (u, v), as
geometry.project_to_image assumes.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mmbev.core.sensors import SensorCalib
from mmbev.sim import kernels
from mmbev.sim.layout import Ground, Solids

NEAR_M = 0.1
GROUND_FAR_M = 400.0  # beyond this the ground melts into the horizon haze (depth 0, like the sky)
RENDER_FAR_M = 160.0  # solids farther than this are not drawn
NOISE_EXTRA_ROWS = 97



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
        self.rx = np.ascontiguousarray(np.broadcast_to(((u - cx) / fx)[None, :], (height, width)))
        self.ry = np.ascontiguousarray(np.broadcast_to(((v - cy) / fy)[:, None], (height, width)))
        rot = self.cam_to_ego[:3, :3]
        self.cam_pos_ego = self.cam_to_ego[:3, 3]
        self.up_in_cam = rot[2].astype(np.float32)  # ego z axis in camera coordinates
        ray_e = [(rot[i, 0] * self.rx + rot[i, 1] * self.ry + rot[i, 2]).astype(np.float32) for i in range(3)]
        gz = ray_e[2]
        with np.errstate(divide="ignore"):
            depth = np.where(gz < -1e-6, -self.cam_pos_ego[2] / gz, np.inf).astype(np.float32)
        self.ground_mask = depth < GROUND_FAR_M
        self.ground_depth = np.where(self.ground_mask, depth, np.inf).astype(np.float32)
        # Full-resolution ground points in the ego frame (nan off the ground), for the actors' contact shadows.
        with np.errstate(invalid="ignore"):
            self.ground_ex = np.where(self.ground_mask, self.cam_pos_ego[0] + depth * ray_e[0], np.nan)
            self.ground_ey = np.where(self.ground_mask, self.cam_pos_ego[1] + depth * ray_e[1], np.nan)
        # Inward normals of the four side planes of the view frustum (camera frame), for culling.
        planes = np.array([[1.0, 0.0, cx / fx], [-1.0, 0.0, (width - 1 - cx) / fx],
                           [0.0, 1.0, cy / fy], [0.0, -1.0, (height - 1 - cy) / fy]])
        self.frustum = planes / np.linalg.norm(planes, axis=1, keepdims=True)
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


SHADOW_RANGE_M = 60.0
SHADOW_DARKEN = 0.55
ACTOR_KINDS_MAX = 9  # kinds 0..9 are the ten classes

_SIGN = np.array([[1, 1, 1], [1, -1, 1], [1, -1, -1], [1, 1, -1], [-1, 1, 1], [-1, -1, 1], [-1, -1, -1], [-1, 1, -1]],
                 float)  # geometry.box_corners' corner order: (x along l, y along w, z) signs
# box-local outward normals and along-face texture axes of kernels.FACE_VERTS' six faces
_FACE_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
_FACE_TANGENTS = np.array([[0, 1, 0], [0, 1, 0], [1, 0, 0], [1, 0, 0], [1, 0, 0], [1, 0, 0]], float)


def boxes_corners(center: np.ndarray, size_wlh: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """geometry.box_corners for N boxes at once: (N, 8, 3)."""
    half = np.asarray(size_wlh, float)[:, [1, 0, 2]] / 2  # (l, w, h) / 2
    local = _SIGN[None] * half[:, None, :]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y, local[..., 2]], axis=-1) + np.asarray(center, float)[:, None, :]


def _yaw_rotations(yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.zeros((len(yaw), 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0
    return rot


def _contact_shadows(cam: CameraModel, img: np.ndarray, solids: Solids, g2c: np.ndarray, ego_yaw: float,
                     ego_xy: np.ndarray) -> None:
    """Darken the ground under and down-sun of each actor: its footprint swept a little away from the sun."""
    actors = np.nonzero(solids.kind <= ACTOR_KINDS_MAX)[0]
    if not len(actors):
        return
    sun = cam.lighting.sun_dir
    push = -sun[:2] / max(sun[2], 0.25)  # ground shift per metre of height, away from the sun
    size = solids.size_wlh[actors]
    grown = size + [0.1, 0.1, 0.0]
    foot = boxes_corners(solids.center[actors], grown, solids.yaw[actors])[:, [2, 3, 6, 7]]  # the bottom four
    foot[..., 2] = 0.0
    shift = push[None, :] * (np.minimum(size[:, 2], 2.0) * 0.5)[:, None]
    pts_g = np.concatenate([foot, foot + np.concatenate([shift, np.zeros((len(actors), 1))], 1)[:, None, :]], 1)
    pts_c = pts_g @ g2c[:3, :3].T + g2c[:3, 3]
    keep = (pts_c[..., 2].min(1) >= NEAR_M) & (np.linalg.norm(pts_c.mean(1), axis=1) <= SHADOW_RANGE_M)
    if not keep.any():
        return
    pts_c, actors, shift, grown = pts_c[keep], actors[keep], shift[keep], grown[keep]
    uv = pts_c[..., :2] / pts_c[..., 2:3] @ cam.K[:2, :2].T + cam.K[:2, 2]
    h, w = cam.height, cam.width
    bbox = np.stack([np.maximum(np.ceil(uv[..., 0].min(1)), 0), np.maximum(np.ceil(uv[..., 1].min(1)), 0),
                     np.minimum(np.floor(uv[..., 0].max(1)), w - 1), np.minimum(np.floor(uv[..., 1].max(1)), h - 1)],
                    1)
    on = (bbox[:, 0] <= bbox[:, 2]) & (bbox[:, 1] <= bbox[:, 3])
    if not on.any():
        return
    actors, shift, grown, bbox = actors[on], shift[on], grown[on], bbox[on]
    yaw = solids.yaw[actors]
    boxes = np.stack([solids.center[actors, 0], solids.center[actors, 1], np.cos(yaw), np.sin(yaw),
                      grown[:, 1] / 2, grown[:, 0] / 2], 1)
    pose = np.array([ego_xy[0], ego_xy[1], np.cos(ego_yaw), np.sin(ego_yaw)])
    kernels.contact_shadows(img, cam.ground_ex, cam.ground_ey, pose, boxes, shift, bbox.astype(np.int64),
                            SHADOW_DARKEN)


def _draw_solids(cam: CameraModel, img: np.ndarray, zbuf: np.ndarray, solids: Solids, g2c: np.ndarray) -> None:
    """Cull the solids to the view, then rasterise (z-buffered) and shade them."""
    rot_c = g2c[:3, :3]
    centers_cam = solids.center @ rot_c.T + g2c[:3, 3]
    dist = np.linalg.norm(centers_cam, axis=1)
    radius = np.linalg.norm(solids.size_wlh, axis=1) / 2
    keep = (dist - radius < RENDER_FAR_M) & (centers_cam[:, 2] + radius > NEAR_M)
    keep &= (centers_cam @ cam.frustum.T >= -radius[:, None]).all(1)
    idx = np.nonzero(keep)[0]
    if not len(idx):
        return
    yaw = solids.yaw[idx]
    corners = boxes_corners(solids.center[idx], solids.size_wlh[idx], yaw) @ rot_c.T + g2c[:3, 3]
    to_cam = rot_c[None] @ _yaw_rotations(yaw)  # (M, 3, 3): box-local -> camera
    normals = np.einsum("mij,fj->mfi", to_cam, _FACE_NORMALS)
    tangents = np.einsum("mij,fj->mfi", to_cam, _FACE_TANGENTS)
    first = corners[:, kernels.FACE_VERTS[:, 0]]  # (M, 6, 3): each face's first vertex
    t_off = np.einsum("mfi,mfi->mf", tangents, first)
    lt = cam.lighting
    n_global = np.einsum("mij,fj->mfi", _yaw_rotations(yaw), _FACE_NORMALS)
    light = lt.ambient + (1 - lt.ambient) * np.maximum(n_global @ lt.sun_dir, 0.0)
    fid = np.full(zbuf.shape, -1, np.int32)
    kernels.raster_faces(corners, normals, cam.K, cam.rx, cam.ry, NEAR_M, zbuf, fid)
    size = solids.size_wlh[idx]
    kernels.shade_faces(img, fid, zbuf, cam.rx, cam.ry, cam.up_in_cam.astype(np.float64), float(cam.cam_pos_ego[2]),
                        solids.kind[idx].astype(np.int64), solids.center[idx, 2] - size[:, 2] / 2, size[:, 2],
                        solids.color[idx].astype(np.float64), solids.color2[idx].astype(np.float64), tangents,
                        t_off, light)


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
        g2c = cam.ego_to_cam @ global_to_ego
        _contact_shadows(cam, img, solids, g2c, ego_yaw, ego_xy)
        _draw_solids(cam, img, zbuf, solids, g2c)

    off = int(frame_seed % cam.noise_rows)
    out = kernels.expose(img, cam.gain, cam.noise, off)
    depth = None
    if want_depth:
        depth = np.where(np.isfinite(zbuf), zbuf, 0.0).astype(np.float32)
    return out, depth
