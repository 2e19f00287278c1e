"""`update_map`: an existing map re-estimated from a later drive; what is missing, new and changed.

The drive's trunks are fused as for a new map (build.detect_trunks), in the old map's frame,
and paired one to one with the old map's objects within [mapping] match_radius_m. Then, per
old object:

- **seen** (paired): its width becomes the drive's (trunks grow; posts are re-measured the
  same way); its position becomes the inverse-variance mean of the old one (its
  `position_sd_m` / sqrt(`observations`) when the map has them, else `OLD_POSITION_SD_M`) and
  the new one, unless the two are more than `position_change_m` apart: then the new position
  is taken and the object is reported as **moved**. A width change above `width_change_m` is
  reported as **changed**. Its id, row, kind, ground truth and other properties are kept; its
  observation properties are the new drive's, plus `width_change_m` and `updated` (the drive's
  date). A kind the new detections contradict is kept and flagged for review.
- **missing**: driven past (coverage.py) but not seen. It stays in the map, flagged
  `missing: true` and for review (removed with `drop_missing`): a tree hidden by leaves on
  one drive is not gone.
- **untouched**: not driven past. It is written back exactly as it was.

Trunks paired with no old object are **new**: added to the nearest row (by the old rows'
axes) with the next free id of that row, and flagged `new: true`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

from seetree_appliance.mapping.build import Drive, detect_trunks, trunk_properties
from seetree_appliance.mapping.compare import match_one_to_one
from seetree_appliance.mapping.coverage import view_counts
from seetree_appliance.mapping.fuse import review_reasons
from seetree_appliance.orchard.model import KIND_POST, KIND_TREE, MapObject, OrchardMap

OLD_POSITION_SD_M = 0.05  # an old position of unknown quality (a survey, a map from another tool)
STATUSES = ("changed", "moved", "missing", "new")


@dataclass(frozen=True)
class UpdateResult:
    map: OrchardMap
    changes: list[dict[str, Any]]  # one entry per reported object (status in STATUSES)
    counts: dict[str, int]
    report: dict[str, Any]


def _old_position_sd(obj: MapObject) -> float:
    sd, n = obj.extra.get("position_sd_m"), obj.extra.get("observations")
    if isinstance(sd, (int, float)) and isinstance(n, int) and n > 0 and sd > 0:
        return max(float(sd) / math.sqrt(n), 0.005)
    return OLD_POSITION_SD_M


def drive_date(drive: Drive) -> str:
    start = drive.metadata.get("start_utc", "")
    return f"{start[0:4]}-{start[4:6]}-{start[6:8]}" if len(start) >= 8 and start[:8].isdigit() else "unknown date"


def update_map(old: OrchardMap, drive: Drive, *, drop_missing: bool = False, workers: int = 1,
               model_path: str | None = None, providers: tuple[str, ...] | None = None,
               progress: Callable[[int], None] | None = None) -> UpdateResult:
    s = drive.config.settings
    trunks, det, cam_xy, cam_yaw, info, report = detect_trunks(
        drive, old.frame, workers=workers, model_path=model_path, providers=providers, progress=progress)
    date = drive_date(drive)
    wp = drive.config.app.width_pipeline
    in_view = view_counts(old.xy_m, old.width_m, cam_xy, cam_yaw, info.width_px, info.fx_px, info.cx_px,
                          wp.depth_filter_max_depth_m, wp.edge_filter_edge_fraction) if info is not None \
        else np.zeros(len(old), np.int64)
    covered = in_view >= s.coverage_min_frames
    match, dist = match_one_to_one(old.xy_m, trunks.xy_m, s.match_radius_m)
    reasons = review_reasons(trunks, s)
    objects: list[MapObject] = []
    changes: list[dict[str, Any]] = []
    counts = dict.fromkeys(("seen", "unchanged", "changed", "moved", "missing", "new", "untouched",
                            "driven_past", "removed"), 0)
    counts["driven_past"] = int(covered.sum())
    lon_new, lat_new = (np.atleast_1d(a) for a in old.frame.to_lonlat(trunks.xy_m[:, 0], trunks.xy_m[:, 1])) \
        if len(trunks) else (np.zeros(0), np.zeros(0))
    offsets = []
    growth: dict[str, list[float]] = {KIND_TREE: [], KIND_POST: []}  # width changes of the objects seen
    for i, obj in enumerate(old.objects):
        j = int(match[i])
        if j < 0:
            if not covered[i]:
                counts["untouched"] += 1
                objects.append(obj)
                continue
            counts["missing"] += 1
            changes.append(_entry("missing", obj, in_view=int(in_view[i])))
            if drop_missing:
                counts["removed"] += 1
                continue
            extra = {**obj.extra, "missing": True, "review": True,
                     "review_reason": f"not seen on the drive of {date} ({int(in_view[i])} frames in view)"}
            objects.append(replace(obj, extra=extra))
            continue
        counts["seen"] += 1
        new_xy = trunks.xy_m[j]
        offsets.append(new_xy - old.xy_m[i])
        shift = float(dist[i])
        moved = shift > s.position_change_m
        if moved:
            xy = new_xy
        else:
            w_old = 1.0 / _old_position_sd(obj) ** 2
            w_new = 1.0 / max(float(trunks.position_se_m[j]), 0.003) ** 2
            xy = (w_old * old.xy_m[i] + w_new * new_xy) / (w_old + w_new)
        lon, lat = (float(np.atleast_1d(a)[0]) for a in old.frame.to_lonlat(xy[0], xy[1]))
        width = round(float(trunks.width_m[j]), 5)
        dw = width - obj.width_m
        growth.setdefault(obj.kind, []).append(dw)
        why = list(reasons[j])
        votes = trunks.post_fraction[j]
        new_kind = KIND_POST if votes >= 0.8 else KIND_TREE if votes <= 0.2 else None
        if new_kind is not None and new_kind != obj.kind:
            why.append(f"mapped as a {obj.kind}, {100 * trunks.post_fraction[j]:.0f}% of the new detections say post")
        extra = {k: v for k, v in obj.extra.items() if k not in ("missing", "new", "review_reason")}
        extra.update(trunk_properties(trunks, j, why))
        extra.update(width_change_m=round(dw, 5), updated=date)
        objects.append(replace(obj, lon_deg=lon, lat_deg=lat, width_m=width, extra=extra))
        status = "moved" if moved else "changed" if abs(dw) > s.width_change_m else None
        if status is None:
            counts["unchanged"] += 1
        else:
            counts[status] += 1
            changes.append(_entry(status, obj, width, shift, int(trunks.observations[j])))
    objects += _new_objects(old, trunks, match, reasons, lon_new, lat_new, date, changes, counts)
    updated = OrchardMap.from_objects(objects, name=old.name, frame=old.frame)
    off = np.array(offsets) if offsets else np.zeros((0, 2))
    by_kind = {f"{status}_{kind}s": sum(1 for e in changes if e["status"] == status and e["kind"] == kind)
               for status in STATUSES for kind in (KIND_TREE, KIND_POST)}
    report.update({"date": date, "counts": counts, "by_kind": by_kind,
                   "median_width_change_m": {kind: (round(float(np.median(v)), 5) if v else None)
                                             for kind, v in growth.items()},
                   "median_offset_m": [round(float(v), 4) for v in np.median(off, axis=0)] if len(off) else None})
    return UpdateResult(updated, changes, counts, report)


def _entry(status: str, obj: MapObject, new_width: float | None = None, shift: float | None = None,
           observations: int | None = None, in_view: int | None = None) -> dict[str, Any]:
    return {"status": status, "id": obj.id, "row": obj.row, "kind": obj.kind, "old_width_m": obj.width_m,
            "new_width_m": new_width,
            "width_change_m": None if new_width is None else round(new_width - obj.width_m, 5),
            "shift_m": None if shift is None else round(shift, 4), "observations": observations,
            "frames_in_view": in_view}


def _new_objects(old: OrchardMap, trunks, match, reasons, lon, lat, date, changes, counts) -> list[MapObject]:
    paired = np.zeros(len(trunks), bool)
    paired[match[match >= 0]] = True
    axes = old.row_axes
    numbers = list(old.row_numbers)
    used_ids = set(int(i) for i in old.ids)
    spacing = _row_spacing(old)
    out = []
    for j in np.flatnonzero(~paired):
        xy = trunks.xy_m[j][None, :]
        across = {r: abs(float(axes[r].across_m(xy)[0])) for r in numbers}
        row = min(across, key=across.get) if across else 0
        why = list(reasons[j]) + ["new since the last map"]
        if across and across[row] > 0.5 * spacing:
            row = max(numbers) + 1 if numbers else 0
            why.append("not on any mapped row")
        in_row = [i for i in used_ids if i // 1000 == row]
        new_id = max(in_row) + 1 if in_row else row * 1000 + 1
        while new_id in used_ids:
            new_id += 1
        used_ids.add(new_id)
        extra = trunk_properties(trunks, int(j), why)
        extra.update(new=True, updated=date)
        obj = MapObject(new_id, KIND_POST if trunks.is_post[j] else KIND_TREE, int(row), float(lon[j]), float(lat[j]),
                        round(float(trunks.width_m[j]), 5), extra=extra)
        out.append(obj)
        counts["new"] += 1
        changes.append(_entry("new", obj, obj.width_m, None, int(trunks.observations[j])) | {"old_width_m": None,
                                                                                           "width_change_m": None})
    return out


def _row_spacing(m: OrchardMap) -> float:
    from seetree_appliance.orchard.validate import row_geometry

    spacing = row_geometry(m)["row_spacing_m"] if len(m.row_numbers) >= 2 else None
    return float(spacing) if spacing else 3.0


def format_update(result: UpdateResult, old_path: str, recording: str) -> str:
    """The readable report: counts, then one line per changed, moved, missing or new object."""
    c = result.counts
    lines = [f"update of {old_path} from {recording} (drive of {result.report['date']})",
             f"  driven past {c['driven_past']} mapped objects; seen {c['seen']}: {c['unchanged']} unchanged, "
             f"{c['changed']} width changed, {c['moved']} moved",
             f"  missing {c['missing']}" + (f" (removed {c['removed']})" if c["removed"] else " (kept, flagged)")
             + f"; new {c['new']}; untouched (not driven past) {c['untouched']}"]
    k = result.report["by_kind"]
    lines.append(f"  by kind: width changed {k['changed_trees']} trees, {k['changed_posts']} posts; moved "
                 f"{k['moved_trees']} trees, {k['moved_posts']} posts; missing {k['missing_trees']} trees, "
                 f"{k['missing_posts']} posts; new {k['new_trees']} trees, {k['new_posts']} posts")
    g = result.report["median_width_change_m"]
    if any(v is not None for v in g.values()):
        lines.append("  median width change of the objects seen: " + ", ".join(
            f"{kind}s {1000 * v:+.1f} mm" for kind, v in g.items() if v is not None))
    off = result.report.get("median_offset_m")
    if off is not None:
        lines.append(f"  median offset of the seen objects: {100 * off[0]:+.1f} cm east, {100 * off[1]:+.1f} cm north")
    if not result.changes:
        return "\n".join(lines)

    def num(v, scale: float, fmt: str) -> str:
        return "-" if v is None else format(scale * v, fmt)

    lines += ["", f"{'status':<8} {'id':>8} {'row':>5} {'kind':<5} {'old mm':>7} {'new mm':>7} {'change mm':>9} "
                  f"{'shift cm':>8} {'obs':>4}"]
    order = {s: k for k, s in enumerate(STATUSES)}
    for e in sorted(result.changes, key=lambda e: (order[e["status"]], e["row"], e["id"])):
        lines.append(f"{e['status']:<8} {e['id']:>8} {e['row']:>5} {e['kind']:<5} "
                     f"{num(e['old_width_m'], 1e3, '.1f'):>7} "
                     f"{num(e['new_width_m'], 1e3, '.1f'):>7} {num(e['width_change_m'], 1e3, '+.1f'):>9} "
                     f"{num(e['shift_m'], 1e2, '.1f'):>8} {num(e['observations'], 1, 'd'):>4}")
    return "\n".join(lines)
