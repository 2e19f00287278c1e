"""How far pure dead reckoning ends from the truth at the end of each evaluation turn.

    python tools/turn_dead_reckoning.py --map maps/untuned_orchard.geojson --seed 7 \
        --odometry wheel_imu,gnss --back-m 10,20 --gnss-odometry blend,velocity,fixes

For every turn drive of `seetree eval` (the same drives: same map, seed and default counts),
each odometry source's increments are integrated from the true pose `back_m` metres of travel
before the end of the drive, and the distance from the truth at the end is printed, with the
trunk detections seen over that stretch. Where a source's dead reckoning alone ends more than
0.5 m off over a stretch with nothing in view, no filter on that source can pass the turn:
this separates the filter's failures from the sensors'. `--gnss-odometry blend,velocity,fixes`
prints GNSS odometry each way: the default method's column is `gnss` (the blend of the
receiver's velocity and fixes), the others `gnss_velocity` and `gnss_fixes` (the paper's).
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from seetree_appliance.evaluation.rundata import RunData


def dead_reckoning_error_m(run: RunData, source: str, back_m: float) -> float:
    """Distance (m) from the truth at the last frame after integrating `source`'s increments
    from the true pose `back_m` of travel before it (midpoint heading, as the filter does)."""
    inc = run.increments[source]
    k0 = _stretch_start(run, back_m)
    x, y = (float(v) for v in run.truth_xy_m[k0])
    h = float(run.truth_heading_rad[k0])
    for k in range(k0 + 1, len(run)):
        h += 0.5 * float(inc.dheading_rad[k])
        x += float(inc.distance_m[k]) * math.cos(h)
        y += float(inc.distance_m[k]) * math.sin(h)
        h += 0.5 * float(inc.dheading_rad[k])
    return math.hypot(x - run.truth_xy_m[-1, 0], y - run.truth_xy_m[-1, 1])


def _stretch_start(run: RunData, back_m: float) -> int:
    """The frame `back_m` of travel before the last one (the pose dead reckoning starts from)."""
    d = run.truth_distance_m
    return min(max(int(np.searchsorted(d, d[-1] - back_m)), 0), len(run) - 1)


def _with_increments(run: RunData, increments: dict) -> RunData:
    from dataclasses import replace

    return replace(run, increments=increments)


def detections_over_last_m(run: RunData, back_m: float) -> int:
    """Trunk detections in the frames after the stretch's start."""
    return int(run.obs_start[len(run)] - run.obs_start[_stretch_start(run, back_m) + 1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", default="maps/demo_orchard.geojson")
    ap.add_argument("--world-map", help="as `seetree eval --world-map`")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--odometry", default="wheel_imu,gnss")
    ap.add_argument("--back-m", default="10,20", help="stretches before the end, metres (comma-separated)")
    ap.add_argument("--gnss-odometry", default=None,
                    help="velocity, fixes, blend, or a comma-separated list: the GNSS odometry's motion "
                         "(as seetree eval; default its default)")
    args = ap.parse_args(argv)
    from seetree_appliance.evaluation import ODOMETRY_ORDER, setup
    from seetree_appliance.odometry.increments import GNSS_DEFAULT_METHOD, GNSS_METHODS

    sources = tuple(s.strip() for s in args.odometry.split(",") if s.strip())
    bad = [s for s in sources if s not in ODOMETRY_ORDER]
    if bad or not sources:
        raise SystemExit(f"turn_dead_reckoning: unknown odometry {', '.join(bad) or '(none)'}; "
                         f"choose from {', '.join(ODOMETRY_ORDER)}")
    try:
        backs = [float(b) for b in args.back_m.split(",")]
    except ValueError:
        raise SystemExit(f"turn_dead_reckoning: --back-m {args.back_m!r} is not a list of metres (e.g. 10,20)")
    if not backs or any(not b > 0 for b in backs):
        raise SystemExit("turn_dead_reckoning: every --back-m must be > 0")
    methods = [m.strip() for m in (args.gnss_odometry or GNSS_DEFAULT_METHOD).split(",") if m.strip()]
    if not methods or any(m not in GNSS_METHODS for m in methods):
        raise SystemExit(f"turn_dead_reckoning: --gnss-odometry {args.gnss_odometry!r}: choose from "
                         f"{', '.join(GNSS_METHODS)} (comma-separated)")
    ev = setup.simulated(args.map, args.seed, 40, 20, 43, 12, sources, ("turns",), world_map_path=args.world_map,
                         gnss_method=methods[0])
    if "gnss" in sources:  # one column per GNSS method: "gnss" (velocity) and "gnss_fixes"
        named = {m: ("gnss" if m == GNSS_DEFAULT_METHOD else f"gnss_{m}") for m in methods}
        others = {m: setup.simulated(args.map, args.seed, 40, 20, 43, 12, sources, ("turns",),
                                     world_map_path=args.world_map, gnss_method=m) for m in methods[1:]}
        for i, run in enumerate(ev.runs):
            incs = dict(run.increments)
            for m in methods:
                incs[named[m]] = (others[m].runs[i] if m in others else run).increments["gnss"]
            if GNSS_DEFAULT_METHOD not in methods:
                del incs["gnss"]
            ev.runs[i] = _with_increments(run, incs)
        at = sources.index("gnss")
        sources = sources[:at] + tuple(named[m] for m in methods) + sources[at + 1:]
    head = "  ".join(f"{s} {b:g} m" for b in backs for s in sources)
    print(f"{ev.title}: dead-reckoning error at the end of each turn (m); detections over the stretch")
    print(f"{'turn':52s}  {head}  " + "  ".join(f"trunks {b:g} m" for b in backs))
    table = []
    for run in ev.runs:
        row = [dead_reckoning_error_m(run, s, b) for b in backs for s in sources]
        table.append(row)
        errs = "  ".join(f"{e:{len(s) + len(f'{b:g}') + 3}.2f}" for e, (b, s) in zip(row, _columns(backs, sources)))
        seen = "  ".join(f"{detections_over_last_m(run, b):{len(f'{b:g}') + 9}d}" for b in backs)
        print(f"{run.name:52s}  {errs}  {seen}")
    if table:
        for label, q in (("median over the turns", 50), ("90th percentile", 90), ("largest", 100)):
            vals = np.percentile(np.asarray(table), q, axis=0)
            print(f"{label:52s}  " + "  ".join(f"{v:{len(s) + len(f'{b:g}') + 3}.2f}"
                                                 for v, (b, s) in zip(vals, _columns(backs, sources))))
    return 0


def _columns(backs, sources):
    return [(b, s) for b in backs for s in sources]


if __name__ == "__main__":
    sys.exit(main())
