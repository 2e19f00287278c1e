"""A simulated mapping drive, written offline as a real recording (faster than real time).

    summary = write_mapping_drive(true_map, "out/mapping_rec", MappingDriveSpec(fps=2.0))

The vehicle drives every alley of a true map (or the ones asked) once in each direction:
the camera faces right, so each row is seen from both of its alleys. Alleys follow one
another with headland turns (a pass across the block, a loop turn, the pass back), joined
into one continuous trajectory as `trajectory.serpentine_drive` joins its pieces.

Along it:
- RGB-D frames from the renderer (sim/render) at `fps`, at the camera's true pose;
- an RTK receiver (GGA quality 4, about 1.3 cm: a slowly wandering 8 mm error plus 1 cm of
  white noise) on a mast antenna `antenna_xyz_m` from the vehicle origin, its epochs written
  as the simulated ZED-F9P writes them (`gnss_device.epochs_from_run` and `epoch_sentences`)
  and read back by the appliance's NMEA driver (`sensors.gnss_nmea.EpochMerger`);
- BNO085-like orientation (the simulator's [imu] noise: a constant yaw offset, a random walk
  and white noise) and wheel odometry ([wheel]) at their rates.

The world is the true map itself (no mapping error: [world] mapping_error_sd_m is set to 0), so
a map built from the recording can be scored against the map file. The recording's metadata
holds an appliance config describing the simulated vehicle ([camera] lever arm, [gnss]
antenna), as the appliance records the config it ran with. Samples are stamped with drive time
(receipt_s) on the Recorder's injected clock, and the writer is flushed after every frame, so
nothing is dropped however slow the renderer is.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from seetree_appliance.errors import DataError
from seetree_appliance.fileio import file_sha256
from seetree_appliance.orchard.model import OrchardMap
from seetree_appliance.sim.config import GnssConfig, SimConfig
from seetree_appliance.sim.trajectory import Trajectory, headland_turn, join_pieces, row_traversal
from seetree_appliance.sim.world import World

LIGHTINGS = ("sun", "shade", "overcast", "mixed")
START_WALL_NS = 1_781_517_600_000_000_000  # 2026-06-15 10:00 UTC, the simulated receiver's start


@dataclass(frozen=True)
class MappingDriveSpec:
    alleys: tuple[int, ...] | None = None  # None: every alley of the block, each both ways
    legs: tuple[tuple[int, int], ...] | None = None  # or exactly these (alley, direction +1/-1), in order
    speed_mps: float = 1.0  # mapping speed in the rows
    turn_speed_mps: float = 0.5
    fps: float = 2.0
    lighting: str = "sun"  # or "mixed": sun, shade, overcast cycled per alley
    preset: str = "848x480"
    camera_height_m: float = 0.6
    antenna_xyz_m: tuple[float, float, float] = (-0.6, 0.0, 2.0)  # on a mast behind the vehicle origin
    rtk_noise_sd_m: float = 0.01
    rtk_offset_sd_m: float = 0.008
    rtk_offset_time_s: float = 60.0
    gnss_rate_hz: float = 10.0
    seed: int = 0
    model_path: str = "models/trunks.onnx"  # written into the recorded config's [perception] model

    def check(self) -> None:
        for name, lo, hi in (("speed_mps", 0.1, 5.0), ("turn_speed_mps", 0.1, 5.0), ("fps", 0.2, 30.0),
                             ("camera_height_m", 0.2, 2.0), ("gnss_rate_hz", 1.0, 20.0)):
            value = getattr(self, name)
            if not lo <= value <= hi:
                raise DataError(f"mapping drive: --{name.replace('_', '-')} must be within {lo:g}..{hi:g} "
                                f"(got {value:g})")
        if self.lighting not in LIGHTINGS:
            raise DataError(f"mapping drive: --lighting must be one of {', '.join(LIGHTINGS)} (got {self.lighting!r})")


@dataclass(frozen=True)
class DriveSummary:
    out_dir: str
    legs: tuple[tuple[int, int], ...]  # (alley, direction)
    duration_s: float
    length_m: float
    frames: int
    gnss_fixes: int
    imu_samples: int
    wheel_samples: int
    bytes_written: int
    wall_s: float
    render_ms_median: float


def drive_legs(world: World, alleys: tuple[int, ...] | None,
               legs: tuple[tuple[int, int], ...] | None = None) -> list[tuple[int, int]]:
    """(alley, direction) in driving order: across the block with alternating directions, then back,
    each alley the other way, so that every alley is driven both ways (or `legs` as given)."""
    if legs is not None:
        bad = [f"{a}{'+' if d > 0 else '-'}" for a, d in legs if not 0 <= a < world.n_alleys or d not in (1, -1)]
        if bad or not legs:
            raise DataError(f"mapping drive: --legs must be alleys 0..{world.n_alleys - 1} each with + or - "
                            f"(got {', '.join(bad) or 'none'})")
        same = [k for k in range(1, len(legs)) if legs[k][1] == legs[k - 1][1]]
        if same:
            raise DataError(f"mapping drive: --legs: leg {same[0] + 1} drives the same way as the one before it; a "
                            "headland turn reverses the direction, so consecutive legs alternate + and -")
        return list(legs)
    chosen = list(range(world.n_alleys)) if alleys is None else list(alleys)
    bad = [a for a in chosen if not 0 <= a < world.n_alleys]
    if bad or not chosen or len(set(chosen)) != len(chosen):
        raise DataError(f"mapping drive: --alleys must be distinct alley numbers 0..{world.n_alleys - 1} of this "
                        f"map (got {','.join(map(str, chosen)) or 'none'})")
    there = [(a, 1 if i % 2 == 0 else -1) for i, a in enumerate(chosen)]
    back = [(a, -d) for a, d in reversed(there)]
    return there + back


def route_trajectory(world: World, legs: list[tuple[int, int]], rng: np.random.Generator, config) -> Trajectory:
    """One continuous trajectory over the legs, with a headland turn between consecutive legs."""
    clear = world.config.world.headland_clearance_m
    if len(legs) == 1:
        return row_traversal(world, legs[0][0], legs[0][1], rng, config=config)
    lead_out_m = 2.0
    pieces: list[Trajectory] = []
    for k, ((a, da), (b, _)) in enumerate(zip(legs[:-1], legs[1:])):
        al, bl = world.alleys[a], world.alleys[b]
        length_a = al.end_u_m - al.start_u_m
        lead_in = length_a + clear if k == 0 else length_a - lead_out_m
        last = k == len(legs) - 2
        lead_out = (bl.end_u_m - bl.start_u_m + clear) if last else lead_out_m
        pieces.append(headland_turn(world, a, b, rng, lead_in_m=lead_in, lead_out_m=lead_out, end=da, config=config))
    label = "mapping drive " + ", ".join(f"{a}{'+' if d > 0 else '-'}" for a, d in legs)
    return join_pieces(world, pieces, from_alley=legs[0][0], to_alley=legs[-1][0], label=label)


def drive_config(true_sim: SimConfig, spec: MappingDriveSpec) -> SimConfig:
    """The simulator's config for the drive: the truth is the map, RTK on a mast, mapping speed."""
    ax, ay, _ = spec.antenna_xyz_m
    gnss = GnssConfig(rate_hz=spec.gnss_rate_hz, offset_sd_m=spec.rtk_offset_sd_m,
                      offset_correlation_time_s=spec.rtk_offset_time_s, noise_sd_m=spec.rtk_noise_sd_m,
                      antenna_x_m=ax, antenna_y_m=ay, hdop=0.6, satellites=24)
    return replace(true_sim, world=replace(true_sim.world, mapping_error_sd_m=0.0),
                   trajectory=replace(true_sim.trajectory, speed_mps=spec.speed_mps,
                                      turn_speed_mps=spec.turn_speed_mps),
                   camera=replace(true_sim.camera, fps=spec.fps), gnss=gnss)


def vehicle_config_toml(cfg: SimConfig, spec: MappingDriveSpec) -> str:
    """The appliance config the simulated vehicle 'ran with': its geometry, recorded beside the data."""
    cam = cfg.camera
    ax, ay, az = spec.antenna_xyz_m
    return "\n".join([
        "# The simulated vehicle of `seetree sim mapping-drive` (its geometry as simulated).",
        "[camera]", 'source = "sim"', f"lever_arm_x_m = {cam.mount_x_m!r}", f"lever_arm_y_m = {cam.mount_y_m!r}",
        f"lever_arm_z_m = {spec.camera_height_m!r}", f"yaw_deg = {cam.mount_yaw_deg!r}",
        "[gnss]", 'source = "sim"', f"antenna_x_m = {float(ax)!r}", f"antenna_y_m = {float(ay)!r}",
        f"antenna_z_m = {float(az)!r}", f"rate_hz = {spec.gnss_rate_hz!r}",
        "[imu]", 'source = "sim"', "[wheel]", 'source = "sim"',
        "[perception]", f"model = {spec.model_path!r}".replace("'", '"'), 'providers = "cpu"', ""])


def _gnss_fixes(run, start_wall_ns: int):
    """The run's fixes as the appliance's NMEA driver reads the simulated receiver's RTK epochs."""
    import datetime as dt

    from seetree_appliance.sensors.gnss_nmea import EpochMerger
    from seetree_appliance.sim.gnss_device import epoch_sentences, epochs_from_run, nmea_sentence

    start = dt.datetime.fromtimestamp(start_wall_ns / 1e9, tz=dt.timezone.utc)
    _, epochs = epochs_from_run(run, start_utc=start)
    merger = EpochMerger()
    out = []
    for e in epochs:
        e = replace(e, fix_quality=4)  # RTK fixed: the simulated corrections are always in
        t = e.run_t_ms / 1000.0
        for body in epoch_sentences(e, kinds=("RMC", "VTG", "GGA", "GST")).values():
            out += merger.feed(nmea_sentence(body), t, now_mono=t)
        idle = merger.poll_idle(t + 1.0)
        if idle is not None:
            out.append(idle)
    return out


def _orientations(imu):
    from seetree_appliance.sensors.samples import Orientation
    from seetree_appliance.sim.bno085_device import accuracy_status, quaternion_from_euler

    out = []
    for t, yaw, acc in zip(imu.t_s, imu.yaw_rad, imu.accuracy_rad):
        out.append(Orientation(float(t), float(t), quaternion_from_euler(float(yaw), 0.0, 0.0), float(yaw),
                               float(yaw), float(acc), accuracy_status(float(acc))))
    return out


def write_mapping_drive(true_map: OrchardMap, out_dir: str | Path, spec: MappingDriveSpec | None = None,
                        sim_config: SimConfig | None = None, map_path: str | None = None,
                        progress: Callable[[int, int], None] | None = None) -> DriveSummary:
    """Simulate the drive and record it into `out_dir` (which must be empty or new)."""
    from seetree_appliance.runtime.recorder import Recorder, RecordingSettings
    from seetree_appliance.sensors.samples import RgbdFrame, WheelOdometry
    from seetree_appliance.sim.render import CameraPose, RenderConfig, Renderer, Scene
    from seetree_appliance.sim.run import simulate_run
    from seetree_appliance.sim.sensors import camera_poses

    spec = spec or MappingDriveSpec()
    spec.check()
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DataError(f"mapping drive: --out {out} exists and is not an empty directory; a recording directory "
                        "holds one drive, so give a new one.")
    started = time.monotonic()
    cfg = drive_config(sim_config or SimConfig.default(), spec)
    r_world, r_scene, r_traj, r_run = np.random.default_rng([spec.seed, 41]).spawn(4)
    world = World.from_map(true_map, cfg, r_world)
    legs = drive_legs(world, spec.alleys, spec.legs)
    traj = route_trajectory(world, legs, r_traj, cfg.trajectory)
    run = simulate_run(world, traj, cfg, r_run)
    frame_t = np.asarray(run.frames.t_s, float)
    poses = camera_poses(traj, frame_t, cfg.camera)
    scene = Scene.from_world(world, r_scene)
    lightings = ("sun", "shade", "overcast") if spec.lighting == "mixed" else (spec.lighting,)
    renderers = {name: Renderer(scene, RenderConfig.from_presets(spec.preset, name, cfg.camera,
                                                                 camera_height_m=spec.camera_height_m))
                 for name in lightings}
    intr = next(iter(renderers.values())).config.intrinsics
    alley_at_frame = np.asarray(traj.alley)[np.clip(np.searchsorted(traj.t_s, frame_t), 0, len(traj.t_s) - 1)]

    fixes = _gnss_fixes(run, START_WALL_NS)
    imu = _orientations(run.imu)
    w = run.wheel
    wheel = [WheelOdometry(float(t), float(t), float(v), float(r)) for t, v, r in zip(w.t_s, w.v_mps, w.yaw_rate_rps)]
    samples = sorted(fixes + imu + wheel, key=lambda s: s.receipt_s)
    now_ns = [0]
    meta = {"config_toml": vehicle_config_toml(cfg, spec), "config_path": "<simulated mapping drive>",
            "simulation": "seetree sim mapping-drive", "sim_seed": str(spec.seed), "sim_legs": traj.label,
            "sim_spec": repr(dataclasses.asdict(spec))}
    if map_path:
        meta.update(map_path=str(map_path), map_sha256=file_sha256(map_path))
    settings = RecordingSettings(directory=str(out), segment_s=300.0, segment_mb=2048.0, max_total_mb=1.0e8,
                                 min_free_mb=256.0, frame_queue=64, foxglove_views=True)
    recorder = Recorder(out, settings, clock_ns=lambda: now_ns[0], wall_ns=lambda: START_WALL_NS + now_ns[0],
                        metadata=meta).start()
    render_ms: list[float] = []
    try:
        if not recorder.wait_ready(10.0) or recorder.state != "recording":
            raise DataError(f"mapping drive: cannot record into {out}: {recorder.stats()['message']}")
        s = 0
        for k, t in enumerate(frame_t):
            while s < len(samples) and samples[s].receipt_s <= t:
                now_ns[0] = int(round(samples[s].receipt_s * 1e9))
                recorder.record(samples[s])
                s += 1
            lighting = lightings[int(max(alley_at_frame[k], 0)) % len(lightings)]
            t0 = time.perf_counter()
            frame = renderers[lighting].render(CameraPose(float(poses["cam_x_m"][k]), float(poses["cam_y_m"][k]),
                                                          float(poses["cam_yaw_rad"][k])),
                                               frame_seed=(spec.seed * 1_000_003 + k) & 0x7FFFFFFF)
            render_ms.append((time.perf_counter() - t0) * 1e3)
            now_ns[0] = int(round(t * 1e9))
            recorder.record(RgbdFrame(float(t), float(t), k + 1, np.ascontiguousarray(frame.bgr[..., ::-1]),
                                      frame.depth_mm, 0.001, intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px))
            _flush(recorder, out)
            if progress:
                progress(k + 1, len(frame_t))
        for sample in samples[s:]:
            now_ns[0] = int(round(sample.receipt_s * 1e9))
            recorder.record(sample)
        _flush(recorder, out)
    finally:
        recorder.close(timeout_s=60.0)
    stats = recorder.stats()
    if stats["drops"]:
        raise DataError(f"mapping drive: the recorder dropped {stats['drops']} samples ({stats['dropped']}); "
                        f"the recording in {out} is incomplete.")
    return DriveSummary(str(out), tuple(legs), float(traj.duration_s), float(traj.length_m), len(frame_t),
                        len(fixes), len(imu), len(wheel), int(stats["bytes_written"]), time.monotonic() - started,
                        float(np.median(render_ms)) if render_ms else float("nan"))


def _flush(recorder, out: Path) -> None:
    if not recorder.flush(timeout_s=120.0):
        raise DataError(f"mapping drive: the recorder could not write to {out} "
                        f"({recorder.stats()['message']}); free space or pick another --out.")
