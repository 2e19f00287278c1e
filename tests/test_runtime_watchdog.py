"""systemd notifications and the watchdog (seetree_appliance/runtime/watchdog.py, docs/systemd.md).

The child-process tests run a small script that behaves like `seetree run` (status, READY=1
after its "sensors" deliver, a filter loop stamping a heartbeat, the watchdog thread) under a
fake systemd notification socket (tests/notify_harness.py), then make its loop hang or a
sensor go stale through commands on its stdin. Waits are on the socket, with timeouts.
"""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from notify_harness import NotifySocket, notify_socket, parse_datagram  # noqa: F401  (fixture)
from seetree_appliance.errors import ConfigError
from seetree_appliance.runtime.status import example_status
from seetree_appliance.runtime.watchdog import (
    SystemdNotifier,
    Watchdog,
    WatchdogConfig,
    ages_from_stats,
    sanitize,
    status_subscriber,
    watchdog_config_from_mapping,
    watchdog_interval_s,
)

ROOT = Path(__file__).resolve().parents[1]
WATCHDOG_USEC = 400_000  # pings every 0.2 s
LOOP_STALE_S = 0.3

CHILD = textwrap.dedent(f"""
    import logging, sys, threading, time
    from seetree_appliance.runtime.watchdog import SystemdNotifier, Watchdog, watchdog_config_from_mapping

    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    cfg = watchdog_config_from_mapping({{"loop_stale_s": {LOOP_STALE_S}, "required_sensors": "camera,imu",
                                        "camera_max_age_s": 0.3, "imu_max_age_s": 0.3,
                                        "status_min_interval_s": 0.0}}, "child.toml")
    notifier = SystemdNotifier(status_min_interval_s=cfg.status_min_interval_s)
    last = {{"camera": None, "imu": None}}
    stale = set()
    running = threading.Event(); running.set()   # cleared: the filter loop hangs
    quit_ = threading.Event()
    heartbeat = [None]

    def control():                # commands from the test, one per line
        for line in sys.stdin:
            cmd = line.split()
            if cmd == ["hang"]: running.clear()
            elif cmd == ["unhang"]: running.set()
            elif cmd[:1] == ["stale"]: stale.add(cmd[1])
            elif cmd[:1] == ["fresh"]: stale.discard(cmd[1])
            elif cmd == ["quit"]: break
            print("ack", *cmd, flush=True)
        quit_.set(); running.set()

    def sensors():                # like SensorThreads: stamp each sample's arrival
        while not quit_.wait(0.02):
            for name in last:
                if name not in stale:
                    last[name] = time.monotonic()

    def ages():
        now = time.monotonic()
        return {{n: None if t is None else now - t for n, t in last.items()}}

    threading.Thread(target=control, daemon=True).start()
    threading.Thread(target=sensors, daemon=True).start()
    dog = Watchdog(notifier, cfg, heartbeat=lambda: heartbeat[0], sensor_ages=ages)
    notifier.status("waiting for sensors")
    ready = False
    while not quit_.is_set():     # the "filter loop"
        running.wait()            # a hung loop blocks here and stamps no heartbeat
        heartbeat[0] = time.monotonic()
        if not ready and all(t is not None for t in last.values()):
            notifier.ready("localizing")
            dog.start()
            ready = True
        quit_.wait(0.02)
    t0 = time.monotonic()
    stopped = dog.stop()
    notifier.stopping()
    print("stopped", stopped, round(time.monotonic() - t0, 3), dog.stopped_pinging, flush=True)
""")


@pytest.fixture
def child(tmp_path, notify_socket):
    """Start the child under the fake socket; yields (proc, socket); always ends it."""
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    procs = []

    def start(**env_kw):
        env = notify_socket.child_env(**env_kw)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        proc = subprocess.Popen([sys.executable, str(script)], env=env, stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
        procs.append(proc)
        return proc

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.wait(5)


def command(proc, text: str) -> float:
    """Send a command and wait for the child's ack line; the monotonic time of the ack."""
    proc.stdin.write(text + "\n")
    proc.stdin.flush()
    line = proc.stdout.readline().strip()
    assert line == "ack " + text, line
    return time.monotonic()


def finish(proc) -> tuple[str, str]:
    out, err = proc.communicate("quit\n", timeout=10)
    assert proc.returncode == 0, err
    return out, err


# -- the child process under a fake systemd ---------------------------------------------------
def test_ready_status_and_regular_watchdog_pings(child, notify_socket):
    proc = child(watchdog_usec=WATCHDOG_USEC)
    waiting = notify_socket.wait_for("STATUS", "waiting for sensors", timeout_s=20)
    ready = notify_socket.wait_for("READY", "1", timeout_s=10)
    assert ready.get("STATUS") == "localizing"
    assert ready.pid == proc.pid and waiting.t <= ready.t  # from the main process (NotifyAccess=main)
    pings = notify_socket.wait_count("WATCHDOG", "1", 6, timeout_s=10)
    assert pings[0].t >= ready.t  # the watchdog starts after READY=1
    gaps = sorted(NotifySocket.intervals(pings))
    median = gaps[len(gaps) // 2]
    assert 0.1 <= median <= 0.4, gaps  # half of WATCHDOG_USEC = 0.2 s
    out, err = finish(proc)
    stopping = notify_socket.wait_for("STOPPING", "1", timeout_s=5)
    assert stopping.t > pings[-1].t
    _, ok, stop_s, losses = out.split()[-4:]
    assert ok == "True" and float(stop_s) < 1.0 and losses == "0"


def test_no_watchdog_ping_once_the_filter_loop_hangs(child, notify_socket):
    proc = child(watchdog_usec=WATCHDOG_USEC)
    notify_socket.wait_for("READY", "1", timeout_s=20)
    notify_socket.wait_count("WATCHDOG", "1", 3, timeout_s=10)
    t_hang = command(proc, "hang")
    why = notify_socket.wait_for("STATUS", timeout_s=5, after=t_hang,
                                 where=lambda m: m.get("STATUS").startswith("unhealthy: filter loop stalled"))
    # pings may go on until the heartbeat is loop_stale_s old (plus one check period), never after
    late = notify_socket.matching("WATCHDOG", "1", after=t_hang)
    assert all(m.t - t_hang < LOOP_STALE_S + 1.0 for m in late), [m.t - t_hang for m in late]
    notify_socket.assert_silent("WATCHDOG", "1", for_s=1.0, after=why.t)  # 5 ping periods
    # a loop that recovers (systemd would have killed it by now) gets the pings back
    t_back = command(proc, "unhang")
    notify_socket.wait_for("WATCHDOG", "1", timeout_s=5, after=t_back)
    out, err = finish(proc)
    assert err.count("not pinging systemd: filter loop stalled") == 1, err  # logged once, not per tick
    assert "healthy again" in err and out.split()[-1] == "1"


def test_no_watchdog_ping_while_a_required_sensor_is_stale(child, notify_socket):
    proc = child(watchdog_usec=WATCHDOG_USEC)
    notify_socket.wait_for("READY", "1", timeout_s=20)
    notify_socket.wait_count("WATCHDOG", "1", 3, timeout_s=10)
    t_stale = command(proc, "stale imu")
    why = notify_socket.wait_for("STATUS", timeout_s=5, after=t_stale,
                                 where=lambda m: "required sensor imu stale" in m.get("STATUS"))
    notify_socket.assert_silent("WATCHDOG", "1", for_s=1.0, after=why.t)
    t_fresh = command(proc, "fresh imu")
    notify_socket.wait_for("WATCHDOG", "1", timeout_s=5, after=t_fresh)
    _, err = finish(proc)
    assert err.count("not pinging systemd: required sensor imu stale") == 1, err


def test_without_watchdog_usec_it_notifies_but_never_pings(child, notify_socket):
    proc = child()  # NOTIFY_SOCKET only: Type=notify without WatchdogSec=
    ready = notify_socket.wait_for("READY", "1", timeout_s=20)
    command(proc, "fresh camera")  # a round trip: the child is past READY and running
    notify_socket.assert_silent("WATCHDOG", for_s=0.5, after=ready.t - 1.0)
    _, err = finish(proc)
    assert "watchdog off" in err


def test_watchdog_pid_of_another_process_turns_the_watchdog_off(child, notify_socket):
    proc = child(watchdog_usec=WATCHDOG_USEC, watchdog_pid=1)
    ready = notify_socket.wait_for("READY", "1", timeout_s=20)
    notify_socket.assert_silent("WATCHDOG", for_s=0.6, after=ready.t - 1.0)
    finish(proc)


def test_without_notify_socket_the_child_runs_and_exits(tmp_path):
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    env["PYTHONPATH"] = str(ROOT)
    env["WATCHDOG_USEC"] = str(WATCHDOG_USEC)  # a watchdog interval alone does nothing
    proc = subprocess.run([sys.executable, str(script)], input="quit\n", env=env, capture_output=True,
                          text=True, timeout=20)
    assert proc.returncode == 0, proc.stderr
    assert "stopped True" in proc.stdout


# -- in process -------------------------------------------------------------------------------
@pytest.fixture
def no_systemd(monkeypatch):
    for name in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
        monkeypatch.delenv(name, raising=False)


def test_no_notify_socket_is_a_no_op(no_systemd):
    n = SystemdNotifier()
    assert not n.enabled
    assert not any([n.ready(), n.status("x"), n.stopping(), n.watchdog_ping(), n.extend_timeout(5), n.flush()])
    dog = Watchdog(n, WatchdogConfig(required_sensors=""), heartbeat=time.monotonic, interval_s=1.0)
    assert not dog.enabled and dog.start() is dog and not dog.alive and dog.stop()


def test_unreachable_notify_socket_is_a_warning_not_an_error(monkeypatch, tmp_path, caplog):
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "missing.sock"))
    with caplog.at_level(logging.WARNING, logger="seetree.watchdog"):
        n = SystemdNotifier()
    assert not n.enabled and not n.ready()
    assert "cannot be reached" in caplog.text


@pytest.mark.parametrize("env, expected", [
    ({}, None), ({"WATCHDOG_USEC": "10000000"}, 10.0), ({"WATCHDOG_USEC": "abc"}, None),
    ({"WATCHDOG_USEC": "0"}, None), ({"WATCHDOG_USEC": "-5"}, None),
    ({"WATCHDOG_USEC": "400000", "WATCHDOG_PID": "42"}, 0.4),
    ({"WATCHDOG_USEC": "400000", "WATCHDOG_PID": "43"}, None),
    ({"WATCHDOG_USEC": "400000", "WATCHDOG_PID": "x"}, None),
])
def test_watchdog_interval_from_the_environment(env, expected):
    assert watchdog_interval_s(env, pid=42) == expected


def test_status_only_on_change_and_rate_limited(monkeypatch, notify_socket):
    monkeypatch.setenv("NOTIFY_SOCKET", notify_socket.path)
    now = [100.0]
    n = SystemdNotifier(status_min_interval_s=1.0, clock=lambda: now[0])
    assert n.enabled
    assert n.status("waiting for sensors")
    assert not n.status("waiting for sensors")  # unchanged
    now[0] += 0.2
    assert not n.status("localizing (1000 particles, wheel)")  # too soon: held back
    assert not n.status("localizing (1000 particles, wheel_imu)")  # the latest wins
    assert not n.flush()
    now[0] += 1.0
    assert n.flush()
    assert not n.flush()
    now[0] += 0.1
    assert n.status("unhealthy: x", force=True)
    statuses = [m.get("STATUS") for m in notify_socket.wait_count("STATUS", None, 3, timeout_s=5)]
    assert statuses == ["waiting for sensors", "localizing (1000 particles, wheel_imu)", "unhealthy: x"]
    n.close()


def test_status_text_cannot_inject_assignments(monkeypatch, notify_socket):
    monkeypatch.setenv("NOTIFY_SOCKET", notify_socket.path)
    n = SystemdNotifier(status_min_interval_s=0.0)
    assert n.status("row 7\nWATCHDOG=1\nREADY=1 ° tree")
    msg = notify_socket.wait_for("STATUS", timeout_s=5)
    assert msg.fields == {"STATUS": "row 7 WATCHDOG=1 READY=1 ? tree"}
    assert sanitize("x" * 500).endswith("...") and len(sanitize("x" * 500)) == 200
    assert parse_datagram(b"READY=1\nSTATUS=a=b\njunk") == {"READY": "1", "STATUS": "a=b"}


def test_ready_stopping_extend_timeout_and_the_status_subscriber(monkeypatch, notify_socket):
    monkeypatch.setenv("NOTIFY_SOCKET", notify_socket.path)
    n = SystemdNotifier(status_min_interval_s=0.0)
    assert n.ready("localizing") and n.extend_timeout(30) and n.stopping()
    status_subscriber(n)(example_status())
    got = notify_socket.wait_count("STATUS", None, 3, timeout_s=5)
    assert got[0].fields == {"READY": "1", "STATUS": "localizing"}
    assert notify_socket.wait_for("EXTEND_TIMEOUT_USEC").get("EXTEND_TIMEOUT_USEC") == "30000000"
    assert got[1].fields == {"STOPPING": "1", "STATUS": "stopping"}
    assert got[2].get("STATUS") == "converged at row 7, tree 7042 (wheel_imu)"
    assert got[0].pid == os.getpid()


def test_abstract_socket_names(monkeypatch):
    name = f"seetree-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(5)
    try:
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        assert SystemdNotifier().ready()
        assert sock.recv(100) == b"READY=1"
    finally:
        sock.close()


def test_health_reasons(no_systemd):
    now = [50.0]
    beat = [None]
    ages = {"camera": 0.1, "imu": None}
    extra = [None]
    cfg = WatchdogConfig(loop_stale_s=2.0, required_sensors="camera, imu", camera_max_age_s=1.0, imu_max_age_s=0.5)
    dog = Watchdog(SystemdNotifier(), cfg, heartbeat=lambda: beat[0], sensor_ages=lambda: ages,
                   checks=[lambda: extra[0]], interval_s=10.0, clock=lambda: now[0])
    assert dog.problem() == "filter loop has not started"
    beat[0] = 49.0
    assert dog.problem() == "required sensor imu has sent nothing yet"
    ages["imu"] = 0.7
    assert dog.problem() == "required sensor imu stale: newest sample 0.7 s old (limit 0.5 s)"
    ages["imu"] = 0.2
    assert dog.healthy()
    extra[0] = "the filter owner loop died"
    assert dog.problem() == "the filter owner loop died"
    extra[0] = None
    del ages["camera"]
    assert dog.problem() == "required sensor camera is not running"
    ages["camera"] = 0.3
    now[0] = 51.5
    assert dog.problem() == "filter loop stalled: no iteration for 2.5 s (limit 2 s)"
    dog.heartbeat = lambda: 1 / 0
    assert dog.problem().startswith("filter loop heartbeat unreadable (ZeroDivisionError")


def test_ages_from_sensor_thread_stats():
    stats = {"camera": {"last_sample_age_s": 0.05, "state": "running"}, "gnss": {"last_sample_age_s": None}}
    assert ages_from_stats(lambda: stats)() == {"camera": 0.05, "gnss": None}


def test_stop_returns_within_a_second(monkeypatch, notify_socket):
    monkeypatch.setenv("NOTIFY_SOCKET", notify_socket.path)
    dog = Watchdog(SystemdNotifier(), WatchdogConfig(required_sensors=""), heartbeat=time.monotonic,
                   interval_s=20.0)
    dog.start()
    notify_socket.wait_for("WATCHDOG", "1", timeout_s=5)  # the first ping goes out at once
    t0 = time.monotonic()
    assert dog.stop(timeout_s=1.0)
    assert time.monotonic() - t0 < 1.0 and not dog.alive and dog.pings == 1
    with pytest.raises(RuntimeError):
        dog.start()


# -- settings ---------------------------------------------------------------------------------
def test_settings_defaults_and_overrides():
    cfg = watchdog_config_from_mapping({})
    # the camera alone: a silent IMU is bridged by the wheels, a restart would not bring it back (docs/reliability.md)
    assert cfg == WatchdogConfig() and cfg.required == {"camera": 2.0}
    cfg = watchdog_config_from_mapping({"required_sensors": "wheel , gnss", "gnss_max_age_s": 3})
    assert cfg.required == {"wheel": 2.0, "gnss": 3.0} and isinstance(cfg.gnss_max_age_s, float)
    assert watchdog_config_from_mapping({"required_sensors": ""}).required == {}


@pytest.mark.parametrize("table, key, words", [
    ({"required_sensors": "camera,lidar"}, "required_sensors", "unknown sensor 'lidar'"),
    ({"required_sensors": "imu,camera,imu"}, "required_sensors", "more than once"),
    ({"loop_stale_s": 0}, "loop_stale_s", "between 0.05 and 60 s"),
    ({"loop_stale_s": "3"}, "loop_stale_s", "must be"),
    ({"imu_max_age_s": 500.0}, "imu_max_age_s", "between"),
    ({"loop_stal_s": 1.0}, "loop_stal_s", "did you mean 'loop_stale_s'"),
])
def test_settings_errors_name_the_section_and_key(table, key, words):
    with pytest.raises(ConfigError) as info:
        watchdog_config_from_mapping(table, "/etc/seetree/seetree.toml")
    err = info.value
    assert err.section == "watchdog" and err.key == key and words in str(err), str(err)
    assert err.exit_code == 2 and str(err).startswith("config file /etc/seetree/seetree.toml, section [watchdog]")


def test_a_required_sensor_that_is_switched_off_is_a_config_error():
    cfg = WatchdogConfig(required_sensors="camera,imu")
    cfg.check_available(("camera", "gnss", "imu"))
    with pytest.raises(ConfigError) as info:
        cfg.check_available(("camera", "gnss"), "a.toml")
    assert info.value.key == "required_sensors" and "requires imu" in str(info.value)
    with pytest.raises(ConfigError):
        watchdog_config_from_mapping(["not", "a", "table"])
