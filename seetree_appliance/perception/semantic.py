"""Decoding the project's own segmentation head: semantic logits -> instances.

The head is one output `logits` [1, C, h, w]: channel 0 is background, the others are
classes (by default background, trunk, post). It covers the whole letterboxed input, at the
input resolution or a fraction of it (h = H / k). Input preprocessing is the same as for
YOLO: RGB, letterboxed with grey 114, scaled to 0..1, channels first.

Steps:
1. logits resampled (bilinear) onto the original frame, padding cut away;
2. softmax over classes and a per-pixel arg-max;
3. per kept class, 8-connected components of its pixels; a component smaller than
   `min_area_px` (original pixels) is noise and dropped;
4. score = mean class probability over the component; at or below `score_threshold` dropped;
   box = the component's bounding box, mask = the component.
"""

from __future__ import annotations

import cv2
import numpy as np

from seetree_appliance.perception.detection import Detection, make_detection
from seetree_appliance.perception.letterbox import Letterbox
from seetree_appliance.perception.settings import SegmenterConfig


def class_probabilities(logits_out: np.ndarray, letterbox: Letterbox) -> np.ndarray:
    """(H, W, C) softmax probabilities over the original frame."""
    logits = np.ascontiguousarray(logits_out[0].astype(np.float32).transpose(1, 2, 0))  # (h, w, C)
    on_frame = letterbox.map_to_image(logits).reshape(*letterbox.image_size_px, logits.shape[2])
    on_frame -= on_frame.max(axis=2, keepdims=True)  # stable softmax
    np.exp(on_frame, out=on_frame)
    on_frame /= on_frame.sum(axis=2, keepdims=True)
    return on_frame


def class_components(labels: np.ndarray, probabilities: np.ndarray, class_id: int,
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
        score = float(probabilities[window][..., class_id][inside].mean())
        if score <= config.score_threshold:
            continue
        mask = np.zeros(labels.shape, dtype=bool)
        mask[window] = inside
        found.append((score, np.array([left, top, left + width, top + height], float), mask))
    return found


def decode_semantic(logits_out: np.ndarray, letterbox: Letterbox, roles: dict[int, str],
                    config: SegmenterConfig) -> list[Detection]:
    """The logits of one frame -> detections, best score first."""
    probabilities = class_probabilities(logits_out, letterbox)
    labels = probabilities.argmax(axis=2)
    detections = [make_detection(role, class_id, score, box, mask)
                  for class_id, role in roles.items() if role != "ignored"
                  for score, box, mask in class_components(labels, probabilities, class_id, config)]
    detections.sort(key=lambda d: -d.score)
    return detections[:config.max_detections]
