"""Width-pipeline analysis over a dataset in the original's layout (reference §2.5).

    <dataset>/rgb/<name>.png, <dataset>/depth/<name>.png (16-bit, mm), <dataset>/data/<name>.json

Ground truth, two layouts:

- **The original's** (real datasets): `ground_truth_width` (m) and `x_position_in_image` (px),
  one trunk per image, or lists of them (one entry per trunk), optionally with
  `ground_truth_depth_m` so that only trunks closer than `max_gt_depth_m` count towards recall.
  Read unchanged; every trunk in it is a "tree".
- **The simulator's export** (`seetree sim dataset`): when the JSON has an `instances` list,
  every instance in it is ground truth (class "tree" or "post", `width_m`, `x_position_px`,
  `depth_m`, `instance_id`), not only the one target trunk of the scalar fields. With the
  16-bit instance mask `masks/<name>.png` beside it, each instance is classified:
    - *near*: `depth_m` < `max_gt_depth_m` (2 m, the pipeline's depth filter);
    - *inside the frame*: near, and its silhouette touches neither the left nor the right
      image column (a trunk cut by the border has no measurable width);
    - *measurable* (counted for the headline recall): inside the frame, and at most
      `max_fraction_in_edge` of its silhouette's pixels lie in the two edge zones
      (`edge_fraction` of the width each), i.e. the pipeline's own edge filter (step 7, which
      drops any detection cut by the border, as the original did) would keep the true mask.
  Without the mask file, every near instance counts. The headline recall, width and x errors
  are over measurable trees; `recall_inside_frame` and `recall_all_near` (trees) and the
  posts' figures are reported beside them, so nothing is hidden.

Matching is the original's: each ground-truth trunk takes the kept detection with the nearest
image x, and the match is void beyond `max_match_dx_px`.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seetree_appliance.errors import DataError
from seetree_appliance.perception.images import read_depth, read_rgb
from seetree_appliance.perception.width.params import EdgeFilterParams

MAX_MATCH_DX_PX = 50.0
MAX_GT_DEPTH_M = 2.0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


TREE, POST = "tree", "post"


@dataclass(frozen=True)
class GroundTruth:
    widths_m: tuple[float, ...]
    x_px: tuple[float, ...]
    depths_m: tuple[float | None, ...]
    classes: tuple[str, ...] = ()          # "tree" / "post" per entry; () = all trees (original's layout)
    instance_ids: tuple[int, ...] = ()     # ids in masks/<name>.png (simulator's `instances` only)

    def class_of(self, k: int) -> str:
        return self.classes[k] if self.classes else TREE


@dataclass(frozen=True)
class ImageResult:
    name: str
    ms: float
    estimated_widths_m: tuple[float, ...]
    estimated_x_px: tuple[float, ...]
    classes: tuple[str, ...]
    gt_widths_m: tuple[float, ...]
    gt_x_px: tuple[float, ...]
    counted: tuple[bool, ...]               # counted for recall: near (and measurable, see the module doc)
    matched_width_m: tuple[float | None, ...]  # per ground-truth trunk
    matched_x_px: tuple[float | None, ...]
    gt_classes: tuple[str, ...] = ()        # per ground-truth entry; () = all trees
    near: tuple[bool, ...] = ()             # closer than the recall depth; () = same as counted
    inside_frame: tuple[bool, ...] = ()     # near and not cut by the left/right border; () = same as counted

    def class_of(self, k: int) -> str:
        return self.gt_classes[k] if self.gt_classes else TREE


def _as_tuple(value, field: str, path: Path) -> tuple:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return (float(value),)
    if isinstance(value, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return tuple(float(v) for v in value)
    raise DataError(f"ground truth {path}: field {field!r} must be a number or a list of numbers, got "
                    f"{type(value).__name__}.")


def read_ground_truth(path: Path) -> GroundTruth:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"ground truth {path}: not readable JSON ({exc}). Re-export or fix the file.") from None
    if not isinstance(data, dict):
        raise DataError(f"ground truth {path}: expected a JSON object with ground_truth_width and "
                        "x_position_in_image.")
    if isinstance(data.get("instances"), list):
        return _instances_ground_truth(data["instances"], path)
    for field in ("ground_truth_width", "x_position_in_image"):
        if field not in data:
            raise DataError(f"ground truth {path}: missing field {field!r} (the original's layout, reference §2.5).")
    widths = _as_tuple(data["ground_truth_width"], "ground_truth_width", path)
    xs = _as_tuple(data["x_position_in_image"], "x_position_in_image", path)
    if len(widths) != len(xs):
        raise DataError(f"ground truth {path}: {len(widths)} widths but {len(xs)} x positions; they must pair up.")
    depths: tuple = (None,) * len(widths)
    if "ground_truth_depth_m" in data:
        depths = _as_tuple(data["ground_truth_depth_m"], "ground_truth_depth_m", path)
        if len(depths) != len(widths):
            raise DataError(f"ground truth {path}: {len(depths)} depths for {len(widths)} trunks.")
    return GroundTruth(widths, xs, depths)


def _instances_ground_truth(instances: list, path: Path) -> GroundTruth:
    """The simulator's `instances` list: every tree and post in the frame."""
    widths, xs, depths, classes, ids = [], [], [], [], []
    for k, inst in enumerate(instances):
        try:
            cls = str(inst["class"])
            widths.append(float(inst["width_m"]))
            xs.append(float(inst["x_position_px"]))
            depths.append(float(inst["depth_m"]))
            ids.append(int(inst["instance_id"]))
        except (KeyError, TypeError, ValueError):
            raise DataError(f"ground truth {path}: instances[{k}] needs class, width_m, x_position_px, depth_m and "
                            "instance_id (the simulator's export); re-export the data set.") from None
        if cls not in (TREE, POST):
            raise DataError(f"ground truth {path}: instances[{k}] has class {cls!r}; expected {TREE!r} or {POST!r}.")
        classes.append(cls)
    return GroundTruth(tuple(widths), tuple(xs), tuple(depths), tuple(classes), tuple(ids))


def silhouette_flags(mask_ids: np.ndarray, instance_ids: Iterable[int],
                     edge: EdgeFilterParams | None = None) -> tuple[tuple[bool, ...], tuple[bool, ...]]:
    """Per instance id: (inside the frame, measurable) from the 16-bit instance mask.

    Inside the frame: no pixel of the silhouette in the first or last image column.
    Measurable: inside the frame, and at most `max_fraction_in_edge` of its pixels in the edge
    zones (the columns [0, zone) and [W - zone, W), zone = int(edge_fraction * W)), the rule
    of the pipeline's edge filter (step 7) applied to the true silhouette.
    """
    edge = edge or EdgeFilterParams()
    w = mask_ids.shape[1]
    zone = int(edge.edge_fraction * w)
    ids = np.asarray(list(instance_ids), dtype=np.int64)
    if ids.size == 0:
        return (), ()
    top = int(max(ids.max(), mask_ids.max())) + 1
    total = np.bincount(mask_ids.ravel(), minlength=top)
    in_zones = np.bincount(mask_ids[:, :zone].ravel(), minlength=top) + \
        np.bincount(mask_ids[:, w - zone:].ravel(), minlength=top) if zone else np.zeros(top, np.int64)
    on_border = np.zeros(top, bool)
    on_border[mask_ids[:, 0]] = True
    on_border[mask_ids[:, -1]] = True
    inside, measurable = [], []
    for i in ids:
        ok = total[i] > 0 and not on_border[i]
        inside.append(bool(ok))
        measurable.append(bool(ok and in_zones[i] <= edge.max_fraction_in_edge * total[i]))
    return tuple(inside), tuple(measurable)


def read_instance_mask(path: Path) -> np.ndarray | None:
    """masks/<name>.png as a 16-bit instance-id image, or None when it is not there."""
    if not path.is_file():
        return None
    import cv2

    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None or mask.ndim != 2:
        raise DataError(f"instance mask {path}: not a single-channel 16-bit PNG; re-export the data set.")
    return mask


def dataset_images(dataset: Path) -> list[tuple[str, Path, Path, Path]]:
    """(name, rgb, depth, json) of every image that has all three files, sorted by name."""
    for sub in ("rgb", "depth", "data"):
        if not (dataset / sub).is_dir():
            raise DataError(f"dataset {dataset}: no {sub}/ folder. The layout is rgb/, depth/ and data/ "
                            "(reference §2.5; `seetree sim dataset` writes it).")
    out = []
    for rgb in sorted(p for p in (dataset / "rgb").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        depth = dataset / "depth" / (rgb.stem + ".png")
        gt = dataset / "data" / (rgb.stem + ".json")
        if depth.is_file() and gt.is_file():
            out.append((rgb.stem, rgb, depth, gt))
    if not out:
        raise DataError(f"dataset {dataset}: no image has all of rgb/<name>, depth/<name>.png and data/<name>.json.")
    return out


def match(gt: GroundTruth, est_x_px: Iterable[float], est_w_m: Iterable[float],
          max_dx_px: float = MAX_MATCH_DX_PX) -> tuple[list[float | None], list[float | None]]:
    """Per ground-truth trunk: the width and x of the detection nearest in image x, or None."""
    ex, ew = np.asarray(list(est_x_px), float), np.asarray(list(est_w_m), float)
    widths, xs = [], []
    for x in gt.x_px:
        if len(ex) == 0:
            widths.append(None)
            xs.append(None)
            continue
        k = int(np.argmin(np.abs(ex - x)))
        ok = abs(ex[k] - x) <= max_dx_px
        widths.append(float(ew[k]) if ok else None)
        xs.append(float(ex[k]) if ok else None)
    return widths, xs


def analyse(dataset: Path, run_frame: Callable[[np.ndarray, np.ndarray, str], object],
            max_gt_depth_m: float = MAX_GT_DEPTH_M, every_nth: int = 1,
            progress: Callable[[int], None] | None = None,
            edge: EdgeFilterParams | None = None) -> list[ImageResult]:
    """Run `run_frame(rgb, depth, source) -> FrameResult` over the dataset's images.
    `edge`: the edge-filter settings whose rule decides which instances are measurable."""
    results = []
    for i, (name, rgb_path, depth_path, gt_path) in enumerate(dataset_images(dataset)):
        if i % every_nth:
            continue
        gt = read_ground_truth(gt_path)
        rgb = read_rgb(rgb_path)
        depth = read_depth(depth_path, expect_hw=rgb.shape[:2])
        t0 = time.perf_counter()
        frame = run_frame(rgb, depth, str(rgb_path))
        ms = (time.perf_counter() - t0) * 1e3
        trunks = frame.trunks
        mw, mx = match(gt, [t.x_px for t in trunks], [t.width_m for t in trunks])
        near = tuple(d is None or d < max_gt_depth_m for d in gt.depths_m)
        inside = counted = near
        if gt.instance_ids:
            mask = read_instance_mask(dataset / "masks" / f"{name}.png")
            if mask is not None:
                in_frame, measurable = silhouette_flags(mask, gt.instance_ids, edge)
                inside = tuple(n and f for n, f in zip(near, in_frame))
                counted = tuple(n and m for n, m in zip(near, measurable))
        results.append(ImageResult(name, ms, tuple(t.width_m for t in trunks), tuple(t.x_px for t in trunks),
                                   tuple(t.class_name for t in trunks), gt.widths_m, gt.x_px, counted,
                                   tuple(mw), tuple(mx), gt.classes, near, inside))
        if progress:
            progress(1)
    return results


def _figures(results: list[ImageResult], flags: str, cls: str) -> tuple[int, int, list[float], list[float]]:
    """(counted, matched, width errors mm, x errors px) over entries of class `cls` whose flag is set."""
    counted = [(r, k) for r in results for k, c in enumerate(getattr(r, flags) or r.counted)
               if c and r.class_of(k) == cls]
    matched = [(r, k) for r, k in counted if r.matched_width_m[k] is not None]
    width_err_mm = [abs(r.matched_width_m[k] - r.gt_widths_m[k]) * 1e3 for r, k in matched]
    x_err_px = [abs(r.matched_x_px[k] - r.gt_x_px[k]) for r, k in matched]
    return len(counted), len(matched), width_err_mm, x_err_px


def summarize(results: list[ImageResult]) -> dict:
    """The issue's summary: images, recall, mean width error (mm), mean x error (px), median ms.

    The headline figures are over the counted trees (see the module doc). Where the ground
    truth has classes (the simulator's `instances`), the recall over all near trees and over
    those inside the frame, and the posts' figures, are added."""
    nan = float("nan")
    n_counted, n_matched, width_err_mm, x_err_px = _figures(results, "counted", TREE)
    summary = {
        "images": len(results),
        "ground_truth_trunks": n_counted,
        "matched": n_matched,
        "recall": n_matched / n_counted if n_counted else nan,
        "mean_width_error_mm": float(np.mean(width_err_mm)) if width_err_mm else nan,
        "mean_x_error_px": float(np.mean(x_err_px)) if x_err_px else nan,
        "ms_per_image_median": float(np.median([r.ms for r in results])) if results else nan,
    }
    if any(r.gt_classes for r in results):
        summary["counted_trunks_rule"] = ("trees closer than the recall depth whose true silhouette does not touch "
                                          "the left/right border and would pass the edge filter")
        for key, flags in (("inside_frame", "inside_frame"), ("all_near", "near")):
            n, m, w, x = _figures(results, flags, TREE)
            summary[f"ground_truth_trunks_{key}"] = n
            summary[f"matched_{key}"] = m
            summary[f"recall_{key}"] = m / n if n else nan
            summary[f"mean_width_error_mm_{key}"] = float(np.mean(w)) if w else nan
        n, m, w, x = _figures(results, "counted", POST)
        summary.update(ground_truth_posts=n, matched_posts=m, recall_posts=m / n if n else nan,
                       mean_width_error_mm_posts=float(np.mean(w)) if w else nan,
                       mean_x_error_px_posts=float(np.mean(x)) if x else nan)
    return summary


def _fmt_list(values) -> str:
    return ";".join("" if v is None else (f"{v:.5f}" if isinstance(v, float) else str(v)) for v in values)


def write_csv(results: list[ImageResult], path: Path) -> None:
    """Per-image CSV with the original's main columns (reference §2.5), via a temporary file."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image", "run_time", "estimated_widths", "x_positions_in_image", "classes", "matched_width",
                    "matched_x_position", "ground_truth_width", "gt_x_position_in_image", "counted_for_recall",
                    "gt_classes"])
        for r in results:
            w.writerow([r.name, f"{r.ms / 1e3:.5f}", _fmt_list(r.estimated_widths_m), _fmt_list(r.estimated_x_px),
                        ";".join(r.classes), _fmt_list(r.matched_width_m), _fmt_list(r.matched_x_px),
                        _fmt_list(r.gt_widths_m), _fmt_list(r.gt_x_px), ";".join(str(int(c)) for c in r.counted),
                        ";".join(r.gt_classes)])
    os.replace(tmp, path)


def finite_or_none(summary: dict) -> dict:
    """NaN is not JSON: write null instead."""
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in summary.items()}
