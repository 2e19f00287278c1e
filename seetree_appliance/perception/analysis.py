"""Width-pipeline analysis over a dataset in the original's layout (reference §2.5).

    <dataset>/rgb/<name>.png, <dataset>/depth/<name>.png (16-bit, mm), <dataset>/data/<name>.json

Each ground-truth JSON holds `ground_truth_width` (m) and `x_position_in_image` (px): one trunk
per image in the original's real datasets, or lists of them (one entry per trunk) in the
simulator's export, optionally with `ground_truth_depth_m` so that only trunks closer than
`max_gt_depth_m` count towards recall. Matching is the original's: each ground-truth trunk takes
the kept detection with the nearest image x, and the match is void beyond `max_match_dx_px`.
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

MAX_MATCH_DX_PX = 50.0
MAX_GT_DEPTH_M = 2.0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True)
class GroundTruth:
    widths_m: tuple[float, ...]
    x_px: tuple[float, ...]
    depths_m: tuple[float | None, ...]


@dataclass(frozen=True)
class ImageResult:
    name: str
    ms: float
    estimated_widths_m: tuple[float, ...]
    estimated_x_px: tuple[float, ...]
    classes: tuple[str, ...]
    gt_widths_m: tuple[float, ...]
    gt_x_px: tuple[float, ...]
    counted: tuple[bool, ...]               # ground-truth trunk closer than the recall depth
    matched_width_m: tuple[float | None, ...]  # per ground-truth trunk
    matched_x_px: tuple[float | None, ...]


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
            progress: Callable[[int], None] | None = None) -> list[ImageResult]:
    """Run `run_frame(rgb, depth, source) -> FrameResult` over the dataset's images."""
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
        counted = tuple(d is None or d < max_gt_depth_m for d in gt.depths_m)
        results.append(ImageResult(name, ms, tuple(t.width_m for t in trunks), tuple(t.x_px for t in trunks),
                                   tuple(t.class_name for t in trunks), gt.widths_m, gt.x_px, counted,
                                   tuple(mw), tuple(mx)))
        if progress:
            progress(1)
    return results


def summarize(results: list[ImageResult]) -> dict:
    """The issue's summary: images, recall, mean width error (mm), mean x error (px), median ms."""
    counted = [(r, k) for r in results for k, c in enumerate(r.counted) if c]
    matched = [(r, k) for r, k in counted if r.matched_width_m[k] is not None]
    width_err_mm = [abs(r.matched_width_m[k] - r.gt_widths_m[k]) * 1e3 for r, k in matched]
    x_err_px = [abs(r.matched_x_px[k] - r.gt_x_px[k]) for r, k in matched]
    nan = float("nan")
    return {
        "images": len(results),
        "ground_truth_trunks": len(counted),
        "matched": len(matched),
        "recall": len(matched) / len(counted) if counted else nan,
        "mean_width_error_mm": float(np.mean(width_err_mm)) if width_err_mm else nan,
        "mean_x_error_px": float(np.mean(x_err_px)) if x_err_px else nan,
        "ms_per_image_median": float(np.median([r.ms for r in results])) if results else nan,
    }


def _fmt_list(values) -> str:
    return ";".join("" if v is None else (f"{v:.5f}" if isinstance(v, float) else str(v)) for v in values)


def write_csv(results: list[ImageResult], path: Path) -> None:
    """Per-image CSV with the original's main columns (reference §2.5), via a temporary file."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image", "run_time", "estimated_widths", "x_positions_in_image", "classes", "matched_width",
                    "matched_x_position", "ground_truth_width", "gt_x_position_in_image", "counted_for_recall"])
        for r in results:
            w.writerow([r.name, f"{r.ms / 1e3:.5f}", _fmt_list(r.estimated_widths_m), _fmt_list(r.estimated_x_px),
                        ";".join(r.classes), _fmt_list(r.matched_width_m), _fmt_list(r.matched_x_px),
                        _fmt_list(r.gt_widths_m), _fmt_list(r.gt_x_px), ";".join(str(int(c)) for c in r.counted)])
    os.replace(tmp, path)


def finite_or_none(summary: dict) -> dict:
    """NaN is not JSON: write null instead."""
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in summary.items()}
