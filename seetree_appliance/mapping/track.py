"""The vehicle's track on a mapping drive: RTK fixes and IMU heading -> camera poses at frame times.

Positions come from the RTK fixes (GGA quality 4, and 5 unless [mapping] accept_rtk_float is
off), interpolated linearly between the fixes around a frame; a frame without an RTK fix
within `max_fix_gap_s` on both sides is skipped. Headings come from the IMU's map-frame
heading, averaged over `imu_smoothing_s` around the frame, minus its offset against the RTK
track: while driving straight, the course between fixes half a second apart is the heading
(corrected for the antenna's lever arm in a slow turn), and the running median of IMU minus
course over `heading_window_s` follows the BNO085's slowly drifting yaw error. A 2-degree
heading error moves a trunk 1.5 m from the antenna by 5 cm, so this matters.

The antenna and camera lever arms (vehicle frame, [gnss] antenna_* and [camera] lever_arm_*)
are rotated by the full attitude: heading, and the IMU's pitch and roll, so a mast antenna on
a slope does not shift the map. Each session of a recording (one appliance run) has its own
monotonic clock, so each gets its own track.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from seetree_appliance.mapping.settings import MappingSettings, Rig

COURSE_HALF_SPAN_S = 0.5  # course from the fixes this long before and after
MIN_COURSE_SPEED_MPS = 0.3  # slower, the RTK noise makes the course useless
MAX_COURSE_YAW_RATE_RPS = 0.1  # in tighter turns the lever-arm correction dominates
MIN_WINDOW_RESIDUALS = 20
DEFAULT_FIX_SD_M = 0.02  # a fix without GST accuracy


def wrap(a):
    return (np.asarray(a, float) + np.pi) % (2 * np.pi) - np.pi


def roll_pitch_from_quaternion(q_ijkr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ZYX Euler roll and pitch (rad) of (i, j, k, real) quaternions, shape (n, 4)."""
    i, j, k, r = (q_ijkr[:, n] for n in range(4))
    roll = np.arctan2(2 * (r * i + j * k), 1 - 2 * (i * i + j * j))
    pitch = np.arcsin(np.clip(2 * (r * j - k * i), -1.0, 1.0))
    return roll, pitch


def rotate_body(vec_xyz: tuple[float, float, float], heading, pitch, roll) -> np.ndarray:
    """(n, 2) horizontal part of R_z(heading) R_y(pitch) R_x(roll) applied to a body vector."""
    x, y, z = vec_xyz
    heading, pitch, roll = (np.asarray(a, float) for a in (heading, pitch, roll))
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    # R_x(roll), then R_y(pitch): level-frame vector before the heading rotation
    y1, z1 = cr * y - sr * z, sr * y + cr * z
    x2 = cp * x + sp * z1
    y2 = y1
    ch, sh = np.cos(heading), np.sin(heading)
    return np.column_stack([ch * x2 - sh * y2, sh * x2 + ch * y2]).reshape(-1, 2)


@dataclass(frozen=True)
class Poses:
    """Camera poses at frame times (arrays of one length); `ok` False where a frame has no pose."""

    ok: np.ndarray
    antenna_xy_m: np.ndarray
    camera_xy_m: np.ndarray
    camera_yaw_rad: np.ndarray  # optical axis heading in the map frame
    heading_rad: np.ndarray  # vehicle heading
    fix_sd_m: np.ndarray
    heading_sd_rad: float


@dataclass(frozen=True)
class SessionTrack:
    session: str
    fix_t_s: np.ndarray
    antenna_xy_m: np.ndarray  # (n, 2) map frame
    fix_sd_m: np.ndarray
    imu_t_s: np.ndarray
    imu_heading_rad: np.ndarray  # unwrapped, as recorded (heading_map_rad)
    imu_roll_rad: np.ndarray
    imu_pitch_rad: np.ndarray
    offset_t_s: np.ndarray  # the IMU's estimated heading offset over time
    offset_rad: np.ndarray
    heading_sd_rad: float
    aligned_fraction: float  # share of the fixes whose course took part in the alignment

    @classmethod
    def build(cls, session: str, fix_t_s, antenna_xy_m, fix_sd_m, imu_t_s, imu_heading_rad, imu_quat_ijkr,
              settings: MappingSettings, rig: Rig) -> "SessionTrack":
        order = np.argsort(fix_t_s, kind="stable")
        ft, axy, fsd = (np.asarray(fix_t_s, float)[order], np.asarray(antenna_xy_m, float)[order],
                        np.asarray(fix_sd_m, float)[order])
        io = np.argsort(imu_t_s, kind="stable")
        it = np.asarray(imu_t_s, float)[io]
        ih = np.unwrap(np.asarray(imu_heading_rad, float)[io])
        roll, pitch = roll_pitch_from_quaternion(np.asarray(imu_quat_ijkr, float).reshape(-1, 4)[io])
        off_t, off, sd, frac = _heading_offset(ft, axy, it, ih, settings, rig)
        return cls(session, ft, axy, fsd, it, ih, roll, pitch, off_t, off, sd, frac)

    def heading_at(self, t_s: np.ndarray, smoothing_s: float) -> np.ndarray:
        """Mean IMU heading over [t - s/2, t + s/2] (at least the nearest sample), minus the offset."""
        t = np.asarray(t_s, float)
        it, ih = self.imu_t_s, self.imu_heading_rad
        csum = np.concatenate([[0.0], np.cumsum(ih)])
        lo = np.searchsorted(it, t - smoothing_s / 2, side="left")
        hi = np.searchsorted(it, t + smoothing_s / 2, side="right")
        nearest = np.interp(t, it, ih)
        n = hi - lo
        mean = np.where(n > 0, (csum[hi] - csum[lo]) / np.maximum(n, 1), nearest)
        return mean - np.interp(t, self.offset_t_s, self.offset_rad)

    def poses(self, t_s, settings: MappingSettings, rig: Rig) -> Poses:
        t = np.asarray(t_s, float)
        ft = self.fix_t_s
        jb = np.searchsorted(ft, t, side="right") - 1  # the last fix at or before t
        ja = np.searchsorted(ft, t, side="left")  # the first fix at or after t
        ok = (jb >= 0) & (ja < ft.size)
        jb, ja = np.clip(jb, 0, max(ft.size - 1, 0)), np.clip(ja, 0, max(ft.size - 1, 0))
        if ft.size == 0 or self.imu_t_s.size == 0:
            ok[:] = False
            jb, ja = np.zeros(t.size, int), np.zeros(t.size, int)
        else:
            ok &= (t - ft[jb] <= settings.max_fix_gap_s) & (ft[ja] - t <= settings.max_fix_gap_s)
            ok &= (t >= self.imu_t_s[0] - 0.1) & (t <= self.imu_t_s[-1] + 0.1)
        span = np.where(ja != jb, ft[ja] - ft[jb], 1.0)
        w = np.where(ja != jb, (t - ft[jb]) / span, 0.0)[:, None]
        ant = self.antenna_xy_m[jb] * (1 - w) + self.antenna_xy_m[ja] * w
        fsd = self.fix_sd_m[jb] * (1 - w[:, 0]) + self.fix_sd_m[ja] * w[:, 0]
        heading = self.heading_at(t, settings.imu_smoothing_s)
        roll = np.interp(t, self.imu_t_s, self.imu_roll_rad)
        pitch = np.interp(t, self.imu_t_s, self.imu_pitch_rad)
        cam = ant + rotate_body(rig.antenna_to_camera_m, heading, pitch, roll)
        return Poses(ok, ant, cam, heading + rig.camera_yaw_rad, heading, fsd, self.heading_sd_rad)


def _heading_offset(ft, axy, it, ih, settings: MappingSettings, rig: Rig):
    """(times, offset of the IMU heading against the RTK course, heading SD, share of fixes used)."""
    imu_noise_sd = _white_noise_sd(ih)
    n_smooth = max(1.0, settings.imu_smoothing_s * (it.size / max(it[-1] - it[0], 1e-9)) if it.size > 1 else 1.0)
    floor_sd = math.radians(0.1)
    if not settings.align_heading or ft.size < 3 or it.size < 2:
        sd = max(math.radians(2.0), floor_sd)  # the BNO085's heading accuracy without alignment
        return np.array([0.0]), np.array([0.0]), sd, 0.0
    a = np.searchsorted(ft, ft - COURSE_HALF_SPAN_S, side="left")
    b = np.searchsorted(ft, ft + COURSE_HALF_SPAN_S, side="right") - 1
    dt = ft[b] - ft[a]
    d = axy[b] - axy[a]
    with np.errstate(invalid="ignore", divide="ignore"):
        speed = np.hypot(d[:, 0], d[:, 1]) / dt
    course = np.arctan2(d[:, 1], d[:, 0])
    h_imu = np.interp(ft, it, ih)
    yaw_rate = (np.interp(ft + COURSE_HALF_SPAN_S, it, ih) - np.interp(ft - COURSE_HALF_SPAN_S, it, ih)) \
        / (2 * COURSE_HALF_SPAN_S)
    ax, ay = rig.antenna_xyz_m[0], rig.antenna_xyz_m[1]
    # The antenna moves at v forward + omega x (ax, ay): its course leads the heading by this.
    lever = np.arctan2(yaw_rate * ax, np.maximum(speed - yaw_rate * ay, 1e-6))
    usable = (dt > COURSE_HALF_SPAN_S) & (speed > MIN_COURSE_SPEED_MPS) & \
        (np.abs(yaw_rate) < MAX_COURSE_YAW_RATE_RPS)
    # Forward only: reversing flips the course by pi.
    resid_all = wrap(h_imu - (course - lever))
    usable &= np.abs(resid_all) < math.radians(45.0)
    if usable.sum() < MIN_WINDOW_RESIDUALS:
        return np.array([0.0]), np.array([0.0]), max(math.radians(2.0), floor_sd), 0.0
    rt, rr = ft[usable], resid_all[usable]
    centre = float(np.angle(np.mean(np.exp(1j * rr))))
    rr = wrap(rr - centre)
    grid = np.arange(rt[0], rt[-1] + 1.0, 1.0)
    lo = np.searchsorted(rt, grid - settings.heading_window_s / 2, side="left")
    hi = np.searchsorted(rt, grid + settings.heading_window_s / 2, side="right")
    off = np.full(grid.size, np.nan)
    counts = hi - lo
    for g in np.flatnonzero(counts >= MIN_WINDOW_RESIDUALS):
        off[g] = np.median(rr[lo[g]:hi[g]])
    good = np.isfinite(off)
    off = np.interp(grid, grid[good], off[good]) + centre
    spread = 1.4826 * np.median(np.abs(rr - np.interp(rt, grid, off - centre)))
    n_window = float(np.median(counts[good]))
    # Neighbouring courses share fixes: count the independent ones (one per course span).
    rate = rt.size / max(rt[-1] - rt[0], 1e-9)
    independent = max(1.0, n_window / max(1.0, 2 * COURSE_HALF_SPAN_S * rate))
    sd = math.sqrt((spread / math.sqrt(independent)) ** 2 + imu_noise_sd ** 2 / n_smooth)
    return grid, off, max(sd, floor_sd), float(usable.mean())


def _white_noise_sd(h: np.ndarray) -> float:
    """The IMU heading's sample-to-sample noise (rad), robustly from its second differences."""
    if h.size < 4:
        return math.radians(0.5)
    d2 = np.diff(h, 2)
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))
