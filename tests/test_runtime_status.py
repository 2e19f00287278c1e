"""The status hub: latest snapshot, subscribers, waiting for a newer one."""

from __future__ import annotations

import threading

from seetree_appliance.runtime.status import StatusHub, example_status


def test_latest_and_subscribers_see_every_publish():
    hub = StatusHub()
    assert hub.latest() is None
    seen = []
    unsubscribe = hub.subscribe(seen.append)
    hub.publish(example_status(1))
    hub.publish(example_status(2))
    unsubscribe()
    hub.publish(example_status(3))
    assert [s.seq for s in seen] == [1, 2] and hub.latest().seq == 3


def test_a_failing_subscriber_does_not_stop_the_others():
    hub = StatusHub()
    seen = []
    hub.subscribe(lambda s: 1 / 0)
    hub.subscribe(seen.append)
    hub.publish(example_status(1))
    assert seen and hub.subscriber_errors == 1


def test_wait_newer_returns_the_next_snapshot_or_none():
    hub = StatusHub()
    assert hub.wait_newer(0, timeout_s=0.01) is None
    t = threading.Thread(target=lambda: hub.publish(example_status(5)))
    t.start()
    got = hub.wait_newer(0, timeout_s=5.0)
    t.join()
    assert got is not None and got.seq == 5
    assert hub.wait_newer(5, timeout_s=0.01) is None


def test_status_line_says_where_we_are():
    assert example_status().status_line == "converged at row 7, tree 7042 (wheel_imu)"
    s = example_status(state="localizing", converged=False)
    assert s.status_line.startswith("localizing (1000 particles")
    assert "particles_xyh" not in example_status().as_dict()
