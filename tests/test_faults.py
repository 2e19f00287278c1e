"""Fault injection against the running appliance (issue #8, first scenarios): `pytest -m faults`.

The whole suite (`seetree selftest faults`, docs/reliability.md) takes a few minutes; here two
scenarios run in one appliance: a wheel-odometry stall (the filter loop must bridge it with
another source) and garbage on the GNSS line (the driver must skip it)."""

from __future__ import annotations

import pytest

from seetree_appliance.cli import main
from seetree_appliance.errors import SeeTreeError
from seetree_appliance.selftest.faults import RECOVERY_LIMIT_S, SCENARIOS, run_fault_suite

pytestmark = pytest.mark.faults


def test_a_wheel_stall_and_gnss_garbage_are_survived_with_localization_kept():
    results = {r.scenario: r for r in run_fault_suite(["wheel_stall", "gnss_garbage"], emit=lambda line: None)}
    for name, r in results.items():
        assert r.survived, (name, r.detail)
        assert not r.data_lost, name
        assert r.localization_kept, (name, r.worst_error_m, r.recovery_s)
        assert r.recovery_s <= RECOVERY_LIMIT_S and r.worst_error_m <= 0.5
    # Bridged, the stall costs little: before bridging it cost 0.85 m and a restart.
    assert results["wheel_stall"].worst_error_m < 0.4


def test_unknown_scenarios_and_the_list(capsys):
    with pytest.raises(SeeTreeError, match="unknown fault scenario"):
        run_fault_suite(["dust_storm"])
    assert main(["selftest", "faults", "--list"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in SCENARIOS)
