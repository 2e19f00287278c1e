"""A worked example: one RGB-D frame through the trunk-width pipeline, then a short localization.

    .venv/bin/python examples/width_pipeline.py --out out/examples

What it does, step by step (each step is one function below; the notebook
width_pipeline.ipynb calls the same functions and shows the pictures inline):

1. `simulate_drive`: the demo orchard's simulated world (true trunk positions and widths,
   which differ from the map's by the mapping error) and one drive along a row, with every
   sensor stream the simulator produces (wheel, IMU, GNSS, camera observations) and the truth.
2. `render_frame`: one RGB-D frame of that drive, as the simulated D435 sees it (colour, depth
   aligned to colour, and the true width and image column of every trunk in view).
3. `measure`: the ONNX segmenter (models/trunks.onnx) finds the trunks and posts; the width
   pipeline's ten operations turn its masks and the depth into positions and widths.
4. `operation_pictures`: one picture per operation (the tuning page's pictures, with its
   explanations), saved as PNGs.
5. `compare_widths`: the measured widths against the simulated truth.
6. `localize`: the particle filter over the first seconds of the same drive, with wheel + IMU
   odometry, from a 10 m x 10 m start area around the first GNSS fix; the estimate converging
   and its final error against the truth, and a picture of the particles.

Everything comes from the package's public functions; this file only strings them together.
The localization uses the simulator's observation-level trunk detections, not the pipeline's:
rendering and segmenting every frame of a drive costs 50-80 ms a frame (`seetree eval
--observations rendered` does that, over many minutes).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]  # examples/ sits at the repository root
DEFAULT_MAP = REPO / "maps" / "demo_orchard.geojson"
DEFAULT_MODEL = REPO / "models" / "trunks.onnx"
ODOMETRY = "wheel_imu"  # wheel distance + IMU heading change; the IMU heading also weighs particles
START_AREA_M2 = 100  # the protocol's small start area: 10 m x 10 m around the first GNSS fix


# -- 1. the simulated orchard and one drive ---------------------------------------------------

@dataclass(frozen=True)
class Drive:
    """The simulated world behind the map, one drive through it, and its sensor streams."""

    orchard_map: object  # orchard.model.OrchardMap: what the filter knows
    world: object  # sim.world.World: the truth (positions = map + mapping error, true widths)
    sim_config: object  # sim.config.SimConfig: the simulator's true noise
    sim: object  # sim.run.SimRun: truth trajectory, wheel, IMU, GNSS, camera observations
    run: object  # evaluation.rundata.RunData: per camera frame, what the filter consumes
    seed: int


def simulate_drive(map_path: str | Path = DEFAULT_MAP, seed: int = 0, alley: int | None = None) -> Drive:
    """One row traversal of the map's simulated world (a whole alley, headland to headland)."""
    from seetree_appliance.errors import SeeTreeError
    from seetree_appliance.evaluation.simulated import rundata_from_sim
    from seetree_appliance.orchard.importers import load_any
    from seetree_appliance.sim import SimConfig, World
    from seetree_appliance.sim.run import simulate_run
    from seetree_appliance.sim.trajectory import row_traversal

    orchard_map = load_any(str(map_path))  # a bad map file is a MapError naming the feature and field
    sim_config = SimConfig.default()
    # One generator per part, spawned from the seed: changing one part leaves the others' draws alone.
    r_world, r_drive, r_sensors = np.random.default_rng([seed, 9]).spawn(3)
    try:
        world = World.from_map(orchard_map, sim_config, r_world)
        interior = list(world.interior_alleys) or [0]  # an interior alley has trees on both sides
        if alley is None:
            alley = interior[len(interior) // 2]
        traj = row_traversal(world, alley, +1, r_drive)
    except ValueError as exc:  # as `seetree demo` says it: the map has no alley to drive
        raise SeeTreeError(f"map {map_path}: cannot lay a drive through it ({exc})") from None
    sim = simulate_run(world, traj, sim_config, r_sensors)
    return Drive(orchard_map, world, sim_config, sim, rundata_from_sim(sim, traj.label), seed)


# -- 2. one RGB-D frame of the drive ----------------------------------------------------------

@dataclass(frozen=True)
class Frame:
    """A rendered frame: RGB (the segmenter's channel order), depth in mm, and the truth."""

    k: int  # camera frame index in the drive
    t_s: float  # drive time of the frame
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) uint16, aligned to colour, 0 = no data
    rendered: object  # sim.render.RenderedFrame: instance ids and InstanceTruth per trunk/post
    intrinsics: object  # perception.width.Intrinsics of the rendered stream


def _renderer(drive: Drive, lighting: str):
    from seetree_appliance.sim.render import RenderConfig, Renderer, Scene

    # The scene (per-trunk lean, bark colour, canopy) is drawn once from its own generator.
    scene = Scene.from_world(drive.world, np.random.default_rng([drive.seed, 10]))
    return Renderer(scene, RenderConfig.from_presets("848x480", lighting, drive.sim_config.camera))


def render_frame(drive: Drive, from_s: float = 30.0, lighting: str = "sun") -> Frame:
    """The first frame at or after `from_s` s of the drive with a trunk nearer than 2 m near the
    image centre (as the original's ground-truth images each hold one measured trunk)."""
    from seetree_appliance.errors import DataError
    from seetree_appliance.sim.render import CameraPose
    from seetree_appliance.sim.render.dataset import pick_target
    from seetree_appliance.sim.sensors import camera_poses

    renderer = _renderer(drive, lighting)
    intr = renderer.config.intrinsics
    t = np.asarray(drive.sim.frames.t_s, float)
    # Where the camera is at each frame: the vehicle's true pose plus the camera's lever arm.
    poses = camera_poses(drive.sim.truth, t, drive.sim_config.camera)
    first = int(np.searchsorted(t - t[0], from_s))
    for k in range(first, len(t), 5):  # every half second: the view changes little in between
        pose = CameraPose(float(poses["cam_x_m"][k]), float(poses["cam_y_m"][k]), float(poses["cam_yaw_rad"][k]))
        rendered = renderer.render(pose, frame_seed=k)  # the seed draws the depth noise and holes
        target = pick_target(rendered, intr.width_px)
        if target is not None and abs(target.x_position_px - intr.cx_px) < intr.width_px / 4:
            rgb = np.ascontiguousarray(rendered.bgr[..., ::-1])  # the renderer writes OpenCV's BGR
            return Frame(k, float(t[k] - t[0]), rgb, rendered.depth_mm, rendered, intr)
    raise DataError(f"--frame-s {from_s:g}: no frame from there to the end of the {t[-1] - t[0]:.0f}-s drive "
                    f"({drive.run.name}) has a trunk nearer than 2 m near the image centre; choose an earlier time")


# -- 3. the segmenter and the ten operations --------------------------------------------------

def load_segmenter(model_path: str | Path = DEFAULT_MODEL):
    """The ONNX segmenter on the CPU (a missing or broken file is a ModelError saying what to do)."""
    from seetree_appliance.perception import Segmenter, SegmenterConfig

    return Segmenter(str(model_path), SegmenterConfig(providers=("cpu",)))


def measure(frame: Frame, segmenter):
    """Segment the frame and run the width pipeline with its default settings.

    Returns (detections, FrameResult, segmenter seconds). The pipeline is given the stream's
    intrinsics, as the appliance gives it the camera's."""
    from seetree_appliance.perception.width import WidthPipelineParams, run_frame

    t0 = time.perf_counter()
    detections = segmenter.segment(frame.rgb, source=f"frame {frame.k}")
    seg_s = time.perf_counter() - t0
    result = run_frame(frame.rgb, frame.depth_mm, detections, WidthPipelineParams(intrinsics=frame.intrinsics))
    return detections, result, seg_s


# -- 4. one picture per operation ---------------------------------------------------------------

@dataclass(frozen=True)
class Picture:
    name: str  # the operation (perception.width.OPERATION_NAMES)
    title: str  # "1. Segmentation", ...
    explanation: str  # what the operation does and what the picture shows (the tuning page's text)
    image: np.ndarray  # RGB uint8, the frame's size
    summary: str  # "in -> out instances, ms, removals with their reasons"


def operation_pictures(result, frame: Frame) -> list[Picture]:
    """The tuning page's pictures (perception/width/visualize.py) with its explanations."""
    from seetree_appliance.perception.width.visualize import OPERATION_TEXT, step_summary, visualize_all

    images = visualize_all(result, frame.rgb, frame.depth_mm)
    return [Picture(step.name, OPERATION_TEXT[step.name].title, OPERATION_TEXT[step.name].explanation,
                    images[step.name], step_summary(step.stats)) for step in result.steps]


def save_pictures(pictures: list[Picture], frame: Frame, out_dir: Path) -> list[Path]:
    """The frame, its colourised depth and one PNG per operation (01_segmentation.png, ...)."""
    import cv2

    from seetree_appliance.perception.width.visualize import depth_colour

    depth_rgb = depth_colour(frame.depth_mm, frame.intrinsics.depth_scale_m_per_unit)  # near red, far blue
    images = [("frame_rgb", frame.rgb), ("frame_depth", depth_rgb)]
    images += [(f"{i:02d}_{p.name}", p.image) for i, p in enumerate(pictures, 1)]
    paths = []
    for name, rgb in images:
        path = out_dir / f"{name}.png"
        if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {path}")
        paths.append(path)
    return paths


# -- 5. measured widths against the truth -----------------------------------------------------

@dataclass(frozen=True)
class WidthRow:
    """One trunk or post nearer than 2 m in the frame, and what the pipeline measured for it."""

    class_name: str  # tree or post (the renderer's truth)
    object_id: int  # the map's id
    truth_x_px: float  # image column of the trunk axis at the reference row (continuous convention)
    truth_depth_m: float
    truth_width_m: float
    measured_x_px: float | None  # None: no kept measurement within 50 px
    measured_width_m: float | None

    @property
    def error_mm(self) -> float | None:
        return None if self.measured_width_m is None else 1000 * (self.measured_width_m - self.truth_width_m)


def compare_widths(result, frame: Frame, orchard_map) -> list[WidthRow]:
    """Pair each near truth trunk with the kept measurement nearest in image x, as `seetree
    width-analysis` scores a data set (perception/analysis.py)."""
    from seetree_appliance.perception.analysis import MAX_GT_DEPTH_M, GroundTruth, match
    from seetree_appliance.sim.render.dataset import continuous_x_px

    near = sorted((i for i in frame.rendered.instances if i.depth_m < MAX_GT_DEPTH_M), key=lambda i: i.x_position_px)
    gt = GroundTruth(tuple(i.width_m for i in near), tuple(continuous_x_px(i.x_position_px) for i in near),
                     tuple(i.depth_m for i in near))
    widths, xs = match(gt, [t.x_px for t in result.trunks], [t.width_m for t in result.trunks])
    return [WidthRow(i.class_name, orchard_map.objects[i.object_index].id, x, i.depth_m, i.width_m, mx, mw)
            for i, x, mw, mx in zip(near, gt.x_px, widths, xs)]


def width_table(rows: list[WidthRow]) -> str:
    header = (f"{'class':5} {'map id':>7} {'x_px':>6} {'depth_m':>7} {'truth_mm':>8} {'measured_mm':>11} "
              f"{'error_mm':>8}")
    lines = [header]
    for r in rows:
        measured = "missed" if r.measured_width_m is None else f"{1000 * r.measured_width_m:.1f}"
        error = "-" if r.error_mm is None else f"{r.error_mm:+.1f}"
        lines.append(f"{r.class_name:5} {r.object_id:7d} {r.truth_x_px:6.1f} {r.truth_depth_m:7.2f} "
                     f"{1000 * r.truth_width_m:8.1f} {measured:>11} {error:>8}")
    return "\n".join(lines)


# -- 6. a short localization --------------------------------------------------------------------

@dataclass(frozen=True)
class Localization:
    t_s: np.ndarray  # (K,) drive time of each frame
    estimate_xy_m: np.ndarray  # (K, 2) the filter's estimate after each frame
    truth_xy_m: np.ndarray  # (K, 2)
    error_m: np.ndarray  # (K,) estimate - truth distance
    spread_m: np.ndarray  # (K,) weighted SD of all particles' positions (x and y combined)
    n_particles: np.ndarray  # (K,)
    converged: np.ndarray  # (K,) bool: the filter's convergence test on that frame
    start_area: object  # localization.params.StartArea
    particles_start: np.ndarray  # (n, 2) a sample of the particles after the first frame
    particles_end: np.ndarray  # (n, 2) ... after the last frame
    convergence_s: float | None  # first frame the filter called converged (None: never)
    final_error_m: float
    n_particles_start: int


def localize(drive: Drive, seconds: float = 45.0, seed: int = 0) -> Localization:
    """Run the filter over the drive's first `seconds` s (evaluation/trials.run_trial, without
    stopping at convergence), keeping the estimate of every frame."""
    from seetree_appliance.demo import start_area
    from seetree_appliance.evaluation.trials import run_trial
    from seetree_appliance.localization.filter import ParticleFilter
    from seetree_appliance.localization.params import FilterParams

    run = drive.run
    r_area, r_filter = np.random.default_rng([seed, 12]).spawn(2)
    # 10 m x 10 m around the first (uncorrected) GNSS fix, headings within +/-5 degrees of the
    # row, either way along it: the protocol's small start area.
    area = start_area(drive.world, run, START_AREA_M2, r_area)
    pf = ParticleFilter(drive.orchard_map, FilterParams.for_odometry(ODOMETRY), r_filter)
    end = min(len(run), int(np.searchsorted(run.frame_t_s - run.frame_t_s[0], seconds)) + 1)
    rows: list[tuple] = []
    samples: list[np.ndarray] = []

    def keep(k, f) -> None:  # called by run_trial after each frame's predict + update
        e = f.estimate()  # read-only: looking never changes the filter's run
        w = f.weights()
        # The cloud's spread: weighted SD of all particles about their mean, x and y combined.
        # (Estimate.sd_* is the spread of the cluster the estimate comes from, not of the cloud.)
        sd_m = math.sqrt(np.dot(w, (f.x - np.dot(w, f.x)) ** 2) + np.dot(w, (f.y - np.dot(w, f.y)) ** 2))
        rows.append((run.frame_t_s[k] - run.frame_t_s[0], e.x_m, e.y_m, sd_m, e.n_particles, e.converged))
        if k == 1:  # the start area's cloud, one frame in (run_trial initializes the filter itself)
            samples.append(f.particle_sample(3000, np.random.default_rng(0))[:, :2])

    result = run_trial(pf, run, ODOMETRY, area, 0, "in_row", stop_when_converged=False, end_frame=end, snapshot=keep)
    t, ex, ey, spread, n, conv = (np.array(c) for c in zip(*rows))
    truth = run.truth_xy_m[1:end]
    est = np.column_stack([ex, ey])
    err = np.hypot(*(est - truth).T)
    hit = np.flatnonzero(conv)
    return Localization(t, est, truth, err, spread, n.astype(int), conv.astype(bool), area, samples[0],
                        pf.particle_sample(3000, np.random.default_rng(1))[:, :2],
                        float(t[hit[0]]) if len(hit) else None, float(result.error_m), result.n_particles_start)


def localization_lines(loc: Localization, every_s: float = 5.0) -> list[str]:
    """The estimate every `every_s` s of drive time, and at convergence."""
    lines = [f"{'t_s':>6} {'particles':>9} {'conv':>4} {'x_m':>9} {'y_m':>9} {'spread_m':>8} {'error_m':>7}"]
    next_t = 0.0
    conv_k = int(np.argmax(loc.converged)) if loc.converged.any() else -1
    for k in range(len(loc.t_s)):
        if loc.t_s[k] + 1e-9 < next_t and k != conv_k and k != len(loc.t_s) - 1:
            continue
        lines.append(f"{loc.t_s[k]:6.1f} {loc.n_particles[k]:9d} {'yes' if loc.converged[k] else 'no':>4} "
                     f"{loc.estimate_xy_m[k, 0]:9.2f} {loc.estimate_xy_m[k, 1]:9.2f} {loc.spread_m[k]:8.2f} "
                     f"{loc.error_m[k]:7.2f}" + ("  <- converged" if k == conv_k else ""))
        while next_t <= loc.t_s[k] + 1e-9:
            next_t += every_s
    return lines


def plot_localization(loc: Localization, orchard_map):
    """Left: map, start area, particles one frame in and at the end, truth and estimate tracks.
    Right: error and particle spread against drive time. A bare matplotlib Figure (no pyplot
    state), so the script saves it and the notebook displays it."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon

    fig = Figure(figsize=(12, 5.2))
    ax, ax2 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.2, 1]})
    a = loc.start_area
    c, s = math.cos(a.rotation_rad), math.sin(a.rotation_rad)
    corners = [(a.centre_x_m + c * u - s * v, a.centre_y_m + s * u + c * v)
               for u, v in ((-a.width_m / 2, -a.height_m / 2), (a.width_m / 2, -a.height_m / 2),
                            (a.width_m / 2, a.height_m / 2), (-a.width_m / 2, a.height_m / 2))]
    pts = np.vstack([loc.truth_xy_m, np.array(corners)])
    lo, hi = pts.min(axis=0) - 2.0, pts.max(axis=0) + 2.0
    xy, post = orchard_map.xy_m, orchard_map.is_post
    inside = np.all((xy >= lo) & (xy <= hi), axis=1)
    ax.scatter(xy[inside & ~post, 0], xy[inside & ~post, 1], s=12, c="#009E73", label="mapped tree")
    ax.scatter(xy[inside & post, 0], xy[inside & post, 1], s=18, c="#E69F00", marker="s", label="mapped post")
    ax.add_patch(Polygon(corners, closed=True, fill=False, ls="--", ec="0.3", label="start area (100 m²)"))
    ax.scatter(*loc.particles_start.T, s=1, c="0.55", alpha=0.5, label=f"particles at {loc.t_s[0]:.1f} s")
    ax.plot(*loc.truth_xy_m.T, "r-", lw=1.5, label="true path")
    if loc.converged.any():
        after = slice(int(np.argmax(loc.converged)), None)
        ax.plot(*loc.estimate_xy_m[after].T, "k--", lw=1, label="estimate after convergence")
    ax.scatter(*loc.particles_end.T, s=4, c="#0072B2", label=f"particles at {loc.t_s[-1]:.0f} s")
    ax.plot(*loc.truth_xy_m[-1], "r+", ms=14, mew=2, label=f"truth at {loc.t_s[-1]:.0f} s")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("map x (m)")
    ax.set_ylabel("map y (m)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, markerscale=2)
    ax.set_title(f"{ODOMETRY} odometry", fontsize=10)
    ax2.plot(loc.t_s, loc.error_m, "r-", label="estimate - truth (m)")
    ax2.plot(loc.t_s, loc.spread_m, "b-", lw=1, label="particle spread, SD (m)")
    if loc.convergence_s is not None:
        ax2.axvline(loc.convergence_s, color="k", ls=":", label=f"converged at {loc.convergence_s:.1f} s")
    ax2.set_yscale("log")
    ax2.set_xlabel("drive time (s)")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    ax2.set_title(f"final error {loc.final_error_m:.2f} m", fontsize=10)
    fig.tight_layout()
    return fig


# -- the script ---------------------------------------------------------------------------------

def _out_dir(path: str | None) -> Path:
    """The output folder, created; an OSError when it cannot be written."""
    out = Path(path) if path else Path(tempfile.mkdtemp(prefix="seetree_example_"))
    out.mkdir(parents=True, exist_ok=True)
    probe = out / ".write_test"
    probe.write_bytes(b"")
    probe.unlink()
    return out


def main(argv: list[str] | None = None) -> int:
    from seetree_appliance.errors import SeeTreeError

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", help="folder for the PNGs (default: a new temporary folder)")
    p.add_argument("--map", default=str(DEFAULT_MAP), help="orchard map (default: the demo orchard)")
    p.add_argument("--model", default=str(DEFAULT_MODEL), help="ONNX segmenter (default: models/trunks.onnx)")
    p.add_argument("--seed", type=int, default=0, help="simulator and filter seed (default: 0)")
    p.add_argument("--frame-s", type=float, default=30.0,
                   help="render the first good frame at or after this drive time (s, default: 30)")
    p.add_argument("--lighting", default="sun", choices=("sun", "shade", "overcast"))
    p.add_argument("--seconds", type=float, default=45.0, help="drive time to localize (s, default: 45)")
    args = p.parse_args(argv)
    if not 5.0 <= args.seconds <= 600.0:
        p.error(f"--seconds must be between 5 and 600 (got {args.seconds})")
    if args.frame_s < 0:
        p.error(f"--frame-s must be >= 0 (got {args.frame_s})")
    try:
        out = _out_dir(args.out)
    except OSError as exc:
        print(f"width_pipeline.py: error: --out {args.out}: cannot write there ({exc.strerror}); "
              "choose a writable folder", file=sys.stderr)
        return 2
    try:
        return _run(args, out)
    except SeeTreeError as exc:  # bad input: one paragraph saying what to do, no traceback
        print(f"width_pipeline.py: error: {exc}", file=sys.stderr)
        return 2


def _run(args, out: Path) -> int:
    wall0 = time.perf_counter()
    segmenter = load_segmenter(args.model)  # first, so that a bad --model fails before any work
    print(f"1. simulating a drive through {args.map} (seed {args.seed})")
    drive = simulate_drive(args.map, args.seed)
    run = drive.run
    print(f"   {run.name}: {run.truth_distance_m[-1]:.0f} m in {run.frame_t_s[-1] - run.frame_t_s[0]:.0f} s, "
          f"{len(run)} camera frames")

    frame = render_frame(drive, args.frame_s, args.lighting)
    n_near = sum(i.depth_m < 2.0 for i in frame.rendered.instances)
    print(f"2. rendered frame {frame.k} (t = {frame.t_s:.1f} s), {frame.intrinsics.width_px}x"
          f"{frame.intrinsics.height_px}, {args.lighting}: {len(frame.rendered.instances)} trunks/posts in view, "
          f"{n_near} nearer than 2 m")

    detections, result, seg_s = measure(frame, segmenter)
    print(f"3. segmenter ({Path(args.model).name} on {segmenter.active_provider}): {len(detections)} detections in "
          f"{1000 * seg_s:.0f} ms; width pipeline: {len(result.trunks)} kept in {1000 * result.total_seconds:.1f} ms")

    pictures = operation_pictures(result, frame)
    saved = save_pictures(pictures, frame, out)
    print(f"4. one picture per operation, in {out}:")
    for p in pictures:
        print(f"   {p.title:24s} {p.summary}")

    rows = compare_widths(result, frame, drive.orchard_map)
    print("5. measured widths against the simulated truth (trunks nearer than 2 m):")
    for line in width_table(rows).splitlines():
        print("   " + line)
    errors = [r.error_mm for r in rows if r.error_mm is not None]
    if errors:
        print(f"   width error: mean |error| {np.mean(np.abs(errors)):.1f} mm over the {len(errors)} measured of "
              f"{len(rows)} near trunks/posts")

    print(f"6. localizing the first {args.seconds:.0f} s of the same drive ({ODOMETRY} odometry, "
          f"{START_AREA_M2} m2 start area around the first GNSS fix)")
    loc = localize(drive, args.seconds, args.seed)
    print(f"   {loc.n_particles_start} particles at the start (the filter resamples to fewer as it converges)")
    for line in localization_lines(loc):
        print("   " + line)
    fig = plot_localization(loc, drive.orchard_map)
    path = out / "localization.png"
    fig.savefig(path, dpi=100)
    saved.append(path)
    conv = "never converged" if loc.convergence_s is None else f"converged at {loc.convergence_s:.1f} s"
    print(f"   {conv}; final error {loc.final_error_m:.2f} m at t = {loc.t_s[-1]:.1f} s")
    print(f"wrote {len(saved)} PNGs to {out} in {time.perf_counter() - wall0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
