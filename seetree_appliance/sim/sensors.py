"""Motion sensor models: wheel odometry, IMU orientation, uncorrected GNSS, visual odometry.

Each is a pure function of (trajectory, [world,] its config section, rng) returning a frozen
dataclass of read-only arrays stamped in seconds on the trajectory clock. The per-run error
draws (scale errors, biases) are returned too, as truth for tests and evaluation; a filter
must not read them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from seetree_appliance.sim.config import CameraConfig, GnssConfig, ImuConfig, VisualOdometryConfig, WheelConfig
from seetree_appliance.sim.trajectory import Trajectory, wrap_angle
from seetree_appliance.sim.world import World


def _freeze(obj):
    for value in vars(obj).values():
        if isinstance(value, np.ndarray):
            value.setflags(write=False)
    return obj


def sample_times(traj: Trajectory, rate_hz: float) -> np.ndarray:
    """Sensor stamps k / rate_hz within the trajectory's time span."""
    return np.arange(0.0, traj.duration_s + 1e-9, 1.0 / rate_hz)


@dataclass(frozen=True, eq=False)
class WheelOdometry:
    """Wheel odometry at `rate_hz`: forward speed and yaw rate as the vehicle reports them."""

    t_s: np.ndarray
    v_mps: np.ndarray
    yaw_rate_rps: np.ndarray
    slipping: np.ndarray            # bool per sample: inside a reduced-traction burst (truth)
    speed_scale_frac: float         # per-run draws (truth)
    yaw_rate_bias_rps: float
    yaw_rate_scale_frac: float
    skid_scale_frac: float


def simulate_wheel(traj: Trajectory, cfg: WheelConfig, rng: np.random.Generator) -> WheelOdometry:
    t = sample_times(traj, cfg.rate_hz)
    truth = traj.sample(t)
    scale = rng.normal(0.0, cfg.speed_scale_error_sd_frac)
    bias = rng.normal(0.0, cfg.yaw_rate_bias_sd_rps)
    yaw_scale = rng.normal(0.0, cfg.yaw_rate_scale_error_sd_frac)
    skid = rng.normal(cfg.skid_yaw_rate_scale_error_mean_frac, cfg.skid_yaw_rate_scale_error_sd_frac)
    n_slip = rng.poisson(cfg.slip_rate_per_s * traj.duration_s)
    starts = np.sort(rng.uniform(0.0, traj.duration_s, n_slip))
    latest = np.searchsorted(starts, t, side="right") - 1
    slipping = (latest >= 0) & (t - starts[np.maximum(latest, 0)] < cfg.slip_duration_s) if n_slip else \
        np.zeros(t.size, bool)
    v = truth["v_mps"] * (1.0 + scale) * (1.0 + cfg.slip_speed_excess_frac * slipping)
    v = v + rng.normal(0.0, cfg.speed_noise_sd_mps, t.size)
    w_true = truth["yaw_rate_rps"]
    turn = np.minimum(np.abs(w_true) / cfg.skid_full_yaw_rate_rps, 1.0)
    w = w_true * (1.0 + yaw_scale + skid * turn) + bias + rng.normal(0.0, cfg.yaw_rate_noise_sd_rps, t.size)
    return _freeze(WheelOdometry(t, v, w, slipping, float(scale), float(bias), float(yaw_scale), float(skid)))


@dataclass(frozen=True, eq=False)
class ImuOrientation:
    """BNO085-like yaw in the map frame, wrapped to [-pi, pi), with its accuracy estimate."""

    t_s: np.ndarray
    yaw_rad: np.ndarray
    accuracy_rad: np.ndarray        # reported 1-sigma estimate: sqrt(bias^2 + walk^2 * t + noise^2)
    yaw_bias_rad: float             # per-run constant offset (truth)


def simulate_imu(traj: Trajectory, cfg: ImuConfig, rng: np.random.Generator) -> ImuOrientation:
    t = sample_times(traj, cfg.rate_hz)
    truth = traj.sample(t)
    bias = rng.normal(0.0, np.radians(cfg.yaw_bias_sd_deg))
    walk_sd = np.radians(cfg.yaw_random_walk_sd_deg_per_sqrt_s)
    steps = rng.normal(0.0, walk_sd * np.sqrt(np.diff(t, prepend=t[0])))
    noise_sd = np.radians(cfg.yaw_noise_sd_deg)
    yaw = truth["heading_unwrapped_rad"] + bias + np.cumsum(steps) + rng.normal(0.0, noise_sd, t.size)
    accuracy = np.sqrt(np.radians(cfg.yaw_bias_sd_deg) ** 2 + walk_sd ** 2 * t + noise_sd ** 2)
    return _freeze(ImuOrientation(t, wrap_angle(yaw), accuracy, float(bias)))


@dataclass(frozen=True, eq=False)
class GnssFixes:
    """Uncorrected fixes of the antenna: map-frame x/y and WGS84 lon/lat of the same points."""

    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    lon_deg: np.ndarray
    lat_deg: np.ndarray
    fix_quality: np.ndarray         # int8, 1 = autonomous GNSS fix (NMEA GGA quality)
    hdop: np.ndarray
    satellites: np.ndarray          # int16
    offset_xy_m: np.ndarray         # (n, 2) slow offset component of the error (truth)
    antenna_xy_m: np.ndarray        # (n, 2) true antenna position (truth)
    velocity_xy_mps: np.ndarray     # (n, 2) the receiver's (Doppler) velocity, map frame
    antenna_velocity_xy_mps: np.ndarray  # (n, 2) true antenna velocity (truth)


def ou_process(t_s: np.ndarray, sd: float, tau_s: float, rng: np.random.Generator, dims: int = 2) -> np.ndarray:
    """Stationary Ornstein-Uhlenbeck samples (SD `sd`, time constant `tau_s`), exact discretisation."""
    out = np.empty((t_s.size, dims))
    if t_s.size == 0:
        return out
    dt = np.diff(t_s)
    phi = np.exp(-dt / tau_s)
    drive = rng.standard_normal((t_s.size, dims)) * sd
    x = np.empty_like(drive)
    x[0] = drive[0]
    x[1:] = drive[1:] * np.sqrt(1.0 - phi ** 2)[:, None]
    if dt.size == 0 or np.ptp(dt) < 1e-6 * dt.max():   # uniform stamps: one linear filter
        out = lfilter([1.0], [1.0, -phi[0]], x, axis=0) if dt.size else x
    else:
        out[0] = x[0]
        for k in range(1, t_s.size):
            out[k] = phi[k - 1] * out[k - 1] + x[k]
    return out


def antenna_velocity_xy(truth: dict, lever_x_m: float, lever_y_m: float) -> np.ndarray:
    """(n, 2) map-frame velocity of an antenna at (lever_x_m forward, lever_y_m left) on the
    vehicle: the vehicle's, plus the yaw rate's sweep of the lever arm. `truth` as
    Trajectory.sample gives it."""
    c, s = np.cos(truth["heading_rad"]), np.sin(truth["heading_rad"])
    v, w = truth["v_mps"], truth["yaw_rate_rps"]
    arm_x = c * lever_x_m - s * lever_y_m
    arm_y = s * lever_x_m + c * lever_y_m
    return np.column_stack([v * c - w * arm_y, v * s + w * arm_x])


def simulate_gnss(traj: Trajectory, world: World, cfg: GnssConfig, rng: np.random.Generator) -> GnssFixes:
    t = sample_times(traj, cfg.rate_hz)
    truth = traj.sample(t)
    c, s = np.cos(truth["heading_rad"]), np.sin(truth["heading_rad"])
    ant = np.column_stack([truth["x_m"] + c * cfg.antenna_x_m - s * cfg.antenna_y_m,
                           truth["y_m"] + s * cfg.antenna_x_m + c * cfg.antenna_y_m])
    offset = ou_process(t, cfg.offset_sd_m, cfg.offset_correlation_time_s, rng)
    xy = ant + offset + rng.normal(0.0, cfg.noise_sd_m, ant.shape)
    lon, lat = world.frame.to_lonlat(xy[:, 0], xy[:, 1])
    ant_v = antenna_velocity_xy(truth, cfg.antenna_x_m, cfg.antenna_y_m)
    # Its own child stream, so the position errors above stay what they were before velocity existed.
    r_vel = rng.spawn(1)[0]
    vel = (ant_v + ou_process(t, cfg.velocity_bias_sd_mps, cfg.velocity_bias_correlation_time_s, r_vel)
           + r_vel.normal(0.0, cfg.velocity_noise_sd_mps, ant_v.shape))
    n = t.size
    return _freeze(GnssFixes(t, xy[:, 0].copy(), xy[:, 1].copy(), np.atleast_1d(lon).astype(float),
                             np.atleast_1d(lat).astype(float), np.ones(n, np.int8),
                             np.full(n, cfg.hdop), np.full(n, cfg.satellites, np.int16), offset, ant,
                             vel, ant_v))


def camera_poses(traj: Trajectory, t_s: np.ndarray, cam: CameraConfig) -> dict[str, np.ndarray]:
    """Vehicle truth at the frame times plus the camera's map-frame position and optical-axis yaw."""
    truth = traj.sample(t_s)
    c, s = np.cos(truth["heading_rad"]), np.sin(truth["heading_rad"])
    truth["cam_x_m"] = truth["x_m"] + c * cam.mount_x_m - s * cam.mount_y_m
    truth["cam_y_m"] = truth["y_m"] + s * cam.mount_x_m + c * cam.mount_y_m
    truth["cam_yaw_rad"] = truth["heading_unwrapped_rad"] + np.radians(cam.mount_yaw_deg)
    return truth


def simulate_visual_odometry(poses: dict[str, np.ndarray], t_s: np.ndarray, cfg: VisualOdometryConfig,
                             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(measured, true) camera displacement along the direction of travel since the previous frame.

    As the original SIFT+PnP odometry, only the along-travel component is kept; the first frame
    and failed frames are NaN. Noise grows with the displacement and with the angle turned.
    """
    n = t_s.size
    true_fwd = np.full(n, np.nan)
    meas = np.full(n, np.nan)
    if n < 2:
        return meas, true_fwd
    dx, dy = np.diff(poses["cam_x_m"]), np.diff(poses["cam_y_m"])
    th = poses["heading_unwrapped_rad"]
    mid = 0.5 * (th[1:] + th[:-1])
    fwd = dx * np.cos(mid) + dy * np.sin(mid)
    turned = np.abs(np.diff(th))
    yaw_rate = turned / np.maximum(np.diff(t_s), 1e-9)
    sd = np.sqrt((cfg.relative_noise_sd_frac * fwd) ** 2 + cfg.absolute_noise_sd_m ** 2 +
                 (cfg.turn_noise_sd_m_per_rad * turned) ** 2)
    scale = rng.normal(0.0, cfg.scale_error_sd_frac)
    est = fwd * (1.0 + scale) + sd * rng.standard_normal(n - 1)
    p_fail = cfg.failure_prob + cfg.turn_failure_prob * np.minimum(yaw_rate / cfg.turn_full_yaw_rate_rps, 1.0)
    est[rng.random(n - 1) < np.minimum(p_fail, 1.0)] = np.nan
    true_fwd[1:], meas[1:] = fwd, est
    return meas, true_fwd
