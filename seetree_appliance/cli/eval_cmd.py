"""`seetree eval`: the paper's evaluation protocol on simulated runs or the original's own data."""

from __future__ import annotations

import os
import time

from seetree_appliance.evaluation import ODOMETRY_ORDER as DEFAULT_ODOMETRY


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval", help="run the paper's localization trials (simulated, or the original's cached data)",
        description="In-row trials from 900 m2 and 100 m2 start areas and row-change turns, per "
                    "odometry source, with the paper's tables beside ours.")
    p.add_argument("--map", default="maps/demo_orchard.geojson",
                   help="orchard map (GeoJSON, or the original's map JSON with --cached)")
    p.add_argument("--starts", type=int, default=40, help="in-row start locations (default 40)")
    p.add_argument("--trials", type=int, default=20, help="trials per start location or turn (default 20)")
    p.add_argument("--turns", type=int, default=43, help="headland turns (default 43)")
    p.add_argument("--traversals", type=int, default=12, help="full-row traversals to start from (default 12)")
    p.add_argument("--odometry", default=",".join(DEFAULT_ODOMETRY),
                   help="comma-separated sources (default: all four)")
    p.add_argument("--scenarios", default="in_row_900,in_row_100,turns",
                   help="comma-separated: in_row_900, in_row_100, turns")
    p.add_argument("--world-map", metavar="TRUE",
                   help="simulate the world from this (true) map, exactly, while the filter uses --map (e.g. a map "
                        "built by `seetree map build`); trials are scored on poses, so the ids may differ")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated world, drives and trials")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    from seetree_appliance.odometry.increments import GNSS_DEFAULT_METHOD, GNSS_METHODS

    p.add_argument("--gnss-odometry", default=GNSS_DEFAULT_METHOD, choices=GNSS_METHODS,
                   help=f"the GNSS odometry's motion: the receiver's velocity, the displacement between fixes "
                        f"(the paper's), or a blend of the two (one third fixes); default {GNSS_DEFAULT_METHOD}")
    p.add_argument("--sim-config", help="TOML overriding the simulator's noise (see `seetree sim defaults`)")
    p.add_argument("--json", help="write the results JSON here")
    p.add_argument("--markdown", help="write the tables (Markdown) here")
    p.add_argument("--plot", metavar="DIR", help="write PNG figures into DIR")
    p.add_argument("--trials-csv", metavar="PATH", help="write every trial's result (CSV) here")
    p.add_argument("--observations", default="simulated", choices=("simulated", "rendered", "rendered-masks"),
                   help="trunk detections: the simulator's observation model (default), rendered RGB-D frames "
                        "through the ONNX segmenter and the width pipeline, or rendered frames with the "
                        "renderer's own masks in place of the model (slow: ~60-80 ms a frame per core)")
    p.add_argument("--model", default="models/trunks.onnx",
                   help="ONNX segmentation model for --observations rendered (default: %(default)s)")
    p.add_argument("--providers", default="cpu",
                   help="onnxruntime provider preference for --observations rendered (default: %(default)s)")
    p.add_argument("--visual-odometry", default="simulated", choices=("simulated", "orb", "sift"),
                   help="with rendered observations: the 'visual' source from the real visual odometry on the "
                        "same frames (orb or sift) instead of the simulator's VO model (default: simulated)")
    p.add_argument("--render-cache", metavar="DIR",
                   help="keep each drive's rendered observations here and reuse them on the next run")
    p.add_argument("--cached", metavar="DIR", help="the original's cached filter data (one JSON per run)")
    p.add_argument("--regimen", metavar="CSV", help="the original's test-regimen CSV (with --cached)")
    p.set_defaults(func=_eval)


def _csv_list(text: str, allowed: tuple[str, ...], what: str) -> tuple[str, ...]:
    from seetree_appliance.errors import SeeTreeError

    items = tuple(x.strip() for x in text.split(",") if x.strip())
    bad = [x for x in items if x not in allowed]
    if bad or not items:
        raise SeeTreeError(f"--{what}: unknown {', '.join(bad) or 'empty list'}; choose from {', '.join(allowed)}")
    return items


def _eval(args) -> int:
    from tqdm import tqdm

    from seetree_appliance.errors import SeeTreeError
    from seetree_appliance.evaluation import protocol, report, setup
    from seetree_appliance.odometry.increments import ODOMETRY_SOURCES

    for name in ("starts", "trials", "turns", "traversals"):
        if getattr(args, name) < 0:
            raise SeeTreeError(f"--{name} must be >= 0")
    if args.workers is not None and args.workers < 1:
        raise SeeTreeError("--workers must be >= 1")
    odometry = _csv_list(args.odometry, ODOMETRY_SOURCES, "odometry")
    scenarios = _csv_list(args.scenarios, protocol.SCENARIOS, "scenarios")
    started = time.monotonic()
    if args.cached or args.regimen:
        if not (args.cached and args.regimen):
            raise SeeTreeError("--cached DIR and --regimen CSV go together (and --map the original's map JSON)")
        if args.observations != "simulated":
            raise SeeTreeError("--observations applies to simulated drives; the cached data brings its own detections")
        if args.world_map:
            raise SeeTreeError("--world-map applies to simulated drives; the cached data brings its own world")
        ev = setup.cached(args.map, args.cached, args.regimen, args.trials, args.seed)
        print("cached data holds wheel odometry only: --odometry, --scenarios, --starts and --turns do not "
              "apply; each regimen test runs --trials trials, labelled by its start area's size")
    else:
        perception = None
        if args.observations != "simulated":
            from seetree_appliance.evaluation.rendered import PerceptionSettings

            providers = tuple(s.strip() for s in args.providers.split(",") if s.strip())
            perception = PerceptionSettings(mode=args.observations, model_path=args.model, providers=providers,
                                            visual_odometry=None if args.visual_odometry == "simulated"
                                            else args.visual_odometry)
        elif args.visual_odometry != "simulated":
            raise SeeTreeError("--visual-odometry orb/sift runs on rendered frames: add --observations rendered "
                               "(or rendered-masks)")
        ev = setup.simulated(args.map, args.seed, args.starts, args.trials, args.turns, args.traversals,
                             odometry, scenarios, args.sim_config,
                             progress_factory=lambda n, desc: tqdm(total=n, desc=desc, leave=False,
                                                                   unit="drive" if desc.startswith("sim") else "frame"),
                             perception=perception, workers=args.workers, render_cache=args.render_cache,
                             world_map_path=args.world_map, gnss_method=args.gnss_odometry)
    orchard_map, runs, tasks, cfg, title = ev.orchard_map, ev.runs, ev.tasks, ev.config, ev.title
    if not tasks:
        raise SeeTreeError("no trials to run: check --starts/--trials/--turns and --scenarios")
    with tqdm(total=len(tasks), desc="trials", unit="trial", smoothing=0.05) as bar:
        result = protocol.run_tasks(orchard_map, runs, tasks, cfg, args.workers, progress=bar.update)
    elapsed = time.monotonic() - started
    rows = result.table()
    tables = report.markdown_tables(rows)
    print(f"\n{title}: {len(result.trials)} trials in {elapsed:.0f} s\n")
    print(tables)
    extra = {"map": args.map, "world_map": args.world_map, "seed": args.seed, "observations": args.observations,
             "visual_odometry": args.visual_odometry, "gnss_odometry": args.gnss_odometry, "title": title, "trials_run": len(result.trials), "run_time_s": round(elapsed, 1),
             "workers": args.workers or os.cpu_count()}
    if args.json:
        report.write_json(rows, args.json, extra)
        print(f"wrote {args.json}")
    if args.markdown:
        os.makedirs(os.path.dirname(os.path.abspath(args.markdown)), exist_ok=True)
        with open(args.markdown, "w") as fh:
            fh.write(f"<!-- {title}; {len(result.trials)} trials in {elapsed:.0f} s -->\n\n{tables}\n")
        print(f"wrote {args.markdown}")
    if args.trials_csv:
        report.write_trials_csv(result.trials, args.trials_csv)
        print(f"wrote {args.trials_csv}")
    if args.plot:
        from seetree_appliance.evaluation.plots import write_plots

        for path in write_plots(args.plot, orchard_map, runs, tasks, result):
            print(f"wrote {path}")
    return 0
