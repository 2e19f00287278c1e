"""The samples sensor threads hand off: frozen, stamped at receipt, with the device's own time.

`receipt_s` is the monotonic clock (time.monotonic, or the clock a test injects) read when
the bytes or the frame arrived. `device_time_s` is the device's own time where it has one
(GNSS UTC seconds of the day, the BNO08x report timestamp, the RealSense frame timestamp),
else None. Arrays are made read-only so that no consumer can change what another sees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def frozen_array(a: np.ndarray) -> np.ndarray:
    """`a` itself, no longer writeable (the producer must not keep writing into it)."""
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class RgbdFrame:
    receipt_s: float
    device_time_s: float | None  # camera timestamp (s)
    frame_number: int
    rgb: np.ndarray  # (H, W, 3) uint8, RGB, read-only
    depth_mm: np.ndarray  # (H, W) uint16, aligned to colour, 0 = no data, read-only
    depth_scale_m_per_unit: float  # 0.001 for a D435 at its default depth units
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float


@dataclass(frozen=True)
class GnssFix:
    receipt_s: float
    device_time_s: float | None  # UTC seconds of the day from GGA/RMC
    lat_deg: float | None  # None without a fix
    lon_deg: float | None
    altitude_m: float | None
    fix_quality: int  # GGA quality: 0 none, 1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float, 6 dead reckoning
    satellites: int
    hdop: float | None
    speed_mps: float | None  # RMC/VTG speed over ground
    course_deg: float | None  # RMC/VTG course over ground, degrees from true north, clockwise
    lat_sd_m: float | None = None  # GST
    lon_sd_m: float | None = None
    date_utc: str | None = None  # RMC date as YYYY-MM-DD
    # which receiver made the fix: "gnss" is the appliance's own; a second one (e.g. an RTK
    # reference, `seetree gnss-drift`) is recorded beside it under its own name
    receiver: str = "gnss"


@dataclass(frozen=True)
class Orientation:
    receipt_s: float
    device_time_s: float | None  # sensor report time (s)
    quaternion_ijkr: tuple[float, float, float, float]  # as the BNO08x reports it (i, j, k, real)
    yaw_rad: float  # the sensor's own yaw, counter-clockwise from its reference (east for ENU), radians
    heading_map_rad: float  # yaw in the map frame after the configured offset/declination
    accuracy_rad: float | None  # the rotation vector's estimated heading accuracy
    status: int  # 0 unreliable .. 3 high accuracy (the BNO08x calibration status)


@dataclass(frozen=True)
class WheelOdometry:
    receipt_s: float
    device_time_s: float | None
    speed_mps: float  # forward speed, negative when reversing
    yaw_rate_rps: float  # counter-clockwise positive
