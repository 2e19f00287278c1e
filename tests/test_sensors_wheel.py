"""Wheel-odometry line input: the sentence format, the UDP driver against the simulated bridge."""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from seetree_appliance.errors import ConfigError, DeviceError
from seetree_appliance.sensors.thread import SensorThread
from seetree_appliance.sensors.wheel import LineError, WheelEndpoint, WheelSource, format_line, parse_line
from seetree_appliance.sim.blocks import block_map
from seetree_appliance.sim.config import SimConfig
from seetree_appliance.sim.sensors import simulate_wheel
from seetree_appliance.sim.trajectory import row_traversal
from seetree_appliance.sim.world import World


@pytest.fixture(scope="module")
def sim_wheel():
    world = World.from_map(block_map(n_rows=3, trees_per_row=20), SimConfig.default(), np.random.default_rng(1))
    traj = row_traversal(world, 1, 1, np.random.default_rng(2))
    return simulate_wheel(traj, world.config.wheel, np.random.default_rng(3))


def test_a_sentence_round_trips_exactly():
    line = format_line(12.345678901234, -0.3333333333333333, 0.1 + 0.2)
    s = parse_line(line, receipt_s=7.0)
    assert (s.device_time_s, s.speed_mps, s.yaw_rate_rps, s.receipt_s) == (12.345678901234, -0.3333333333333333,
                                                                           0.1 + 0.2, 7.0)
    assert line.startswith(b"$SEEWO,") and line.endswith(b"\r\n")


def test_speed_only_vehicles_leave_the_yaw_rate_empty():
    s = parse_line(format_line(None, 1.25, None), 0.0)
    assert s.device_time_s is None and s.speed_mps == 1.25 and np.isnan(s.yaw_rate_rps)


@pytest.mark.parametrize("line, reason", [
    (b"$SEEWO,1.0,0.5,0.1*00", "bad_checksum"),
    (b"hello", "not_a_sentence"),
    (b"$GPGGA,1*" + b"%02X" % (ord("G") ^ ord("P") ^ ord("G") ^ ord("G") ^ ord("A") ^ ord(",") ^ ord("1")),
     "other_sentence"),
    (format_line(1.0, 55.0, 0.0), "implausible_speed"),
    (format_line(1.0, 1.0, 9.0), "implausible_yaw_rate"),
    (b"\xff\xfe", "not_ascii"),
    (b"$" + b"A" * 300, "too_long"),
])
def test_bad_lines_are_rejected_with_a_reason(line, reason):
    with pytest.raises(LineError) as exc:
        parse_line(line, 0.0)
    assert exc.value.reason == reason


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=120))
def test_garbage_never_raises_anything_but_a_line_error(raw):
    try:
        parse_line(raw, 0.0)
    except LineError:
        pass


def test_endpoints_parse_and_bad_urls_name_the_key():
    assert WheelEndpoint.parse("udp://127.0.0.1:6000") == WheelEndpoint("udp", host="127.0.0.1", port=6000)
    assert WheelEndpoint.parse("serial:///dev/ttyUSB1?baud=38400") == WheelEndpoint("serial", device="/dev/ttyUSB1",
                                                                                     baud=38400)
    for bad in ("tcp://x:1", "serial://", "udp://h:99999", "serial:///dev/x?baud=fast"):
        with pytest.raises(ConfigError, match=r"\[sensors.wheel\], key 'url'"):
            WheelEndpoint.parse(bad)


def _udp_driver():
    src = WheelSource("udp://127.0.0.1:0")
    return src, SensorThread(src, queue_size=100_000)


def test_the_driver_receives_the_simulated_drive_exactly_and_skips_garbage(sim_wheel):
    from seetree_appliance.sim.wheel_device import WheelUdpSender

    src, thread = _udp_driver()
    thread.start()
    assert thread.wait_opened(2.0)
    n = 600
    done = threading.Event()
    got = []

    def collect(sample):
        got.append(sample)
        if len(got) == n:
            done.set()

    thread.add_listener(collect)
    sender = WheelUdpSender(sim_wheel, ("127.0.0.1", src.bound_port), realtime=False, lines_per_datagram=20,
                            count=n)
    sender.inject(b"\x00\x01garbage\n$SEEWO,1,2,3*FF\n")
    sender.start()
    assert done.wait(5.0), f"only {len(got)} of {n} samples arrived"
    assert sender.stop() and thread.stop(1.0)
    assert [s.device_time_s for s in got] == list(sim_wheel.t_s[:n])
    assert [s.speed_mps for s in got] == list(sim_wheel.v_mps[:n])
    assert [s.yaw_rate_rps for s in got] == list(sim_wheel.yaw_rate_rps[:n])
    stats = thread.stats()
    assert stats["driver"]["rejected"] == {"not_a_sentence": 1, "bad_checksum": 1}
    assert stats["samples"] == n and stats["state"] == "stopped"


def test_realtime_pacing_follows_the_drive_clock(sim_wheel):
    """The sender paces by the drive's sample times on an injected clock (no wall-time sleeps)."""
    from seetree_appliance.sim.wheel_device import WheelUdpSender

    src, thread = _udp_driver()
    thread.start()
    assert thread.wait_opened(2.0)
    now = [0.0]
    # A clock that jumps 1 s per reading: every wait is already over, so the sender runs at once.
    def clock():
        now[0] += 1.0
        return now[0]

    sender = WheelUdpSender(sim_wheel, ("127.0.0.1", src.bound_port), realtime=True, clock=clock, count=50)
    sender.start()
    assert sender.finished.wait(5.0) and sender.sent == 50
    got = [thread.queue.get(timeout_s=2.0) for _ in range(50)]
    thread.stop()
    assert all(g is not None for g in got)


def test_a_port_in_use_is_a_clear_device_error():
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", 0))
    try:
        src = WheelSource(f"udp://127.0.0.1:{holder.getsockname()[1]}")
        with pytest.raises(DeviceError, match="cannot listen on UDP"):
            src.open(lambda: 0.0)
    finally:
        holder.close()


def test_a_missing_serial_port_is_a_clear_device_error(tmp_path):
    src = WheelSource(f"serial://{tmp_path}/no-such-tty?baud=115200")
    with pytest.raises(DeviceError, match="dialout"):
        src.open(lambda: 0.0)


def test_a_silent_bridge_is_a_reported_gap_and_the_input_recovers(sim_wheel):
    """Unplug: the bridge goes silent for 40 samples (0.8 s at 50 Hz); the driver's stall timeout
    (0.3 s) turns the silence into a gap, and the samples after it arrive again."""
    from seetree_appliance.sim.wheel_device import WheelUdpSender

    src = WheelSource("udp://127.0.0.1:0", stall_timeout_s=0.3)
    thread = SensorThread(src, queue_size=100_000, backoff_initial_s=0.01)
    got = []
    resumed = threading.Event()
    first_batch = threading.Event()

    def collect(sample):
        got.append(sample)
        if len(got) == 20:
            first_batch.set()
        if thread.stats()["gaps_s"]:
            resumed.set()

    thread.add_listener(collect)
    thread.start()
    assert thread.wait_opened(2.0)
    sender = WheelUdpSender(sim_wheel, ("127.0.0.1", src.bound_port), realtime=True, count=200).start()
    try:
        assert first_batch.wait(5.0)
        sender.unplug(40)
        assert resumed.wait(10.0), thread.stats()
    finally:
        sender.stop()
        thread.stop()
    s = thread.stats()
    assert sender.dropped == 40
    assert len(s["gaps_s"]) == 1 and 0.6 <= s["gaps_s"][0] <= 3.0 and s["opens"] == 2
    assert "no valid odometry line" in s["last_error"]
    # nothing after the gap is lost: device times continue past the dropped stretch
    times = np.array([g.device_time_s for g in got])
    assert np.all(np.diff(times) > 0) and np.max(np.diff(times)) >= 40 / 50
