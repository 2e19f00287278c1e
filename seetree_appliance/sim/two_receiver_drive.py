"""A simulated drive with two GNSS receivers, written offline as a real recording (docs/gnss-drift.md).

    samples, truth = simulate_samples(orchard_map, TwoReceiverDrive(runs=12, seed=1))
    # gnss_drift/simulated.py records them (`seetree gnss-drift --simulate OUT`), and
    # `seetree gnss-drift --recording OUT` measures the uncorrected receiver's drift

The vehicle drives `runs` full-row traversals of the map's block (sim/trajectory.py
`standard_traversals`, alternating directions), with `gap_s` between them in which nothing is
recorded (the headland turn with the recorder paused: the runs of the paper's study were
separate recordings). It carries:

- an RTK receiver (`rtk_receiver`, GGA quality 4) at `rtk_antenna_xy_m`, with white noise of
  `rtk_noise_sd_m` per axis;
- the appliance's uncorrected receiver (`uncorrected_receiver`, quality 1) at
  `uncorrected_antenna_xy_m`, whose error is the simulator's GNSS model (sim/config.py
  [gnss]: a mean-reverting random-walk offset of `offset_sd_m`, time constant
  `offset_correlation_time_s`, plus white noise `noise_sd_m`) plus a linear drift of
  `drift_rate_m_per_min` towards `drift_direction_deg` (counter-clockwise from map east),
  starting from zero at each run's start, so that the offset has a known drift rate;
- the IMU (sim/config.py [imu]: per-run bias, random walk, white noise) at `imu_rate_hz`.

The uncorrected receiver also reports speed and course: its antenna's true velocity plus the
simulator's velocity error ([gnss] `velocity_bias_sd_mps` over `velocity_bias_correlation_time_s`,
one process through the whole drive, plus white `velocity_noise_sd_mps`), from a stream of its
own, so the positions are what they were before velocity existed. The linear drift is a
position error only: it does not enter the velocity.

Lever arms are in the vehicle frame (x forward, y left of the vehicle reference point).
No camera frames are rendered. The samples are the drivers' sample types (sensors/samples.py)
stamped on a simulated receipt clock; the truth dict holds the uncorrected receiver's true
offset and the true heading at each of its fixes, the runs' spans and the drift settings.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from seetree_appliance.errors import DataError
from seetree_appliance.orchard.model import OrchardMap
from seetree_appliance.sensors.samples import GnssFix, Orientation
from seetree_appliance.sim.config import SimConfig
from seetree_appliance.odometry.increments import speed_course_from_velocity
from seetree_appliance.sim.sensors import antenna_velocity_xy, ou_process, simulate_imu
from seetree_appliance.sim.trajectory import Trajectory, standard_traversals
from seetree_appliance.sim.world import World

START_UNIX_NS = 1_695_211_200 * 1_000_000_000  # 2023-09-20 12:00 UTC: the season of the original's drives
START_DATE_UTC = "2023-09-20"
RECEIPT_T0_S = 1000.0  # the simulated monotonic clock at the drive's start
GNSS_LATENCY_S = 0.06  # receipt minus fix time, both receivers (a common latency cancels in the offset)


@dataclass(frozen=True)
class TwoReceiverDrive:
    """What to simulate. Rates are m/min as a person reads them; the JSON also has m/s."""

    runs: int = 12
    seed: int = 0
    gap_s: float = 20.0
    max_run_s: float | None = None  # cut each traversal after this long (short test drives)
    drift_rate_m_per_min: float = 0.2
    drift_direction_deg: float = 30.0
    walk_sd_m: float | None = None  # None: the sim config's [gnss] offset_sd_m
    walk_tau_s: float | None = None  # None: [gnss] offset_correlation_time_s
    rtk_noise_sd_m: float = 0.015
    rtk_receiver: str = "rtk"
    uncorrected_receiver: str = "gnss"
    rtk_antenna_xy_m: tuple[float, float] = (-0.30, 0.0)  # on a mast behind the reference point
    uncorrected_antenna_xy_m: tuple[float, float] = (0.20, -0.15)
    rtk_phase_s: float = 0.037  # the RTK receiver's fixes fall between the other's (not in step)
    imu_rate_hz: float = 20.0  # the heading only has to be interpolated; 100 Hz would quintuple the file
    map_path: str = ""

    def check(self) -> TwoReceiverDrive:
        """DataError naming the option (`seetree gnss-drift --simulate`) of a value that cannot be."""
        if self.runs < 1:
            raise DataError(f"--runs must be at least 1 (got {self.runs})")
        positive = {"gap_s": ("--run-gap-s", False), "rtk_noise_sd_m": ("--rtk-noise-sd-m", False),
                    "imu_rate_hz": ("--imu-rate-hz", True), "walk_sd_m": ("--walk-sd-m", False),
                    "walk_tau_s": ("--walk-tau-s", True)}
        for name, (opt, strict) in positive.items():
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and (v > 0 if strict else v >= 0)):
                raise DataError(f"{opt} ({name}) must be a finite number {'>' if strict else '>='} 0 (got {v})")
        if self.max_run_s is not None and not self.max_run_s > 5.0:
            raise DataError(f"--max-run-s (max_run_s) must be above 5 s (got {self.max_run_s})")
        if not math.isfinite(self.drift_rate_m_per_min) or not math.isfinite(self.drift_direction_deg):
            raise DataError(f"--drift-rate-m-per-min and --drift-direction-deg must be finite numbers (got "
                            f"{self.drift_rate_m_per_min} and {self.drift_direction_deg})")
        if not self.rtk_receiver or not self.uncorrected_receiver or self.rtk_receiver == self.uncorrected_receiver:
            raise DataError(f"--corrected and --uncorrected need two different, non-empty receiver names (got "
                            f"{self.rtk_receiver!r} and {self.uncorrected_receiver!r})")
        return self

    @property
    def drift_velocity_mps(self) -> tuple[float, float]:
        r = self.drift_rate_m_per_min / 60.0
        a = math.radians(self.drift_direction_deg)
        return (r * math.cos(a), r * math.sin(a))


def _grid(start_s: float, end_s: float, rate_hz: float, phase_s: float = 0.0) -> np.ndarray:
    """The drive clock's ticks of a `rate_hz` stream (phase `phase_s`) within [start_s, end_s]."""
    k0 = math.ceil((start_s - phase_s) * rate_hz - 1e-9)
    k1 = math.floor((end_s - phase_s) * rate_hz + 1e-9)
    return phase_s + np.arange(k0, k1 + 1) / rate_hz


def _antenna(truth: dict, lever_xy: tuple[float, float]) -> np.ndarray:
    c, s = np.cos(truth["heading_rad"]), np.sin(truth["heading_rad"])
    lx, ly = lever_xy
    return np.column_stack([truth["x_m"] + c * lx - s * ly, truth["y_m"] + s * lx + c * ly])


def _cut(traj: Trajectory, max_s: float | None) -> Trajectory:
    if max_s is None or traj.duration_s <= max_s:
        return traj
    keep = traj.t_s <= max_s
    arrays = {f.name: getattr(traj, f.name)[keep].copy() for f in dataclasses.fields(traj)
              if isinstance(getattr(traj, f.name), np.ndarray)}
    for a in arrays.values():
        a.setflags(write=False)
    return dataclasses.replace(traj, **arrays)


def _seconds_of_day(t_drive_s: np.ndarray) -> np.ndarray:
    start_sod = (START_UNIX_NS // 1_000_000_000) % 86400
    return (start_sod + t_drive_s) % 86400.0


def simulate_samples(orchard_map: OrchardMap, drive: TwoReceiverDrive, sim_config: SimConfig | None = None):
    """(samples in receipt order, truth dict). Pure: everything comes from `drive.seed`."""
    drive.check()
    cfg = sim_config or SimConfig.default()
    rng = np.random.default_rng(drive.seed)
    # a seventh child for the velocity: the first six (and so the positions) are unchanged by it
    r_world, r_traj, r_imu, r_walk, r_noise, r_rtk, r_velocity = rng.spawn(7)
    world = World.from_map(orchard_map, cfg, r_world)
    try:
        trajs = standard_traversals(world, drive.runs, r_traj)
    except ValueError as exc:
        raise DataError(f"map {drive.map_path or orchard_map.name}: {exc}; ask for fewer --runs") from None
    trajs = [_cut(t, drive.max_run_s) for t in trajs]
    imu_cfg = dataclasses.replace(cfg.imu, rate_hz=drive.imu_rate_hz)
    gcfg = cfg.gnss
    walk_sd = gcfg.offset_sd_m if drive.walk_sd_m is None else drive.walk_sd_m
    walk_tau = gcfg.offset_correlation_time_s if drive.walk_tau_s is None else drive.walk_tau_s

    starts, t = [], 0.0
    for traj in trajs:
        starts.append(t)
        t += traj.duration_s + drive.gap_s
    # the uncorrected receiver's stamps over the whole drive first: the random walk is one process
    # that runs on through the gaps (the receiver stays on); the linear drift starts again from
    # the walk's value at each run's start (the paper's runs were separate outings), so that the
    # offset stays the size a real one has
    tu_runs = [_grid(s, s + tr.duration_s, gcfg.rate_hz) for s, tr in zip(starts, trajs)]
    t_all = np.concatenate(tu_runs)
    walk = ou_process(t_all, walk_sd, walk_tau, r_walk) if walk_sd > 0 else np.zeros((t_all.size, 2))
    since_start = t_all - np.concatenate([np.full(x.size, s) for x, s in zip(tu_runs, starts)])
    offset_all = walk + since_start[:, None] * np.array(drive.drift_velocity_mps)[None, :]
    velocity_error_all = (ou_process(t_all, gcfg.velocity_bias_sd_mps, gcfg.velocity_bias_correlation_time_s,
                                     r_velocity)
                          + r_velocity.normal(0.0, gcfg.velocity_noise_sd_mps, (t_all.size, 2)))
    convergence_rad = None

    samples: list = []
    truth_t, truth_xy, truth_heading, runs = [], [], [], []
    for k, (s0, traj, tu_k) in enumerate(zip(starts, trajs, tu_runs)):
        imu = simulate_imu(traj, imu_cfg, r_imu)
        for tk, yaw, acc in zip(imu.t_s, imu.yaw_rad, imu.accuracy_rad):
            yaw = float(yaw)
            samples.append(Orientation(RECEIPT_T0_S + s0 + float(tk), s0 + float(tk),
                                       (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)), yaw, yaw, float(acc), 3))
        # uncorrected receiver
        tr = traj.sample(tu_k - s0)
        offset = offset_all[np.searchsorted(t_all, tu_k)]
        xy = _antenna(tr, drive.uncorrected_antenna_xy_m) + offset + r_noise.normal(0.0, gcfg.noise_sd_m, offset.shape)
        velocity = (antenna_velocity_xy(tr, *drive.uncorrected_antenna_xy_m)
                    + velocity_error_all[np.searchsorted(t_all, tu_k)])
        if convergence_rad is None:
            lon0, lat0 = orchard_map.frame.to_lonlat(xy[0, 0], xy[0, 1])
            convergence_rad = orchard_map.frame.grid_convergence_rad(float(lon0), float(lat0))
        samples += _fixes(orchard_map, tu_k, xy, 1, int(gcfg.satellites), float(gcfg.hdop), None,
                          drive.uncorrected_receiver, velocity, convergence_rad)
        # RTK receiver
        tc_k = _grid(s0, s0 + traj.duration_s, gcfg.rate_hz, drive.rtk_phase_s)
        trc = traj.sample(tc_k - s0)
        xyc = _antenna(trc, drive.rtk_antenna_xy_m) + r_rtk.normal(0.0, drive.rtk_noise_sd_m, (tc_k.size, 2))
        samples += _fixes(orchard_map, tc_k, xyc, 4, 24, 0.5, drive.rtk_noise_sd_m, drive.rtk_receiver)
        # truth at every uncorrected fix
        truth_t.append(tu_k)
        truth_xy.append(offset)
        truth_heading.append(tr["heading_rad"])
        runs.append({"run": k + 1, "label": traj.label, "alley": traj.from_alley, "direction": traj.direction,
                     "start_s": RECEIPT_T0_S + s0 + GNSS_LATENCY_S,
                     "end_s": RECEIPT_T0_S + s0 + traj.duration_s + GNSS_LATENCY_S,
                     "duration_s": round(traj.duration_s, 3)})
    samples.sort(key=lambda x: x.receipt_s)
    tt_all = np.concatenate(truth_t)
    truth = {
        "what": "simulated two-receiver drive (seetree gnss-drift --simulate): the uncorrected receiver's true "
                "offset (its reading minus its antenna's true position, without the white noise) and the true "
                "heading at each of its fixes, by the fix's receipt time",
        "seed": drive.seed,
        "drift_rate_m_per_min": drive.drift_rate_m_per_min,
        "drift_rate_mps": drive.drift_rate_m_per_min / 60.0,
        "drift_direction_deg": drive.drift_direction_deg,
        "drift_velocity_map_mps": list(drive.drift_velocity_mps),
        "walk_sd_m": walk_sd, "walk_tau_s": walk_tau, "noise_sd_m": gcfg.noise_sd_m,
        "velocity_noise_sd_mps": gcfg.velocity_noise_sd_mps, "velocity_bias_sd_mps": gcfg.velocity_bias_sd_mps,
        "velocity_bias_correlation_time_s": gcfg.velocity_bias_correlation_time_s,
        "rtk_noise_sd_m": drive.rtk_noise_sd_m,
        "receivers": {"corrected": drive.rtk_receiver, "uncorrected": drive.uncorrected_receiver},
        "antennas_xy_m": {drive.rtk_receiver: list(drive.rtk_antenna_xy_m),
                          drive.uncorrected_receiver: list(drive.uncorrected_antenna_xy_m)},
        "imu_yaw_bias_sd_deg": cfg.imu.yaw_bias_sd_deg,
        "map_path": drive.map_path,
        "runs": runs,
        "t_s": [round(float(x), 6) for x in RECEIPT_T0_S + tt_all + GNSS_LATENCY_S],
        "offset_x_m": [round(float(x), 6) for x in np.concatenate(truth_xy)[:, 0]],
        "offset_y_m": [round(float(x), 6) for x in np.concatenate(truth_xy)[:, 1]],
        "heading_rad": [round(float(x), 6) for x in np.concatenate(truth_heading)],
    }
    return samples, truth


def _fixes(orchard_map: OrchardMap, t_s: np.ndarray, xy: np.ndarray, quality: int, satellites: int, hdop: float,
           sd_m: float | None, receiver: str, velocity_xy_mps: np.ndarray | None = None,
           convergence_rad: float = 0.0) -> list[GnssFix]:
    lon, lat = orchard_map.frame.to_lonlat(xy[:, 0], xy[:, 1])
    sod = _seconds_of_day(t_s)
    n = len(t_s)
    speed, course = [None] * n, [None] * n
    if velocity_xy_mps is not None:  # as RMC reports them: speed over ground, course clockwise from true north
        sog, cog = speed_course_from_velocity(velocity_xy_mps[:, 0], velocity_xy_mps[:, 1], convergence_rad)
        speed = [round(float(v), 4) for v in sog]
        course = [round(float(c), 2) for c in cog]
    return [GnssFix(RECEIPT_T0_S + float(t) + GNSS_LATENCY_S, round(float(d), 3), float(la), float(lo), None,
                    quality, satellites, hdop, sp, co, sd_m, sd_m, START_DATE_UTC, receiver)
            for t, d, la, lo, sp, co in zip(t_s, sod, np.atleast_1d(lat), np.atleast_1d(lon), speed, course)]
