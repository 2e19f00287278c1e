"""gpsd accepts the appliance's NMEA stream: `gpsd tcp://...` reads it and `gpspipe -w` reports our position.

Needs Debian's gpsd and gpsd-clients (`apt-get install gpsd gpsd-clients`; .ci/run installs
them); skipped, saying so, where they are not installed.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import threading
import time

import pytest

from seetree_appliance.outputs.nmea_server import NmeaServer, NmeaSettings
from seetree_appliance.runtime.status import StatusHub, example_status


def _find(name: str) -> str | None:
    return shutil.which(name) or shutil.which(name, path="/usr/sbin:/usr/bin:/sbin:/bin")


GPSD, GPSPIPE = _find("gpsd"), _find("gpspipe")
pytestmark = pytest.mark.skipif(GPSD is None or GPSPIPE is None,
                                reason="gpsd/gpspipe not installed (apt-get install gpsd gpsd-clients)")

LAT, LON = 46.2805123, -119.6801234


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def nmea_feed():
    """Our NMEA server fed at 20 Hz with a converged, standing-still estimate (so every
    sentence carries exactly LAT, LON: nothing to dead-reckon)."""
    hub = StatusHub()
    server = NmeaServer(hub, NmeaSettings(host="127.0.0.1", port=0)).start()
    stop = threading.Event()

    def publish() -> None:
        seq = 0
        while not stop.is_set():
            seq += 1
            hub.publish(example_status(seq, utc_s=time.time(), lat_deg=LAT, lon_deg=LON, speed_mps=0.0))
            stop.wait(0.05)  # pacing the fake filter, not synchronisation

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    yield server
    stop.set()
    thread.join(2.0)
    server.stop()


@pytest.fixture
def gpsd(nmea_feed, tmp_path):
    """gpsd in the foreground reading our TCP stream; yields its client port. Killed afterwards."""
    port = _free_port()
    cmd = [GPSD, "-N", "-n", "-b", "-D", "1", "-S", str(port), "-F", str(tmp_path / "gpsd.sock"),
           f"tcp://127.0.0.1:{nmea_feed.port}"]
    with open(tmp_path / "gpsd.log", "wb") as log:  # the child keeps its own copy of the descriptor
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
    try:
        _wait_listening(proc, port, tmp_path / "gpsd.log", timeout_s=10.0)
        yield port
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)


def _wait_listening(proc: subprocess.Popen, port: int, log_path, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
            return
        except OSError:
            pass
        try:  # waits on the process: returns early only if gpsd died
            proc.wait(timeout=0.05)
            raise AssertionError(f"gpsd exited with {proc.returncode}: {log_path.read_text(errors='replace')}")
        except subprocess.TimeoutExpired:
            pass
        if time.monotonic() > deadline:
            raise AssertionError(f"gpsd did not listen on {port}: {log_path.read_text(errors='replace')}")


def test_gpsd_reads_the_stream_and_gpspipe_reports_our_position(gpsd, nmea_feed):
    out = subprocess.run([GPSPIPE, "-w", "-n", "25", f"127.0.0.1:{gpsd}"], capture_output=True, text=True,
                         timeout=20.0, check=False)
    assert out.returncode == 0, out.stderr
    reports = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    # gpsd names the driver in its DEVICES list when it has already identified the stream, else
    # in the DEVICE report it sends once it has (a fresh-clone CI run connected in between).
    drivers = {d.get("driver") for r in reports if r.get("class") == "DEVICES" for d in r.get("devices", [])}
    drivers |= {r.get("driver") for r in reports if r.get("class") == "DEVICE"}
    assert "NMEA0183" in drivers, out.stdout
    tpvs = [r for r in reports if r.get("class") == "TPV" and "lat" in r]
    assert tpvs, out.stdout
    tpv = tpvs[-1]
    assert abs(tpv["lat"] - LAT) < 1e-7 and abs(tpv["lon"] - LON) < 1e-7, tpv
    assert tpv["mode"] == 2, tpv  # 2D: the appliance estimates no altitude
    assert tpv.get("status") == 5, tpv  # gpsd's "dead reckoning" status: our GGA quality 6
    assert tpv["track"] == pytest.approx(32.0)
    atts = [r for r in reports if r.get("class") == "ATT"]
    assert atts and atts[-1]["heading"] == pytest.approx(32.0)  # from HDT
    gsts = [r for r in reports if r.get("class") == "GST"]
    assert gsts and gsts[-1]["lat"] == pytest.approx(0.07) and gsts[-1]["lon"] == pytest.approx(0.08)
