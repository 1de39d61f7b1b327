"""The world's inner loops, compiled with numba: ray casting against yaw-only boxes (LiDAR, visibility), counting
points in boxes, and the camera's z-buffered rasteriser with deferred shading and contact shadows.

Everything here is a pure function of arrays (no scene objects), so the numpy code in lidar.py / camera.py /
world.py decides *what* is drawn or cast and these decide *where the pixels and returns are*. The kernels are
compiled on first use and cached on disk (numba's cache beside this file, or NUMBA_CACHE_DIR), so only the first
process on a machine pays the compile (a few seconds).

Conventions: boxes are given as centre (B, 3), half extents along their local axes (B, 3: x = along the heading,
half length; y = across, half width; z = up, half height) and cos/sin of the yaw. A camera pixel (u, v) has the
camera-frame ray (rx[v, u], ry[v, u], 1).
"""
from __future__ import annotations

import numpy as np
from numba import njit

HIT_NONE = -2
HIT_GROUND = -1

# Faces of geometry.box_corners' 8 corners, vertices in cyclic order (+x, -x, +y, -y, +z, -z; camera.py has their
# normals).
FACE_VERTS = np.array([[0, 1, 2, 3], [5, 4, 7, 6], [4, 0, 3, 7], [1, 5, 6, 2], [0, 4, 5, 1], [3, 2, 6, 7]], np.int64)


# ----- rays against boxes ------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _slab(ox, oy, oz, dx, dy, dz, hx, hy, hz):
    """Entry distance of a box-local ray into the box [-h, h]^3 (inf: no hit in front) and the entry axis."""
    tnear, tfar, axis = -np.inf, np.inf, 0
    for k in range(3):
        if k == 0:
            o, d, h = ox, dx, hx
        elif k == 1:
            o, d, h = oy, dy, hy
        else:
            o, d, h = oz, dz, hz
        if abs(d) < 1e-12:
            if abs(o) > h:
                return np.inf, 0
            continue
        inv = 1.0 / d
        t1 = (-h - o) * inv
        t2 = (h - o) * inv
        lo, hi = (t1, t2) if t1 < t2 else (t2, t1)
        if lo > tnear:
            tnear, axis = lo, k
        if hi < tfar:
            tfar = hi
        if tnear > tfar:
            return np.inf, 0
    if tnear <= 0.0:
        return np.inf, 0
    return tnear, axis


@njit(cache=True, nogil=True)
def cast_rays(origin, dirs, center, half, cos_yaw, sin_yaw, max_range):
    """Nearest hit of rays (R, 3) from one origin against the ground plane z = 0 and boxes.

    Returns range (R,) (inf: no hit), hit id (R,) (box index, HIT_GROUND or HIT_NONE) and the cosine of the
    incidence angle (R,). A box whose bounding sphere the ray misses is skipped before the slab test.
    """
    r = dirs.shape[0]
    nb = center.shape[0]
    t_out = np.full(r, np.inf)
    hit = np.full(r, HIT_NONE, np.int64)
    cos_out = np.zeros(r)
    ocx = np.empty(nb)
    ocy = np.empty(nb)
    ocz = np.empty(nb)
    rad2 = np.empty(nb)
    for b in range(nb):
        ocx[b] = center[b, 0] - origin[0]
        ocy[b] = center[b, 1] - origin[1]
        ocz[b] = center[b, 2] - origin[2]
        rad2[b] = half[b, 0] ** 2 + half[b, 1] ** 2 + half[b, 2] ** 2
    for i in range(r):
        dx, dy, dz = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        best = np.inf
        if dz < -1e-6:
            tg = -origin[2] / dz
            if tg < max_range:
                best = tg
                hit[i] = HIT_GROUND
                cos_out[i] = -dz
        for b in range(nb):
            proj = ocx[b] * dx + ocy[b] * dy + ocz[b] * dz
            oc2 = ocx[b] ** 2 + ocy[b] ** 2 + ocz[b] ** 2
            if proj < 0.0 and oc2 > rad2[b]:  # the bounding sphere lies behind the origin
                continue
            if oc2 - proj * proj > rad2[b]:  # the ray's line misses the bounding sphere
                continue
            c, s = cos_yaw[b], sin_yaw[b]
            lox = -(c * ocx[b] + s * ocy[b])
            loy = -(-s * ocx[b] + c * ocy[b])
            loz = -ocz[b]
            ldx = c * dx + s * dy
            ldy = -s * dx + c * dy
            t, axis = _slab(lox, loy, loz, ldx, ldy, dz, half[b, 0], half[b, 1], half[b, 2])
            if t < best and t < max_range:
                best = t
                hit[i] = b
                cos_out[i] = abs(ldx) if axis == 0 else (abs(ldy) if axis == 1 else abs(dz))
        t_out[i] = best
    return t_out, hit, cos_out


@njit(cache=True, nogil=True)
def cast_sweep(origins, dirs, centers, half, yaw, mid_az, half_width, max_range):
    """A revolution cast in azimuth sectors, each with its own origin and box positions (the rolling shutter):
    origins (S, 3), dirs (S, R, 3), centers (S, B, 3), yaw (S, B), half (B, 3), mid_az (S,) each sector's middle
    azimuth. Per sector only the boxes whose bounding circle can meet the sector (within half_width of mid_az,
    plus the circle's angular spread) are tested. Returns range, hit id and incidence cosine, each (S, R)."""
    s_n, r_n = dirs.shape[0], dirs.shape[1]
    b_n = centers.shape[1]
    t_out = np.empty((s_n, r_n))
    hit_out = np.empty((s_n, r_n), np.int64)
    cos_out = np.empty((s_n, r_n))
    cand = np.empty(b_n, np.int64)
    rad = np.empty(b_n)
    for b in range(b_n):
        rad[b] = np.sqrt(half[b, 0] ** 2 + half[b, 1] ** 2)
    for j in range(s_n):
        n = 0
        for b in range(b_n):
            dx = centers[j, b, 0] - origins[j, 0]
            dy = centers[j, b, 1] - origins[j, 1]
            dist = np.sqrt(dx * dx + dy * dy)
            if dist - rad[b] >= max_range:
                continue
            if dist > rad[b] + 0.5:
                da = np.arctan2(dy, dx) - mid_az[j]
                diff = abs(np.arctan2(np.sin(da), np.cos(da)))
                spread = np.arcsin(min(rad[b] / max(dist, 1e-6), 1.0))
                if diff > half_width + spread + 1e-3:
                    continue
            cand[n] = b
            n += 1
        idx = cand[:n]
        sub_c = np.empty((n, 3))
        sub_h = np.empty((n, 3))
        cy = np.empty(n)
        sy = np.empty(n)
        for k in range(n):
            b = idx[k]
            for q in range(3):
                sub_c[k, q] = centers[j, b, q]
                sub_h[k, q] = half[b, q]
            cy[k] = np.cos(yaw[j, b])
            sy[k] = np.sin(yaw[j, b])
        t, hit, cs = cast_rays(origins[j], dirs[j], sub_c, sub_h, cy, sy, max_range)
        for i in range(r_n):
            t_out[j, i] = t[i]
            hit_out[j, i] = idx[hit[i]] if hit[i] >= 0 else hit[i]
            cos_out[j, i] = cs[i]
    return t_out, hit_out, cos_out


@njit(cache=True, nogil=True)
def count_points_in_boxes(points, center, half, cos_yaw, sin_yaw):
    """How many of the points (N, >=3) lie inside each box (inclusive bounds, as geometry.points_in_box)."""
    nb = center.shape[0]
    out = np.zeros(nb, np.int64)
    for b in range(nb):
        rxy = np.sqrt(half[b, 0] ** 2 + half[b, 1] ** 2)
        c, s = cos_yaw[b], sin_yaw[b]
        n = 0
        for i in range(points.shape[0]):
            dx = points[i, 0] - center[b, 0]
            if abs(dx) > rxy:
                continue
            dy = points[i, 1] - center[b, 1]
            if abs(dy) > rxy:
                continue
            if abs(points[i, 2] - center[b, 2]) > half[b, 2]:
                continue
            if abs(c * dx + s * dy) <= half[b, 0] and abs(-s * dx + c * dy) <= half[b, 1]:
                n += 1
        out[b] = n
    return out


# ----- camera ------------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _clip_near(px, py, pz, n, near, ox, oy, oz):
    """Sutherland-Hodgman clip of a polygon (n vertices) against z = near; writes into ox/oy/oz, returns count."""
    m = 0
    for i in range(n):
        j = (i + 1) % n
        a_in = pz[i] >= near
        b_in = pz[j] >= near
        if a_in:
            ox[m], oy[m], oz[m] = px[i], py[i], pz[i]
            m += 1
        if a_in != b_in:
            t = (near - pz[i]) / (pz[j] - pz[i])
            ox[m] = px[i] + t * (px[j] - px[i])
            oy[m] = py[i] + t * (py[j] - py[i])
            oz[m] = near
            m += 1
    return m


@njit(cache=True, nogil=True)
def raster_faces(corners, normals, K, rx, ry, near, zbuf, fid):
    """Z-buffered rasterisation of box faces: corners (M, 8, 3) and outward normals (M, 6, 3) in the camera frame
    (faces turned away from the camera are skipped). A pixel centre inside a face's projection takes the face's exact depth
    (the ray meets the face's plane at z = d / (n . ray)) if it is nearer than zbuf; fid gets m * 6 + face."""
    h, w = zbuf.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    px = np.empty(4)
    py = np.empty(4)
    pz = np.empty(4)
    qx = np.empty(8)
    qy = np.empty(8)
    qz = np.empty(8)
    us = np.empty(8)
    vs = np.empty(8)
    for m in range(corners.shape[0]):
        for f in range(6):
            for k in range(4):
                v = FACE_VERTS[f, k]
                px[k], py[k], pz[k] = corners[m, v, 0], corners[m, v, 1], corners[m, v, 2]
            nx, ny, nz = normals[m, f, 0], normals[m, f, 1], normals[m, f, 2]
            d = nx * px[0] + ny * py[0] + nz * pz[0]
            if d >= 0.0:  # the camera is behind this face
                continue
            n = _clip_near(px, py, pz, 4, near, qx, qy, qz)
            if n < 3:
                continue
            umin, umax, vmin, vmax = np.inf, -np.inf, np.inf, -np.inf
            for k in range(n):
                us[k] = fx * qx[k] / qz[k] + cx
                vs[k] = fy * qy[k] / qz[k] + cy
                umin, umax = min(umin, us[k]), max(umax, us[k])
                vmin, vmax = min(vmin, vs[k]), max(vmax, vs[k])
            x0, x1 = max(int(np.ceil(umin)), 0), min(int(np.floor(umax)), w - 1)
            y0, y1 = max(int(np.ceil(vmin)), 0), min(int(np.floor(vmax)), h - 1)
            if x0 > x1 or y0 > y1:
                continue
            area = 0.0
            for k in range(n):
                j = (k + 1) % n
                area += us[k] * vs[j] - us[j] * vs[k]
            sgn = 1.0 if area >= 0.0 else -1.0
            code = m * 6 + f
            for yy in range(y0, y1 + 1):
                for xx in range(x0, x1 + 1):
                    inside = True
                    for k in range(n):
                        j = (k + 1) % n
                        e = (us[j] - us[k]) * (yy - vs[k]) - (vs[j] - vs[k]) * (xx - us[k])
                        if e * sgn < 0.0:
                            inside = False
                            break
                    if not inside:
                        continue
                    den = nx * rx[yy, xx] + ny * ry[yy, xx] + nz
                    if den >= 0.0:
                        continue
                    z = d / den
                    if z > near and z < zbuf[yy, xx]:
                        zbuf[yy, xx] = z
                        fid[yy, xx] = code


@njit(cache=True, nogil=True)
def _hash01(ix, iy, salt):
    """layout._hash01 for one cell (the same integer hash, wrapping int64 arithmetic)."""
    h = (np.int64(ix) * np.int64(73856093)) ^ (np.int64(iy) * np.int64(19349663)) ^ (np.int64(salt) * np.int64(83492791))
    h = (h ^ (h >> np.int64(13))) * np.int64(1274126177)
    return np.float32((h >> np.int64(8)) & np.int64(0xFFFF)) / np.float32(65536.0)


@njit(cache=True, nogil=True)
def shade_faces(img, fid, zbuf, rx, ry, up, cam_h, kind, bottom_z, height, color, color2, tangent, t_off, light):
    """Deferred shading of every pixel a face won: the solid's texture pattern from the pixel's texture
    coordinates (fraction of height, metres along the face, metres above ground) times the face's lighting.
    tangent (M, 6, 3) / t_off (M, 6): along-face axis in the camera frame and its offset; light (M, 6)."""
    h, w = fid.shape
    for yy in range(h):
        for xx in range(w):
            code = fid[yy, xx]
            if code < 0:
                continue
            m = code // 6
            f = code % 6
            z = zbuf[yy, xx]
            ux, uy = rx[yy, xx], ry[yy, xx]
            hp = cam_h + z * (up[0] * ux + up[1] * uy + up[2])
            hf = (hp - bottom_z[m]) / height[m]
            a = abs(z * (tangent[m, f, 0] * ux + tangent[m, f, 1] * uy + tangent[m, f, 2]) - t_off[m, f])
            axis = 0 if f < 2 else (1 if f < 4 else 2)
            vertical = axis != 2
            b, g, r = color[m, 0], color[m, 1], color[m, 2]
            k = kind[m]
            if k == 0:  # car: glass greenhouse, dark wheel strip
                if vertical:
                    if hf > 0.58 and hf < 0.93:
                        b, g, r = color2[m, 0], color2[m, 1], color2[m, 2]
                    if hf < 0.22:
                        b, g, r = b * 0.3, g * 0.3, r * 0.3
            elif k == 1 or k == 2:  # truck / construction vehicle: windscreen on the front, dark chassis
                if axis == 0 and hf > 0.6 and hf < 0.88:
                    b, g, r = color2[m, 0], color2[m, 1], color2[m, 2]
                if vertical and hf < 0.2:
                    b, g, r = b * 0.3, g * 0.3, r * 0.3
            elif k == 3:  # bus: window band with pillars
                if vertical:
                    if hf > 0.45 and hf < 0.85 and (a % 1.3) > 0.15:
                        b, g, r = color2[m, 0], color2[m, 1], color2[m, 2]
                    if hf < 0.12:
                        b, g, r = b * 0.3, g * 0.3, r * 0.3
            elif k == 4:  # trailer: ribbed container on a dark chassis
                if vertical:
                    if (a % 0.6) < 0.06:
                        b, g, r = b * 0.75, g * 0.75, r * 0.75
                    if hf < 0.22:
                        b, g, r = b * 0.25, g * 0.25, r * 0.25
            elif k == 5:  # barrier: striped or concrete
                if vertical and color[m, 2] > 0.5 and color[m, 0] < 0.4 and (a % 1.0) < 0.5:
                    b, g, r = color2[m, 0], color2[m, 1], color2[m, 2]
            elif k == 6 or k == 7:  # motorcycle / bicycle: dark frame, rider, helmet / head
                if hf < 0.5:
                    b, g, r = b * 0.6, g * 0.6, r * 0.6
                else:
                    b, g, r = color2[m, 0], color2[m, 1], color2[m, 2]
                if hf > 0.88:
                    if k == 6:
                        b, g, r = 0.1, 0.1, 0.1
                    else:
                        b, g, r = 0.45, 0.6, 0.8
            elif k == 8:  # pedestrian: trousers, shirt, head, hair
                if hf < 0.47:
                    b, g, r = color2[m, 0], color2[m, 1], color2[m, 2]
                if hf > 0.86:
                    b, g, r = 0.45, 0.58, 0.78
                if hf > 0.95:
                    b, g, r = 0.1, 0.12, 0.15
            elif k == 9:  # traffic cone: white reflective band, black base
                if hf > 0.45 and hf < 0.68:
                    b, g, r = color2[m, 0], color2[m, 1], color2[m, 2]
                if hf < 0.07:
                    b, g, r = 0.05, 0.05, 0.05
            elif k == 10:  # building: windows on the walls, a darker roof
                if vertical:
                    aa, hh = a % 3.0, hp % 3.2
                    if aa > 0.7 and aa < 2.3 and hh > 1.0 and hh < 2.4:
                        b, g, r = color2[m, 0], color2[m, 1], color2[m, 2]
                else:
                    b, g, r = b * 0.8, g * 0.8, r * 0.8
            elif k == 14:  # canopy: leafy blotches
                q = 0.7 + 0.6 * _hash01(np.floor(a * 3.0), np.floor(hp * 3.0), 5)
                b, g, r = b * q, g * q, r * q
            elif k == 11 or k == 12 or k == 13:  # wall, pole, trunk: fine grain
                q = 0.9 + 0.2 * _hash01(np.floor(a * 4.0), np.floor(hp * 4.0), 6)
                b, g, r = b * q, g * q, r * q
            li = light[m, f]
            img[yy, xx, 0] = b * li
            img[yy, xx, 1] = g * li
            img[yy, xx, 2] = r * li


@njit(cache=True, nogil=True)
def contact_shadows(img, ground_ex, ground_ey, ego_pose, boxes, shifts, bbox, darken):
    """Darken ground pixels inside each actor's footprint swept by its shadow shift (the convex hull of the
    footprint and its shifted copy). ground_ex/ey (H, W): the ground point of each pixel in the ego frame (nan: not
    ground); ego_pose (4,): ego x, y, cos yaw, sin yaw in the global frame;
    boxes (A, 6): centre x, y, cos yaw, sin yaw, half length, half width; shifts (A, 2): the shadow's shift in
    the global frame; bbox (A, 4): the pixel range x0, y0, x1, y1 (inclusive) to test."""
    for i in range(boxes.shape[0]):
        cx, cy, c, s, hl, hw = boxes[i, 0], boxes[i, 1], boxes[i, 2], boxes[i, 3], boxes[i, 4], boxes[i, 5]
        sx = c * shifts[i, 0] + s * shifts[i, 1]
        sy = -s * shifts[i, 0] + c * shifts[i, 1]
        for yy in range(int(bbox[i, 1]), int(bbox[i, 3]) + 1):
            for xx in range(int(bbox[i, 0]), int(bbox[i, 2]) + 1):
                ex = ground_ex[yy, xx]
                if ex != ex:  # nan: sky or beyond the ground's reach
                    continue
                ey = ground_ey[yy, xx]
                dx = ego_pose[0] + ego_pose[2] * ex - ego_pose[3] * ey - cx
                dy = ego_pose[1] + ego_pose[3] * ex + ego_pose[2] * ey - cy
                lx = c * dx + s * dy
                ly = -s * dx + c * dy
                # Is there a t in [0, 1] with |lx - t sx| <= hl and |ly - t sy| <= hw?
                lo, hi = 0.0, 1.0
                ok = True
                for k in range(2):
                    p, d, h = (lx, sx, hl) if k == 0 else (ly, sy, hw)
                    if abs(d) < 1e-9:
                        if abs(p) > h:
                            ok = False
                            break
                        continue
                    t1 = (p - h) / d
                    t2 = (p + h) / d
                    if t1 > t2:
                        t1, t2 = t2, t1
                    lo, hi = max(lo, t1), min(hi, t2)
                    if lo > hi:
                        ok = False
                        break
                if ok:
                    img[yy, xx, 0] *= darken
                    img[yy, xx, 1] *= darken
                    img[yy, xx, 2] *= darken


@njit(cache=True, nogil=True)
def expose(img, gain, noise, row_offset):
    """The sensor's output: radiance (H, W, 3) times the per-pixel gain (vignetting, exposure, white balance),
    plus the noise field's window starting at row_offset, clipped and truncated to uint8."""
    h, w, c = img.shape
    out = np.empty((h, w, c), np.uint8)
    for y in range(h):
        for x in range(w):
            for k in range(c):
                v = img[y, x, k] * gain[y, x, k] + noise[y + row_offset, x, k]
                out[y, x, k] = 0 if v < 0 else (255 if v > 255 else np.uint8(v))
    return out


# ----- the ground's appearance -------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def ground_appearance(x, y, salt, base, base_refl, roads, road_meta, lots, asphalt, sidewalk, white, yellow,
                      line_half_width):
    """layout.Ground.appearance_reference compiled, point by point: colour (N, 3) float32 BGR and reflectivity
    (N,) float32 at global (x, y) (float32). roads (R, 11): origin x, y, heading x, y, left x, y, length,
    carriageway lo, hi, sidewalk, lane width; road_meta (R, 2 + C): lanes forward, lanes backward, then the zebra
    crossings' distances along the road (nan: none); lots (L, 9): centre x, y, cos and sin of the heading, half
    size along and across, aisle, bay length, bay width."""
    n = x.shape[0]
    nr, nl = roads.shape[0], lots.shape[0]
    color = np.empty((n, 3), np.float32)
    refl = np.empty(n, np.float32)
    s_arr = np.empty(nr, np.float32)
    l_arr = np.empty(nr, np.float32)
    in_road = np.zeros(nr, np.bool_)
    f3, f025 = np.float32(3.0), np.float32(0.25)
    for i in range(n):
        xi, yi = x[i], y[i]
        grain = _hash01(np.floor(xi * f3), np.floor(yi * f3), salt)
        patch = _hash01(np.floor(xi * f025), np.floor(yi * f025), salt + 1)
        cb, cg, cr = base[0], base[1], base[2]
        rf = np.float32(base_refl)
        paved = False
        marks = 0
        for r in range(nr):
            dx = xi - np.float32(roads[r, 0])
            dy = yi - np.float32(roads[r, 1])
            s = dx * np.float32(roads[r, 2]) + dy * np.float32(roads[r, 3])
            l_ = dx * np.float32(roads[r, 4]) + dy * np.float32(roads[r, 5])
            s_arr[r], l_arr[r] = s, l_
            lo, hi, sw = roads[r, 7], roads[r, 8], roads[r, 9]
            along = s >= 0 and s <= roads[r, 6]
            if along and l_ >= lo - sw and l_ <= hi + sw and (l_ < lo or l_ > hi):
                cb, cg, cr = sidewalk[0], sidewalk[1], sidewalk[2]
                rf = np.float32(0.2)
            in_road[r] = along and l_ >= lo and l_ <= hi
            paved = paved or in_road[r]
        for k in range(nl):
            dx = xi - lots[k, 0]
            dy = yi - lots[k, 1]
            a = dx * lots[k, 2] + dy * lots[k, 3]
            b = -dx * lots[k, 3] + dy * lots[k, 2]
            if abs(a) <= lots[k, 4] and abs(b) <= lots[k, 5]:
                paved = True
                half_aisle, bay_l, bay_w = lots[k, 6] / 2, lots[k, 7], lots[k, 8]
                row = abs(b) > half_aisle and abs(b) < half_aisle + bay_l
                across = abs((a + lots[k, 4]) % bay_w) < 2 * line_half_width
                end = abs(abs(b) - (half_aisle + bay_l)) < line_half_width
                if (row and across) or end:
                    marks = 1
        if paved:
            cb, cg, cr = asphalt[0], asphalt[1], asphalt[2]
            rf = np.float32(0.07)
        for r in range(nr):
            if not in_road[r]:
                continue
            s, l_ = s_arr[r], l_arr[r]
            here = True
            for j in range(nr):
                if j != r and in_road[j]:
                    here = False
            w = roads[r, 10]
            fwd, bwd = int(road_meta[r, 0]), int(road_meta[r, 1])
            lo = roads[r, 7]
            if here:
                dashed = (s % 9.0) < 3.0
                if fwd and bwd and abs(abs(l_) - 0.12) < 0.06:
                    marks = 2
                if dashed:
                    for j in range(1, fwd):
                        if abs(l_ + j * w) < line_half_width:
                            marks = 1
                    for j in range(1, bwd):
                        if abs(l_ - j * w) < line_half_width:
                            marks = 1
                if abs(l_ + fwd * w) < line_half_width or abs(l_ - bwd * w) < line_half_width:
                    marks = 1
            for c in range(2, road_meta.shape[1]):
                sc = road_meta[r, c]
                if sc != sc:
                    continue
                if abs(s - sc) < 2.0:
                    marks = 1 if ((l_ - lo) % 1.2) < 0.6 else 0
        if marks == 1:
            cb, cg, cr = white[0], white[1], white[2]
        elif marks == 2:
            cb, cg, cr = yellow[0], yellow[1], yellow[2]
        if marks > 0:
            rf = np.float32(0.55)
        shade = np.float32(0.88) + np.float32(0.16) * grain + np.float32(0.08) * (patch - np.float32(0.5))
        color[i, 0], color[i, 1], color[i, 2] = cb * shade, cg * shade, cr * shade
        refl[i] = rf * (np.float32(0.8) + np.float32(0.4) * grain)
    return color, refl


# ----- a sweep's returns -------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def compact_returns(origins, dirs, rng_t, hit, cos_inc, ring_of_ray, dt_of_sector, min_range):
    """The rays of cast_sweep that returned (finite range >= min_range), flattened in firing order: hit point
    (N, 3, global), direction (N, 3), range, hit id, incidence cosine, ring (float32), time offset (float32)."""
    s_n, r_n = rng_t.shape
    n = 0
    for j in range(s_n):
        for i in range(r_n):
            if np.isfinite(rng_t[j, i]) and rng_t[j, i] >= min_range:
                n += 1
    p = np.empty((n, 3))
    d = np.empty((n, 3))
    rr = np.empty(n)
    hh = np.empty(n, np.int64)
    cc = np.empty(n)
    ring = np.empty(n, np.float32)
    dt = np.empty(n, np.float32)
    k = 0
    for j in range(s_n):
        for i in range(r_n):
            t = rng_t[j, i]
            if not (np.isfinite(t) and t >= min_range):
                continue
            for q in range(3):
                d[k, q] = dirs[j, i, q]
                p[k, q] = origins[j, q] + dirs[j, i, q] * t
            rr[k], hh[k], cc[k] = t, hit[j, i], cos_inc[j, i]
            ring[k], dt[k] = ring_of_ray[i], dt_of_sector[j]
            k += 1
    return p, d, rr, hh, cc, ring, dt


@njit(cache=True, nogil=True)
def dropout_mask(rng_t, refl, canopy, u, base_dropout):
    """Which returns survive: a base rate, weak far returns (beyond 45 m, more so on dark surfaces), and leaves
    that let part of the beam through (canopy +0.3); u (N,) uniform draws."""
    keep = np.empty(rng_t.shape[0], np.bool_)
    for i in range(rng_t.shape[0]):
        far = min(max((rng_t[i] - 45.0) / 55.0, 0.0), 1.0)
        p_drop = base_dropout + far * (1.0 - refl[i]) * 0.9
        if canopy[i]:
            p_drop += 0.3
        keep[i] = u[i] >= p_drop
    return keep


# The intensity a return reports: scale x reflectivity x (floor + (1 - floor) cos incidence) x a per-return gain
# (lognormal, a few retro-reflective returns far brighter; mmbev.sim.lidar draws it), clipped to 0..255. Matched to
# a real HDL-32E sweep (nuScenes LIDAR_TOP): median ~12, ground ~11 and upright surfaces ~15, p90 ~45, p99 ~90.
INTENSITY_SCALE = 60.0
INTENSITY_FLOOR = 0.6


@njit(cache=True, nogil=True)
def emit_points(p, d, refl, cos_inc, ring, keep, noise, noise_clip, gain, g2l):
    """The kept returns as nuScenes points (K, 5) float32 in the sensor frame at the sweep's stamp: the hit point
    moved along its ray by the (clipped) range noise, intensity from reflectivity, incidence and a gain draw
    (INTENSITY_SCALE, INTENSITY_FLOOR)."""
    k_n = 0
    for i in range(keep.shape[0]):
        k_n += keep[i]
    out = np.empty((k_n, 5), np.float32)
    k = 0
    for i in range(keep.shape[0]):
        if not keep[i]:
            continue
        e = min(max(noise[k], -noise_clip), noise_clip)
        x = p[i, 0] + d[i, 0] * e
        y = p[i, 1] + d[i, 1] * e
        z = p[i, 2] + d[i, 2] * e
        for q in range(3):
            out[k, q] = g2l[q, 0] * x + g2l[q, 1] * y + g2l[q, 2] * z + g2l[q, 3]
        out[k, 3] = min(max(INTENSITY_SCALE * refl[i] * (INTENSITY_FLOOR + (1.0 - INTENSITY_FLOOR) * cos_inc[i])
                            * gain[k], 0.0), 255.0)
        out[k, 4] = ring[i]
        k += 1
    return out
