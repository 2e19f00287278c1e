"""The `notify_socket` pytest fixture: a stand-in for systemd's notification socket, for tests of
anything that calls sd_notify. The socket itself is `seetree_appliance.selftest.notify.NotifySocket`
(the fault suite's process scenarios listen on it too).

    from notify_harness import notify_socket   # noqa: F401  (the fixture)

    def test_service(notify_socket):
        env = notify_socket.child_env(watchdog_usec=400_000)      # NOTIFY_SOCKET, WATCHDOG_USEC
        proc = subprocess.Popen([...], env=env)
        notify_socket.wait_for("READY", "1", timeout_s=20)       # a NotifyMessage, or AssertionError
        notify_socket.assert_silent("WATCHDOG", "1", for_s=1.0, after=t)
"""

from __future__ import annotations

import pytest

from seetree_appliance.selftest.notify import NotifyMessage, NotifySocket, parse_datagram

__all__ = ["NotifyMessage", "NotifySocket", "notify_socket", "parse_datagram"]


@pytest.fixture
def notify_socket():
    """A bound NotifySocket; closed (and its directory removed) after the test."""
    ns = NotifySocket()
    try:
        yield ns
    finally:
        ns.close()
