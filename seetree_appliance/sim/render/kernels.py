"""The per-pixel ray caster (numba). One function fills colour, depth and instance images.

Ray through pixel (u, v): d = forward + a*right + b*down with a = (u - cx)/fx,
b = (v - cy)/fy, so the ray parameter t of a hit is its depth z along the optical axis. The
horizontal part of d depends on the column only, so per column the candidate cylinders and
the canopy walls' hit ranges are set up once; per pixel only the height term changes.

Surface kinds in `kind`: 0 sky / far background, 1 ground, 2 canopy, 3 trunk or post.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from seetree_appliance.sim.render.noise import fbm2, gauss, hash01, value_noise

SKY, GROUND, CANOPY, CYLINDER = 0, 1, 2, 3
FAR_T = 1.0e30

# Layout of the `light` vector handed to the kernel (see renderer._light_vector).
L_AMBIENT, L_SUN, L_SX, L_SY, L_SZ, L_SHADOW = 0, 1, 2, 3, 4, 5
L_TINT, L_SKY_TOP, L_SKY_HOR, L_HAZE, L_HAZE_D = 6, 9, 12, 15, 18
# Layout of the `depth_par` vector.
D_MAX, D_MIN, D_K, D_EDGE_P, D_EDGE_JUMP, D_DARK, D_DARK_P, D_THIN_P, D_LEAF_P, D_DROP, D_SCENE = range(11)


@njit(cache=True, inline="always")
def _shadow(tab, x: float, y: float, z: float, strength: float, seed: int) -> float:
    """Canopy-shadow bands: dappled dark patches fixed in the world (the light does not move)."""
    n = value_noise(tab, 0.9 * x + 0.35 * z, 0.9 * y - 0.35 * z, seed + 71)
    s = min(max((n - 0.42) * 6.0, 0.0), 1.0)
    return 1.0 - strength * s


@njit(cache=True, inline="always")
def _to_u8(c: float) -> np.uint8:
    # Gamma 2 (sqrt) is close enough to sRGB for a synthetic image, and cheap.
    v = math.sqrt(max(c, 0.0)) * 255.0
    return np.uint8(min(max(v, 0.0), 255.0))


@njit(cache=True, fastmath=True, nogil=True, parallel=True)
def render_kernel(width: int, height: int, fx: float, fy: float, cx: float, cy: float,
                  ox: float, oy: float, oz: float, yaw: float,
                  bx, by, lx, ly, rad, hgt, col, tseed, post, col_lo, col_hi, row_lo, row_hi, thin,
                  rpx, rpy, rdx, rdy, rs0, rs1, cbot, ctop, rseed, ground_seed: int,
                  light, depth_par, frame_seed: int, tab,
                  bgr, depth_mm, inst, zbuf, kind, luma):
    cyaw = math.cos(yaw)
    syaw = math.sin(yaw)
    n_cyl = bx.size
    n_row = rpx.size
    amb = light[L_AMBIENT]
    sun = light[L_SUN]
    sx, sy, sz = light[L_SX], light[L_SY], light[L_SZ]
    shadow_k = light[L_SHADOW]
    haze_d = light[L_HAZE_D]
    max_r, min_r, scene_r = depth_par[D_MAX], depth_par[D_MIN], depth_par[D_SCENE]
    # Columns in parallel (numba prange): each column's pixels depend only on that column, and
    # each column has its own scratch lists, so the image is the same for any thread count.
    for u in prange(width):
        cand = np.empty(max(n_cyl, 1), np.int64)
        p0x = np.empty(max(n_cyl, 1))
        p0y = np.empty(max(n_cyl, 1))
        row_t = np.empty(max(n_row, 1))
        row_s = np.empty(max(n_row, 1))
        row_k = np.empty(max(n_row, 1))
        row_bot = np.empty(max(n_row, 1))
        row_order = np.empty(max(n_row, 1), np.int64)
        a = (u - cx) / fx
        dxh = cyaw + a * syaw          # forward + a * right, right = (sin, -cos)
        dyh = syaw - a * cyaw
        hlen = math.sqrt(dxh * dxh + dyh * dyh)
        az = math.atan2(dyh, dxh)
        treeline = 0.035 + 0.05 * value_noise(tab, 12.0 * az, 0.0, ground_seed + 4)
        inv_hlen = 1.0 / hlen
        m = 0
        for k in range(n_cyl):
            if col_lo[k] <= u <= col_hi[k]:
                cand[m] = k
                p0x[m] = ox - bx[k] - lx[k] * oz
                p0y[m] = oy - by[k] - ly[k] * oz
                m += 1
        nr = 0
        for j in range(n_row):
            nx, ny = -rdy[j], rdx[j]
            den = nx * dxh + ny * dyh
            if abs(den) < 1e-6:
                continue
            t = (nx * (rpx[j] - ox) + ny * (rpy[j] - oy)) / den
            if t <= 0.05 or t > scene_r:
                continue
            row_t[nr] = t
            s_along = rdx[j] * (ox + t * dxh - rpx[j]) + rdy[j] * (oy + t * dyh - rpy[j])
            if s_along < rs0[j] or s_along > rs1[j]:
                continue                # the canopy wall ends with its row's trunks
            row_s[nr] = s_along
            row_k[nr] = 1.0 / abs(den)
            # The lower edge of the leaves wanders: low shoots hang down between trunks.
            row_bot[nr] = (cbot[j] + 0.3 * (value_noise(tab, 0.8 * s_along, 0.0, rseed[j]) - 0.5)
                           + 0.2 * (value_noise(tab, 4.0 * s_along, 0.5, rseed[j]) - 0.5))
            row_order[nr] = j
            i = nr                      # insertion sort: nearest wall first
            while i > 0 and row_t[i - 1] > row_t[i]:
                row_t[i - 1], row_t[i] = row_t[i], row_t[i - 1]
                row_s[i - 1], row_s[i] = row_s[i], row_s[i - 1]
                row_k[i - 1], row_k[i] = row_k[i], row_k[i - 1]
                row_bot[i - 1], row_bot[i] = row_bot[i], row_bot[i - 1]
                row_order[i - 1], row_order[i] = row_order[i], row_order[i - 1]
                i -= 1
            nr += 1
        for v in range(height):
            b = (v - cy) / fy
            dz = -b
            best_t = FAR_T
            best_kind = SKY
            best_k = -1
            if b > 1e-6:
                best_t = oz / b
                best_kind = GROUND
            for i in range(m):
                k = cand[i]
                if v < row_lo[k] or v > row_hi[k]:
                    continue
                q1x = dxh - lx[k] * dz
                q1y = dyh - ly[k] * dz
                aa = q1x * q1x + q1y * q1y
                bb = p0x[i] * q1x + p0y[i] * q1y
                cc = p0x[i] * p0x[i] + p0y[i] * p0y[i] - rad[k] * rad[k]
                disc = bb * bb - aa * cc
                if disc < 0.0:
                    continue
                t = (-bb - math.sqrt(disc)) / aa
                if t < 0.05 or t >= best_t:
                    continue
                zh = oz + t * dz
                if zh < 0.0 or zh > hgt[k]:
                    continue
                best_t = t
                best_kind = CYLINDER
                best_k = k
            leaf_n = 0.0
            leaf_s = 0.0
            for i in range(nr):
                if row_t[i] >= best_t:
                    break
                j = row_order[i]
                zh = oz + row_t[i] * dz
                s = row_s[i]
                bottom = row_bot[i]
                if zh < bottom or zh > ctop[j]:
                    continue
                dens = fbm2(tab, 3.0 * s, 3.0 * zh, rseed[j])
                edge = min((zh - bottom) / 0.35, 1.0)
                if dens < 0.62 - 0.22 * edge:
                    continue
                # Denser clumps stand out of the wall towards the alley: the canopy has depth.
                # The clump surface is a height field, (density - 0.5) * 0.8 m out of the wall.
                # Two fixed-point steps move the hit to the ray point at that height, and the
                # leaves are shaded from that point's own wall coordinates, so that colour and
                # depth belong to one 3-D point and move together with the camera (texture
                # painted on the wall plane behind a nearer depth made visual odometry 7-20 % short).
                tc = row_t[i] - (dens - 0.5) * 0.8 * row_k[i]
                sc = s
                for _ in range(2):
                    sc = rdx[j] * (ox + tc * dxh - rpx[j]) + rdy[j] * (oy + tc * dyh - rpy[j])
                    dens = fbm2(tab, 3.0 * sc, 3.0 * (oz + tc * dz), rseed[j])
                    tc = row_t[i] - (dens - 0.5) * 0.8 * row_k[i]
                if tc < best_t:
                    best_t = tc
                    best_kind = CANOPY
                    best_k = j
                    leaf_n = dens
                    leaf_s = rdx[j] * (ox + tc * dxh - rpx[j]) + rdy[j] * (oy + tc * dyh - rpy[j])
                    break
            # --- shading ------------------------------------------------------------------
            hx = ox + best_t * dxh
            hy = oy + best_t * dyh
            hz = oz + best_t * dz
            if best_kind == CYLINDER:
                k = best_k
                nxs = (hx - bx[k] - lx[k] * hz) / rad[k]
                nys = (hy - by[k] - ly[k] * hz) / rad[k]
                arc = math.atan2(nys, nxs) * rad[k]
                sd = tseed[k]
                if post[k]:
                    tex = 0.75 + 0.35 * value_noise(tab, 60.0 * arc, 1.5 * hz, sd) + 0.1 * value_noise(tab, 
                        200.0 * arc, 20.0 * hz, sd + 2)
                else:
                    # Vertical furrows: stretched noise, plus dark cracks where the fine octave peaks.
                    fine = value_noise(tab, 160.0 * arc, 25.0 * hz, sd + 1)
                    tex = 0.5 + 0.6 * value_noise(tab, 45.0 * arc, 5.0 * hz, sd) + 0.3 * fine - 0.3 * (fine > 0.85)
                diff = max(nxs * sx + nys * sy, 0.0)
                occl = 0.75 + 0.25 * min(hz / 0.4, 1.0)        # darker where grass crowds the base
                lit = (amb + sun * diff * _shadow(tab, hx, hy, hz, shadow_k, ground_seed)) * occl
                r, g, bl = col[k, 0] * tex * lit, col[k, 1] * tex * lit, col[k, 2] * tex * lit
            elif best_kind == CANOPY:
                j = best_k
                fine = hash01(int(90.0 * leaf_s), int(90.0 * hz), rseed[j] + 5)   # leaf-sized cells
                tex = 0.45 + 0.9 * fine * (0.6 + 0.4 * leaf_n)
                lit = amb + sun * (0.25 + 0.5 * fine) * _shadow(tab, hx, hy, hz, shadow_k, ground_seed)
                r, g, bl = 0.10 * tex * lit, 0.26 * tex * lit, 0.06 * tex * lit
            elif best_kind == GROUND:
                soil = False
                coarse = value_noise(tab, 3.0 * hx, 3.0 * hy, ground_seed + 1)
                strip_m = 0.36 + 0.15 * coarse
                for jj in range(n_row):
                    off = abs(-rdy[jj] * (hx - rpx[jj]) + rdx[jj] * (hy - rpy[jj]))
                    if off < strip_m:
                        soil = True
                        break
                lit = amb + sun * sz * _shadow(tab, hx, hy, 0.0, shadow_k, ground_seed)
                if soil:
                    tex = 0.6 + 0.6 * coarse + 0.2 * (hash01(int(60.0 * hx), int(60.0 * hy), ground_seed) - 0.5)
                    r, g, bl = 0.34 * tex * lit, 0.26 * tex * lit, 0.18 * tex * lit
                else:
                    blade = hash01(int(90.0 * hx), int(25.0 * hy + 25.0 * hx), ground_seed + 2)
                    tex = 0.45 + 0.55 * coarse + 0.35 * blade
                    r, g, bl = 0.16 * tex * lit, 0.30 * tex * lit, 0.08 * tex * lit
            else:
                elev = -b * inv_hlen
                if elev < treeline:
                    f = 0.55 + 0.3 * value_noise(tab, 60.0 * az, 60.0 * elev, ground_seed + 5)
                    r = light[L_HAZE] * 0.55 * f
                    g = light[L_HAZE + 1] * 0.62 * f
                    bl = light[L_HAZE + 2] * 0.55 * f
                else:
                    w = min(elev / 0.6, 1.0)
                    r = light[L_SKY_HOR] * (1 - w) + light[L_SKY_TOP] * w
                    g = light[L_SKY_HOR + 1] * (1 - w) + light[L_SKY_TOP + 1] * w
                    bl = light[L_SKY_HOR + 2] * (1 - w) + light[L_SKY_TOP + 2] * w
            if best_kind != SKY:
                dist = best_t * hlen
                fog = dist / (dist + haze_d)    # cheaper than 1 - exp(-d/D), the same shape near the camera
                r = r * light[L_TINT] * (1 - fog) + light[L_HAZE] * fog
                g = g * light[L_TINT + 1] * (1 - fog) + light[L_HAZE + 1] * fog
                bl = bl * light[L_TINT + 2] * (1 - fog) + light[L_HAZE + 2] * fog
            bgr[v, u, 0] = _to_u8(bl)
            bgr[v, u, 1] = _to_u8(g)
            bgr[v, u, 2] = _to_u8(r)
            luma[v, u] = 0.3 * r + 0.59 * g + 0.11 * bl
            kind[v, u] = best_kind
            inst[v, u] = best_k + 1 if best_kind == CYLINDER else 0
            zbuf[v, u] = best_t if (best_kind != SKY and min_r <= best_t <= max_r) else 0.0
    _depth_pass(width, height, thin, depth_par, frame_seed, depth_mm, inst, zbuf, kind, luma)


@njit(cache=True, fastmath=True, nogil=True)
def _depth_pass(width, height, thin, depth_par, frame_seed, depth_mm, inst, zbuf, kind, luma):
    """D435-like depth from the true z: holes at edges, on thin/dark surfaces and leaves, z^2 noise."""
    k_noise = depth_par[D_K]
    jump0 = depth_par[D_EDGE_JUMP]
    for v in range(height):
        for u in range(width):
            z = zbuf[v, u]
            if z <= 0.0:
                depth_mm[v, u] = 0
                continue
            jump = jump0 + 0.02 * z
            edge = False
            for du, dv in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                uu, vv = u + du, v + dv
                if 0 <= uu < width and 0 <= vv < height:
                    zn = zbuf[vv, uu]
                    if zn <= 0.0 or abs(zn - z) > jump:
                        edge = True
                        break
            # Holes come in 2x2 blobs, as the stereo matcher loses small patches, not pixels.
            r = hash01(u >> 1, v >> 1, frame_seed + 11)
            kd = kind[v, u]
            hole = ((edge and r < depth_par[D_EDGE_P])
                    or (kd == CYLINDER and thin[inst[v, u] - 1] and r < depth_par[D_THIN_P])
                    or (luma[v, u] < depth_par[D_DARK] and r < depth_par[D_DARK_P])
                    or (kd == CANOPY and r < depth_par[D_LEAF_P])
                    or hash01(u, v, frame_seed + 13) < depth_par[D_DROP])
            if hole:
                depth_mm[v, u] = 0
                continue
            zm = z + k_noise * z * z * gauss(u, v, frame_seed + 17)
            if zm > depth_par[D_MAX] or zm < depth_par[D_MIN]:
                depth_mm[v, u] = 0      # the range cut applies to what the camera measures
                continue
            depth_mm[v, u] = np.uint16(zm * 1000.0 + 0.5)
