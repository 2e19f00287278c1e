"""Did the evidence or the particles lose a failed trial? Score the true pose against the alias.

    python tools/alias_evidence.py --map maps/demo_orchard.geojson --seed 0 --trial wheel_imu:5:0 \
        --variant resampling.min_particles=5000,convergence.max_sd_m=0

For each in-row 900 m² trial named (odometry:start_id:trial, seeds as in `seetree eval`), rerun
it to convergence and take the converged estimate's offset from the truth (position and
heading): the alias. Then score, frame by frame from the start, two single particles with the
filter's own trunk and IMU likelihoods: one at the true pose and one at the true pose plus that
offset. Prints their cumulative log-likelihood difference at convergence (positive: the
evidence favoured the truth), the frames where it moved most, and how many of the filter's
particles lay within 1 m and 20 degrees of the truth over the run.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from seetree_appliance.cli.eval_cmd import DEFAULT_ODOMETRY
from seetree_appliance.evaluation import setup
from seetree_appliance.evaluation.trials import USES_IMU, run_trial
from seetree_appliance.localization.filter import ParticleFilter
from seetree_appliance.orchard.nearest import GridIndex

sys.path.insert(0, __import__("os").path.dirname(__file__))
from filter_cells import params_with  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", default="maps/demo_orchard.geojson")
    ap.add_argument("--world-map")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trial", action="append", required=True, help="odometry:start_id:trial (repeatable)")
    ap.add_argument("--variant", default="base", help="filter parameters, as tools/filter_cells.py")
    args = ap.parse_args(argv)
    wanted = []
    for t in args.trial:
        parts = t.split(":")
        if len(parts) != 3 or parts[0] not in DEFAULT_ODOMETRY or not (parts[1].isdigit() and parts[2].isdigit()):
            raise SystemExit(f"alias_evidence: bad --trial {t!r}; write odometry:start_id:trial")
        wanted.append((parts[0], int(parts[1]), int(parts[2])))
    ev = setup.simulated(args.map, args.seed, 40, 20, 43, 12, DEFAULT_ODOMETRY, ("in_row_900",),
                         world_map_path=args.world_map)
    grid = GridIndex.build(ev.orchard_map.xy_m)
    for odometry, start_id, trial in wanted:
        task = next((t for t in ev.tasks if (t.odometry, t.start_id, t.trial) == (odometry, start_id, trial)), None)
        if task is None:
            raise SystemExit(f"alias_evidence: no trial {odometry}:{start_id}:{trial} in the protocol")
        params = params_with(odometry, args.variant)
        run = ev.runs[task.run_index]
        near = []

        def count_near(k, pf):
            tx, ty = run.truth_xy_m[k]
            dh = np.abs((pf.th - run.truth_heading_rad[k] + math.pi) % (2 * math.pi) - math.pi)
            near.append(int(((np.hypot(pf.x - tx, pf.y - ty) < 1.0) & (dh < math.radians(20))).sum()))

        pf = ParticleFilter(ev.orchard_map, params, np.random.default_rng(list(task.seed)), grid=grid)
        res = run_trial(pf, run, odometry, task.area, task.start_frame, "in_row_900", snapshot=count_near)
        est = pf.estimate()
        k_end = task.start_frame + res.frames
        offset = np.array([est.x_m, est.y_m]) - run.truth_xy_m[k_end]
        dheading = est.heading_rad - run.truth_heading_rad[k_end]
        print(f"{odometry}:{start_id}:{trial} ({run.name}, frame {task.start_frame}): "
              f"{'success' if res.success else 'FAILED'}, {res.error_m:.2f} m off after {res.distance_m or 0:.2f} m; "
              f"alias offset ({offset[0]:.2f}, {offset[1]:.2f}) m, {math.degrees(dheading):.1f} deg")
        probe = ParticleFilter(ev.orchard_map, params, np.random.default_rng(0), grid=grid, view_table=pf.view_table)
        use_imu = USES_IMU[odometry] and run.imu_heading_rad is not None
        diff, steps = 0.0, []
        for k in range(task.start_frame + 1, k_end + 1):
            tx, ty = run.truth_xy_m[k]
            h = run.truth_heading_rad[k]
            xs, ys, hs = np.array([tx, tx + offset[0]]), np.array([ty, ty + offset[1]]), np.array([h, h + dheading])
            probe._set_state(np.stack([xs, ys, hs, np.cos(hs), np.sin(hs)]))
            probe.logw = np.zeros(2)
            probe.weight_trunks(*run.observations(k))
            if use_imu:
                probe.weight_orientation(run.imu_heading_rad[k])
            step = float(probe.logw[0] - probe.logw[1])
            diff += step
            steps.append((step, k))
        print(f"  cumulative log-likelihood, truth minus alias, at convergence: {diff:+.1f}")
        worst = sorted(steps)[:3]
        print("  frames most in the alias's favour: " + ", ".join(f"{k} ({s:+.2f})" for s, k in worst))
        if near:
            gone = next((i for i, n in enumerate(near) if n == 0), None)
            print(f"  particles within 1 m / 20 deg of the truth: {near[0]} at the start, max {max(near)}, "
                  + (f"none from frame {task.start_frame + 1 + gone} "
                     f"({run.truth_distance_m[task.start_frame + 1 + gone] - run.truth_distance_m[task.start_frame]:.2f} m)"
                     if gone is not None else f"{near[-1]} at convergence"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
