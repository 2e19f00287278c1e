"""Offline stand-in for the restart from a checkpoint, many times over, per filter variant.

    python tools/checkpoint_restarts.py --restarts 120 --odometry wheel_imu \
        --variant convergence.max_sd_m=0 --variant base

Each restart starts the filter the way `runtime/startup.choose_start` does from a checkpoint:
a 2 m square, headings within +/-10 degrees of the saved one, one direction, 200 particles/m2.
The saved pose lies up to `--behind-m` (the checkpoint's `move_write_m`, 0.5 m) behind the truth
along the heading, plus 0.1 m and 2 degrees of estimate error. The filter then runs 300 frames
(30 s) of a simulated demo-orchard traversal. The verdict is the selftest's
(`process_restart_from_checkpoint`): the worst error of any converged estimate, which must stay
within 0.5 m. Runs in one process.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np
from tqdm import tqdm

from seetree_appliance.evaluation import setup
from seetree_appliance.localization.filter import ParticleFilter
from seetree_appliance.localization.params import StartArea
from seetree_appliance.orchard.nearest import GridIndex

sys.path.insert(0, __import__("os").path.dirname(__file__))
from filter_cells import params_with  # noqa: E402

SIDE_M = 2.0  # [startup] checkpoint_area_side_m
HEADING_RANGE_RAD = math.radians(20.0)  # [startup] checkpoint_heading_range_deg
DENSITY_PER_M2 = 200.0  # [startup] particle_density_per_m2
FRAMES = 300


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", default="maps/demo_orchard.geojson")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--restarts", type=int, default=120)
    ap.add_argument("--odometry", default="wheel_imu")
    ap.add_argument("--behind-m", type=float, default=0.5)
    ap.add_argument("--variant", action="append", default=None, help="as tools/filter_cells.py (repeatable)")
    args = ap.parse_args(argv)
    variants = args.variant or ["base"]
    for v in variants:
        params_with(args.odometry, v)
    ev = setup.simulated(args.map, args.seed, 40, 20, 43, 12, (args.odometry,), ("in_row_900",))
    grid = GridIndex.build(ev.orchard_map.xy_m)
    runs = [r for r in ev.runs if r.kind == "in_row"]
    rng = np.random.default_rng([args.seed, 77])
    restarts = []
    for i in range(args.restarts):
        run = runs[i % len(runs)]
        k0 = int(rng.integers(50, len(run) - FRAMES - 1))
        restarts.append((run, k0, rng.uniform(0.0, args.behind_m), rng.normal(0.0, 0.1, 2),
                         rng.normal(0.0, math.radians(2.0))))
    uses_imu = args.odometry != "wheel"
    n0 = int(DENSITY_PER_M2 * SIDE_M * SIDE_M)
    for spec in variants:
        worst, first = [], []
        # One filter per variant, re-seeded per restart (its view table is built once, as in
        # the evaluation's workers); initialize() resets its state.
        pf = ParticleFilter(ev.orchard_map, params_with(args.odometry, spec), np.random.default_rng(0), grid=grid)
        for i, (run, k0, behind_m, err_xy, err_h) in enumerate(tqdm(restarts, desc=spec, leave=False)):
            pf.rng = np.random.default_rng([9, i])
            h = float(run.truth_heading_rad[k0])
            saved = run.truth_xy_m[k0] - behind_m * np.array([math.cos(h), math.sin(h)]) + err_xy
            pf.initialize(StartArea(saved[0], saved[1], SIDE_M, SIDE_M, h, h + err_h, HEADING_RANGE_RAD, False), n0)
            inc = run.increments[args.odometry]
            errors, k_first = [], None
            for k in range(k0 + 1, k0 + FRAMES):
                pf.predict(inc.distance_m[k], inc.dheading_rad[k], run.frame_t_s[k] - run.frame_t_s[k - 1],
                           noise_scale=float(inc.noise_scale[k]))
                if pf.update(*run.observations(k), run.imu_heading_rad[k] if uses_imu else None):
                    e = pf.estimate()
                    errors.append(math.hypot(e.x_m - run.truth_xy_m[k, 0], e.y_m - run.truth_xy_m[k, 1]))
                    k_first = k - k0 if k_first is None else k_first
            worst.append(max(errors) if errors else math.inf)
            first.append(k_first if k_first is not None else FRAMES)
        w = np.array(worst)
        print(f"{spec}: a converged estimate beyond 0.5 m in {int((w > 0.5).sum())} of {len(w)} restarts; "
              f"worst error median {np.median(w):.3f} m, 99th percentile {np.quantile(w, 0.99):.3f} m, "
              f"largest {w.max():.3f} m; first converged after {np.median(first):.0f} frames (median), "
              f"{max(first)} at most", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
