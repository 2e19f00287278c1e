"""tools/merge_eval_json.py: the paper's tables from a full run with some modes rerun."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from merge_eval_json import main  # noqa: E402


def _row(odometry, scenario, accuracy, distance=None):
    return {"odometry": odometry, "scenario": scenario, "trials": 20, "accuracy": accuracy,
            "distance_mean_m": distance, "distance_sd_m": None if distance is None else 1.0}


def test_later_files_win_their_cells_and_the_rest_is_kept(tmp_path, capsys):
    full = tmp_path / "full.json"
    rerun = tmp_path / "rerun.json"
    full.write_text(json.dumps({"results": [_row("wheel", "in_row_900", 0.95, 6.0), _row("gnss", "in_row_900", 0.90, 7.0),
                                            _row("gnss", "turns", 0.85)]}))
    rerun.write_text(json.dumps({"results": [_row("gnss", "in_row_900", 1.0, 6.5)]}))
    out = tmp_path / "merged.json"
    assert main([str(full), str(rerun), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| Wheel | 20 | 0.950 |" in text and "| GNSS | 20 | 1.000 |" in text and "0.900" not in text
    assert f"in_row_900 gnss: {rerun}" in text and f"turns gnss: {full}" in text
    merged = {(r["odometry"], r["scenario"]): r["accuracy"] for r in json.loads(out.read_text())["results"]}
    assert merged == {("wheel", "in_row_900"): 0.95, ("gnss", "in_row_900"): 1.0, ("gnss", "turns"): 0.85}


def test_a_file_that_is_not_eval_json_is_named(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{\"rows\": []}")
    assert main([str(bad)]) == 2
    assert str(bad) in capsys.readouterr().err
