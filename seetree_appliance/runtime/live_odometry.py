"""Odometry increments between two camera frames, from live samples (the online twin of
odometry/increments.py, which works on whole recorded arrays).

Samples are kept for `history_s` on one clock: their receipt stamps (time.monotonic, or the
clock a test injects). `increment(source, t0, t1)` gives the forward distance and heading
change between t0 and t1 for one of the four sources, as `odometry.increments` defines them:

- `wheel`: wheel speed and wheel yaw rate, integrated (trapezoid) over [t0, t1];
- `wheel_imu`: wheel distance, heading change from the IMU yaw;
- `gnss`: the receiver's motion over [t0, t1] projected on the mean IMU heading (the
  along-heading component only, rejecting jitter), heading change from the IMU. The motion is
  the receiver's velocity (RMC/VTG speed and course), each epoch's held until the next for at
  most GNSS_VELOCITY_HOLD_S, where every epoch in the interval has one (mixed with
  `gnss_fix_weight` of the fixes' displacement: `gnss_method` "blend"); else the displacement
  between the latest fixes at t0 and t1;
- `visual`: the visual-odometry steps of the frames in (t0, t1], heading change from the IMU.

None means the source cannot give the increment (no samples covering the interval yet).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from seetree_appliance.odometry.increments import (
    GNSS_DEFAULT_METHOD,
    GNSS_VELOCITY_HOLD_S,
    ODOMETRY_SOURCES,
    gnss_fix_weight,
)

USES_IMU = {"wheel": False, "wheel_imu": True, "gnss": True, "visual": True}
# The longest the IMU yaw is carried past its newest sample: three 100 Hz periods. The newest is
# normally at most one period (plus receipt jitter) older than the frame; longer is an IMU that
# stopped, and its rate's noise would be carried into the particles' heading (it was 0.1 s).
EXTRAPOLATE_S = 0.03
# The extrapolation's rate: a least-squares slope over the newest samples within this window.
# The last two samples alone gave a rate of noise over receipt jitter: two reports 2 ms apart
# with 0.1 degree between them read as 47 deg/s, and once the IMU stopped (unplugged), 0.1 s of
# that turned every particle by 9 degrees twice (docs/reliability.md, imu_unplug).
RATE_WINDOW_S = 0.1


@dataclass(frozen=True)
class Increment:
    distance_m: float
    dheading_rad: float
    noise_scale: float = 1.0  # > 1 where the source was bridged (a VO failure)


class LiveOdometry:
    def __init__(self, history_s: float = 20.0, gnss_method: str = GNSS_DEFAULT_METHOD) -> None:
        self.history_s = history_s
        self.gnss_fix_weight = gnss_fix_weight(gnss_method)  # the fixes' share where there is a velocity
        self._wheel: deque = deque()  # (t, v, w)
        self._imu: deque = deque()  # (t, unwrapped yaw)
        self._gnss: deque = deque()  # (t, x, y, vx or None, vy or None)
        self._vo: deque = deque()  # (t, forward_m or nan)
        self._last_vo_speed = 0.0
        self._unwrap_last: float | None = None
        self._yaw_end: tuple[float, float] | None = None  # (t, yaw) the last heading increment ended on

    # -- feeding ---------------------------------------------------------------------------
    def add_wheel(self, t_s: float, speed_mps: float, yaw_rate_rps: float) -> None:
        self._wheel.append((t_s, speed_mps, yaw_rate_rps))
        self._trim(self._wheel, t_s)

    def add_imu(self, t_s: float, heading_rad: float) -> None:
        if self._unwrap_last is None:
            unwrapped = heading_rad
        else:
            unwrapped = self._unwrap_last + (heading_rad - self._unwrap_last + math.pi) % (2 * math.pi) - math.pi
        self._unwrap_last = unwrapped
        self._imu.append((t_s, unwrapped))
        self._trim(self._imu, t_s)

    def add_gnss(self, t_s: float, x_m: float, y_m: float, vx_mps: float | None = None,
                 vy_mps: float | None = None) -> None:
        """A fix (map metres) and, when the receiver reports one, its velocity (map frame, m/s)."""
        if vx_mps is None or vy_mps is None or not (math.isfinite(vx_mps) and math.isfinite(vy_mps)):
            vx_mps = vy_mps = None
        self._gnss.append((t_s, x_m, y_m, vx_mps, vy_mps))
        self._trim(self._gnss, t_s)

    def add_vo(self, t_s: float, forward_m: float) -> None:
        self._vo.append((t_s, forward_m))
        self._trim(self._vo, t_s)

    def _trim(self, q: deque, now: float) -> None:
        while q and now - q[0][0] > self.history_s:
            q.popleft()

    # -- reading ---------------------------------------------------------------------------
    def imu_heading_at(self, t_s: float) -> float | None:
        """The IMU's map heading at `t_s` (wrapped), interpolated; None without samples."""
        y = self._imu_yaw(t_s)
        return None if y is None else (y + math.pi) % (2 * math.pi) - math.pi

    def latest_gnss(self) -> tuple[float, float, float] | None:
        return self._gnss[-1][:3] if self._gnss else None

    def _imu_yaw(self, t_s: float) -> float | None:
        """The unwrapped yaw at `t_s`: interpolated; past the newest sample, extrapolated at the
        newest samples' rate (`_imu_rate`) for up to EXTRAPOLATE_S (the owner applies only the samples up to
        a frame, so the newest is up to one IMU period older than the frame)."""
        if not self._imu:
            return None
        t_last, y_last = self._imu[-1]
        if t_s > t_last:
            rate = self._imu_rate()
            return y_last + (rate or 0.0) * min(t_s - t_last, EXTRAPOLATE_S)
        t, yaw = np.array(self._imu).T
        return float(np.interp(t_s, t, yaw))

    def _imu_rate(self) -> float | None:
        """The yaw rate (rad/s) of the newest samples: the least-squares slope over the last
        RATE_WINDOW_S; None with fewer than two sample times in it."""
        t_last = self._imu[-1][0]
        ts, ys = [], []
        for t, y in reversed(self._imu):
            if t < t_last - RATE_WINDOW_S:
                break
            ts.append(t)
            ys.append(y)
        if len(ts) < 2:
            return None
        tt = np.asarray(ts) - np.mean(ts)
        denom = float(np.dot(tt, tt))
        if denom <= 0.0:
            return None
        return float(np.dot(tt, np.asarray(ys) - np.mean(ys)) / denom)

    def _imu_dheading(self, t0: float, t1: float) -> float | None:
        """Yaw(t1) - yaw(t0), where yaw(t0) is the value the previous increment ended on when it
        ended at t0: consecutive increments then add up to the yaw change over all of them, even
        though the end of each was extrapolated (samples after it had not arrived yet)."""
        a = self._yaw_end[1] if self._yaw_end is not None and self._yaw_end[0] == t0 else self._imu_yaw(t0)
        b = self._imu_yaw(t1)
        if b is not None:
            self._yaw_end = (t1, b)
        return None if a is None or b is None else b - a

    def _wheel_integrals(self, t0: float, t1: float) -> tuple[float, float] | None:
        if len(self._wheel) < 2 or self._wheel[-1][0] < t0:
            return None
        t, v, w = np.array(self._wheel).T
        grid = np.concatenate([[t0], t[(t > t0) & (t < t1)], [t1]])
        vv, ww = np.interp(grid, t, v), np.interp(grid, t, np.nan_to_num(w))
        dt = np.diff(grid)
        return float(np.sum(0.5 * (vv[1:] + vv[:-1]) * dt)), float(np.sum(0.5 * (ww[1:] + ww[:-1]) * dt))

    def _gnss_index(self, t_s: float) -> int | None:
        """Index of the newest fix at or before t_s (causal, as the recorded version)."""
        last = None
        for i, s in enumerate(self._gnss):
            if s[0] <= t_s:
                last = i
            else:
                break
        return last

    def _gnss_displacement(self, t0: float, t1: float) -> tuple[float, float] | None:
        """Map-frame motion over [t0, t1]: the held velocity's integral where every epoch from the
        one at t0 to the one at t1 has a velocity (as odometry.increments), else the fixes'."""
        a, b = self._gnss_index(t0), self._gnss_index(t1)
        if a is None or b is None:
            return None
        epochs = [self._gnss[i] for i in range(a, b + 1)]
        fx, fy = epochs[-1][1] - epochs[0][1], epochs[-1][2] - epochs[0][2]
        w = self.gnss_fix_weight
        if w < 1.0 and all(e[3] is not None for e in epochs):
            dx = dy = 0.0
            for j, e in enumerate(epochs):
                end = epochs[j + 1][0] if j + 1 < len(epochs) else t1
                lo, hi = max(e[0], t0), min(end, e[0] + GNSS_VELOCITY_HOLD_S, t1)
                if hi > lo:
                    dx += e[3] * (hi - lo)
                    dy += e[4] * (hi - lo)
            return w * fx + (1.0 - w) * dx, w * fy + (1.0 - w) * dy
        return fx, fy

    def increment(self, source: str, t0: float, t1: float) -> Increment | None:
        if source not in ODOMETRY_SOURCES:
            raise ValueError(f"unknown odometry source {source!r}")
        if t1 <= t0:
            return Increment(0.0, 0.0)
        if source in ("wheel", "wheel_imu"):
            wheel = self._wheel_integrals(t0, t1)
            if wheel is None:
                return None
            if source == "wheel":
                return Increment(*wheel)
            dh = self._imu_dheading(t0, t1)
            return None if dh is None else Increment(wheel[0], dh)
        dh = self._imu_dheading(t0, t1)
        if dh is None:
            return None
        if source == "gnss":
            d = self._gnss_displacement(t0, t1)
            if d is None:
                return None
            mid = 0.5 * (self._imu_yaw(t0) + self._imu_yaw(t1))
            return Increment(d[0] * math.cos(mid) + d[1] * math.sin(mid), dh)
        steps = [f for t, f in self._vo if t0 < t <= t1]
        if not steps:
            return None
        share_s = (t1 - t0) / len(steps)  # each step covers one frame interval
        total, scale = 0.0, 1.0
        for f in steps:
            if math.isfinite(f):
                total += f
                self._last_vo_speed = f / share_s
            else:  # a VO failure: bridged with the last good speed and wider noise (as visual_increments)
                total += self._last_vo_speed * share_s
                scale = 3.0
        return Increment(total, dh, scale)
