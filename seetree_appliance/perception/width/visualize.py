"""One picture per operation: what it saw, what it kept, and what it removed and why.

    images = visualize_all(result, rgb, depth)          # {operation name: RGB uint8 (H, W, 3)}
    image = visualize_step(result, "width", rgb, depth)

Kept instances are tinted by class (trunk blue, post red, as the original) and outlined;
removed ones are outlined and crossed out in yellow with the reason's numbers. Drawing is
cv2 on copies; nothing here changes the result or the frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from seetree_appliance.perception.width.candidate import Candidate, crop
from seetree_appliance.perception.width.ops_depth import depth_band_rows
from seetree_appliance.perception.width.ops_filters import edge_zone_px, position_limits_px
from seetree_appliance.perception.width.pipeline import FrameResult, OperationStep

CLASS_RGB = {"trunk": (0, 0, 255), "post": (255, 0, 0)}
OTHER_RGB = (0, 255, 0)
REMOVED_RGB = (255, 230, 0)
DISCARDED_RGB = (255, 140, 0)
TEXT_RGB = (255, 255, 255)
BLEND = 0.4  # mask tint, as the original
DEPTH_VIS_MAX_M = 3.0  # depth colours clip here, as the original


def _tint(img: np.ndarray, mask: np.ndarray, bbox: tuple[int, int, int, int], rgb: tuple[int, int, int],
          alpha: float = BLEND) -> None:
    region, m = crop(img, bbox), crop(mask, bbox)
    region[m] = (region[m] * (1.0 - alpha) + np.array(rgb) * alpha).astype(np.uint8)


def _outline(img: np.ndarray, mask: np.ndarray, bbox: tuple[int, int, int, int], rgb: tuple[int, int, int]) -> None:
    m = np.ascontiguousarray(crop(mask, bbox)).view(np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE, offset=(bbox[2], bbox[0]))
    cv2.drawContours(img, contours, -1, rgb, 1)


def _text(img: np.ndarray, text: str, x: int, y: int, rgb: tuple[int, int, int] = TEXT_RGB,
          taken: list[tuple[int, int, int, int]] | None = None) -> None:
    """Outlined text with its baseline at (x, y), kept inside the image; with `taken`, moved
    down past labels already drawn there (overlapping detections have overlapping boxes)."""
    h, w = img.shape[:2]
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
    x = int(min(max(x, 0), max(w - tw, 0)))
    y = int(min(max(y, th + 2), h - 3))
    if taken is not None:
        while any(x < x1 and x0 < x + tw and y - th - 2 < y1 and y0 < y + 2 for x0, y0, x1, y1 in taken) and y < h - 3:
            y += th + 4
        taken.append((x, y - th - 2, x + tw, y + 2))
    for dx, dy in ((-1, 0), (1, 0), (0, -1), (0, 1)):  # a thicker stroke would also space the letters wider
        cv2.putText(img, text, (x + dx, y + dy), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, rgb, 1, cv2.LINE_AA)


def _cross(img: np.ndarray, c: Candidate) -> None:
    r0, r1, c0, c1 = c.bbox
    cv2.line(img, (c0, r0), (c1 - 1, r1 - 1), REMOVED_RGB, 2)
    cv2.line(img, (c1 - 1, r0), (c0, r1 - 1), REMOVED_RGB, 2)


def depth_colour(depth: np.ndarray, depth_scale_m_per_unit: float, max_m: float = DEPTH_VIS_MAX_M) -> np.ndarray:
    """Depth as RGB: near is red, far (>= max_m) blue, invalid (0) black."""
    near = 1.0 - np.clip(depth * (depth_scale_m_per_unit / max_m), 0.0, 1.0)
    out = cv2.applyColorMap((255 * near).astype(np.uint8), cv2.COLORMAP_JET)[:, :, ::-1].copy()
    out[depth == 0] = 0
    return out


def _after(step: OperationStep) -> dict[int, Candidate]:
    return {c.index: c for c in step.after}


def _draw_instances(img: np.ndarray, step: OperationStep, label: Callable[[Candidate], str] | None = None) -> None:
    """The common layer: kept instances tinted, removed ones crossed out with their reason."""
    kept = _after(step)
    reasons = {r.index: r.reason for r in step.stats.removed}
    taken: list[tuple[int, int, int, int]] = []
    for c in step.before:
        colour = CLASS_RGB.get(c.class_name, OTHER_RGB)
        if c.index in kept:
            k = kept[c.index]  # its mask as the operation left it (step 3 cuts masks)
            _tint(img, k.mask, k.bbox, colour)
            _outline(img, k.mask, k.bbox, colour)
            text = f"{c.index} {c.class_name}" + (f" {label(c)}" if label else "")
            _text(img, text, c.bbox[2], c.bbox[0] - 3, taken=taken)
        else:
            _outline(img, c.mask, c.bbox, REMOVED_RGB)
            _cross(img, c)
            _text(img, f"{c.index} x {reasons.get(c.index, '')}", c.bbox[2], c.bbox[0] - 3, REMOVED_RGB, taken)


def _segmentation(img: np.ndarray, step: OperationStep, result: FrameResult) -> None:
    _draw_instances(img, step, lambda c: f"{c.score:.2f}")


def _class_filter(img: np.ndarray, step: OperationStep, result: FrameResult) -> None:
    _draw_instances(img, step, lambda c: f"id {c.class_id}")


def _largest_segment(img: np.ndarray, step: OperationStep, result: FrameResult) -> None:
    after = _after(step)
    for c in step.before:
        cut = after.get(c.index)
        if cut is not None and cut.discarded_mask is not None:
            _tint(img, cut.discarded_mask, c.bbox, DISCARDED_RGB, 0.6)
            _outline(img, cut.discarded_mask, c.bbox, DISCARDED_RGB)
    n = step.stats.metrics.get("components", {})
    _draw_instances(img, step, lambda c: f"{int(n.get(c.index, 1))} parts")


def _overlap_filter(img: np.ndarray, step: OperationStep, result: FrameResult) -> None:
    iou = step.stats.metrics.get("max_iou", {})
    _draw_instances(img, step, lambda c: f"IoU {iou.get(c.index, 0.0):.2f}")


def _depth_percentile(img: np.ndarray, step: OperationStep, result: FrameResult) -> None:
    start, stop = depth_band_rows(img.shape[0], step.params)
    img[:start] //= 3  # the ignore bands, darkened
    img[stop:] //= 3
    cv2.line(img, (0, start), (img.shape[1] - 1, start), TEXT_RGB, 1)
    cv2.line(img, (0, stop - 1), (img.shape[1] - 1, stop - 1), TEXT_RGB, 1)
    after = _after(step)
    reasons = {r.index: r.reason for r in step.stats.removed}
    taken: list[tuple[int, int, int, int]] = []
    for c in step.before:
        if c.index in after:
            _outline(img, c.mask, c.bbox, CLASS_RGB.get(c.class_name, OTHER_RGB))
            k = after[c.index]
            _text(img, f"{c.index}: {k.depth_m:.2f} m, {k.depth_points} pts", c.bbox[2], min(c.bbox[1], stop) - 4,
                  taken=taken)
        else:
            _outline(img, c.mask, c.bbox, REMOVED_RGB)
            _cross(img, c)
            _text(img, f"{c.index} x {reasons.get(c.index, '')}", c.bbox[2], c.bbox[0] - 3, REMOVED_RGB, taken)


def _depth_filter(img: np.ndarray, step: OperationStep, result: FrameResult) -> None:
    _text(img, f"keep depth < {step.params.max_depth_m:.2f} m", 4, 14)
    for c in step.before:
        _outline(img, c.mask, c.bbox, CLASS_RGB.get(c.class_name, OTHER_RGB))
    kept = _after(step)
    for c in step.before:
        if c.index not in kept:
            _cross(img, c)
        _text(img, f"{c.index}: {c.depth_m:.2f} m", c.bbox[2], c.bbox[0] + 14,
              TEXT_RGB if c.index in kept else REMOVED_RGB)


def _edge_filter(img: np.ndarray, step: OperationStep, result: FrameResult) -> None:
    zone = edge_zone_px(img.shape[1], step.params)
    if zone:
        for cols in (slice(0, zone), slice(img.shape[1] - zone, None)):
            img[:, cols] = (img[:, cols] * 0.5 + 127).astype(np.uint8)
    share = step.stats.metrics.get("fraction_in_edge", {})
    _draw_instances(img, step, lambda c: f"{100 * share.get(c.index, 0.0):.0f}% in edge")


def _position_filter(img: np.ndarray, step: OperationStep, result: FrameResult) -> None:
    h, w = img.shape[:2]
    max_bottom, max_top = position_limits_px(h, step.params)
    bottom_line = h - max_bottom  # the mask's last row must be at or below this row
    cv2.line(img, (0, bottom_line), (w - 1, bottom_line), (0, 255, 255), 1)
    cv2.line(img, (0, max_top), (w - 1, max_top), (255, 0, 255), 1)
    _text(img, "bottom must reach below", 4, bottom_line - 3, (0, 255, 255))
    _text(img, "top must start above", 4, max_top - 3, (255, 0, 255))
    _draw_instances(img, step)


def _width(img: np.ndarray, step: OperationStep, result: FrameResult) -> None:
    _draw_instances(img, step, lambda c: "")
    for c in step.after:
        rows = c.rows
        assert rows is not None and c.width_m is not None and c.x_px is not None
        img[rows.rows_px, rows.left_px] = (255, 255, 0)
        img[rows.rows_px, rows.right_px] = (255, 255, 0)
        centre = np.stack([rows.centre_px, rows.rows_px + 0.5], axis=1).round().astype(np.int32)
        cv2.polylines(img, [centre], False, (0, 255, 0), 1)
        # the measured width, drawn across the row whose width is nearest the result
        i = int(np.argmin(np.abs(rows.widths_m - c.width_m)))
        cv2.line(img, (int(rows.left_px[i]), int(rows.rows_px[i])), (int(rows.right_px[i]), int(rows.rows_px[i])),
                 (255, 0, 255), 2)
        lean = float(np.degrees(np.median(np.arccos(rows.lean_factor))))
        _text(img, f"{1000 * c.width_m:.1f} mm lean {lean:.0f} deg", int(rows.right_px[i]) + 4, int(rows.rows_px[i]))


def _width_correction(img: np.ndarray, step: OperationStep, result: FrameResult) -> None:
    h = img.shape[0]
    cx = round(result.intrinsics.cx_px)
    for y in range(0, h, 8):  # dashed principal-point column
        cv2.line(img, (cx, y), (cx, min(y + 4, h - 1)), (200, 200, 200), 1)
    _draw_instances(img, step)
    after = _after(step)
    for c in step.before:
        x = int(c.x_px or 0)
        cv2.line(img, (x, 0), (x, h - 1), (255, 0, 0), 1)
        if c.index in after:
            _text(img, f"{1000 * (c.width_m or 0):.1f} -> {1000 * (after[c.index].width_m or 0):.1f} mm", x + 3, h // 2)


DRAW: dict[str, Callable[[np.ndarray, OperationStep, FrameResult], None]] = {
    "segmentation": _segmentation, "class_filter": _class_filter, "largest_segment": _largest_segment,
    "overlap_filter": _overlap_filter, "depth_percentile": _depth_percentile, "depth_filter": _depth_filter,
    "edge_filter": _edge_filter, "position_filter": _position_filter, "width": _width,
    "width_correction": _width_correction,
}
ON_DEPTH = ("depth_percentile", "depth_filter")  # drawn over the colourised depth


def visualize_step(result: FrameResult, name: str, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """RGB uint8 picture of what operation `name` did on this frame."""
    step = result.step(name)
    if name in ON_DEPTH:
        img = depth_colour(depth, result.intrinsics.depth_scale_m_per_unit)
    else:
        img = np.array(rgb, dtype=np.uint8, copy=True)
    if not step.stats.called:
        why = "switched off" if not step.stats.included else "not called: no instances left"
        _text(img, f"{name}: {why}", 4, 14)
        return img
    DRAW[name](img, step, result)
    _text(img, f"{name}: {step.stats.instances_in} -> {step.stats.instances_out}, "
               f"{1000 * step.stats.seconds:.2f} ms", 4, img.shape[0] - 4)
    return img


def visualize_all(result: FrameResult, rgb: np.ndarray, depth: np.ndarray) -> dict[str, np.ndarray]:
    return {s.name: visualize_step(result, s.name, rgb, depth) for s in result.steps}


# -- what each operation does, in words (the tuning page and the worked example show these) --------------
@dataclass(frozen=True)
class OperationText:
    title: str  # "1. Segmentation", ...
    explanation: str  # what the operation does and what its picture shows


OPERATION_TEXT: dict[str, OperationText] = {
    "segmentation": OperationText(
        "1. Segmentation",
        "The ONNX segmenter finds trunks and posts; detections scoring below min_score are dropped. Kept "
        "masks are tinted by class (trunk blue, post red) with their score; dropped ones are crossed out "
        "in yellow with the reason."),
    "class_filter": OperationText(
        "2. Class filter",
        "Keeps only the classes in keep_classes; anything else the model reports is dropped. Labels show "
        "the model's class id."),
    "largest_segment": OperationText(
        "3. Largest segment",
        "Each mask keeps its largest connected piece (4- or 8-connected pixels); the pieces cut off are "
        "drawn orange and the label counts the parts."),
    "overlap_filter": OperationText(
        "4. Overlap filter",
        "Where two masks overlap by more than max_iou (intersection over union; the same object seen as "
        "trunk and post), the lower-scoring one is dropped. 3/7 makes the original's decisions at its 0.3 "
        "overlap."),
    "depth_percentile": OperationText(
        "5. Depth",
        "Depth of each mask: the given percentile of its valid depth pixels between the top and bottom "
        "ignore bands (darkened, over the colourised depth: red near, blue far); a mask with fewer than "
        "min_points valid pixels is dropped."),
    "depth_filter": OperationText(
        "6. Depth filter",
        "Keeps objects nearer than max_depth_m: the adjacent row only (the next one is about 3 m away)."),
    "edge_filter": OperationText(
        "7. Edge filter",
        "Drops objects cut by the left or right border: more than max_fraction_in_edge of the mask in the "
        "edge zones (edge_fraction of the width on each side, lightened)."),
    "position_filter": OperationText(
        "8. Position filter",
        "The mask must reach below the cyan line (bottom_fraction of the height from the bottom) and "
        "start above the magenta line (top_fraction from the top): drops stubs low in the frame and "
        "objects too high in it."),
    "width": OperationText(
        "9. Width",
        "Per row, the mask's left and right edges (yellow) and centre line (green); row widths are "
        "corrected for the lean measured over segment_length_rows rows and the given percentile is the "
        "width (magenta: the row nearest it). A mask needs min_rows measurable rows."),
    "width_correction": OperationText(
        "10. Width correction",
        "width' = scale * width + slope * |u - cx| + intercept. Red: each object's x; dashed: the "
        "principal point's column. The defaults change nothing."),
}


def step_summary(stats) -> str:
    """One line on what an operation did: "in -> out instances, ms", then each removal with its reason."""
    if not stats.called:
        return "switched off" if not stats.included else "not called: no instances left"
    text = f"{stats.instances_in} -> {stats.instances_out} instances, {1000 * stats.seconds:.2f} ms"
    return text + "".join(f"; removed {r.index} ({r.class_name}): {r.reason}" for r in stats.removed)
