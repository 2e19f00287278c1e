"""All four simulated devices at once, read by the real drivers in their own threads (issue #4).

Over 20 s of one simulated drive: camera >= 14 fps with frames exactly what the renderer sent,
GNSS >= 5 Hz with positions equal to the simulated fixes to 1e-7 deg, IMU >= 90 Hz with
headings equal to the simulated yaw to 0.01 rad, wheel odometry at its rate; then every
thread stops and none is left behind.
"""

from __future__ import annotations

import threading
import time
import zlib

import numpy as np
import pytest

from seetree_appliance.cli import main
from seetree_appliance.sensors.thread import SensorThread
from seetree_appliance.sim.rig import SimulatedRig
from seetree_appliance.sim.trajectory import wrap_angle

from conftest import make_block_map

DRIVE_S = 20.0


def _crc(a: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(a).tobytes())


@pytest.fixture(scope="module")
def rig_drive():
    orchard_map = make_block_map(rows=4, trees_per_row=60, tree_spacing_m=1.0, post_every=10)
    before = {t.ident for t in threading.enumerate()}
    rig = SimulatedRig.from_map(orchard_map, seed=3)
    sources = rig.driver_sources()
    threads = {name: SensorThread(src, queue_size=1 if name == "camera" else 4) for name, src in sources.items()}
    got: dict[str, list] = {name: [] for name in threads}
    crcs: list = []
    for name, t in threads.items():
        if name == "camera":  # checksum frames as they arrive: 20 s of them would not fit in memory
            t.add_listener(lambda f: crcs.append((f.frame_number, f.receipt_s, _crc(f.rgb), _crc(f.depth_mm))))
        else:
            t.add_listener(got[name].append)
    rig.start()
    for t in threads.values():
        t.start()
    try:
        for name, t in threads.items():
            assert t.wait_opened(10.0), (name, t.stats())
        done = threading.Event()
        done.wait(DRIVE_S + 1.0)  # the drive itself: the devices and drivers run on their own meanwhile
        stats = {name: t.stats() for name, t in threads.items()}
        t_stop = time.monotonic()
        stopped = {name: t.stop(1.0) for name, t in threads.items()}
        stop_s = time.monotonic() - t_stop
    finally:
        for t in threads.values():
            t.stop()
        rig.stop()
    left = [t.name for t in threading.enumerate() if t.ident not in before and t.is_alive()]
    return dict(rig=rig, got=got, crcs=crcs, stats=stats, stopped=stopped, stop_s=stop_s, left=left)


def _rate(receipts: list[float]) -> float:
    return (len(receipts) - 1) / (receipts[-1] - receipts[0])


def test_camera_at_14_fps_with_the_renderers_frames(rig_drive):
    crcs, sent = rig_drive["crcs"], rig_drive["rig"].camera.sent
    assert crcs[-1][1] - crcs[0][1] >= DRIVE_S - 1.0
    assert _rate([c[1] for c in crcs]) >= 14.0, rig_drive["stats"]["camera"]
    for number, _, rgb_crc, depth_crc in crcs:
        assert (rgb_crc, depth_crc) == (sent[number].rgb_crc, sent[number].depth_crc), number


def test_the_rigs_clock_zero_is_when_the_first_frame_was_due(rig_drive):
    """drive time = start_s + (monotonic - started_s): each frame arrives just after its own
    drive time, the camera's warm-up render not counted."""
    rig = rig_drive["rig"]
    assert rig.started_s == rig.camera.clock_zero_s
    period_s = rig.camera.period_s
    late_s = [receipt - (rig.started_s + (number - 1) * period_s) for number, receipt, _, _ in rig_drive["crcs"]]
    assert min(late_s) >= 0.0
    assert float(np.median(late_s)) < 0.1, float(np.median(late_s))


class _FakeDevice:
    def __init__(self, name: str, started: list, warm_up_s: float = 0.0) -> None:
        self.name, self.started, self.warm_up_s = name, started, warm_up_s
        self.clock_zero_s = None

    def start(self):
        self.started.append(self.name)
        self.clock_zero_s = time.monotonic() + self.warm_up_s  # as if its warm-up took that long
        return self


def test_the_camera_starts_first_and_its_clock_zero_is_the_rigs():
    started: list = []
    rig = SimulatedRig(world=None, run=None, camera=_FakeDevice("camera", started, warm_up_s=5.0),
                       gnss=_FakeDevice("gnss", started), devices=("gnss", "camera"))
    rig.start()
    assert started == ["camera", "gnss"]
    assert rig.started_s == rig.camera.clock_zero_s
    started.clear()
    t_before = time.monotonic()
    no_camera = SimulatedRig(world=None, run=None, gnss=_FakeDevice("gnss", started), devices=("gnss",)).start()
    assert t_before <= no_camera.started_s <= time.monotonic()


def test_gnss_at_5_hz_with_the_simulated_positions(rig_drive):
    fixes = rig_drive["got"]["gnss"]
    sent = {round(s.epoch.device_time_s, 3): s.epoch for s in rig_drive["rig"].gnss.sent}
    run_gnss = rig_drive["rig"].run.gnss
    assert _rate([f.receipt_s for f in fixes]) >= 5.0 and len(fixes) >= 5 * (DRIVE_S - 1)
    for f in fixes:
        e = sent[round(f.device_time_s, 3)]
        assert abs(f.lat_deg - run_gnss.lat_deg[e.fix_index]) <= 1e-7
        assert abs(f.lon_deg - run_gnss.lon_deg[e.fix_index]) <= 1e-7


def test_imu_at_90_hz_with_the_simulated_headings(rig_drive):
    samples = rig_drive["got"]["imu"]
    emitted = {r.raw_ijkr: r for r in rig_drive["rig"].imu.log}
    assert _rate([s.receipt_s for s in samples]) >= 90.0, rig_drive["stats"]["imu"]
    errors = [abs(wrap_angle(s.heading_map_rad - emitted[tuple(round(c * 16384) for c in s.quaternion_ijkr)].yaw_map_rad))
              for s in samples]
    assert len(errors) >= 90 * (DRIVE_S - 1) and max(errors) <= 0.01


def test_wheel_odometry_at_its_rate_with_the_simulated_values(rig_drive):
    samples = rig_drive["got"]["wheel"]
    wheel = rig_drive["rig"].run.wheel
    assert _rate([s.receipt_s for s in samples]) >= 45.0
    index = {float(t): i for i, t in enumerate(wheel.t_s)}
    for s in samples:
        i = index[s.device_time_s]
        assert (s.speed_mps, s.yaw_rate_rps) == (float(wheel.v_mps[i]), float(wheel.yaw_rate_rps[i]))


def test_nothing_blocks_and_every_thread_stops(rig_drive):
    assert all(rig_drive["stopped"].values()) and rig_drive["stop_s"] < 4.0
    assert rig_drive["left"] == []
    for name, s in rig_drive["stats"].items():
        assert s["errors"] == 0 and s["state"] == "running", (name, s)


def test_doctor_sim_lists_every_device_with_its_rate(capsys, tmp_path):
    out = tmp_path / "doctor.json"
    rc = main(["doctor", "--sim", "--seconds", "4", "--json", str(out)])
    text = capsys.readouterr().out
    for device in ("camera", "gnss", "imu", "wheel"):
        assert f"\n{device}" in text
    import json

    reports = {r["device"]: r for r in json.loads(out.read_text())}
    assert set(reports) == {"camera", "gnss", "imu", "wheel"}
    assert all(r["samples"] > 0 and r["errors"] == 0 for r in reports.values())
    assert reports["gnss"]["ok"] and reports["imu"]["ok"] and reports["wheel"]["ok"]
    assert reports["imu"]["rate_hz"] >= 90 and reports["gnss"]["rate_hz"] >= 5
    # The simulated camera renders in this process: on a loaded machine its 2 s rate can dip
    # under the 14 Hz that `ok` asks of a real camera (13.7 Hz seen at load 9), and the exit
    # status follows `ok`. The 20 s rig test above holds the camera to 14 fps.
    assert reports["camera"]["rate_hz"] >= 10
    assert rc == (0 if all(r["ok"] for r in reports.values()) else 1)
