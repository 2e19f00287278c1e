"""Keypoints, descriptors and ratio-test matching for visual odometry (SIFT or ORB).

Every function here tolerates empty input (no keypoints, `None` descriptors, a single
neighbour), which made the original raise inside its matching loop (REFERENCE.md §3.1).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from seetree_appliance.odometry.visual_params import VisualOdometryParams

FLANN_INDEX_KDTREE = 1  # OpenCV's FLANN enum; the Python binding does not export it


@dataclass(frozen=True)
class Features:
    """Keypoints of one image: sub-pixel positions (N, 2) float32 in the intrinsics' pixel
    convention (centre of column u at u) and their descriptors (None when N is 0)."""

    points_px: np.ndarray
    descriptors: np.ndarray | None

    def __len__(self) -> int:
        return len(self.points_px)


class FeatureMatcher:
    """Detector, descriptor and brute-force matcher for one `params.detector`."""

    def __init__(self, params: VisualOdometryParams) -> None:
        self.params = params
        if params.detector == "sift":
            self._detector = cv2.SIFT_create(nfeatures=params.sift_max_features,
                                             contrastThreshold=params.sift_contrast_threshold)
            self._matcher = (cv2.FlannBasedMatcher({"algorithm": FLANN_INDEX_KDTREE, "trees": 4}, {"checks": 32})
                             if params.sift_matcher == "flann" else cv2.BFMatcher(cv2.NORM_L2))
        else:
            self._detector = cv2.ORB_create(nfeatures=params.orb_max_features, nlevels=params.orb_levels,
                                            fastThreshold=params.orb_fast_threshold)
            self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)  # binary descriptors

    def detect(self, gray: np.ndarray) -> Features:
        keypoints, descriptors = self._detector.detectAndCompute(gray, None)
        if not keypoints or descriptors is None:
            return Features(np.empty((0, 2), np.float32), None)
        points = np.array([kp.pt for kp in keypoints], dtype=np.float32)
        return Features(points, descriptors)

    def match(self, previous: Features, current: Features) -> tuple[np.ndarray, np.ndarray]:
        """Index pairs (previous, current) passing Lowe's ratio test, previous → current."""
        empty = np.empty(0, np.intp)
        # knnMatch with k=2 needs two candidates in the current image for the ratio test.
        if previous.descriptors is None or current.descriptors is None or len(current) < 2:
            return empty, empty
        pairs = self._matcher.knnMatch(previous.descriptors, current.descriptors, k=2)
        prev_idx, curr_idx = [], []
        for pair in pairs:
            if len(pair) == 2 and pair[0].distance < self.params.ratio_test * pair[1].distance:
                prev_idx.append(pair[0].queryIdx)
                curr_idx.append(pair[0].trainIdx)
        return np.asarray(prev_idx, np.intp), np.asarray(curr_idx, np.intp)
