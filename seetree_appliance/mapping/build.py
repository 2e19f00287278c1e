"""`build_map`: an orchard map from one recorded drive (RGB-D frames, RTK GNSS, IMU heading).

    drive = read_drive("recordings/", config_path=None)      # pass 1: GNSS + IMU, checked
    result = build_map(drive, progress=bar.update)             # pass 2: frames -> trunks -> map
    save_map(result.map, "map.geojson")

Pass 1 reads the fixes and the orientation samples only, so a recording without RTK, without
an IMU or without a stated lever arm is refused before any frame is decoded. Pass 2 runs the
segmenter and the width pipeline on every `frame_stride`-th frame (in `workers` processes),
places each detection in the map frame from the camera pose at the frame's receipt time
(track.py), and fuses them into trunks (fuse.py), numbered by row (rows.py). The map frame is
the UTM zone of the first RTK fix (origin rounded to 1 m) unless a frame is given (an
existing map's, for `map update`).
"""

from __future__ import annotations

import collections
import math
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from seetree_appliance.errors import DataError
from seetree_appliance.mapping.fuse import Detections, FuseStats, Trunks, fuse_detections, review_reasons
from seetree_appliance.mapping.observe import FrameDetections, FrameInfo, PerceptionSpec, perceive_frames
from seetree_appliance.mapping.rows import assign_rows, row_direction, row_ids
from seetree_appliance.mapping.settings import MappingConfig, mapping_config
from seetree_appliance.mapping.track import DEFAULT_FIX_SD_M, Poses, SessionTrack
from seetree_appliance.orchard.frames import MapFrame
from seetree_appliance.orchard.model import KIND_POST, KIND_TREE, MapObject, OrchardMap

RTK_FIXED, RTK_FLOAT = 4, 5
FRAME_TOPIC = "/seetree/camera/frame"
CAMERA_SD_M = 0.01  # the camera's own position error at 0 m; grows by CAMERA_SD_PER_M per metre
CAMERA_SD_PER_M = 0.01


@dataclass
class _SessionLog:
    fix: dict[str, array] = field(default_factory=lambda: {k: array("d") for k in ("t", "lat", "lon", "sd")})
    imu: dict[str, array] = field(default_factory=lambda: {k: array("d") for k in ("t", "h", "i", "j", "k", "r")})


@dataclass
class Drive:
    """A recording after pass 1: its config, RTK fixes and IMU samples per session."""

    path: str
    config: MappingConfig
    metadata: dict[str, str]
    sessions: dict[str, _SessionLog]
    fix_qualities: dict[int, int]  # GGA quality -> fixes (all receivers' own "gnss" fixes)
    rtk_fixes: int
    imu_samples: int
    first_fix_lon_lat: tuple[float, float]


def _config_for(path: str, metadata: dict[str, str] | None, config_path: str | None) -> MappingConfig:
    from seetree_appliance import tomlschema

    if config_path:
        return mapping_config(tomlschema.read_toml_file(config_path, "cannot read it"), str(config_path))
    text = (metadata or {}).get("config_toml", "")
    if not text.strip():
        raise DataError(f"recording {path}: it holds no appliance config (no 'config_toml' in its metadata), so "
                        "the lever arms of the antenna and the camera are unknown. Pass the config the drive ran "
                        "with: --config FILE.")
    return mapping_config(text, f"{path} (the config recorded with the drive)")


def read_drive(path: str | Path, config_path: str | None = None) -> Drive:
    """Pass 1: the config and the motion data; DataError/ConfigError when mapping cannot work."""
    from seetree_appliance.runtime.recording_reader import read_recording, read_segment_metadata

    reader = read_recording(path, kinds=["gnss", "imu"])
    metadata = read_segment_metadata(reader.segments[0]) or {}
    cfg = _config_for(str(path), metadata, config_path)
    accepted = {RTK_FIXED, RTK_FLOAT} if cfg.settings.accept_rtk_float else {RTK_FIXED}
    sessions: dict[str, _SessionLog] = collections.defaultdict(_SessionLog)
    qualities: collections.Counter = collections.Counter()
    rtk = imu = 0
    first = None
    for rec in reader.records():
        v = rec.value
        log = sessions[rec.session]
        if rec.kind == "gnss":
            if getattr(v, "receiver", "gnss") != "gnss":
                continue  # a second receiver (a reference) has its own antenna: not this lever arm
            qualities[int(v.fix_quality)] += 1
            if v.fix_quality not in accepted or v.lat_deg is None or v.lon_deg is None:
                continue
            sds = [s for s in (v.lat_sd_m, v.lon_sd_m) if s is not None and math.isfinite(s) and s > 0]
            f = log.fix
            f["t"].append(v.receipt_s), f["lat"].append(v.lat_deg), f["lon"].append(v.lon_deg)
            f["sd"].append(float(np.mean(sds)) if sds else DEFAULT_FIX_SD_M)
            rtk += 1
            if first is None:
                first = (float(v.lon_deg), float(v.lat_deg))
        elif rec.kind == "imu":
            m = log.imu
            q = v.quaternion_ijkr
            m["t"].append(v.receipt_s), m["h"].append(v.heading_map_rad)
            for name, value in zip("ijkr", q):
                m[name].append(value)
            imu += 1
    where = f"recording {path}"
    if not qualities:
        raise DataError(f"{where}: it holds no GNSS fixes. Mapping places trunks from RTK GNSS positions: record "
                        "the drive with the receiver connected ([gnss] source) and an RTK correction stream.")
    if rtk == 0:
        seen = ", ".join(f"quality {q}: {n}" for q, n in sorted(qualities.items()))
        want = "4 (RTK fixed) or 5 (RTK float)" if cfg.settings.accept_rtk_float else \
            "4 (RTK fixed; [mapping] accept_rtk_float is off)"
        raise DataError(f"{where}: none of its {sum(qualities.values())} GNSS fixes is RTK ({seen}); mapping needs "
                        f"GGA quality {want}, centimetre positions. Check the NTRIP/RTCM corrections reach the "
                        "receiver (`seetree doctor`), wait for an RTK fix before driving, and record again.")
    if imu == 0:
        raise DataError(f"{where}: it holds no IMU orientation samples; mapping needs the heading to turn the "
                        "camera's view into map positions. Record with the IMU connected ([imu] source).")
    return Drive(str(path), cfg, metadata, dict(sessions), dict(qualities), rtk, imu, first)


def recorded_frame_count(path: str | Path) -> int | None:
    """Frames in a recording from its segments' MCAP summaries (None when a segment has none)."""
    from mcap.reader import make_reader

    from seetree_appliance.runtime.recording_reader import read_recording

    total = 0
    for seg in read_recording(path).segments:
        try:
            with open(seg, "rb") as fh:
                summary = make_reader(fh).get_summary()
        except Exception:  # noqa: BLE001 -- a cut segment has no summary: no total, no harm
            return None
        if summary is None or summary.statistics is None:
            return None
        ids = {cid for cid, ch in summary.channels.items() if ch.topic == FRAME_TOPIC}
        total += sum(n for cid, n in summary.statistics.channel_message_counts.items() if cid in ids)
    return total


@dataclass(frozen=True)
class BuildResult:
    map: OrchardMap
    trunks: Trunks
    detections: Detections
    camera_xy_m: np.ndarray  # (F, 2) camera poses of the frames used (for coverage)
    camera_yaw_rad: np.ndarray
    frame_info: FrameInfo | None
    report: dict[str, Any]
    reasons: list[list[str]]


def tracks_for(drive: Drive, frame: MapFrame) -> dict[str, SessionTrack]:
    cfg = drive.config
    out = {}
    for session, log in drive.sessions.items():
        f, m = log.fix, log.imu
        if len(f["t"]) < 2 or len(m["t"]) < 2:
            continue
        x, y = frame.to_xy(np.frombuffer(f["lon"]), np.frombuffer(f["lat"]))
        quat = np.column_stack([np.frombuffer(m[k]) for k in "ijkr"])
        out[session] = SessionTrack.build(session, np.frombuffer(f["t"]), np.column_stack([x, y]),
                                          np.frombuffer(f["sd"]), np.frombuffer(m["t"]), np.frombuffer(m["h"]),
                                          quat, cfg.settings, cfg.rig)
    return out


def scan_frames(drive: Drive, perceive: bool = True, workers: int = 1, model_path: str | None = None,
                providers: tuple[str, ...] | None = None,
                progress: Callable[[int], None] | None = None
                ) -> tuple[list[FrameDetections], FrameInfo | None, int, int]:
    """Pass 2: (detections per used frame, frame geometry, frames recorded, frames with a perception error)."""
    from seetree_appliance.mapping.observe import empty_detections
    from seetree_appliance.runtime.recording_reader import read_recording

    cfg = drive.config
    stride = cfg.settings.frame_stride
    info: list[FrameInfo] = []
    recorded = [0]

    def frames():
        for rec in read_recording(drive.path, kinds=["rgbd"]).records():
            recorded[0] += 1
            if (recorded[0] - 1) % stride:
                if progress:
                    progress(1)
                continue
            f = rec.value
            if not info:
                h, w = f.depth_mm.shape
                info.append(FrameInfo(int(w), int(h), float(f.fx_px), float(f.cx_px)))
            yield rec.session, f

    out: list[FrameDetections] = []
    errors = 0
    if not perceive:
        for session, f in frames():
            out.append(empty_detections(session, f))
            if progress:
                progress(1)
        return out, (info[0] if info else None), recorded[0], 0
    spec = PerceptionSpec(model_path or cfg.app.perception.model,
                          providers or tuple(p.strip() for p in cfg.app.perception.providers.split(",") if p.strip()),
                          cfg.settings.min_score, cfg.app.width_pipeline)
    _check_model(spec.model_path, cfg.source)
    for det in perceive_frames(frames(), spec, workers):
        errors += bool(det.error)
        out.append(det)
        if progress:
            progress(1)
    return out, (info[0] if info else None), recorded[0], errors


def _check_model(path: str, source: str) -> None:
    if not Path(path).is_file():
        raise DataError(f"segmentation model {path}: no such file (from [perception] model in {source}). Pass "
                        "--model models/trunks.onnx, or fix the config.")


def project(frames: list[FrameDetections], tracks: dict[str, SessionTrack], drive: Drive
            ) -> tuple[Detections, np.ndarray, np.ndarray, int]:
    """(detections in the map frame, camera xy and yaw of every frame with a pose, frames without a pose)."""
    cfg = drive.config
    by_session: dict[str, list[int]] = collections.defaultdict(list)
    for k, f in enumerate(frames):
        by_session[f.session].append(k)
    cam_xy = np.full((len(frames), 2), np.nan)
    cam_yaw = np.full(len(frames), np.nan)
    poses: dict[int, tuple[Poses, int]] = {}
    for session, ks in by_session.items():
        track = tracks.get(session)
        if track is None:
            continue
        p = track.poses(np.array([frames[k].receipt_s for k in ks]), cfg.settings, cfg.rig)
        for i, k in enumerate(ks):
            if p.ok[i]:
                poses[k] = (p, i)
                cam_xy[k], cam_yaw[k] = p.camera_xy_m[i], p.camera_yaw_rad[i]
    parts = []
    for k, f in enumerate(frames):
        if k not in poses or not len(f):
            continue
        p, i = poses[k]
        psi = p.camera_yaw_rad[i]
        c, s = math.cos(psi), math.sin(psi)
        cam = p.camera_xy_m[i]
        xy = np.column_stack([cam[0] + f.z_m * c + f.x_right_m * s, cam[1] + f.z_m * s - f.x_right_m * c])
        lever = np.hypot(*(xy - p.antenna_xy_m[i]).T)
        sd = np.sqrt(p.fix_sd_m[i] ** 2 + (p.heading_sd_rad * lever) ** 2
                     + (CAMERA_SD_M + CAMERA_SD_PER_M * f.z_m) ** 2)
        view = cam[None, :] - xy
        view /= np.maximum(np.hypot(*view.T), 1e-9)[:, None]
        parts.append(Detections(xy, sd, f.width_m, f.confidence, f.score, f.is_post,
                                np.full(len(f), k, np.int64), view))
    ok = np.isfinite(cam_yaw)
    return Detections.concat(parts), cam_xy[ok], cam_yaw[ok], int((~ok).sum())


def trunks_to_objects(trunks: Trunks, reasons: list[list[str]], rows: np.ndarray, ids: np.ndarray,
                      frame: MapFrame) -> list[MapObject]:
    lon, lat = frame.to_lonlat(trunks.xy_m[:, 0], trunks.xy_m[:, 1])
    lon, lat = np.atleast_1d(lon), np.atleast_1d(lat)
    objects = []
    for i in range(len(trunks)):
        objects.append(MapObject(int(ids[i]), KIND_POST if trunks.is_post[i] else KIND_TREE, int(rows[i]),
                                 float(lon[i]), float(lat[i]), round(float(trunks.width_m[i]), 5),
                                 extra=trunk_properties(trunks, i, reasons[i])))
    return objects


def trunk_properties(trunks: Trunks, i: int, reasons: list[str]) -> dict[str, Any]:
    """The per-trunk GeoJSON properties of a built map (docs/map-format.md)."""
    wsd = trunks.width_sd_m[i]
    props: dict[str, Any] = {"observations": int(trunks.observations[i]),
                             "position_sd_m": round(float(trunks.position_sd_m[i]), 4),
                             "width_sd_m": round(float(wsd), 4) if np.isfinite(wsd) else None,
                             "sides": int(trunks.sides[i]),
                             "post_votes": round(float(trunks.post_fraction[i]), 3),
                             "review": bool(reasons)}
    if reasons:
        props["review_reason"] = "; ".join(reasons)
    return props


def detect_trunks(drive: Drive, frame: MapFrame, *, workers: int = 1, model_path: str | None = None,
                  providers: tuple[str, ...] | None = None, progress: Callable[[int], None] | None = None):
    """Pass 2 and fusion: (trunks, detections, camera xy, camera yaw, frame info, report)."""
    tracks = tracks_for(drive, frame)
    frames, info, recorded, errors = scan_frames(drive, True, workers, model_path, providers, progress)
    where = f"recording {drive.path}"
    if recorded == 0:
        raise DataError(f"{where}: it holds no camera frames; the map is built from the RGB-D frames. Record the "
                        "drive with [recording] enabled (frame_stride 1-3 at mapping speed).")
    det, cam_xy, cam_yaw, no_pose = project(frames, tracks, drive)
    if len(cam_xy) == 0:
        raise DataError(f"{where}: none of its {len(frames)} frames has an RTK fix within "
                        f"{drive.config.settings.max_fix_gap_s:g} s before and after it (and IMU samples around "
                        "it), so none can be placed. Check the GNSS rate and the RTK fix during the drive.")
    trunks, stats = fuse_detections(det, drive.config.settings)
    s = drive.config.settings
    report = {"recording": drive.path, "config": drive.config.source, "frames_recorded": recorded,
              "frames_used": len(frames) - no_pose, "frames_without_pose": no_pose,
              "frames_with_errors": errors, "frame_stride": s.frame_stride, "detections": len(det),
              "rtk_fixes": drive.rtk_fixes, "fix_qualities": drive.fix_qualities, "imu_samples": drive.imu_samples,
              "heading_offset_deg": {k: _offset_summary(t) for k, t in tracks.items()},
              "fusion": vars(stats) if isinstance(stats, FuseStats) else stats}
    return trunks, det, cam_xy, cam_yaw, info, report


def _offset_summary(track: SessionTrack) -> dict[str, float]:
    off = np.degrees(track.offset_rad)
    return {"median": round(float(np.median(off)), 3), "min": round(float(off.min()), 3),
            "max": round(float(off.max()), 3), "heading_sd": round(math.degrees(track.heading_sd_rad), 3),
            "aligned_fixes": round(track.aligned_fraction, 3)}


def build_map(drive: Drive, *, name: str = "orchard", frame: MapFrame | None = None, workers: int = 1,
              model_path: str | None = None, providers: tuple[str, ...] | None = None,
              progress: Callable[[int], None] | None = None) -> BuildResult:
    if frame is None:
        frame = MapFrame.utm(*drive.first_fix_lon_lat)
    trunks, det, cam_xy, cam_yaw, info, report = detect_trunks(
        drive, frame, workers=workers, model_path=model_path, providers=providers, progress=progress)
    s = drive.config.settings
    if len(trunks) == 0:
        raise DataError(f"recording {drive.path}: no trunk was seen {s.min_observations} times or more in "
                        f"{report['frames_used']} frames ({report['detections']} detections). Check that the "
                        "camera faces the row, the model ([perception] model) and [mapping] min_score.")
    direction = row_direction(trunks.xy_m, fallback=_drive_direction(cam_yaw, drive.config.rig.camera_yaw_rad))
    rows, off = assign_rows(trunks.xy_m, direction, s.row_gap_m, s.first_row_number)
    ids = row_ids(trunks.xy_m, rows, direction)
    reasons = review_reasons(trunks, s, off, s.row_gap_m)
    objects = trunks_to_objects(trunks, reasons, rows, ids, frame)
    orchard_map = OrchardMap.from_objects(objects, name=name, frame=frame)
    report.update({"objects": len(objects), "trees": int((~trunks.is_post).sum()), "posts": int(trunks.is_post.sum()),
                   "rows": len(set(rows.tolist())), "review": int(sum(1 for r in reasons if r)),
                   "row_heading_deg": round(math.degrees(math.atan2(direction[1], direction[0])), 2)})
    return BuildResult(orchard_map, trunks, det, cam_xy, cam_yaw, info, report, reasons)


def _drive_direction(cam_yaw: np.ndarray, camera_yaw_rad: float) -> tuple[float, float]:
    """The mean driving direction (rows run along it) when there are too few trunks to tell."""
    if len(cam_yaw) == 0:
        return (1.0, 0.0)
    h = np.asarray(cam_yaw) - camera_yaw_rad
    z = np.mean(np.exp(2j * h))
    half = np.angle(z) / 2
    return (math.cos(half), math.sin(half))


def driven_past(orchard_map: OrchardMap, camera_xy_m: np.ndarray, camera_yaw_rad: np.ndarray,
                info: FrameInfo | None, config: MappingConfig) -> np.ndarray:
    """Which of the map's objects were in the camera's usable view often enough (coverage.py); the camera
    poses are in the map's frame."""
    from seetree_appliance.mapping.coverage import view_counts

    if info is None:
        return np.zeros(len(orchard_map), bool)
    wp = config.app.width_pipeline
    counts = view_counts(orchard_map.xy_m, orchard_map.width_m, camera_xy_m, camera_yaw_rad, info.width_px,
                         info.fx_px, info.cx_px, wp.depth_filter_max_depth_m, wp.edge_filter_edge_fraction)
    return counts >= config.settings.coverage_min_frames


def coverage_of_drive(drive: Drive, orchard_map: OrchardMap, progress: Callable[[int], None] | None = None
                      ) -> np.ndarray:
    """Which of the map's objects the drive drove past, per object (reads the frames, no perception)."""
    frames, info, _, _ = scan_frames(drive, perceive=False, progress=progress)
    _, cam_xy, cam_yaw, _ = project(frames, tracks_for(drive, orchard_map.frame), drive)
    return driven_past(orchard_map, cam_xy, cam_yaw, info, drive.config)
