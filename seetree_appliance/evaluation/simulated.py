"""Simulated drives for the evaluation: the paper's 12 full-row traversals and 43 turns."""

from __future__ import annotations

import numpy as np

from seetree_appliance.evaluation.rundata import RunData
from seetree_appliance.odometry import increments as odo
from seetree_appliance.orchard.model import OrchardMap
from seetree_appliance.sim.config import SimConfig
from seetree_appliance.sim.run import SimRun, simulate_run
from seetree_appliance.sim.trajectory import TURN, standard_traversals, standard_turns
from seetree_appliance.sim.world import World


def rundata_from_sim(sim: SimRun, name: str, gnss_method: str = odo.GNSS_DEFAULT_METHOD) -> RunData:
    """One drive's frames, truth and odometry increments. `gnss_method` "velocity" (the
    receiver's Doppler velocity), "fixes" (the displacement between fixes, the paper's) or
    "blend" (GNSS_FIX_WEIGHT of the fixes, the rest velocity)."""
    fix_weight = odo.gnss_fix_weight(gnss_method)  # ValueError naming the methods for an unknown one
    f = sim.frames
    t = np.asarray(f.t_s, float)
    truth = sim.truth.sample(t)
    w, imu, g = sim.wheel, sim.imu, sim.gnss
    k = np.clip(np.searchsorted(g.t_s, t, side="right") - 1, 0, len(g.t_s) - 1)
    increments = {
        "wheel": odo.wheel_increments(t, w.t_s, w.v_mps, w.yaw_rate_rps),
        "wheel_imu": odo.wheel_imu_increments(t, w.t_s, w.v_mps, imu.t_s, imu.yaw_rad),
        "gnss": odo.gnss_increments(t, g.t_s, g.x_m, g.y_m, imu.t_s, imu.yaw_rad,
                                    g.velocity_xy_mps[:, 0], g.velocity_xy_mps[:, 1], fix_weight),
        "visual": odo.visual_increments(t, f.vo_forward_m, imu.t_s, imu.yaw_rad),
    }
    return RunData(
        name=name, frame_t_s=t,
        truth_xy_m=np.column_stack([truth["x_m"], truth["y_m"]]),
        truth_heading_rad=truth["heading_rad"], truth_distance_m=truth["distance_m"] - truth["distance_m"][0],
        obs_start=np.asarray(f.obs.offsets, np.int64), obs_xy_m=np.asarray(f.obs.xy_m, float),
        obs_width_m=np.asarray(f.obs.width_m, float), obs_is_post=np.asarray(f.obs.cls) == 1,
        increments=increments, imu_heading_rad=odo.imu_heading_at(t, imu.t_s, imu.yaw_rad),
        gnss_xy_m=np.column_stack([g.x_m[k], g.y_m[k]]),
        kind="turn" if sim.truth.kind == TURN else "in_row")


def simulate_drives(orchard_map: OrchardMap, config: SimConfig | None = None, seed: int = 0,
                    traversals: int = 12, turns: int = 43, progress=None,
                    with_traversals: bool = True,
                    gnss_method: str = odo.GNSS_DEFAULT_METHOD) -> tuple[World, list[RunData], list[SimRun]]:
    """The world behind the map and its drives: `traversals` full rows, then `turns` turns.

    `with_traversals=False` leaves the traversals out but keeps each turn's sensor noise the
    one it has among all `traversals + turns` drives, so a turns-only evaluation sees the same
    drives as the full one. `gnss_method` as `rundata_from_sim`.
    """
    config = config or SimConfig.default()
    root = np.random.default_rng([seed, 7])
    r_world, r_trav, r_turn, r_runs = root.spawn(4)
    world = World.from_map(orchard_map, config, r_world)
    # One noise stream per drive, by its place in the full list (traversals first).
    streams = r_runs.spawn(traversals + turns)
    trajs = []
    if traversals and with_traversals:
        trajs += list(zip(standard_traversals(world, traversals, r_trav), streams[:traversals]))
    if turns:
        trajs += list(zip(standard_turns(world, turns, r_turn), streams[traversals:]))
    sims, runs = [], []
    for i, (traj, r) in enumerate(trajs):
        sim = simulate_run(world, traj, config, r)
        sims.append(sim)
        runs.append(rundata_from_sim(sim, traj.label or f"run {i}", gnss_method))
        if progress:
            progress(1)
    return world, runs, sims
