"""The BNO08x driver (the real adafruit_bno08x library) against the SHTP-over-UART emulator.

The long test streams 20 s of a simulated headland turn through SensorThread (with garbage
and a device reset on the way); the others unplug and replug the pty, open a silent device and
one wired for UART-RVC, and run the I2C class on the emulator's fake bus. No sleeps: every
wait is on a queue, an event or a join with a timeout.
"""

from __future__ import annotations

import math
import struct
import threading
import time

import numpy as np
import pytest

from seetree_appliance.config import ImuConfig
from seetree_appliance.errors import DeviceError
from seetree_appliance.sensors.bno08x import Bno08xSource, quaternion_yaw, wrap_angle
from seetree_appliance.sensors.thread import SensorThread
from seetree_appliance.sim.blocks import block_map
from seetree_appliance.sim.bno085_device import Bno085Emulator, quaternion_from_euler, uart_frame
from seetree_appliance.sim.config import SimConfig
from seetree_appliance.sim.run import simulate_run
from seetree_appliance.sim.trajectory import headland_turn
from seetree_appliance.sim.world import World

YAW_OFFSET_RAD = 0.35  # the driver's configured offset ...
DECLINATION_RAD = 0.21  # ... and declination: the emulator's sensor yaw is map yaw - (0.35 - 0.21)
T0_S = 24.0  # the drive's turn is at 29.7..41.6 s; its yaw wraps through +-pi at 37.8 s
STREAM_S = 20.3
HEADING_TOL_RAD = 0.01


@pytest.fixture(scope="module")
def run():
    world = World.from_map(block_map(n_rows=4, trees_per_row=30), SimConfig.default(), np.random.default_rng(1))
    traj = headland_turn(world, 0, 1, np.random.default_rng(2), end=1)
    return simulate_run(world, traj, world.config, np.random.default_rng(3))


def _emulator(run, **kw) -> Bno085Emulator:
    return Bno085Emulator(run.imu, t0_s=T0_S, heading_offset_rad=YAW_OFFSET_RAD - DECLINATION_RAD, **kw).start()


def _source(emu: Bno085Emulator, **kw) -> Bno08xSource:
    kw.setdefault("open_timeout_s", 5.0)
    return Bno08xSource(port=emu.path, rate_hz=100.0, yaw_offset_rad=YAW_OFFSET_RAD,
                        magnetic_declination_rad=DECLINATION_RAD, **kw)


def _raw(sample) -> tuple[int, int, int, int]:
    return tuple(round(c * 16384) for c in sample.quaternion_ijkr)


def _stop_all(thread: SensorThread, emu: Bno085Emulator) -> float:
    t = time.monotonic()
    assert thread.stop(1.0)
    took = time.monotonic() - t
    assert emu.stop()
    return took


def _no_stray_threads(src: Bno08xSource) -> None:
    src.close()
    names = [t.name for t in threading.enumerate()]
    assert not any(n.startswith(("bno08x-open", "sim:bno085", "sensor:imu")) for n in names), names


def test_twenty_seconds_of_a_turn_at_100_hz_with_garbage_and_a_device_reset(run):
    emu = _emulator(run)
    src = _source(emu)
    thread = SensorThread(src, queue_size=8192).start()
    assert thread.wait_opened(8.0)
    samples = []
    events = {5.0: "garbage", 10.0: "reset", 15.0: "frames"}
    first_receipt = None
    garbage = bytes(np.random.default_rng(7).integers(0, 256, 300, dtype=np.uint8)) + b"\x7e\x7d\x7e\x00\x7e"
    bad_frames = [uart_frame(3, 0, b"\x05\x01\x03")[:2] + b"\xff\x00\x03\x00" + b"\x7e",  # length past the frame
                  b"\x7e\x02\x09\x00\x03\x00\x05\x7e",  # not the SHTP protocol byte
                  uart_frame(3, 0, struct.pack("<BI", 0xFB, 0) + b"\x42" + bytes(13)),  # unknown report 0x42
                  uart_frame(3, 0, struct.pack("<BI", 0xFB, 0) + b"\x05\x00\x03\x00" + bytes(6))]  # short
    reset_at = None
    deadline = time.monotonic() + STREAM_S + 10.0
    while time.monotonic() < deadline:
        s = thread.queue.get(timeout_s=0.5)
        if s is None:
            continue
        samples.append(s)
        first_receipt = first_receipt or s.receipt_s
        age = s.receipt_s - first_receipt
        for at in [a for a in events if age >= a]:
            what = events.pop(at)
            if what == "garbage":
                emu.inject_garbage(garbage)
            elif what == "reset":
                reset_at = time.monotonic()
                emu.reset()
            else:
                for frame in bad_frames:
                    emu.inject_garbage(frame)
        if s.device_time_s - samples[0].device_time_s >= STREAM_S:
            break
    stats = thread.stats()
    stop_s = _stop_all(thread, emu)
    drv = stats["driver"]

    # rate: >= 90 Hz over >= 20 s, and over the thread's last window
    span = samples[-1].device_time_s - samples[0].device_time_s
    rate = (len(samples) - 1) / span
    assert span >= STREAM_S - 0.05 and rate >= 90.0, (span, rate)
    assert stats["rate_hz"] >= 90.0
    device_t = np.array([s.device_time_s for s in samples])
    receipts = np.array([s.receipt_s for s in samples])
    assert np.all(np.diff(receipts) >= 0) and np.median(np.diff(device_t)) == pytest.approx(0.01, abs=1e-4)
    assert np.diff(device_t).max() < 0.5  # the reset's gap included

    # every sample is a report the device sent: its heading is the drive's yaw at that report's time
    sent = {r.raw_ijkr: r for r in emu.log if r.report_id == 5}
    matched = [sent.get(_raw(s)) for s in samples]
    assert all(m is not None for m in matched)
    heading_err = np.array([abs(wrap_angle(s.heading_map_rad - m.yaw_map_rad)) for s, m in zip(samples, matched)])
    assert heading_err.max() <= HEADING_TOL_RAD, heading_err.max()
    headings = np.unwrap([s.heading_map_rad for s in samples])
    assert np.ptp(headings) > 2.5  # the turn, including the wrap through +-pi, was in the window
    # ... and at its device time: the timestamps (receipt - base delta + delay) match the send times
    lateness = np.array([s.device_time_s - m.host_t_s for s, m in zip(samples, matched)])
    assert abs(np.median(lateness)) < 0.005 and np.percentile(np.abs(lateness), 99) < 0.05, lateness
    # (Looking the yaw up at device_time_s instead is not checked: on UART a sample's device time
    # carries the host's read latency, SH-2's design, and the simulated yaw's 0.5-degree white
    # noise turns each ms of it into ~1 mrad, so that figure measured the machine's load: 94 %
    # within 0.01 rad at a load average of 10, 99.7 % on a quiet one. The lateness bounds above
    # are the timestamp check.)
    assert all(s.receipt_s >= s.device_time_s for s in samples)

    # accuracy (Q12) and status reported
    assert all(s.accuracy_rad == pytest.approx(m.accuracy_raw / 4096) and s.status == m.status == 3
               for s, m in zip(samples, matched))
    assert drv["accuracy_status"] == 3 and 0.03 < drv["accuracy_rad"] < 0.05

    # garbage counted and skipped; the reset recovered in place; no reopen was needed
    assert drv["garbage_bytes"] > 0 and drv["malformed_packets"] >= len(bad_frames)
    assert stats["errors"] == 0 and stats["opens"] == 1 and stats["gaps_s"] == []
    assert drv["device_resets"] == 1 and len(drv["reset_gaps_s"]) == 1 and drv["reset_gaps_s"][0] < 0.5
    assert sum(s.receipt_s > reset_at for s in samples) > 500
    assert drv["granted_interval_us"] == drv["requested_interval_us"] == 10000
    assert stop_s < 1.0
    _no_stray_threads(src)
    print(f"\n{len(samples)} samples over {span:.2f} s = {rate:.1f} Hz; max heading error "
          f"{heading_err.max():.2e} rad; lateness median "
          f"{np.median(lateness) * 1e3:.2f} ms, max {lateness.max() * 1e3:.2f} ms; reset gap "
          f"{drv['reset_gaps_s'][0]} s; garbage {drv['garbage_bytes']} B, malformed {drv['malformed_packets']}; "
          f"stop {stop_s * 1e3:.0f} ms")


def test_unplugging_and_replugging_is_survived_with_the_gap_reported(run):
    emu = _emulator(run)
    src = _source(emu)
    thread = SensorThread(src, queue_size=4096, backoff_initial_s=0.1, backoff_max_s=0.4).start()
    assert thread.wait_opened(8.0)
    before = [thread.queue.get(timeout_s=2.0) for _ in range(50)]
    assert all(s is not None for s in before)
    emu.unplug()
    unplugged_at = time.monotonic()
    last = before[-1]
    while (s := thread.queue.get(timeout_s=0.4)) is not None:  # until 0.4 s pass with no sample
        last = s
    assert thread.stats()["state"] in ("reconnecting", "opening")
    emu.replug()
    after = [thread.queue.get(timeout_s=8.0) for _ in range(50)]
    back_s = time.monotonic() - unplugged_at
    stats = thread.stats()
    stop_s = _stop_all(thread, emu)
    assert all(s is not None for s in after)
    sent = {r.raw_ijkr: r for r in emu.log}
    assert all(abs(wrap_angle(s.heading_map_rad - sent[_raw(s)].yaw_map_rad)) <= HEADING_TOL_RAD for s in after)
    assert stats["opens"] == 2 and stats["driver"]["opens"] == 2 and stats["errors"] >= 1
    assert emu.path in stats["last_error"]
    assert len(stats["gaps_s"]) == 1 and 0.4 < stats["gaps_s"][0] < back_s + 0.1, (stats["gaps_s"], back_s)
    assert after[0].device_time_s - last.device_time_s == pytest.approx(stats["gaps_s"][0], abs=0.1)
    assert stop_s < 1.0
    _no_stray_threads(src)
    print(f"\ngap {stats['gaps_s'][0]} s; errors {stats['errors']}: {stats['last_error']}")


def test_a_silent_device_fails_within_the_open_timeout_with_a_clear_message(run):
    emu = _emulator(run, silent=True)
    src = _source(emu, open_timeout_s=1.0)
    t = time.monotonic()
    with pytest.raises(DeviceError) as err:
        src.open(time.monotonic)
    took = time.monotonic() - t
    assert 0.9 < took < 1.4, took
    message = str(err.value)
    for words in (emu.path, "within 1.0 s", "TX", "RX", "PS0", "PS1", "UART-RVC", "3.3 V", "3000000"):
        assert words in message, (words, message)
    assert emu.stats()["host_packets"] >= 1  # the driver did ask
    src.close()  # the helper thread ends (within the library's 0.5 s sleep)
    assert not src.helper_alive
    # abort() (for a stopping thread) ends an open at once rather than at its timeout
    timer = threading.Timer(0.2, src.abort)
    timer.start()
    t = time.monotonic()
    with pytest.raises(DeviceError, match="abandoned"):
        src.open(time.monotonic)
    assert time.monotonic() - t < 0.6
    timer.join()
    src.close()
    assert not src.helper_alive
    assert emu.stop()
    _no_stray_threads(src)


def test_a_device_silent_at_power_on_is_picked_up_when_it_answers_and_a_stuck_rotation_repeats(run):
    emu = _emulator(run, silent=True)
    thread = SensorThread(_source(emu, open_timeout_s=2.5), queue_size=512, backoff_initial_s=0.05,
                          backoff_max_s=0.2).start()
    assert not thread.wait_opened(3.0) and thread.stats()["errors"] >= 1  # no answer: it keeps trying
    emu.silent = False
    assert thread.wait_opened(10.0)
    first = thread.queue.get(timeout_s=5.0)
    assert first is not None
    emu.freeze_rotation()
    stuck = [thread.queue.get(timeout_s=1.0) for _ in range(60)][-40:]  # past what was in flight
    emu.unfreeze_rotation()
    assert all(s is not None for s in stuck)
    assert len({_raw(s) for s in stuck}) == 1  # the same rotation, report after report ...
    assert len({s.device_time_s for s in stuck}) == len(stuck)  # ... at their own times
    moving = [thread.queue.get(timeout_s=1.0) for _ in range(60)][-20:]
    assert len({_raw(s) for s in moving}) > 10
    assert _stop_all(thread, emu) < 1.0


def test_a_sensor_wired_for_uart_rvc_is_named_in_the_error(run):
    emu = _emulator(run, rvc=True)
    src = _source(emu, open_timeout_s=1.0)
    t = time.monotonic()
    with pytest.raises(DeviceError, match="UART-RVC frames") as err:
        src.open(time.monotonic)
    assert time.monotonic() - t < 1.4 and emu.path in str(err.value)
    src.close()
    assert emu.stop()
    _no_stray_threads(src)


def test_a_missing_port_and_a_missing_i2c_bus_are_device_errors():
    src = Bno08xSource(port="/nonexistent/ttyBNO", open_timeout_s=2.0)
    with pytest.raises(DeviceError, match="cannot open /nonexistent/ttyBNO"):
        src.open(time.monotonic)
    i2c = Bno08xSource(interface="i2c", i2c_bus=31, open_timeout_s=2.0)
    with pytest.raises(DeviceError) as err:
        i2c.open(time.monotonic)
    assert "i2c-31" in str(err.value) and ("Blinka" in str(err.value) or "/dev/i2c-31" in str(err.value))
    _no_stray_threads(src)


def test_yaw_and_the_map_heading_conventions():
    for yaw, pitch, roll in ((0.3, 0.0, 0.0), (-2.9, 0.05, -0.03), (3.1, -0.02, 0.04)):
        assert quaternion_yaw(*quaternion_from_euler(yaw, pitch, roll)) == pytest.approx(yaw, abs=1e-12)
    src = Bno08xSource(magnetic_declination_rad=math.radians(10.0), yaw_offset_rad=0.0)
    # the sensor's x axis at magnetic east; magnetic north 10 deg east of true: 10 deg clockwise of true east
    assert math.degrees(src.heading_map_rad(0.0)) == pytest.approx(-10.0)
    assert src.heading_map_rad(math.pi - 0.01 + math.radians(10.0)) == pytest.approx(math.pi - 0.01)
    assert src.heading_map_rad(math.pi + math.radians(10.0)) == pytest.approx(-math.pi)  # wrapped to [-pi, pi)
    cfg = ImuConfig(interface="uart", uart_device="/dev/ttyTHS1", magnetic_declination_deg=14.5, yaw_offset_deg=3.8,
                    rate_hz=100.0)
    from_cfg = Bno08xSource.from_config(cfg, grid_convergence_deg=-1.2)
    for yaw in (0.0, 1.0, -2.5):
        expected = wrap_angle(math.radians(cfg.heading_in_map_deg(math.degrees(yaw), -1.2)))
        assert from_cfg.heading_map_rad(yaw) == pytest.approx(expected, abs=1e-12)
    assert from_cfg.port == "/dev/ttyTHS1" and from_cfg.interval_us == 10000


def test_i2c_game_rotation_vector_streams_recovers_a_reset_and_survives_an_unplug(run):
    """The library's I2C class on the emulator's fake bus (the config's default transport), reading
    the game rotation vector (no north, so no accuracy estimate)."""
    emu = _emulator(run, transport="i2c")
    src = Bno08xSource(interface="i2c", i2c_bus_factory=emu.i2c_bus, report="game_rotation_vector", rate_hz=100.0,
                       yaw_offset_rad=YAW_OFFSET_RAD, magnetic_declination_rad=DECLINATION_RAD, open_timeout_s=5.0)
    thread = SensorThread(src, queue_size=4096, backoff_initial_s=0.1, backoff_max_s=0.4).start()
    assert thread.wait_opened(8.0)
    got = [thread.queue.get(timeout_s=2.0) for _ in range(50)]
    emu.reset()
    got += [thread.queue.get(timeout_s=2.0) for _ in range(100)]
    emu.unplug()
    while thread.queue.get(timeout_s=0.3) is not None:
        pass
    emu.replug()
    got += [thread.queue.get(timeout_s=8.0) for _ in range(50)]
    stats = thread.stats()
    _stop_all(thread, emu)
    assert all(s is not None for s in got)
    sent = {r.raw_ijkr: r for r in emu.log if r.report_id == 8}
    assert all(abs(wrap_angle(s.heading_map_rad - sent[_raw(s)].yaw_map_rad)) <= HEADING_TOL_RAD for s in got)
    assert all(s.accuracy_rad is None and s.status == 3 for s in got)
    assert stats["driver"]["device_resets"] == 1 and stats["opens"] == 2 and len(stats["gaps_s"]) == 1
    assert "I2C" in stats["last_error"] or "No I2C device" in stats["last_error"]
    _no_stray_threads(src)
    print(f"\ni2c: gap {stats['gaps_s'][0]} s, rate {stats['rate_hz']} Hz; {stats['last_error']}")
