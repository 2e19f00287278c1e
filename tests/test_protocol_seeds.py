"""A subset of `seetree eval` (some odometry sources, some scenarios, in any order) reruns exactly
the full protocol's trials: a trial's seed and start area do not depend on what else was chosen."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from seetree_appliance.evaluation import ODOMETRY_ORDER, protocol
from seetree_appliance.evaluation.simulated import simulate_drives
from seetree_appliance.orchard.importers import load_any

MAP_PATH = Path(__file__).resolve().parents[1] / "maps" / "demo_orchard.geojson"


@pytest.fixture(scope="module")
def drives():
    orchard_map = load_any(str(MAP_PATH))
    _, runs, _ = simulate_drives(orchard_map, None, 3, traversals=2, turns=2)
    return orchard_map, runs


def _by_key(tasks):
    return {(t.scenario, t.odometry, t.start_id, t.trial): t for t in tasks}


@pytest.mark.parametrize("odometry, scenarios", [
    (("gnss",), ("turns",)),
    (("visual", "wheel"), ("in_row_100", "in_row_900")),
    (("wheel_imu",), ("in_row_900",)),
])
def test_a_subset_has_the_full_protocols_seeds_and_areas(drives, odometry, scenarios):
    orchard_map, runs = drives
    full = protocol.ProtocolConfig(starts=3, trials=2, turns=2, odometry=ODOMETRY_ORDER, seed=5)
    part = protocol.ProtocolConfig(starts=3, trials=2, turns=2, odometry=odometry, scenarios=scenarios, seed=5)
    full_tasks = _by_key(protocol.build_tasks(orchard_map, runs, full))
    part_tasks = _by_key(protocol.build_tasks(orchard_map, runs, part))
    assert part_tasks and set(part_tasks) < set(full_tasks)
    assert {k[0] for k in part_tasks} == set(scenarios) and {k[1] for k in part_tasks} == set(odometry)
    for key, task in part_tasks.items():
        assert task == full_tasks[key], key
    # and the seeds tell the trials apart
    assert len({t.seed for t in full_tasks.values()}) == len(full_tasks)


def test_a_turns_only_evaluation_simulates_the_full_runs_turns():
    """The sensor noise of each drive is drawn by its place among all drives, so leaving out
    the traversals (`--scenarios turns`) does not change the turns' odometry or detections."""
    orchard_map = load_any(str(MAP_PATH))
    _, full, _ = simulate_drives(orchard_map, None, 3, traversals=2, turns=2)
    _, turns_only, _ = simulate_drives(orchard_map, None, 3, traversals=2, turns=2, with_traversals=False)
    full_turns = [r for r in full if r.kind == "turn"]
    assert [r.kind for r in turns_only] == ["turn", "turn"] and len(full_turns) == 2
    for a, b in zip(full_turns, turns_only):
        assert a.name == b.name
        for source in a.increments:
            assert np.array_equal(a.increments[source].distance_m, b.increments[source].distance_m), source
        assert np.array_equal(a.observations(len(a) // 2)[0], b.observations(len(b) // 2)[0])
