"""`seetree run` under a stand-in for systemd: READY=1, STATUS=, WATCHDOG=1 only while healthy,
and SIGTERM (issue #5, "systemd")."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from notify_harness import notify_socket  # noqa: F401  (the fixture)

from seetree_appliance.runtime.recording_reader import read_recording

REPO = Path(__file__).resolve().parents[1]
HANG_AFTER_S = 14.0


def _config(tmp_path: Path, segment_s: float = 60.0) -> Path:
    text = (REPO / "seetree_appliance/data/configs/laptop-sim.toml").read_text()
    text = text.replace('path = "maps/demo_orchard.geojson"', f'path = "{REPO / "maps/demo_orchard.geojson"}"')
    text = text.replace('model = "models/trunks.onnx"', f'model = "{REPO / "models/trunks.onnx"}"')
    text = text.replace('directory = "out/recordings"', f'directory = "out/recordings"\nsegment_s = {segment_s}\n'
                                                          f'max_total_mb = 4096.0')
    # the product default: only the camera must be fresh (an IMU that is late to answer is not a hang)
    text += "\n[watchdog]\nloop_stale_s = 1.0\n"
    text = text.replace("port = 10110", "port = 0").replace("port = 8080", "port = 0")  # free ports
    path = tmp_path / "seetree.toml"
    path.write_text(text)
    return path


def test_ready_status_and_watchdog_then_no_pings_once_the_loop_hangs_then_sigterm(notify_socket, tmp_path):
    env = notify_socket.child_env(watchdog_usec=1_000_000)  # pings every 0.5 s
    env["SEETREE_FAULT_HANG_LOOP_AFTER_S"] = str(HANG_AFTER_S)
    started = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "seetree_appliance.cli", "run", "--config",
                             str(_config(tmp_path)), "--quiet"], env=env, cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        ready = notify_socket.wait_for("READY", "1", timeout_s=60)
        assert ready.pid == proc.pid
        pings = notify_socket.wait_count("WATCHDOG", "1", 5, timeout_s=20, after=ready.t)
        gaps = notify_socket.intervals(pings)
        assert max(gaps) < 1.0, gaps  # inside WatchdogSec
        assert notify_socket.matching("STATUS")
        # The loop hangs: the watchdog says why in STATUS= and stops pinging for good. (Only
        # messages after the injected hang count, and a stall the loop recovers from is not the
        # hang: a first-run numba compile can stall it briefly.)
        after = started + HANG_AFTER_S
        deadline = time.monotonic() + HANG_AFTER_S + 30
        while True:
            stopped = notify_socket.wait_for("STATUS", None, timeout_s=max(0.1, deadline - time.monotonic()),
                                             after=after, where=lambda m: "filter loop" in m.get("STATUS"))
            try:
                notify_socket.assert_silent("WATCHDOG", "1", for_s=2.0, after=stopped.t)
                break
            except AssertionError:
                assert time.monotonic() < deadline, "the pings never stopped after the injected hang"
                after = stopped.t
        assert proc.poll() is None  # systemd would kill it now; the process itself lives on
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=5)
        assert proc.returncode == 0, out
        assert notify_socket.matching("STOPPING", "1")
        assert "summary:" in out
        # the recording was closed: complete segments only, no .part left, and they read back
        recordings = tmp_path / "out" / "recordings"
        assert list(recordings.glob("*.mcap")) and not list(recordings.glob("*.part"))
        reader = read_recording(recordings)
        assert sum(1 for _ in reader) > 0 and reader.report()["complete"]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_kill_9_leaves_every_earlier_segment_readable(notify_socket, tmp_path):
    env = notify_socket.child_env(watchdog_usec=1_000_000)  # a ping every 0.5 s to wake the wait below
    proc = subprocess.Popen([sys.executable, "-m", "seetree_appliance.cli", "run", "--config",
                             str(_config(tmp_path, segment_s=2.0)), "--quiet"], env=env, cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    recordings = tmp_path / "out" / "recordings"
    try:
        ready = notify_socket.wait_for("READY", "1", timeout_s=60)
        # Three segments closed (renamed to .mcap) while it records: look again at each watchdog ping.
        deadline = time.monotonic() + 60
        while len(list(recordings.glob("*.mcap"))) < 3:
            assert time.monotonic() < deadline, "no three closed segments within 60 s"
            notify_socket.wait_for("WATCHDOG", "1", timeout_s=5, after=notify_socket.snapshot()[-1].t)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    closed = sorted(recordings.glob("*.mcap"))
    assert len(closed) >= 3
    for seg in closed:
        reader = read_recording(seg)
        assert sum(1 for _ in reader) > 0 and reader.report()["complete"], seg
    # and the directory as a whole reads, the cut segment up to its last complete chunk
    reader = read_recording(recordings)
    assert sum(1 for _ in reader) > 0
