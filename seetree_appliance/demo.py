"""`seetree demo`: one simulated drive through an orchard, localized live by the particle filter.

The drive is the last `row_lead_m` of one alley, a headland turn and `next_row_m` into the
adjacent alley (one `headland_turn` trajectory with long straight legs, so every sensor
stream is continuous). The filter starts knowing only a 900 m2 area containing the vehicle
(or 100 m2 around the first GNSS fix), with the heading within +/-5 degrees of the row
direction either way, and then, per camera frame, applies the odometry increment and weighs
the trunk detections (and the IMU heading), as the evaluation's trials do.

No threads, no devices: the simulated streams are replayed in order, as fast as possible or
paced to a multiple of real time. Lines go to an injected `emit` callable; the summary is a
plain dict (what `--json` writes).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from seetree_appliance.errors import SeeTreeError
from seetree_appliance.evaluation.rundata import RunData
from seetree_appliance.evaluation.simulated import rundata_from_sim
from seetree_appliance.evaluation.trials import SUCCESS_RADIUS_M, USES_IMU
from seetree_appliance.localization.filter import Estimate, ParticleFilter
from seetree_appliance.localization.params import FilterParams, StartArea
from seetree_appliance.odometry.increments import ODOMETRY_SOURCES
from seetree_appliance.orchard.model import OrchardMap
from seetree_appliance.sim.config import SimConfig
from seetree_appliance.sim.run import simulate_run
from seetree_appliance.sim.trajectory import Trajectory, demo_drive
from seetree_appliance.sim.world import HEADLAND, World

START_AREAS_M2 = (900, 100)
LARGE_AREA_SIDE_M = 30.0  # 900 m2, containing the start (not centred on it)
SMALL_AREA_SIDE_M = 10.0  # 100 m2, centred on the first GNSS fix
HEADING_RANGE_RAD = math.radians(10.0)  # +/-5 degrees about the row direction, both ways


@dataclass(frozen=True)
class DemoOptions:
    """Everything the demo needs to know; `validate()` turns bad values into SeeTreeError."""

    map_path: str = "maps/demo_orchard.geojson"
    odometry: str = "wheel_imu"
    start_area_m2: int = 900
    seed: int = 0
    sim_config_path: str | None = None
    speedup: float | None = None  # None: as fast as possible; X: X times real time
    max_frames: int | None = None  # stop after this many camera frames
    print_interval_s: float = 0.5  # drive time between live lines
    row_lead_m: float = 40.0  # drive along the first alley before the headland turn
    next_row_m: float = 25.0  # drive into the next alley after the turn

    def validate(self) -> None:
        if self.odometry not in ODOMETRY_SOURCES:
            raise SeeTreeError(f"--odometry: unknown source {self.odometry!r}; choose one of "
                               f"{', '.join(ODOMETRY_SOURCES)}")
        if self.start_area_m2 not in START_AREAS_M2:
            raise SeeTreeError(f"--start-area: {self.start_area_m2} m2 is not a protocol start area; "
                               f"choose 900 (30 m x 30 m containing the start) or 100 (10 m x 10 m "
                               f"around the first GNSS fix)")
        if self.speedup is not None and not (math.isfinite(self.speedup) and self.speedup > 0):
            raise SeeTreeError(f"--speedup must be a positive number (got {self.speedup})")
        if self.max_frames is not None and self.max_frames < 2:
            raise SeeTreeError(f"--max-frames must be >= 2 (got {self.max_frames})")
        if not self.print_interval_s > 0:
            raise SeeTreeError(f"--print-interval must be > 0 s (got {self.print_interval_s})")
        for name in ("row_lead_m", "next_row_m"):
            if not getattr(self, name) >= 1.0:
                raise SeeTreeError(f"{name} must be >= 1 m (got {getattr(self, name)})")


# -- the drive --------------------------------------------------------------------------------

def start_area(world: World, run: RunData, area_m2: int, rng: np.random.Generator) -> StartArea:
    """The protocol's start areas at the first frame: rotated with the rows, headings within
    +/-5 degrees of the row direction, from either end of the row."""
    h = world.block_heading_rad
    if math.cos(float(run.truth_heading_rad[0]) - h) < 0:
        h += math.pi
    c, s = math.cos(h), math.sin(h)
    if area_m2 == 900:
        side = LARGE_AREA_SIDE_M
        off = rng.uniform(-0.5, 0.5, 2) * (side - 2.0)  # contains the start, not centred on it
        centre = run.truth_xy_m[0] - np.array([c * off[0] - s * off[1], s * off[0] + c * off[1]])
    else:
        if run.gnss_xy_m is None:
            raise SeeTreeError("--start-area 100 needs a GNSS fix; this drive has none")
        side = SMALL_AREA_SIDE_M
        centre = run.gnss_xy_m[0]
    return StartArea(float(centre[0]), float(centre[1]), side, side, h, h, HEADING_RANGE_RAD, True)


# -- one localized frame ----------------------------------------------------------------------

@dataclass(frozen=True)
class FrameReport:
    """The live line: the filter's estimate at one camera frame against the truth."""

    frame: int
    t_s: float
    estimate: Estimate
    truth_xy_m: tuple[float, float]
    truth_tree_id: int | None
    truth_alley: int
    error_m: float


HEADER = (f"{'t_s':>7} {'particles':>9} {'conv':>4} {'x_m':>8} {'y_m':>8} {'hdg_deg':>7} {'row':>4} "
          f"{'tree':>7} {'along_m':>7} {'err_m':>6}  truth")


def format_line(r: FrameReport) -> str:
    e = r.estimate
    where = "headland" if r.truth_alley == HEADLAND else f"alley {r.truth_alley}"
    truth_tree = "-" if r.truth_tree_id is None else str(r.truth_tree_id)
    along = "-" if e.along_row_m is None else f"{e.along_row_m:7.1f}"
    return (f"{r.t_s:7.1f} {e.n_particles:9d} {'yes' if e.converged else 'no':>4} {e.x_m:8.2f} {e.y_m:8.2f} "
            f"{math.degrees(e.heading_rad):7.1f} {e.row if e.row is not None else '-':>4} "
            f"{e.tree_id if e.tree_id is not None else '-':>7} {along:>7} {r.error_m:6.2f}  "
            f"tree {truth_tree}, {where}")


def _beside_tree(pf: ParticleFilter, x: float, y: float, heading: float) -> int:
    """Id of the mapped object nearest the point beside the vehicle (as the estimate does)."""
    p = pf.params
    c, s = math.cos(heading), math.sin(heading)
    bx = x + c * p.beside_offset_x_m - s * p.beside_offset_y_m
    by = y + s * p.beside_offset_x_m + c * p.beside_offset_y_m
    k = int(pf.grid.query(np.array([bx]), np.array([by]))[0])
    return pf.map.objects[k].id


# -- the run ----------------------------------------------------------------------------------

def _load(opts: DemoOptions) -> tuple[OrchardMap, SimConfig]:
    from seetree_appliance.orchard.importers import load_any
    from seetree_appliance.sim.config import load_sim_config

    orchard_map = load_any(opts.map_path)
    sim_config = load_sim_config(opts.sim_config_path) if opts.sim_config_path else SimConfig.default()
    return orchard_map, sim_config


def simulate_demo_drive(orchard_map: OrchardMap, sim_config: SimConfig, opts: DemoOptions,
                        rng: np.random.Generator) -> tuple[World, Trajectory, RunData]:
    r_world, r_drive, r_sim = rng.spawn(3)
    try:
        world = World.from_map(orchard_map, sim_config, r_world)
        traj = demo_drive(world, r_drive, opts.row_lead_m, opts.next_row_m)
    except ValueError as exc:
        raise SeeTreeError(f"map {opts.map_path}: cannot lay a drive through it ({exc})") from None
    sim = simulate_run(world, traj, sim_config, r_sim)
    run = rundata_from_sim(sim, traj.label)
    return world, traj, run


def run_demo(opts: DemoOptions, emit: Callable[[str], None] = print,
             clock: Callable[[], float] = time.monotonic,
             sleep: Callable[[float], None] = time.sleep) -> dict:
    """Simulate the drive, localize it frame by frame, emit live lines and return the summary."""
    opts.validate()
    wall0 = clock()
    orchard_map, sim_config = _load(opts)
    root = np.random.default_rng([opts.seed, 11])
    r_drive, r_area, r_filter = root.spawn(3)
    world, traj, run = simulate_demo_drive(orchard_map, sim_config, opts, r_drive)
    wall_sim = clock()
    pf = ParticleFilter(orchard_map, FilterParams.for_odometry(opts.odometry), r_filter)
    area = start_area(world, run, opts.start_area_m2, r_area)
    pf.initialize(area)
    n_start = pf.n_particles
    wall_setup = clock()

    n_frames = len(run) if opts.max_frames is None else min(len(run), opts.max_frames)
    frame_t = run.frame_t_s
    truth_alley = world.alley_at(run.truth_xy_m)
    emit(f"map {opts.map_path} ({len(orchard_map)} objects), drive: {traj.label}")
    emit(f"  {run.truth_distance_m[n_frames - 1]:.1f} m in {frame_t[n_frames - 1] - frame_t[0]:.1f} s, "
         f"{n_frames} camera frames; odometry {opts.odometry}; seed {opts.seed}")
    emit(f"  start area {opts.start_area_m2} m2 ({area.width_m:.0f} m x {area.height_m:.0f} m at "
         f"{area.centre_x_m:.1f}, {area.centre_y_m:.1f}), headings +/-5 deg about the row, both ways: "
         f"{n_start} particles")
    emit(HEADER)

    inc = run.increments[opts.odometry]
    use_imu = USES_IMU[opts.odometry] and run.imu_heading_rad is not None
    converged = False
    conv_frame: int | None = None
    errors_after: list[float] = []
    next_print = frame_t[0]
    report: FrameReport | None = None
    for k in range(n_frames):
        if k > 0:
            pf.predict(inc.distance_m[k], inc.dheading_rad[k], frame_t[k] - frame_t[k - 1],
                       noise_scale=float(inc.noise_scale[k]))
            obs_xy, obs_w, obs_post = run.observations(k)
            # With negative evidence an empty frame is information too (a gap, a headland).
            if len(obs_xy) or pf.params.trunk.negative_evidence:
                converged = pf.update(obs_xy, obs_w, obs_post, run.imu_heading_rad[k] if use_imu else None)
            if converged and conv_frame is None:
                conv_frame = k
        last = k == n_frames - 1
        due = frame_t[k] >= next_print - 1e-9
        if conv_frame is None and not (due or last):
            continue  # the estimate of a spread cloud costs a histogram pass; only when shown
        report = _frame_report(pf, run, k, truth_alley)
        if conv_frame is not None:
            errors_after.append(report.error_m)
        if due or last or k == conv_frame:
            if opts.speedup:
                lag = wall_setup + (frame_t[k] - frame_t[0]) / opts.speedup - clock()
                if lag > 0:
                    sleep(lag)
            emit(format_line(report) + ("  <- converged" if k == conv_frame else ""))
            while next_print <= frame_t[k] + 1e-9:
                next_print += opts.print_interval_s
    wall_end = clock()
    assert report is not None
    summary = _summary(opts, traj, run, n_frames, conv_frame, report, errors_after, n_start,
                       wall0, wall_sim, wall_setup, wall_end)
    for line in summary_lines(summary):
        emit(line)
    return summary


def _frame_report(pf: ParticleFilter, run: RunData, k: int, truth_alley: np.ndarray) -> FrameReport:
    est = pf.estimate()
    tx, ty = float(run.truth_xy_m[k, 0]), float(run.truth_xy_m[k, 1])
    tree = _beside_tree(pf, tx, ty, float(run.truth_heading_rad[k])) if len(pf.map) else None
    return FrameReport(k, float(run.frame_t_s[k] - run.frame_t_s[0]), est, (tx, ty), tree,
                       int(truth_alley[k]), math.hypot(est.x_m - tx, est.y_m - ty))


def _summary(opts, traj, run, n_frames, conv_frame, final: FrameReport, errors_after, n_start,
             wall0, wall_sim, wall_setup, wall_end) -> dict:
    t, d = run.frame_t_s, run.truth_distance_m
    err = np.array(errors_after, float)
    e = final.estimate
    return {
        "map": opts.map_path, "drive": traj.label, "odometry": opts.odometry,
        "start_area_m2": opts.start_area_m2, "seed": opts.seed, "sim_config": opts.sim_config_path,
        "frames": n_frames, "drive_time_s": round(float(t[n_frames - 1] - t[0]), 3),
        "drive_distance_m": round(float(d[n_frames - 1] - d[0]), 3),
        "converged": conv_frame is not None,
        "convergence_frame": conv_frame,
        "convergence_time_s": None if conv_frame is None else round(float(t[conv_frame] - t[0]), 3),
        "convergence_distance_m": None if conv_frame is None else round(float(d[conv_frame] - d[0]), 3),
        "final_converged": bool(e.converged),
        "final_error_m": round(final.error_m, 4),
        "final_row": e.row, "final_tree_id": e.tree_id, "final_truth_tree_id": final.truth_tree_id,
        "mean_error_after_convergence_m": round(float(err.mean()), 4) if len(err) else None,
        "max_error_after_convergence_m": round(float(err.max()), 4) if len(err) else None,
        "within_radius_after_convergence_frac": round(float(np.mean(err < SUCCESS_RADIUS_M)), 4)
        if len(err) else None,
        "success_radius_m": SUCCESS_RADIUS_M,
        "particles_start": n_start, "particles_end": e.n_particles,
        "wall_time_s": round(wall_end - wall0, 3),
        "filter_time_s": round(wall_end - wall_setup, 3),
        "setup_time_s": round(wall_setup - wall0, 3),
        "speedup": opts.speedup,
    }


def summary_lines(s: dict) -> list[str]:
    lines = ["", "summary",
             f"  drive        {s['drive_distance_m']:.1f} m in {s['drive_time_s']:.1f} s ({s['frames']} frames), "
             f"odometry {s['odometry']}, start area {s['start_area_m2']} m2"]
    if s["converged"]:
        lines.append(f"  converged    after {s['convergence_time_s']:.1f} s and {s['convergence_distance_m']:.1f} m "
                     f"of driving (frame {s['convergence_frame']})")
        lines.append(f"  after it     mean error {s['mean_error_after_convergence_m']:.2f} m, max "
                     f"{s['max_error_after_convergence_m']:.2f} m, "
                     f"{100 * s['within_radius_after_convergence_frac']:.1f}% of frames within "
                     f"{s['success_radius_m']} m")
    else:
        lines.append("  converged    never (the filter did not converge in this drive)")
    tree = s["final_tree_id"]
    lines.append(f"  final error  {s['final_error_m']:.2f} m ({'converged' if s['final_converged'] else 'not converged'}), "
                 f"beside tree {tree if tree is not None else '-'} of row {s['final_row']} "
                 f"(truth: tree {s['final_truth_tree_id']})")
    lines.append(f"  particles    {s['particles_start']} at the start, {s['particles_end']} at the end")
    pace = "as fast as possible" if not s["speedup"] else f"paced at {s['speedup']:g}x real time"
    lines.append(f"  wall time    {s['wall_time_s']:.1f} s ({s['setup_time_s']:.1f} s setup, "
                 f"{s['filter_time_s']:.1f} s filtering, {pace})")
    return lines
