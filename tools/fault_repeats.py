"""Run one live fault scenario many times and say where each run's worst estimate was.

    python tools/fault_repeats.py --scenario imu_unplug --runs 40

Each run is `seetree selftest faults --scenario NAME` (a fresh appliance on the simulated
devices). Per run it prints the scenario's verdict and the worst converged snapshot from the
fault's start to its recovery: how long after the fault began, along and across the truth's
heading, the estimate's spread, the odometry and the particle count. At the end: how many runs
kept the estimate within 0.5 m and the largest worst error. A rare miss (one run in tens) needs
this many runs to be seen at all, and its timing says which part of the fault caused it.
With SEETREE_KEEP_FAULT_DIR=1 each run's recording and logs are kept, and the line says where.
"""

from __future__ import annotations

import argparse
import sys
import time


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", required=True, help="a live scenario of `seetree selftest faults --list`")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--config", help="as `seetree selftest faults --config`")
    args = ap.parse_args(argv)
    from seetree_appliance.selftest import faults
    from seetree_appliance.selftest.common import SUCCESS_RADIUS_M, LiveScenario

    registry = faults.all_scenarios()
    if not isinstance(registry.get(args.scenario), LiveScenario):
        live = [n for n, s in registry.items() if isinstance(s, LiveScenario)]
        raise SystemExit(f"fault_repeats: {args.scenario!r} is not a live scenario; choose from {', '.join(live)}")
    if args.runs < 1:
        raise SystemExit("fault_repeats: --runs must be at least 1")

    worst_of_run: list[str] = []
    run_live = faults._run_live

    def watched(ctx, sc):  # the suite's own step, then a look at the snapshots it judged
        res = run_live(ctx, sc)
        t0, rows = ctx.state.get("t_fault"), ctx.state.get("rows")
        worst_of_run.append(ctx.watch.describe(rows, t0) if rows is not None else "no fault injected")
        return res

    faults._run_live = watched
    worst_m, kept = [], 0
    try:
        for i in range(args.runs):
            t_start = time.monotonic()
            kept_dir: list[str] = []  # SEETREE_KEEP_FAULT_DIR=1 keeps each run's recording and logs
            (res,) = faults.run_fault_suite([args.scenario], config_path=args.config,
                                            emit=lambda line: kept_dir.append(line[5:]) if line.startswith("kept ") else None)
            ok = res.survived and res.localization_kept and not res.data_lost and res.worst_error_m <= SUCCESS_RADIUS_M
            kept += ok
            worst_m.append(res.worst_error_m)
            print(f"run {i + 1:3d}: {'kept' if ok else 'MISSED'}, recovery {res.as_dict()['recovery_s']} s, "
                  f"{worst_of_run[-1] or 'no converged snapshot'}; {res.detail} "
                  f"({time.monotonic() - t_start:.0f} s{'; kept ' + kept_dir[0] if kept_dir else ''})", flush=True)
    finally:
        faults._run_live = run_live
    print(f"{args.scenario}: {kept} of {args.runs} runs kept within {SUCCESS_RADIUS_M} m with nothing lost; "
          f"worst converged error median {sorted(worst_m)[len(worst_m) // 2]:.3f} m, largest {max(worst_m):.3f} m")
    return 0 if kept == args.runs else 1


if __name__ == "__main__":
    sys.exit(main())
