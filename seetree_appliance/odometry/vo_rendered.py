"""Visual odometry on a rendered row traversal: its drift against the simulator's truth.

A row traversal of a map's simulated world (`sim.trajectory.row_traversal`) is sampled at the
camera's frame rate (`[camera] fps`), each frame is rendered by the RGB-D renderer
(`sim.render`), and every detector asked for runs `VisualOdometry` over the same frames.

Truth per frame is the camera's displacement since the previous frame projected on the
vehicle's heading at mid-step, as `sim.sensors.simulate_visual_odometry` defines it. The VO
distance is the sum of `odometry.increments.visual_increments`, so failed frames are bridged
with the last good speed exactly as the filter sees them. Drift = |VO − true| / true.

    result = vo_drift_on_traversal(orchard_map, ("orb", "sift"), RenderConfig.from_presets(...))
    for run in result.runs.values():
        print(run.summary_line())
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from seetree_appliance.errors import DataError
from seetree_appliance.odometry.increments import visual_increments
from seetree_appliance.odometry.visual import VisualOdometry, VoStatus
from seetree_appliance.odometry.visual_params import forward_axis_for_yaw
from seetree_appliance.odometry.visual_params import DETECTORS, VisualOdometryParams
from seetree_appliance.orchard.model import OrchardMap
from seetree_appliance.sim.config import CameraConfig, SimConfig
from seetree_appliance.sim.render.config import RenderConfig
from seetree_appliance.sim.render.renderer import CameraPose, Renderer
from seetree_appliance.sim.render.scene import Scene
from seetree_appliance.sim.sensors import camera_poses, sample_times
from seetree_appliance.sim.trajectory import row_traversal
from seetree_appliance.sim.world import World

DRIFT_TARGET_PCT = 2.0          # the target: drift at most 2 % of the distance travelled
RUNNING_DRIFT_FROM_M = 1.0      # the running drift is reported once this much has been travelled


def forward_axis_for_mount(camera: CameraConfig) -> tuple[float, float, float]:
    """The vehicle's forward unit vector in camera coordinates for the sim's [camera] mount."""
    return forward_axis_for_yaw(math.radians(camera.mount_yaw_deg))


@dataclass(frozen=True, eq=False)
class VoDriftRun:
    """One detector over one rendered traversal; arrays have one entry per frame."""

    detector: str
    lighting: str
    t_s: np.ndarray
    true_step_m: np.ndarray         # 0 at frame 0
    vo_step_m: np.ndarray           # VisualOdometry's along-track step, NaN where it failed
    bridged_step_m: np.ndarray      # visual_increments' distance: failures bridged with the last speed
    status: tuple[str, ...]
    inliers: np.ndarray
    elapsed_ms: np.ndarray          # VisualOdometry.step's own time per frame
    running_from_m: float = RUNNING_DRIFT_FROM_M

    @property
    def frames(self) -> int:
        return int(self.t_s.size)

    @property
    def true_cumulative_m(self) -> np.ndarray:
        return np.cumsum(self.true_step_m)

    @property
    def vo_cumulative_m(self) -> np.ndarray:
        return np.cumsum(self.bridged_step_m)

    @property
    def true_distance_m(self) -> float:
        return float(self.true_step_m.sum())

    @property
    def vo_distance_m(self) -> float:
        return float(self.bridged_step_m.sum())

    @property
    def drift_pct(self) -> float:
        true = self.true_distance_m
        return 100.0 * abs(self.vo_distance_m - true) / true if true > 0 else math.nan

    @property
    def running_drift_pct(self) -> np.ndarray:
        """|VO − true| / true of the distance so far, per frame; NaN before `running_from_m`."""
        true, vo = self.true_cumulative_m, self.vo_cumulative_m
        out = np.full(true.size, np.nan)
        ok = true >= self.running_from_m
        out[ok] = 100.0 * np.abs(vo[ok] - true[ok]) / true[ok]
        return out

    @property
    def worst_running_drift_pct(self) -> float:
        running = self.running_drift_pct
        return float(np.nanmax(running)) if np.isfinite(running).any() else math.nan

    @property
    def failures(self) -> int:
        """Frames after the first without a VO step (bridged)."""
        return int(np.count_nonzero(~np.isfinite(self.vo_step_m[1:])))

    @property
    def failure_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for s in self.status[1:]:
            if s != VoStatus.OK.value:
                counts[s] = counts.get(s, 0) + 1
        return counts

    @property
    def step_error_mm(self) -> np.ndarray:
        """VO − true per successful frame (mm)."""
        ok = np.isfinite(self.vo_step_m)
        ok[0] = False
        return 1e3 * (self.vo_step_m[ok] - self.true_step_m[ok])

    def _timed(self) -> np.ndarray:
        return self.elapsed_ms[1:] if self.frames > 1 else self.elapsed_ms  # frame 0 only detects

    @property
    def median_ms(self) -> float:
        return float(np.median(self._timed()))

    @property
    def p90_ms(self) -> float:
        return float(np.percentile(self._timed(), 90))

    @property
    def median_inliers(self) -> float:
        return float(np.median(self.inliers[1:])) if self.frames > 1 else 0.0

    @property
    def min_inliers(self) -> int:
        return int(self.inliers[1:].min()) if self.frames > 1 else 0

    def summary(self) -> dict:
        err = self.step_error_mm
        return {
            "detector": self.detector, "lighting": self.lighting, "frames": self.frames,
            "true_distance_m": round(self.true_distance_m, 4), "vo_distance_m": round(self.vo_distance_m, 4),
            "drift_pct": round(self.drift_pct, 3), "worst_running_drift_pct": round(self.worst_running_drift_pct, 3),
            "running_drift_from_m": self.running_from_m, "target_pct": DRIFT_TARGET_PCT,
            "meets_target": bool(self.drift_pct <= DRIFT_TARGET_PCT),
            "failures": self.failures, "failure_statuses": self.failure_counts,
            "median_inliers": self.median_inliers, "min_inliers": self.min_inliers,
            "median_step_error_mm": round(float(np.median(err)), 3) if err.size else None,
            "median_abs_step_error_mm": round(float(np.median(np.abs(err))), 3) if err.size else None,
            "median_ms": round(self.median_ms, 2), "p90_ms": round(self.p90_ms, 2),
        }

    def summary_line(self) -> str:
        s = self.summary()
        verdict = "meets" if s["meets_target"] else "MISSES"
        return (f"{self.detector:<4} {self.lighting:<8} {self.frames} frames: true {s['true_distance_m']:.3f} m, "
                f"VO {s['vo_distance_m']:.3f} m, drift {s['drift_pct']:.2f} % (worst running "
                f"{s['worst_running_drift_pct']:.2f} % after {self.running_from_m:g} m; {verdict} the "
                f"{DRIFT_TARGET_PCT:g} % target), failures {s['failures']}/{self.frames - 1}, inliers median "
                f"{s['median_inliers']:.0f} min {s['min_inliers']}, VO median {s['median_ms']:.1f} ms/frame "
                f"p90 {s['p90_ms']:.1f} ms")


@dataclass(frozen=True, eq=False)
class VoDriftResult:
    """The traversal and each detector's run over its frames."""

    alley: int
    direction: int
    seed: int
    fps: float
    start_m: float                  # along the traversal, where the first frame was taken
    traversal_length_m: float
    render_median_ms: float
    runs: dict[str, VoDriftRun] = field(default_factory=dict)

    def summary(self) -> dict:
        return {"alley": self.alley, "direction": self.direction, "seed": self.seed, "fps": self.fps,
                "start_m": round(self.start_m, 3), "traversal_length_m": round(self.traversal_length_m, 3),
                "render_median_ms": round(self.render_median_ms, 2),
                "runs": {name: run.summary() for name, run in self.runs.items()}}


def true_along_track_steps(poses: dict[str, np.ndarray]) -> np.ndarray:
    """Camera displacement per frame on the vehicle's mid-step heading (0 at frame 0), as
    `sim.sensors.simulate_visual_odometry` defines the truth."""
    n = poses["cam_x_m"].size
    out = np.zeros(n)
    if n > 1:
        th = poses["heading_unwrapped_rad"]
        mid = 0.5 * (th[1:] + th[:-1])
        out[1:] = np.diff(poses["cam_x_m"]) * np.cos(mid) + np.diff(poses["cam_y_m"]) * np.sin(mid)
    return out


def vo_drift_on_traversal(orchard_map: OrchardMap, detectors: Sequence[str] = ("orb",),
                          render_config: RenderConfig | None = None, sim_config: SimConfig | None = None,
                          alley: int | None = None, direction: int = 1, seed: int = 0,
                          max_frames: int | None = None, distance_m: float | None = None, start_m: float = 0.0,
                          vo_params: dict[str, VisualOdometryParams] | None = None,
                          progress: Callable[[int, int], None] | None = None) -> VoDriftResult:
    """Render a row traversal at the camera frame rate and run VO with each detector on it.

    alley: World numbering (None: the middle interior alley); direction +1 / −1 along the block.
    The frames are those from `start_m` along the traversal, at most `max_frames` of them and
    at most `distance_m` of travel (None: to the end of the row). vo_params: per detector
    (default: `VisualOdometryParams(detector=...)` with the forward axis of the sim's camera
    mount). progress: called with (frames done, frames in all) after each frame."""
    render_config = render_config or RenderConfig()
    sim_config = sim_config or SimConfig.default()
    detectors = tuple(dict.fromkeys(detectors))
    if not detectors:
        raise DataError("no detector given; use orb, sift or both")
    for d in detectors:
        if d not in DETECTORS:
            raise DataError(f"unknown detector {d!r}; use one of {', '.join(DETECTORS)} or both")
    if direction not in (1, -1):
        raise DataError(f"--direction must be 1 or -1 (got {direction})")
    if max_frames is not None and max_frames < 2:
        raise DataError(f"--frames must be >= 2: VO needs a previous frame (got {max_frames})")
    if distance_m is not None and not distance_m > 0:
        raise DataError(f"--distance-m must be > 0 (got {distance_m})")
    if not (math.isfinite(start_m) and start_m >= 0):
        raise DataError(f"--start-m must be >= 0 (got {start_m})")
    r_world, r_scene, r_traj = np.random.default_rng(seed).spawn(3)
    try:
        world = World.from_map(orchard_map, sim_config, r_world)
    except ValueError as exc:
        raise DataError(f"cannot simulate this map: {exc}") from None
    if alley is None:
        alleys = world.interior_alleys or tuple(range(world.n_alleys))
        alley = alleys[len(alleys) // 2]
    if not 0 <= alley < world.n_alleys:
        raise DataError(f"--alley {alley} does not exist: this map has alleys 0..{world.n_alleys - 1}")
    traj = row_traversal(world, alley, direction, r_traj)
    if start_m >= traj.length_m:
        raise DataError(f"--start-m {start_m:g} is past the end of the traversal ({traj.length_m:.1f} m)")

    cam = sim_config.camera
    t_all = sample_times(traj, cam.fps)
    d_all = np.interp(t_all, traj.t_s, traj.cumulative_distance_m)
    keep = d_all >= start_m - 1e-9
    if not keep.any():
        raise DataError(f"--start-m {start_m:g} leaves no frame before the end of the traversal "
                        f"({traj.length_m:.1f} m)")
    if distance_m is not None:
        keep &= d_all <= d_all[keep][0] + distance_m + 1e-9
    t_s = t_all[keep]
    if max_frames is not None:
        t_s = t_s[:max_frames]
    if t_s.size < 2:
        raise DataError("fewer than 2 frames in that stretch; give a longer --distance-m or more --frames")
    poses = camera_poses(traj, t_s, cam)
    true_step = true_along_track_steps(poses)

    axis = forward_axis_for_mount(cam)
    params = {d: (vo_params or {}).get(d) or VisualOdometryParams(detector=d, forward_axis_in_camera=axis)
              for d in detectors}
    vos = {d: VisualOdometry(render_config.intrinsics, params[d]) for d in detectors}
    renderer = Renderer(Scene.from_world(world, r_scene), render_config)
    steps: dict[str, list] = {d: [] for d in detectors}
    render_ms = []
    for k in range(t_s.size):
        pose = CameraPose(float(poses["cam_x_m"][k]), float(poses["cam_y_m"][k]), float(poses["cam_yaw_rad"][k]))
        t0 = time.perf_counter()
        frame = renderer.render(pose, frame_seed=seed * 1_000_003 + k)
        render_ms.append((time.perf_counter() - t0) * 1e3)
        rgb = cv2.cvtColor(frame.bgr, cv2.COLOR_BGR2RGB)    # the renderer gives BGR, VO takes RGB
        for d in detectors:
            steps[d].append(vos[d].step(rgb, frame.depth_mm))
        if progress:
            progress(k + 1, t_s.size)

    zeros = np.zeros(t_s.size)
    runs = {}
    for d in detectors:
        vo_step = np.array([s.along_track_m for s in steps[d]], float)
        bridged = visual_increments(t_s, vo_step, t_s, zeros).distance_m
        runs[d] = VoDriftRun(
            d, render_config.lighting.name, t_s, true_step, vo_step, np.asarray(bridged, float),
            tuple(s.status.value for s in steps[d]), np.array([s.inliers for s in steps[d]], int),
            np.array([s.elapsed_ms for s in steps[d]], float))
    for run in runs.values():
        for arr in vars(run).values():
            if isinstance(arr, np.ndarray):
                arr.setflags(write=False)
    return VoDriftResult(alley, direction, seed, cam.fps, float(d_all[keep][0]), traj.length_m,
                         float(np.median(render_ms)), runs)


def plot_vo_drift(result: VoDriftResult, path, title: str = "") -> None:
    """PNG: cumulative VO and true distance (top) and the running drift in % (bottom)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, constrained_layout=True)
    first = next(iter(result.runs.values()))
    top.plot(first.true_cumulative_m, first.true_cumulative_m, color="k", lw=1.2, label="true")
    for name, run in result.runs.items():
        true = run.true_cumulative_m
        top.plot(true, run.vo_cumulative_m, lw=1.0, label=f"VO {name} ({run.drift_pct:.2f} %)")
        bottom.plot(true, run.running_drift_pct, lw=1.0, label=f"{name}")
    bottom.axhline(DRIFT_TARGET_PCT, color="r", ls="--", lw=0.8, label=f"{DRIFT_TARGET_PCT:g} % target")
    top.set_ylabel("distance (m)")
    top.legend(loc="upper left")
    bottom.set_xlabel("true distance travelled (m)")
    bottom.set_ylabel("running drift (%)")
    bottom.set_ylim(bottom=0)
    bottom.legend(loc="upper right")
    top.set_title(title or f"VO on a rendered row traversal: alley {result.alley}, direction {result.direction:+d}\n"
                  f"{first.lighting}, {first.frames} frames at {result.fps:g} fps", fontsize=10)
    try:
        fig.savefig(path, dpi=80)
    except OSError as exc:
        raise DataError(f"--plot {path}: cannot write it ({exc.strerror})") from None
    finally:
        plt.close(fig)


__all__ = ["DRIFT_TARGET_PCT", "VoDriftResult", "VoDriftRun", "forward_axis_for_mount", "plot_vo_drift",
           "true_along_track_steps", "vo_drift_on_traversal"]
