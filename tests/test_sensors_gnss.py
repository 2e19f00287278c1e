"""GNSS NMEA driver against the simulated ZED-F9P on a pty, through the SensorThread.

Everything streams at real time (speed 1): the 20 s drive takes about 21 s of wall time.
Synchronisation waits on events and queues with timeouts; nothing sleeps.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from conftest import make_block_map
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from seetree_appliance.errors import DeviceError
from seetree_appliance.odometry.increments import velocity_from_speed_course
from seetree_appliance.sensors.gnss_nmea import (
    KNOTS_TO_MPS,
    EpochMerger,
    GnssNmeaSource,
)
from seetree_appliance.sensors.thread import SensorThread
from seetree_appliance.sim import SimConfig, World, row_traversal, simulate_run
from seetree_appliance.sim.gnss_device import (
    SimEpoch,
    SimulatedZedF9P,
    epoch_sentences,
    format_angle,
    nmea_sentence,
)

DRIVE_S = 20.5  # >= 20 s of simulated driving


@pytest.fixture(scope="module")
def sim_run():
    rng = np.random.default_rng(7)
    world = World.from_map(make_block_map(), SimConfig.default(), rng)
    return simulate_run(world, row_traversal(world, 2, 1, rng), world.config, rng)


class Collector:
    """A SensorThread listener: keeps every fix and signals when one matches a predicate."""

    def __init__(self) -> None:
        self.fixes = []
        self._cond = threading.Condition()

    def __call__(self, fix) -> None:
        with self._cond:
            self.fixes.append(fix)
            self._cond.notify_all()

    def wait_for(self, predicate, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: any(predicate(f) for f in self.fixes), timeout=timeout_s)


def run_thread(dev, **kw):
    source = GnssNmeaSource(dev.path)
    thread = SensorThread(source, queue_size=1024, **kw)
    got = Collector()
    thread.add_listener(got)
    thread.start()
    assert thread.wait_opened(3.0)
    return source, thread, got


def by_time(dev):
    return {round(s.epoch.device_time_s, 3): s for s in dev.sent}


def max_position_error_deg(fixes, sent) -> float:
    return max(max(abs(f.lat_deg - sent[round(f.device_time_s, 3)].epoch.lat_deg),
                   abs(f.lon_deg - sent[round(f.device_time_s, 3)].epoch.lon_deg)) for f in fixes)


# -- the 20 s drive ------------------------------------------------------------------------------
def test_a_20_s_drive_arrives_at_10_hz_with_every_position_exact_to_1e_7_deg(sim_run):
    with SimulatedZedF9P(sim_run, end_s=DRIVE_S) as dev:
        _source, thread, got = run_thread(dev)
        last_t = dev.epochs[-1].device_time_s
        assert dev.finished.wait(DRIVE_S + 10.0)
        assert got.wait_for(lambda f: f.device_time_s == last_t, 3.0)
        rate_hz = thread.stats()["rate_hz"]
        t0 = time.monotonic()
        assert thread.stop(timeout_s=1.0)
        stop_s = time.monotonic() - t0
    stats = thread.stats()
    fixes, sent = got.fixes, by_time(dev)
    times = np.array([f.device_time_s for f in fixes])
    receipts = np.array([f.receipt_s for f in fixes])
    # every epoch written after the port opened arrived, in order, once
    assert len(dev.sent) == len(dev.epochs) >= 205
    assert len(fixes) >= len(dev.sent) - 2
    assert np.allclose(np.diff(times), 0.1, atol=1e-6)
    assert times[-1] - times[0] >= 20.0
    achieved_hz = (len(fixes) - 1) / (receipts[-1] - receipts[0])
    assert achieved_hz >= 5.0 and 9.0 <= achieved_hz <= 11.0 and rate_hz >= 5.0
    # positions: the simulated fixes (run.gnss, WGS84 through the map frame) to 1e-7 deg
    err = max_position_error_deg(fixes, sent)
    assert err <= 1e-7
    for f in fixes:
        e = sent[round(f.device_time_s, 3)].epoch
        assert f.lat_deg == pytest.approx(sim_run.gnss.lat_deg[e.fix_index], abs=1e-7)
        assert f.lon_deg == pytest.approx(sim_run.gnss.lon_deg[e.fix_index], abs=1e-7)
    print(f"\n20 s drive: {len(fixes)} fixes of {len(dev.sent)} epochs, {achieved_hz:.2f} Hz "
          f"(thread rate_hz {rate_hz}), max |position error| {err:.2e} deg, stop {stop_s * 1000:.0f} ms")
    # the other fields
    for f in fixes[2:]:  # the first epoch may be cut by the port opening
        e = sent[round(f.device_time_s, 3)].epoch
        assert (f.fix_quality, f.satellites, f.hdop, f.altitude_m) == (1, 14, 0.9, 250.0)
        assert f.speed_mps == pytest.approx(e.speed_mps, abs=0.0006 * KNOTS_TO_MPS * 2)
        assert f.course_deg == pytest.approx(e.course_deg, abs=0.006)
        assert f.lat_sd_m == pytest.approx(e.lat_sd_m, abs=6e-4) and f.lon_sd_m == pytest.approx(e.lon_sd_m, abs=6e-4)
        assert f.date_utc == "2026-06-15"
        assert f.device_time_s == pytest.approx(e.device_time_s, abs=1e-9)
    # speed and course are the receiver's simulated velocity: back to the map frame, as the owner does
    frame = sim_run.world.frame
    conv = frame.grid_convergence_rad(fixes[2].lon_deg, fixes[2].lat_deg)
    vx, vy = velocity_from_speed_course([f.speed_mps for f in fixes[2:]], [f.course_deg for f in fixes[2:]], conv)
    want = np.array([sim_run.gnss.velocity_xy_mps[sent[round(f.device_time_s, 3)].epoch.fix_index] for f in fixes[2:]])
    assert np.abs(np.column_stack([vx, vy]) - want).max() < 2e-3  # NMEA's 0.001 kn and 0.01 deg
    assert not np.allclose(want, sim_run.gnss.antenna_velocity_xy_mps[[sent[round(f.device_time_s, 3)].epoch.fix_index
                                                                       for f in fixes[2:]]], atol=0.01)
    assert 0.3 < np.median([f.speed_mps for f in fixes]) < 0.5
    # a drive along a row at 58 deg from grid east: a course near 32 deg from true north
    assert abs(np.median([f.course_deg for f in fixes]) - 32.0) < 3.0
    d = stats["driver"]
    assert d["bad_checksums"] == d["garbage"] == d["unparsable"] == 0
    assert stats["errors"] == 0 and stats["opens"] == 1 and stats["gaps_s"] == []
    assert stop_s < 1.0 and not thread.alive


# -- garbage and bad checksums ---------------------------------------------------------------------
def test_garbage_and_bad_checksums_are_counted_and_skipped(sim_run):
    with SimulatedZedF9P(sim_run, end_s=3.0) as dev:
        _source, thread, got = run_thread(dev)
        assert got.wait_for(lambda f: f.device_time_s >= 36000.5, 5.0)
        dev.inject_garbage(b"\x00\xff\xfe\x80 binary noise\r\n")          # not ASCII
        dev.inject_garbage(b"hello from a confused modem\r\n")             # no '$'
        dev.inject_garbage(b"\xb5\x62\x01\x07\x00\x00\x08\x19")            # a UBX frame, no newline
        dev.corrupt_next_checksum("GGA")
        assert dev.wait_epochs(len(dev.sent) + 2, 2.0)  # the GGA corruption is on the wire
        dev.inject_garbage(b"#*&!")                                         # glued to the next sentence
        dev.corrupt_next_checksum("RMC")
        dev.corrupt_next_checksum("GST")
        assert dev.finished.wait(10.0)
        last_t = dev.epochs[-1].device_time_s
        assert got.wait_for(lambda f: f.device_time_s == last_t, 3.0)
        assert thread.stop()
    stats = thread.stats()
    d = stats["driver"]
    corrupted = [s for s in dev.sent if s.corrupted]
    assert sorted(k for s in corrupted for k in s.corrupted) == ["GGA", "GST", "RMC"]
    assert d["bad_checksums"] == 3
    assert d["garbage_lines"] == 2 and d["garbage_prefixes"] == 2 and d["garbage"] == 4
    assert d["unparsable"] == 0
    # nothing was fatal: one open, no reconnect, fixes throughout
    assert stats["opens"] == 1 and stats["errors"] == 0 and stats["gaps_s"] == []
    times = [f.device_time_s for f in got.fixes]
    assert len(times) >= len(dev.sent) - 2 and np.allclose(np.diff(times), 0.1, atol=1e-6)
    sent = by_time(dev)
    assert max_position_error_deg(got.fixes, sent) <= 1e-7
    fixes = {round(f.device_time_s, 3): f for f in got.fixes}
    for s in corrupted:
        f = fixes[round(s.epoch.device_time_s, 3)]
        if "GGA" in s.corrupted:   # position from RMC; no satellites or HDOP
            assert f.lat_deg == pytest.approx(s.epoch.lat_deg, abs=1e-7) and f.hdop is None and f.satellites == 0
        if "RMC" in s.corrupted:   # speed and course from VTG; no date
            assert f.date_utc is None and f.speed_mps == pytest.approx(s.epoch.speed_mps, abs=1e-3)
        if "GST" in s.corrupted:
            assert f.lat_sd_m is None


# -- unplug / replug ----------------------------------------------------------------------------------
def test_unplug_and_replug_is_survived_and_the_gap_reported(sim_run):
    with SimulatedZedF9P(sim_run, end_s=6.0) as dev:
        source, thread, got = run_thread(dev, backoff_initial_s=0.05, backoff_max_s=0.2)
        assert got.wait_for(lambda f: f.device_time_s >= 36001.0, 5.0)
        dev.unplug()
        n = len(dev.sent)
        assert dev.wait_epochs(n + 8, 3.0)       # 0.8 s of epochs go nowhere
        assert thread.stats()["state"] in ("reconnecting", "opening")
        dev.replug()
        resumed_after = dev.sent[-1].epoch.device_time_s
        assert got.wait_for(lambda f: f.device_time_s > resumed_after + 0.25, 5.0)
        assert thread.stop()
    stats = thread.stats()
    assert stats["opens"] == 2 and source.stats()["opens"] == 2
    assert len(stats["gaps_s"]) == 1 and 0.7 <= stats["gaps_s"][0] <= 3.0 and stats["in_gap_s"] is None
    assert stats["errors"] >= 2  # the failed read, then at least one "port not found" while unplugged
    lost = {round(s.epoch.device_time_s, 3) for s in dev.sent if not s.plugged}
    assert len(lost) >= 8
    times = {round(f.device_time_s, 3) for f in got.fixes}
    assert not times & lost
    assert max_position_error_deg(got.fixes, by_time(dev)) <= 1e-7
    print(f"\nunplug/replug: gap {stats['gaps_s'][0]:.2f} s, {len(lost)} epochs lost, opens {stats['opens']}")


# -- position faults ---------------------------------------------------------------------------------
def test_frozen_jumped_and_drifting_positions_reach_the_driver_as_the_receiver_reports_them(sim_run):
    frame = sim_run.world.frame
    with SimulatedZedF9P(sim_run, end_s=8.0) as dev:
        _source, thread, got = run_thread(dev)
        t = lambda: dev.sent[-1].epoch.device_time_s
        assert got.wait_for(lambda f: f.device_time_s >= 36000.5, 5.0)
        dev.freeze()
        frozen_from = t()
        assert dev.wait_epochs(dev.sent_count + 6, 3.0)
        dev.unfreeze()
        dev.jump(20.0, -5.0)
        jumped_from = t()
        assert dev.wait_epochs(dev.sent_count + 5, 3.0)
        dev.jump(0.0, 0.0)
        dev.drift(1.0, 0.5)
        drift_from = t()
        assert dev.wait_epochs(dev.sent_count + 10, 3.0)
        dev.drift(0.0)
        last = t()
        assert got.wait_for(lambda f: f.device_time_s >= last, 3.0)
        assert thread.stop()
        truth = {round(e.device_time_s, 3): e for e in dev.epochs}
    fixes = {round(f.device_time_s, 3): f for f in got.fixes}
    sent = by_time(dev)

    def off(key):  # the reported fix minus the run's position there, map metres
        f, e = fixes[key], truth[key]
        fx, fy = frame.to_xy(f.lon_deg, f.lat_deg)
        ex, ey = frame.to_xy(e.lon_deg, e.lat_deg)
        return float(fx - ex), float(fy - ey)

    frozen = [k for k in sorted(fixes) if sent[k].fault == "frozen"]
    assert len(frozen) >= 5 and all(k > frozen_from for k in frozen)
    assert len({(fixes[k].lat_deg, fixes[k].lon_deg) for k in frozen}) == 1  # the time goes on, the position not
    jumped = [k for k in sorted(fixes) if jumped_from < k <= drift_from and sent[k].fault == "offset"]
    assert len(jumped) >= 4 and all(np.allclose(off(k), (20.0, -5.0), atol=0.01) for k in jumped)
    drifted = [k for k in sorted(fixes) if drift_from < k <= last and sent[k].fault == "offset"]
    walked = [np.hypot(*off(k)) for k in drifted]
    assert len(walked) >= 8 and np.all(np.diff(walked) > 0.09)  # 1 m/s at 10 Hz: 0.1 m more each epoch
    x, y = off(drifted[-1])
    assert np.isclose(np.arctan2(y, x), 0.5, atol=0.01)
    assert max_position_error_deg([fixes[k] for k in sorted(fixes) if not sent[k].fault], sent) <= 1e-7


# -- ports ----------------------------------------------------------------------------------------
def test_a_missing_port_raises_device_error_saying_what_to_check(tmp_path):
    port = str(tmp_path / "ttyNOPE")
    with pytest.raises(DeviceError) as exc:
        GnssNmeaSource(port).open(time.monotonic)
    text = str(exc.value)
    assert port in text and "not found" in text and "cable" in text and "dialout" in text
    assert "/dev/seetree-gnss" in text


def test_a_thread_on_a_missing_port_keeps_retrying_and_stops_within_a_second(tmp_path):
    thread = SensorThread(GnssNmeaSource(str(tmp_path / "ttyNOPE")), backoff_initial_s=0.01).start()
    assert not thread.wait_opened(0.3)
    t0 = time.monotonic()
    assert thread.stop(timeout_s=1.0)
    assert time.monotonic() - t0 < 1.0
    stats = thread.stats()
    assert stats["errors"] >= 1 and "not found" in stats["last_error"] and stats["state"] == "stopped"


def test_read_returns_none_within_its_timeout_on_a_silent_line():
    with SimulatedZedF9P(output={}) as dev:  # a receiver with every NMEA message turned off
        source = GnssNmeaSource(dev.path)
        source.open(time.monotonic)
        try:
            t0 = time.monotonic()
            assert source.read(0.1) is None
            assert time.monotonic() - t0 < 0.15
        finally:
            source.close()
            source.close()  # safe twice


def test_reading_a_closed_source_raises_device_error():
    with pytest.raises(DeviceError):
        GnssNmeaSource("/dev/null").read(0.01)


# -- the epoch merger --------------------------------------------------------------------------------
def _epoch(t_ms: int, lat=46.28, lon=-119.68, quality=1) -> SimEpoch:
    import datetime as dt

    from seetree_appliance.sim.gnss_device import DEFAULT_START_UTC

    return SimEpoch(t_ms, 0, DEFAULT_START_UTC + dt.timedelta(milliseconds=t_ms), lat, lon, quality, 12, 0.8,
                    100.0, 1.0, 45.0, 0.3, 0.4)


def _lines(e: SimEpoch, kinds=("RMC", "VTG", "GGA", "GST"), talker="GN", decimals=7):
    bodies = epoch_sentences(e, talker, kinds, decimals)
    return [nmea_sentence(bodies[k]) for k in kinds]


def test_the_merger_learns_the_epoch_and_emits_on_its_last_sentence():
    m = EpochMerger()
    out = []
    for k in range(4):
        for line in _lines(_epoch(100 * k)):
            out.append(m.feed(line, float(k)))
    # epoch 0: cut-off risk, not learned; emitted when epoch 1 starts. Epoch 1: emitted when 2
    # starts (the set is learned then). From epoch 2 on: emitted with its own last sentence.
    sizes = [len(o) for o in out]
    assert sizes[:4] == [0, 0, 0, 0] and sizes[4] == 1 and sizes[8] == 1
    assert sizes[11] == 1 and sizes[15] == 1 and sum(sizes) == 4
    fix = out[15][0]
    assert fix.device_time_s == pytest.approx(36000.3) and fix.receipt_s == 3.0
    assert fix.speed_mps == pytest.approx(1.0, abs=1e-3) and fix.course_deg == 45.0
    assert (fix.lat_sd_m, fix.lon_sd_m, fix.date_utc, fix.satellites, fix.hdop) == (0.3, 0.4, "2026-06-15", 12, 0.8)


def test_the_merger_counts_a_late_sentence_and_waits_for_it_next_time():
    m = EpochMerger()
    for k in range(3):
        for line in _lines(_epoch(100 * k), ("RMC", "GGA")):
            m.feed(line, 0.0)
    e = _epoch(300)
    (a, b) = _lines(e, ("RMC", "GGA"))
    assert m.feed(a, 0.0) == [] and len(m.feed(b, 0.0)) == 1  # learned {RMC, GGA}
    late = _lines(e, ("GST",))[0]
    assert m.feed(late, 0.0) == [] and m.counts["late_sentences"] == 1
    lines = _lines(_epoch(400), ("RMC", "GGA", "GST"))
    assert m.feed(lines[0], 0.0) == [] and m.feed(lines[1], 0.0) == []  # waits for GST now
    fix = m.feed(lines[2], 0.0)[0]
    assert fix.lat_sd_m == 0.3


def test_the_merger_flushes_on_a_silent_line():
    m = EpochMerger(idle_flush_s=0.05)
    for line in _lines(_epoch(0)):
        m.feed(line, 1.0, now_mono=10.0)
    assert m.poll_idle(10.04) is None
    fix = m.poll_idle(10.05)
    assert fix is not None and fix.receipt_s == 1.0 and m.poll_idle(20.0) is None


def test_no_fix_rmc_only_vtg_only_and_other_talkers():
    m = EpochMerger()
    out = []
    for line in _lines(_epoch(0, quality=0), ("RMC", "GGA")) + _lines(_epoch(100), ("RMC",), talker="GP"):
        out += m.feed(line, 0.0)
    out.append(m.poll_idle(1e9))
    nofix, rmc_only = out
    assert nofix.lat_deg is None and nofix.fix_quality == 0 and nofix.speed_mps is None
    assert rmc_only.lat_deg == pytest.approx(46.28, abs=1e-9) and rmc_only.fix_quality == 1
    assert rmc_only.satellites == 0 and rmc_only.hdop is None
    # VTG alone gives speed/course but no position: no fix
    m2 = EpochMerger()
    assert m2.feed(_lines(_epoch(0), ("VTG",))[0], 0.0) == [] and m2.poll_idle(1e9) is None
    assert m2.counts["epochs_without_position"] == 1


@pytest.mark.parametrize("decimals, resolution_deg", [(7, 1e-7 / 60 * 0.5 + 1e-12), (5, 1e-5 / 60 * 0.5 + 1e-12)])
def test_coordinates_keep_the_precision_of_the_sentence(decimals, resolution_deg):
    rng = np.random.default_rng(3)
    m = EpochMerger()
    worst = 0.0
    for k, (lat, lon) in enumerate(zip(rng.uniform(-89.9, 89.9, 200), rng.uniform(-179.9, 179.9, 200))):
        for line in _lines(_epoch(100 * k, lat, lon), ("GGA",), decimals=decimals):
            for f in m.feed(line, 0.0) + [m.poll_idle(1e9)]:
                if f is not None:
                    worst = max(worst, abs(f.lat_deg - lat), abs(f.lon_deg - lon))
    assert worst <= resolution_deg and m.counts["fixes"] == 200


def test_format_angle_carries_rounded_minutes():
    assert format_angle(46.99999999999, 2, "NS") == ("4700.0000000", "N")
    assert format_angle(-119.5, 3, "EW") == ("11930.0000000", "W")
    assert format_angle(None, 2, "NS") == ("", "")


_SENTENCE = st.sampled_from([nmea_sentence(b) for b in epoch_sentences(_epoch(0), "GN").values()])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(st.binary(max_size=120), _SENTENCE,
                          _SENTENCE.map(lambda s: s[: len(s) // 2]),
                          st.text(alphabet="$GNAMCRV*,.0123456789ABCDEF\r\n", max_size=90).map(str.encode)),
                max_size=30))
def test_garbage_never_raises(chunks):
    source = GnssNmeaSource("/dev/null")  # never opened: only the line handling is exercised
    for i, chunk in enumerate(chunks):
        source._take(chunk, float(i), float(i))
        source._merger.poll_idle(float(i) + 1.0)
    s = source.stats()
    assert s["bytes"] == sum(len(c) for c in chunks)
    assert all(isinstance(v, (int, str, dict)) for v in s.values())


_FIELD = st.text(alphabet="0123456789.-+ABCDEFGHIJKLMNOPQRSTUVWXYZabcxyz", max_size=14)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(["GNGGA", "GPRMC", "GNVTG", "GNGST", "GPGSV", "GNTXT", "PUBX"]),
                          st.lists(_FIELD, max_size=16)), min_size=1, max_size=12))
def test_sentences_with_valid_checksums_but_nonsense_fields_never_raise(sentences):
    m = EpochMerger()
    for i, (head, fields) in enumerate(sentences):
        m.feed(nmea_sentence(",".join([head, *fields])), float(i), now_mono=float(i))
    m.poll_idle(1e9)
    assert m.counts["bad_checksums"] == 0
