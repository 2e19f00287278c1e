"""Runs, per-run statistics and the comparison with a simulated drive's truth (gnss_drift/analysis.py
has the steps and the reading).

    report = analyse_recording("runs/two_rx", DriftSettings(), progress=bar.update)
    report.as_dict()          # what --json writes
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from seetree_appliance.errors import DataError
from seetree_appliance.gnss_drift.analysis import (
    TRUTH_FILE,
    DriftSettings,
    Streams,
    expected_position,
    load_streams,
    slope,
    spline_smooth,
    vehicle_offsets,
)

TURN_BASELINE_S = 1.0  # the yaw rate for turn detection is taken over +-1 s of IMU heading


@dataclass
class Run:
    """One run's offsets at the uncorrected fixes (arrays of the same length)."""

    index: int
    t_s: np.ndarray
    heading_rad: np.ndarray
    offset_map_xy_m: np.ndarray  # (n, 2) uncorrected - expected, map frame
    axial_m: np.ndarray
    transverse_m: np.ndarray
    euclidean_m: np.ndarray
    truth: dict[str, Any] | None = None
    expected_xy_m: np.ndarray | None = None  # (n, 2) where the uncorrected antenna truly was (from the RTK fixes)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    def rates(self) -> dict[str, np.ndarray]:
        """Step 5: consecutive differences over their time step, at the middle of each step (m/s)."""
        dt = np.diff(self.t_s)
        return {"t_s": 0.5 * (self.t_s[1:] + self.t_s[:-1]), "axial_mps": np.diff(self.axial_m) / dt,
                "transverse_mps": np.diff(self.transverse_m) / dt, "euclidean_mps": np.diff(self.euclidean_m) / dt}

    def summary(self) -> dict[str, Any]:
        r = self.rates()
        v_map = slope(self.t_s, self.offset_map_xy_m)
        drift = float(np.hypot(*v_map))
        eu_slope = float(slope(self.t_s, self.euclidean_m))
        out: dict[str, Any] = {"run": self.index, "start_s": round(float(self.t_s[0]), 3),
                               "end_s": round(float(self.t_s[-1]), 3), "duration_s": round(self.duration_s, 2),
                               "fixes": int(self.t_s.size)}
        for name in ("axial", "transverse", "euclidean"):
            v = getattr(self, f"{name}_m")
            out[f"{name}_mean_m"] = round(float(v.mean()), 4)
            out[f"{name}_sd_m"] = round(float(v.std(ddof=1)) if v.size > 1 else 0.0, 4)
            out[f"{name}_median_m"] = round(float(np.median(v)), 4)
        out.update({
            "drift_velocity_map_mps": [round(float(x), 6) for x in v_map],
            "drift_rate_mps": round(drift, 6), "drift_rate_m_per_min": round(drift * 60, 4),
            "axial_slope_mps": round(float(slope(self.t_s, self.axial_m)), 6),
            "transverse_slope_mps": round(float(slope(self.t_s, self.transverse_m)), 6),
            "euclidean_slope_mps": round(eu_slope, 6), "euclidean_slope_m_per_min": round(eu_slope * 60, 4),
        })
        e = r["euclidean_mps"]
        out.update({"rate_mean_mps": round(float(e.mean()), 5), "rate_sd_mps": round(float(e.std(ddof=1)), 5),
                    "rate_abs_median_mps": round(float(np.median(np.abs(e))), 5),
                    "rate_abs_p95_mps": round(float(np.percentile(np.abs(e), 95)), 5),
                    "rate_abs_median_m_per_min": round(float(np.median(np.abs(e))) * 60, 4)})
        if self.truth is not None:
            out["truth"] = self.truth
        return out


@dataclass
class DriftReport:
    recording: str
    streams: Streams
    settings: DriftSettings
    runs: list[Run]
    left_out: list[dict[str, Any]]
    truth: dict[str, Any] | None = None
    drive: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        s = self.streams
        return {"recording": self.recording,
                "receivers": {"corrected": s.corrected, "uncorrected": s.uncorrected},
                "antennas_xy_m": {k: list(v) for k, v in s.antennas_xy_m.items()},
                "antennas_source": s.antennas_source, "frame": s.frame.to_dict(), "frame_source": s.frame_source,
                "counts": s.counts,
                "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(self.settings).items()},
                "runs": [r.summary() for r in self.runs], "left_out": self.left_out, "drive": self.drive,
                "truth": self.truth}


def _blocks(t: np.ndarray, gap_s: float) -> np.ndarray:
    """Block number of each reading: a new block after every gap longer than gap_s."""
    return np.concatenate([[0], np.cumsum(np.diff(t) > gap_s)]) if t.size else np.zeros(0, int)


def _bracketed(t_src: np.ndarray, t: np.ndarray, within_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(ok, index of the reading at or before t): a reading at or before and one at or after each t,
    both within `within_s`."""
    after = np.searchsorted(t_src, t, "left")
    before = np.searchsorted(t_src, t, "right") - 1
    ok = (before >= 0) & (after < t_src.size)
    b, a = np.clip(before, 0, max(t_src.size - 1, 0)), np.clip(after, 0, max(t_src.size - 1, 0))
    ok &= (t - t_src[b] <= within_s) & (t_src[a] - t <= within_s)
    return ok, b


def split_runs(s: Streams, settings: DriftSettings) -> tuple[list[tuple[int, int]], list[dict[str, Any]], np.ndarray]:
    """([(first, stop) indices into the usable uncorrected fixes], what was left out, their indices)."""
    tu = s.tu_s
    ok_c, c_idx = _bracketed(s.tc_s, tu, settings.pair_s)
    ok_i, _ = _bracketed(s.ti_s, tu, settings.pair_s)
    usable = np.flatnonzero(ok_c & ok_i)
    left: list[dict[str, Any]] = []
    if usable.size == 0:
        return [], left, usable
    t = tu[usable]
    turning = np.zeros(t.size, bool)
    if settings.turn_rate_dps is not None:
        h = lambda x: np.interp(x, s.ti_s, s.heading_rad)
        rate = np.degrees(np.abs(h(t + TURN_BASELINE_S) - h(t - TURN_BASELINE_S))) / (2 * TURN_BASELINE_S)
        turning = rate > settings.turn_rate_dps
    c_block = _blocks(s.tc_s, settings.gap_s)[c_idx[usable]]
    u_block = _blocks(tu, settings.gap_s)[usable]
    new = np.concatenate([[True], (np.diff(t) > settings.gap_s) | (np.diff(c_block) != 0) | (np.diff(u_block) != 0)
                          | (turning[1:] != turning[:-1])])
    starts = np.flatnonzero(new)
    stops = np.append(starts[1:], t.size)
    runs = []
    for a, b in zip(starts, stops):
        dur = float(t[b - 1] - t[a])
        if turning[a]:
            left.append({"start_s": round(float(t[a]), 3), "duration_s": round(dur, 2), "why": "turning"})
        elif dur < settings.min_run_s or b - a < 3:
            left.append({"start_s": round(float(t[a]), 3), "duration_s": round(dur, 2),
                         "why": f"shorter than min_run_s {settings.min_run_s:g} s"})
        else:
            runs.append((int(a), int(b)))
    return runs, left, usable


def measure_run(s: Streams, settings: DriftSettings, index: int, t: np.ndarray) -> Run:
    """Steps 2-4 at the uncorrected fixes `t` of one run."""
    w = settings.half_window
    u_blk = _blocks(s.tu_s, settings.gap_s)
    c_blk = _blocks(s.tc_s, settings.gap_s)
    ui = u_blk[np.searchsorted(s.tu_s, t[0])]
    ci = c_blk[min(np.searchsorted(s.tc_s, t[0]), s.tc_s.size - 1)]
    tu, xu = s.tu_s[u_blk == ui], s.uncorrected_xy_m[u_blk == ui]
    tc, xc = s.tc_s[c_blk == ci], s.corrected_xy_m[c_blk == ci]
    pu = np.column_stack([spline_smooth(tu, xu[:, 0], t, w), spline_smooth(tu, xu[:, 1], t, w)])
    pc = np.column_stack([spline_smooth(tc, xc[:, 0], t, w), spline_smooth(tc, xc[:, 1], t, w)])
    heading = np.interp(t, s.ti_s, s.heading_rad)
    exp = expected_position(pc, heading, s.antennas_xy_m[s.corrected], s.antennas_xy_m[s.uncorrected])
    ax, tr, eu = vehicle_offsets(pu, exp, heading)
    return Run(index, t, heading, pu - exp, ax, tr, eu, expected_xy_m=exp)


ODOMETRY_HORIZONS_S = (10.0, 30.0, 60.0)


def odometry_drift(s: Streams, runs: list[Run], horizons_s=ODOMETRY_HORIZONS_S, step_s: float = 1.0,
                   match_s: float = 0.15) -> dict[str, Any]:
    """How far GNSS odometry drifts along the heading over `horizons_s`, both ways the filter can
    take it (odometry/increments.py): the displacement between the uncorrected fixes, and their
    velocity (speed and course) held between fixes. The truth is the RTK track's displacement
    (`Run.expected_xy_m`). Windows start every `step_s` within a run and end at the fix nearest
    start + horizon (within `match_s`). |error| medians and 95th percentiles, pooled over runs."""
    from seetree_appliance.odometry.increments import held_velocity_track

    out: dict[str, Any] = {}
    for h_s in horizons_s:
        e_fix, e_vel = [], []
        for run in runs:
            t = run.t_s
            idx = np.searchsorted(s.tu_s, t)
            raw = s.uncorrected_xy_m[idx]
            vel = s.uncorrected_velocity_xy_mps[idx] if s.uncorrected_velocity_xy_mps.size else np.full_like(raw, np.nan)
            cum = held_velocity_track(t, vel[:, 0], vel[:, 1])  # NaN from the first fix without one
            next_start = t[0]
            for i in range(t.size):
                if t[i] < next_start:
                    continue
                j = int(np.searchsorted(t, t[i] + h_s))
                j = min(j, t.size - 1)
                if j > 0 and abs(t[j - 1] - t[i] - h_s) < abs(t[j] - t[i] - h_s):
                    j -= 1
                if j <= i or abs(t[j] - t[i] - h_s) > match_s:
                    break  # the run is too short for the rest of its windows
                next_start = t[i] + step_s
                mid = 0.5 * (run.heading_rad[i] + run.heading_rad[j])
                along = np.array([np.cos(mid), np.sin(mid)])
                true_d = run.expected_xy_m[j] - run.expected_xy_m[i]
                e_fix.append(float(((raw[j] - raw[i]) - true_d) @ along))
                ev = float(((cum[j] - cum[i]) - true_d) @ along)
                if np.isfinite(ev):
                    e_vel.append(ev)

        def stats(e):
            if not e:
                return {"windows": 0, "median_abs_m": None, "p95_abs_m": None}
            a = np.abs(np.asarray(e))
            return {"windows": len(e), "median_abs_m": round(float(np.median(a)), 4),
                    "p95_abs_m": round(float(np.percentile(a, 95)), 4)}
        out[f"{h_s:g}"] = {"horizon_s": h_s, "fixes": stats(e_fix), "velocity": stats(e_vel)}
    return out


def load_truth(path: str | Path) -> dict[str, Any] | None:
    """A simulated drive's truth beside its segments, or None."""
    p = Path(path)
    f = (p if p.is_dir() else p.parent) / TRUTH_FILE
    if not f.is_file():
        return None
    try:
        truth = json.loads(f.read_text())
        for key in ("t_s", "offset_x_m", "offset_y_m", "heading_rad", "drift_velocity_map_mps"):
            truth[key]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{f}: not a readable simulation truth ({type(exc).__name__}: {exc}); move it away or "
                        f"pass --no-truth") from None
    return truth


def truth_at(truth: dict[str, Any], t: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The simulated offset (n, 2) and true heading (n,) at the uncorrected fixes' times `t` (the
    truth has a value at every fix); None where some fix has none."""
    tt = np.asarray(truth["t_s"], float)
    if tt.size < 2:
        return None
    i = np.clip(np.searchsorted(tt, t), 1, tt.size - 1)
    j = np.where(np.abs(tt[i - 1] - t) <= np.abs(tt[i] - t), i - 1, i)
    if np.max(np.abs(tt[j] - t)) > 1e-3:
        return None
    e = np.column_stack([np.asarray(truth["offset_x_m"], float)[j], np.asarray(truth["offset_y_m"], float)[j]])
    return e, np.asarray(truth["heading_rad"], float)[j]


def _truth_of_run(truth: dict[str, Any], run: Run) -> dict[str, Any] | None:
    got = truth_at(truth, run.t_s)
    if got is None:
        return None
    e, h = got
    ax, tr, eu = vehicle_offsets(e, np.zeros_like(e), h)
    v = slope(run.t_s, e)
    rate = float(np.hypot(*v))
    rec = slope(run.t_s, run.offset_map_xy_m)
    rec_rate = float(np.hypot(*rec))
    eu_true = float(slope(run.t_s, eu))
    return {"drift_velocity_map_mps": [round(float(x), 6) for x in v], "drift_rate_mps": round(rate, 6),
            "drift_rate_m_per_min": round(rate * 60, 4),
            "drift_rate_error_pct": round(100 * (rec_rate - rate) / rate, 2) if rate > 0 else None,
            "drift_velocity_error_pct": round(100 * float(np.hypot(*(rec - v))) / rate, 2) if rate > 0 else None,
            "euclidean_slope_mps": round(eu_true, 6),
            "euclidean_slope_error_mps": round(float(slope(run.t_s, run.euclidean_m)) - eu_true, 6),
            "axial_mean_m": round(float(ax.mean()), 4), "transverse_mean_m": round(float(tr.mean()), 4),
            "euclidean_mean_m": round(float(eu.mean()), 4)}


def pooled_drift(runs: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """One linear drift common to all runs, each with its own intercept: the pooled within-run
    least-squares slope of the map-frame offset (m/s, (2,))."""
    num, den = np.zeros(2), 0.0
    for t, e in runs:
        tc = t - t.mean()
        num += tc @ (e - e.mean(axis=0))
        den += float(tc @ tc)
    return num / den if den > 0 else np.full(2, np.nan)


def analyse_recording(path: str | Path, settings: DriftSettings | None = None,
                      progress: Callable[[int], None] | None = None) -> DriftReport:
    settings = (settings or DriftSettings()).check()
    s = load_streams(path, settings)
    spans, left, usable = split_runs(s, settings)
    where = f"recording {path}"
    if usable.size == 0:
        raise DataError(f"{where}: no fix of receiver {s.uncorrected!r} has fixes of {s.corrected!r} and an IMU "
                        f"heading within {settings.pair_s:g} s on both sides (pair_s); were they recorded together?")
    if not spans:
        raise DataError(f"{where}: no run of at least {settings.min_run_s:g} s (min_run_s) without a gap longer "
                        f"than {settings.gap_s:g} s or a turn; {len(left)} shorter pieces were left out")
    truth = load_truth(path) if settings.use_truth else None
    runs = []
    for k, (a, b) in enumerate(spans, 1):
        run = measure_run(s, settings, k, s.tu_s[usable[a:b]])
        if truth is not None:
            run.truth = _truth_of_run(truth, run)
        runs.append(run)
        if progress:
            progress(b - a)
    report = DriftReport(str(path), s, settings, runs, left, None)
    summaries = [r.summary() for r in runs]
    pooled = pooled_drift([(r.t_s, r.offset_map_xy_m) for r in runs])
    rate = float(np.hypot(*pooled))
    report.drive = {"runs": len(runs), "duration_s": round(sum(r.duration_s for r in runs), 1),
                    "pooled_drift_velocity_map_mps": [round(float(x), 6) for x in pooled],
                    "pooled_drift_rate_mps": round(rate, 6), "pooled_drift_rate_m_per_min": round(rate * 60, 4),
                    "mean_run_drift_rate_m_per_min": round(float(np.mean([x["drift_rate_m_per_min"]
                                                                          for x in summaries])), 4),
                    "odometry_drift": odometry_drift(s, runs)}
    if truth is not None:
        report.truth = _drive_truth(truth, runs, pooled)
    return report


def _drive_truth(truth: dict[str, Any], runs: list[Run], pooled: np.ndarray) -> dict[str, Any]:
    parts = []
    for r in runs:
        got = truth_at(truth, r.t_s)
        if got is not None:
            parts.append((r.t_s, got[0]))
    true_pooled = pooled_drift(parts) if parts else np.full(2, np.nan)
    linear = np.asarray(truth["drift_velocity_map_mps"], float)
    errs = [r.truth["drift_rate_error_pct"] for r in runs if r.truth and r.truth["drift_rate_error_pct"] is not None]
    lin_rate = float(np.hypot(*linear))
    tp_rate = float(np.hypot(*true_pooled))
    rec_rate = float(np.hypot(*pooled))
    return {"file": TRUTH_FILE, "configured_drift_velocity_map_mps": [round(float(x), 6) for x in linear],
            "configured_drift_rate_m_per_min": round(lin_rate * 60, 4),
            "walk_sd_m": truth.get("walk_sd_m"), "walk_tau_s": truth.get("walk_tau_s"),
            "true_pooled_drift_rate_m_per_min": round(tp_rate * 60, 4),
            "pooled_vs_true_pooled_error_pct": round(100 * (rec_rate - tp_rate) / tp_rate, 2) if tp_rate > 0 else None,
            "pooled_vs_configured_error_pct": (round(100 * (rec_rate - lin_rate) / lin_rate, 2)
                                               if lin_rate > 0 else None),
            "run_drift_rate_error_pct_max_abs": round(max(abs(x) for x in errs), 2) if errs else None,
            "runs_compared": len(errs)}
