"""The sensor thread contract: hand-off, drop-oldest, reconnect with a recorded gap, clean stop."""

from __future__ import annotations

import threading

import pytest

from seetree_appliance.errors import DeviceError
from seetree_appliance.sensors.thread import SampleQueue, SensorThread


UNPLUG = object()  # put into a ScriptedSource: its next read raises as an unplugged device does


class ScriptedSource:
    """A fake device driven by the test: samples arrive when the test puts them in."""

    name = "scripted"

    def __init__(self, fail_opens: int = 0) -> None:
        self.incoming: SampleQueue = SampleQueue(1000)
        self.fail_opens = fail_opens
        self.opens = 0
        self.closes = 0

    def open(self, clock) -> None:
        self.opens += 1
        if self.opens <= self.fail_opens:
            raise DeviceError("scripted", "no answer", hint="check the cable")

    def read(self, timeout_s: float):
        item = self.incoming.get(timeout_s)
        if item is UNPLUG:
            raise DeviceError("scripted", "device vanished")
        return item

    def close(self) -> None:
        self.closes += 1

    def stats(self) -> dict:
        return {"bad_checksums": 0}


def test_queue_drops_the_oldest_and_counts():
    q = SampleQueue(3)
    for i in range(5):
        q.put(i)
    assert q.drain() == [2, 3, 4] and q.drops == 2
    assert q.get(timeout_s=0.0) is None


def test_samples_are_handed_off_in_order_and_the_thread_stops_within_a_second():
    src = ScriptedSource()
    t = SensorThread(src, queue_size=10).start()
    assert t.wait_opened(2.0)
    for i in range(5):
        src.incoming.put(i)
    got = [t.queue.get(timeout_s=2.0) for _ in range(5)]
    assert got == [0, 1, 2, 3, 4]
    assert t.stop(timeout_s=1.0) and not t.alive
    s = t.stats()
    assert s["samples"] == 5 and s["state"] == "stopped" and s["driver"] == {"bad_checksums": 0}
    assert src.closes == 1
    assert t.stop() is True  # idempotent


def test_a_failed_open_is_retried_with_backoff_and_counted():
    src = ScriptedSource(fail_opens=2)
    t = SensorThread(src, backoff_initial_s=0.01, backoff_max_s=0.02).start()
    assert t.wait_opened(2.0)
    t.stop()
    s = t.stats()
    assert src.opens == 3 and s["errors"] == 2 and "no answer" in s["last_error"] and s["opens"] == 1


def test_an_unplugged_device_is_reopened_and_the_gap_reported():
    ticks = iter(range(10_000))
    clock = lambda: float(next(ticks))  # a deterministic clock: one second per reading
    src = ScriptedSource()
    seen = threading.Event()
    t = SensorThread(src, backoff_initial_s=0.01, clock=clock)
    t.add_listener(lambda s: seen.set() if s == "after" else None)
    t.start()
    assert t.wait_opened(2.0)
    src.incoming.put("before")
    assert t.queue.get(timeout_s=2.0) == "before"
    # The driver raises, the thread closes it and reopens.
    src.incoming.put(UNPLUG)
    src.incoming.put("after")
    assert seen.wait(2.0)
    t.stop()
    s = t.stats()
    assert src.opens >= 2 and src.closes >= 1
    assert len(s["gaps_s"]) == 1 and s["gaps_s"][0] > 0 and s["in_gap_s"] is None
    assert t.queue.drain()[-1] == "after"


def test_a_full_queue_keeps_the_freshest_samples():
    src = ScriptedSource()
    t = SensorThread(src, queue_size=2)
    delivered = threading.Event()
    t.add_listener(lambda s: delivered.set() if s == 9 else None)
    t.start()
    for i in range(10):
        src.incoming.put(i)
    assert delivered.wait(2.0)
    t.stop()
    assert t.queue.drain() == [8, 9] and t.stats()["drops"] == 8


def test_queue_size_must_be_positive():
    with pytest.raises(ValueError):
        SampleQueue(0)


class SlowOpenSource(ScriptedSource):
    """An open that would take 30 s (a device that never answers) unless aborted."""

    def __init__(self) -> None:
        super().__init__()
        self.aborted = threading.Event()
        self.opening = threading.Event()

    def open(self, clock) -> None:
        self.opening.set()
        if self.aborted.wait(30.0):
            raise DeviceError("slow", "open abandoned")

    def abort(self) -> None:
        self.aborted.set()


def test_stop_aborts_an_open_in_progress():
    src = SlowOpenSource()
    t = SensorThread(src).start()
    assert src.opening.wait(2.0)
    assert t.stop(timeout_s=1.0) and not t.alive
    assert src.aborted.is_set()


class HotplugSource(ScriptedSource):
    """A device on a path: absent until the test plugs it in; opens fail while it is absent.
    `plug_during_open` plugs it in inside the failing open (it came back mid-open)."""

    def __init__(self, plug_during_open: bool = False) -> None:
        super().__init__()
        self.there = False
        self.plug_during_open = plug_during_open
        self.failed = threading.Event()

    def present(self) -> bool:
        return self.there

    def open(self, clock) -> None:
        self.opens += 1
        if not self.there:
            if self.plug_during_open:
                self.there = True
            self.failed.set()
            raise DeviceError("hotplug", "no such port")


def test_a_device_that_comes_back_is_opened_at_once_not_after_the_backoff():
    src = HotplugSource()
    t = SensorThread(src, backoff_initial_s=60.0, backoff_max_s=60.0).start()
    try:
        assert src.failed.wait(2.0)  # the first open failed: a 60 s backoff has begun
        src.there = True  # the cable goes back in
        assert t.wait_opened(5.0), "the backoff was not cut short when the device came back"
        assert src.opens == 2 and t.stats()["hotplugs"] == 1
    finally:
        t.stop()


def test_a_device_that_came_back_during_the_failed_open_is_retried_at_once():
    src = HotplugSource(plug_during_open=True)
    t = SensorThread(src, backoff_initial_s=60.0, backoff_max_s=60.0).start()
    try:
        assert t.wait_opened(5.0)
        assert src.opens == 2
    finally:
        t.stop()


def test_without_a_presence_check_the_backoff_runs_its_course():
    src = ScriptedSource(fail_opens=1)
    t = SensorThread(src, backoff_initial_s=60.0, backoff_max_s=60.0).start()
    try:
        assert not t.wait_opened(0.5)  # the 60 s backoff is still running
        assert src.opens == 1
    finally:
        assert t.stop(timeout_s=1.0)


def test_port_presence_is_known_only_for_paths(tmp_path):
    from seetree_appliance.sensors.thread import port_present

    node = tmp_path / "ttyACM0"
    assert port_present(str(node)) is False
    node.write_text("")
    assert port_present(str(node)) is True
    assert port_present("socket://127.0.0.1:2947") is None and port_present("COM3") is None
