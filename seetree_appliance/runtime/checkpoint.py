"""The pose checkpoint: the last converged pose on disk, so that a restart resumes where it was.

Format (JSON, one object, UTF-8; docs/startup-and-gnss-health.md):

    {"format": "seetree-pose-checkpoint", "version": 1,
     "map": {"name": ..., "objects": N, "digest": "sha256:..."},
     "utc_s": UNIX time of the pose, "monotonic_s": time.monotonic() then, "boot_id": ...,
     "pose": {"x_m", "y_m", "heading_rad", "sd_x_m", "sd_y_m", "sd_heading_rad",
              "converged", "row", "tree_id", "lon_deg", "lat_deg"},
     "odometry_source": "wheel_imu"}

`write_checkpoint` is atomic: the text goes to a temporary file in the same directory, which
is flushed and fsync'ed, renamed over the checkpoint (`os.replace`) and the directory is
fsync'ed, so that after a crash or a power cut at any point the path holds either the old
checkpoint or the new one, never a mix. `read_checkpoint` never raises on a bad file: it
returns no pose and the reason (missing, unreadable, corrupt, version, other map, too old,
from the future, not converged) and logs it. `Checkpointer` rate-limits the writes of the
filter owner loop and only ever writes converged, trusted poses.

Pure logic plus file I/O; no threads.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from seetree_appliance import tomlschema
from seetree_appliance.errors import ConfigError
from seetree_appliance.fileio import atomic_write_bytes
from seetree_appliance.orchard.model import OrchardMap

logger = logging.getLogger("seetree.runtime.checkpoint")

FORMAT = "seetree-pose-checkpoint"
VERSION = 1
TEMP_SUFFIX = ".tmp"
MOVE_WRITE_MIN_GAP_S = 1.0  # the most often move_write_m writes (SD-card wear: one small file a second)

# Reasons `read_checkpoint` gives (CheckpointRead.reason).
OK = "ok"
MISSING = "missing"
UNREADABLE = "unreadable"
CORRUPT = "corrupt"
BAD_VERSION = "version"
OTHER_MAP = "other_map"
TOO_OLD = "too_old"
FUTURE = "future"
NOT_CONVERGED = "not_converged"

_key = tomlschema.key


@dataclass(frozen=True)
class CheckpointSettings:
    """[checkpoint] Where and how often the pose is saved, and how old a saved pose may be used."""

    path: str = _key("/var/lib/seetree/pose-checkpoint.json",
                     doc="checkpoint file; its directory must be on a persistent file system")
    interval_s: float = _key(5.0, unit="s", lo=0.2, hi=3600.0,
                             doc="at most one write per this while converged (SD-card wear)")
    stationary_refresh_s: float = _key(60.0, unit="s", lo=1.0, hi=86400.0,
                                       doc="while standing still, rewrite only this often (keeps the age fresh)")
    min_move_m: float = _key(0.1, unit="m", lo=0.0, hi=100.0,
                             doc="closer than this (and within min_turn_deg) to the last write: standing still")
    min_turn_deg: float = _key(3.0, unit="deg", lo=0.0, hi=180.0,
                               doc="heading change under which the vehicle counts as standing still")
    move_write_m: float = _key(0.5, unit="m", lo=0.0, hi=100.0,
                               doc="moved this far since the last write: write before interval_s (at most once "
                                   "a second), so a crash loses at most this much travel; 0: off")
    max_age_s: float = _key(600.0, unit="s", lo=1.0, hi=30.0 * 86400.0,
                            doc="an older checkpoint is not used to start (the vehicle may have been moved)")
    future_tolerance_s: float = _key(120.0, unit="s", lo=0.0, hi=86400.0,
                                     doc="a checkpoint stamped later than now by more than this is not used (clock)")

    def validate(self, source: str = "<settings>") -> "CheckpointSettings":
        """Self, or a ConfigError naming `source`, [checkpoint] and the key."""
        _check_keys(self, "checkpoint", source)
        if not self.path.strip():
            raise ConfigError(source, "must name a file", section="checkpoint", key="path")
        if self.stationary_refresh_s < self.interval_s:
            raise ConfigError(source, f"must be at least interval_s ({self.interval_s:g} s)",
                              section="checkpoint", key="stationary_refresh_s")
        if self.max_age_s <= self.stationary_refresh_s:
            raise ConfigError(source, f"must be above stationary_refresh_s ({self.stationary_refresh_s:g} s), "
                              "or a vehicle standing still would find its own checkpoint too old",
                              section="checkpoint", key="max_age_s")
        return self

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "<dict>") -> "CheckpointSettings":
        return _from_mapping(cls, "checkpoint", data, source).validate(source)


def _check_keys(obj, section: str, source: str) -> None:
    """Type and range of every key of a settings dataclass, as the config loader checks them."""
    for spec in tomlschema.Schema(type(obj), {section: type(obj)}).specs(section).values():
        tomlschema.check_value(spec, getattr(obj, spec.key), source)


def _from_mapping(cls, section: str, data: Mapping[str, Any], source: str):
    specs = tomlschema.Schema(cls, {section: cls}).specs(section)
    values = {}
    for k, raw in data.items():
        if k not in specs:
            raise ConfigError(source, f"unknown key{tomlschema.did_you_mean(k, specs)}; known keys in "
                              f"[{section}]: {', '.join(specs)}", section=section, key=k)
        values[k] = tomlschema.check_value(specs[k], raw, source)
    return cls(**values)


# -- map identity ---------------------------------------------------------------------------------

def map_identity(orchard_map: OrchardMap) -> dict[str, Any]:
    """Name, object count and a digest of the content (ids, kinds, rows, positions to ~1 mm,
    widths to 0.1 mm): a re-saved copy of the same map matches, an edited map does not."""
    h = hashlib.sha256()
    for o in orchard_map.objects:
        h.update(f"{o.id},{o.kind},{o.row},{o.lon_deg:.8f},{o.lat_deg:.8f},{o.width_m:.4f};".encode())
    h.update(json.dumps(orchard_map.frame.to_dict(), sort_keys=True).encode())
    return {"name": orchard_map.name, "objects": len(orchard_map), "digest": "sha256:" + h.hexdigest()}


def _boot_id() -> str | None:
    """The kernel's boot id: monotonic times compare only within one boot."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip() or None
    except OSError:
        return None


# -- the pose -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CheckpointPose:
    """A saved pose (map frame: x east, y north, heading CCW from grid east) and when it was saved."""

    x_m: float
    y_m: float
    heading_rad: float
    sd_x_m: float
    sd_y_m: float
    sd_heading_rad: float
    converged: bool
    row: int | None
    tree_id: int | None
    odometry_source: str
    utc_s: float
    monotonic_s: float | None = None
    boot_id: str | None = None

    @classmethod
    def from_estimate(cls, est, odometry_source: str, utc_s: float, monotonic_s: float | None = None,
                      boot_id: str | None = None) -> "CheckpointPose":
        """From a filter `Estimate` (seetree_appliance.localization.filter)."""
        return cls(float(est.x_m), float(est.y_m), float(est.heading_rad), float(est.sd_x_m), float(est.sd_y_m),
                   float(est.sd_heading_rad), bool(est.converged), None if est.row is None else int(est.row),
                   None if est.tree_id is None else int(est.tree_id), str(odometry_source), float(utc_s),
                   None if monotonic_s is None else float(monotonic_s), boot_id)


@dataclass(frozen=True)
class CheckpointRead:
    """What `read_checkpoint` found: the pose (None unless usable), why, and its age."""

    pose: CheckpointPose | None
    reason: str  # OK or one of the reasons above
    detail: str
    age_s: float | None = None
    path: str = ""

    @property
    def ok(self) -> bool:
        return self.pose is not None


def checkpoint_json(pose: CheckpointPose, orchard_map: OrchardMap,
                    identity: Mapping[str, Any] | None = None) -> str:
    """The checkpoint text for `pose` on `orchard_map` (`identity`: its precomputed `map_identity`)."""
    ident = dict(identity) if identity is not None else map_identity(orchard_map)
    p = {"x_m": pose.x_m, "y_m": pose.y_m, "heading_rad": pose.heading_rad, "sd_x_m": pose.sd_x_m,
         "sd_y_m": pose.sd_y_m, "sd_heading_rad": pose.sd_heading_rad, "converged": pose.converged,
         "row": pose.row, "tree_id": pose.tree_id}
    lon, lat = orchard_map.frame.to_lonlat(pose.x_m, pose.y_m)
    p["lon_deg"], p["lat_deg"] = round(float(lon), 9), round(float(lat), 9)
    doc = {"format": FORMAT, "version": VERSION, "map": ident, "utc_s": pose.utc_s,
           "monotonic_s": pose.monotonic_s, "boot_id": pose.boot_id, "pose": p,
           "odometry_source": pose.odometry_source}
    return json.dumps(doc, indent=1, allow_nan=False) + "\n"


def write_checkpoint(path: str | os.PathLike, pose: CheckpointPose, orchard_map: OrchardMap,
                     identity: Mapping[str, Any] | None = None, *, fault: int | None = None) -> None:
    """Write the checkpoint atomically (`fileio.atomic_write_bytes`: temp file in the same
    directory, write, flush, fsync, os.replace over `path`, fsync the directory). Raises OSError
    (the temp file is removed); `Checkpointer` catches and logs it. `fault` (an errno, fault
    injection) fails it as that disk would: EROFS at the temp file's creation, anything else
    (ENOSPC, EDQUOT) at its write. The file stays private (0600) and a symbolic link at `path`
    is replaced, not followed."""
    atomic_write_bytes(path, checkpoint_json(pose, orchard_map, identity).encode("utf-8"), follow_symlinks=False,
                       new_file_mode=None, temp_suffix=TEMP_SUFFIX, fault=fault)


def remove_stale_temps(path: str | os.PathLike) -> int:
    """Delete temp files a killed writer left beside `path`; returns how many."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    prefix = "." + os.path.basename(path) + "."
    n = 0
    try:
        names = os.listdir(directory)
    except OSError:
        return 0
    for name in names:
        if name.startswith(prefix) and name.endswith(TEMP_SUFFIX):
            try:
                os.unlink(os.path.join(directory, name))
                n += 1
            except OSError:
                pass
    return n


def _num(d: Mapping[str, Any], k: str, *, optional: bool = False) -> float | None:
    v = d.get(k)
    if v is None and optional:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise ValueError(f"{k} must be a finite number (got {v!r})")
    return float(v)


def _int_or_none(d: Mapping[str, Any], k: str) -> int | None:
    v = d.get(k)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{k} must be a whole number or null (got {v!r})")
    return int(v)


def parse_checkpoint(text: str) -> tuple[dict[str, Any], CheckpointPose]:
    """The map identity and pose in a checkpoint text; ValueError on anything malformed
    (BAD_VERSION is reported by the caller from the "version" field)."""
    doc = json.loads(text)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ValueError(f"not a {FORMAT} file")
    ident = doc.get("map")
    p = doc.get("pose")
    if not isinstance(ident, dict) or not isinstance(p, dict):
        raise ValueError("no map or pose object")
    if not isinstance(p.get("converged"), bool):
        raise ValueError("pose.converged must be true or false")
    src = doc.get("odometry_source")
    boot = doc.get("boot_id")
    pose = CheckpointPose(
        _num(p, "x_m"), _num(p, "y_m"), _num(p, "heading_rad"), _num(p, "sd_x_m"), _num(p, "sd_y_m"),
        _num(p, "sd_heading_rad"), p["converged"], _int_or_none(p, "row"), _int_or_none(p, "tree_id"),
        src if isinstance(src, str) else "", _num(doc, "utc_s"), _num(doc, "monotonic_s", optional=True),
        boot if isinstance(boot, str) else None)
    return ident, pose


def read_checkpoint(path: str | os.PathLike, orchard_map: OrchardMap, max_age_s: float,
                    now: float | None = None, *, now_monotonic_s: float | None = None,
                    boot_id: str | None = None, future_tolerance_s: float = 120.0,
                    require_converged: bool = True) -> CheckpointRead:
    """The saved pose if it is usable to start from, else None with the reason. Never raises.

    Age: `now` (UNIX time, default time.time()) minus the saved UTC time. When the checkpoint
    was written during this boot (same `boot_id`, default the running kernel's) and
    `now_monotonic_s` is given, the monotonic clocks are used instead, which wall-clock steps
    (NTP, GNSS time) cannot fool.
    """
    path = os.fspath(path)

    def result(pose, reason, detail, age=None) -> CheckpointRead:
        if reason != OK:
            logger.info("checkpoint %s not used: %s (%s)", path, reason, detail)
        return CheckpointRead(pose, reason, detail, age, path)

    try:
        with open(path, "rb") as f:
            raw = f.read(1 << 20)
    except FileNotFoundError:
        return result(None, MISSING, "no checkpoint file")
    except OSError as exc:
        return result(None, UNREADABLE, exc.strerror or str(exc))
    try:
        text = raw.decode("utf-8")
        doc = json.loads(text)
    except (UnicodeDecodeError, ValueError) as exc:
        return result(None, CORRUPT, f"not JSON (truncated or damaged): {exc}")
    if isinstance(doc, dict) and doc.get("format") == FORMAT and doc.get("version") != VERSION:
        return result(None, BAD_VERSION, f"version {doc.get('version')!r}, this build reads {VERSION}")
    try:
        ident, pose = parse_checkpoint(text)
    except (ValueError, TypeError) as exc:
        return result(None, CORRUPT, str(exc))
    mine = map_identity(orchard_map)
    if ident.get("digest") != mine["digest"]:
        return result(None, OTHER_MAP, f"saved on map {ident.get('name')!r} ({ident.get('objects')} objects), "
                      f"running on {mine['name']!r} ({mine['objects']} objects)")
    now = time.time() if now is None else float(now)
    boot_id = _boot_id() if boot_id is None else boot_id
    if (now_monotonic_s is not None and pose.monotonic_s is not None and pose.boot_id is not None
            and pose.boot_id == boot_id):
        age = float(now_monotonic_s) - pose.monotonic_s
        clock = "monotonic"
    else:
        age = now - pose.utc_s
        clock = "UTC"
    if age < -future_tolerance_s:
        return result(None, FUTURE, f"stamped {-age:.0f} s in the future ({clock} clock); is the clock set?", age)
    if age > max_age_s:
        return result(None, TOO_OLD, f"{age:.0f} s old ({clock} clock), the limit is {max_age_s:g} s", age)
    if require_converged and not pose.converged:
        return result(None, NOT_CONVERGED, "the saved pose was not converged", age)
    return result(pose, OK, f"{max(age, 0.0):.0f} s old ({clock} clock), row {pose.row}, tree {pose.tree_id}", age)


# -- the rate-limited writer ------------------------------------------------------------------------

class Checkpointer:
    """Called by the filter owner loop after every update; writes at most every `interval_s`.

    Only converged, trusted poses are written (so a converged checkpoint is never replaced by a
    non-converged one, nor by a pose the lost detector distrusts); while the vehicle stands
    still it rewrites only every `stationary_refresh_s`. A failed write is logged and counted,
    never raised: localization goes on without checkpoints.
    """

    def __init__(self, orchard_map: OrchardMap, settings: CheckpointSettings | None = None, *,
                 path: str | os.PathLike | None = None, clock=time.time, monotonic=time.monotonic) -> None:
        self.settings = (settings or CheckpointSettings()).validate()
        self.path = os.fspath(path) if path is not None else self.settings.path
        self.map = orchard_map
        self._ident = map_identity(orchard_map)
        self._clock = clock
        self._monotonic = monotonic
        self._boot_id = _boot_id()
        self.last_written: CheckpointPose | None = None
        self._last_write_mono: float | None = None
        self.writes = 0
        self.errors = 0
        self.last_error: str | None = None
        self.disk_fault: int | None = None  # inject_disk_fault
        removed = remove_stale_temps(self.path)
        if removed:
            logger.info("removed %d temporary checkpoint file(s) left by an interrupted write", removed)

    def offer(self, estimate, odometry_source: str, *, trusted: bool = True,
              now_utc_s: float | None = None, now_monotonic_s: float | None = None) -> bool:
        """Write `estimate` if it is due; True when a checkpoint was written."""
        if not estimate.converged or not trusted:
            return False
        mono = self._monotonic() if now_monotonic_s is None else float(now_monotonic_s)
        if self._last_write_mono is not None:
            since = mono - self._last_write_mono
            last = self.last_written
            # A moving vehicle is followed every move_write_m: after a crash (kill -9, power cut) the
            # restart's checkpoint square must still hold it (the fault suite's restart scenario).
            moved_m = math.inf if last is None else math.hypot(estimate.x_m - last.x_m, estimate.y_m - last.y_m)
            travelled = (self.settings.move_write_m > 0 and moved_m >= self.settings.move_write_m
                         and since >= MOVE_WRITE_MIN_GAP_S)
            if since < self.settings.interval_s and not travelled:
                return False
            still = (last is not None
                     and math.hypot(estimate.x_m - last.x_m, estimate.y_m - last.y_m) < self.settings.min_move_m
                     and abs(math.remainder(estimate.heading_rad - last.heading_rad, 2 * math.pi))
                     < math.radians(self.settings.min_turn_deg))
            if still and since < self.settings.stationary_refresh_s:
                return False
        utc = self._clock() if now_utc_s is None else float(now_utc_s)
        pose = CheckpointPose.from_estimate(estimate, odometry_source, utc, mono, self._boot_id)
        try:
            write_checkpoint(self.path, pose, self.map, self._ident, fault=self.disk_fault)
        except OSError as exc:
            self.errors += 1
            self.last_error = f"{self.path}: {exc.strerror or exc}"
            logger.warning("checkpoint not written: %s", self.last_error)
            self._last_write_mono = mono  # do not retry at every frame
            return False
        self.last_written = pose
        self._last_write_mono = mono
        self.writes += 1
        return True

    def inject_disk_fault(self, code: int | None) -> None:
        """Fault injection (the fault suite): writes fail with errno `code` (ENOSPC, EROFS, EDQUOT)
        until None; the checkpoint on disk stays the last one written before."""
        self.disk_fault = int(code) if code is not None else None

    def read(self, now_utc_s: float | None = None, now_monotonic_s: float | None = None) -> CheckpointRead:
        """The checkpoint at `path`, checked against this map and the settings' age limits."""
        return read_checkpoint(self.path, self.map, self.settings.max_age_s,
                               self._clock() if now_utc_s is None else now_utc_s,
                               now_monotonic_s=self._monotonic() if now_monotonic_s is None else now_monotonic_s,
                               boot_id=self._boot_id, future_tolerance_s=self.settings.future_tolerance_s)
