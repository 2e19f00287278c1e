"""Rerun chosen cells of `seetree eval`'s in-row protocol under filter-parameter variants.

    python tools/filter_cells.py --map maps/demo_orchard.geojson --seed 0 \
        --cells wheel_imu:5,wheel_imu:25,gnss:1 --variant base \
        --variant resampling.min_particles=15000,convergence.max_sd_m=0.25

A cell is one odometry source at one start location (the `start_id` of `--trials-csv`), all its
trials. Task seeds are the full protocol's (`seetree eval` with the same map, seed and the
default counts), so a cell's `base` result is the same as in the full run's trials CSV. Prints,
per variant and cell, the failures and the mean distance to convergence of the successes.
Use it to try a change on the hard starts before spending the full protocol on it; a cell
chosen because it failed will tend to do better on any rerun, so the full protocol decides.
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from dataclasses import fields, replace

import numpy as np

from seetree_appliance.evaluation import protocol, setup
from seetree_appliance.cli.eval_cmd import DEFAULT_ODOMETRY
from seetree_appliance.localization.params import FilterParams


def params_with(odometry: str, spec: str) -> FilterParams:
    """FilterParams.for_odometry with `group.field=value,...` overrides ("base": none)."""
    params = FilterParams.for_odometry(odometry)
    if spec == "base":
        return params
    groups: dict[str, dict] = {}
    for item in spec.split(","):
        name, _, value = item.partition("=")
        group, _, field_name = name.strip().partition(".")
        try:
            current = getattr(getattr(params, group), field_name)
        except AttributeError:
            raise SystemExit(f"filter_cells: {name!r} is not a filter parameter (group.field)")
        optional = "None" in str({f.name: f.type for f in fields(getattr(params, group))}[field_name])
        if isinstance(current, bool):
            parsed = value.strip() in ("1", "true")
        elif value.strip() == "none":
            if not optional:
                raise SystemExit(f"filter_cells: {name} cannot be none (only optional fields can)")
            parsed = None
        elif current is None:  # an optional field, unset
            parsed = float(value)
        else:
            parsed = type(current)(float(value))
        groups.setdefault(group, {})[field_name] = parsed
    return replace(params, **{g: replace(getattr(params, g), **kv) for g, kv in groups.items()})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", default="maps/demo_orchard.geojson")
    ap.add_argument("--world-map", help="as `seetree eval --world-map`")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenario", default="in_row_900", choices=("in_row_900", "in_row_100"))
    ap.add_argument("--cells", required=True, help="odometry:start_id,... (e.g. wheel_imu:5,gnss:1)")
    ap.add_argument("--variant", action="append", default=None,
                    help="group.field=value,... or base (repeatable; default: base)")
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args(argv)
    cells = set()
    for c in args.cells.split(","):
        odometry, _, start = c.partition(":")
        if odometry not in DEFAULT_ODOMETRY or not start.isdigit():
            raise SystemExit(f"filter_cells: bad cell {c!r}; write odometry:start_id, odometry one of "
                             f"{', '.join(DEFAULT_ODOMETRY)}")
        cells.add((odometry, int(start)))
    variants = args.variant or ["base"]
    for v in variants:
        params_with("wheel", v)  # refuse a bad spec before the minute of simulation
    # A task's seed holds its scenario's and odometry source's index: the protocol's order, so
    # every source and both in-row scenarios (the turns come last and are not simulated).
    ev = setup.simulated(args.map, args.seed, 40, 20, 43, 12, DEFAULT_ODOMETRY,
                         ("in_row_900", "in_row_100"), world_map_path=args.world_map)
    tasks = [t for t in ev.tasks if t.scenario == args.scenario and (t.odometry, t.start_id) in cells]
    print(f"{len(tasks)} trials in {len(cells)} cells ({ev.title})", flush=True)
    for spec in variants:
        t0 = time.monotonic()
        results = protocol.run_tasks(ev.orchard_map, ev.runs, tasks, ev.config, workers=args.workers,
                                     params_for=lambda odometry, spec=spec: params_with(odometry, spec)).trials
        by_cell = collections.defaultdict(list)
        for r in results:
            by_cell[(r.odometry, r.start_id)].append(r)
        failures = sum(not r.success for r in results)
        print(f"{spec}: {failures} failures in {len(results)} trials ({time.monotonic() - t0:.0f} s)", flush=True)
        for key in sorted(by_cell):
            rs = by_cell[key]
            dist = [r.distance_m for r in rs if r.success and r.distance_m is not None]
            print(f"  {key[0]:9s} start {key[1]:2d}: {sum(not r.success for r in rs):2d} of {len(rs)} failed; "
                  f"distance {np.mean(dist) if dist else float('nan'):.2f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
