"""`seetree sim`: the simulator's configuration, self-checks, rendered data sets and the render
benchmark (argument parsing and printing only)."""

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
    from seetree_appliance.errors import DataError
    from seetree_appliance.sim.render.bench import bench_render
    if args.frames < 1:
        raise DataError(f"--frames must be >= 1 (got {args.frames})")
    res = bench_render(_load_map(args.map), _render_config(args), args.frames, args.seed)
    print(f"render {res.width_px}x{res.height_px} {args.lighting}: median {res.median_ms:.1f} ms/frame "
          f"({1e3 / res.median_ms:.0f} frames/s), p90 {res.p90_ms:.1f} ms, median CPU {res.median_cpu_ms:.1f} ms, "
          f"{res.frames} frames, single thread")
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
    p = sub.add_parser("render-bench", help="median ms per rendered RGB-D frame (single thread)")
    p.add_argument("--frames", type=int, default=100)
    _add_render_args(p, "sun")
    p.set_defaults(func=_render_bench)
    sim.set_defaults(func=lambda args: (sim.print_help(), 2)[1])


__all__ = ["register"]
