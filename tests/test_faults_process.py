"""Process faults (issue #8, docs/reliability.md): `seetree run` as a child under a stand-in for
systemd's notify socket, two processes for four scenarios: run, kill -9 while recording; restart
from the checkpoint with the simulated vehicle carrying on from where it was; the loop hangs and
the watchdog stops pinging; SIGTERM."""

from __future__ import annotations

import pytest

from seetree_appliance.selftest import process_faults as pf
from seetree_appliance.selftest.faults import run_fault_suite

pytestmark = pytest.mark.faults


@pytest.fixture(scope="module")
def process_results():
    return {r.scenario: r for r in run_fault_suite(list(pf.SCENARIO_NAMES), emit=print)}


def test_kill_9_while_recording_loses_only_the_last_flush(process_results):
    r = process_results["process_kill_9"]
    assert r.survived and not r.data_lost, r.detail
    assert r.localization_kept, r.detail  # a converged checkpoint survived the kill


# Was a known miss (2026-12-13, fifth session): one converged estimate just after the restart
# 0.547-0.552 m off. The 2 m start square let two modes one tree apart pass as one cluster; the
# filter's spread test (convergence.max_sd_m) now holds convergence back until one is left.
def test_a_restart_resumes_from_the_checkpoint_and_is_localized_in_time(process_results):
    r = process_results["process_restart_from_checkpoint"]
    assert r.survived, r.detail
    assert r.localization_kept and r.worst_error_m <= 0.5, (r.worst_error_m, r.detail)
    assert r.recovery_s <= pf.RESTART_LIMIT_S and not r.data_lost, (r.recovery_s, r.detail)


def test_a_hung_loop_stops_the_pings_and_says_why(process_results):
    r = process_results["process_loop_hang"]
    assert r.survived, r.detail
    assert r.localization_kept, r.detail  # no position claimed while hung: NMEA no fix, /healthz 503
    assert not r.data_lost, r.detail  # the recorder went on recording the sensors
    assert "filter loop stalled" in r.detail


def test_sigterm_exits_cleanly_with_the_recording_closed(process_results):
    r = process_results["process_sigterm"]
    assert r.survived and r.localization_kept and not r.data_lost, r.detail
    assert r.recovery_s <= pf.SIGTERM_LIMIT_S


def test_a_moving_vehicle_is_checkpointed_every_move_write_m(tmp_path):
    """The fix the restart scenario led to: with writes only every interval_s (5 s) a kill -9 just
    before the next one left the vehicle 2 m past its checkpoint (0.4 m/s) and the restart
    converged 3.3 m off; now a move of move_write_m (0.5 m) is written too, at most once a second."""
    from types import SimpleNamespace

    from seetree_appliance.orchard.importers import load_any
    from seetree_appliance.runtime.checkpoint import Checkpointer, CheckpointSettings
    from seetree_appliance.selftest.common import REPO_ROOT

    clock = SimpleNamespace(t=100.0)
    c = Checkpointer(load_any(REPO_ROOT / "maps" / "demo_orchard.geojson"),
                     CheckpointSettings(path=str(tmp_path / "pose.json")), monotonic=lambda: clock.t)

    def at(x_m: float, t_s: float) -> bool:
        clock.t = 100.0 + t_s
        est = SimpleNamespace(x_m=x_m, y_m=5.0, heading_rad=0.0, sd_x_m=0.1, sd_y_m=0.1, sd_heading_rad=0.02,
                              converged=True, row=1, tree_id=1)
        return c.offer(est, "wheel_imu")

    assert at(0.0, 0.0)
    assert not at(0.4, 1.0)  # 0.4 m: not yet
    assert at(0.5, 1.25)  # 0.5 m at 0.4 m/s: written, 3.75 s before interval_s
    assert not at(1.5, 1.9)  # far, but within a second of the last write
    assert at(1.5, 2.25) and c.writes == 3
