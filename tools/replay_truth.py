"""Replay a recording of a simulated run and compare every frame's estimate with the simulated truth.

    python tools/replay_truth.py RECORDING_DIR [--seeds 20] [--from-s 23 --to-s 31] [--frames]

The recording (`seetree run`, `seetree selftest faults` with SEETREE_KEEP_FAULT_DIR=1) holds the
config it ran with, so the simulated drive is built again from it (the same seed, drive and
camera mount), and the filter loop is stepped on the recorded samples and observations, as
`seetree replay --observations recorded` does. Each frame's estimate is compared with the truth
at that frame's own drive time (frame n shows drive time start_s + (n - 1) / fps), which does not
depend on the appliance's clocks or latency.

`--seeds K` replays K times, the recorded filter seeds shifted by 1000 * k for the k-th: what the
particle draws alone change. A pull that every seed shows comes from the recorded inputs; one
that few show is the filter's luck. Per replay it prints the worst converged error in the window
(along and across the truth's heading, the odometry source then); `--frames` also prints every
frame of the first replay in the window. `--published` compares the recorded estimates with the
truth at the moment each was published, as the fault suite does: the difference from the frame's
own truth is the estimate's age (latency) times the speed.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

SEED_STRIDE = 1000  # the k-th replay's filter seeds are the recorded ones + k * SEED_STRIDE


@dataclass(frozen=True)
class FrameError:
    drive_time_s: float
    converged: bool
    error_m: float
    along_m: float  # along the truth's heading
    across_m: float  # to the truth's left
    source: str  # the odometry source of the step
    detections: int
    particles: int


def _session(recording: Path):
    from seetree_appliance.errors import DataError
    from seetree_appliance.runtime.recording_reader import read_recording, read_segment_metadata

    reader = read_recording(recording)
    sessions = reader.sessions()
    if not sessions:
        raise DataError(f"recording {recording}: no readable session")
    name = sessions[-1]
    meta = next((m for m in (read_segment_metadata(s) for s in reader.segments)
                 if m is not None and m.get("session") == name), {})
    return name, meta, list(read_recording(recording, session=name).records())


def _along_across(dx: float, dy: float, heading_rad: float) -> tuple[float, float]:
    """An error (estimate - truth) along the truth's heading and to its left."""
    c, si = math.cos(heading_rad), math.sin(heading_rad)
    return dx * c + dy * si, -dx * si + dy * c


def frame_errors(recording: str | Path, seed_shift: int = 0, *, config_path: str | None = None,
                 truth_offset_s: float = 0.0, _loaded=None) -> list[FrameError]:
    """One replay of the recording's last session, the filter seeds shifted by `seed_shift`, each
    frame against the truth `truth_offset_s` after its drive time (0: its own moment)."""
    from seetree_appliance.runtime import replay as rp

    recording = Path(recording)
    if _loaded is None:
        _loaded = load(recording, config_path)
    cfg, orchard_map, truth, meta, records = _loaded
    owner = rp.replay_owner(cfg, orchard_map, meta)
    period_s = 1.0 / float(cfg.camera.fps)
    out: list[FrameError] = []
    for rec in records:
        kind, v = rec.kind, rec.value
        if kind in rp.SAMPLE_NAMES:
            owner.add_sample(rp.SAMPLE_NAMES[kind], v)
        elif kind == "filter":
            if seed_shift and v.kind == "initialize":
                v = replace(v, seed=v.seed + seed_shift * SEED_STRIDE)
            owner.schedule(v)
        elif kind == "trunks":
            st = owner._on_frame(v)
            if st.x_m is None:
                continue
            t = cfg.simulation.start_s + (v.frame_number - 1) * period_s
            s = truth.sample(np.array([t + truth_offset_s]))
            dx, dy = st.x_m - float(s["x_m"][0]), st.y_m - float(s["y_m"][0])
            h = float(s["heading_rad"][0])
            out.append(FrameError(t, bool(st.converged), math.hypot(dx, dy), *_along_across(dx, dy, h),
                                  owner._step_source, len(v.width_m),
                                  int(st.n_particles or 0)))
    return out


@dataclass(frozen=True)
class PublishedError:
    drive_time_s: float  # when the estimate was published
    error_m: float  # against the truth then (what a user of the output sees, and the fault suite measures)
    along_m: float
    across_m: float
    latency_s: float  # publish time - the frame's receipt
    frame_error_m: float  # against the truth at the frame's own drive time
    frame_drive_time_s: float


def published_errors(loaded) -> list[PublishedError]:
    """Every recorded converged estimate of a frame, against the truth when it was published
    and at its frame's drive time. The devices' clock zero is taken as the earliest
    receipt - (n - 1) / fps over the frames (a frame is never received before it is due)."""
    cfg, _, truth, _, records = loaded
    period_s = 1.0 / float(cfg.camera.fps)
    receipts = {r.value.frame_number: r.value.receipt_s for r in records if r.kind == "trunks"}
    if not receipts:
        return []
    zero_s = min(t - (n - 1) * period_s for n, t in receipts.items())
    out = []
    for rec in records:
        s = rec.value
        if rec.kind != "status" or s.x_m is None or not s.converged or s.frame_number not in receipts:
            continue
        t_pub = cfg.simulation.start_s + s.monotonic_s - zero_s
        t_frame = cfg.simulation.start_s + (s.frame_number - 1) * period_s
        tr = truth.sample(np.array([t_pub, t_frame]))
        dx, dy = s.x_m - float(tr["x_m"][0]), s.y_m - float(tr["y_m"][0])
        h = float(tr["heading_rad"][0])
        out.append(PublishedError(t_pub, math.hypot(dx, dy), *_along_across(dx, dy, h),
                                  s.monotonic_s - receipts[s.frame_number],
                                  math.hypot(s.x_m - float(tr["x_m"][1]), s.y_m - float(tr["y_m"][1])), t_frame))
    return out


def load(recording: Path, config_path: str | None = None):
    """(config, map, truth, metadata, records) of the recording's last session."""
    from seetree_appliance.errors import DataError
    from seetree_appliance.orchard.importers import load_any
    from seetree_appliance.runtime.app import simulated_rig
    from seetree_appliance.runtime.replay import _config_for

    name, meta, records = _session(recording)
    cfg, _ = _config_for(meta, recording, config_path)
    if cfg.simulation is None or cfg.camera.source != "sim":
        raise DataError(f"recording {recording}: session {name} did not run on simulated devices, so it has no "
                        f"simulated truth to compare with")
    orchard_map = load_any(cfg.map.path)
    # the drive the simulated devices followed, built as the appliance builds its rig
    return cfg, orchard_map, simulated_rig(orchard_map, cfg, devices=()).run.truth, meta, records


def worst(rows: list[FrameError], from_s: float = -math.inf, to_s: float = math.inf) -> FrameError | None:
    """The converged frame with the largest error in [from_s, to_s] of drive time."""
    window = [r for r in rows if r.converged and from_s <= r.drive_time_s <= to_s]
    return max(window, key=lambda r: r.error_m, default=None)


def _describe(r: FrameError) -> str:
    return (f"{r.error_m:.3f} m at drive time {r.drive_time_s:.2f} s (along {r.along_m:+.2f} m, across "
            f"{r.across_m:+.2f} m, {r.source} odometry, {r.detections} detections, {r.particles} particles)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recording", help="a recording directory (or one .mcap segment)")
    ap.add_argument("--config", help="the config to replay with (default: the one the recording holds)")
    ap.add_argument("--seeds", type=int, default=1, help="replays, each with other filter seeds (default 1)")
    ap.add_argument("--from-s", type=float, default=-math.inf, help="window start, drive time (s)")
    ap.add_argument("--to-s", type=float, default=math.inf, help="window end, drive time (s)")
    ap.add_argument("--frames", action="store_true", help="print every frame of the first replay in the window")
    ap.add_argument("--published", action="store_true",
                    help="also compare the recorded estimates with the truth when they were published (latency)")
    args = ap.parse_args(argv)
    if args.seeds < 1:
        raise SystemExit("replay_truth: --seeds must be at least 1")
    from seetree_appliance.errors import SeeTreeError

    try:
        loaded = load(Path(args.recording), args.config)
        worsts = []
        for k in range(args.seeds):
            rows = frame_errors(args.recording, k, _loaded=loaded)
            if k == 0 and args.frames:
                for r in rows:
                    if args.from_s <= r.drive_time_s <= args.to_s:
                        print(f"  {r.drive_time_s:7.2f} s  {'converged' if r.converged else 'searching'}  "
                              f"{_describe(r)}")
            w = worst(rows, args.from_s, args.to_s)
            worsts.append(w)
            print(f"seeds +{k * SEED_STRIDE}: {len(rows)} frames; worst converged error "
                  + (_describe(w) if w else "none (not converged in the window)"), flush=True)
        if args.published:
            pub = [p for p in published_errors(loaded) if args.from_s <= p.drive_time_s <= args.to_s]
            if pub:
                w = max(pub, key=lambda p: p.error_m)
                lat = np.array([p.latency_s for p in pub])
                print(f"published: {len(pub)} converged estimates; worst {w.error_m:.3f} m at drive time "
                      f"{w.drive_time_s:.2f} s (along {w.along_m:+.2f} m, across {w.across_m:+.2f} m, latency "
                      f"{w.latency_s:.3f} s; {w.frame_error_m:.3f} m from its frame's truth); latency median "
                      f"{np.median(lat):.3f} s, p95 {np.percentile(lat, 95):.3f} s, max {lat.max():.3f} s")
            else:
                print("published: no converged estimate in the window")
    except SeeTreeError as exc:
        print(f"replay_truth: {exc}", file=sys.stderr)
        return 2
    errs = [w.error_m for w in worsts if w is not None]
    if errs:
        print(f"{len(errs)} replays converged in the window; worst error median {np.median(errs):.3f} m, "
              f"largest {max(errs):.3f} m; {sum(e > 0.5 for e in errs)} over 0.5 m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
