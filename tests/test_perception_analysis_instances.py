"""width-analysis ground truth from the simulator's `instances` list: which trunks count, per class."""

from __future__ import annotations

import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from seetree_appliance.perception import analysis
from seetree_appliance.perception.width.params import EdgeFilterParams

W, H = 848, 480


def instance(iid, cls, x, depth, width=0.08):
    return {"instance_id": iid, "class": cls, "width_m": width, "x_position_px": x, "depth_m": depth,
            "pixel_count": 1}


def bar_mask(bars):
    """16-bit instance mask with vertical bars {id: (u0, u1)} over rows 100..479."""
    mask = np.zeros((H, W), np.uint16)
    for iid, (u0, u1) in bars.items():
        mask[100:, u0:u1] = iid
    return mask


def test_instances_replace_the_scalar_target_and_keep_their_classes(tmp_path):
    p = tmp_path / "a.json"
    p.write_text(json.dumps({"ground_truth_width": 0.08, "x_position_in_image": 400,
                             "instances": [instance(1, "tree", 400.5, 1.1), instance(2, "post", 700.0, 1.2, 0.1),
                                           instance(3, "tree", 100.0, 3.6, 0.05)]}))
    gt = analysis.read_ground_truth(p)
    assert gt.classes == ("tree", "post", "tree") and gt.instance_ids == (1, 2, 3)
    assert gt.widths_m == (0.08, 0.1, 0.05) and gt.x_px == (400.5, 700.0, 100.0) and gt.depths_m == (1.1, 1.2, 3.6)


def test_the_original_scalar_layout_is_read_unchanged(tmp_path):
    p = tmp_path / "a.json"
    p.write_text(json.dumps({"ground_truth_width": 0.08, "x_position_in_image": 400}))
    gt = analysis.read_ground_truth(p)
    assert (gt.widths_m, gt.x_px, gt.depths_m, gt.classes, gt.instance_ids) == ((0.08,), (400.0,), (None,), (), ())
    assert gt.class_of(0) == "tree"


def test_a_malformed_instance_is_named(tmp_path):
    p = tmp_path / "a.json"
    p.write_text(json.dumps({"ground_truth_width": 0.08, "x_position_in_image": 400,
                             "instances": [{"instance_id": 1, "class": "tree"}]}))
    with pytest.raises(analysis.DataError, match=r"instances\[0\]"):
        analysis.read_ground_truth(p)
    p.write_text(json.dumps({"ground_truth_width": 0.08, "x_position_in_image": 400,
                             "instances": [instance(1, "bush", 1.0, 1.0)]}))
    with pytest.raises(analysis.DataError, match="bush"):
        analysis.read_ground_truth(p)


def test_silhouette_flags_follow_the_border_and_the_edge_filter_rule():
    zone = int(EdgeFilterParams().edge_fraction * W)  # 42 px
    mask = bar_mask({1: (400, 450),             # central
                     2: (0, 30),                # cut by the left border
                     3: (5, 60),                # inside, but 37 of its 55 columns in the edge zone
                     4: (W - zone - 47, W - zone + 3),  # inside, 3 of 50 columns (6 %) in the zone
                     5: (W - 30, W)})           # cut by the right border
    inside, measurable = analysis.silhouette_flags(mask, [1, 2, 3, 4, 5, 9])
    assert inside == (True, False, True, True, False, False)
    assert measurable == (True, False, False, True, False, False)  # id 9 is not in the mask
    # the rule is the edge filter's own: a looser filter counts the near-edge trunk
    _, loose = analysis.silhouette_flags(mask, [3], EdgeFilterParams(max_fraction_in_edge=0.8))
    assert loose == (True,)


def write_frame(root, name, record, mask):
    for sub in ("rgb", "depth", "data", "masks"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(root / "rgb" / f"{name}.png"), np.zeros((H, W, 3), np.uint8))
    cv2.imwrite(str(root / "depth" / f"{name}.png"), np.full((H, W), 1000, np.uint16))
    cv2.imwrite(str(root / "masks" / f"{name}.png"), mask)
    (root / "data" / f"{name}.json").write_text(json.dumps(record))


def test_analyse_counts_measurable_near_trees_and_reports_the_rest_beside(tmp_path):
    record = {"ground_truth_width": 0.08, "x_position_in_image": 425,
              "instances": [instance(1, "tree", 425.0, 1.0),       # measurable, found
                            instance(2, "tree", 15.0, 1.0),        # cut by the border: not measurable
                            instance(3, "tree", 32.5, 1.0),        # inside the frame, in the edge zone
                            instance(4, "tree", 600.0, 1.2),       # measurable, missed
                            instance(5, "tree", 300.0, 3.5),       # beyond 2 m: never counted
                            instance(6, "post", 700.0, 1.1, 0.1)]}  # measurable post, found
    mask = bar_mask({1: (400, 450), 2: (0, 30), 3: (5, 60), 4: (580, 620), 5: (295, 305), 6: (660, 740)})
    write_frame(tmp_path, "000000", record, mask)
    trunks = [SimpleNamespace(x_px=427.0, width_m=0.082, class_name="trunk"),
              SimpleNamespace(x_px=33.0, width_m=0.07, class_name="trunk"),
              SimpleNamespace(x_px=698.0, width_m=0.097, class_name="post")]
    results = analysis.analyse(tmp_path, lambda rgb, depth, src: SimpleNamespace(trunks=trunks))
    (r,) = results
    assert r.near == (True, True, True, True, False, True)
    assert r.inside_frame == (True, False, True, True, False, True)
    assert r.counted == (True, False, False, True, False, True)
    s = analysis.summarize(results)
    assert (s["ground_truth_trunks"], s["matched"], s["recall"]) == (2, 1, 0.5)
    assert s["mean_width_error_mm"] == pytest.approx(2.0)
    assert s["mean_x_error_px"] == pytest.approx(2.0)
    assert (s["ground_truth_trunks_inside_frame"], s["matched_inside_frame"]) == (3, 2)
    assert (s["ground_truth_trunks_all_near"], s["matched_all_near"]) == (4, 3)  # the cut one matches x 33
    assert (s["ground_truth_posts"], s["matched_posts"], s["recall_posts"]) == (1, 1, 1.0)
    assert s["mean_width_error_mm_posts"] == pytest.approx(3.0)
    out = tmp_path / "images.csv"
    analysis.write_csv(results, out)
    assert "tree;tree;tree;tree;tree;post" in out.read_text()


def test_without_the_mask_file_every_near_instance_counts(tmp_path):
    record = {"ground_truth_width": 0.08, "x_position_in_image": 425,
              "instances": [instance(1, "tree", 425.0, 1.0), instance(2, "tree", 15.0, 1.0),
                            instance(3, "tree", 300.0, 3.5)]}
    write_frame(tmp_path, "000000", record, bar_mask({}))
    (tmp_path / "masks" / "000000.png").unlink()
    results = analysis.analyse(tmp_path, lambda rgb, depth, src: SimpleNamespace(trunks=[]))
    assert results[0].counted == (True, True, False)
    assert analysis.summarize(results)["ground_truth_trunks"] == 2


def test_the_scalar_layout_summary_has_no_per_class_extras():
    gt = analysis.GroundTruth((0.08,), (100.0,), (None,))
    results = [analysis.ImageResult("a", 1.0, (0.081,), (101.0,), ("trunk",), gt.widths_m, gt.x_px,
                                    (True,), (0.081,), (101.0,))]
    s = analysis.summarize(results)
    assert s["recall"] == 1.0 and "recall_all_near" not in s and "recall_posts" not in s
