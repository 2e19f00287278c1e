"""The filter test mode: the evaluation trials (`seetree eval`'s protocol) on a simulated drive or
a recording, run in the background while the appliance keeps localizing, driven from a page.

    service = register(server, ctx)        # StatusHttpServer, DisplayContext
    # GET  /testmode              the page (static/testmode.html)
    # GET  /api/test/options      the choices, limits and defaults of the form
    # POST /api/test/start        {"source": "simulated" | "recording", ...}   (pairing token)
    # GET  /api/test/status       state, progress, per-trial results, convergence rate, times
    # POST /api/test/cancel       {}                                           (pairing token)
    service.close()                # cancels a running test and joins its thread

What a test runs is the paper's protocol as evaluation/protocol.py lays it out (`build_tasks`):
start locations spread over the drive's in-row stretches (or its headland turns), a number of
trials from each, every trial seeded from its identity, each run by `trials.run_trial`: in-row
trials until convergence, scored correct within 0.5 m of the truth; turn trials from a tight
cluster at the known start to the end of the turn. A simulated test gives the same trial
results as `seetree eval` with the same seed, map, scenario, odometry and counts.

- simulated: the map the appliance runs with (`ctx.orchard_map`), its world and `traversals`
  full-row traversals (or `starts` headland turns) simulated with the seed, as `seetree eval`
  does (evaluation/simulated.py); the filter's parameters are the evaluation's defaults.
- recording: `rundata_from_recording` rebuilds what the trials need from the recorded samples:
  the frames are the recorded TrunkObservations (vehicle frame), the odometry sources come from
  the recorded wheel, IMU and GNSS samples and the frames' VO steps, and the truth is the
  recording's RTK-fixed GNSS where it has that all along, else the appliance's own converged
  estimates of the same frames (the result says which: with the estimates, "error" is agreement
  with the logged estimate, not accuracy). The filter's parameters come from the config recorded
  in the segments (else the appliance's).

One test at a time (a second start gets 409), in one daemon thread at a raised nice value (Linux:
the thread alone), cancelled between two filter steps.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from seetree_appliance.display.web import read_json, static_response
from seetree_appliance.evaluation.rundata import RunData
from seetree_appliance.evaluation.trials import SUCCESS_RADIUS_M, TrialResult, run_trial
from seetree_appliance.odometry import increments as odo
from seetree_appliance.outputs.status_http import HttpError, Request, Response, json_response

logger = logging.getLogger("seetree.display")

SOURCES = ("simulated", "recording")
ODOMETRY = odo.ODOMETRY_SOURCES  # wheel, wheel_imu, gnss, visual
SCENARIOS = ("in_row_900", "in_row_100", "turns")  # evaluation/protocol.py
SCENARIO_LABELS = {"in_row_900": "in row, 30 m x 30 m start area (900 m2)",
                   "in_row_100": "in row, 10 m x 10 m about the first GNSS fix (100 m2)",
                   "turns": "headland turns, tight start at the known pose"}
TRUTHS = ("auto", "estimates", "rtk")
# (lowest, highest) of the integer parameters
LIMITS = {"starts": (1, 40), "trials": (1, 100), "traversals": (1, 12), "seed": (0, 2**32 - 1)}
TURNS_MAX = 43  # `starts` counts turns in the turns scenario: the paper's 43
MAX_TOTAL_TRIALS = 400  # starts x trials: a test is a check, not the paper's 800-trial run
DEFAULTS = {"source": "simulated", "odometry": "wheel", "scenario": "in_row_100", "starts": 4, "trials": 2,
            "traversals": 2, "seed": 0, "path": "", "session": "", "truth": "auto"}
NICE = 10  # the test thread's nice increment: the appliance's own loop goes first
STATES = ("idle", "preparing", "running", "finished", "failed", "cancelled")
ACTIVE = ("preparing", "running")

# recordings: how the drive is cut into in-row stretches and turns
ROW_ALIGNED_RAD = math.radians(15.0)  # heading this close to the row direction (either way): in a row
MIN_IN_ROW_M = 15.0  # shorter aligned stretches are no in-row run
MIN_TURN_M = 2.0  # a shorter misaligned stretch is a wiggle, not a turn
TURN_LEAD_M = 10.0  # a turn run starts this far before leaving the row and ends this far into the next
MAX_TRUTH_GAP_S = 2.0  # truth gaps up to this long are interpolated; longer ones split the drive
RTK_QUALITY = 4  # GGA quality: RTK fixed
RTK_MAX_AGE_S = 0.25  # an RTK fix is the truth of a frame within this time of it
RTK_MIN_FRACTION = 0.8  # truth "auto": RTK when this fraction of the frames has such a fix
MIN_FRAMES = 20


# -- parameters ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class TestParams:
    __test__ = False  # not a pytest test class

    source: str = "simulated"
    odometry: str = "wheel"
    scenario: str = "in_row_100"
    starts: int = 4  # in-row start locations, or turns (scenario "turns")
    trials: int = 2  # trials per start location (or turn)
    seed: int = 0
    traversals: int = 2  # simulated: full-row traversals the in-row starts are spread over
    path: str = ""  # recording: a directory of segments or one .mcap
    session: str = ""  # recording: one recorder session ("": the one with the most frames)
    truth: str = "auto"  # recording: "auto", "estimates" (the logged converged estimates) or "rtk"

    @property
    def total_trials(self) -> int:
        return self.starts * self.trials


def _choice(data: dict, name: str, choices: tuple[str, ...], what: str) -> str:
    value = data.get(name, DEFAULTS[name])
    if not isinstance(value, str) or value not in choices:
        raise HttpError(400, f"field {name!r}: unknown {what} {value!r}; choose from {', '.join(choices)}")
    return value


def _integer(data: dict, name: str, lo: int, hi: int) -> int:
    value = data.get(name, DEFAULTS[name])
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise HttpError(400, f"field {name!r} must be a whole number from {lo} to {hi} (got {value!r})")
    if not lo <= value <= hi:
        raise HttpError(400, f"field {name!r} must be from {lo} to {hi} (got {value})")
    return value


def parse_params(data: dict[str, Any], recordings_dir: str | None = None) -> TestParams:
    """The start request's parameters, checked; HttpError 400 naming the field (404: no such recording)."""
    unknown = sorted(set(data) - set(DEFAULTS))
    if unknown:
        raise HttpError(400, f"unknown field(s) {', '.join(map(repr, unknown))}; the fields are "
                             f"{', '.join(DEFAULTS)}")
    source = _choice(data, "source", SOURCES, "source")
    odometry = _choice(data, "odometry", ODOMETRY, "odometry mode")
    scenario = _choice(data, "scenario", SCENARIOS, "scenario")
    starts_hi = TURNS_MAX if scenario == "turns" else LIMITS["starts"][1]
    starts = _integer(data, "starts", LIMITS["starts"][0], starts_hi)
    trials = _integer(data, "trials", *LIMITS["trials"])
    if starts * trials > MAX_TOTAL_TRIALS:
        raise HttpError(400, f"fields 'starts' x 'trials' = {starts * trials} trials; at most {MAX_TOTAL_TRIALS} "
                             f"in one test (`seetree eval` runs the paper's full protocol)")
    seed = _integer(data, "seed", *LIMITS["seed"])
    traversals = _integer(data, "traversals", *LIMITS["traversals"])
    path, session, truth = "", "", "auto"
    if source == "recording":
        path = data.get("path", "")
        if not isinstance(path, str) or not path.strip():
            raise HttpError(400, "field 'path' is missing: the recording's directory (or one .mcap segment) "
                                 "on the appliance")
        path = _resolve_recording(path.strip(), recordings_dir)
        session = data.get("session", "") or ""
        if not isinstance(session, str):
            raise HttpError(400, f"field 'session' must be a string (got {type(session).__name__})")
        truth = _choice(data, "truth", TRUTHS, "truth")
    else:
        for name in ("path", "session"):
            if data.get(name):
                raise HttpError(400, f"field {name!r} is for source 'recording' (this test is simulated)")
    return TestParams(source, odometry, scenario, starts, trials, seed, traversals, path, session.strip(), truth)


def _resolve_recording(path: str, recordings_dir: str | None) -> str:
    """An absolute path, or one relative to the configured recording directory; 404 / 400 when it is
    no recording (checked now, so the form says so at once; the samples are read in the background)."""
    from seetree_appliance.errors import DataError
    from seetree_appliance.runtime.recording_reader import read_recording, read_segment_metadata

    p = Path(path).expanduser()
    if not p.is_absolute() and recordings_dir:
        p = Path(recordings_dir) / p
    if not p.exists():
        raise HttpError(404, f"field 'path': no such file or directory on the appliance: {p}")
    try:
        reader = read_recording(p)
        meta = read_segment_metadata(reader.segments[0])
    except DataError as exc:
        raise HttpError(400, f"field 'path': not a recording: {exc}") from None
    except OSError as exc:
        raise HttpError(400, f"field 'path': cannot read {p}: {exc.strerror or exc}") from None
    if meta is None:
        raise HttpError(400, f"field 'path': not a recording: {reader.segments[0].name} was cut before its metadata")
    return str(p)


# -- recordings -> run data ----------------------------------------------------------------------
@dataclass
class RecordedDrive:
    """What `rundata_from_recording` made of a recording."""

    runs: list[RunData]
    session: str
    sessions: list[str]
    frames: int  # the session's frames (TrunkObservations)
    truth: str  # "rtk" or "estimates"
    truth_note: str
    odometry: tuple[str, ...]  # the sources the samples give
    metadata: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


class Cancelled(Exception):
    """The test was cancelled (raised inside the worker between two steps)."""


def _session_samples(path: str, session: str | None, cancel: Callable[[], bool] | None,
                     progress: Callable[[int], None] | None):
    from seetree_appliance.runtime.recording_reader import read_recording

    reader = read_recording(path, session=session or None, kinds=("gnss", "imu", "odometry", "status", "trunks"))
    per: dict[str, dict[str, list]] = {}
    n = 0
    for rec in reader.records():
        n += 1
        if n % 2000 == 0:
            if cancel is not None and cancel():
                raise Cancelled()
            if progress is not None:
                progress(n)
        s = per.setdefault(rec.session, {"trunks": [], "odometry": [], "imu": [], "gnss": [], "status": []})
        v = rec.value
        if rec.kind == "status":  # keep what the truth needs, not the particles
            if v.frame_number is not None:
                s["status"].append((v.frame_number, v.converged, v.x_m, v.y_m, v.heading_rad))
        else:
            s[rec.kind].append(v)
    if progress is not None:
        progress(n)
    return per, reader


def _unwrap_interp(t: np.ndarray, t_known: np.ndarray, angle: np.ndarray) -> np.ndarray:
    return odo.wrap_angle(np.interp(t, t_known, np.unwrap(angle)))


def rundata_from_recording(path: str | Path, orchard_map, *, session: str | None = None, truth: str = "auto",
                           antenna_xy_m: tuple[float, float] = (0.0, 0.0),
                           cancel: Callable[[], bool] | None = None,
                           progress: Callable[[int], None] | None = None) -> RecordedDrive:
    """The run data the trials need, from one session of a recording (module docstring).

    The session's drive is cut where the truth is missing for more than MAX_TRUTH_GAP_S, then into
    in-row runs (heading within ROW_ALIGNED_RAD of the rows, at least MIN_IN_ROW_M long) and turn
    runs (each stretch off the row direction, with TURN_LEAD_M of row before and after). DataError
    says what is missing (no trunk observations, no truth, no odometry)."""
    from seetree_appliance.errors import DataError
    from seetree_appliance.runtime.recording_reader import read_segment_metadata

    if truth not in TRUTHS:
        raise DataError(f"truth must be one of {', '.join(TRUTHS)} (got {truth!r})")
    per, reader = _session_samples(str(path), session, cancel, progress)
    sessions = list(per)
    if not per:
        raise DataError(f"recording {path}: no samples" + (f" in session {session}" if session else ""))
    name = session or max(per, key=lambda k: len(per[k]["trunks"]))
    if name not in per:
        raise DataError(f"recording {path}: no session {name!r}; it has {', '.join(sessions)}")
    s = per[name]
    meta = next((m for m in (read_segment_metadata(p) for p in reader.segments)
                 if m is not None and m.get("session") == name), None) or {}
    trunks = sorted(s["trunks"], key=lambda o: o.receipt_s)
    if len(trunks) < MIN_FRAMES:
        raise DataError(f"recording {path}, session {name}: {len(trunks)} frames with trunk observations; the "
                        f"trials need at least {MIN_FRAMES} (recordings of format 2 hold them on /seetree/trunks)")
    notes: list[str] = []
    t = np.array([o.receipt_s for o in trunks], float)
    counts = np.array([len(o.width_m) for o in trunks], np.int64)
    obs_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    obs_xy = (np.concatenate([np.asarray(o.xy_m, float).reshape(-1, 2) for o in trunks]) if counts.sum()
              else np.zeros((0, 2)))
    obs_w = np.concatenate([np.asarray(o.width_m, float) for o in trunks])
    obs_post = np.concatenate([np.asarray(o.is_post, bool) for o in trunks])
    vo = np.array([o.vo_forward_m for o in trunks], float)

    wheel = sorted(s["odometry"], key=lambda w: w.receipt_s)
    imu = sorted(s["imu"], key=lambda m: m.receipt_s)
    fixes = sorted((f for f in s["gnss"] if f.lat_deg is not None and f.lon_deg is not None and f.fix_quality > 0),
                   key=lambda f: f.receipt_s)
    frame = getattr(orchard_map, "frame", None)
    if fixes and frame is None:
        notes.append("the map has no geographic frame: GNSS fixes not used")
        fixes = []
    increments: dict[str, odo.Increments] = {}
    wt = np.array([w.receipt_s for w in wheel], float)
    it = np.array([m.receipt_s for m in imu], float)
    iy = np.array([m.heading_map_rad for m in imu], float)
    have_wheel, have_imu = len(wheel) >= 2, len(imu) >= 2
    if have_wheel:
        v = np.array([w.speed_mps for w in wheel], float)
        yr = np.array([w.yaw_rate_rps for w in wheel], float)
        increments["wheel"] = odo.wheel_increments(t, wt, v, yr)
        if have_imu:
            increments["wheel_imu"] = odo.wheel_imu_increments(t, wt, v, it, iy)
    gx = gy = gq = gt = None
    if fixes:
        gt = np.array([f.receipt_s for f in fixes], float)
        gx, gy = frame.to_xy(np.array([f.lon_deg for f in fixes]), np.array([f.lat_deg for f in fixes]))
        gx, gy = np.asarray(gx, float).reshape(-1), np.asarray(gy, float).reshape(-1)
        gq = np.array([f.fix_quality for f in fixes], int)
        if have_imu and len(fixes) >= 2:
            vx, vy = odo.fix_velocities(fixes, frame)
            if not (np.isfinite(vx).all() and np.isfinite(vy).all()):
                vx = vy = None  # the receiver's velocity only where every fix has one (as the live owner)
            increments["gnss"] = odo.gnss_increments(t, gt, gx, gy, it, iy, vx, vy,
                                                     odo.gnss_fix_weight(odo.GNSS_DEFAULT_METHOD))
    if have_imu and np.isfinite(vo[1:]).any():
        increments["visual"] = odo.visual_increments(t, vo, it, iy)
    if not increments:
        raise DataError(f"recording {path}, session {name}: no odometry (no wheel samples, and no IMU for the "
                        f"GNSS and visual sources)")
    imu_heading = odo.imu_heading_at(t, it, iy) if have_imu else None
    gnss_xy = None
    if fixes:
        k = np.clip(np.searchsorted(gt, t, side="right") - 1, 0, len(gt) - 1)
        gnss_xy = np.column_stack([gx[k], gy[k]])

    # the truth at the frames
    n_frames = len(t)
    tx, ty, th = np.full(n_frames, np.nan), np.full(n_frames, np.nan), np.full(n_frames, np.nan)
    rtk_ok = np.zeros(n_frames, bool)
    ax = ay = np.full(n_frames, np.nan)
    if fixes and truth in ("auto", "rtk"):
        rt = np.flatnonzero(gq == RTK_QUALITY)
        if len(rt):
            rtt = gt[rt]
            j = np.searchsorted(rtt, t)
            cand = np.stack([np.clip(j - 1, 0, len(rt) - 1), np.clip(j, 0, len(rt) - 1)])
            near = cand[np.argmin(np.abs(rtt[cand] - t[None, :]), axis=0), np.arange(n_frames)]
            rtk_ok = np.abs(rtt[near] - t) <= RTK_MAX_AGE_S
            ax, ay = gx[rt][near], gy[rt][near]
    use_rtk = truth == "rtk" or (truth == "auto" and rtk_ok.mean() >= RTK_MIN_FRACTION)
    if use_rtk and rtk_ok.sum() < 2:
        raise DataError(f"recording {path}, session {name}: truth 'rtk' asked, but fewer than 2 frames have an "
                        f"RTK-fixed GNSS fix (quality {RTK_QUALITY}) within {RTK_MAX_AGE_S} s")
    if use_rtk:
        # the antenna's track, its heading from the motion (the IMU's where the vehicle stands still)
        k = np.flatnonzero(rtk_ok)
        hx, hy = np.gradient(ax[k]), np.gradient(ay[k])
        moving = np.hypot(hx, hy) > 0.01
        heading = np.arctan2(hy, hx)
        if imu_heading is not None:
            heading = np.where(moving, heading, imu_heading[k])
            moving[:] = True
        c, sn = np.cos(heading), np.sin(heading)
        ox, oy = antenna_xy_m
        tx[k] = np.where(moving, ax[k] - (c * ox - sn * oy), np.nan)
        ty[k] = np.where(moving, ay[k] - (sn * ox + c * oy), np.nan)
        th[k] = np.where(moving, heading, np.nan)
        truth_used = "rtk"
        truth_note = ("truth: the recorded RTK-fixed GNSS fixes (antenna moved to the vehicle origin); error is "
                      "the distance to them")
    else:
        by_frame = {fn: (conv, x, y, h) for fn, conv, x, y, h in s["status"]}
        for i, o in enumerate(trunks):
            e = by_frame.get(o.frame_number)
            if e is not None and e[0] and e[1] is not None and e[2] is not None and e[3] is not None:
                tx[i], ty[i], th[i] = e[1], e[2], e[3]
        truth_used = "estimates"
        truth_note = ("truth: the appliance's own converged estimates logged in the recording (no RTK ground "
                      "truth in it), so 'error' is the agreement with the logged estimate, not accuracy, and "
                      "frames before the appliance converged have no truth")
    valid = np.isfinite(tx) & np.isfinite(ty) & np.isfinite(th)
    if valid.sum() < MIN_FRAMES:
        raise DataError(f"recording {path}, session {name}: {int(valid.sum())} frames with a truth "
                        f"({truth_used}); the trials need at least {MIN_FRAMES}"
                        + (" (the appliance never converged in it)" if truth_used == "estimates" else ""))
    base = RunData(name=name, frame_t_s=t, truth_xy_m=np.column_stack([tx, ty]), truth_heading_rad=th,
                   truth_distance_m=np.zeros(n_frames), obs_start=obs_start, obs_xy_m=obs_xy,
                   obs_width_m=obs_w, obs_is_post=obs_post, increments=increments,
                   imu_heading_rad=imu_heading, gnss_xy_m=gnss_xy)
    runs = _cut_runs(base, valid, orchard_map, notes)
    if not runs:
        raise DataError(f"recording {path}, session {name}: no in-row stretch of {MIN_IN_ROW_M:g} m or turn with "
                        f"a truth throughout ({truth_used})")
    missing = [o for o in ODOMETRY if o not in increments]
    if missing:
        notes.append(f"odometry not in this recording: {', '.join(missing)}")
    return RecordedDrive(runs, name, sessions, n_frames, truth_used, truth_note, tuple(increments), meta, notes)


def _spans(mask: np.ndarray) -> list[tuple[int, int]]:
    """[a, b) index ranges where mask is True."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def _cut_runs(base: RunData, valid: np.ndarray, orchard_map, notes: list[str]) -> list[RunData]:
    t = base.frame_t_s
    # fill short truth gaps; longer ones split the drive
    filled = valid.copy()
    for a, b in _spans(~valid):
        if a > 0 and b < len(t) and t[b] - t[a - 1] <= MAX_TRUTH_GAP_S:
            filled[a:b] = True
    xy, h = base.truth_xy_m.copy(), base.truth_heading_rad.copy()
    if not valid.all():
        k = np.flatnonzero(valid)
        xy[:, 0] = np.interp(t, t[k], xy[k, 0])
        xy[:, 1] = np.interp(t, t[k], xy[k, 1])
        h = _unwrap_interp(t, t[k], h[k])
    axis = next(iter(orchard_map.row_axes.values()))
    off = np.abs(odo.wrap_angle(2.0 * (h - axis.heading_rad))) / 2.0  # 0: along the rows, either way
    runs: list[RunData] = []
    n_gaps = sum(1 for _ in _spans(~filled))
    if n_gaps:
        notes.append(f"{n_gaps} stretch(es) without a truth left out")
    for a, b in _spans(filled):
        # smoothed path length (the logged estimates jitter a little from frame to frame)
        win = min(5, b - a)
        sx = np.convolve(np.pad(xy[a:b, 0], (win // 2, win - 1 - win // 2), mode="edge"), np.ones(win) / win, "valid")
        sy = np.convolve(np.pad(xy[a:b, 1], (win // 2, win - 1 - win // 2), mode="edge"), np.ones(win) / win, "valid")
        dist = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(sx), np.diff(sy)))])
        aligned = off[a:b] <= ROW_ALIGNED_RAD
        # a misaligned stretch shorter than MIN_TURN_M is a wiggle: part of the row
        for c, d in _spans(~aligned):
            if dist[min(d, b - a - 1)] - dist[c] < MIN_TURN_M:
                aligned[c:d] = True
        for c, d in _spans(aligned):
            if dist[d - 1] - dist[c] >= MIN_IN_ROW_M:
                runs.append(_slice(base, a + c, a + d, xy, h, dist[c:d] - dist[c], "in_row",
                                   f"{base.name} row {len(runs)} ({dist[d - 1] - dist[c]:.0f} m)"))
        for c, d in _spans(~aligned):
            if c == 0 or d == b - a:
                continue  # a turn needs row before and after it
            lo = int(np.searchsorted(dist, dist[c] - TURN_LEAD_M))
            hi = int(np.searchsorted(dist, dist[d - 1] + TURN_LEAD_M, side="right"))
            lo, hi = max(lo, 0), min(hi, b - a)
            if hi - lo >= MIN_FRAMES:
                runs.append(_slice(base, a + lo, a + hi, xy, h, dist[lo:hi] - dist[lo], "turn",
                                   f"{base.name} turn at {t[a + c] - t[0]:.0f} s"))
    return runs


def _slice(base: RunData, a: int, b: int, xy: np.ndarray, h: np.ndarray, dist: np.ndarray, kind: str,
           name: str) -> RunData:
    o0, o1 = base.obs_start[a], base.obs_start[b]
    inc = {k: odo.Increments(v.t_s[a:b], np.concatenate([[0.0], v.distance_m[a + 1:b]]),
                             np.concatenate([[0.0], v.dheading_rad[a + 1:b]]), v.noise_scale[a:b])
           for k, v in base.increments.items()}
    return RunData(name=name, frame_t_s=base.frame_t_s[a:b], truth_xy_m=xy[a:b], truth_heading_rad=h[a:b],
                   truth_distance_m=dist, obs_start=base.obs_start[a:b + 1] - o0, obs_xy_m=base.obs_xy_m[o0:o1],
                   obs_width_m=base.obs_width_m[o0:o1], obs_is_post=base.obs_is_post[o0:o1], increments=inc,
                   imu_heading_rad=None if base.imu_heading_rad is None else base.imu_heading_rad[a:b],
                   gnss_xy_m=None if base.gnss_xy_m is None else base.gnss_xy_m[a:b], kind=kind)


# -- results -------------------------------------------------------------------------------------
def trial_dict(r: TrialResult, compute_s: float) -> dict[str, Any]:
    d = asdict(r)
    for k in ("error_m", "distance_m", "time_s"):
        if d[k] is not None:
            d[k] = round(float(d[k]), 3)
    d["compute_s"] = round(compute_s, 3)
    return d


def _stats(values: list[float], prefix: str, unit: str) -> dict[str, float | None]:
    a = np.array([v for v in values if v is not None], float)
    return {f"{prefix}_mean_{unit}": round(float(a.mean()), 3) if len(a) else None,
            f"{prefix}_median_{unit}": round(float(np.median(a)), 3) if len(a) else None,
            f"{prefix}_sd_{unit}": round(float(a.std(ddof=1)), 3) if len(a) > 1 else None}


def summarize(trials: list[dict[str, Any]], scenario: str) -> dict[str, Any]:
    """The figures the page shows, from the trials so far.

    convergence_rate: the fraction of trials that converged within SUCCESS_RADIUS_M of the truth
    (the paper's and the original's "convergence rate"; turns: within it at the end of the turn);
    converged_fraction: those that converged at all. Time and distance to convergence are over the
    correct trials (the paper's metric; none for turns, which run the whole turn); the error over
    all trials."""
    n = len(trials)
    ok = [t for t in trials if t["success"]]
    out: dict[str, Any] = {
        "trials": n, "correct": len(ok), "converged": sum(t["converged"] for t in trials),
        "convergence_rate": round(len(ok) / n, 4) if n else None,
        "converged_fraction": round(sum(t["converged"] for t in trials) / n, 4) if n else None,
        "success_radius_m": SUCCESS_RADIUS_M,
    }
    in_row = scenario != "turns"
    out.update(_stats([t["time_s"] for t in ok] if in_row else [], "time", "s"))
    out.update(_stats([t["distance_m"] for t in ok] if in_row else [], "distance", "m"))
    out.update(_stats([t["error_m"] for t in trials], "error", "m"))
    out.update(_stats([t["compute_s"] for t in trials], "compute", "s"))
    return out


# -- the job and the service ---------------------------------------------------------------------
@dataclass
class TestJob:
    __test__ = False

    id: int
    params: TestParams
    state: str = "preparing"
    message: str = ""
    done: int = 0
    total: int = 0
    trials: list[dict[str, Any]] = field(default_factory=list)
    runs: list[dict[str, Any]] = field(default_factory=list)
    truth: str = ""
    truth_note: str = ""
    filter_note: str = ""
    notes: list[str] = field(default_factory=list)
    started_s: float = 0.0
    ended_s: float | None = None
    started_utc: float = 0.0
    cancel: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None


class TestModeService:
    """Runs one test at a time in a background thread (module docstring)."""

    __test__ = False

    def __init__(self, ctx, *, nice: int = NICE, clock: Callable[[], float] = time.monotonic) -> None:
        self.ctx = ctx
        self.nice = nice
        self._clock = clock
        self._lock = threading.Lock()
        self._job: TestJob | None = None
        self._next_id = 1
        self._grid = None

    # -- routes ------------------------------------------------------------------------------
    def register(self, server) -> TestModeService:
        server.add_route("/testmode", self.page)
        server.add_route("/api/test/options", self.options_route)
        server.add_route("/api/test/status", self.status_route)
        server.add_route("/api/test/start", self.start_route, methods=("POST",))
        server.add_route("/api/test/cancel", self.cancel_route, methods=("POST",))
        return self

    def page(self, request: Request) -> Response:
        return static_response("testmode.html")

    def options_route(self, request: Request) -> Response:
        return json_response(self.options(), headers={"Cache-Control": "no-store"})

    def status_route(self, request: Request) -> Response:
        return json_response(self.status(), headers={"Cache-Control": "no-store"})

    def start_route(self, request: Request) -> Response:
        self.ctx.auth.require(request)
        params = parse_params(read_json(request), self._recordings_dir())
        job = self.start(params)
        return json_response(self.status(job), 202)

    def cancel_route(self, request: Request) -> Response:
        self.ctx.auth.require(request)
        if request.body:
            read_json(request)  # a body, when sent, must be JSON (the page sends {})
        job = self.cancel()
        return json_response(self.status(job))

    # -- operations ----------------------------------------------------------------------------
    def options(self) -> dict[str, Any]:
        return {"sources": list(SOURCES), "odometry": list(ODOMETRY), "scenarios": list(SCENARIOS),
                "scenario_labels": SCENARIO_LABELS, "truths": list(TRUTHS),
                "limits": {**{k: list(v) for k, v in LIMITS.items()}, "turns": [1, TURNS_MAX],
                           "total_trials": MAX_TOTAL_TRIALS},
                "defaults": DEFAULTS, "recordings_dir": self._recordings_dir() or "",
                "success_radius_m": SUCCESS_RADIUS_M}

    def start(self, params: TestParams) -> TestJob:
        """Start a test; HttpError 409 while one is running."""
        with self._lock:
            cur = self._job
            if cur is not None and cur.state in ACTIVE:
                raise HttpError(409, f"a test is already running (test {cur.id}: {cur.state}, {cur.done}/"
                                     f"{cur.total or '?'} trials); cancel it first or wait for it to finish")
            job = TestJob(self._next_id, params, started_s=self._clock(), started_utc=time.time(),
                          message="preparing the " + ("simulated drives" if params.source == "simulated"
                                                      else "recording"))
            self._next_id += 1
            self._job = job
            job.thread = threading.Thread(target=self._run, args=(job,), name=f"test-mode-{job.id}", daemon=True)
            job.thread.start()
        logger.info("test mode: test %d started: %s", job.id, params)
        return job

    def cancel(self, wait_s: float = 3.0) -> TestJob:
        """Cancel the running test and wait (up to `wait_s`) for its thread; HttpError 409 when none runs."""
        with self._lock:
            job = self._job
            if job is None or job.state not in ACTIVE:
                last = f" (the last one, test {job.id}, {job.state})" if job is not None else ""
                raise HttpError(409, f"no test is running{last}")
            job.cancel.set()
        if job.thread is not None:
            job.thread.join(wait_s)
        return job

    def close(self, timeout_s: float = 3.0) -> None:
        """Cancel a running test and join its thread (the appliance's shutdown)."""
        job = self._job
        if job is not None and job.thread is not None and job.thread.is_alive():
            job.cancel.set()
            job.thread.join(timeout_s)

    def status(self, job: TestJob | None = None) -> dict[str, Any]:
        with self._lock:
            job = job or self._job
            if job is None:
                return {"state": "idle", "id": None, "message": "no test run yet", "progress":
                        {"done": 0, "total": 0, "fraction": 0.0}, "trials": [], "summary": summarize([], ""),
                        "params": None}
            trials = list(job.trials)
            end = job.ended_s if job.ended_s is not None else self._clock()
            out = {"state": job.state, "id": job.id, "message": job.message, "params": asdict(job.params),
                   "progress": {"done": job.done, "total": job.total,
                                "fraction": round(job.done / job.total, 4) if job.total else 0.0},
                   "elapsed_s": round(end - job.started_s, 2), "started_utc": job.started_utc,
                   "truth": job.truth, "truth_note": job.truth_note, "filter": job.filter_note,
                   "runs": list(job.runs), "notes": list(job.notes)}
        out["summary"] = summarize(trials, job.params.scenario)
        out["trials"] = trials
        return out

    # -- the worker ------------------------------------------------------------------------------
    def _recordings_dir(self) -> str | None:
        rec = getattr(self.ctx.config, "recording", None)
        return getattr(rec, "directory", None)

    def _set(self, job: TestJob, **kw) -> None:
        with self._lock:
            for k, v in kw.items():
                setattr(job, k, v)

    def _run(self, job: TestJob) -> None:
        try:  # Linux: a thread is a task with its own nice value; the appliance's threads keep theirs
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), min(19, os.getpriority(
                os.PRIO_PROCESS, threading.get_native_id()) + self.nice))
        except (AttributeError, OSError):
            pass
        try:
            runs, tasks, params_for = self._prepare(job)
            if not tasks:
                raise _NoTrials(job.params)
            self._set(job, state="running", total=len(tasks), message=f"running {len(tasks)} trials")
            self._trials(job, runs, tasks, params_for)
            self._finish(job, "finished", f"{job.done} trials done")
        except Cancelled:
            self._finish(job, "cancelled", f"cancelled after {job.done} of {job.total or '?'} trials")
        except _NoTrials as exc:
            self._finish(job, "failed", str(exc))
        except Exception as exc:  # noqa: BLE001 -- a failed test says why on the page
            from seetree_appliance.errors import SeeTreeError

            if not isinstance(exc, (SeeTreeError, ValueError)):
                logger.exception("test mode: test %d failed", job.id)
            self._finish(job, "failed", f"{type(exc).__name__}: {exc}" if not isinstance(exc, SeeTreeError)
                         else str(exc))

    def _finish(self, job: TestJob, state: str, message: str) -> None:
        self._set(job, state=state, message=message, ended_s=self._clock())
        s = summarize(list(job.trials), job.params.scenario)
        logger.info("test mode: test %d %s: %s; convergence rate %s, distance to convergence mean %s m",
                    job.id, state, message, s["convergence_rate"], s["distance_mean_m"])

    def _grid_index(self):
        if self._grid is None:
            from seetree_appliance.orchard.nearest import GridIndex

            self._grid = GridIndex.build(self.ctx.orchard_map.xy_m)
        return self._grid

    def _prepare(self, job: TestJob):
        from seetree_appliance.evaluation import protocol

        p = job.params
        orchard_map = self.ctx.orchard_map
        cfg = protocol.ProtocolConfig(starts=p.starts, trials=p.trials, turns=p.starts, odometry=(p.odometry,),
                                      scenarios=(p.scenario,), seed=p.seed)
        if p.source == "simulated":
            from seetree_appliance.evaluation.simulated import simulate_drives

            turn = p.scenario == "turns"
            _, runs, _ = simulate_drives(orchard_map, None, p.seed, 0 if turn else p.traversals,
                                         p.starts if turn else 0)
            if job.cancel.is_set():
                raise Cancelled()
            params_for = protocol.default_params
            truth, note = "simulation", "truth: the simulated vehicle's pose"
            filter_note = "the evaluation's filter parameters (FilterParams.for_odometry), as `seetree eval`"
            notes: list[str] = []
        else:
            from seetree_appliance.runtime.app import filter_params_for

            def progress(n: int) -> None:
                self._set(job, message=f"reading the recording: {n} messages")

            gnss = getattr(self.ctx.config, "gnss", None)
            antenna = (getattr(gnss, "antenna_x_m", 0.0), getattr(gnss, "antenna_y_m", 0.0))
            drive = rundata_from_recording(p.path, orchard_map, session=p.session or None, truth=p.truth,
                                           antenna_xy_m=antenna, cancel=job.cancel.is_set, progress=progress)
            if p.odometry not in drive.odometry:
                raise _NoTrials(p, f"odometry mode {p.odometry!r} is not available in this recording (it gives "
                                   f"{', '.join(drive.odometry)})")
            runs = drive.runs
            in_row = [r.truth_distance_m[-1] for r in runs if r.kind == "in_row"]
            if in_row:  # starts leave row ahead to converge in: 45 m in full rows, half of a shorter one
                cfg = replace(cfg, min_distance_ahead_m=min(cfg.min_distance_ahead_m, 0.5 * max(in_row)))
            app_cfg, filter_note = self.ctx.config, "the appliance's config"
            if drive.metadata.get("config_toml"):
                from seetree_appliance.config import loads_config

                try:
                    app_cfg = loads_config(drive.metadata["config_toml"], f"{p.path} (recorded config)")
                    filter_note = "the config recorded with the drive"
                except Exception as exc:  # noqa: BLE001
                    filter_note = f"the appliance's config (the recorded one does not load: {exc})"
            filter_note = "filter parameters from " + filter_note

            def params_for(odometry: str, _cfg=app_cfg):
                return filter_params_for(_cfg, odometry)

            truth, note, notes = drive.truth, drive.truth_note, [f"session {drive.session} ({drive.frames} frames)"
                                                                 + (f" of {len(drive.sessions)}"
                                                                    if len(drive.sessions) > 1 else "")]
            notes += drive.notes
        tasks = protocol.build_tasks(orchard_map, runs, cfg)
        run_info = [{"name": r.name, "kind": r.kind, "frames": len(r),
                     "length_m": round(float(r.truth_distance_m[-1]), 1),
                     "duration_s": round(float(r.frame_t_s[-1] - r.frame_t_s[0]), 1)} for r in runs]
        self._set(job, runs=run_info, truth=truth, truth_note=note, filter_note=filter_note, notes=notes)
        if not tasks and p.scenario == "in_row_100" and all(r.gnss_xy_m is None for r in runs):
            raise _NoTrials(p, "scenario 'in_row_100' starts about the first GNSS fix, and this drive has none")
        return runs, tasks, params_for

    def _trials(self, job: TestJob, runs: list[RunData], tasks, params_for) -> None:
        from seetree_appliance.localization.filter import ParticleFilter

        cancel = job.cancel

        def check(k, pf) -> None:
            if cancel.is_set():
                raise Cancelled()

        pf = ParticleFilter(self.ctx.orchard_map, params_for(job.params.odometry), np.random.default_rng(0),
                            grid=self._grid_index())
        for task in tasks:  # as protocol._run_task: one filter, reseeded from the trial's identity
            if cancel.is_set():
                raise Cancelled()
            pf.rng = np.random.default_rng(list(task.seed))
            t0 = time.perf_counter()
            res = run_trial(pf, runs[task.run_index], task.odometry, task.area, task.start_frame, task.scenario,
                            task.trial, stop_when_converged=task.scenario != "turns", snapshot=check)
            d = trial_dict(replace(res, start_id=task.start_id), time.perf_counter() - t0)
            with self._lock:
                job.trials.append(d)
                job.done += 1
                job.message = f"trial {job.done} of {job.total}"


class _NoTrials(Exception):
    def __init__(self, params: TestParams, why: str = "") -> None:
        super().__init__(why or f"no trials to run for scenario {params.scenario!r} on this drive")


def register(server, ctx) -> TestModeService:
    """Serve the test mode on `server` (a StatusHttpServer) for the appliance of `ctx` (a DisplayContext)."""
    return TestModeService(ctx).register(server)


__all__ = ["DEFAULTS", "LIMITS", "RecordedDrive", "TestModeService", "TestParams", "parse_params", "register",
           "rundata_from_recording", "summarize"]
