"""The segmenter on a genuine Ultralytics export: an untrained two-class YOLOv8n-seg.

The files come from `tools/export_yolo_seg.py` (it needs torch and ultralytics, which are not
project dependencies), so each test is skipped where its file is missing. Random weights
detect nothing meaningful: these tests check the layout, names, sizes and shapes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from seetree_appliance.perception import Segmenter, SegmenterConfig

OUT = Path(__file__).resolve().parents[1] / "out"
FIXED = OUT / "yolov8n-seg-2cls.onnx"  # python tools/export_yolo_seg.py
DYNAMIC = OUT / "yolov8n-seg-2cls-dynamic.onnx"  # ... --dynamic --output out/yolov8n-seg-2cls-dynamic.onnx


def exported(path: Path) -> Path:
    if not path.is_file():
        pytest.skip(f"{path.name} not exported (run tools/export_yolo_seg.py)")
    return path


@pytest.mark.parametrize("path, settings", [(FIXED, {}), (DYNAMIC, {"input_size_px": (320, 480)})],
                         ids=["fixed", "dynamic"])
def test_an_ultralytics_export_loads_and_decodes(path, settings):
    seg = Segmenter(exported(path), SegmenterConfig(providers=("cpu",), score_threshold=0.0, max_detections=5,
                                                    **settings))
    assert seg.layout.decoder == "yolo" and seg.layout.num_classes == 2
    assert seg.class_names == {0: "trunk", 1: "post"} and seg.roles == {0: "trunk", 1: "post"}
    assert seg.input_size_px == settings.get("input_size_px", (640, 640))
    frame = np.random.default_rng(0).integers(0, 256, (360, 640, 3), dtype=np.uint8)
    detections = seg.segment(frame)
    assert len(detections) == 5  # with a zero threshold every anchor is a candidate
    for d in detections:
        x1, y1, x2, y2 = d.box_xyxy_px
        assert 0 <= x1 <= x2 <= 640 and 0 <= y1 <= y2 <= 360
        assert d.mask.shape == (360, 640) and d.mask.dtype == bool
        rows, cols = np.nonzero(d.mask)
        assert rows.size == 0 or (cols.min() + 0.5 >= x1 and cols.max() + 0.5 <= x2
                                  and rows.min() + 0.5 >= y1 and rows.max() + 0.5 <= y2)
    assert [d.score for d in detections] == sorted((d.score for d in detections), reverse=True)
