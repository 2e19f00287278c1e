"""`seetree demo`: a simulated localization run on an orchard map (argument parsing only).

The run itself is `seetree_appliance.demo.run_demo`; see its docstring for the drive.
"""

from __future__ import annotations

from seetree_appliance.fileio import write_json_file


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo", help="a simulated drive localized live: the estimate as it goes, then a summary",
        description="Simulates one drive on the map (a stretch of an alley, a headland turn and "
                    "a stretch of the next alley), starts the particle filter from a protocol "
                    "start area and prints the live estimate about twice per second of drive "
                    "time, then a summary.")
    p.add_argument("--map", default="maps/demo_orchard.geojson",
                   help="orchard map: GeoJSON, original SeeTree JSON or CSV (default: %(default)s)")
    p.add_argument("--odometry", default="wheel_imu",
                   help="odometry source: wheel, wheel_imu, gnss or visual (default: %(default)s)")
    p.add_argument("--start-area", type=int, default=900, metavar="M2",
                   help="900: 30 m x 30 m containing the start; 100: 10 m x 10 m around the first "
                        "GNSS fix (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the world, the drive and the filter")
    p.add_argument("--sim-config", metavar="TOML",
                   help="overrides of the simulator's noise (see `seetree sim defaults`)")
    p.add_argument("--speedup", type=float, metavar="X",
                   help="pace the replay at X times real time (default: as fast as possible)")
    p.add_argument("--max-frames", type=int, metavar="N", help="stop after N camera frames")
    p.add_argument("--print-interval", type=float, default=0.5, metavar="S",
                   help="drive time between live lines (default: %(default)s s)")
    p.add_argument("--json", metavar="PATH", help="write the summary as JSON here")
    p.set_defaults(func=_demo)


def _demo(args) -> int:
    import os

    from seetree_appliance.demo import DemoOptions, run_demo

    opts = DemoOptions(map_path=args.map, odometry=args.odometry, start_area_m2=args.start_area,
                       seed=args.seed, sim_config_path=args.sim_config, speedup=args.speedup,
                       max_frames=args.max_frames, print_interval_s=args.print_interval)
    summary = run_demo(opts, emit=lambda line: print(line, flush=True))
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        write_json_file(args.json, summary, what="the demo summary")
        print(f"wrote {args.json}")
    return 0
