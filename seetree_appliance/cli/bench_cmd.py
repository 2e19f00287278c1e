"""`seetree bench filter`: time the particle filter's step; `seetree bench display`: the live page (docs/performance.md, docs/display.md)."""

from __future__ import annotations

import json
import os


def register(subparsers) -> None:
    p = subparsers.add_parser("bench", help="benchmarks that print figures")
    sub = p.add_subparsers(dest="bench_what", metavar="WHAT")
    f = sub.add_parser("filter", help="time one full particle-filter step on the demo map")
    f.add_argument("--map", default="maps/demo_orchard.geojson", help="map file (default: %(default)s)")
    f.add_argument("--particles", type=int, default=180_000, help="particles N, held by resampling")
    f.add_argument("--steps", type=int, default=100, help="timed steps")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--json", help="write the figures to this JSON file")
    f.add_argument("--all-cores", action="store_true",
                   help="do not pin the process to one CPU core (default: pin to one core)")
    f.set_defaults(func=_filter)
    d = sub.add_parser("display", help="the live page's load time and updates with several browser clients")
    d.add_argument("--config", default="seetree_appliance/data/configs/laptop-sim.toml",
                   help="an appliance config with simulated devices (default: %(default)s)")
    d.add_argument("--clients", type=int, default=5, help="browser windows on the live view")
    d.add_argument("--watch-s", type=float, default=20.0, help="seconds to count updates with all of them open")
    d.add_argument("--json", help="write the figures to this JSON file")
    d.set_defaults(func=_display)
    p.set_defaults(func=lambda a: p.print_help() or 2)


def _display(args) -> int:
    from seetree_appliance.bench.display import run_display_bench
    from seetree_appliance.errors import SeeTreeError

    if not 1 <= args.clients <= 20 or args.watch_s <= 0:
        raise SeeTreeError("--clients must be 1..20 and --watch-s > 0")
    result = run_display_bench(args.config, args.clients, args.watch_s)
    for key, value in result.items():
        print(f"  {key}: {value}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return 0


def _filter(args) -> int:
    from tqdm import tqdm

    from seetree_appliance.bench.filter_step import STAGES, run_filter_bench
    from seetree_appliance.errors import SeeTreeError
    from seetree_appliance.orchard.geojson_io import load_map

    if args.particles < 100 or args.steps < 1:
        raise SeeTreeError("--particles must be >= 100 and --steps >= 1")
    if not args.all_cores and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    orchard_map = load_map(args.map)
    with tqdm(total=args.steps, desc=f"filter step, N={args.particles}", unit="step", leave=False) as bar:
        result = run_filter_bench(orchard_map, args.particles, args.steps, args.seed, progress=bar.update)
    result["map"] = args.map
    print(f"particles {result['particles']}: step median {result['step_ms_median']:.2f} ms "
          f"(p90 {result['step_ms_p90']:.2f} ms) over {result['steps']} steps")
    for k in STAGES:
        print(f"  {k:12s} {result[k + '_ms_median']:8.2f} ms")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
        print(f"wrote {args.json}")
    return 0
