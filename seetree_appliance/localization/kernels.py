"""Compiled (numba) hot loops of the particle filter. Pure functions over arrays; no state.

Each kernel fuses what would be a dozen numpy passes over the particle arrays into one loop,
which is what keeps a 180,000-particle step inside the 25 ms budget (docs/performance.md).
Random numbers are drawn by the caller from its injected numpy Generator and passed in.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

TWO_PI = 2.0 * math.pi


@nb.njit(cache=True, fastmath=True)
def _wrap(a):
    return a - TWO_PI * math.floor((a + math.pi) / TWO_PI)


@nb.njit(cache=True, fastmath=True)
def _cos_sin(a):
    """cos and sin of a small angle by Taylor series (error < 1e-7 for |a| <= 0.5 rad)."""
    if abs(a) > 0.5:
        return math.cos(a), math.sin(a)
    a2 = a * a
    ca = 1.0 - a2 * (0.5 - a2 * (1.0 / 24.0 - a2 * (1.0 / 720.0 - a2 / 40320.0)))
    sa = a * (1.0 - a2 * (1.0 / 6.0 - a2 * (1.0 / 120.0 - a2 / 5040.0)))
    return ca, sa


@nb.njit(cache=True, fastmath=True)
def fast_atan2(yv, xv):
    """atan2 to within 1e-5 rad: a polynomial on [0, 1] plus octant folding (4x libm's speed)."""
    ax = abs(xv)
    ay = abs(yv)
    mx = max(ax, ay)
    if mx == 0.0:
        return 0.0
    a = min(ax, ay) / mx
    s = a * a
    r = ((-0.0464964749 * s + 0.15931422) * s - 0.327622764) * s * a + a
    if ay > ax:
        r = 0.5 * math.pi - r
    if xv < 0.0:
        r = math.pi - r
    if yv < 0.0:
        r = -r
    return r


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def motion_update(x, y, th, cos_th, sin_th, distance_m, dheading_rad, distance_sd_m, dheading_sd_rad, rng):
    """Move every particle by a noisy (distance, heading change), midpoint heading integration.

    Each particle also carries cos/sin of its heading, rotated here by the (small) heading
    change instead of re-evaluated, which removes all trigonometry from the hot loops.
    """
    for p in range(x.shape[0]):
        d = distance_m + distance_sd_m * rng.standard_normal()
        dth = dheading_rad + dheading_sd_rad * rng.standard_normal()
        ch, sh = _cos_sin(0.5 * dth)
        cm = cos_th[p] * ch - sin_th[p] * sh
        sm = sin_th[p] * ch + cos_th[p] * sh
        x[p] += d * cm
        y[p] += d * sm
        c2 = cm * ch - sm * sh
        s2 = sm * ch + cm * sh
        inv = 1.0 / math.sqrt(c2 * c2 + s2 * s2)
        cos_th[p] = c2 * inv
        sin_th[p] = s2 * inv
        th[p] = _wrap(th[p] + dth)


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def trunk_loglik(x, y, th, cos_th, sin_th, obs_x, obs_y, obs_w, obs_is_post,
                 grid, grid_x0, grid_y0, inv_cell, map_x, map_y, map_w, map_is_post,
                 inv_var_range, inv_var_bearing, inv_var_width, width_floor_log, floor_log,
                 class_mismatch_log, tempering, view_offsets, view_cand, view_grid, view, miss_log, out_logw):
    """Add the log-likelihood of M detections (vehicle frame) to each particle's log-weight.

    Positive evidence: each detection is associated with the mapped object nearest to where
    the particle would put it; range and bearing errors are measured from the particle (exact
    geometry, bearing through fast_atan2), plus the width and class terms. Each detection's
    term is floored so that one false detection cannot wipe out the true particles.

    Negative evidence (when miss_log < 0): mapped objects inside the camera view that no
    detection was associated with each add miss_log. Candidates come from the view table
    (view_offsets/view_cand over view_grid = (x0, y0, inv_cell, nx, ny, n_heading)); the exact
    test uses view = (mount_x, mount_y, cos_yaw, sin_yaw, min_depth, max_depth, tan_half_fov).
    The frame's total is multiplied by `tempering`.
    """
    ny, nx = grid.shape
    m_obs = obs_x.shape[0]
    matched = np.empty(max(m_obs, 1), np.int64)
    inv_r = np.empty(max(m_obs, 1), np.float64)
    rng_ = np.empty(max(m_obs, 1), np.float64)
    for i in range(m_obs):
        rng_[i] = math.sqrt(obs_x[i] * obs_x[i] + obs_y[i] * obs_y[i])
        inv_r[i] = 1.0 / rng_[i]
    mount_x, mount_y, cy_, sy_, dmin, dmax, tan_half = view[0], view[1], view[2], view[3], view[4], view[5], view[6]
    vx0, vy0, vinv = view_grid[0], view_grid[1], view_grid[2]
    vnx, vny, vnh = int(view_grid[3]), int(view_grid[4]), int(view_grid[5])
    heading_scale = vnh / TWO_PI
    for p in range(x.shape[0]):
        c = cos_th[p]
        s = sin_th[p]
        px = x[p]
        py = y[p]
        total = 0.0
        for i in range(m_obs):
            ox = obs_x[i]
            oy = obs_y[i]
            r = rng_[i]
            wx = c * ox - s * oy
            wy = s * ox + c * oy
            gx = px + wx
            gy = py + wy
            ci = min(max(int((gx - grid_x0) * inv_cell), 0), nx - 1)
            cj = min(max(int((gy - grid_y0) * inv_cell), 0), ny - 1)
            k = grid[cj, ci]
            ex = map_x[k] - gx
            ey = map_y[k] - gy
            along = (wx * ex + wy * ey) * inv_r[i]
            cross = (wx * ey - wy * ex) * inv_r[i]
            ra = r + along
            dr = math.sqrt(ra * ra + cross * cross) - r
            db = fast_atan2(cross, ra)
            ll = -0.5 * (dr * dr * inv_var_range + db * db * inv_var_bearing)
            if inv_var_width > 0.0:
                dw = obs_w[i] - map_w[k]
                ll += max(-0.5 * dw * dw * inv_var_width, width_floor_log)
            if obs_is_post[i] != map_is_post[k]:
                ll += class_mismatch_log
            if ll < floor_log:
                ll = floor_log
                matched[i] = -1
            else:
                matched[i] = k
            total += ll
        if miss_log < 0.0:
            vi = min(max(int((px - vx0) * vinv), 0), vnx - 1)
            vj = min(max(int((py - vy0) * vinv), 0), vny - 1)
            vl = int((th[p] + math.pi) * heading_scale)
            if vl >= vnh:  # th == pi exactly
                vl = vnh - 1
            e = (vj * vnx + vi) * vnh + vl
            for q in range(view_offsets[e], view_offsets[e + 1]):
                k = view_cand[q]
                rx = map_x[k] - px
                ry = map_y[k] - py
                fwd = c * rx + s * ry - mount_x
                left = -s * rx + c * ry - mount_y
                depth = fwd * cy_ + left * sy_
                if depth <= dmin or depth >= dmax:
                    continue
                lateral = fwd * sy_ - left * cy_
                if abs(lateral) >= depth * tan_half:
                    continue
                seen = False
                for i in range(m_obs):
                    if matched[i] == k:
                        seen = True
                        break
                if not seen:
                    total += miss_log
        out_logw[p] += tempering * total


@nb.njit(cache=True, fastmath=True)
def orientation_loglik(th, heading_rad, inv_var, allowance_rad, out_logw):
    """Gaussian on the heading difference beyond a dead zone of +/- allowance_rad (the IMU's
    unknown constant offset), so a biased IMU is not pulled on every frame."""
    for p in range(th.shape[0]):
        d = abs(_wrap(heading_rad - th[p])) - allowance_rad
        if d > 0.0:
            out_logw[p] -= 0.5 * d * d * inv_var


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def normalized_weights(logw):
    """exp(logw - max) normalised to sum 1 (float64); max-subtraction avoids underflow."""
    m = -np.inf
    for v in logw:
        if v > m:
            m = v
    w = np.empty(logw.shape[0], np.float64)
    total = 0.0
    for p in range(logw.shape[0]):
        e = math.exp(logw[p] - m)
        w[p] = e
        total += e
    inv = 1.0 / total
    for p in range(logw.shape[0]):
        w[p] *= inv
    return w


@nb.njit(cache=True)
def _bin_ranges(x, y, bin_xy):
    xmin = np.inf
    xmax = -np.inf
    ymin = np.inf
    ymax = -np.inf
    for p in range(x.shape[0]):
        if x[p] < xmin:
            xmin = x[p]
        if x[p] > xmax:
            xmax = x[p]
        if y[p] < ymin:
            ymin = y[p]
        if y[p] > ymax:
            ymax = y[p]
    i0 = int(math.floor(xmin / bin_xy))
    j0 = int(math.floor(ymin / bin_xy))
    ni = int(math.floor(xmax / bin_xy)) - i0 + 1
    nj = int(math.floor(ymax / bin_xy)) - j0 + 1
    return i0, j0, ni, nj


@nb.njit(cache=True)
def _accumulate_bins(x, y, th, weights, bin_xy, nl):
    """Dense (x, y, heading) histogram of the weight over the particles' extent.

    Bins are anchored at the frame origin (floor(x / bin_xy)), so bins of different sizes
    nest; heading bins cover [-pi, pi) and wrap. `weights` may be empty: each particle
    counts 1. Returns (grid, i0, j0, nj) with cell index (i*nj + j)*nl + l.
    """
    i0, j0, ni, nj = _bin_ranges(x, y, bin_xy)
    grid = np.zeros(ni * nj * nl, np.float64)
    unit = weights.shape[0] == 0
    for p in range(x.shape[0]):
        i = int(math.floor(x[p] / bin_xy)) - i0
        j = int(math.floor(y[p] / bin_xy)) - j0
        l = int(math.floor((th[p] + math.pi) * nl / TWO_PI)) % nl
        grid[(i * nj + j) * nl + l] += 1.0 if unit else weights[p]
    return grid, i0, j0, nj


@nb.njit(cache=True)
def bin_mass(x, y, th, weights, bin_xy, n_heading_bins):
    """Weight mass per occupied bin: (cells (K, 3) int64 absolute bin indices, mass (K,))."""
    nl = n_heading_bins
    grid, i0, j0, nj = _accumulate_bins(x, y, th, weights, bin_xy, nl)
    k = 0
    for c in range(grid.shape[0]):
        if grid[c] > 0.0:
            k += 1
    cells = np.empty((k, 3), np.int64)
    mass = np.empty(k, np.float64)
    k = 0
    for c in range(grid.shape[0]):
        if grid[c] > 0.0:
            ij = c // nl
            cells[k, 0] = ij // nj + i0
            cells[k, 1] = ij % nj + j0
            cells[k, 2] = c % nl
            mass[k] = grid[c]
            k += 1
    return cells, mass


@nb.njit(cache=True)
def bin_mass_values(x, y, th, weights, bin_xy, n_heading_bins):
    """Weight mass of each occupied bin, in no particular order (bin_mass without the cells)."""
    grid, _, _, _ = _accumulate_bins(x, y, th, weights, bin_xy, n_heading_bins)
    k = 0
    for c in range(grid.shape[0]):
        if grid[c] > 0.0:
            k += 1
    mass = np.empty(k, np.float64)
    k = 0
    for c in range(grid.shape[0]):
        if grid[c] > 0.0:
            mass[k] = grid[c]
            k += 1
    return mass


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def systematic_resample_state(state, weights, n_out, u0):
    """Low-variance resampling fused with the copy: particle j is copied once for every point
    (u0 + k)/n_out that falls in its slice of the weight CDF. Never runs past the end."""
    rows = state.shape[0]
    n_in = state.shape[1]
    out = np.empty((rows, n_out), state.dtype)
    cum = 0.0
    k = 0
    for j in range(n_in):
        cum += weights[j] * n_out
        # Points u0 + k < cum belong to particle j (the last particle takes any rounding rest).
        while k < n_out and (u0 + k < cum or j == n_in - 1):
            for r in range(rows):
                out[r, k] = state[r, j]
            k += 1
        if k >= n_out:
            break
    return out
