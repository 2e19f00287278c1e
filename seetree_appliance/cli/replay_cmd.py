"""`seetree replay RECORDING`: run the pipeline on a recording and compare with its logged estimates;
`seetree soak-report LOG`: resource use of a long run from its stats lines."""

from __future__ import annotations

from seetree_appliance.fileio import write_json_file


def register(subparsers) -> None:
    _register_replay(subparsers)
    register_soak(subparsers)


def _register_replay(subparsers) -> None:
    p = subparsers.add_parser(
        "replay", help="run the pipeline on a recording and check that it reproduces the logged estimates",
        description="Steps the filter loop through a recording made by `seetree run` (a directory of segments "
                    "or one .mcap file), with the config, map and model it ran with (from the recording), "
                    "re-running perception on the recorded frames. Prints, per recorder session, how far the "
                    "replayed estimates are from the recorded ones; exit 0 when every session is reproduced, "
                    "1 when not.")
    p.add_argument("recording", help="a recording directory (e.g. /var/lib/seetree/recordings) or one segment file")
    p.add_argument("--session", help="only this recorder session (default: each in turn)")
    p.add_argument("--config", help="use this config instead of the one recorded")
    p.add_argument("--map", help="use this map instead of the recorded config's (no checksum check)")
    p.add_argument("--model", help="use this segmentation model instead of the recorded config's")
    p.add_argument("--observations", choices=("auto", "recorded"), default="auto",
                   help="auto: re-run perception on every recorded frame, the recorded observations elsewhere; "
                        "recorded: the filter only, on the recorded observations")
    p.add_argument("--no-check", action="store_true", help="do not check the map's and model's SHA-256")
    p.add_argument("--json", help="write the report here")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from tqdm import tqdm

    from seetree_appliance.runtime.replay import replay_recording

    with tqdm(desc="replaying", unit="frame") as bar:
        reports = replay_recording(args.recording, session=args.session, config_path=args.config,
                                   map_path=args.map, model_path=args.model, observations=args.observations,
                                   check_files=not args.no_check, progress=bar.update)
    for r in reports:
        d = r.as_dict()
        verdict = "reproduced" if r.reproduced else "NOT reproduced"
        print(f"session {r.session}: {verdict}")
        print(f"  frames replayed {r.frames}; perception re-run on {r.perception_rerun}, same detections on "
              f"{r.perception_same} (largest difference {d['perception_max_diff_m']} m)")
        print(f"  estimates compared {r.estimates_compared}: position difference max {d['position_diff_max_m']} m, "
              f"p95 {d['position_diff_p95_m']} m; heading max {d['heading_diff_max_rad']} rad; "
              f"{r.mismatches} differ{'; first: ' + r.first_mismatch if r.first_mismatch else ''}")
        print(f"  filter events {r.events}; frames without a recorded estimate {r.frames_without_estimate}")
    if args.json:
        write_json_file(args.json, {"recording": args.recording, "sessions": [r.as_dict() for r in reports],
                                    "reproduced": all(r.reproduced for r in reports)}, what="the replay report")
    return 0 if all(r.reproduced for r in reports) else 1


def register_soak(subparsers) -> None:
    p = subparsers.add_parser(
        "soak-report", help="resident memory, queues and latency of a long run, from its log",
        description="Reads the once-a-second stats lines `seetree run` writes to its log file (the newest run "
                    "in the file) and prints how resident memory, the queues and the frame latency behaved; "
                    "--plot draws them.")
    p.add_argument("log", help="the appliance's log file, e.g. /var/log/seetree/seetree.log")
    p.add_argument("--plot", help="write a PNG of memory, queues and latency over time")
    p.add_argument("--json", help="write the summary here")
    p.set_defaults(func=_soak)


def _soak(args) -> int:
    from seetree_appliance.runtime.soak import plot_soak, soak_report

    report = soak_report(args.log)
    summary = report.summary()
    for key, value in summary.items():
        print(f"  {key}: {value}")
    if args.plot:
        print(f"wrote {plot_soak(report, args.plot)}")
    if args.json:
        write_json_file(args.json, summary, what="the soak report")
    return 0
