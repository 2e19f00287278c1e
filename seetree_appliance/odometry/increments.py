"""Odometry sources turned into per-frame motion increments for the particle filter.

Each function takes time-stamped sensor streams (seconds, one clock) and the times of the
filter's frames, and returns the forward distance and heading change between consecutive
frames. Four sources, as in the paper:

- `wheel`: wheel speed and wheel yaw rate;
- `wheel_imu`: wheel speed, with the IMU's heading change replacing the wheel yaw;
- `gnss`: the (uncorrected) receiver's motion projected on the IMU heading, keeping only the
  along-heading component to reject jitter, with the IMU's heading change. Where every epoch
  of the step has a velocity (Doppler: RMC/VTG speed and course), the motion is two thirds its
  integral and one third the displacement between fixes ("blend", the default); else the
  displacement between fixes, as in the paper. The fixes carry the receiver's slowly drifting
  offset, its velocity a slow error of its own; the two are independent, so the mix drifts
  less than either (docs/localization.md, "GNSS odometry from the receiver's velocity and
  fixes");
- `visual`: visual-odometry forward translation with the IMU's heading change.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ODOMETRY_SOURCES = ("wheel", "wheel_imu", "gnss", "visual")


@dataclass(frozen=True)
class Increments:
    """Motion between frame k-1 and frame k (entry 0 is zero: nothing before the first frame).

    `noise_scale` > 1 marks steps where the source was degraded (a VO failure bridged by the
    last good speed), so the filter widens its motion noise there.
    """

    t_s: np.ndarray
    distance_m: np.ndarray
    dheading_rad: np.ndarray
    noise_scale: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)


def wrap_angle(a):
    return (np.asarray(a) + math.pi) % (2.0 * math.pi) - math.pi


def _cumulative(t_s: np.ndarray, rate: np.ndarray) -> np.ndarray:
    """Trapezoidal running integral of a sampled rate, 0 at the first sample."""
    out = np.zeros(len(t_s))
    if len(t_s) > 1:
        out[1:] = np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(t_s))
    return out


def _integral_between_frames(frame_t: np.ndarray, t_s: np.ndarray, rate: np.ndarray) -> np.ndarray:
    cum = np.interp(frame_t, t_s, _cumulative(t_s, rate))
    return np.concatenate([[0.0], np.diff(cum)])


def imu_heading_at(frame_t: np.ndarray, imu_t: np.ndarray, imu_yaw_rad: np.ndarray) -> np.ndarray:
    """IMU yaw (map frame) at the frame times, interpolated on the unwrapped angle."""
    return wrap_angle(np.interp(frame_t, imu_t, np.unwrap(imu_yaw_rad)))


def _imu_dheading(frame_t, imu_t, imu_yaw_rad) -> np.ndarray:
    yaw = np.interp(frame_t, imu_t, np.unwrap(imu_yaw_rad))
    return np.concatenate([[0.0], np.diff(yaw)])


def wheel_increments(frame_t, wheel_t, v_mps, yaw_rate_rps) -> Increments:
    frame_t = np.asarray(frame_t, float)
    return Increments(frame_t, _integral_between_frames(frame_t, wheel_t, v_mps),
                      _integral_between_frames(frame_t, wheel_t, yaw_rate_rps), np.ones(len(frame_t)))


def wheel_imu_increments(frame_t, wheel_t, v_mps, imu_t, imu_yaw_rad) -> Increments:
    frame_t = np.asarray(frame_t, float)
    return Increments(frame_t, _integral_between_frames(frame_t, wheel_t, v_mps),
                      _imu_dheading(frame_t, imu_t, imu_yaw_rad), np.ones(len(frame_t)))


GNSS_METHODS = ("velocity", "fixes", "blend")
# "blend": the share of the fixes' displacement in GNSS odometry, the rest from the velocity. The
# two err independently (the fixes by the offset's walk, the velocity by its slow error), so
# their inverse-variance mix beats either. `seetree gnss-drift` on the simulated two-receiver
# drive measured their drift over 30 and 60 s as 0.175 and 0.259 m (fixes) against 0.117 and
# 0.195 m (velocity): weights 0.31 and 0.36 for the fixes; one third (docs/localization.md).
GNSS_FIX_WEIGHT = 1.0 / 3.0
GNSS_DEFAULT_METHOD = "blend"  # what the live owner and `seetree eval` use unless told


def gnss_fix_weight(method: str) -> float:
    """The fixes' share of GNSS odometry where the receiver reports a velocity."""
    if method not in GNSS_METHODS:
        raise ValueError(f"unknown GNSS odometry method {method!r}; choose from {', '.join(GNSS_METHODS)}")
    return {"velocity": 0.0, "fixes": 1.0, "blend": GNSS_FIX_WEIGHT}[method]


# The longest one epoch's velocity is carried (five 10 Hz epochs). Past it, a receiver that
# stopped reporting moves nothing, as its repeated last fix would not.
GNSS_VELOCITY_HOLD_S = 0.5


def held_velocity_track(gnss_t, vx_mps, vy_mps) -> np.ndarray:
    """(n, 2) map-frame position of the held-velocity integral at each epoch, 0 at the first:
    each epoch's velocity carried until the next, for at most GNSS_VELOCITY_HOLD_S. NaN from
    the first epoch after one without a velocity."""
    gnss_t = np.asarray(gnss_t, float)
    v = np.column_stack([np.asarray(vx_mps, float), np.asarray(vy_mps, float)])
    at_epoch = np.zeros((len(gnss_t), 2))
    if len(gnss_t) > 1:
        held = np.minimum(np.diff(gnss_t), GNSS_VELOCITY_HOLD_S)
        at_epoch[1:] = np.cumsum(v[:-1] * held[:, None], axis=0)
    return at_epoch


def held_velocity_displacement(frame_t, gnss_t, vx_mps, vy_mps) -> tuple[np.ndarray, np.ndarray]:
    """Map-frame displacement between consecutive frames from the receiver's velocity, each
    epoch's velocity held until the next epoch, for at most GNSS_VELOCITY_HOLD_S (causal: no
    epoch after a frame is used). Entry 0 is zero; before the first epoch nothing moves."""
    frame_t = np.asarray(frame_t, float)
    gnss_t = np.asarray(gnss_t, float)
    v = np.column_stack([np.asarray(vx_mps, float), np.asarray(vy_mps, float)])
    at_epoch = held_velocity_track(gnss_t, vx_mps, vy_mps)
    k = np.searchsorted(gnss_t, frame_t, side="right") - 1
    before = k < 0
    kc = np.clip(k, 0, max(len(gnss_t) - 1, 0))
    at_frame = at_epoch[kc] + v[kc] * np.minimum(frame_t - gnss_t[kc], GNSS_VELOCITY_HOLD_S)[:, None]
    at_frame[before] = 0.0
    d = np.diff(at_frame, axis=0, prepend=at_frame[:1])
    return d[:, 0], d[:, 1]


def velocity_from_speed_course(speed_mps, course_deg, convergence_rad=0.0):
    """Map-frame (vx, vy) from NMEA speed over ground and course (clockwise from true north);
    `convergence_rad` as MapFrame.grid_convergence_rad (true north to grid north, CCW)."""
    h = np.radians(90.0 - np.asarray(course_deg, float)) + convergence_rad
    v = np.asarray(speed_mps, float)
    return v * np.cos(h), v * np.sin(h)


def speed_course_from_velocity(vx_mps, vy_mps, convergence_rad=0.0):
    """The inverse of `velocity_from_speed_course`: (speed over ground, course in [0, 360) deg
    clockwise from true north) of a map-frame velocity."""
    vx, vy = np.asarray(vx_mps, float), np.asarray(vy_mps, float)
    return np.hypot(vx, vy), (90.0 - np.degrees(np.arctan2(vy, vx) - convergence_rad)) % 360.0


def fix_velocities(fixes, frame) -> tuple[np.ndarray, np.ndarray]:
    """Map-frame (vx, vy) of GNSS fixes (sensors.samples.GnssFix) from their speed and course,
    with `frame`'s grid convergence at the first fix (one value serves a block); NaN where a
    fix has no speed or course."""
    speed = np.array([np.nan if f.speed_mps is None else f.speed_mps for f in fixes], float)
    course = np.array([np.nan if f.course_deg is None else f.course_deg for f in fixes], float)
    conv = frame.grid_convergence_rad(float(fixes[0].lon_deg), float(fixes[0].lat_deg)) if len(fixes) else 0.0
    return velocity_from_speed_course(speed, course, conv)


def gnss_increments(frame_t, gnss_t, gnss_x_m, gnss_y_m, imu_t, imu_yaw_rad,
                    gnss_vx_mps=None, gnss_vy_mps=None, fix_weight: float = 0.0) -> Increments:
    """Causal: each frame uses the epochs at or before it (no look-ahead). With the receiver's
    velocity (`gnss_vx_mps`, `gnss_vy_mps`, map frame, finite at every epoch) the step is its
    held integral, mixed with `fix_weight` of the fixes' displacement (0: velocity only, 1:
    fixes only, as `gnss_fix_weight`); without it, the displacement between the latest fixes
    (the paper's)."""
    frame_t = np.asarray(frame_t, float)
    w = fix_weight if gnss_vx_mps is not None and gnss_vy_mps is not None else 1.0
    dx = dy = 0.0
    if w > 0.0:
        k = np.clip(np.searchsorted(gnss_t, frame_t, side="right") - 1, 0, len(gnss_t) - 1)
        dx = w * np.concatenate([[0.0], np.diff(np.asarray(gnss_x_m)[k])])
        dy = w * np.concatenate([[0.0], np.diff(np.asarray(gnss_y_m)[k])])
    if w < 1.0:
        vdx, vdy = held_velocity_displacement(frame_t, gnss_t, gnss_vx_mps, gnss_vy_mps)
        dx, dy = dx + (1.0 - w) * vdx, dy + (1.0 - w) * vdy
    yaw = np.unwrap(np.interp(frame_t, imu_t, np.unwrap(imu_yaw_rad)))
    # Heading over the step: the mean of the IMU yaw at its two ends.
    mid = np.concatenate([[yaw[0]], 0.5 * (yaw[1:] + yaw[:-1])])
    distance = dx * np.cos(mid) + dy * np.sin(mid)
    return Increments(frame_t, distance, np.concatenate([[0.0], np.diff(yaw)]), np.ones(len(frame_t)))


def visual_increments(frame_t, vo_forward_m, imu_t, imu_yaw_rad, failure_noise_scale: float = 3.0) -> Increments:
    """VO gives the forward translation per frame (NaN where it failed).

    Unlike the original, a VO failure does not throw away the frame: the step is bridged with
    the last good speed and widened motion noise, and the trunk detections are still used.
    """
    frame_t = np.asarray(frame_t, float)
    vo = np.asarray(vo_forward_m, float).copy()
    scale = np.ones(len(frame_t))
    dt = np.concatenate([[0.0], np.diff(frame_t)])
    last_speed = 0.0
    for k in range(len(vo)):
        if k == 0:
            vo[k] = 0.0
            continue
        if math.isfinite(vo[k]):
            if dt[k] > 0:
                last_speed = vo[k] / dt[k]
        else:
            vo[k] = last_speed * dt[k]
            scale[k] = failure_noise_scale
    return Increments(frame_t, vo, _imu_dheading(frame_t, imu_t, imu_yaw_rad), scale)
