"""`seetree run --config PATH`: the appliance itself (sensors, perception, filter, outputs)."""

from __future__ import annotations

from seetree_appliance.fileio import write_json_file


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="run the appliance: localize live from the configured devices",
        description="Starts every configured sensor (real or simulated), the perception worker and the filter "
                    "loop, and runs until SIGTERM/Ctrl-C, --duration, or the end of a simulated drive. "
                    "Example configs: seetree_appliance/data/configs/ (jetson.toml, laptop-sim.toml).")
    p.add_argument("--config", required=True, help="the appliance's TOML config, e.g. /etc/seetree/seetree.toml")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--print-interval", type=float, default=1.0, help="seconds between live lines (default 1)")
    p.add_argument("--quiet", action="store_true", help="no live lines")
    p.add_argument("--summary-json", help="write the end-of-run summary here")
    p.set_defaults(func=_run)


def _run(args) -> int:
    import signal

    from seetree_appliance.config import load_config
    from seetree_appliance.errors import SeeTreeError
    from seetree_appliance.runtime.app import Appliance
    from seetree_appliance.runtime.logs import StatsLine, setup_logging

    if args.duration is not None and not args.duration > 0:
        raise SeeTreeError(f"--duration must be > 0 s (got {args.duration})")
    cfg = load_config(args.config)
    setup_logging(cfg.logging)
    app = Appliance(cfg, args.config, emit=None if args.quiet else lambda line: print(line, flush=True),
                    print_interval_s=args.print_interval)
    stats = StatsLine(app.stats_line, interval_s=cfg.logging.stats_interval_s)
    previous = {s: signal.signal(s, lambda *_: app.request_stop()) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        app.start()
        stats.start()
        app.wait(args.duration)
    finally:
        stats.stop()
        summary = app.stop()
        for s, handler in previous.items():
            signal.signal(s, handler)
    print("\nsummary:")
    for key, value in summary.items():
        print(f"  {key}: {value}")
    if args.summary_json:
        write_json_file(args.summary_json, summary, what="the run summary")
    return 0
