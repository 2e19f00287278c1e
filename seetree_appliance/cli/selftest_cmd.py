"""`seetree selftest faults`: fault injection against the appliance on its simulated devices."""

from __future__ import annotations

from seetree_appliance.fileio import write_json_file


def register(subparsers) -> None:
    p = subparsers.add_parser("selftest", help="self-tests of the appliance on its simulated devices")
    sub = p.add_subparsers(dest="selftest_what", metavar="WHAT")
    f = sub.add_parser("faults", help="inject faults into the running appliance and report what it survived",
                       description="Runs the appliance on the laptop config's long simulated drive and, in turn, "
                                   "pulls cables, puts garbage on the lines and resets devices; prints for each "
                                   "scenario whether it survived, kept localization, lost data, and how long it "
                                   "took to recover (docs/reliability.md).")
    f.add_argument("--scenario", action="append", help="only this scenario (repeatable); default: all")
    f.add_argument("--list", action="store_true", help="list the scenarios and exit")
    f.add_argument("--config", help="an appliance config with simulated devices (default: laptop-soak.toml)")
    f.add_argument("--json", help="write the results here")
    f.add_argument("--hold-s", type=float, metavar="S",
                   help="hold each timed fault (a cable out, a frozen receiver, ...) for S seconds where that is "
                        "longer than its own duration: how long outages are borne")
    f.set_defaults(func=_faults)
    p.set_defaults(func=lambda a: p.print_help() or 2)


def _faults(args) -> int:
    from seetree_appliance.selftest.faults import all_scenarios, run_fault_suite

    if args.list:
        for s in all_scenarios().values():
            print(f"  {s.name:24s} {s.what}")
        return 0
    if args.hold_s is not None and not 0 < args.hold_s <= 600:
        print(f"seetree selftest faults: --hold-s must be within 0..600 s (got {args.hold_s:g})")
        return 2
    results = run_fault_suite(args.scenario, config_path=args.config, min_hold_s=args.hold_s)
    out = [r.as_dict() for r in results]
    if args.json:
        write_json_file(args.json, out, what="the fault results")
    ok = all(r.survived and r.localization_kept and not r.data_lost for r in results)
    print(f"{sum(r.survived and r.localization_kept and not r.data_lost for r in results)} of {len(results)} "
          f"scenarios survived with localization kept and nothing lost")
    return 0 if ok else 1
