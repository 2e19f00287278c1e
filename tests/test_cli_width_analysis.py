"""`seetree width-analysis` on a small dataset in the original's layout, with known answers."""

from __future__ import annotations

import csv
import json

import cv2
import pytest
from test_cli_perceive import DIAMETER_M, INTR, Z_M, cylinder_frame, red_is_trunk_model

from seetree_appliance.cli import main
from seetree_appliance.perception import analysis


def write_dataset(root, frames):
    for sub in ("rgb", "depth", "data"):
        (root / sub).mkdir(parents=True)
    for i, (rgb, depth, gt) in enumerate(frames):
        cv2.imwrite(str(root / "rgb" / f"{i:04d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "depth" / f"{i:04d}.png"), depth)
        (root / "data" / f"{i:04d}.json").write_text(json.dumps(gt))
    return root


def test_width_analysis_summary_matches_the_known_answers(tmp_path, capsys):
    frames = []
    for x_m in (-0.2, 0.0, 0.15):
        rgb, depth, x_px = cylinder_frame(x_m)
        frames.append((rgb, depth, {"ground_truth_width": DIAMETER_M, "x_position_in_image": x_px}))
    # A ground-truth trunk with nothing at its x: it must count as missed.
    rgb, depth, _ = cylinder_frame(0.0)
    frames.append((rgb, depth, {"ground_truth_width": [DIAMETER_M, 0.09], "x_position_in_image": [INTR.cx_px, 100.0]}))
    dataset = write_dataset(tmp_path / "ds", frames)
    model = red_is_trunk_model(tmp_path / "m.onnx")
    out = tmp_path / "res" / "summary.json"
    assert main(["width-analysis", "--dataset", str(dataset), "--model", str(model), "--providers", "cpu",
                 "--json", str(out)]) == 0
    summary = json.loads(out.read_text())
    assert summary["images"] == 4 and summary["ground_truth_trunks"] == 5 and summary["matched"] == 4
    assert summary["recall"] == pytest.approx(0.8)
    assert summary["mean_width_error_mm"] < Z_M / INTR.fx_px * 1.5 * 1e3  # within 1.5 px
    assert summary["mean_x_error_px"] < 2.0
    assert summary["ms_per_image_median"] > 0
    with open(tmp_path / "res" / "summary_images.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["image"] for r in rows] == ["0000", "0001", "0002", "0003"]
    assert rows[3]["matched_width"].endswith(";")  # the second trunk was not matched
    assert "recall 0.800" in capsys.readouterr().out


def test_ground_truth_beyond_the_recall_depth_is_not_counted():
    gt = analysis.GroundTruth((0.08, 0.08), (100.0, 400.0), (1.2, 3.5))
    results = [analysis.ImageResult("a", 1.0, (0.081,), (101.0,), ("trunk",), gt.widths_m, gt.x_px,
                                    (True, False), (0.081, None), (101.0, None))]
    s = analysis.summarize(results)
    assert (s["ground_truth_trunks"], s["matched"], s["recall"]) == (1, 1, 1.0)
    assert s["mean_width_error_mm"] == pytest.approx(1.0)


def test_match_rejects_detections_more_than_50_px_away():
    gt = analysis.GroundTruth((0.08,), (300.0,), (None,))
    assert analysis.match(gt, [351.0], [0.08]) == ([None], [None])
    assert analysis.match(gt, [349.0, 100.0], [0.07, 0.2]) == ([0.07], [349.0])


def test_a_dataset_without_its_folders_is_refused(tmp_path, capsys):
    (tmp_path / "rgb").mkdir()
    assert main(["width-analysis", "--dataset", str(tmp_path), "--json", str(tmp_path / "s.json")]) != 0
    err = capsys.readouterr().err
    assert "depth/" in err and "Traceback" not in err


def test_a_ground_truth_file_with_a_missing_field_is_named(tmp_path):
    p = tmp_path / "x.json"
    p.write_text(json.dumps({"ground_truth_width": 0.08}))
    with pytest.raises(analysis.DataError, match="x_position_in_image"):
        analysis.read_ground_truth(p)
