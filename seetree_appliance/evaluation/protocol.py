"""The paper's evaluation protocol (§4.3 of the reference) over a set of drives.

- In-row: `starts` start locations spread over the full-row traversals, `trials` trials each,
  per odometry source, from a 30 m x 30 m (900 m2) area containing the start and from a
  10 m x 10 m (100 m2) area around the first GNSS reading, headings within +/-5 degrees of the
  row direction in both directions. Stops at convergence; correct within 0.5 m.
- Turns: `turns` headland turns x `trials`, from a tight cluster at the known start,
  correct when the estimate at the end of the turn is within 0.5 m.

Trials run in worker processes (fork), each with its own filter and a seed derived from the
trial's identity, so results do not depend on the number of workers.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
from dataclasses import dataclass, field, replace

import numpy as np

from seetree_appliance.evaluation import ODOMETRY_ORDER
from seetree_appliance.evaluation.rundata import RunData
from seetree_appliance.evaluation.trials import TrialResult, run_trial, summarize
from seetree_appliance.localization.filter import ParticleFilter
from seetree_appliance.localization.params import FilterParams, StartArea
from seetree_appliance.odometry.increments import ODOMETRY_SOURCES
from seetree_appliance.orchard.model import OrchardMap
from seetree_appliance.orchard.nearest import GridIndex

SCENARIOS = ("in_row_900", "in_row_100", "turns")
# A trial's seed holds its scenario's index in SCENARIOS and its source's in ODOMETRY_ORDER,
# not their place in the chosen subset: `--odometry gnss` or `--scenarios turns` reruns exactly
# the full protocol's trials.


@dataclass(frozen=True)
class ProtocolConfig:
    starts: int = 40
    trials: int = 20
    turns: int = 43
    odometry: tuple[str, ...] = ODOMETRY_SOURCES
    scenarios: tuple[str, ...] = SCENARIOS
    seed: int = 0
    large_area_side_m: float = 30.0
    small_area_side_m: float = 10.0
    heading_range_rad: float = math.radians(10.0)  # +/-5 degrees
    turn_area_side_m: float = 1.0
    turn_heading_range_rad: float = math.radians(10.0)
    # Starts leave at least this much row ahead, so a trial can converge before the row ends.
    min_distance_ahead_m: float = 45.0


@dataclass(frozen=True)
class Task:
    scenario: str
    odometry: str
    run_index: int
    start_frame: int
    start_id: int
    trial: int
    area: StartArea
    seed: tuple[int, ...]


@dataclass
class ProtocolResult:
    config: ProtocolConfig
    trials: list[TrialResult] = field(default_factory=list)

    def table(self) -> list[dict]:
        rows = []
        for scenario in self.config.scenarios:
            for odometry in self.config.odometry:
                sel = [t for t in self.trials if t.scenario == scenario and t.odometry == odometry]
                if not sel:
                    continue
                s = summarize(sel)
                if scenario == "turns":
                    s["distance_mean_m"] = s["distance_sd_m"] = None
                rows.append({"odometry": odometry, "scenario": scenario, **s})
        return rows


def _row_heading_at(orchard_map: OrchardMap, heading_rad: float) -> float:
    """The row direction nearest to a heading (rows run both ways)."""
    axis = next(iter(orchard_map.row_axes.values()))
    h = axis.heading_rad
    if math.cos(heading_rad - h) < 0:
        h += math.pi
    return h


def _in_row_starts(runs: list[RunData], cfg: ProtocolConfig, rng: np.random.Generator) -> list[tuple[int, int]]:
    in_row = [i for i, r in enumerate(runs) if r.kind == "in_row"]
    starts = []
    for s in range(cfg.starts):
        ri = in_row[s % len(in_row)]
        run = runs[ri]
        total = run.truth_distance_m[-1]
        latest = max(0.0, total - cfg.min_distance_ahead_m)
        d0 = rng.uniform(0.0, latest)
        starts.append((ri, int(np.searchsorted(run.truth_distance_m, d0))))
    return starts


def build_tasks(orchard_map: OrchardMap, runs: list[RunData], cfg: ProtocolConfig) -> list[Task]:
    rng = np.random.default_rng([cfg.seed, 1])
    tasks: list[Task] = []
    starts = _in_row_starts(runs, cfg, rng) if any(r.kind == "in_row" for r in runs) else []
    turn_runs = [i for i, r in enumerate(runs) if r.kind == "turn"][: cfg.turns]
    for scenario in cfg.scenarios:
        si = SCENARIOS.index(scenario)
        if scenario == "turns":
            entries = [(ri, 0) for ri in turn_runs]
        else:
            entries = starts
        for start_id, (ri, k0) in enumerate(entries):
            run = runs[ri]
            truth = run.truth_xy_m[k0]
            heading = float(run.truth_heading_rad[k0])
            row_h = _row_heading_at(orchard_map, heading)
            if scenario == "in_row_900":
                side = cfg.large_area_side_m
                # The area contains the start but is not centred on it (drawn once per start).
                off = rng.uniform(-0.5, 0.5, 2) * (side - 2.0)
                c, s = math.cos(row_h), math.sin(row_h)
                centre = truth - np.array([c * off[0] - s * off[1], s * off[0] + c * off[1]])
                area = StartArea(centre[0], centre[1], side, side, row_h, row_h, cfg.heading_range_rad, True)
            elif scenario == "in_row_100":
                if run.gnss_xy_m is None:
                    continue
                g = run.gnss_xy_m[k0]
                side = cfg.small_area_side_m
                area = StartArea(g[0], g[1], side, side, row_h, row_h, cfg.heading_range_rad, True)
            else:
                side = cfg.turn_area_side_m
                area = StartArea(truth[0], truth[1], side, side, heading, heading,
                                 cfg.turn_heading_range_rad, False)
            for odometry in cfg.odometry:
                if odometry not in run.increments:
                    continue
                oi = ODOMETRY_ORDER.index(odometry)
                for t in range(cfg.trials):
                    tasks.append(Task(scenario, odometry, ri, k0, start_id, t, area,
                                      (cfg.seed, si, oi, start_id, t)))
    return tasks


# Worker state, inherited through fork: the map, its grid and the drives are built once.
_SHARED: dict = {}


def _worker_filter(odometry: str) -> ParticleFilter:
    cache = _SHARED.setdefault("filters", {})
    if odometry not in cache:
        params = _SHARED["params"](odometry)
        cache[odometry] = ParticleFilter(_SHARED["map"], params, np.random.default_rng(0), grid=_SHARED["grid"])
    return cache[odometry]


def _run_task(task: Task) -> TrialResult:
    runs: list[RunData] = _SHARED["runs"]
    pf = _worker_filter(task.odometry)
    pf.rng = np.random.default_rng(list(task.seed))
    run = runs[task.run_index]
    turn = task.scenario == "turns"
    res = run_trial(pf, run, task.odometry, task.area, task.start_frame, task.scenario, task.trial,
                    stop_when_converged=not turn)
    return replace(res, start_id=task.start_id)


def default_params(odometry: str) -> FilterParams:
    return FilterParams.for_odometry(odometry)


def run_tasks(orchard_map: OrchardMap, runs: list[RunData], tasks: list[Task], cfg: ProtocolConfig,
              workers: int | None = None, progress=None, params_for=default_params) -> ProtocolResult:
    """Run the trials, in worker processes when workers > 1."""
    _SHARED.clear()
    _SHARED.update(map=orchard_map, grid=GridIndex.build(orchard_map.xy_m), runs=runs, params=params_for)
    result = ProtocolResult(cfg)
    workers = workers or os.cpu_count() or 1
    try:
        if workers <= 1 or len(tasks) <= 1:
            for t in tasks:
                result.trials.append(_run_task(t))
                if progress:
                    progress(1)
        else:
            ctx = mp.get_context("fork")
            with ctx.Pool(workers) as pool:
                for res in pool.imap_unordered(_run_task, tasks, chunksize=2):
                    result.trials.append(res)
                    if progress:
                        progress(1)
    finally:
        _SHARED.clear()
    key = {s: i for i, s in enumerate(SCENARIOS)}
    okey = {o: i for i, o in enumerate(ODOMETRY_SOURCES)}
    result.trials.sort(key=lambda r: (key[r.scenario], okey[r.odometry], r.start_id, r.trial))
    return result


def run_protocol(orchard_map: OrchardMap, runs: list[RunData], cfg: ProtocolConfig,
                 workers: int | None = None, progress=None, params_for=default_params) -> ProtocolResult:
    return run_tasks(orchard_map, runs, build_tasks(orchard_map, runs, cfg), cfg, workers, progress, params_for)


def regimen_scenario(area: StartArea) -> str:
    """The original's regimen starts are labelled by their size: large (the 900 m2 protocol)
    or small (the 100 m2 protocol)."""
    return "in_row_900" if area.area_m2 >= 300.0 else "in_row_100"


def build_regimen_tasks(runs: list[RunData], start_frames: list[tuple[int, int]], areas: list[StartArea],
                        trials: int, seed: int = 0) -> list[Task]:
    """Tasks for the original's test regimen: (run index, start frame) and area per test."""
    tasks = []
    for start_id, ((ri, k0), area) in enumerate(zip(start_frames, areas)):
        for t in range(trials):
            tasks.append(Task(regimen_scenario(area), "wheel", ri, k0, start_id, t, area,
                              (seed, 9, 0, start_id, t)))
    return tasks


def count_tasks(orchard_map, runs, cfg) -> int:
    return len(build_tasks(orchard_map, runs, cfg))
