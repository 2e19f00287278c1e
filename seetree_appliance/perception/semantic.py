"""Decoding the project's own segmentation head: semantic logits -> instances.

The head is one output `logits` [1, C, h, w]: channel 0 is background, the others are
classes (by default background, trunk, post). It covers the whole letterboxed input, at the
input resolution or a fraction of it (h = H / k). Input preprocessing is the same as for
YOLO: RGB, letterboxed with grey 114, scaled to 0..1, channels first.

Steps:
1. logits resampled (bilinear) onto the original frame, padding cut away, one plane per class;
2. a per-pixel arg-max over the classes (the softmax keeps the order, so the logits suffice);
3. per kept class, 8-connected components of its pixels; a component smaller than
   `min_area_px` (original pixels) is noise and dropped;
4. score = mean class probability (softmax over the component's own pixels) over the
   component; at or below `score_threshold` dropped;
   box = the component's bounding box, mask = the component.
"""

from __future__ import annotations

import cv2
import numpy as np

from seetree_appliance.perception.detection import Detection, make_detection
from seetree_appliance.perception.letterbox import Letterbox
from seetree_appliance.perception.settings import SegmenterConfig


def class_logit_planes(logits_out: np.ndarray, letterbox: Letterbox) -> np.ndarray:
    """(C, H, W) logits resampled (bilinear) onto the original frame, one contiguous plane per class.

    Planes, not an (H, W, C) array: the per-pixel max/arg-max over C then runs as element-wise
    operations across whole planes, where numpy's reductions over a last axis of 3 took about
    35 ms a frame at 848x480 on the development machine.
    """
    logits = logits_out[0].astype(np.float32, copy=False)  # (C, h, w)
    return np.stack([letterbox.map_to_image(np.ascontiguousarray(logits[c])) for c in range(logits.shape[0])])


def plane_argmax(planes: np.ndarray) -> np.ndarray:
    """Per-pixel arg-max over the class planes (ties go to the lower class id)."""
    best = planes[0].copy()
    labels = np.zeros(best.shape, np.int32)
    for c in range(1, planes.shape[0]):
        better = planes[c] > best
        labels[better] = c
        np.maximum(best, planes[c], out=best)
    return labels


def mean_class_probability(planes_inside: np.ndarray, class_id: int) -> float:
    """Mean softmax probability of `class_id` over some pixels; planes_inside is (C, n) logits."""
    z = planes_inside - planes_inside.max(axis=0, keepdims=True)  # stable softmax over C
    e = np.exp(z)
    return float((e[class_id] / e.sum(axis=0)).mean())


def class_components(labels: np.ndarray, planes: np.ndarray, class_id: int,
                     config: SegmenterConfig) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """(score, box xyxy, full-frame bool mask) for each large, confident component of one class."""
    count, component_of, stats, _ = cv2.connectedComponentsWithStats(
        (labels == class_id).astype(np.uint8), connectivity=8, ltype=cv2.CV_32S)
    found = []
    for k in range(1, count):  # component 0 is everything else
        left, top, width, height, area = (int(v) for v in stats[k])
        if area < config.min_area_px:
            continue
        window = (slice(top, top + height), slice(left, left + width))
        inside = component_of[window] == k
        # Softmax only where it is needed: over the component's own pixels.
        score = mean_class_probability(planes[:, window[0], window[1]][:, inside], class_id)
        if score <= config.score_threshold:
            continue
        mask = np.zeros(labels.shape, dtype=bool)
        mask[window] = inside
        found.append((score, np.array([left, top, left + width, top + height], float), mask))
    return found


def decode_semantic(logits_out: np.ndarray, letterbox: Letterbox, roles: dict[int, str],
                    config: SegmenterConfig) -> list[Detection]:
    """The logits of one frame -> detections, best score first."""
    planes = class_logit_planes(logits_out, letterbox)
    labels = plane_argmax(planes)
    detections = [make_detection(role, class_id, score, box, mask)
                  for class_id, role in roles.items() if role != "ignored"
                  for score, box, mask in class_components(labels, planes, class_id, config)]
    detections.sort(key=lambda d: -d.score)
    return detections[:config.max_detections]
