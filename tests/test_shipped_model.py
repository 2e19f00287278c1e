"""The shipped segmenter, models/trunks.onnx, on frames rendered here: it loads through
`Segmenter`, has the project's head, fits the size limit, and finds the near trunks with
sane widths through the whole width pipeline (models/MODEL_CARD.md gives the full figures)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest

from seetree_appliance.orchard.importers import load_any
from seetree_appliance.perception import Segmenter, SegmenterConfig
from seetree_appliance.perception.width import WidthPipeline, WidthPipelineParams
from seetree_appliance.sim.render.dataset import export_dataset

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "trunks.onnx"
DEMO_MAP = ROOT / "maps" / "demo_orchard.geojson"
TEST_SEED = 777  # used neither for training (100-104) nor for the acceptance figures (9001, 9002)
MAX_MODEL_BYTES = 10 * 1024 * 1024


@pytest.fixture(scope="module")
def segmenter():
    return Segmenter(MODEL, SegmenterConfig(providers=("cpu",)))


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Two 848x480 frames from the project's renderer (via its exporter), with their truth."""
    out = tmp_path_factory.mktemp("shipped")
    export_dataset(out, 2, TEST_SEED, load_any(str(DEMO_MAP)))
    result = []
    for path in sorted((out / "data").glob("*.json")):
        rgb = cv2.cvtColor(cv2.imread(str(out / "rgb" / f"{path.stem}.png")), cv2.COLOR_BGR2RGB)
        depth = cv2.imread(str(out / "depth" / f"{path.stem}.png"), cv2.IMREAD_UNCHANGED)
        ids = cv2.imread(str(out / "masks" / f"{path.stem}.png"), cv2.IMREAD_UNCHANGED)
        result.append((rgb, depth, ids, json.loads(path.read_text())))
    return result


def test_the_model_file_is_small_enough_and_has_the_projects_head():
    assert MODEL.is_file(), "models/trunks.onnx is missing: run `make model`"
    assert MODEL.stat().st_size <= MAX_MODEL_BYTES
    proto = onnx.load(str(MODEL))
    assert [o.name for o in proto.graph.output] == ["logits"]
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["names"] == "{0: 'background', 1: 'trunk', 2: 'post'}"


def test_it_loads_as_a_semantic_model_with_background_trunk_and_post(segmenter):
    assert segmenter.layout.decoder == "semantic" and segmenter.layout.output_names == ("logits",)
    assert segmenter.class_names == {0: "background", 1: "trunk", 2: "post"}
    assert segmenter.roles == {0: "ignored", 1: "trunk", 2: "post"}
    assert segmenter.active_provider == "CPUExecutionProvider"


def test_the_target_trunk_is_segmented_with_its_true_outline(segmenter, frames):
    for rgb, _depth, ids, record in frames:
        truth = ids == record["instance_id"]
        detections = [d for d in segmenter.segment(rgb) if d.class_name == ("trunk" if record["class"] == "tree"
                                                                             else "post")]
        assert detections, "nothing of the target's class was found"
        iou = max(np.logical_and(d.mask, truth).sum() / np.logical_or(d.mask, truth).sum() for d in detections)
        assert iou > 0.85


def test_the_near_trunks_get_their_widths_and_positions(segmenter, frames):
    pipeline = WidthPipeline(WidthPipelineParams(), segmenter=segmenter)
    for rgb, depth, _ids, record in frames:
        result = pipeline.run(rgb, depth)
        assert result.trunks, result.summary()
        x_true = record["x_position_in_image_px"]
        best = min(result.trunks, key=lambda t: abs(t.x_px - x_true))
        assert abs(best.x_px - x_true) < 10.0
        assert abs(best.width_m - record["ground_truth_width"]) < 0.008  # 8 mm: about 5 px at 1 m
        # no far-row trunk (the next row is >= 3 m away) survives as a measurement
        assert all(t.depth_m < 2.0 for t in result.trunks)
