"""`seetree perceive` end to end: files on disk -> segmenter -> width pipeline -> table, JSON, picture."""

from __future__ import annotations

import json

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from seetree_appliance.cli import main
from seetree_appliance.perception.width import D435_COLOUR_848x480

INTR = D435_COLOUR_848x480
H, W = INTR.height_px, INTR.width_px
DIAMETER_M, X_M, Z_M = 0.08, 0.10, 1.2


def red_is_trunk_model(path):
    """Semantic head: logits = 10 (0.5, R, G) on a 480x864 input, so an 848x480 frame is only padded.
    The factor 10 makes red pixels confident trunk (p > 0.99), above the pipeline's score floor."""
    ints = {"s0": [0], "s1": [1], "s2": [2], "axis1": [1]}
    nodes = [helper.make_node("Constant", [], [k], value=numpy_helper.from_array(np.array(v, np.int64)))
             for k, v in ints.items()]
    nodes += [helper.make_node("Constant", [], [k], value=numpy_helper.from_array(np.array(v, np.float32)))
              for k, v in {"zero": 0.0, "half": 0.5, "ten": 10.0}.items()]
    nodes += [helper.make_node("Slice", ["images", "s0", "s1", "axis1"], ["red"]),
              helper.make_node("Slice", ["images", "s1", "s2", "axis1"], ["green"]),
              helper.make_node("Mul", ["red", "zero"], ["zeros"]),
              helper.make_node("Add", ["zeros", "half"], ["background"]),
              helper.make_node("Concat", ["background", "red", "green"], ["unit_logits"], axis=1),
              helper.make_node("Mul", ["unit_logits", "ten"], ["logits"])]
    graph = helper.make_graph(nodes, "red_is_trunk",
                              [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 480, 864])],
                              [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, 3, 480, 864])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    onnx.save(model, str(path))
    return path


def cylinder_frame(x_m: float = X_M, diameter_m: float = DIAMETER_M, z_m: float = Z_M):
    """A red vertical cylinder ray-traced in front of a grey background beyond 4 m: (rgb, depth
    in mm, the image x of its axis)."""
    u = (np.arange(W) + 0.5 - INTR.cx_px) / INTR.fx_px
    along = u * x_m + z_m
    norm2 = u * u + 1.0
    disc = along**2 - norm2 * (x_m**2 + z_m**2 - (diameter_m / 2) ** 2)
    hit = disc > 0
    z_hit = (along - np.sqrt(np.where(hit, disc, 0.0))) / norm2
    depth = np.full((H, W), 4500, np.uint16)
    rgb = np.full((H, W, 3), 70, np.uint8)
    depth[40:, hit] = np.round(z_hit[hit] * 1000).astype(np.uint16)
    rgb[40:, hit] = (255, 0, 0)
    return rgb, depth, INTR.cx_px + INTR.fx_px * x_m / z_m


def write_frame(tmp_path):
    rgb, depth, _ = cylinder_frame()
    cv2.imwrite(str(tmp_path / "rgb.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "depth.png"), depth)
    return tmp_path / "rgb.png", tmp_path / "depth.png"


def test_perceive_prints_the_trunk_and_writes_json_and_a_picture(tmp_path, capsys):
    rgb, depth = write_frame(tmp_path)
    model = red_is_trunk_model(tmp_path / "m.onnx")
    out_png, out_json = tmp_path / "vis.png", tmp_path / "det.json"
    rc = main(["perceive", "--rgb", str(rgb), "--depth", str(depth), "--model", str(model), "--providers", "cpu",
               "--out", str(out_png), "--json", str(out_json)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "1 trunk(s) kept" in text and "CPUExecutionProvider" in text
    (trunk,) = json.loads(out_json.read_text())["trunks"]
    assert trunk["class"] == "trunk"
    assert trunk["width_m"] == pytest.approx(DIAMETER_M, abs=Z_M / INTR.fx_px * 1.5)  # within 1.5 px
    assert trunk["camera_x_m"] == pytest.approx(X_M, abs=0.01)
    assert trunk["camera_z_m"] == pytest.approx(Z_M, abs=0.01)
    picture = cv2.imread(str(out_png))
    assert picture is not None and picture.shape == (H, W, 3)


def test_perceive_refuses_depth_that_is_not_aligned_to_colour(tmp_path, capsys):
    rgb, _ = write_frame(tmp_path)
    small = tmp_path / "small_depth.png"
    cv2.imwrite(str(small), np.zeros((240, 424), np.uint16))
    rc = main(["perceive", "--rgb", str(rgb), "--depth", str(small), "--model", str(tmp_path / "m.onnx")])
    assert rc != 0
    err = capsys.readouterr().err
    assert "small_depth.png" in err and "aligned" in err and "Traceback" not in err


def test_perceive_refuses_an_8_bit_depth_preview(tmp_path, capsys):
    rgb, _ = write_frame(tmp_path)
    preview = tmp_path / "preview.png"
    cv2.imwrite(str(preview), np.zeros((H, W, 3), np.uint8))
    rc = main(["perceive", "--rgb", str(rgb), "--depth", str(preview)])
    assert rc != 0
    assert "16-bit" in capsys.readouterr().err


def test_perceive_with_a_missing_model_names_the_file(tmp_path, capsys):
    rgb, depth = write_frame(tmp_path)
    rc = main(["perceive", "--rgb", str(rgb), "--depth", str(depth), "--model", str(tmp_path / "none.onnx")])
    assert rc != 0
    err = capsys.readouterr().err
    assert "none.onnx" in err and "Traceback" not in err
