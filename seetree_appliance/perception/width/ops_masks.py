"""Steps 1-4: detections in, then class, largest-component and overlap filtering of the masks."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from seetree_appliance.errors import FrameError
from seetree_appliance.perception.detection import Detection
from seetree_appliance.perception.width.candidate import Candidate, Frame, OpOutput, Removal, crop, mask_bbox, split_kept
from seetree_appliance.perception.width.params import (ClassFilterParams, LargestSegmentParams, OverlapFilterParams,
                                                       SegmentationParams)


def _checked_mask(i: int, det: Detection, frame: Frame) -> np.ndarray:
    mask = getattr(det, "mask", None)
    shape = (frame.height_px, frame.width_px)
    if not isinstance(mask, np.ndarray) or mask.shape != shape:
        got = mask.shape if isinstance(mask, np.ndarray) else type(mask).__name__
        raise FrameError(f"detection {i}: its mask is {got}, not the frame's (height, width) {shape}. "
                         "Pass the detections the segmenter returned for this very frame.")
    if mask.dtype != np.bool_:
        raise FrameError(f"detection {i}: mask dtype {mask.dtype}, expected bool. Convert it with mask > 0.5 "
                         "for probabilities or mask != 0 for 0/1 images.")
    return mask


def segmentation(frame: Frame, detections: Sequence[Detection], params: SegmentationParams) -> OpOutput:
    """Step 1: the segmenter's detections (or any list of Detection) become candidates.

    Detections below `min_score` and empty masks (a box thinner than a pixel) are dropped.
    `inputs` holds a candidate for every non-empty detection, for drawing what was dropped.
    """
    inputs: list[Candidate] = []
    removed: list[Removal] = []
    scores: dict[int, float] = {}
    for i, det in enumerate(detections):
        mask = _checked_mask(i, det, frame)
        scores[i] = float(det.score)
        bbox = mask_bbox(mask)
        if bbox is None:
            removed.append(Removal(i, str(det.class_name), "empty mask"))
            continue
        if mask.flags.writeable:  # candidates share masks; nobody may edit one in place
            mask = mask.copy()
            mask.flags.writeable = False
        inputs.append(Candidate(i, str(det.class_name), int(det.class_id), float(det.score), mask, bbox,
                                int(np.count_nonzero(crop(mask, bbox)))))
    reasons = {c.index: f"score {c.score:.2f} < min_score {params.min_score:.2f}"
               for c in inputs if c.score < params.min_score}
    kept, low = split_kept(tuple(inputs), reasons)
    removed_all = tuple(sorted(removed + list(low), key=lambda r: r.index))
    return OpOutput(kept, removed_all, {"score": scores}, inputs=tuple(inputs))


def class_filter(frame: Frame, candidates: tuple[Candidate, ...], params: ClassFilterParams) -> OpOutput:
    """Step 2: keep the classes the localizer uses (trunk and post; the map holds both)."""
    reasons = {c.index: f"class {c.class_name!r} is not in keep_classes {params.keep_classes}"
               for c in candidates if c.class_name not in params.keep_classes}
    kept, removed = split_kept(candidates, reasons)
    return OpOutput(kept, removed)


def largest_segment(frame: Frame, candidates: tuple[Candidate, ...], params: LargestSegmentParams) -> OpOutput:
    """Step 3: each mask keeps only its largest connected component (ties: the first in raster
    order), so that branches, grass or a second trunk do not widen the row extents of step 9."""
    out: list[Candidate] = []
    components: dict[int, float] = {}
    discarded_px: dict[int, float] = {}
    for c in candidates:
        r0, _, c0, _ = c.bbox
        n, labels, stats, _ = cv2.connectedComponentsWithStats(np.ascontiguousarray(crop(c.mask, c.bbox)).view(np.uint8),
                                                               connectivity=params.connectivity)
        components[c.index] = float(n - 1)
        if n <= 2:  # background plus one component: nothing to cut
            discarded_px[c.index] = 0.0
            out.append(c)
            continue
        best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        mask = np.zeros_like(c.mask)
        crop(mask, c.bbox)[...] = labels == best
        mask.flags.writeable = False
        discarded = c.mask & ~mask
        discarded.flags.writeable = False
        x, y, w, h, area = (int(v) for v in stats[best])
        bbox = (r0 + y, r0 + y + h, c0 + x, c0 + x + w)
        discarded_px[c.index] = float(c.area_px - area)
        out.append(Candidate(c.index, c.class_name, c.class_id, c.score, mask, bbox, area, discarded_mask=discarded))
    applied = any(v > 0 for v in discarded_px.values())
    return OpOutput(tuple(out), (), {"components": components, "discarded_px": discarded_px}, applied=applied)


def mask_iou(a: Candidate, b: Candidate) -> float:
    """Exact IoU of two candidates' masks, counted only where their boxes overlap."""
    r0, r1 = max(a.bbox[0], b.bbox[0]), min(a.bbox[1], b.bbox[1])
    c0, c1 = max(a.bbox[2], b.bbox[2]), min(a.bbox[3], b.bbox[3])
    if r0 >= r1 or c0 >= c1:
        return 0.0
    inter = int(np.count_nonzero(a.mask[r0:r1, c0:c1] & b.mask[r0:r1, c0:c1]))
    return inter / (a.area_px + b.area_px - inter)


def overlap_filter(frame: Frame, candidates: tuple[Candidate, ...], params: OverlapFilterParams) -> OpOutput:
    """Step 4: greedy suppression by mask IoU across all classes, best score first.

    The segmenter's NMS runs per class, so one object found as both trunk and post survives
    it; here the lower-scoring of the two goes. A suppressed mask suppresses nothing.
    """
    order = sorted(candidates, key=lambda c: -c.score)  # stable: equal scores keep input order
    max_iou = {c.index: 0.0 for c in candidates}
    reasons: dict[int, str] = {}
    for i, a in enumerate(order):
        for b in order[i + 1:]:
            iou = mask_iou(a, b)
            max_iou[a.index] = max(max_iou[a.index], iou)
            max_iou[b.index] = max(max_iou[b.index], iou)
            if a.index not in reasons and b.index not in reasons and iou > params.max_iou:
                reasons[b.index] = (f"mask IoU {iou:.2f} with detection {a.index} ({a.class_name}, score "
                                    f"{a.score:.2f}) > max_iou {params.max_iou:.2f}")
    kept, removed = split_kept(candidates, reasons)
    return OpOutput(kept, removed, {"max_iou": max_iou})
