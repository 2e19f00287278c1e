"""GNSS health, and the choice of the odometry source that feeds the filter.

`GnssHealth` is fed every `GnssFix` (`on_fix`) and the vehicle's own motion (`on_motion`:
distance increments from the wheels with the IMU's, or the filter's, heading). It judges
each fix against that motion:

- `no_fix`: fix quality 0, or no fix for `fix_timeout_s` (`check(now)`: unplugged, dead);
- `garbage`: missing, non-finite or impossible lat/lon (or a position the map frame cannot take);
- `poor`: HDOP above `max_hdop`, or fewer than `min_satellites`;
- `stale`: the same device time as the fix before (a repeated sentence);
- `frozen`: the same position, fix after fix, while the vehicle moved `frozen_min_motion_m`
  (the dead-reckoned displacement, or the path length where the track has no heading);
- `jump`: the displacement since the previous fix differs from the odometry's by more than
  jump_base_m + jump_per_hdop_m * HDOP + jump_motion_frac * |odometry| + jump_rate_mps * dt
  (the paper's geomagnetic-storm concern: a receiver that leaps);
- `drift`: the same test over the last `drift_window_s`, with its own allowances: a slow
  walk-away that no single step reveals; and over the last `stride_window_s`, along the travel
  only, against `stride_base_m` + `stride_motion_frac` * travel while the vehicle moves: what
  GNSS odometry turns into distance (a receiver that runs ahead, falls behind or stops), caught
  before the filter follows it past a tree spacing.

Any of these makes GNSS unusable at once; it is used again only after `recover_s` of clean
fixes (hysteresis; `startup_good_s` at power-on). A clean fix can still make GNSS `suspect`:
the along-track test over a shorter window (`suspect_window_s`) with tighter allowances. It
costs no recovery wait: GNSS is passed over for `suspect_hold_s` and used again as soon as it
agrees with the wheels; it catches a receiver that runs ahead within a second, long before the
filter follows it past a tree, at the price of short spells on the next source when the wheels
slip or the receiver wanders. `OdometrySelector` then picks the first
usable source of a preference list (default gnss, wheel_imu, visual, wheel) and reports which
one is in use and why. The filter keeps running across a switch: only the increments' source
(and their motion noise) changes. Pure logic, no threads, one clock (the fixes' receipt_s).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Mapping

from seetree_appliance import tomlschema
from seetree_appliance.errors import ConfigError
from seetree_appliance.odometry.increments import ODOMETRY_SOURCES
from seetree_appliance.orchard.frames import MapFrame
from seetree_appliance.runtime.checkpoint import _check_keys, _from_mapping
from seetree_appliance.sensors.samples import GnssFix

_key = tomlschema.key

OK = "ok"
RECOVERING = "recovering"
SUSPECT = "suspect"
PROBLEMS = ("no_fix", "garbage", "poor", "stale", "frozen", "jump", "drift")


@dataclass(frozen=True)
class GnssHealthSettings:
    """[gnss_health] When GNSS is trusted as odometry, and what replaces it."""

    preference: str = _key("gnss,wheel_imu,visual,wheel",
                           doc="odometry sources, most preferred first, comma-separated")
    max_hdop: float = _key(5.0, lo=0.5, hi=50.0, doc="a fix with a larger HDOP is poor")
    min_satellites: int = _key(4, lo=0, hi=64, doc="a fix with fewer satellites is poor")
    fix_timeout_s: float = _key(2.0, unit="s", lo=0.1, hi=60.0, doc="no fix for this long: GNSS is gone")
    jump_base_m: float = _key(1.0, unit="m", lo=0.05, hi=100.0,
                              doc="jump test: allowed step disagreement with the odometry")
    jump_per_hdop_m: float = _key(0.5, unit="m", lo=0.0, hi=50.0, doc="jump test: plus this per unit of HDOP")
    jump_motion_frac: float = _key(0.2, lo=0.0, hi=2.0, doc="jump test: plus this fraction of the odometry step")
    jump_rate_mps: float = _key(1.0, unit="m/s", lo=0.0, hi=50.0,
                                doc="jump test: plus this times the time between the fixes")
    drift_window_s: float = _key(10.0, unit="s", lo=1.0, hi=600.0, doc="drift test: the window")
    drift_base_m: float = _key(1.0, unit="m", lo=0.05, hi=100.0, doc="drift test: allowed disagreement over the window")
    drift_per_hdop_m: float = _key(0.5, unit="m", lo=0.0, hi=50.0, doc="drift test: plus this per unit of HDOP")
    drift_motion_frac: float = _key(0.12, lo=0.0, hi=2.0,
                                    doc="drift test: plus this fraction of the odometry's travel (heading bias, slip)")
    frozen_epsilon_m: float = _key(0.005, unit="m", lo=0.0, hi=1.0, doc="fixes closer than this count as the same")
    frozen_min_motion_m: float = _key(0.2, unit="m", lo=0.01, hi=100.0,
                                      doc="the same position while the vehicle moved this far: frozen")
    stride_window_s: float = _key(4.0, unit="s", lo=0.5, hi=60.0,
                                  doc="along-track test: the window (what GNSS odometry turns into distance)")
    stride_base_m: float = _key(0.35, unit="m", lo=0.01, hi=100.0,
                                doc="along-track test: allowed disagreement with the odometry's travel "
                                    "(a wheel slip burst, the receiver's own wander)")
    stride_motion_frac: float = _key(0.1, lo=0.0, hi=2.0,
                                     doc="along-track test: plus this fraction of the travel (wheel scale error)")
    stride_min_travel_m: float = _key(0.3, unit="m", lo=0.0, hi=100.0,
                                      doc="along-track test: only while the odometry travelled this far in the window")
    suspect_window_s: float = _key(1.5, unit="s", lo=0.2, hi=60.0,
                                   doc="suspect test: the along-track test over this shorter window")
    suspect_base_m: float = _key(0.15, unit="m", lo=0.01, hi=100.0, doc="suspect test: allowed disagreement")
    suspect_motion_frac: float = _key(0.1, lo=0.0, hi=2.0, doc="suspect test: plus this fraction of the travel")
    suspect_hold_s: float = _key(1.0, unit="s", lo=0.0, hi=60.0,
                                 doc="a suspect fix passes GNSS over for this long (no recovery wait)")
    recover_s: float = _key(10.0, unit="s", lo=0.0, hi=3600.0,
                            doc="clean fixes for this long after a fault before GNSS is used again")
    startup_good_s: float = _key(2.0, unit="s", lo=0.0, hi=3600.0,
                                 doc="clean fixes for this long at power-on before GNSS is used")
    other_recover_s: float = _key(2.0, unit="s", lo=0.0, hi=3600.0,
                                  doc="a non-GNSS source must be available this long to be switched back to")

    @property
    def sources(self) -> tuple[str, ...]:
        return tuple(s.strip() for s in self.preference.split(",") if s.strip())

    def validate(self, source: str = "<settings>") -> "GnssHealthSettings":
        """Self, or a ConfigError naming `source`, [gnss_health] and the key."""
        _check_keys(self, "gnss_health", source)
        names = self.sources
        bad = [s for s in names if s not in ODOMETRY_SOURCES]
        if not names or bad:
            raise ConfigError(source, f"must list odometry sources from {', '.join(ODOMETRY_SOURCES)}"
                              + (f" (unknown: {', '.join(bad)})" if bad else ""),
                              section="gnss_health", key="preference")
        if len(set(names)) != len(names):
            raise ConfigError(source, "lists a source twice", section="gnss_health", key="preference")
        return self

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "<dict>") -> "GnssHealthSettings":
        return _from_mapping(cls, "gnss_health", data, source).validate(source)


@dataclass(frozen=True)
class FixVerdict:
    """The judgement of one fix."""

    t_s: float
    problem: str | None  # one of PROBLEMS, None for a clean fix
    detail: str
    xy_m: tuple[float, float] | None = None
    residual_m: float | None = None  # the jump or drift test's disagreement
    limit_m: float | None = None


@dataclass(frozen=True)
class SourceDecision:
    """Which odometry source to use now, and why; `changed` on the call that switched."""

    source: str
    reason: str
    changed: bool
    since_s: float
    gnss_state: str  # OK, RECOVERING, or the current problem


class _Track:
    """Dead-reckoned path of the vehicle from the motion increments: cumulative x, y, path length."""

    def __init__(self, keep_s: float) -> None:
        self.keep_s = keep_s
        self.t: list[float] = []
        self.xys: list[tuple[float, float, float]] = []
        self.headless_until_s = -math.inf  # the end of the newest motion that came without a heading

    def add(self, t_s: float, distance_m: float, heading_rad: float | None) -> None:
        if not self.t:
            self.t.append(float(t_s))
            self.xys.append((0.0, 0.0, 0.0))
        if heading_rad is None or not math.isfinite(heading_rad):
            self.headless_until_s = max(self.headless_until_s, float(t_s))
            heading_rad = 0.0
        d = float(distance_m) if math.isfinite(distance_m) else 0.0
        t_s = max(float(t_s), self.t[-1])
        x, y, s = self.xys[-1]
        self.t.append(t_s)
        self.xys.append((x + d * math.cos(heading_rad), y + d * math.sin(heading_rad), s + abs(d)))
        if len(self.t) > 64 and self.t[len(self.t) // 2] < t_s - self.keep_s:
            half = len(self.t) // 2
            del self.t[:half], self.xys[:half]

    @property
    def start_s(self) -> float:
        return self.t[0] if self.t else math.inf

    def has_heading(self, t0_s: float) -> bool:
        """Every motion since `t0_s` came with a heading (an IMU that was missing or stuck leaves
        the track's direction unknown for that stretch: only its length compares then)."""
        return self.headless_until_s <= t0_s

    def at(self, t_s: float) -> tuple[float, float, float] | None:
        """(x, y, path length) at a time, interpolated; None before the first sample."""
        if not self.t or t_s < self.t[0] - 1e-9:
            return None
        i = bisect.bisect_right(self.t, t_s)
        if i >= len(self.t):
            return self.xys[-1]
        if i == 0:
            return self.xys[0]
        t0, t1 = self.t[i - 1], self.t[i]
        a, b = self.xys[i - 1], self.xys[i]
        f = 0.0 if t1 <= t0 else (t_s - t0) / (t1 - t0)
        return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2]))


class GnssHealth:
    """Judges each GNSS fix against the vehicle's motion; `usable(now)` says whether GNSS may feed the filter."""

    def __init__(self, frame: MapFrame, settings: GnssHealthSettings | None = None) -> None:
        self.settings = (settings or GnssHealthSettings()).validate()
        self.frame = frame
        st = self.settings
        self._track = _Track(keep_s=max(st.drift_window_s, st.fix_timeout_s) * 2 + 5.0)
        self._hist: deque[tuple[float, float, float, float]] = deque()  # (t, x, y, hdop) of positioned fixes
        self._prev: tuple[float, float, float] | None = None  # (t, x, y) of the previous positioned fix
        self._prev_device_time: float | None = None
        self._frozen_since: float | None = None
        self.last_fix_s: float | None = None
        self.good_since_s: float | None = None
        self.ever_faulted = False
        self.state = "no_fix"
        self.detail = "no fix yet"
        self.last: FixVerdict | None = None
        self.suspect_until_s = -math.inf
        self.suspect_detail = ""
        self.suspects = 0  # clean fixes that made GNSS suspect
        self.counts = {p: 0 for p in PROBLEMS}
        self.faults: deque[tuple[float, str, str]] = deque(maxlen=32)  # (t, problem, detail) as each fault began
        self.fixes = 0

    # -- inputs -------------------------------------------------------------------------------
    def on_motion(self, t_s: float, distance_m: float, heading_rad: float | None) -> None:
        """The vehicle moved `distance_m` (signed, forward) along `heading_rad` (map frame) up to `t_s`."""
        self._track.add(t_s, distance_m, heading_rad)

    def on_fix(self, fix: GnssFix) -> FixVerdict:
        """Judge one fix (feed the motion up to its receipt time first, where possible)."""
        t = float(fix.receipt_s)
        self.fixes += 1
        self.last_fix_s = t
        try:
            verdict = self._judge(fix, t)
        except (TypeError, ValueError) as exc:  # a field of the wrong type: never let it through
            verdict = FixVerdict(t, "garbage", f"unusable fields ({exc})")
        if verdict.problem is None:
            if self.good_since_s is None:
                self.good_since_s = t
            self.state, self.detail = OK, verdict.detail
            st = self.settings
            along = self._along(verdict.xy_m, t, st.suspect_window_s) if verdict.xy_m is not None else None
            if along is not None:
                res, travel, span = along
                lim = st.suspect_base_m + st.suspect_motion_frac * travel
                if res > lim:
                    self.suspect_until_s = t + st.suspect_hold_s
                    self.suspects += 1
                    self.suspect_detail = (f"{res:.2f} m along the travel from the odometry's {travel:.2f} m over "
                                           f"{span:.1f} s (suspect above {lim:.2f} m)")
        else:
            self.counts[verdict.problem] += 1
            if self.state != verdict.problem:
                self.faults.append((t, verdict.problem, verdict.detail))
            self.good_since_s = None
            self.ever_faulted = True
            self.state, self.detail = verdict.problem, verdict.detail
        self.last = verdict
        return verdict

    def check(self, now_s: float) -> None:
        """Call regularly (every frame): notices a GNSS that stopped sending."""
        if self.last_fix_s is None:
            return
        silent = now_s - self.last_fix_s
        if silent > self.settings.fix_timeout_s and self.state != "no_fix":
            self.state, self.detail = "no_fix", f"no fix for {silent:.1f} s (unplugged, or no sentences that parse)"
            self.counts["no_fix"] += 1
            self.faults.append((now_s, "no_fix", self.detail))
            self.good_since_s = None
            self.ever_faulted = True
            self._frozen_since = None

    # -- verdicts -----------------------------------------------------------------------------
    def usable(self, now_s: float) -> bool:
        """GNSS may feed the filter: clean fixes for long enough and not timed out."""
        self.check(now_s)
        if self.state != OK or self.good_since_s is None or now_s < self.suspect_until_s:
            return False
        need = self.settings.recover_s if self.ever_faulted else self.settings.startup_good_s
        return now_s - self.good_since_s >= need - 1e-9

    def status(self, now_s: float) -> tuple[str, str]:
        """(state, detail): OK, RECOVERING (clean but not yet long enough) or the problem."""
        if self.usable(now_s):
            return OK, self.detail
        if self.state == OK and now_s < self.suspect_until_s:
            return SUSPECT, self.suspect_detail
        if self.state == OK:
            need = self.settings.recover_s if self.ever_faulted else self.settings.startup_good_s
            return RECOVERING, f"clean for {now_s - self.good_since_s:.1f} s of {need:g} s"
        return self.state, self.detail

    def _judge(self, fix: GnssFix, t: float) -> FixVerdict:
        st = self.settings
        # A fix without a position keeps the previous one as the reference: a jump hidden
        # behind a gap is still a jump (the allowance grows with the time between the fixes).
        if fix.fix_quality is None or int(fix.fix_quality) <= 0:
            return FixVerdict(t, "no_fix", f"fix quality {fix.fix_quality!r}")
        xy = _fix_xy(fix, self.frame)
        if xy is None:
            return FixVerdict(t, "garbage", f"no valid position (lat {fix.lat_deg!r}, lon {fix.lon_deg!r})")
        hdop = float(fix.hdop) if fix.hdop is not None and math.isfinite(float(fix.hdop)) else None
        dev = fix.device_time_s
        stale = dev is not None and self._prev_device_time is not None and dev == self._prev_device_time
        if dev is not None:
            self._prev_device_time = dev
        if stale:
            return FixVerdict(t, "stale", f"device time {dev!r} repeated", xy)
        prev = self._prev
        self._prev = (t, xy[0], xy[1])
        self._hist.append((t, xy[0], xy[1], hdop if hdop is not None else st.max_hdop))
        while self._hist and self._hist[0][0] < t - 2 * st.drift_window_s:
            self._hist.popleft()
        if hdop is None or hdop > st.max_hdop:
            return FixVerdict(t, "poor", f"HDOP {fix.hdop!r} above {st.max_hdop:g}", xy)
        if fix.satellites is not None and fix.satellites < st.min_satellites:
            return FixVerdict(t, "poor", f"{fix.satellites} satellites, fewer than {st.min_satellites}", xy)
        if prev is None:
            return FixVerdict(t, None, "first fix", xy)
        # frozen: the same position while the wheels move
        step = math.hypot(xy[0] - prev[1], xy[1] - prev[2])
        if step <= st.frozen_epsilon_m:
            if self._frozen_since is None:
                self._frozen_since = prev[0]
            # Frozen while standing for longer than the track keeps: count from its start.
            since = max(self._frozen_since, self._track.start_s)
            moved = self._motion_between(since, t)
            # the displacement, not the path: wheel noise adds up to a path while standing
            moved_m = None if moved is None else (math.hypot(moved[0], moved[1]) if self._track.has_heading(since)
                                                  else moved[2])
            if moved_m is not None and moved_m >= st.frozen_min_motion_m:
                return FixVerdict(t, "frozen", f"position unchanged since {t - self._frozen_since:.1f} s ago while "
                                  f"the wheels moved {moved_m:.2f} m", xy)
        else:
            self._frozen_since = None
        # jump: this step against the odometry's
        odo = self._motion_between(prev[0], t)
        if odo is not None:
            dt = t - prev[0]
            res = self._residual(xy[0] - prev[1], xy[1] - prev[2], odo, prev[0])
            lim = st.jump_base_m + st.jump_per_hdop_m * hdop + st.jump_motion_frac * odo[2] + st.jump_rate_mps * dt
            if res > lim:
                return FixVerdict(t, "jump", f"moved {step:.2f} m in {dt:.2f} s, the odometry {odo[2]:.2f} m: "
                                  f"{res:.2f} m apart (limit {lim:.2f} m)", xy, res, lim)
        # stride: the distance along the travel over a short window (what GNSS odometry uses)
        along = self._along(xy, t, st.stride_window_s)
        if along is not None:
            res, travel, span = along
            lim = st.stride_base_m + st.stride_motion_frac * travel
            if res > lim:
                return FixVerdict(t, "drift", f"{res:.2f} m along the travel from the odometry's "
                                  f"{travel:.2f} m over {span:.1f} s (limit {lim:.2f} m)", xy, res, lim)
        # drift: the same over the window
        old = self._window_start(t, st.drift_window_s)
        if old is not None:
            odo_w = self._motion_between(old[0], t)
            if odo_w is not None:
                res = self._residual(xy[0] - old[1], xy[1] - old[2], odo_w, old[0])
                lim = (st.drift_base_m + st.drift_per_hdop_m * max(hdop, old[3])
                       + st.drift_motion_frac * odo_w[2])
                if res > lim:
                    span = t - old[0]
                    return FixVerdict(t, "drift", f"{res:.2f} m from the odometry over {span:.1f} s "
                                      f"({res / span:.2f} m/s; limit {lim:.2f} m)", xy, res, lim)
        return FixVerdict(t, None, "consistent with the odometry", xy)

    def _along(self, xy: tuple[float, float], t: float, window_s: float) -> tuple[float, float, float] | None:
        """(|GNSS along the travel - the odometry's|, the odometry's travel, span) over the last
        `window_s`; None while the window is not covered or the vehicle moved under
        `stride_min_travel_m` in it."""
        old = self._window_start(t, window_s)
        if old is None:
            return None
        odo = self._motion_between(old[0], t)
        if odo is None or odo[2] < self.settings.stride_min_travel_m * window_s / self.settings.stride_window_s:
            return None
        gx, gy = xy[0] - old[1], xy[1] - old[2]
        chord = math.hypot(odo[0], odo[1])
        if self._track.has_heading(old[0]) and chord > 1e-6:
            res = abs((gx * odo[0] + gy * odo[1]) / chord - chord)
        else:
            res = abs(math.hypot(gx, gy) - odo[2])
        return res, odo[2], t - old[0]

    def _motion_between(self, t0: float, t1: float) -> tuple[float, float, float] | None:
        a, b = self._track.at(t0), self._track.at(t1)
        if a is None or b is None:
            return None
        return b[0] - a[0], b[1] - a[1], b[2] - a[2]

    def _residual(self, gx: float, gy: float, odo: tuple[float, float, float], t0_s: float) -> float:
        if self._track.has_heading(t0_s):
            return math.hypot(gx - odo[0], gy - odo[1])
        return abs(math.hypot(gx, gy) - odo[2])  # without a heading only the distances compare

    def _window_start(self, t: float, w: float):
        """The oldest positioned fix within a window of `w` s, if the window is nearly covered."""
        for entry in self._hist:
            if entry[0] >= t - w - 1e-9:
                return entry if t - entry[0] >= 0.8 * w else None
        return None


def _fix_xy(fix: GnssFix, frame: MapFrame) -> tuple[float, float] | None:
    try:
        lat, lon = float(fix.lat_deg), float(fix.lon_deg)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    if not (math.isfinite(lat) and math.isfinite(lon) and -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        return None
    try:
        x, y = frame.to_xy(lon, lat)
        x, y = float(x), float(y)
    except (ValueError, TypeError, RuntimeError):  # pragma: no cover - pyproj refuses the point
        return None
    if not (math.isfinite(x) and math.isfinite(y)):
        return None
    return x, y


class OdometrySelector:
    """The odometry source in use: the first usable source of the preference list.

    GNSS is usable per `GnssHealth`; the other sources per `set_available` (the owner loop
    reports the IMU's and the camera's freshness, the VO's failures). Dropping to a less
    preferred source is immediate; returning to a more preferred one waits until it has been
    usable for its recovery time (`recover_s` for GNSS, `other_recover_s` for the others).
    """

    def __init__(self, health: GnssHealth, settings: GnssHealthSettings | None = None,
                 available: Mapping[str, bool] | None = None, now_s: float = 0.0) -> None:
        self.settings = (settings or health.settings).validate()
        self.health = health
        self.preference = self.settings.sources
        self._avail: dict[str, bool] = {s: True for s in ODOMETRY_SOURCES if s != "gnss"}
        self._avail_since: dict[str, float | None] = {s: now_s for s in self._avail}
        self._why: dict[str, str] = {s: "available" for s in self._avail}
        for s, ok in (available or {}).items():
            self.set_available(s, ok, now_s)
            self._avail_since[s] = now_s if ok else None  # at start no recovery wait
        self.current: str | None = None
        self.since_s = now_s
        self.last: SourceDecision | None = None
        self.switches: list[tuple[float, str, str]] = []  # (t, source, reason)

    def set_available(self, source: str, available: bool, now_s: float, reason: str = "") -> None:
        if source == "gnss" or source not in self._avail:
            raise ValueError(f"set_available takes a non-GNSS source ({', '.join(self._avail)}), not {source!r}")
        if available and not self._avail[source]:
            self._avail_since[source] = now_s
        if not available:
            self._avail_since[source] = None
        self._avail[source] = bool(available)
        self._why[source] = reason or ("available" if available else "unavailable")

    def _usable(self, source: str, now_s: float, returning: bool) -> tuple[bool, str]:
        if source == "gnss":
            state, detail = self.health.status(now_s)
            return state == OK, f"GNSS {state}: {detail}"
        since = self._avail_since.get(source)
        if not self._avail.get(source, False) or since is None:
            return False, f"{source} {self._why.get(source, 'unavailable')}"
        if returning and now_s - since < self.settings.other_recover_s - 1e-9:
            return False, f"{source} available for {now_s - since:.1f} s of {self.settings.other_recover_s:g} s"
        return True, f"{source} available"

    def select(self, now_s: float) -> SourceDecision:
        """The source for the increment that ends at `now_s`."""
        passed: list[str] = []
        choice, why = None, ""
        cur_rank = self.preference.index(self.current) if self.current in self.preference else len(self.preference)
        for rank, s in enumerate(self.preference):
            ok, why_s = self._usable(s, now_s, returning=self.current is not None and rank < cur_rank)
            if ok:
                choice, why = s, why_s
                break
            passed.append(why_s)
        if choice is None:  # nothing usable: keep the least bad (the wheels, or the last)
            choice = self.current or self.preference[-1]
            why = "no source usable; keeping " + choice
        reason = "; ".join(passed + [why]) if passed else why
        changed = choice != self.current
        if changed:
            self.switches.append((now_s, choice, reason))
            self.current, self.since_s = choice, now_s
        gstate, _ = self.health.status(now_s)
        self.last = SourceDecision(choice, reason, changed, self.since_s, gstate)
        return self.last
