"""`seetree doctor`: open every sensor for a few seconds and say what works and what to check.

Each device runs in its own `SensorThread` for `seconds`; the report gives per device its
state, samples, rate, errors, drops, reconnects and last error, and for a device that
delivered nothing, what to check (cable, permissions, udev rule, I2C bus). With `--sim`
the same real drivers are pointed at the simulated devices of `sim/rig.py`.
"""

from __future__ import annotations

import glob
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from seetree_appliance.sensors.thread import SensorThread

# What to check when a device delivered nothing: the common causes, most likely first.
HINTS = {
    "camera": "Check the D435 is on a USB 3 port with a USB 3 cable (`rs-enumerate-devices` lists it), and that "
              "the udev rule 99-realsense-libusb.rules is installed (without it only root can open the camera).",
    "gnss": "Check the ZED-F9P's USB cable, that the port exists (the udev rule names it /dev/seetree-gnss; "
            "otherwise it is /dev/ttyACM*), that this user is in the dialout group, and that no other program "
            "(gpsd, a running seetree service) holds the port. `seetree flash gnss` sets its NMEA output.",
    "imu": "Check the BNO085's wiring (UART: TX/RX crossed, PS0/PS1 set for UART-SHTP, 3.3 V; I2C: SDA/SCL on the "
           "configured bus, address 0x4A or 0x4B, `i2cdetect -y BUS` shows it), the port or bus number, and that "
           "this user is in the dialout (UART) or i2c group.",
    "wheel": "Check that the vehicle bridge sends $SEEWO lines to this UDP port or serial device "
             "(docs/sensors-wheel.md), and that no firewall drops them.",
}
EXPECTED_RATE_HZ = {"camera": 14.0, "gnss": 5.0, "imu": 90.0, "wheel": 10.0}


@dataclass(frozen=True)
class DeviceReport:
    device: str
    name: str
    ok: bool
    samples: int
    rate_hz: float
    errors: int
    drops: int
    opens: int
    last_error: str
    hint: str
    driver: dict

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def default_sources(gnss_port: str | None = None, imu_port: str = "/dev/seetree-imu", imu_interface: str = "uart",
                    imu_i2c_bus: int = 7, wheel_url: str = "udp://0.0.0.0:5606",
                    camera_preset: str = "848x480@15") -> dict[str, Any]:
    """The real devices, at their stable udev names (or the first candidate found)."""
    from seetree_appliance.sensors.bno08x import Bno08xSource
    from seetree_appliance.sensors.gnss_nmea import GnssNmeaSource
    from seetree_appliance.sensors.realsense import RealSenseSource
    from seetree_appliance.sensors.wheel import WheelSource

    if gnss_port is None:
        candidates = ["/dev/seetree-gnss"] + sorted(glob.glob("/dev/ttyACM*"))
        gnss_port = next((p for p in candidates if os.path.exists(p)), "/dev/seetree-gnss")
    imu = (Bno08xSource(interface="uart", port=imu_port) if imu_interface == "uart"
           else Bno08xSource(interface="i2c", i2c_bus=imu_i2c_bus))
    return {"camera": RealSenseSource(camera_preset), "gnss": GnssNmeaSource(gnss_port), "imu": imu,
            "wheel": WheelSource(wheel_url)}


def run_doctor(sources: dict[str, Any], seconds: float, *, progress: Callable[[float], None] | None = None,
               clock: Callable[[], float] = time.monotonic) -> list[DeviceReport]:
    """Run every source for `seconds` in its own thread; stop them all; report."""
    # Queues deep enough for 0.25 s of each device between drains: drops would mean nothing here.
    threads = {name: SensorThread(src, queue_size=16 if name == "camera" else 512) for name, src in sources.items()}
    stop = threading.Event()
    for t in threads.values():
        t.start()
    try:
        t0 = clock()
        while not stop.wait(0.25):  # a progress tick, not synchronisation: the threads run on their own
            for t in threads.values():
                t.queue.drain()
            elapsed = clock() - t0
            if progress:
                progress(min(elapsed, seconds))
            if elapsed >= seconds:
                break
        stats = {name: t.stats() for name, t in threads.items()}
    finally:
        for t in threads.values():
            t.stop()
    reports = []
    for name, s in stats.items():
        expected = EXPECTED_RATE_HZ.get(name, 0.0)
        ok = s["samples"] > 0 and s["rate_hz"] >= expected
        hint = ""
        if s["samples"] == 0:
            hint = HINTS.get(name, "")
        elif not ok:
            hint = f"only {s['rate_hz']:.1f} Hz, expected {expected:.0f} Hz or more. " + HINTS.get(name, "")
        reports.append(DeviceReport(name, s["device"], ok, s["samples"], s["rate_hz"], s["errors"], s["drops"],
                                    s["opens"], s["last_error"], hint, s.get("driver", {})))
    return reports


def format_reports(reports: list[DeviceReport]) -> str:
    lines = [f"{'device':7s} {'status':7s} {'samples':>8s} {'rate Hz':>8s} {'errors':>7s} {'drops':>6s} "
             f"{'opens':>5s}  name"]
    for r in reports:
        lines.append(f"{r.device:7s} {'ok' if r.ok else 'PROBLEM':7s} {r.samples:8d} {r.rate_hz:8.1f} {r.errors:7d} "
                     f"{r.drops:6d} {r.opens:5d}  {r.name}")
    for r in reports:
        if r.last_error and not r.ok:
            lines.append(f"\n{r.device}: {r.last_error}")
        if r.hint and "Check" not in r.last_error:  # the driver's own error already says what to check
            lines.append(f"{r.device}: what to check: {r.hint}")
    return "\n".join(lines)
