"""`seetree map update`: a map of a small block, a later simulated drive over a changed truth
(trees grown, two removed, one planted), and the report and updated map it gives.

The old map is the true block with exact widths. The later world: every tree 12 mm wider, two
trees of the middle row gone, one new tree in that row. The drive sees the middle row from
both its alleys (about 90 rendered frames through the shipped model, ~10 s on the 2-core
development machine); the outer rows face away from the camera and must come back untouched.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from seetree_appliance.cli import main
from seetree_appliance.orchard.generate import OrchardRecipe, generate_orchard
from seetree_appliance.orchard.geojson_io import load_map, save_map
from seetree_appliance.orchard.model import MapObject, OrchardMap
from seetree_appliance.sim.mapping_drive import MappingDriveSpec, write_mapping_drive

MODEL = Path(__file__).resolve().parents[1] / "models" / "trunks.onnx"
GROWTH_M = 0.012


@pytest.fixture(scope="module")
def later(tmp_path_factory):
    d = tmp_path_factory.mktemp("mapping_update")
    old = generate_orchard(OrchardRecipe(rows=3, trees_per_row=10, post_every=5, missing_fraction=0.0,
                                         replant_fraction=0.0, width_bias_m=0.0, width_noise_sd_m=0.0, seed=12),
                           name="old")
    old = OrchardMap.from_objects([replace(o, ground_truth_width_m=o.width_m) for o in old.objects],
                                  name="old", frame=old.frame)
    save_map(old, d / "old.geojson")
    middle = old.row_numbers[1]
    trees = [o for o in old.objects if o.row == middle and o.kind == "tree"]
    removed = {trees[2].id, trees[6].id}
    a, b = next((p, q) for p, q in zip(trees[3:], trees[4:]) if q.id == p.id + 1)  # neighbours, no post between
    planted = MapObject(999_999, "tree", middle, (a.lon_deg + b.lon_deg) / 2, (a.lat_deg + b.lat_deg) / 2, 0.05,
                        ground_truth_width_m=0.05)
    objects = [replace(o, ground_truth_width_m=o.width_m + (GROWTH_M if o.kind == "tree" else 0.0))
               for o in old.objects if o.id not in removed] + [planted]
    truth = OrchardMap.from_objects(objects, name="later", frame=old.frame)
    write_mapping_drive(truth, d / "rec", MappingDriveSpec(legs=((1, -1), (2, 1)), fps=2.0, seed=8,
                                                           model_path=str(MODEL)))
    return d, old, truth, removed, planted


def test_update_reports_growth_missing_and_new_trees_and_leaves_the_rest(later, capsys):
    d, old, truth, removed, planted = later
    out, report = d / "new.geojson", d / "update.json"
    old_bytes = (d / "old.geojson").read_bytes()
    assert main(["map", "update", "--map", str(d / "old.geojson"), "--recording", str(d / "rec"),
                 "--out", str(out), "--json", str(report)]) == 0
    printed = capsys.readouterr().out
    assert "missing 2" in printed and "new 1" in printed and "status" in printed
    assert (d / "old.geojson").read_bytes() == old_bytes  # the old map is never touched
    new = load_map(out)  # validates
    rep = json.loads(report.read_text())
    by_status: dict[str, set[int]] = {}
    for e in rep["changes"]:
        by_status.setdefault(e["status"], set()).add(e["id"])
    assert by_status.get("missing") == removed
    assert len(by_status.get("new", ())) == 1 and not by_status.get("moved")
    middle = old.row_numbers[1]
    grown = {o.id for o in old.objects if o.row == middle and o.kind == "tree" and o.id not in removed}
    assert grown <= by_status.get("changed", set())
    for e in rep["changes"]:
        if e["status"] == "changed" and e["id"] in grown:
            assert abs(e["width_change_m"] - GROWTH_M) < 0.004, e
    assert abs(rep["median_width_change_m"]["tree"] - GROWTH_M) < 0.002
    assert rep["by_kind"]["missing_trees"] == 2 and rep["by_kind"]["new_trees"] == 1
    # The new tree is in the middle row, where it was planted, with a fresh id.
    new_obj = next(o for o in new.objects if o.extra.get("new"))
    assert new_obj.row == middle and new_obj.id not in set(old.ids.tolist())
    xy = new.with_frame(truth.frame).xy_m[new.index_of_id[new_obj.id]]
    assert np.hypot(*(xy - truth.xy_m[truth.index_of_id[planted.id]])) < 0.06
    # Missing trees stay, flagged; the outer rows were not driven past and come back unchanged.
    for i in removed:
        o = new.objects[new.index_of_id[i]]
        assert o.extra["missing"] is True and o.extra["review"] is True
    for o in old.objects:
        if o.row != middle:
            assert new.objects[new.index_of_id[o.id]] == o
            assert new.objects[new.index_of_id[o.id]].extra == o.extra
    assert rep["counts"]["untouched"] == int(np.sum(old.rows != middle))
    # Seen trees got the drive's widths and stayed within a few cm of where they were.
    o_xy, n_xy = old.xy_m, new.with_frame(old.frame).xy_m
    for i in grown:
        assert np.hypot(*(n_xy[new.index_of_id[i]] - o_xy[old.index_of_id[i]])) < 0.06
        assert new.objects[new.index_of_id[i]].extra["updated"] == rep["date"]


def test_update_refuses_to_overwrite_its_input_and_drops_missing_when_asked(later, capsys):
    d, old, _, removed, _ = later
    old_path = str(d / "old.geojson")
    assert main(["map", "update", "--map", old_path, "--recording", str(d / "rec"), "--out", old_path]) == 2
    assert "is the map being updated" in capsys.readouterr().err
    assert main(["map", "update", "--map", old_path, "--recording", str(d / "rec")]) == 2
    assert "--out FILE" in capsys.readouterr().err
    out = d / "dropped.geojson"
    assert main(["map", "update", "--map", old_path, "--recording", str(d / "rec"), "--out", str(out),
                 "--drop-missing"]) == 0
    new = load_map(out)
    assert not removed & set(new.ids.tolist())
    assert "removed 2" in capsys.readouterr().out
