"""NMEA output: the sentences (pynmea2 round trip, checksums, quality 6) and the TCP/serial server."""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import select
import socket
import threading
import time

import pynmea2
import pytest

from seetree_appliance.errors import ConfigError
from seetree_appliance.outputs import nmea
from seetree_appliance.outputs.nmea_server import NmeaServer, NmeaSettings
from seetree_appliance.runtime.status import StatusHub, example_status
from seetree_appliance.sensors.gnss_nmea import KNOTS_TO_MPS, EpochMerger


def parse_all(lines):
    return {line[3:6]: pynmea2.parse(line, check=True) for line in lines}


# -- sentences ----------------------------------------------------------------------------------
def test_every_sentence_has_a_valid_checksum_and_fits_nmea_length():
    for status in (example_status(), example_status(converged=False),
                   example_status(lat_deg=-33.9249999999, lon_deg=151.2093333333, speed_mps=-2.5)):
        for line in nmea.sentences(status):
            body, star, given = line[1:].rpartition("*")
            assert line.startswith("$") and star == "*"
            assert given == nmea.checksum(body)
            assert len(line) + 2 <= 82  # NMEA 0183's limit, CR LF included
            pynmea2.parse(line, check=True)  # raises on a bad checksum


def test_converged_sentences_round_trip_through_pynmea2():
    status = example_status(7, utc_s=1_765_000_123.456)
    msgs = parse_all(nmea.sentences(status))
    assert set(msgs) == {"GGA", "RMC", "VTG", "HDT", "GST"}
    gga, rmc, vtg, hdt, gst = (msgs[k] for k in ("GGA", "RMC", "VTG", "HDT", "GST"))
    assert gga.talker == "GP" and gga.gps_qual == 6 and int(gga.num_sats) == 12
    assert abs(gga.latitude - status.lat_deg) < 1e-9 and abs(gga.longitude - status.lon_deg) < 1e-9
    assert abs(rmc.latitude - status.lat_deg) < 1e-9 and abs(rmc.longitude - status.lon_deg) < 1e-9
    assert gga.timestamp.strftime("%H%M%S.%f")[:9] == "054843.46"  # 05:46:40 + 123.456 s, rounded to 0.01 s
    assert rmc.datestamp.isoformat() == "2025-12-06"
    assert rmc.status == "A" and rmc.mode_indicator == "E"
    assert float(gga.horizontal_dil) == pytest.approx(math.hypot(0.08, 0.07), abs=0.05)
    assert rmc.spd_over_grnd * KNOTS_TO_MPS == pytest.approx(0.9, abs=1e-3)
    assert rmc.true_course == pytest.approx(32.0) and float(vtg.true_track) == pytest.approx(32.0)
    assert float(vtg.spd_over_grnd_kmph) / 3.6 == pytest.approx(0.9, abs=1e-3) and vtg.faa_mode == "E"
    assert float(hdt.heading) == pytest.approx(32.0)
    assert gst.std_dev_latitude == pytest.approx(0.07) and gst.std_dev_longitude == pytest.approx(0.08)


def test_the_projects_own_gnss_parser_reads_our_sentences_as_a_quality_6_fix():
    status = example_status(3)
    merger = EpochMerger()
    fixes = []
    for line in nmea.sentences(status):
        fixes += merger.feed(line.encode() + b"\r\n", receipt_s=1.0, now_mono=1.0)
    fixes += [f for f in [merger.poll_idle(10.0)] if f is not None]
    assert len(fixes) == 1
    fix = fixes[0]
    assert fix.fix_quality == 6 and fix.satellites == 12
    assert abs(fix.lat_deg - status.lat_deg) < 1e-9 and abs(fix.lon_deg - status.lon_deg) < 1e-9
    assert fix.speed_mps == pytest.approx(0.9, abs=1e-3) and fix.course_deg == pytest.approx(32.0)
    assert fix.lat_sd_m == pytest.approx(0.07) and fix.lon_sd_m == pytest.approx(0.08)


@pytest.mark.parametrize("lat,lon", [(46.2805123, -119.6801234), (-33.86881234, 151.20929876),
                                     (0.0, 0.0), (45.99999999999, -0.00000000001), (-89.5, 179.99999999)])
def test_positions_keep_seven_decimals_of_minutes_in_every_hemisphere(lat, lon):
    msgs = parse_all(nmea.sentences(example_status(lat_deg=lat, lon_deg=lon)))
    for kind in ("GGA", "RMC"):
        assert abs(msgs[kind].latitude - lat) < 1e-9 and abs(msgs[kind].longitude - lon) < 1e-9
        minutes = msgs[kind].lat.split(".")
        assert len(minutes[1]) == 7 and int(minutes[0][2:]) < 60


def test_time_rounds_to_centiseconds_across_a_minute():
    assert nmea.time_fields(1_765_000_019.996) == ("054700.00", "061225")
    assert nmea.time_fields(None) == ("", "")


def test_not_converged_is_no_fix_with_empty_fields():
    for status in (example_status(converged=False, state="localizing"), example_status(lat_deg=None, lon_deg=None)):
        msgs = parse_all(nmea.sentences(status))
        assert msgs["GGA"].gps_qual == 0 and msgs["GGA"].lat == "" and msgs["GGA"].lon == ""
        assert msgs["GGA"].timestamp is not None  # the time still runs
        assert msgs["RMC"].status == "V" and msgs["RMC"].mode_indicator == "N" and msgs["RMC"].lat == ""
        assert msgs["VTG"].faa_mode == "N" and msgs["VTG"].true_track is None
        assert float(msgs["HDT"].heading) == pytest.approx(32.0)  # the IMU heading is still valid
        assert msgs["GST"].std_dev_latitude is None


def test_missing_values_give_empty_fields_not_errors():
    status = example_status(utc_s=None, heading_true_deg=None, speed_mps=None, sd_x_m=None, sd_y_m=None)
    msgs = parse_all(nmea.sentences(status))
    assert msgs["GGA"].timestamp is None and msgs["RMC"].datestamp is None
    assert float(msgs["GGA"].horizontal_dil) == 99.9
    assert msgs["RMC"].spd_over_grnd is None and msgs["RMC"].true_course is None
    assert msgs["HDT"].heading is None
    assert abs(msgs["GGA"].latitude - status.lat_deg) < 1e-9


def test_reversing_turns_the_course_round_and_writes_the_speed_unsigned():
    msgs = parse_all(nmea.sentences(example_status(speed_mps=-1.0, heading_true_deg=350.0)))
    assert msgs["RMC"].true_course == pytest.approx(170.0)
    assert msgs["RMC"].spd_over_grnd * KNOTS_TO_MPS == pytest.approx(1.0, abs=1e-3)
    assert float(msgs["HDT"].heading) == pytest.approx(350.0)


def test_talker_quality_and_sentence_choice():
    lines = nmea.sentences(example_status(), talker="GN", quality=1, types=("RMC", "GGA"))
    assert [line[:6] for line in lines] == ["$GNRMC", "$GNGGA"]
    msgs = parse_all(lines)
    assert msgs["GGA"].gps_qual == 1 and msgs["RMC"].mode_indicator == "A"
    with pytest.raises(ValueError, match="talker"):
        nmea.sentences(example_status(), talker="gp")
    with pytest.raises(ValueError, match="quality"):
        nmea.sentences(example_status(), quality=3)
    with pytest.raises(ValueError, match="unknown sentence"):
        nmea.sentences(example_status(), types=("GSV",))


def test_dead_reckoning_moves_along_the_heading_at_the_speed():
    status = example_status(speed_mps=2.0, heading_true_deg=90.0)
    later = nmea.dead_reckon(status, 0.5)
    assert later.utc_s == pytest.approx(status.utc_s + 0.5)
    east_m = math.radians(later.lon_deg - status.lon_deg) * nmea.EARTH_RADIUS_M * math.cos(math.radians(status.lat_deg))
    assert east_m == pytest.approx(1.0, rel=1e-6) and later.lat_deg == pytest.approx(status.lat_deg, abs=1e-12)
    assert nmea.dead_reckon(example_status(converged=False), 0.5).lat_deg == status.lat_deg


# -- settings -----------------------------------------------------------------------------------
def test_settings_defaults_and_validation():
    s = NmeaSettings()
    assert s.port == 10110 and s.talker == "GP" and s.quality == 6 and s.min_rate_hz >= 10
    assert s.sentence_types == ("GGA", "RMC", "VTG", "HDT", "GST")
    cases = [(dict(port=70000), "port"), (dict(quality=3), "quality"), (dict(talker="G1"), "talker"),
             (dict(sentences="GGA,GSV"), "sentences"), (dict(sentences="VTG,HDT"), "sentences"),
             (dict(min_rate_hz=20.0, max_rate_hz=10.0), "max_rate_hz"), (dict(satellites=2), "satellites"),
             (dict(port="10110"), "port")]
    for kwargs, key in cases:
        with pytest.raises(ConfigError) as info:
            NmeaSettings(**kwargs)
        assert info.value.section == "nmea_output" and info.value.key == key, kwargs
    with pytest.raises(ConfigError, match="appliance.toml") as info:
        NmeaSettings.from_mapping({"prot": 1}, "appliance.toml")
    assert info.value.key == "prot" and "did you mean 'port'" in str(info.value)
    assert NmeaSettings.from_mapping({"port": 2000, "uere_m": 2}, "x.toml").uere_m == 2.0


# -- the server -----------------------------------------------------------------------------------
class Publisher:
    """Publishes example snapshots on a hub at a fixed rate in a thread (pacing only)."""

    def __init__(self, hub: StatusHub, rate_hz: float) -> None:
        self.hub, self.period = hub, 1.0 / rate_hz
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        seq = 0
        while not self.stop_event.is_set():
            seq += 1
            self.hub.publish(example_status(seq, utc_s=1_765_000_000.0 + seq * self.period))
            self.stop_event.wait(self.period)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop_event.set()
        self.thread.join(2.0)


@contextlib.contextmanager
def nmea_server(hub, **settings):
    server = NmeaServer(hub, NmeaSettings(host="127.0.0.1", port=0, **settings)).start()
    try:
        yield server
    finally:
        server.stop()


def connect(server, rcvbuf: int | None = None) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    if rcvbuf is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.settimeout(5.0)
    sock.connect(("127.0.0.1", server.port))
    return sock


def receive_lines(socks, duration_s: float):
    """{sock: [(receipt time, line)]} for every whole line read within `duration_s`."""
    out = {s: [] for s in socks}
    bufs = {s: b"" for s in socks}
    end = time.monotonic() + duration_s
    while (remaining := end - time.monotonic()) > 0:
        readable, _, _ = select.select(list(socks), [], [], remaining)
        now = time.monotonic()
        for s in readable:
            data = s.recv(65536)
            if not data:
                raise AssertionError("server closed a client that should be served")
            *lines, bufs[s] = (bufs[s] + data).split(b"\r\n")
            out[s] += [(now, line.decode("ascii")) for line in lines]
    return out


def gga_times(lines):
    return [t for t, line in lines if line[3:6] == "GGA"]


def test_three_clients_each_get_every_sentence_at_10_hz_or_more():
    hub = StatusHub()
    with nmea_server(hub) as server, Publisher(hub, 25.0):
        socks = [connect(server) for _ in range(3)]
        try:
            assert server.wait_until(lambda st: st["clients"] == 3, 5.0)
            got = receive_lines(socks, 1.2)
        finally:
            for s in socks:
                s.close()
    for lines in got.values():
        times = gga_times(lines)
        assert len(times) >= 12, len(times)  # 1.2 s at >= 10 Hz (publishing at 25 Hz: ~24 of them)
        span = times[-1] - times[0]
        assert (len(times) - 1) / span >= 10.0
        kinds = [line[3:6] for _, line in lines]
        assert {"GGA", "RMC", "VTG", "HDT", "GST"} <= set(kinds)
        for _, line in lines:
            pynmea2.parse(line, check=True)
        quals = {pynmea2.parse(line).gps_qual for _, line in lines if line[3:6] == "GGA"}
        assert quals == {6}


def test_a_slower_filter_is_repeated_at_the_rate_floor_dead_reckoned_then_no_fix():
    hub = StatusHub()
    with nmea_server(hub, min_rate_hz=10.0, stale_after_s=0.6) as server:
        sock = connect(server)
        try:
            assert server.wait_until(lambda st: st["clients"] == 1, 5.0)
            hub.publish(example_status(1, speed_mps=2.0, heading_true_deg=0.0))  # one snapshot, then silence
            got = receive_lines([sock], 1.2)[sock]
        finally:
            sock.close()
    ggas = [(t, pynmea2.parse(line)) for t, line in got if line[3:6] == "GGA"]
    fresh = [(t, m) for t, m in ggas if m.gps_qual == 6]
    stale = [(t, m) for t, m in ggas if m.gps_qual == 0]
    assert len(fresh) >= 5 and len(stale) >= 3, (len(fresh), len(stale))
    assert [m.gps_qual for _, m in ggas] == [6] * len(fresh) + [0] * len(stale)  # never back to a fix
    gaps = [b - a for (a, _), (b, _) in itertools.pairwise(ggas)]
    assert max(gaps) < 0.3 and (len(ggas) - 1) / (ggas[-1][0] - ggas[0][0]) >= 9.5
    stamps = [m.timestamp for _, m in ggas]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)  # gpsd drops repeated GGA times
    lats = [m.latitude for _, m in fresh]
    assert lats == sorted(lats) and lats[-1] > lats[0]  # driving north at 2 m/s


def test_a_slow_client_is_dropped_without_delaying_the_others():
    hub = StatusHub()
    with nmea_server(hub, max_rate_hz=100.0, client_buffer_bytes=2048, socket_send_buffer_bytes=4096,
                     client_stall_s=0.5) as server, Publisher(hub, 100.0):
        slow = connect(server, rcvbuf=4096)  # never reads
        fast = [connect(server) for _ in range(2)]
        try:
            assert server.wait_until(lambda st: st["clients"] == 3, 5.0)
            got = receive_lines(fast, 1.0)
            assert server.wait_until(lambda st: st["dropped_slow"] + st["dropped_stalled"] == 1, 10.0)
            got2 = receive_lines(fast, 0.5)
            stats = server.stats()
        finally:
            for s in [slow, *fast]:
                s.close()
    assert stats["clients"] == 2
    for s in fast:
        times = gga_times(got[s] + got2[s])
        assert len(times) >= 10
        assert max(b - a for a, b in itertools.pairwise(times)) < 0.5  # a blocking send would stall them


def test_the_client_cap_closes_one_client_too_many():
    hub = StatusHub()
    with nmea_server(hub, max_clients=2) as server, Publisher(hub, 20.0):
        socks = [connect(server) for _ in range(2)]
        try:
            assert server.wait_until(lambda st: st["clients"] == 2, 5.0)
            extra = connect(server)
            extra.settimeout(5.0)
            try:
                assert extra.recv(100) == b""  # accepted and closed at once
            except ConnectionResetError:
                pass
            extra.close()
            assert server.stats()["rejected"] == 1
            got = receive_lines(socks, 0.5)
            assert all(len(gga_times(lines)) >= 3 for lines in got.values())
        finally:
            for s in socks:
                s.close()


def test_clients_that_leave_and_send_junk_do_not_disturb_the_server():
    hub = StatusHub()
    with nmea_server(hub) as server, Publisher(hub, 20.0):
        noisy = connect(server)
        noisy.sendall(b"?WATCH={}\r\n" * 100)
        gone = connect(server)
        gone.close()
        try:
            got = receive_lines([noisy], 0.5)[noisy]
            assert len(gga_times(got)) >= 3
            assert server.wait_until(lambda st: st["clients"] == 1 and st["bytes_received"] >= 1100, 5.0)
        finally:
            noisy.close()


def test_stop_closes_the_clients_promptly():
    hub = StatusHub()
    server = NmeaServer(hub, NmeaSettings(host="127.0.0.1", port=0)).start()
    hub.publish(example_status(1))
    sock = connect(server)
    assert server.wait_until(lambda st: st["clients"] == 1, 5.0)
    t0 = time.monotonic()
    server.stop()
    server.stop()  # idempotent
    sock.settimeout(2.0)
    try:
        while sock.recv(65536):
            pass
    except ConnectionResetError:
        pass
    assert time.monotonic() - t0 < 1.0
    sock.close()
    hub.publish(example_status(2))  # no subscriber left to fail
    assert hub.subscriber_errors == 0


def test_serial_output_to_a_pty():
    master, slave = os.openpty()
    path = os.ttyname(slave)
    hub = StatusHub()
    try:
        with nmea_server(hub, serial_port=path, serial_baud=115200) as server, Publisher(hub, 20.0):
            buf = b""
            deadline = time.monotonic() + 5.0
            while buf.count(b"GGA") < 3 and time.monotonic() < deadline:
                readable, _, _ = select.select([master], [], [], max(0.0, deadline - time.monotonic()))
                if readable:
                    buf += os.read(master, 65536)
            stats = server.stats()["serial"]
    finally:
        os.close(master)
        os.close(slave)
    lines = [line for line in buf.split(b"\r\n") if line.startswith(b"$")]
    ggas = [pynmea2.parse(line.decode(), check=True) for line in lines if line[3:6] == b"GGA"]
    assert len(ggas) >= 3 and ggas[-1].gps_qual == 6
    assert abs(ggas[-1].latitude - 46.2805123) < 1e-7
    assert stats["opens"] == 1 and stats["payloads"] >= 2  # the third may still be counting


def test_a_missing_serial_port_does_not_stop_the_tcp_output():
    hub = StatusHub()
    with nmea_server(hub, serial_port="/nonexistent/tty-seetree", serial_retry_s=0.1) as server, \
            Publisher(hub, 20.0):
        sock = connect(server)
        try:
            got = receive_lines([sock], 0.5)[sock]
        finally:
            sock.close()
        assert len(gga_times(got)) >= 3
        assert server.stats()["serial"]["open_failures"] >= 1


def test_a_port_in_use_is_a_device_error_naming_it():
    from seetree_appliance.errors import DeviceError

    with nmea_server(StatusHub()) as server:
        with pytest.raises(DeviceError, match=rf"NMEA TCP server 127.0.0.1:{server.port}: cannot listen"):
            NmeaServer(StatusHub(), NmeaSettings(host="127.0.0.1", port=server.port)).start()


def test_odd_snapshot_values_never_break_the_sentences():
    odd = example_status(lat_deg=float("nan"), lon_deg=float("inf"), utc_s=1e20, speed_mps=float("nan"),
                         heading_true_deg=float("-inf"), sd_x_m=float("nan"))
    for line in nmea.sentences(odd):
        pynmea2.parse(line, check=True)
    assert pynmea2.parse(nmea.gga(odd)).gps_qual == 0
