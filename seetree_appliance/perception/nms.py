"""Greedy non-maximum suppression over (x1, y1, x2, y2) boxes, numpy only.

Exact continuous-coordinate IoU (no "+1" pixel convention), so that tests can reason
about it; a box is suppressed when its IoU with a better kept box is *above* the threshold,
as in torchvision and Ultralytics.
"""

from __future__ import annotations

import numpy as np


def iou_one_to_many(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    ix1 = np.maximum(box[0], boxes[:, 0])
    iy1 = np.maximum(box[1], boxes[:, 1])
    ix2 = np.minimum(box[2], boxes[:, 2])
    iy2 = np.minimum(box[3], boxes[:, 3])
    inter = np.clip(ix2 - ix1, 0.0, None) * np.clip(iy2 - iy1, 0.0, None)
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    union = area + areas - inter
    return np.where(union > 0.0, inter / np.where(union > 0.0, union, 1.0), 0.0)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float, max_keep: int | None = None) -> np.ndarray:
    """Indices of the kept boxes, best score first; stops after `max_keep` of them, since the
    loop is quadratic in the worst case (thousands of low, non-overlapping candidates)."""
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    while order.size and (max_keep is None or len(keep) < max_keep):
        best = order[0]
        keep.append(int(best))
        rest = order[1:]
        order = rest[iou_one_to_many(boxes[best], boxes[rest]) <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


def batched_nms(boxes: np.ndarray, scores: np.ndarray, class_ids: np.ndarray, iou_threshold: float,
                class_agnostic: bool, max_keep: int | None = None) -> np.ndarray:
    """NMS within each class (a trunk never suppresses a post), or across all classes;
    the best `max_keep` of the kept boxes, best score first."""
    if class_agnostic:
        return nms(boxes, scores, iou_threshold, max_keep)
    kept = [np.flatnonzero(class_ids == c)[nms(boxes[class_ids == c], scores[class_ids == c], iou_threshold, max_keep)]
            for c in np.unique(class_ids)]
    kept_all = np.concatenate(kept) if kept else np.zeros(0, np.int64)
    return kept_all[np.argsort(-scores[kept_all], kind="stable")][:max_keep]
