"""`seetree sim dataset` and `seetree sim render-bench`: files, dtypes, JSON fields, read-back, errors."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from seetree_appliance.cli import main
from seetree_appliance.errors import DataError
from seetree_appliance.sim.render import RenderConfig
from seetree_appliance.sim.render.dataset import export_dataset
from tests.conftest import make_block_map

DEMO_MAP = str(Path(__file__).resolve().parents[1] / "maps" / "demo_orchard.geojson")


def one_clean_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = [line for line in err.strip().splitlines() if line.startswith("seetree")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    assert main(["sim", "dataset", "--out", str(out), "--images", "3", "--seed", "4", "--map", DEMO_MAP,
                 "--preset", "640x480"]) == 0
    return out


def test_dataset_writes_the_original_layout_with_matching_names(exported):
    names = [f"{i:06d}" for i in range(3)]
    for sub, ext in (("rgb", "png"), ("depth", "png"), ("data", "json"), ("masks", "png")):
        assert sorted(p.name for p in (exported / sub).iterdir()) == [f"{n}.{ext}" for n in names]


def test_dataset_images_read_back_with_the_right_dtypes(exported):
    rgb = cv2.imread(str(exported / "rgb" / "000001.png"), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(exported / "depth" / "000001.png"), cv2.IMREAD_UNCHANGED)
    masks = cv2.imread(str(exported / "masks" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert rgb.dtype == np.uint8 and rgb.shape == (480, 640, 3)
    assert depth.dtype == np.uint16 and depth.shape == (480, 640)
    assert masks.dtype == np.uint16 and masks.shape == (480, 640)
    assert 0 < np.count_nonzero(depth) < depth.size and depth.max() <= 10000


def test_dataset_json_has_the_reference_fields_and_consistent_truth(exported):
    for path in sorted((exported / "data").glob("*.json")):
        record = json.loads(path.read_text())
        width, x = record["ground_truth_width"], record["x_position_in_image"]
        assert isinstance(width, float) and 0.02 < width < 0.3
        assert isinstance(x, int) and 0 <= x < 640
        assert record["class"] in ("tree", "post") and 0.3 < record["depth_m"] < 2.0
        masks = cv2.imread(str(exported / "masks" / path.name.replace(".json", ".png")), cv2.IMREAD_UNCHANGED)
        depth = cv2.imread(str(exported / "depth" / path.name.replace(".json", ".png")), cv2.IMREAD_UNCHANGED)
        row = record["reference_row_px"]
        assert record["instance_id"] == masks[row, x] or record["instance_id"] in masks[row - 3:row + 4, x]
        assert x == int(record["x_position_in_image_px"])          # continuous convention: the column it lies in
        target = masks == record["instance_id"]
        valid = depth[target & (depth > 0)].astype(float) / 1000
        # The visible surface lies between the front (axis - r) and the silhouette (axis).
        assert record["depth_m"] - width / 2 - 0.05 < np.median(valid) < record["depth_m"] + 0.02
        ids = {i["instance_id"] for i in record["instances"]}
        assert set(np.unique(masks)) - {0} <= ids


def test_dataset_leaves_no_temporary_files_and_is_deterministic(exported, tmp_path):
    assert not [p for p in exported.rglob(".*")]
    export_dataset(tmp_path, 3, 4, _demo_map(), RenderConfig.from_presets("640x480"))
    for i in range(3):
        assert (tmp_path / "data" / f"{i:06d}.json").read_text() == (exported / "data" / f"{i:06d}.json").read_text()
        assert (tmp_path / "depth" / f"{i:06d}.png").read_bytes() == (exported / "depth" / f"{i:06d}.png").read_bytes()


def _demo_map():
    from seetree_appliance.orchard.importers import load_any
    return load_any(DEMO_MAP)


def test_consecutive_frames_differ(exported):
    a = cv2.imread(str(exported / "rgb" / "000000.png")).astype(int)
    b = cv2.imread(str(exported / "rgb" / "000001.png")).astype(int)
    assert np.abs(a - b).mean() > 5


def test_export_on_a_small_block_with_one_lighting(tmp_path):
    summary = export_dataset(tmp_path, 2, 0, make_block_map(rows=4, trees_per_row=20),
                             RenderConfig.from_presets("640x480"), lighting="overcast")
    assert summary.images == 2
    assert json.loads((tmp_path / "data" / "000001.json").read_text())["lighting"] == "overcast"


@pytest.mark.parametrize("args, message", [
    (["--images", "0"], "--images must be >= 1"),
    (["--images", "2", "--preset", "800x600"], "unknown intrinsics preset '800x600'"),
    (["--images", "2", "--lighting", "dusk"], "unknown lighting preset 'dusk'"),
    (["--images", "2", "--map", "no/such/map.geojson"], "--map no/such/map.geojson: no such file"),
])
def test_dataset_bad_arguments_give_one_clear_line(tmp_path, capsys, args, message):
    assert main(["sim", "dataset", "--out", str(tmp_path / "ds"), "--map", DEMO_MAP, *args]) == 2
    line = one_clean_line(capsys.readouterr().err)
    assert line.startswith("seetree: error: ") and message in line


def test_dataset_unwritable_out_gives_one_clear_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    assert main(["sim", "dataset", "--out", str(blocker / "ds"), "--images", "1", "--map", DEMO_MAP]) == 2
    line = one_clean_line(capsys.readouterr().err)
    assert f"--out {blocker / 'ds'}: cannot write there" in line


def test_export_rejects_bad_counts_directly(tmp_path):
    with pytest.raises(DataError, match="--images must be >= 1"):
        export_dataset(tmp_path, -3, 0, _demo_map())
    with pytest.raises(DataError, match="--spacing-m must be > 0"):
        export_dataset(tmp_path, 1, 0, _demo_map(), spacing_m=0.0)


def test_render_bench_prints_the_median(capsys):
    assert main(["sim", "render-bench", "--frames", "3", "--preset", "640x480", "--map", DEMO_MAP]) == 0
    out = capsys.readouterr().out
    assert out.startswith("render 640x480 sun: median ") and "ms/frame" in out and "3 frames" in out


def test_export_removes_stale_temporaries_from_a_killed_run(tmp_path):
    (tmp_path / "rgb").mkdir()
    stale = tmp_path / "rgb" / ".000000.tmp.png"
    stale.write_bytes(b"half a png")
    export_dataset(tmp_path, 1, 0, make_block_map(rows=4, trees_per_row=20), RenderConfig.from_presets("640x480"))
    assert not stale.exists() and (tmp_path / "rgb" / "000000.png").is_file()


def test_interrupted_export_leaves_only_complete_frames(tmp_path, monkeypatch):
    from seetree_appliance.sim.render import dataset
    calls = {"n": 0}
    real = dataset.cv2.imwrite

    def interrupted_imwrite(path, image):
        calls["n"] += 1
        if calls["n"] == 6:                     # frame 1's mask image: Ctrl-C mid-write
            Path(path).write_bytes(b"partial")
            raise KeyboardInterrupt
        return real(path, image)

    monkeypatch.setattr(dataset.cv2, "imwrite", interrupted_imwrite)
    with pytest.raises(KeyboardInterrupt):
        export_dataset(tmp_path, 3, 0, make_block_map(rows=4, trees_per_row=20), RenderConfig.from_presets("640x480"))
    assert [p.name for p in tmp_path.rglob("*") if p.is_file()] and not list(tmp_path.rglob(".*"))
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == ["000000.json"]
    for sub in ("rgb", "depth", "masks"):
        assert (tmp_path / sub / "000000.png").is_file()
        assert cv2.imread(str(tmp_path / sub / "000000.png"), cv2.IMREAD_UNCHANGED) is not None
