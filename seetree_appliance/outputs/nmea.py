"""NMEA 0183 sentences of the estimated vehicle pose: pure functions of an `ApplianceStatus`.

    lines = sentences(status)                 # ["$GPGGA,...*hh", "$GPRMC,...*hh", ...] (no CR/LF)
    payload = encode(lines)                   # b"$GPGGA,...*hh\\r\\n$GPRMC,...\\r\\n..."

Sentences (docs/outputs.md has an example of each):

- GGA  time, position (7 decimals of minutes: 1.7e-9 deg, well below a millimetre), fix
  quality, "satellites in use" (a fixed `satellites`, see below), an HDOP-like value, no
  altitude (the appliance estimates none: gpsd reports a 2D fix).
- RMC  time, status A/V, position, speed (knots), course (deg true), date, FAA mode
  indicator (E = estimated when the quality is 6).
- VTG  course (deg true), speed in knots and km/h, FAA mode indicator.
- HDT  the vehicle heading, degrees true (where the vehicle points, not where it moves).
- GST  (optional, on by default in the server) the filter's 1-sigma errors in metres: the
  covariance that the HDOP field can only hint at.

Fix quality. A converged estimate is quality 6, "estimated (dead reckoning)", with FAA mode
E: the position comes from the particle filter, not from a GNSS solution. `quality` may be
set to another value (1, 2, 4, 5) for a consumer that refuses 6; the FAA mode follows it.

Not converged. When `status.converged` is false, or the estimate has no position, the
sentences say "no fix" rather than going silent (a silent port looks like a broken cable):
GGA with the time and quality 0 and empty position fields, RMC with status V and mode N,
VTG with empty fields and mode N; HDT carries the heading when the filter has one (the IMU
heading is valid before the position converges), else an empty field.

HDOP. NMEA's HDOP is dimensionless (error = HDOP x UERE). We write the horizontal RMS error
of the estimate, sqrt(sd_x^2 + sd_y^2), divided by `uere_m` (default 1 m, so the field reads
as metres), clamped to 0.1..99.9; 99.9 when the filter gives no sd.

Satellites. gpsd 3.22 treats a GGA with fewer than 3 "satellites in use" as no fix, so the
field carries `satellites` (default 12; the estimate uses no satellites directly).

Course. RMC/VTG course is the direction of travel: the heading when driving forward, the
heading + 180 deg when `speed_mps` is negative (reversing); speed is written unsigned.

Time. hhmmss.ss from `status.utc_s` (or the `utc_s` argument), rounded to 0.01 s; empty
fields (and an empty RMC date) when there is none.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
from collections.abc import Iterable

from seetree_appliance.runtime.status import ApplianceStatus

KNOTS_PER_MPS = 3600.0 / 1852.0
EARTH_RADIUS_M = 6_371_008.8
SENTENCE_TYPES = ("GGA", "RMC", "VTG", "HDT", "GST")
DEFAULT_SENTENCES = ("GGA", "RMC", "VTG", "HDT", "GST")
QUALITY_FAA_MODE = {1: "A", 2: "D", 4: "R", 5: "F", 6: "E"}
MINUTE_DECIMALS = 7


def checksum(body: str) -> str:
    """The two hex digits of the XOR of every character between '$' and '*'."""
    c = 0
    for ch in body.encode("ascii"):
        c ^= ch
    return f"{c:02X}"


def frame(body: str) -> str:
    """'$' + body + '*' + checksum (no line end)."""
    return f"${body}*{checksum(body)}"


def encode(lines: Iterable[str]) -> bytes:
    """Sentences as bytes on the wire, each ended by CR LF."""
    return "".join(line + "\r\n" for line in lines).encode("ascii")


def _angle(value_deg: float, degree_digits: int, hemispheres: str) -> tuple[str, str]:
    """ddmm.mmmmmmm (dddmm... for longitude) and the hemisphere letter, rounded without a '60' minute."""
    scale = 10 ** MINUTE_DECIMALS
    total = round(abs(value_deg) * 60.0 * scale)  # in units of 1e-7 minutes
    deg, rem = divmod(total, 60 * scale)
    minutes, frac = divmod(rem, scale)
    hemi = hemispheres[0] if value_deg >= 0 else hemispheres[1]
    return f"{deg:0{degree_digits}d}{minutes:02d}.{frac:0{MINUTE_DECIMALS}d}", hemi


def lat_field(lat_deg: float) -> tuple[str, str]:
    return _angle(lat_deg, 2, "NS")


def lon_field(lon_deg: float) -> tuple[str, str]:
    return _angle(lon_deg, 3, "EW")


def time_fields(utc_s: float | None) -> tuple[str, str]:
    """(hhmmss.ss, ddmmyy) of a UNIX time, rounded to 0.01 s; ('', '') for None."""
    if utc_s is None or not math.isfinite(utc_s):
        return "", ""
    centis = round(utc_s * 100.0)
    seconds, cs = divmod(centis, 100)
    try:
        t = _dt.datetime.fromtimestamp(seconds, tz=_dt.timezone.utc)
    except (OverflowError, OSError, ValueError):  # no date NMEA can carry
        return "", ""
    return f"{t:%H%M%S}.{cs:02d}", f"{t:%d%m%y}"


def hdop(status: ApplianceStatus, uere_m: float = 1.0) -> float:
    """The HDOP-like field: horizontal RMS sd / uere_m, clamped to 0.1..99.9 (99.9 when unknown)."""
    sx, sy = status.sd_x_m, status.sd_y_m
    if sx is None or sy is None or not (math.isfinite(sx) and math.isfinite(sy)):
        return 99.9
    return min(99.9, max(0.1, math.hypot(sx, sy) / uere_m))


def has_fix(status: ApplianceStatus) -> bool:
    """Whether the sentences carry a position: converged, with a finite lat/lon."""
    return (bool(status.converged) and status.lat_deg is not None and status.lon_deg is not None
            and math.isfinite(status.lat_deg) and math.isfinite(status.lon_deg))


def _finite(value: float | None) -> float | None:
    return value if value is not None and math.isfinite(value) else None


def course_over_ground(status: ApplianceStatus) -> float | None:
    """Direction of travel (deg true, 0..360): the heading, turned round when reversing."""
    heading = _finite(status.heading_true_deg)
    if heading is None:
        return None
    speed = _finite(status.speed_mps)
    if speed is not None and speed < 0:
        heading += 180.0
    return heading % 360.0


def _num(value: float | None, digits: int) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def gga(status: ApplianceStatus, *, talker: str = "GP", quality: int = 6, satellites: int = 12,
        uere_m: float = 1.0, utc_s: float | None = None) -> str:
    hhmmss, _ = time_fields(status.utc_s if utc_s is None else utc_s)
    if has_fix(status):
        lat, ns = lat_field(status.lat_deg)
        lon, ew = lon_field(status.lon_deg)
        q, sats, dop = str(quality), f"{satellites:02d}", f"{hdop(status, uere_m):.1f}"
    else:
        lat = ns = lon = ew = sats = dop = ""
        q = "0"
    return frame(f"{talker}GGA,{hhmmss},{lat},{ns},{lon},{ew},{q},{sats},{dop},,M,,M,,")


def rmc(status: ApplianceStatus, *, talker: str = "GP", quality: int = 6, utc_s: float | None = None) -> str:
    hhmmss, ddmmyy = time_fields(status.utc_s if utc_s is None else utc_s)
    if has_fix(status):
        lat, ns = lat_field(status.lat_deg)
        lon, ew = lon_field(status.lon_deg)
        speed = _finite(status.speed_mps)
        knots = _num(None if speed is None else abs(speed) * KNOTS_PER_MPS, 3)
        course = _num(course_over_ground(status), 2)
        valid, mode = "A", QUALITY_FAA_MODE[quality]
    else:
        lat = ns = lon = ew = knots = course = ""
        valid, mode = "V", "N"
    return frame(f"{talker}RMC,{hhmmss},{valid},{lat},{ns},{lon},{ew},{knots},{course},{ddmmyy},,,{mode}")


def vtg(status: ApplianceStatus, *, talker: str = "GP", quality: int = 6) -> str:
    if has_fix(status):
        speed = _finite(status.speed_mps)
        course = course_over_ground(status)
        knots = _num(None if speed is None else abs(speed) * KNOTS_PER_MPS, 3)
        kmh = _num(None if speed is None else abs(speed) * 3.6, 3)
        course_s, mode = _num(course, 2), QUALITY_FAA_MODE[quality]
    else:
        course_s = knots = kmh = ""
        mode = "N"
    return frame(f"{talker}VTG,{course_s},T,,M,{knots},N,{kmh},K,{mode}")


def hdt(status: ApplianceStatus, *, talker: str = "GP") -> str:
    heading = _finite(status.heading_true_deg)
    return frame(f"{talker}HDT,{_num(None if heading is None else heading % 360.0, 2)},T")


def gst(status: ApplianceStatus, *, talker: str = "GP", utc_s: float | None = None) -> str:
    """Position error statistics: lat/lon 1-sigma in metres (the map frame is east/north, so
    sd_y is the latitude error and sd_x the longitude error); no range RMS, no altitude."""
    hhmmss, _ = time_fields(status.utc_s if utc_s is None else utc_s)
    sx, sy = _finite(status.sd_x_m), _finite(status.sd_y_m)
    if has_fix(status) and sx is not None and sy is not None:
        major, minor = max(sx, sy), min(sx, sy)
        orient = "0.0" if sy >= sx else "90.0"  # axis-aligned ellipse: north when lat error dominates
        fields = f",{major:.3f},{minor:.3f},{orient},{sy:.3f},{sx:.3f},"
    else:
        fields = ",,,,,,"
    return frame(f"{talker}GST,{hhmmss},{fields}")


def sentences(status: ApplianceStatus, *, talker: str = "GP", quality: int = 6, satellites: int = 12,
              uere_m: float = 1.0, types: Iterable[str] = DEFAULT_SENTENCES,
              utc_s: float | None = None) -> list[str]:
    """The sentences of one snapshot, in the order of `types` (a subset of SENTENCE_TYPES).

    `utc_s` overrides the snapshot's time (the server uses it for repeats, see nmea_server).
    """
    check_talker(talker)
    if quality not in QUALITY_FAA_MODE:
        raise ValueError(f"quality must be one of {sorted(QUALITY_FAA_MODE)}, not {quality!r}")
    out = []
    for kind in types:
        if kind == "GGA":
            out.append(gga(status, talker=talker, quality=quality, satellites=satellites, uere_m=uere_m,
                           utc_s=utc_s))
        elif kind == "RMC":
            out.append(rmc(status, talker=talker, quality=quality, utc_s=utc_s))
        elif kind == "VTG":
            out.append(vtg(status, talker=talker, quality=quality))
        elif kind == "HDT":
            out.append(hdt(status, talker=talker))
        elif kind == "GST":
            out.append(gst(status, talker=talker, utc_s=utc_s))
        else:
            raise ValueError(f"unknown sentence type {kind!r} (known: {', '.join(SENTENCE_TYPES)})")
    return out


def check_talker(talker: str) -> None:
    if not (isinstance(talker, str) and len(talker) == 2 and talker.isascii() and talker.isalpha()
            and talker.isupper()):
        raise ValueError(f"talker must be two capital letters such as GP or GN, not {talker!r}")


def dead_reckon(status: ApplianceStatus, dt_s: float) -> ApplianceStatus:
    """The snapshot carried `dt_s` seconds forward at its speed and heading (constant velocity,
    local flat earth: fine for the fraction of a second the server repeats a snapshot).
    utc_s and monotonic_s advance by dt_s; a snapshot without a fix, speed or heading only has
    its times advanced."""
    changes: dict = {"monotonic_s": status.monotonic_s + dt_s}
    if status.utc_s is not None:
        changes["utc_s"] = status.utc_s + dt_s
    speed, heading = _finite(status.speed_mps), _finite(status.heading_true_deg)
    if has_fix(status) and speed is not None and heading is not None and dt_s > 0:
        dist = speed * dt_s
        north, east = dist * math.cos(math.radians(heading)), dist * math.sin(math.radians(heading))
        lat = status.lat_deg
        changes["lat_deg"] = lat + math.degrees(north / EARTH_RADIUS_M)
        changes["lon_deg"] = status.lon_deg + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(lat))))
        if status.x_m is not None and status.y_m is not None and status.heading_rad is not None:
            changes["x_m"] = status.x_m + dist * math.cos(status.heading_rad)
            changes["y_m"] = status.y_m + dist * math.sin(status.heading_rad)
    return dataclasses.replace(status, **changes)


__all__ = ["DEFAULT_SENTENCES", "QUALITY_FAA_MODE", "SENTENCE_TYPES", "checksum", "course_over_ground",
           "dead_reckon", "encode", "frame", "gga", "gst", "has_fix", "hdop", "hdt", "lat_field", "lon_field",
           "rmc", "sentences", "time_fields", "vtg"]
