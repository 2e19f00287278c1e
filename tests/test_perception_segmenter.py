"""The ONNX segmenter on hand-built graphs whose outputs are known, so decoding is checked exactly.

Geometry used throughout: the model input is 64x64 px, the frame 128 wide x 64 high. The
letterbox scale is 0.5 and the frame sits between 16 px of grey above and below, so a point
(x, y) in input pixels is (2x, 2(y - 16)) in frame pixels. YOLO prototypes are 16x16 (one
cell = 4 input px = 8 frame px).
"""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from seetree_appliance.errors import ConfigError, FrameError, ModelError, SeeTreeError
from seetree_appliance.perception import Segmenter, SegmenterConfig
from seetree_appliance.perception.letterbox import Letterbox

OPSET = 17
IR_VERSION = 8  # onnxruntime >= 1.17 reads it
FRAME_HW = (64, 128)
NAMES_3 = "{0: 'trunk', 1: 'post', 2: 'person'}"
IGNORE_PERSON = {"person": "ignored"}


def save_model(path, nodes, inputs, outputs, metadata=None):
    graph = helper.make_graph(nodes, "test", inputs, outputs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], ir_version=IR_VERSION)
    if metadata:
        helper.set_model_props(model, metadata)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def constant_outputs_model(path, arrays: dict[str, np.ndarray], input_shape=(1, 3, 64, 64), metadata=None,
                           declared: dict[str, list] | None = None, input_type=TensorProto.FLOAT):
    """A model whose outputs are constants, whatever the image (its input is read by nothing)."""
    nodes = [helper.make_node("Constant", [], [name], value=numpy_helper.from_array(a.astype(np.float32)))
             for name, a in arrays.items()]
    declared = declared or {}
    outputs = [helper.make_tensor_value_info(name, TensorProto.FLOAT, declared.get(name, list(a.shape)))
               for name, a in arrays.items()]
    inputs = [helper.make_tensor_value_info("images", input_type, list(input_shape))]
    return save_model(path, nodes, inputs, outputs, metadata)


# ---- a YOLO segmentation export with known anchors -------------------------------------------

def anchor(cx, cy, w, h, class_id, score, coeff_index, nc=3):
    column = np.zeros(4 + nc + 32, np.float32)
    column[:4] = cx, cy, w, h
    column[4 + class_id] = score
    column[4 + nc + coeff_index] = 1.0
    return column


# (cx, cy, w, h) in input px; the comment gives the box in frame px
ANCHORS = [
    anchor(16, 32, 16, 16, 0, 0.90, 0),  # A0 trunk (16, 16, 48, 48), full-box mask
    anchor(16, 33, 16, 16, 0, 0.80, 0),  # A1 trunk, IoU 0.88 with A0: always suppressed
    anchor(17, 32, 16, 16, 1, 0.85, 1),  # A2 post (18, 16, 50, 48), IoU 0.88 with A0: agnostic NMS drops it
    anchor(40, 10, 8, 8, 0, 0.20, 0),    # A3 trunk below the default score threshold
    anchor(50, 32, 20, 8, 0, 0.60, 2),   # A4 trunk (80, 24, 120, 40), mask cut at frame x = 104
    anchor(56, 44, 8, 8, 2, 0.95, 0),    # A5 person: mapped to "ignored"
    anchor(4, 14, 8, 12, 0, 0.50, 0),    # A6 trunk (0, -16, 16, 8) clipped to (0, 0, 16, 8)
]


def prototypes() -> np.ndarray:
    protos = np.zeros((1, 32, 16, 16), np.float32)
    protos[0, 0] = 10.0  # everywhere: the mask is the box
    protos[0, 1, :8] = 10.0  # input rows < 32, i.e. frame rows < 32
    protos[0, 1, 8:] = -10.0
    protos[0, 2, :, :13] = 10.0  # input columns < 52, i.e. frame columns < 104
    protos[0, 2, :, 13:] = -10.0
    return protos


def yolo_model(path, metadata=None, input_shape=(1, 3, 64, 64)):
    detections = np.stack(ANCHORS, axis=1)[None]  # (1, 39, 7)
    return constant_outputs_model(path, {"output0": detections, "output1": prototypes()}, input_shape, metadata)


@pytest.fixture()
def yolo_path(tmp_path):
    return yolo_model(tmp_path / "yolo.onnx", {"names": NAMES_3})


def frame(hw=FRAME_HW):
    return np.zeros(hw + (3,), np.uint8)


def summary(detections):
    return [(d.class_name, d.class_id, round(d.score, 6), d.box_xyxy_px) for d in detections]


def test_letterbox_of_a_wide_frame_pads_top_and_bottom():
    box = Letterbox.fit(FRAME_HW, (64, 64))
    assert (box.scale_x, box.scale_y, box.pad_left_px, box.pad_top_px) == (0.5, 0.5, 0, 16)
    padded = box.apply(np.full(FRAME_HW + (3,), 7, np.uint8))
    assert padded.shape == (64, 64, 3)
    assert (padded[:16] == 114).all() and (padded[48:] == 114).all() and (padded[16:48] == 7).all()


def test_yolo_boxes_classes_and_scores_after_unletterboxing(yolo_path):
    seg = Segmenter(yolo_path, SegmenterConfig(providers=("cpu",), class_map=IGNORE_PERSON))
    assert seg.layout.decoder == "yolo" and seg.input_size_px == (64, 64)
    assert seg.roles == {0: "trunk", 1: "post", 2: "ignored"}
    assert summary(seg.segment(frame())) == [
        ("trunk", 0, 0.9, (16.0, 16.0, 48.0, 48.0)),
        ("post", 1, 0.85, (18.0, 16.0, 50.0, 48.0)),
        ("trunk", 0, 0.6, (80.0, 24.0, 120.0, 40.0)),
        ("trunk", 0, 0.5, (0.0, 0.0, 16.0, 8.0)),
    ]


def test_class_agnostic_nms_lets_the_trunk_suppress_the_overlapping_post(yolo_path):
    seg = Segmenter(yolo_path, SegmenterConfig(providers=("cpu",), class_map=IGNORE_PERSON, class_agnostic_nms=True))
    assert [(d.class_name, round(d.score, 6)) for d in seg.segment(frame())] == [
        ("trunk", 0.9), ("trunk", 0.6), ("trunk", 0.5)]


def test_looser_iou_threshold_keeps_the_overlapping_same_class_box(yolo_path):
    seg = Segmenter(yolo_path, SegmenterConfig(providers=("cpu",), class_map=IGNORE_PERSON, iou_threshold=0.9))
    scores = [round(d.score, 6) for d in seg.segment(frame()) if d.class_name == "trunk"]
    assert scores == [0.9, 0.8, 0.6, 0.5]


@pytest.mark.parametrize("threshold, expected_scores", [
    (0.1, [0.9, 0.85, 0.6, 0.5, 0.2]),
    (0.55, [0.9, 0.85, 0.6]),
    (0.6, [0.9, 0.85]),  # a score equal to the threshold is dropped
])
def test_score_threshold(yolo_path, threshold, expected_scores):
    seg = Segmenter(yolo_path, SegmenterConfig(providers=("cpu",), class_map=IGNORE_PERSON, score_threshold=threshold))
    assert [round(d.score, 6) for d in seg.segment(frame())] == expected_scores


def test_max_detections_keeps_the_best(yolo_path):
    seg = Segmenter(yolo_path, SegmenterConfig(providers=("cpu",), class_map=IGNORE_PERSON, max_detections=2))
    assert [round(d.score, 6) for d in seg.segment(frame())] == [0.9, 0.85]


def test_yolo_mask_is_the_box_when_the_prototype_is_positive_everywhere(yolo_path):
    seg = Segmenter(yolo_path, SegmenterConfig(providers=("cpu",), class_map=IGNORE_PERSON))
    trunk, _, _, clipped = seg.segment(frame())
    expected = np.zeros(FRAME_HW, bool)
    expected[16:48, 16:48] = True
    assert trunk.mask.shape == FRAME_HW and trunk.mask.dtype == bool
    assert np.array_equal(trunk.mask, expected)
    expected_clipped = np.zeros(FRAME_HW, bool)
    expected_clipped[0:8, 0:16] = True
    assert np.array_equal(clipped.mask, expected_clipped)
    assert not trunk.mask.flags.writeable


def test_yolo_mask_is_upsampled_through_the_letterbox(yolo_path):
    """Prototype 1 changes sign at input row 32 = frame row 32; prototype 2 at frame column 104."""
    seg = Segmenter(yolo_path, SegmenterConfig(providers=("cpu",), class_map=IGNORE_PERSON))
    _, post, far_trunk, _ = seg.segment(frame())
    expected = np.zeros(FRAME_HW, bool)
    expected[16:32, 18:50] = True
    assert np.array_equal(post.mask, expected)
    expected = np.zeros(FRAME_HW, bool)
    expected[24:40, 80:104] = True
    assert np.array_equal(far_trunk.mask, expected)
    assert far_trunk.mask_area_px == 16 * 24


def test_yolo_on_a_frame_of_another_size_scales_boxes_by_its_own_factor(yolo_path):
    # 256 x 64: scale 0.25, 24 px of padding above -> frame (x, y) = (4x, 4(y - 24))
    seg = Segmenter(yolo_path, SegmenterConfig(providers=("cpu",), class_map=IGNORE_PERSON))
    best = seg.segment(frame((64, 256)))[0]
    assert best.box_xyxy_px == (32.0, 0.0, 96.0, 64.0)  # input (8, 24, 24, 40)


def test_class_map_by_id_wins_over_the_model_names(yolo_path):
    seg = Segmenter(yolo_path, SegmenterConfig(providers=("cpu",), class_map={"person": "ignored", 1: "ignored"}))
    assert {d.class_name for d in seg.segment(frame())} == {"trunk"}


def test_class_map_without_model_names(tmp_path):
    path = yolo_model(tmp_path / "nameless.onnx")
    seg = Segmenter(path, SegmenterConfig(providers=("cpu",), class_map={0: "post", 1: "trunk", 2: "ignored"}))
    assert [(d.class_name, d.class_id) for d in seg.segment(frame())] == [
        ("post", 0), ("trunk", 1), ("post", 0), ("post", 0)]


def test_an_unmapped_model_class_is_refused(tmp_path, yolo_path):
    with pytest.raises(ModelError, match=r"model class 2 'person' has no entry in the class map"):
        Segmenter(yolo_path, SegmenterConfig(providers=("cpu",)))
    with pytest.raises(ModelError, match=r"model class 0 \(unnamed"):
        Segmenter(yolo_model(tmp_path / "nameless.onnx"), SegmenterConfig(providers=("cpu",)))


def test_malformed_names_metadata_is_refused(tmp_path):
    path = yolo_model(tmp_path / "bad_names.onnx", {"names": "trunk, post"})
    with pytest.raises(ModelError, match="metadata entry 'names'"):
        Segmenter(path, SegmenterConfig(providers=("cpu",)))


def test_dynamic_input_size_comes_from_the_settings(tmp_path):
    path = yolo_model(tmp_path / "dynamic.onnx", {"names": NAMES_3}, input_shape=("batch", 3, "height", "width"))
    seg = Segmenter(path, SegmenterConfig(providers=("cpu",), class_map=IGNORE_PERSON, input_size_px=(64, 64)))
    assert seg.input_size_px == (64, 64)
    assert seg.segment(frame())[0].box_xyxy_px == (16.0, 16.0, 48.0, 48.0)
    assert Segmenter(path, SegmenterConfig(providers=("cpu",), class_map=IGNORE_PERSON)).input_size_px == (640, 640)


def dynamic_yolo_model(path, metadata):
    """Like an Ultralytics dynamic export: output0 is [batch, <symbol>, anchors], so the class
    count is unknown until a run (the Reshape's target shape depends on the input's shape)."""
    detections = np.stack(ANCHORS, axis=1)[None]

    def constant(name, array):
        return helper.make_node("Constant", [], [name], value=numpy_helper.from_array(array))

    nodes = [
        constant("flat", detections.ravel()),
        constant("target", np.array(detections.shape, np.int64)),
        constant("zero", np.array(0, np.int64)),
        constant("start", np.array([0], np.int64)),
        constant("end", np.array([3], np.int64)),
        constant("output1", prototypes()),
        helper.make_node("Shape", ["images"], ["input_shape"]),
        helper.make_node("Slice", ["input_shape", "start", "end"], ["three_dims"]),
        helper.make_node("Mul", ["three_dims", "zero"], ["no_dims"]),
        helper.make_node("Add", ["no_dims", "target"], ["shape"]),
        helper.make_node("Reshape", ["flat", "shape"], ["output0"]),
    ]
    inputs = [helper.make_tensor_value_info("images", TensorProto.FLOAT, ["batch", 3, "height", "width"])]
    outputs = [helper.make_tensor_value_info("output0", TensorProto.FLOAT, ["batch", "channels", "anchors"]),
               helper.make_tensor_value_info("output1", TensorProto.FLOAT, ["batch", 32, "mask_h", "mask_w"])]
    return save_model(path, nodes, inputs, outputs, metadata)


def test_dynamic_class_count_and_input_size_from_the_metadata(tmp_path):
    path = dynamic_yolo_model(tmp_path / "dynamic.onnx", {"names": NAMES_3, "imgsz": "[64, 64]"})
    seg = Segmenter(path, SegmenterConfig(providers=("cpu",), class_map=IGNORE_PERSON))
    assert seg.input_size_px == (64, 64) and seg.layout.num_classes == 3
    assert [d.box_xyxy_px for d in seg.segment(frame())][:2] == [(16.0, 16.0, 48.0, 48.0), (18.0, 16.0, 50.0, 48.0)]


def test_dynamic_class_count_must_match_the_names(tmp_path):
    path = dynamic_yolo_model(tmp_path / "dynamic.onnx", {"names": "{0: 'trunk', 1: 'post'}", "imgsz": "[64, 64]"})
    with pytest.raises(ModelError, match=r"metadata names classes \[0, 1\], but its output has 3 classes"):
        Segmenter(path, SegmenterConfig(providers=("cpu",)))


def test_dynamic_yolo_input_must_be_a_stride_multiple(tmp_path):
    path = dynamic_yolo_model(tmp_path / "dynamic.onnx", {"names": NAMES_3, "stride": "32"})
    with pytest.raises(ModelError, match=r"80x96 px is not a multiple of the model's stride \(32 px\)"):
        Segmenter(path, SegmenterConfig(providers=("cpu",), class_map=IGNORE_PERSON, input_size_px=(80, 96)))


def test_settings_cannot_resize_a_fixed_input(yolo_path):
    with pytest.raises(ModelError, match=r"fixed at 64x64 px.*input_size_px"):
        Segmenter(yolo_path, SegmenterConfig(providers=("cpu",), class_map=IGNORE_PERSON, input_size_px=(128, 128)))


# ---- the project's semantic head --------------------------------------------------------------

def one_hot_logits(cells: dict[int, tuple[slice, slice]], shape=(16, 16), level=5.0) -> np.ndarray:
    """[1, 3, h, w] logits: `level` in the class's cells, background elsewhere."""
    logits = np.zeros((1, 3) + shape, np.float32)
    logits[0, 0] = level
    for class_id, (rows, cols) in cells.items():
        logits[0, :, rows, cols] = 0.0
        logits[0, class_id, rows, cols] = level
    return logits


def constant_semantic_model(path):
    logits = one_hot_logits({1: (slice(8, 12), slice(2, 6)), 2: (slice(4, 6), slice(10, 14))})
    logits[0, :, 6, 0] = 0.0, 5.0, 0.0  # a one-cell trunk blob: 8x8 frame px before rounding
    return constant_outputs_model(path, {"logits": logits})


def test_semantic_head_components_boxes_and_classes(tmp_path):
    path = constant_semantic_model(tmp_path / "sem.onnx")
    seg = Segmenter(path, SegmenterConfig(providers=("cpu",), min_area_px=100))
    assert seg.layout.decoder == "semantic"
    assert seg.roles == {0: "ignored", 1: "trunk", 2: "post"}
    trunk, post = seg.segment(frame())
    # trunk cells rows 8..11, cols 2..5 -> input rows 32..48, cols 8..24 -> frame rows 32..64, cols 16..48
    assert (trunk.class_name, trunk.class_id, trunk.box_xyxy_px) == ("trunk", 1, (16.0, 32.0, 48.0, 64.0))
    # post cells rows 4..5, cols 10..13 -> input rows 16..24, cols 40..56 -> frame rows 0..16, cols 80..112
    assert (post.class_name, post.class_id, post.box_xyxy_px) == ("post", 2, (80.0, 0.0, 112.0, 16.0))
    assert not trunk.mask[:32].any() and trunk.mask[32:, 16:48].mean() > 0.95
    assert trunk.mask_area_px <= 32 * 32 and post.mask_area_px <= 32 * 16
    inner_probability = np.exp(5.0) / (np.exp(5.0) + 2.0)
    assert 0.7 < post.score < inner_probability


def test_semantic_min_area_drops_small_blobs(tmp_path):
    path = constant_semantic_model(tmp_path / "sem.onnx")
    detections = Segmenter(path, SegmenterConfig(providers=("cpu",), min_area_px=30)).segment(frame())
    blobs = [d for d in detections if d.box_xyxy_px == (0.0, 16.0, 8.0, 24.0)]
    assert len(detections) == 3 and len(blobs) == 1 and 30 <= blobs[0].mask_area_px < 64


def colour_to_logits_model(path, pool: int):
    """logits = (0.5, R, G), average-pooled by `pool`: red pixels are trunk, green ones post."""
    ints = {"s0": [0], "s1": [1], "s2": [2], "axis1": [1]}
    floats = {"zero": 0.0, "half": 0.5}
    nodes = [helper.make_node("Constant", [], [k], value=numpy_helper.from_array(np.array(v, np.int64)))
             for k, v in ints.items()]
    nodes += [helper.make_node("Constant", [], [k], value=numpy_helper.from_array(np.array(v, np.float32)))
              for k, v in floats.items()]
    nodes += [
        helper.make_node("Slice", ["images", "s0", "s1", "axis1"], ["red"]),
        helper.make_node("Slice", ["images", "s1", "s2", "axis1"], ["green"]),
        helper.make_node("Mul", ["red", "zero"], ["zeros"]),
        helper.make_node("Add", ["zeros", "half"], ["background"]),
        helper.make_node("Concat", ["background", "red", "green"], ["logits_full" if pool > 1 else "logits"], axis=1),
    ]
    if pool > 1:
        nodes.append(helper.make_node("AveragePool", ["logits_full"], ["logits"], kernel_shape=[pool, pool],
                                      strides=[pool, pool]))
    side = 128 // pool
    inputs = [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 128, 128])]
    outputs = [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, 3, side, side])]
    return save_model(path, nodes, inputs, outputs)


def coloured_frame() -> np.ndarray:
    """256 x 128 frame: a red rectangle (64..128, 32..96) and a green one (160..224, 64..96)."""
    image = np.zeros((128, 256, 3), np.uint8)
    image[32:96, 64:128] = (255, 0, 0)
    image[64:96, 160:224] = (0, 255, 0)
    return image


@pytest.mark.parametrize("pool", [1, 2])
def test_semantic_head_at_full_and_half_resolution(tmp_path, pool):
    seg = Segmenter(colour_to_logits_model(tmp_path / f"colour{pool}.onnx", pool), SegmenterConfig(providers=("cpu",)))
    trunk, post = sorted(seg.segment(coloured_frame()), key=lambda d: d.class_id)
    assert (trunk.class_name, trunk.box_xyxy_px) == ("trunk", (64.0, 32.0, 128.0, 96.0))
    assert (post.class_name, post.box_xyxy_px) == ("post", (160.0, 64.0, 224.0, 96.0))
    assert trunk.mask[34:94, 66:126].all() and not trunk.mask[:, :64].any() and not trunk.mask[:, 128:].any()


def test_bgr_frames_are_converted(tmp_path):
    seg = Segmenter(colour_to_logits_model(tmp_path / "colour.onnx", 1), SegmenterConfig(providers=("cpu",)))
    bgr = coloured_frame()[:, :, ::-1].copy()
    as_bgr = sorted(seg.segment(bgr, is_bgr=True), key=lambda d: d.class_id)
    assert [(d.class_name, d.box_xyxy_px) for d in as_bgr] == [
        ("trunk", (64.0, 32.0, 128.0, 96.0)), ("post", (160.0, 64.0, 224.0, 96.0))]
    as_rgb = seg.segment(bgr)  # red and blue swapped: the red rectangle is blue, no trunk
    assert [d.class_name for d in as_rgb] == ["post"]


def test_semantic_head_with_names_metadata(tmp_path):
    logits = one_hot_logits({1: (slice(8, 12), slice(2, 6)), 2: (slice(4, 6), slice(10, 14))})
    path = constant_outputs_model(tmp_path / "named.onnx", {"logits": logits},
                                  metadata={"names": "{0: 'background', 1: 'post', 2: 'weed'}"})
    seg = Segmenter(path, SegmenterConfig(providers=("cpu",), class_map={"weed": "ignored"}))
    assert [(d.class_name, d.class_id) for d in seg.segment(frame())] == [("post", 1)]


# ---- models the segmenter must refuse, and frames it must refuse -----------------------------

def assert_clear(error: SeeTreeError, *words: str) -> None:
    message = str(error)
    assert "\n" not in message and "Traceback" not in message and error.__cause__ is None
    for word in words:
        assert word in message


def test_missing_model_file(tmp_path):
    with pytest.raises(ModelError) as caught:
        Segmenter(tmp_path / "nowhere.onnx")
    assert_clear(caught.value, str(tmp_path / "nowhere.onnx"), "no such file", "copy")


def test_corrupt_model_file(tmp_path):
    path = tmp_path / "corrupt.onnx"
    path.write_bytes(np.random.default_rng(3).integers(0, 256, 2000, dtype=np.uint8).tobytes())
    with pytest.raises(ModelError) as caught:
        Segmenter(path, SegmenterConfig(providers=("cpu",)))
    assert_clear(caught.value, str(path), "cannot load it as an ONNX model", "re-export")


def test_truncated_model_file(tmp_path, yolo_path):
    path = tmp_path / "truncated.onnx"
    path.write_bytes(yolo_path.read_bytes()[:300])
    with pytest.raises(ModelError, match="cannot load it as an ONNX model"):
        Segmenter(path, SegmenterConfig(providers=("cpu",)))


def test_empty_model_file_and_directory(tmp_path):
    (tmp_path / "empty.onnx").write_bytes(b"")
    with pytest.raises(ModelError, match=r"empty \(0 bytes\)"):
        Segmenter(tmp_path / "empty.onnx")
    with pytest.raises(ModelError, match="is a directory"):
        Segmenter(tmp_path)


@pytest.mark.parametrize("arrays, words", [
    ({"output0": np.zeros((1, 36, 5)), "output1": np.zeros((1, 32, 16, 16))}, "a YOLO segmentation head gives"),
    ({"boxes": np.zeros((1, 300, 6))}, "no decoder understands"),
    ({"output0": np.zeros((1, 39, 5)), "output1": np.zeros((1, 16, 16, 16))}, "no decoder understands"),
    ({"a": np.zeros((1, 3, 8, 8)), "b": np.zeros((1, 3, 8, 8))}, "no decoder understands"),
    ({"logits": np.zeros((1, 1, 16, 16))}, "C >= 2"),
])
def test_output_shapes_no_decoder_handles(tmp_path, arrays, words):
    path = constant_outputs_model(tmp_path / "odd.onnx", arrays)
    with pytest.raises(ModelError) as caught:
        Segmenter(path, SegmenterConfig(providers=("cpu",)))
    assert_clear(caught.value, str(path), words, "outputs:")


def test_decoder_forced_by_settings_must_match(yolo_path):
    with pytest.raises(ModelError, match="exactly one"):
        Segmenter(yolo_path, SegmenterConfig(providers=("cpu",), decoder="semantic", class_map=IGNORE_PERSON))


@pytest.mark.parametrize("input_shape, input_type, words", [
    ((1, 4, 64, 64), TensorProto.FLOAT, "[1, 3, height, width]"),
    ((2, 3, 64, 64), TensorProto.FLOAT, "[1, 3, height, width]"),
    ((1, 3, 64, "w"), TensorProto.FLOAT, "one fixed and one dynamic side"),
    ((1, 3, 64, 64), TensorProto.UINT8, "float or float16"),
])
def test_inputs_the_segmenter_cannot_feed(tmp_path, input_shape, input_type, words):
    path = constant_outputs_model(tmp_path / "in.onnx", {"logits": one_hot_logits({})}, input_shape,
                                  input_type=input_type)
    with pytest.raises(ModelError) as caught:
        Segmenter(path, SegmenterConfig(providers=("cpu",)))
    assert_clear(caught.value, str(path), words)


class WrongShapeSession:
    """Stands in for a session whose run returns other shapes than the model declares (a
    dynamic dimension resolving badly): onnxruntime returns whatever the graph computes."""

    def __init__(self, *arrays: np.ndarray) -> None:
        self.arrays = [a.astype(np.float32) for a in arrays]

    def run(self, output_names, feeds):
        return self.arrays


@pytest.mark.parametrize("arrays, words", [
    ((np.zeros((1, 2, 16, 16)),), "logits [1, 2, 16, 16]"),
    ((np.zeros((1, 3, 0, 0)),), "logits [1, 3, 0, 0]"),
])
def test_semantic_outputs_of_the_wrong_shape_fail_at_run_time(tmp_path, arrays, words):
    path = constant_outputs_model(tmp_path / "sem.onnx", {"logits": one_hot_logits({})})
    seg = Segmenter(path, SegmenterConfig(providers=("cpu",)))
    seg._session = WrongShapeSession(*arrays)
    with pytest.raises(ModelError) as caught:
        seg.segment(frame())
    assert_clear(caught.value, str(path), words, "semantic decoder cannot read")


def test_yolo_outputs_of_the_wrong_shape_fail_at_run_time(yolo_path):
    seg = Segmenter(yolo_path, SegmenterConfig(providers=("cpu",), class_map=IGNORE_PERSON))
    seg._session = WrongShapeSession(np.zeros((1, 39, 7)), np.zeros((1, 16, 16, 16)))
    with pytest.raises(ModelError) as caught:
        seg.segment(frame())
    assert_clear(caught.value, "output1 [1, 16, 16, 16]", "yolo decoder cannot read")


def test_inference_failure_is_a_model_error(yolo_path):
    class FailingSession:
        def run(self, output_names, feeds):
            raise RuntimeError("[ONNXRuntimeError] : 6 : RUNTIME_EXCEPTION : CUDA out of memory")

    seg = Segmenter(yolo_path, SegmenterConfig(providers=("cpu",), class_map=IGNORE_PERSON))
    seg._session = FailingSession()
    with pytest.raises(ModelError) as caught:
        seg.segment(frame())
    assert_clear(caught.value, "inference failed on CPUExecutionProvider: CUDA out of memory")


@pytest.mark.parametrize("image, words", [
    (np.zeros((0, 128, 3), np.uint8), "empty"),
    (np.zeros((64, 0, 3), np.uint8), "empty"),
    (np.zeros((64, 128), np.uint8), "not (height, width, 3)"),
    (np.zeros((64, 128, 4), np.uint8), "cv2.cvtColor"),
    (np.zeros((64, 128, 3), np.float32), "dtype float32"),
    (np.zeros(100, np.uint8), "not (height, width, 3)"),
    ([[0, 0, 0]], "numpy array"),
])
def test_frames_the_segmenter_refuses(yolo_path, image, words):
    seg = Segmenter(yolo_path, SegmenterConfig(providers=("cpu",), class_map=IGNORE_PERSON))
    with pytest.raises(FrameError) as caught:
        seg.segment(image, source="recording r1.bag frame 12")
    assert_clear(caught.value, "recording r1.bag frame 12", words)


@pytest.mark.parametrize("settings, key", [
    ({"providers": ("tensorrt", "tpu")}, "providers"),
    ({"providers": ()}, "providers"),
    ({"providers": ("cpu", "cpu")}, "providers"),
    ({"decoder": "detr"}, "decoder"),
    ({"score_threshold": 1.5}, "score_threshold"),
    ({"class_map": {"trunk": "tree"}}, "class_map"),
    ({"class_map": {1.5: "trunk"}}, "class_map"),
    ({"input_size_px": (640,)}, "input_size_px"),
    ({"min_area_px": 0}, "min_area_px"),
])
def test_bad_settings_name_the_key(settings, key):
    with pytest.raises(ConfigError, match=f"key '{key}'"):
        SegmenterConfig(source="appliance.toml", **settings)
