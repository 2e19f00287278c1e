"""The paper's GNSS drift study (REFERENCE.md §4.3) on a recording with two receivers.

    report = analyse_recording("runs/two_rx", DriftSettings())   # a recording directory or one segment
    report.runs[0].summary()["drift_rate_m_per_min"]

The steps, as the paper gives them (docs/gnss-drift.md says where we had to choose):

1. Both receivers' lat/lon go to the orchard map's frame (orchard/frames.py, pyproj).
2. Each coordinate is smoothed with scipy's `UnivariateSpline(k=1)` (default smoothing) fitted
   to the readings around the time it is wanted: 5 readings before and 5 after it (and the
   reading at that time itself, where there is one), shifted inwards at the ends of a block
   so that the count stays the same.
3. At each uncorrected fix, the uncorrected antenna's expected position is the smoothed
   corrected position plus the lever arm between the two antennas turned by the IMU heading:
   p_expected = p_corrected + R(psi) (l_uncorrected - l_corrected).
4. The offset d = p_uncorrected - p_expected, split along the heading (axial, + forward) and
   across it (transverse, + left), and its length (Euclidean).
5. The rate of change: the difference of consecutive offsets over their time step.

Runs are split at gaps in the fixes (`gap_s`) and at turns (IMU yaw rate above
`turn_rate_dps`), so that each is one row traversal; shorter than `min_run_s` is left out.
Per run we report the offsets' statistics, the per-reading rate of change, and the drift
rate: the length of the least-squares slope of the map-frame offset vector over the run.
All times are the samples' receipt stamps (the appliance's monotonic clock: the one clock
the receivers and the IMU share).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from seetree_appliance.errors import DataError
from seetree_appliance.orchard.frames import MapFrame

TRUTH_FILE = "gnss_drift_truth.json"  # beside a simulated drive's segments (gnss_drift/simulated.py)
ANTENNAS_METADATA = "gnss_antennas"
RTK_FIXED = 4


@dataclass(frozen=True)
class DriftSettings:
    corrected: str | None = None  # receiver names (GnssFix.receiver); None: the one with RTK fixes
    uncorrected: str | None = None  # None: the other one
    corrected_antenna_xy_m: tuple[float, float] | None = None  # None: from the recording's metadata
    uncorrected_antenna_xy_m: tuple[float, float] | None = None
    corrected_qualities: tuple[int, ...] = (RTK_FIXED,)  # GGA qualities of the corrected fixes used
    half_window: int = 5  # readings before and after each point in the spline (the paper: 5 and 5)
    gap_s: float = 5.0  # a longer gap between fixes ends a run
    min_run_s: float = 20.0
    turn_rate_dps: float | None = 6.0  # IMU yaw rate (over 2 s) above which the vehicle is turning; None: keep turns
    pair_s: float = 0.5  # corrected fixes and IMU headings must lie this close on both sides of a fix
    map_path: str | None = None  # the map whose frame to use; None: the recording's map, else UTM
    session: str | None = None  # one recorder session (a restart starts the receipt clock again)
    use_truth: bool = True  # compare with gnss_drift_truth.json when the recording has one

    def check(self) -> DriftSettings:
        if self.half_window < 1:
            raise DataError(f"--half-window must be at least 1 (got {self.half_window})")
        for name in ("gap_s", "min_run_s", "pair_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise DataError(f"--{name.replace('_', '-')} must be a positive number of seconds (got {v})")
        if self.turn_rate_dps is not None and not (math.isfinite(self.turn_rate_dps) and self.turn_rate_dps > 0):
            raise DataError(f"--turn-rate-dps must be positive (got {self.turn_rate_dps})")
        return self


# -- the steps --------------------------------------------------------------------------------------
def spline_smooth(t_src, v_src, t_eval, half_window: int = 5) -> np.ndarray:
    """Step 2: v at each of `t_eval` from `UnivariateSpline(k=1)` (scipy's default smoothing)
    over the `half_window` readings before it, any at that time, and `half_window` after it.
    Near an end the window slides inwards and keeps its size. `t_src` must increase strictly.

    Scipy's default smoothing allows a residual sum of squares up to the number of points (in
    the data's units, m^2 here), so on GNSS positions it fits no interior knot: the result is
    the window's least-squares line evaluated at the time."""
    from scipy.interpolate import UnivariateSpline

    t = np.asarray(t_src, float)
    v = np.asarray(v_src, float)
    te = np.atleast_1d(np.asarray(t_eval, float))
    n = t.size
    start = np.searchsorted(t, te, "left") - half_window
    stop = np.searchsorted(t, te, "right") + half_window
    under = np.maximum(0, -start)
    start, stop = start + under, stop + under
    over = np.maximum(0, stop - n)
    stop, start = stop - over, np.maximum(0, start - over)
    out = np.full(te.size, np.nan)
    for i, (a, b, x0) in enumerate(zip(start, stop, te)):
        if b - a < 2:
            continue
        vs = v[a:b]
        mean = vs.mean()  # centred: the fit is the same, the numbers better conditioned
        out[i] = float(UnivariateSpline(t[a:b] - x0, vs - mean, k=1)(0.0)) + mean
    return out


def expected_position(corrected_xy_m, heading_rad, corrected_antenna_xy_m, uncorrected_antenna_xy_m) -> np.ndarray:
    """Step 3: where the uncorrected antenna should be, from the corrected one and the heading."""
    p = np.atleast_2d(np.asarray(corrected_xy_m, float))
    h = np.atleast_1d(np.asarray(heading_rad, float))
    lx = uncorrected_antenna_xy_m[0] - corrected_antenna_xy_m[0]
    ly = uncorrected_antenna_xy_m[1] - corrected_antenna_xy_m[1]
    c, s = np.cos(h), np.sin(h)
    return np.column_stack([p[:, 0] + c * lx - s * ly, p[:, 1] + s * lx + c * ly])


def vehicle_offsets(uncorrected_xy_m, expected_xy_m, heading_rad) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 4: (axial + forward, transverse + left, Euclidean) of uncorrected - expected."""
    d = np.atleast_2d(np.asarray(uncorrected_xy_m, float)) - np.atleast_2d(np.asarray(expected_xy_m, float))
    h = np.atleast_1d(np.asarray(heading_rad, float))
    c, s = np.cos(h), np.sin(h)
    return d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c, np.hypot(d[:, 0], d[:, 1])


def slope(t, v) -> np.ndarray:
    """Least-squares slope of v (n,) or (n, k) over t (per second)."""
    t = np.asarray(t, float)
    v = np.asarray(v, float)
    tc = t - t.mean()
    den = float(tc @ tc)
    if den <= 0:
        return np.full(v.shape[1:], np.nan)
    return tc @ (v - v.mean(axis=0)) / den


# -- the recording ----------------------------------------------------------------------------------
@dataclass
class Streams:
    """What the study reads from a recording, in the map frame, sorted by receipt time."""

    recording: str
    corrected: str
    uncorrected: str
    tc_s: np.ndarray
    corrected_xy_m: np.ndarray
    tu_s: np.ndarray
    uncorrected_xy_m: np.ndarray
    ti_s: np.ndarray
    heading_rad: np.ndarray  # unwrapped
    frame: MapFrame
    frame_source: str
    antennas_xy_m: dict[str, tuple[float, float]]
    antennas_source: str
    metadata: dict[str, str]
    counts: dict[str, Any] = field(default_factory=dict)
    # the uncorrected receiver's velocity (map frame, from its speed and course) at each of its
    # fixes; NaN where a fix has none
    uncorrected_velocity_xy_mps: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))


def _antennas_from_metadata(meta: dict[str, str], where: str) -> dict[str, tuple[float, float]]:
    raw = meta.get(ANTENNAS_METADATA)
    if not raw:
        return {}
    try:
        obj = json.loads(raw)
        return {str(k): (float(v[0]), float(v[1])) for k, v in obj.items()}
    except (ValueError, TypeError, IndexError, AttributeError):
        raise DataError(f"{where}: segment metadata {ANTENNAS_METADATA!r} is not a JSON object of "
                        f"receiver -> [x_m, y_m] (got {raw[:80]!r}); give the lever arms with --corrected-antenna "
                        f"and --uncorrected-antenna instead") from None


def _unique_sorted(t: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    order = np.argsort(t, kind="stable")
    t, xy = t[order], xy[order]
    keep = np.concatenate([[True], np.diff(t) > 0]) if t.size else np.zeros(0, bool)
    return t[keep], xy[keep], int((~keep).sum())


def load_streams(path: str | Path, settings: DriftSettings) -> Streams:
    """Read the two receivers' fixes and the IMU heading; DataError naming what is missing."""
    from seetree_appliance.orchard.importers import load_any
    from seetree_appliance.runtime.recording_reader import (
        read_recording,
        read_segment_metadata,
    )
    from seetree_appliance.sensors.samples import GnssFix, Orientation

    where = f"recording {path}"
    reader = read_recording(path, session=settings.session, kinds=["gnss", "imu"])
    sessions = reader.sessions()
    if settings.session is None and len(sessions) > 1:
        raise DataError(f"{where}: holds {len(sessions)} recorder sessions ({', '.join(sessions)}); the receipt "
                        f"clock starts again at a restart, so choose one with --session")
    if settings.session is not None and settings.session not in sessions:
        raise DataError(f"{where}: no session {settings.session!r}; it holds {', '.join(sessions) or 'none'}")
    segments = [s for s in reader.segments if settings.session is None
                or (read_segment_metadata(s) or {}).get("session") == settings.session]
    meta = next((m for m in (read_segment_metadata(s) for s in segments) if m is not None), None) or {}
    fixes: dict[str, list] = {}
    n_gnss = n_no_position = 0
    ti, hi = [], []
    for value in reader:
        if isinstance(value, GnssFix):
            n_gnss += 1
            if value.lat_deg is None or value.lon_deg is None or value.fix_quality <= 0 or \
                    not (math.isfinite(value.lat_deg) and math.isfinite(value.lon_deg)):
                n_no_position += 1
                continue
            fixes.setdefault(value.receiver, []).append(value)
        elif isinstance(value, Orientation) and math.isfinite(value.heading_map_rad):
            ti.append(value.receipt_s)
            hi.append(value.heading_map_rad)
    if n_gnss == 0:
        raise DataError(f"{where}: holds no GNSS fixes at all (no /seetree/gnss messages); the drift study needs "
                        f"the fixes of a corrected (RTK) and an uncorrected receiver")
    if not fixes:
        raise DataError(f"{where}: none of its {n_gnss} GNSS fixes has a position (quality 0 or no lat/lon); "
                        f"the drift study needs the fixes of a corrected (RTK) and an uncorrected receiver")
    names = sorted(fixes)
    listed = ", ".join(f"{r!r} ({len(fixes[r])} fixes)" for r in names)
    if len(names) < 2:
        raise DataError(f"{where}: holds the fixes of one receiver only ({listed}); the drift study compares a "
                        f"corrected (RTK) and an uncorrected receiver recorded together (GnssFix.receiver tells "
                        f"them apart)")
    for opt, name in (("--corrected", settings.corrected), ("--uncorrected", settings.uncorrected)):
        if name is not None and name not in fixes:
            raise DataError(f"{where}: no fixes from receiver {name!r} ({opt}); it holds {listed}")
    quals = settings.corrected_qualities
    rtk_counts = {r: sum(f.fix_quality in quals for f in fixes[r]) for r in names}
    corrected = settings.corrected or max(names, key=lambda r: (rtk_counts[r], r))
    if rtk_counts[corrected] == 0:
        which = f"receiver {corrected!r}" if settings.corrected else "no receiver"
        raise DataError(f"{where}: {which} has RTK fixes (GGA quality {'/'.join(map(str, quals))}); it holds "
                        f"{listed}. The corrected receiver is the ground truth and must have them (choose it with "
                        f"--corrected, or accept other qualities with --corrected-quality)")
    others = [r for r in names if r != corrected]
    if settings.uncorrected is None and len(others) > 1:
        raise DataError(f"{where}: holds {len(names)} receivers ({listed}); name the uncorrected one with "
                        f"--uncorrected")
    uncorrected = settings.uncorrected or others[0]
    if uncorrected == corrected:
        raise DataError(f"{where}: --corrected and --uncorrected both name receiver {corrected!r}")
    if not ti:
        raise DataError(f"{where}: holds no IMU heading (no /seetree/imu messages with a finite heading_map_rad); "
                        f"the offsets are measured along and across the vehicle's heading, so the study needs it")

    frame, frame_source = _frame(settings, meta, fixes[corrected], load_any)
    antennas = _antennas_from_metadata(meta, where)
    source = "recording metadata"
    lc = settings.corrected_antenna_xy_m or antennas.get(corrected)
    lu = settings.uncorrected_antenna_xy_m or antennas.get(uncorrected)
    if settings.corrected_antenna_xy_m or settings.uncorrected_antenna_xy_m:
        source = "options" if (settings.corrected_antenna_xy_m and settings.uncorrected_antenna_xy_m) \
            else "options and recording metadata"
    missing = [f"{opt} ({name!r})" for opt, name, arm in (("--corrected-antenna", corrected, lc),
                                                           ("--uncorrected-antenna", uncorrected, lu)) if arm is None]
    if missing:
        raise DataError(f"{where}: the lever arm of {' and '.join(missing)} is not known; give it as X,Y in metres "
                        f"(x forward, y left of the vehicle reference point), or record it in the segment metadata "
                        f"{ANTENNAS_METADATA!r}")

    def convert(rows):
        lon = np.array([f.lon_deg for f in rows], float)
        lat = np.array([f.lat_deg for f in rows], float)
        t = np.array([f.receipt_s for f in rows], float)
        x, y = frame.to_xy(lon, lat)
        return _unique_sorted(t, np.column_stack([np.atleast_1d(x), np.atleast_1d(y)]))

    tc, xc, dup_c = convert([f for f in fixes[corrected] if f.fix_quality in quals])
    tu, xu, dup_u = convert(fixes[uncorrected])
    vu = _velocities(fixes[uncorrected], frame)
    ti_a, hi_a, dup_i = _unique_sorted(np.array(ti, float), np.array(hi, float)[:, None])
    counts = {"gnss_messages": n_gnss, "fixes_without_position": n_no_position,
              "corrected_fixes": int(tc.size),
              "corrected_fixes_other_quality": len(fixes[corrected]) - rtk_counts[corrected],
              "uncorrected_fixes": int(tu.size), "imu_headings": int(ti_a.size),
              "duplicate_stamps_dropped": dup_c + dup_u + dup_i,
              "other_receivers": [r for r in names if r not in (corrected, uncorrected)]}
    counts["uncorrected_fixes_with_velocity"] = int(np.isfinite(vu[:, 0]).sum())
    return Streams(str(path), corrected, uncorrected, tc, xc, tu, xu, ti_a, np.unwrap(hi_a[:, 0]), frame,
                   frame_source, {corrected: tuple(lc), uncorrected: tuple(lu)}, source, meta, counts,
                   uncorrected_velocity_xy_mps=vu)


def _velocities(rows: list, frame: MapFrame) -> np.ndarray:
    """(n, 2) map-frame velocities of fixes from their speed and course, in the order (and with
    the duplicate stamps dropped) of `_unique_sorted`; NaN where speed or course is missing."""
    from seetree_appliance.odometry.increments import fix_velocities

    t = np.array([f.receipt_s for f in rows], float)
    vx, vy = fix_velocities(rows, frame)
    _, v, _ = _unique_sorted(t, np.column_stack([vx, vy]))
    return v


def _frame(settings: DriftSettings, meta: dict[str, str], corrected_fixes: list, load_any) -> tuple[MapFrame, str]:
    if settings.map_path:
        if not Path(settings.map_path).is_file():
            raise DataError(f"--map {settings.map_path}: no such file")
        return load_any(settings.map_path).frame, f"map {settings.map_path}"
    recorded = meta.get("map_path", "")
    if recorded and Path(recorded).is_file():
        return load_any(recorded).frame, f"map {recorded} (from the recording's metadata)"
    f = corrected_fixes[0]
    return MapFrame.utm(f.lon_deg, f.lat_deg), "UTM zone of the first corrected fix (no map given)"
