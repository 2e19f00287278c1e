"""`seetree bench filter`: time one full particle-filter step, stage by stage.

A step is what the filter does per camera frame with trunks in view: the motion update, the
trunk likelihood (range, bearing, width) for 3 detections, the IMU orientation likelihood,
KLD/systematic resampling held at N particles, and the convergence check (as in `update`,
on the weighted set, with the KLD histogram's quick rejection). Particles are
re-spread over a 30 m x 30 m start area before every step, so each step is timed in the
expensive, not-yet-converged case.
"""

from __future__ import annotations

import math
import os
import platform
import time
from dataclasses import replace

import numpy as np

from seetree_appliance.localization.filter import ParticleFilter
from seetree_appliance.localization.params import FilterParams, StartArea
from seetree_appliance.orchard.model import OrchardMap

STAGES = ("motion", "trunk", "orientation", "resample", "convergence")


def _beside_pose_and_observations(orchard_map: OrchardMap, n_obs: int = 3):
    """A pose in the middle alley of the map and the vehicle-frame positions of n_obs trunks."""
    rows = orchard_map.row_numbers
    row = rows[len(rows) // 2]
    axis = orchard_map.row_axes[row]
    d = np.array(axis.direction)
    normal = np.array([-d[1], d[0]])
    mid_s = 0.5 * (axis.start_s_m + axis.end_s_m)
    # Drive along the row with the row on the right (the camera side), 1.3 m from it.
    centre = np.array(axis.origin_xy_m) + d * mid_s + normal * 1.3
    heading = math.atan2(d[1], d[0])
    rel = orchard_map.xy_m - centre
    fwd = rel @ d
    left = rel @ normal
    cand = np.flatnonzero((np.abs(left + 1.3) < 0.3) & (np.abs(fwd) < 1.5))
    cand = cand[np.argsort(np.abs(fwd[cand]))][:n_obs]
    obs_xy = np.column_stack([fwd[cand], left[cand]])
    return centre, heading, obs_xy, orchard_map.width_m[cand], orchard_map.is_post[cand]


def run_filter_bench(orchard_map: OrchardMap, n_particles: int, steps: int, seed: int = 0,
                     warmup_steps: int = 3, progress=None) -> dict:
    rng = np.random.default_rng(seed)
    base = FilterParams()
    params = replace(base, resampling=replace(base.resampling, min_particles=n_particles,
                                              min_particles_converged=n_particles,
                                              max_particles=n_particles))
    pf = ParticleFilter(orchard_map, params, rng)
    centre, heading, obs_xy, obs_w, obs_post = _beside_pose_and_observations(orchard_map)
    area = StartArea(centre[0], centre[1], 30.0, 30.0, heading, heading, math.radians(10), True)
    times = {k: [] for k in STAGES}
    totals = []
    for step in range(warmup_steps + steps):
        pf.initialize(area, n_particles)
        t0 = time.perf_counter()
        pf.predict(0.04, 0.002, 0.1)
        t1 = time.perf_counter()
        pf.weight_trunks(obs_xy, obs_w, obs_post)
        t2 = time.perf_counter()
        pf.weight_orientation(heading)
        t3 = time.perf_counter()
        w = pf.weights()
        masses = pf.kld_masses(w)
        t4 = time.perf_counter()
        pf.check_convergence(w, masses)
        t5 = time.perf_counter()
        pf.resample(w, masses)
        t6 = time.perf_counter()
        if step >= warmup_steps:
            # Weights and the KLD histogram are shared by convergence and resampling; they are
            # booked to resampling, as in the original's order of work.
            for k, v in zip(STAGES, (t1 - t0, t2 - t1, t3 - t2, (t4 - t3) + (t6 - t5), t5 - t4)):
                times[k].append(1000.0 * v)
            totals.append(1000.0 * (t6 - t0))
            if progress:
                progress(1)
    if pf.n_particles != n_particles:
        raise RuntimeError(f"resampling did not hold N: {pf.n_particles} != {n_particles}")
    out = {"particles": n_particles, "steps": steps, "observations": int(len(obs_xy)),
           "step_ms_median": float(np.median(totals)),
           "step_ms_p90": float(np.percentile(totals, 90)),
           "step_ms_min": float(np.min(totals))}
    for k in STAGES:
        out[f"{k}_ms_median"] = float(np.median(times[k]))
    out["machine"] = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                      "cpus_used": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
                      "python": platform.python_version(), "numpy": np.__version__}
    try:
        import numba
        out["machine"]["numba"] = numba.__version__
    except ImportError:  # pragma: no cover
        pass
    return out
