"""`seetree gnss-drift`: the paper's GNSS drift study on a recording with a corrected and an
uncorrected receiver (`--recording`), or a simulated drive to run it on (`--simulate`).
Argument parsing and printing only (gnss_drift/, sim/two_receiver_drive.py)."""

from __future__ import annotations

import argparse
import math

DEFAULT_MAP = "maps/demo_orchard.geojson"


def _xy(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres (x forward, y left), e.g. -0.3,0 (got {text!r})")
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"X,Y must be finite (got {text!r})")
    return (x, y)


def _qualities(text: str) -> tuple[int, ...]:
    try:
        q = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected GGA qualities like 4 or 4,5 (got {text!r})")
    if not q or any(v <= 0 for v in q):
        raise argparse.ArgumentTypeError(f"qualities must be positive integers (got {text!r})")
    return q


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "gnss-drift",
        help="measure how fast an uncorrected GNSS receiver drifts against an RTK one (the paper's study)",
        description="--recording REC: both receivers' fixes to the map frame, smoothed with a degree-1 spline over "
                    "the 10 nearest readings, the uncorrected antenna's expected position from the corrected one "
                    "through the lever arms and the IMU heading; prints per run the axial, transverse and "
                    "Euclidean offsets and their rate of change (docs/gnss-drift.md). --simulate OUT: write a "
                    "simulated drive with two receivers as a recording in OUT to run it on.")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--recording", metavar="REC", help="a recording directory or one .mcap segment")
    mode.add_argument("--simulate", metavar="OUT_REC",
                      help="write a simulated two-receiver drive into this new directory")
    p.add_argument("--map", help=f"map whose frame to use (analysis default: the recording's map, else UTM; "
                                 f"--simulate default: {DEFAULT_MAP})")
    p.add_argument("--corrected", metavar="NAME", help="receiver name of the RTK receiver (default: the one with "
                                                       "RTK fixes; --simulate: rtk)")
    p.add_argument("--uncorrected", metavar="NAME", help="receiver name of the uncorrected receiver (default: the "
                                                         "other; --simulate: gnss)")
    p.add_argument("--corrected-antenna", type=_xy, metavar="X,Y",
                   help="lever arm of the corrected antenna, m (default: from the recording's metadata)")
    p.add_argument("--uncorrected-antenna", type=_xy, metavar="X,Y", help="lever arm of the uncorrected antenna, m")
    a = p.add_argument_group("analysis (--recording)")
    a.add_argument("--corrected-quality", type=_qualities, default=(4,), metavar="Q[,Q]",
                   help="GGA qualities of the corrected fixes to use (default 4, RTK fixed)")
    a.add_argument("--half-window", type=int, default=5, help="readings before and after each point in the spline "
                                                              "(default 5, as the paper)")
    a.add_argument("--gap-s", type=float, default=5.0, help="a longer gap between fixes ends a run (default 5)")
    a.add_argument("--min-run-s", type=float, default=20.0, help="leave out shorter runs (default 20)")
    a.add_argument("--turn-rate-dps", type=float, default=6.0,
                   help="IMU yaw rate above which the vehicle is turning: turns end runs (default 6 deg/s)")
    a.add_argument("--keep-turns", action="store_true", help="do not split runs at turns")
    a.add_argument("--pair-s", type=float, default=0.5, help="corrected fixes and headings must lie this close on "
                                                             "both sides of each uncorrected fix (default 0.5 s)")
    a.add_argument("--session", help="only this recorder session (needed when the recording holds several)")
    a.add_argument("--json", help="write the report here")
    a.add_argument("--plots", metavar="DIR", help="write the figures (offset, rate of change, box plots) here")
    a.add_argument("--plot-run", type=int, help="the run the offset and rate figures show (default: the longest)")
    a.add_argument("--no-truth", action="store_true", help="ignore a simulated drive's gnss_drift_truth.json")
    s = p.add_argument_group("simulation (--simulate)")
    s.add_argument("--runs", type=int, default=12, help="row traversals (default 12)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--sim-config", help="simulator TOML over the defaults ([gnss] is the uncorrected receiver's model)")
    s.add_argument("--drift-rate-m-per-min", type=float, default=0.2, help="linear drift of the uncorrected offset "
                                                                           "(default 0.2 m/min)")
    s.add_argument("--drift-direction-deg", type=float, default=30.0,
                   help="its direction, counter-clockwise from map east (default 30)")
    s.add_argument("--walk-sd-m", type=float, help="SD of the random-walk offset on top (default: [gnss] offset_sd_m)")
    s.add_argument("--walk-tau-s", type=float, help="its time constant (default: [gnss] offset_correlation_time_s)")
    s.add_argument("--rtk-noise-sd-m", type=float, default=0.015, help="RTK fix noise per axis (default 0.015 m)")
    s.add_argument("--imu-rate-hz", type=float, default=20.0, help="IMU heading rate (default 20 Hz)")
    s.add_argument("--run-gap-s", type=float, default=20.0, help="nothing recorded between runs for this long "
                                                                 "(default 20 s)")
    s.add_argument("--max-run-s", type=float, help="cut each traversal after this long")
    p.set_defaults(func=_run)


def _run(args) -> int:
    if args.simulate:
        return _simulate(args)
    return _analyse(args)


def _simulate(args) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from seetree_appliance.errors import DataError
    from seetree_appliance.gnss_drift.simulated import write_two_receiver_drive
    from seetree_appliance.orchard.importers import load_any
    from seetree_appliance.sim.config import SimConfig, load_sim_config
    from seetree_appliance.sim.two_receiver_drive import TwoReceiverDrive

    map_path = args.map or DEFAULT_MAP
    if not Path(map_path).is_file():
        raise DataError(f"--map {map_path}: no such file")
    drive = TwoReceiverDrive(
        runs=args.runs, seed=args.seed, gap_s=args.run_gap_s, max_run_s=args.max_run_s,
        drift_rate_m_per_min=args.drift_rate_m_per_min, drift_direction_deg=args.drift_direction_deg,
        walk_sd_m=args.walk_sd_m, walk_tau_s=args.walk_tau_s, rtk_noise_sd_m=args.rtk_noise_sd_m,
        rtk_receiver=args.corrected or "rtk", uncorrected_receiver=args.uncorrected or "gnss",
        rtk_antenna_xy_m=args.corrected_antenna or TwoReceiverDrive.rtk_antenna_xy_m,
        uncorrected_antenna_xy_m=args.uncorrected_antenna or TwoReceiverDrive.uncorrected_antenna_xy_m,
        imu_rate_hz=args.imu_rate_hz, map_path=map_path).check()
    cfg = load_sim_config(args.sim_config) if args.sim_config else SimConfig.default()
    with tqdm(desc="recording", unit="sample", leave=False) as bar:
        summary = write_two_receiver_drive(load_any(map_path), args.simulate, drive, cfg, progress=bar.update)
    print(f"wrote {summary.directory}: {len(summary.runs)} runs, {summary.duration_s / 60:.1f} min, "
          f"{summary.messages.get('gnss', 0)} fixes of receivers {drive.rtk_receiver!r} (RTK) and "
          f"{drive.uncorrected_receiver!r}, {summary.messages.get('imu', 0)} headings, "
          f"{len(summary.segments)} segment(s)")
    print(f"drift of {drive.uncorrected_receiver!r}: {drive.drift_rate_m_per_min:g} m/min towards "
          f"{drive.drift_direction_deg:g} deg, plus a random walk; truth in {summary.truth_path}")
    print(f"next: seetree gnss-drift --recording {summary.directory}")
    return 0


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def _analyse(args) -> int:
    from tqdm import tqdm

    from seetree_appliance.errors import DataError
    from seetree_appliance.fileio import write_json_file
    from seetree_appliance.gnss_drift.analysis import DriftSettings
    from seetree_appliance.gnss_drift.study import analyse_recording, load_truth

    settings = DriftSettings(
        corrected=args.corrected, uncorrected=args.uncorrected, corrected_antenna_xy_m=args.corrected_antenna,
        uncorrected_antenna_xy_m=args.uncorrected_antenna, corrected_qualities=args.corrected_quality,
        half_window=args.half_window, gap_s=args.gap_s, min_run_s=args.min_run_s,
        turn_rate_dps=None if args.keep_turns else args.turn_rate_dps, pair_s=args.pair_s, map_path=args.map,
        session=args.session, use_truth=not args.no_truth)
    with tqdm(desc="smoothing", unit="fix", leave=False) as bar:
        report = analyse_recording(args.recording, settings, progress=bar.update)
    if args.plot_run is not None and not 1 <= args.plot_run <= len(report.runs):
        raise DataError(f"--plot-run {args.plot_run}: the recording has runs 1..{len(report.runs)}")
    d = report.as_dict()
    st = report.streams
    arms = ", ".join(f"{k} ({v[0]:+.3f}, {v[1]:+.3f}) m" for k, v in st.antennas_xy_m.items())
    print(f"recording {report.recording}: corrected {st.corrected!r} ({d['counts']['corrected_fixes']} RTK fixes), "
          f"uncorrected {st.uncorrected!r} ({d['counts']['uncorrected_fixes']} fixes), "
          f"{d['counts']['imu_headings']} headings")
    print(f"lever arms (x forward, y left; {st.antennas_source}): {arms}; frame: {st.frame_source}")
    head = (f"{'run':>3} {'start s':>9} {'dur s':>6} {'fixes':>6}  {'axial m':>13} {'transverse m':>13} "
            f"{'Euclidean m':>13}  {'drift':>6} {'trend':>7} {'|rate|':>6}")
    truth_cols = report.truth is not None
    if truth_cols:
        head += f"  {'true':>6} {'err %':>6}"
    print("offsets (mean ± SD); drift = |least-squares slope of the offset vector| and trend = slope of the "
          "Euclidean offset, m/min; |rate| = median |rate of change| between fixes, m/s")
    print(head)
    for r in d["runs"]:
        line = (f"{r['run']:>3} {r['start_s']:>9.1f} {r['duration_s']:>6.1f} {r['fixes']:>6}  "
                f"{r['axial_mean_m']:+6.3f}±{r['axial_sd_m']:.3f} "
                f"{r['transverse_mean_m']:+6.3f}±{r['transverse_sd_m']:.3f} "
                f"{r['euclidean_mean_m']:+6.3f}±{r['euclidean_sd_m']:.3f}  {r['drift_rate_m_per_min']:6.3f} "
                f"{r['euclidean_slope_m_per_min']:+7.3f} {r['rate_abs_median_mps']:6.3f}")
        if truth_cols:
            t = r.get("truth") or {}
            line += f"  {_fmt(t.get('drift_rate_m_per_min'), '6.3f')} {_fmt(t.get('drift_rate_error_pct'), '+6.2f')}"
        print(line)
    dr = d["drive"]
    print(f"drive: {dr['runs']} runs, {dr['duration_s'] / 60:.1f} min; drift common to all runs (pooled "
          f"least-squares slope) {dr['pooled_drift_rate_m_per_min']:.3f} m/min; mean of the runs' drift "
          f"{dr['mean_run_drift_rate_m_per_min']:.3f} m/min")
    od = dr.get("odometry_drift") or {}
    if od:
        parts = []
        for h in od.values():
            f, v = h["fixes"], h["velocity"]
            vel = (f"velocity {v['median_abs_m']:.3f}/{v['p95_abs_m']:.3f} m" if v["windows"]
                   else "velocity - (no speed/course in the fixes)")
            parts.append(f"{h['horizon_s']:g} s: fixes {_fmt(f['median_abs_m'], '.3f')}/{_fmt(f['p95_abs_m'], '.3f')} m, "
                         f"{vel} ({f['windows']} windows)")
        print("GNSS odometry drift along the heading against the RTK track, |error| median/95th percentile: "
              + "; ".join(parts))
    if d["left_out"]:
        why: dict[str, int] = {}
        for x in d["left_out"]:
            why[x["why"]] = why.get(x["why"], 0) + 1
        print("left out: " + "; ".join(f"{n} piece(s) {w}" for w, n in why.items()))
    if truth_cols:
        t = d["truth"]
        print(f"simulated truth ({t['file']}): runs' drift rate recovered within "
              f"{_fmt(t['run_drift_rate_error_pct_max_abs'], '.2f')} % ({t['runs_compared']} runs); pooled drift "
              f"{dr['pooled_drift_rate_m_per_min']:.3f} vs true {t['true_pooled_drift_rate_m_per_min']:.3f} m/min "
              f"({_fmt(t['pooled_vs_true_pooled_error_pct'], '+.2f')} %), vs the configured linear drift "
              f"{t['configured_drift_rate_m_per_min']:.3f} m/min ({_fmt(t['pooled_vs_configured_error_pct'], '+.2f')} %"
              f"; random walk SD {t['walk_sd_m']} m)")
    if args.json:
        print(f"wrote {write_json_file(args.json, d, what='the drift report')}")
    if args.plots:
        from seetree_appliance.gnss_drift.plots import write_plots

        truth = load_truth(args.recording) if report.truth is not None else None
        for path in write_plots(report, args.plots, args.plot_run, truth):
            print(f"wrote {path}")
    return 0
