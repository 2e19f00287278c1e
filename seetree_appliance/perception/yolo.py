"""Decoding an Ultralytics YOLOv8/YOLO11 segmentation export.

`output0` is [1, 4 + nc + 32, A]: per anchor the box centre and size (cx, cy, w, h) in
letterboxed input pixels, nc class scores (already sigmoid), and 32 mask coefficients.
`output1` is [1, 32, ph, pw]: prototype masks over the whole input (ph = H/4 for Ultralytics).

Steps, as Ultralytics' own `non_max_suppression` + `process_mask`:
1. each anchor takes its best class; anchors scoring at or below `score_threshold`, and
   those whose class is mapped to "ignored", are dropped;
2. NMS, per class or class-agnostic;
3. boxes back to original-frame pixels (undo padding and scale, clip);
4. mask = sigmoid(coefficients @ prototypes), resampled onto the original frame inside the
   box only, thresholded at 0.5.
"""

from __future__ import annotations

import numpy as np

from seetree_appliance.perception.detection import Detection, make_detection
from seetree_appliance.perception.letterbox import Letterbox
from seetree_appliance.perception.nms import batched_nms
from seetree_appliance.perception.settings import SegmenterConfig

MAX_NMS_CANDIDATES = 30000  # Ultralytics' max_nms: bounds NMS time on a frame full of low scores
MASK_THRESHOLD = 0.5


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # overflow-free form of 1 / (1 + exp(-x))


def xywh_to_xyxy(xywh: np.ndarray) -> np.ndarray:
    half = xywh[:, 2:4] / 2.0
    return np.concatenate([xywh[:, 0:2] - half, xywh[:, 0:2] + half], axis=1)


def select_candidates(predictions: np.ndarray, num_classes: int, keep_class: np.ndarray,
                      config: SegmenterConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(boxes xyxy in input px, scores, class ids, mask coefficients) that survive NMS.

    `predictions` is (A, 4 + nc + 32); `keep_class[c]` is False for ignored classes.
    """
    class_scores = predictions[:, 4:4 + num_classes]
    class_ids = class_scores.argmax(axis=1)
    scores = class_scores[np.arange(len(class_ids)), class_ids]
    survivors = np.flatnonzero((scores > config.score_threshold) & keep_class[class_ids])
    survivors = survivors[np.argsort(-scores[survivors], kind="stable")][:MAX_NMS_CANDIDATES]
    boxes = xywh_to_xyxy(predictions[survivors, 0:4].astype(np.float64))
    kept = batched_nms(boxes, scores[survivors], class_ids[survivors], config.iou_threshold,
                       config.class_agnostic_nms, config.max_detections)
    rows = survivors[kept]
    return boxes[kept], scores[rows], class_ids[rows], predictions[rows, 4 + num_classes:]


def instance_mask(probabilities: np.ndarray, box_xyxy_px: np.ndarray, letterbox: Letterbox) -> np.ndarray:
    """One detection's (ph, pw) mask probabilities -> bool mask of the frame, cropped to the box."""
    mask = np.zeros(letterbox.image_size_px, dtype=bool)
    u0, v0, u1, v1 = letterbox.box_region_px(box_xyxy_px)
    if u1 > u0 and v1 > v0:
        mask[v0:v1, u0:u1] = letterbox.map_to_image(probabilities, (u0, v0, u1, v1)) > MASK_THRESHOLD
    return mask


def decode_yolo(detections_out: np.ndarray, prototypes_out: np.ndarray, letterbox: Letterbox,
                roles: dict[int, str], config: SegmenterConfig) -> list[Detection]:
    """The two raw outputs of one frame -> detections, best score first."""
    num_classes = len(roles)
    predictions = detections_out[0].T  # (A, 4 + nc + 32)
    keep_class = np.array([roles[c] != "ignored" for c in range(num_classes)])
    boxes_in, scores, class_ids, coeffs = select_candidates(predictions, num_classes, keep_class, config)
    if len(scores) == 0:
        return []
    protos = prototypes_out[0].astype(np.float32)  # (32, ph, pw)
    n_coeffs, ph, pw = protos.shape
    probabilities = _sigmoid(coeffs.astype(np.float32) @ protos.reshape(n_coeffs, ph * pw)).reshape(-1, ph, pw)
    boxes_px = letterbox.boxes_to_image(boxes_in)
    return [make_detection(roles[int(c)], int(c), float(s), box, instance_mask(p, box, letterbox))
            for c, s, box, p in zip(class_ids, scores, boxes_px, probabilities)]
