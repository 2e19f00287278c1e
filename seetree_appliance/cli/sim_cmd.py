"""`seetree sim`: the simulator's configuration, self-checks, rendered data sets, the render
benchmark, visual-odometry drift on rendered frames and simulated mapping drives (argument
parsing and printing only)."""

from __future__ import annotations

import sys


def _config(args):
    from seetree_appliance.sim.config import SimConfig, load_sim_config
    return load_sim_config(args.sim_config) if args.sim_config else SimConfig.default()


def _defaults(args) -> int:
    from seetree_appliance.sim.config import default_toml_text
    sys.stdout.write(default_toml_text())
    return 0


def _check(args) -> int:
    from seetree_appliance.sim.config import config_toml_text
    cfg = _config(args)
    sys.stdout.write(config_toml_text(cfg, f"Effective simulator configuration: {args.sim_config} over the defaults."))
    return 0


def _fit_widths(args) -> int:
    from seetree_appliance.sim.width_fit import fit_width_error
    fit = fit_width_error()
    print("# Width-estimate error of the original pipeline vs calliper ground truth")
    print("# (seetree_appliance/data/orchard_measurements); [widths] defaults are these, rounded.")
    for line in fit.summary_lines():
        print(line if "=" in line else f"# {line}")
    return 0


def _drift(args) -> int:
    import numpy as np

    from seetree_appliance.sim.blocks import block_map
    from seetree_appliance.sim.diagnostics import drift_over, drift_summary
    from seetree_appliance.sim.trajectory import standard_traversals, standard_turns
    from seetree_appliance.sim.world import World

    cfg = _config(args)
    rng = np.random.default_rng(args.seed)
    r_world, r_traj, r_turn, r_sim = rng.spawn(4)
    world = World.from_map(block_map(args.rows, args.trees_per_row), cfg, r_world)
    sets = {"turns": standard_turns(world, args.turns, r_turn),
            "traversals": standard_traversals(world, args.traversals, r_traj)}
    print(f"# dead reckoning from the true start pose; block {args.rows} rows x {args.trees_per_row} trees, "
          f"seed {args.seed}")
    print(f"{'set':<11} {'quantity':<28} {'mean':>8} {'mean|.|':>8} {'p90|.|':>8}")
    for name, trajs in sets.items():
        for key, stats in drift_summary(drift_over(world, trajs, cfg, r_sim)).items():
            print(f"{name:<11} {key:<28} {stats['mean']:8.3f} {stats['mean_abs']:8.3f} {stats['p90_abs']:8.3f}")
    return 0


DEFAULT_MAP = "maps/demo_orchard.geojson"


def _load_map(path: str):
    from pathlib import Path

    from seetree_appliance.errors import DataError
    from seetree_appliance.orchard.importers import load_any
    if not Path(path).is_file():
        raise DataError(f"--map {path}: no such file")
    return load_any(path)


def _render_config(args):
    from seetree_appliance.sim.render import RenderConfig
    lighting = "sun" if getattr(args, "lighting", "sun") == "mixed" else args.lighting
    return RenderConfig.from_presets(args.preset, lighting, _config(args).camera,
                                     camera_height_m=args.camera_height_m)


def _dataset(args) -> int:
    from tqdm import tqdm

    from seetree_appliance.errors import DataError
    from seetree_appliance.sim.render.dataset import export_dataset
    if args.images < 1:
        raise DataError(f"--images must be >= 1 (got {args.images})")
    config = _render_config(args)
    orchard_map = _load_map(args.map)
    with tqdm(total=args.images, desc="rendering", unit="image") as bar:
        summary = export_dataset(args.out, args.images, args.seed, orchard_map, config, _config(args),
                                 lighting=args.lighting, spacing_m=args.spacing_m, progress=bar.update)
    print(f"wrote {summary.images} images to {summary.out_dir} ({summary.traversals} row traversals, "
          f"{summary.frames_without_target} frames without a trunk in range skipped)")
    return 0


def _render_bench(args) -> int:
    import numba

    from seetree_appliance.errors import DataError
    from seetree_appliance.sim.render.bench import bench_render
    if args.frames < 1:
        raise DataError(f"--frames must be >= 1 (got {args.frames})")
    res = bench_render(_load_map(args.map), _render_config(args), args.frames, args.seed)
    print(f"render {res.width_px}x{res.height_px} {args.lighting}: median {res.median_ms:.1f} ms/frame "
          f"({1e3 / res.median_ms:.0f} frames/s), p90 {res.p90_ms:.1f} ms, median CPU {res.median_cpu_ms:.1f} ms, "
          f"{res.frames} frames, {numba.get_num_threads()} render thread(s)")
    return 0


def _vo_drift(args) -> int:
    import json
    import math
    from pathlib import Path

    from tqdm import tqdm

    from seetree_appliance.errors import DataError
    from seetree_appliance.odometry.visual_params import VisualOdometryParams
    from seetree_appliance.odometry.vo_rendered import (
        forward_axis_for_mount,
        plot_vo_drift,
        vo_drift_on_traversal,
    )
    if args.lighting == "mixed":
        raise DataError("--lighting: vo-drift renders one lighting per run; use sun, shade or overcast")
    if args.frames is not None and args.frames < 2:
        raise DataError(f"--frames must be >= 2: VO needs a previous frame (got {args.frames})")
    if args.distance_m is not None and not args.distance_m > 0:
        raise DataError(f"--distance-m must be > 0 (got {args.distance_m})")
    if not 0.0 < args.image_scale <= 1.0:
        raise DataError(f"--image-scale must be in (0, 1] (got {args.image_scale})")
    for flag, path in (("--json", args.json), ("--plot", args.plot)):
        if path and not Path(path).resolve().parent.is_dir():
            raise DataError(f"{flag} {path}: its directory does not exist")
    detectors = ("orb", "sift") if args.detector == "both" else (args.detector,)
    config, sim_config = _render_config(args), _config(args)
    orchard_map = _load_map(args.map)
    axis = forward_axis_for_mount(sim_config.camera)
    params = {d: VisualOdometryParams(detector=d, image_scale=args.image_scale, forward_axis_in_camera=axis)
              for d in detectors}
    bars = []       # opened on the first frame, once the traversal is checked and its length known

    def progress(done: int, total: int) -> None:
        if not bars:
            bars.append(tqdm(total=total, desc="rendering + VO", unit="frame"))
        bars[0].update(done - bars[0].n)
    try:
        result = vo_drift_on_traversal(orchard_map, detectors, config, sim_config, alley=args.alley,
                                       direction=args.direction, seed=args.seed, max_frames=args.frames,
                                       distance_m=args.distance_m, start_m=args.start_m, vo_params=params,
                                       progress=progress)
    finally:
        for bar in bars:
            bar.close()
    first = next(iter(result.runs.values()))
    print(f"# VO on a rendered row traversal of {args.map}: alley {result.alley}, direction {result.direction:+d}, "
          f"seed {result.seed}, {args.lighting}, {first.frames} frames at {result.fps:g} fps from "
          f"{result.start_m:.1f} m of {result.traversal_length_m:.1f} m, image_scale {args.image_scale:g}, "
          f"render median {result.render_median_ms:.1f} ms/frame")
    for run in result.runs.values():
        print(run.summary_line())
    if args.json:
        record = {"map": args.map, "lighting": args.lighting, "image_scale": args.image_scale, **result.summary(),
                  "frames": {name: {"t_s": run.t_s.round(4).tolist(), "true_step_m": run.true_step_m.round(6).tolist(),
                                    "vo_step_m": [round(float(v), 6) if math.isfinite(v) else None for v in run.vo_step_m],
                                    "status": list(run.status), "inliers": run.inliers.tolist(),
                                    "elapsed_ms": run.elapsed_ms.round(2).tolist()}
                             for name, run in result.runs.items()}}
        try:
            Path(args.json).write_text(json.dumps(record, indent=1))
        except OSError as exc:
            raise DataError(f"--json {args.json}: cannot write it ({exc.strerror})") from None
        print(f"wrote {args.json}")
    if args.plot:
        plot_vo_drift(result, args.plot, title=f"VO on a rendered row traversal: {Path(args.map).name}, alley "
                      f"{result.alley} {result.direction:+d}\n{args.lighting}, {first.frames} frames at {result.fps:g} fps, "
                      f"image_scale {args.image_scale:g}, seed {result.seed}")
        print(f"wrote {args.plot}")
    return 0


def _int_list(text: str, flag: str) -> tuple[int, ...]:
    from seetree_appliance.errors import DataError
    try:
        return tuple(int(p) for p in text.split(",") if p.strip())
    except ValueError:
        raise DataError(f"{flag} must be comma-separated alley numbers, e.g. 1,2 (got {text!r})") from None


def _legs(text: str) -> tuple[tuple[int, int], ...]:
    from seetree_appliance.errors import DataError
    legs = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        if part[-1:] not in "+-" or not part[:-1].isdigit():
            raise DataError(f"--legs: {part!r} is not an alley number followed by + or - (e.g. 1-,2+)")
        legs.append((int(part[:-1]), 1 if part[-1] == "+" else -1))
    return tuple(legs)


def _mapping_drive(args) -> int:
    from tqdm import tqdm

    from seetree_appliance.errors import DataError
    from seetree_appliance.sim.mapping_drive import MappingDriveSpec, write_mapping_drive
    if args.alleys and args.legs:
        raise DataError("give --alleys or --legs, not both")
    spec = MappingDriveSpec(alleys=_int_list(args.alleys, "--alleys") if args.alleys else None,
                            legs=_legs(args.legs) if args.legs else None, speed_mps=args.speed_mps,
                            turn_speed_mps=args.turn_speed_mps, fps=args.fps, lighting=args.lighting,
                            preset=args.preset, camera_height_m=args.camera_height_m, seed=args.seed,
                            model_path=args.model)
    orchard_map = _load_map(args.map)
    bars = []

    def progress(done: int, total: int) -> None:
        if not bars:
            bars.append(tqdm(total=total, desc="rendering + recording", unit="frame"))
        bars[0].update(done - bars[0].n)
    try:
        s = write_mapping_drive(orchard_map, args.out, spec, _config(args), map_path=args.map, progress=progress)
    finally:
        for bar in bars:
            bar.close()
    legs = " ".join(f"{a}{'+' if d > 0 else '-'}" for a, d in s.legs)
    print(f"wrote {s.out_dir}: {s.frames} frames at {args.fps:g} fps, {s.gnss_fixes} RTK fixes, {s.imu_samples} IMU "
          f"and {s.wheel_samples} wheel samples; {s.length_m:.0f} m in {s.duration_s:.0f} s of drive over "
          f"{len(s.legs)} legs ({legs}); {s.bytes_written / 2**20:.0f} MiB; {s.wall_s:.0f} s wall, "
          f"render median {s.render_ms_median:.0f} ms/frame")
    return 0


def _add_render_args(p, lighting_default: str) -> None:
    p.add_argument("--map", default=DEFAULT_MAP, help=f"orchard map (default {DEFAULT_MAP})")
    p.add_argument("--preset", default="848x480", help="D435 colour intrinsics: 848x480 (default) or 640x480")
    p.add_argument("--lighting", default=lighting_default, help="sun, shade, overcast"
                   + (" or mixed (cycled per traversal)" if lighting_default == "mixed" else ""))
    p.add_argument("--camera-height-m", type=float, default=0.6, help="optical centre above the ground (m)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sim-config", metavar="TOML", help="simulator overrides ([camera] mount, depth noise)")


def register(subparsers) -> None:
    sim = subparsers.add_parser("sim", help="simulator configuration and checks",
                                description="The observation-level orchard simulator.")
    sub = sim.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    p = sub.add_parser("defaults", help="print the full default simulator configuration (TOML, with units)")
    p.set_defaults(func=_defaults)
    p = sub.add_parser("check", help="validate a --sim-config file and print the effective configuration")
    p.add_argument("--sim-config", required=True, metavar="TOML", help="overrides of any subset of the defaults")
    p.set_defaults(func=_check)
    p = sub.add_parser("fit-widths", help="fit the width-error model to the shipped orchard measurements")
    p.set_defaults(func=_fit_widths)
    p = sub.add_parser("drift", help="odometry drift (wheel, wheel+IMU) over standard turns and traversals")
    p.add_argument("--sim-config", metavar="TOML", help="overrides of any subset of the defaults")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rows", type=int, default=12, help="rows of the synthetic block (default 12)")
    p.add_argument("--trees-per-row", type=int, default=95)
    p.add_argument("--turns", type=int, default=43)
    p.add_argument("--traversals", type=int, default=12)
    p.set_defaults(func=_drift)
    p = sub.add_parser("dataset", help="render RGB-D images with ground truth in the original's layout",
                       description="Write rgb/, depth/ (16-bit mm), data/ (JSON: ground_truth_width, "
                                   "x_position_in_image, extras) and masks/ (16-bit instance ids).")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--images", type=int, required=True, metavar="N")
    p.add_argument("--spacing-m", type=float, default=0.4, help="travel between consecutive frames (m)")
    _add_render_args(p, "mixed")
    p.set_defaults(func=_dataset)
    p = sub.add_parser("render-bench", help="median ms per rendered RGB-D frame (NUMBA_NUM_THREADS sets the threads)")
    p.add_argument("--frames", type=int, default=100)
    _add_render_args(p, "sun")
    p.set_defaults(func=_render_bench)
    p = sub.add_parser("vo-drift", help="visual-odometry drift on a rendered row traversal (ORB and/or SIFT)",
                       description="Render a row traversal at the camera frame rate, run visual odometry on it "
                                   "and print its drift against the true distance, failures, inliers and ms/frame.")
    p.add_argument("--detector", choices=("orb", "sift", "both"), default="orb")
    p.add_argument("--alley", type=int, default=None, help="alley to drive (default: the middle interior one)")
    p.add_argument("--direction", type=int, choices=(1, -1), default=1, help="+1 along the block, -1 against")
    p.add_argument("--start-m", type=float, default=0.0, help="start this far along the traversal (m)")
    span = p.add_mutually_exclusive_group()
    span.add_argument("--frames", type=int, metavar="N", help="at most N frames (default: to the end of the row)")
    span.add_argument("--distance-m", type=float, metavar="M", help="at most M metres of travel")
    p.add_argument("--image-scale", type=float, default=0.5, help="VO resize factor (default 0.5, the original's)")
    p.add_argument("--json", metavar="PATH", help="write the summary and the per-frame steps as JSON")
    p.add_argument("--plot", metavar="PATH", help="write a PNG: cumulative VO vs true distance, running drift")
    _add_render_args(p, "sun")
    p.set_defaults(func=_vo_drift)
    p = sub.add_parser("mapping-drive", help="record a simulated mapping drive (RGB-D, RTK GNSS, IMU, wheel)",
                       description="Render RGB-D frames along the alleys of a true map, each alley driven both ways, "
                                   "with an RTK receiver on a mast and BNO085-like heading, and write them as a "
                                   "recording for `seetree map build` (docs/mapping.md).")
    p.add_argument("--out", required=True, metavar="DIR", help="recording directory (new or empty)")
    p.add_argument("--alleys", metavar="LIST", help="alleys to drive, e.g. 1,2 (default: every alley)")
    p.add_argument("--legs", metavar="LIST", help="exact legs instead, alley and direction, e.g. 1-,2+")
    p.add_argument("--fps", type=float, default=2.0, help="camera frames per second (default 2)")
    p.add_argument("--speed-mps", type=float, default=1.0, help="in-row speed (default 1 m/s)")
    p.add_argument("--turn-speed-mps", type=float, default=0.5, help="headland-turn speed (default 0.5 m/s)")
    p.add_argument("--model", default="models/trunks.onnx", help="model named in the recorded config")
    _add_render_args(p, "sun")
    p.set_defaults(func=_mapping_drive)
    sim.set_defaults(func=lambda args: (sim.print_help(), 2)[1])


__all__ = ["register"]
