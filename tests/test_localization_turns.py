"""Headland turns: with no trees in view the cloud spreads, and it contracts in the next row."""

import math

import numpy as np
import pytest

from seetree_appliance.evaluation.simulated import rundata_from_sim
from seetree_appliance.evaluation.trials import run_trial
from seetree_appliance.localization.filter import ParticleFilter
from seetree_appliance.localization.params import FilterParams, StartArea
from seetree_appliance.orchard.geojson_io import load_map
from seetree_appliance.sim.run import simulate_run
from seetree_appliance.sim.trajectory import headland_turn
from seetree_appliance.sim.world import World


@pytest.fixture(scope="module")
def turn_run():
    m = load_map("maps/demo_orchard.geojson")
    rng = np.random.default_rng(11)
    world = World.from_map(m, rng=rng)
    traj = headland_turn(world, 5, 6, rng, lead_in_m=10.0, lead_out_m=12.0, end=1)
    return m, rundata_from_sim(simulate_run(world, traj, rng=rng), traj.label), traj


@pytest.mark.parametrize("odometry", ["wheel_imu", "gnss"])
def test_cloud_spreads_in_the_headland_and_contracts_in_the_next_row(turn_run, odometry):
    m, run, traj = turn_run
    pf = ParticleFilter(m, FilterParams.for_odometry(odometry), np.random.default_rng(3))
    spread = []

    def snap(k, f):
        w = f.weights()
        mx, my = np.dot(w, f.x), np.dot(w, f.y)
        spread.append(math.sqrt(np.dot(w, (f.x - mx) ** 2 + (f.y - my) ** 2)))

    x0, y0 = run.truth_xy_m[0]
    h0 = float(run.truth_heading_rad[0])
    res = run_trial(pf, run, odometry, StartArea(x0, y0, 1.0, 1.0, h0, h0, math.radians(10), False), 0,
                    "turns", stop_when_converged=False, snapshot=snap)
    spread = np.array(spread)  # weighted spread after frames 1..K-1
    alley = traj.alley[np.clip(np.searchsorted(traj.t_s, run.frame_t_s[1:]), 0, len(traj.t_s) - 1)]
    headland = np.flatnonzero(alley < 0)
    assert len(headland) > 50
    before = spread[max(0, headland[0] - 30):headland[0]].mean()
    peak = spread[headland].max()
    after = spread[-30:].mean()
    print(f"spread before {before:.3f} m, headland peak {peak:.3f} m, in the next row {after:.3f} m")
    # Negative evidence (no trunks where a particle expects them) already keeps the cloud
    # fairly tight in the headland, so the growth is moderate, but it must be there.
    assert peak > 1.3 * before, (before, peak)
    assert after < 0.8 * peak, (peak, after)
    assert res.success and res.error_m < 0.5


def test_an_in_row_trial_ends_before_the_tracking_noise_applies():
    """In-row trials stop at their first convergence, where the tracking terms begin: so the
    protocol's in-row results cannot depend on them (docs/localization.md relies on it)."""
    from dataclasses import replace

    from seetree_appliance.sim.trajectory import row_traversal

    m = load_map("maps/demo_orchard.geojson")
    rng = np.random.default_rng(5)
    world = World.from_map(m, rng=rng)
    traj = row_traversal(world, 7, 1, rng)
    run = rundata_from_sim(simulate_run(world, traj, rng=rng), traj.label)
    k0 = 40
    x0, y0 = run.truth_xy_m[k0]
    h0 = float(run.truth_heading_rad[k0])
    area = StartArea(x0 + 1.5, y0 - 1.0, 10.0, 10.0, h0, h0, math.radians(10), True)
    base = FilterParams.for_odometry("wheel_imu")
    results, tracking = [], []
    for per_m in (None, 0.5):  # 0.5 rad/m would wreck any trial that used it
        params = replace(base, motion=replace(base.motion, tracking_heading_sd_rad_per_m=per_m,
                                              tracking_heading_sd_rad_per_sqrt_s=per_m))
        pf = ParticleFilter(m, params, np.random.default_rng(8))
        results.append(run_trial(pf, run, "wheel_imu", area, k0, "in_row_100"))
        tracking.append(pf.tracking)
    assert results[0].converged and results[0].success, results[0]
    assert tracking == [True, True]
    assert results[0] == results[1]
