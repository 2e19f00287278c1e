"""The fault suite's live input and network scenarios and its bad-file refusals, run once per test
session in one appliance (`faults.run_fault_suite`), for tests/test_faults_inputs.py and
tests/test_faults_network.py to judge their parts."""

from __future__ import annotations

import functools

from seetree_appliance.selftest.faults import run_fault_suite

LIVE_INPUT = ("nmea_fuzz", "shtp_fuzz")
NETWORK = ("network_100_clients", "http_malformed", "http_path_traversal", "control_without_token")
REFUSALS = ("malformed_map", "malformed_config", "wrong_shape_model")


@functools.lru_cache(maxsize=1)
def results() -> dict:
    """scenario name -> ScenarioResult (the live ones share the appliance; the refusals run after)."""
    return {r.scenario: r for r in run_fault_suite(list(LIVE_INPUT + NETWORK + REFUSALS), emit=print)}
