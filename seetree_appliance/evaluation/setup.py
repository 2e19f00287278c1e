"""What an evaluation runs on: simulated drives, or the original system's cached data."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from seetree_appliance.errors import SeeTreeError
from seetree_appliance.evaluation import protocol
from seetree_appliance.evaluation.rundata import RunData
from seetree_appliance.orchard.model import OrchardMap


@dataclass
class EvaluationSetup:
    orchard_map: OrchardMap
    runs: list[RunData]
    tasks: list[protocol.Task]
    config: protocol.ProtocolConfig
    title: str


def simulated(map_path: str, seed: int, starts: int, trials: int, turns: int, traversals: int,
              odometry: tuple[str, ...], scenarios: tuple[str, ...], sim_config_path: str | None = None,
              progress_factory=None, perception=None, workers: int | None = None,
              render_cache: str | None = None, world_map_path: str | None = None,
              gnss_method: str | None = None) -> EvaluationSetup:
    """Simulate the drives behind a map and lay out the paper's trials on them.

    `progress_factory(total, desc)`, when given, returns a context manager with `update(n)`.
    `perception` (a rendered.PerceptionSettings), when given, replaces the observation-level
    detections of the drives the trials use with rendered frames through the perception stack.
    `world_map_path`, when given, is the truth: the world is that map exactly (no simulated
    mapping error), while the filter localizes in `map_path` (e.g. a map built from a drive,
    whose ids differ; trials are scored on poses only), taken into the world map's frame.
    `gnss_method`: the GNSS odometry's motion, "velocity" (the receiver's), "fixes" (the paper's)
    or "blend"; None: odometry.increments.GNSS_DEFAULT_METHOD.
    """
    from dataclasses import replace

    from seetree_appliance.evaluation.simulated import simulate_drives
    from seetree_appliance.odometry.increments import GNSS_DEFAULT_METHOD
    from seetree_appliance.orchard.geojson_io import load_map
    from seetree_appliance.sim.config import SimConfig, load_sim_config

    gnss_method = gnss_method or GNSS_DEFAULT_METHOD
    orchard_map = load_map(map_path)
    sim_config = load_sim_config(sim_config_path) if sim_config_path else SimConfig.default()
    world_map = orchard_map
    if world_map_path is not None:
        world_map = load_map(world_map_path)
        orchard_map = orchard_map.with_frame(world_map.frame)  # one set of metres for world and filter
        # The filter's map carries its own (real) errors against the truth: add no simulated ones.
        sim_config = replace(sim_config, world=replace(sim_config.world, mapping_error_sd_m=0.0))
    in_row = any(s != "turns" for s in scenarios)
    n_turns = turns if "turns" in scenarios else 0
    # Turns only: the traversals are not simulated, but each turn keeps its full-protocol noise.
    if progress_factory is not None:
        with progress_factory((traversals if in_row else 0) + n_turns, "simulating drives") as bar:
            world, runs, sims = simulate_drives(world_map, sim_config, seed, traversals, n_turns,
                                                progress=bar.update, with_traversals=in_row,
                                                gnss_method=gnss_method)
    else:
        world, runs, sims = simulate_drives(world_map, sim_config, seed, traversals, n_turns,
                                            with_traversals=in_row, gnss_method=gnss_method)
    cfg = protocol.ProtocolConfig(starts=starts, trials=trials, turns=turns, odometry=odometry,
                                  scenarios=scenarios, seed=seed)
    # Starts are laid out on the simulated drives' truth (a trunk in view), not on their detections.
    tasks = protocol.build_tasks(orchard_map, runs, cfg)
    title = f"simulated on {map_path}, seed {seed}"
    if world_map_path is not None:
        title = f"filter on {map_path}, world simulated from {world_map_path} (no added mapping error), seed {seed}"
    if gnss_method != GNSS_DEFAULT_METHOD and "gnss" in odometry:
        title += f", GNSS odometry from {gnss_method}"
    if perception is not None:
        from seetree_appliance.evaluation.rendered import render_observations

        needed = {t.run_index for t in tasks}
        total = sum(len(runs[i]) for i in needed)
        desc = f"rendering + perception ({perception.mode})"
        if progress_factory is not None:
            with progress_factory(total, desc) as bar:
                runs, stats = render_observations(world, sims, runs, sim_config, seed, perception,
                                                  world_map_path or map_path, workers, render_cache, needed,
                                                  progress=bar.update)
        else:
            runs, stats = render_observations(world, sims, runs, sim_config, seed, perception,
                                              world_map_path or map_path, workers, render_cache, needed)
        title += (f", observations {perception.mode}"
                  + (f" ({perception.model_path})" if perception.mode == "rendered" else "")
                  + f": {stats.frames} frames, {stats.detections / max(stats.frames, 1):.2f} trunks/frame, "
                    f"median {stats.ms_render_median:.0f} ms render + {stats.ms_perception_median:.0f} ms perception"
                  + (f"; visual source from real {perception.visual_odometry.upper()} VO "
                     f"({100 * stats.vo_failed_frac:.1f} % of steps failed and bridged)"
                     if stats.vo_failed_frac is not None else ""))
    return EvaluationSetup(orchard_map, runs, tasks, cfg, title)


def cached(map_path: str, cached_dir: str, regimen_path: str, trials: int, seed: int) -> EvaluationSetup:
    """The original's test regimen over its cached runs (wheel odometry only)."""
    from seetree_appliance.evaluation.original_format import load_cached_run, load_regimen
    from seetree_appliance.orchard.importers import load_any

    orchard_map = load_any(map_path)
    tests = load_regimen(regimen_path, orchard_map)
    runs: list[RunData] = []
    index: dict[str, int] = {}
    starts, areas = [], []
    for t in tests:
        if t.data_file not in index:
            path = os.path.join(cached_dir, t.data_file + ".json")
            if not os.path.isfile(path):
                raise SeeTreeError(f"regimen {regimen_path}, test {t.name}: cached data {path} not found")
            run, _ = load_cached_run(path, orchard_map, name=t.data_file)
            index[t.data_file] = len(runs)
            runs.append(run)
        ri = index[t.data_file]
        # As the original: seek to start_time, then the next image.
        k0 = int(min(len(runs[ri]) - 1, max(0, np.searchsorted(runs[ri].frame_t_s, t.start_time_s))))
        starts.append((ri, k0))
        areas.append(t.area)
    cfg = protocol.ProtocolConfig(starts=len(tests), trials=trials, turns=0, odometry=("wheel",),
                                  scenarios=("in_row_900", "in_row_100"), seed=seed)
    return EvaluationSetup(orchard_map, runs, protocol.build_regimen_tasks(runs, starts, areas, trials, seed),
                           cfg, f"original cached data {cached_dir}, regimen {regimen_path}")
