"""`seetree replay RECORDING`: run the pipeline again on a recording and compare with its estimates.

A recording (runtime/recorder.py) holds, besides the raw GNSS, IMU and wheel samples, what
the filter loop consumed: the trunk observations of every frame it processed, the RGB-D
frames themselves (every `frame_stride`-th processed one), a `FilterEvent` for every
(re)initialisation, reset and odometry change with the new filter's seed, and the estimate
it published after each frame. Its segments' metadata carry the config the appliance ran
with and the SHA-256 of its map and model.

Replay builds the same filter loop (`FilterOwner`, with the recorded config) and steps it
frame by frame in log order:
- samples go into the loop's pending heap as they come; a frame's step applies those
  received up to the frame, as the live loop does (owner.py), so the step sees the same data;
- a frame whose image was recorded goes through the perception pipeline again, and its
  result is compared with the recorded observations; the other frames use the recorded
  observations (`observations="recorded"`: all frames do);
- the start policy and the lost detector are replaced by the recorded events (they read a
  checkpoint file and the display's commands, which are not in the sensor streams);
- each frame's replayed estimate is compared with the recorded one of the same frame.

The report says per session how many frames were replayed, how far the re-run perception
and the replayed estimates are from the recorded ones, and whether the recording was
reproduced: every estimate within `POSITION_TOL_M`, with the same convergence, row and tree.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from seetree_appliance.errors import DataError
from seetree_appliance.runtime.events import FilterEvent, TrunkObservations
from seetree_appliance.runtime.owner import FilterOwner, Supervision
from seetree_appliance.runtime.status import StatusHub
from seetree_appliance.sensors.thread import SampleQueue

logger = logging.getLogger("seetree.replay")

POSITION_TOL_M = 1e-3  # a replayed estimate this close to the recorded one is the same estimate
HEADING_TOL_RAD = 1e-4
PERCEPTION_TOL_M = 1e-4  # re-run perception: positions and widths this close are the same detections
SAMPLE_NAMES = {"imu": "imu", "odometry": "wheel", "gnss": "gnss"}  # recording kind -> owner sensor name
OBSERVATION_MODES = ("auto", "recorded")


class _ReplayOwner(FilterOwner):
    """The filter loop driven by the recording: the recorded events instead of the start policy
    and the lost detector; no thread, no checkpoint, no recording."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.before: dict[int, list[FilterEvent]] = {}
        self.after: dict[int, list[FilterEvent]] = {}

    def apply_event(self, ev: FilterEvent, obs: Any = None) -> None:
        if ev.kind == "reset":
            self.pf = None
            self._last_frame_s = None
        elif ev.kind == "odometry":
            self.set_configured_source(ev.source)
        elif ev.kind in ("pause", "resume"):
            self.set_paused(ev.kind == "pause")
        elif ev.kind == "params":
            import json

            self.param_overrides = {}
            self.set_params(json.loads(ev.reason))
        elif ev.kind == "initialize":
            self._initialize(ev.area, ev.reason, ev.n_particles or None, ev.is_global, ev.source or None,
                             phase=ev.phase, seed=ev.seed, frame=obs)
            self.started_from = ev.source
        else:
            raise DataError(f"filter event of kind {ev.kind!r} (frame {ev.frame_number}): this version does not "
                            f"know it")

    def schedule(self, ev: FilterEvent) -> None:
        """A recorded event: a command now (it came between frames), the others at their frame."""
        if ev.phase == "command":
            self.apply_event(ev)
        else:
            (self.before if ev.phase == "before_frame" else self.after).setdefault(ev.frame_number, []).append(ev)

    def _start(self, obs: Any) -> bool:
        events = self.before.pop(obs.frame_number, [])
        for ev in events:
            self.apply_event(ev, obs)
        return self.pf is not None

    def _after_update(self, pf, obs: Any, distance_m: float) -> None:
        for ev in self.after.pop(obs.frame_number, []):
            self.restarts += 1
            self.apply_event(ev, obs)


@dataclass
class SessionReplay:
    """What replaying one recorder session found."""

    session: str
    frames: int = 0  # frame steps replayed
    perception_rerun: int = 0  # of which through the perception pipeline again
    perception_same: int = 0  # of those, with the recorded detections (PERCEPTION_TOL_M)
    perception_max_diff_m: float = 0.0  # largest position or width difference of a detection
    estimates_compared: int = 0
    position_diff_max_m: float = 0.0
    position_diff_p95_m: float = 0.0
    heading_diff_max_rad: float = 0.0
    mismatches: int = 0  # frames whose estimate differs (position, heading, convergence, row or tree)
    first_mismatch: str = ""
    frames_without_estimate: int = 0  # recorded frames with no recorded estimate to compare (cut at the end)
    events: int = 0
    config_source: str = ""
    _diffs: list = field(default_factory=list, repr=False)

    @property
    def reproduced(self) -> bool:
        return self.frames > 0 and self.mismatches == 0 and self.estimates_compared > 0

    def as_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if not k.startswith("_")}
        for k in ("perception_max_diff_m", "position_diff_max_m", "position_diff_p95_m", "heading_diff_max_rad"):
            d[k] = float(f"{d[k]:.3g}")
        d["reproduced"] = self.reproduced
        return d


def _config_for(meta: dict[str, str], recording: Path, config_path: str | None):
    from seetree_appliance.config import load_config, loads_config

    if config_path is not None:
        return load_config(config_path), config_path
    text = meta.get("config_toml", "")
    if not text:
        raise DataError(f"recording {recording}: its segments carry no config (recorded by an older version "
                        f"or from a config that could not be read); pass --config with the config it ran with.")
    where = f"{recording} (the config recorded from {meta.get('config_path', '?')})"
    return loads_config(text, where), where


def _check_file(kind: str, path: str, recorded_sha: str, option: str) -> None:
    from seetree_appliance.runtime.app import file_sha256

    if not Path(path).is_file():
        raise DataError(f"{kind} {path} (from the recording's config) does not exist here; pass {option} with the "
                        f"{kind} the appliance ran with.")
    if recorded_sha and file_sha256(path) != recorded_sha:
        raise DataError(f"{kind} {path} is not the one the recording was made with (its SHA-256 differs); pass "
                        f"{option} with that {kind}, or --no-check to replay anyway.")


def _perception_diff(a: TrunkObservations, b: TrunkObservations) -> float:
    """Largest difference between two frames' detections (inf when their counts or classes differ)."""
    if a.xy_m.shape != b.xy_m.shape or not np.array_equal(a.is_post, b.is_post):
        return math.inf
    if a.xy_m.size == 0:
        return 0.0
    return float(max(np.abs(a.xy_m - b.xy_m).max(), np.abs(a.width_m - b.width_m).max()))


def _compare(got, want, rep: SessionReplay) -> None:
    rep.estimates_compared += 1
    problem = ""
    if (got.x_m is None) != (want.x_m is None):
        problem = "one has a position, the other none"
    elif got.x_m is not None:
        d = math.hypot(got.x_m - want.x_m, got.y_m - want.y_m)
        dh = abs((got.heading_rad - want.heading_rad + math.pi) % (2 * math.pi) - math.pi)
        rep._diffs.append(d)
        rep.position_diff_max_m = max(rep.position_diff_max_m, d)
        rep.heading_diff_max_rad = max(rep.heading_diff_max_rad, dh)
        if d > POSITION_TOL_M:
            problem = f"position {d:.3f} m apart"
        elif dh > HEADING_TOL_RAD:
            problem = f"heading {math.degrees(dh):.3f} deg apart"
        elif got.converged != want.converged:
            problem = f"converged {got.converged} vs recorded {want.converged}"
        elif got.converged and (got.row, got.tree_id) != (want.row, want.tree_id):
            problem = f"row {got.row} tree {got.tree_id} vs recorded row {want.row} tree {want.tree_id}"
    if problem:
        rep.mismatches += 1
        if not rep.first_mismatch:
            rep.first_mismatch = f"frame {want.frame_number}: {problem}"


def replay_recording(path: str | Path, *, session: str | None = None, config_path: str | None = None,
                     map_path: str | None = None, model_path: str | None = None, observations: str = "auto",
                     check_files: bool = True, progress: Callable[[int], None] | None = None) -> list[SessionReplay]:
    """Replay every session of the recording (or one); see the module docstring."""
    from seetree_appliance.runtime.recording_reader import read_recording, read_segment_metadata

    if observations not in OBSERVATION_MODES:
        raise DataError(f"observations must be one of {', '.join(OBSERVATION_MODES)} (got {observations!r})")
    path = Path(path)
    reader = read_recording(path, session=session)
    sessions = reader.sessions()
    if session is not None and session not in sessions:
        raise DataError(f"recording {path}: no session {session!r}; it has {', '.join(sessions) or 'none'}")
    out = []
    for name in ([session] if session is not None else sessions):
        meta = next((m for m in (read_segment_metadata(s) for s in reader.segments)
                     if m is not None and m.get("session") == name), {})
        out.append(_replay_session(path, name, meta, config_path, map_path, model_path, observations, check_files,
                                   progress))
    if not out:
        raise DataError(f"recording {path}: no readable session (every segment was cut before its metadata).")
    return out


def replay_owner(cfg, orchard_map, meta: dict[str, str]) -> _ReplayOwner:
    """The filter loop as the recorded config set it up: its odometry, GNSS supervision and
    bridging sources (the live loop's came from its sensor queues; here from the config)."""
    from seetree_appliance.runtime.app import FIRST_FIX_WAIT_S, filter_factory, gnss_supervision
    from seetree_appliance.runtime.owner import BRIDGE_NEEDS

    odometry = cfg.localization.odometry
    sensors = tuple(n for n, src in (("camera", cfg.camera.source), ("gnss", cfg.gnss.source),
                                     ("imu", cfg.imu.source), ("wheel", cfg.wheel.source)) if src != "none")
    assembled_s = float(meta.get("assembled_monotonic_s", "nan"))
    health, selector = gnss_supervision(orchard_map, cfg, sensors, odometry,
                                        assembled_s if math.isfinite(assembled_s) else -math.inf)
    sup = Supervision(cfg.startup, None, None, health, selector, gnss_enabled="gnss" in sensors,
                      first_fix_wait_s=FIRST_FIX_WAIT_S)
    owner = _ReplayOwner(orchard_map, filter_factory(orchard_map, cfg), odometry, StatusHub(), SampleQueue(1), {},
                         lambda: {}, sup, required_sensors=())
    owner.bridge_sources = tuple(src for src, needs in BRIDGE_NEEDS.items() if all(n in sensors for n in needs))
    return owner


def _replay_session(path: Path, name: str, meta: dict[str, str], config_path, map_path, model_path,
                    observations: str, check_files: bool, progress) -> SessionReplay:
    from seetree_appliance.orchard.importers import load_any
    from seetree_appliance.runtime.recording_reader import read_recording

    cfg, where = _config_for(meta, path, config_path)
    map_file = map_path or cfg.map.path
    if check_files and map_path is None:
        _check_file("map", map_file, meta.get("map_sha256", ""), "--map")
    orchard_map = load_any(map_file)
    owner = replay_owner(cfg, orchard_map, meta)
    worker = None
    if observations == "auto":
        worker = _perception_worker(cfg, meta, model_path, check_files)
    rep = SessionReplay(name, config_source=where)
    frames: dict[int, Any] = {}
    statuses: dict[int, Any] = {}
    for rec in read_recording(path, session=name).records():
        kind, v = rec.kind, rec.value
        if kind in SAMPLE_NAMES:
            owner.add_sample(SAMPLE_NAMES[kind], v)
        elif kind == "rgbd":
            frames[v.frame_number] = v
        elif kind == "status":
            if v.frame_number is not None:
                statuses[v.frame_number] = v
        elif kind == "filter":
            rep.events += 1
            owner.schedule(v)
        elif kind == "trunks":
            obs = v
            frame = frames.pop(v.frame_number, None)
            for k in [k for k in frames if k < v.frame_number]:  # frames perception failed on
                del frames[k]
            if frame is not None and worker is not None:
                again = worker.process(frame)
                # VO needs every processed frame; with a frame stride the recorded VO step stands.
                again = replace(again, vo_forward_m=obs.vo_forward_m, perception_ms=obs.perception_ms)
                rep.perception_rerun += 1
                d = _perception_diff(again, obs)
                rep.perception_max_diff_m = max(rep.perception_max_diff_m, d)
                if d <= PERCEPTION_TOL_M:
                    rep.perception_same += 1
                obs = again
            status = owner._on_frame(obs)
            rep.frames += 1
            want = statuses.pop(v.frame_number, None)
            if want is None:
                rep.frames_without_estimate += 1
            else:
                _compare(status, want, rep)
            if progress is not None:
                progress(1)
    if rep._diffs:
        rep.position_diff_p95_m = float(np.percentile(rep._diffs, 95))
    if rep.frames == 0:
        rep.first_mismatch = ("no trunk observations in this session (a recording from before format 2, or one "
                              "that stopped before the first frame)")
    return rep


def _perception_worker(cfg, meta: dict[str, str], model_path: str | None, check_files: bool):
    from seetree_appliance.perception import Segmenter, SegmenterConfig
    from seetree_appliance.runtime.perception_worker import CameraMount, PerceptionWorker

    model = model_path or cfg.perception.model
    if check_files and model_path is None:
        _check_file("model", model, meta.get("model_sha256", ""), "--model")
    p = cfg.perception
    providers = tuple(s.strip() for s in p.providers.split(",") if s.strip())
    segmenter = Segmenter(model, SegmenterConfig(providers=providers, source=model))
    mount = CameraMount(cfg.camera.lever_arm_x_m, cfg.camera.lever_arm_y_m, math.radians(cfg.camera.yaw_deg))
    return PerceptionWorker(SampleQueue(1), SampleQueue(1), mount, segmenter, visual_odometry=None,
                            width_settings=cfg.width_pipeline)
