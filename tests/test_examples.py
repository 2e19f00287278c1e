"""examples/: the worked example's script and notebook run end to end, so they cannot rot.

The script runs as a subprocess (as a user runs it), from another folder, with --out in
tmp_path. The notebook runs through nbclient in a real Jupyter kernel. Its kernel spec is
written into tmp_path and names this interpreter (sys.executable, the venv's python), so the
kernel has the package installed whatever other `python3` kernel a user's Jupyter knows of.
Both must print the same widths and final error: they call the same functions.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"
SCRIPT = EXAMPLES / "width_pipeline.py"
NOTEBOOK = EXAMPLES / "width_pipeline.ipynb"

OPERATIONS = ("segmentation", "class_filter", "largest_segment", "overlap_filter", "depth_percentile",
              "depth_filter", "edge_filter", "position_filter", "width", "width_correction")
PNGS = ("frame_rgb", "frame_depth", *(f"{i:02d}_{name}" for i, name in enumerate(OPERATIONS, 1)), "localization")
# class, map id, x_px, depth_m, truth_mm, measured_mm (or "missed"), error_mm (or "-")
WIDTH_ROW = re.compile(r"^\s*(tree|post)\s+(\d+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+(missed|[\d.]+)\s+(\S+)\s*$",
                       re.MULTILINE)
# t_s, particles, conv, x_m, y_m, spread_m, error_m
LOC_ROW = re.compile(r"^\s*([\d.]+)\s+(\d+)\s+(yes|no)\s+(-?[\d.]+)\s+(-?[\d.]+)\s+([\d.]+)\s+([\d.]+)",
                     re.MULTILINE)
FINAL = re.compile(r"converged at ([\d.]+) s; final error ([\d.]+) m")
# The simulated frame's widths come back within a fraction of a millimetre (docs/display-tuning.md:
# 0.33 mm mean); 6 mm is ~4 px at 1 m, far beyond mask-edge noise but well inside what a geometry
# fault makes (the original's field-of-view scaling alone is 6% off here, 4 mm on a 65 mm trunk).
MAX_WIDTH_ERROR_MM = 6.0
SUCCESS_RADIUS_M = 0.5  # the protocol's (evaluation/trials.py)


def _check_widths(text: str) -> list[tuple]:
    rows = WIDTH_ROW.findall(text)
    assert rows, f"no width table in:\n{text}"
    measured = [r for r in rows if r[5] != "missed"]
    assert measured, f"the pipeline measured none of the near trunks:\n{text}"
    for cls, _id, _x, depth, truth, width, error in rows:
        assert float(depth) < 2.0  # only trunks the depth filter keeps are listed
        assert 20.0 < float(truth) < 200.0, f"implausible true width {truth} mm"
        if width != "missed":
            assert float(error) == pytest.approx(float(width) - float(truth), abs=0.16)
            assert abs(float(error)) <= MAX_WIDTH_ERROR_MM, f"{cls} measured {width} mm, truth {truth} mm"
    return rows


def _check_localization(text: str) -> tuple[float, float]:
    rows = LOC_ROW.findall(text)
    assert len(rows) >= 5, f"no localization table in:\n{text}"
    spread = [float(r[5]) for r in rows]
    # The 10 m x 10 m start area has an SD of ~4 m; a converged cloud is a fraction of a metre.
    assert spread[0] > 2.0 and spread[-1] < SUCCESS_RADIUS_M, spread
    assert rows[-1][2] == "yes"
    m = FINAL.search(text)
    assert m, f"no convergence line in:\n{text}"
    convergence_s, final_m = float(m.group(1)), float(m.group(2))
    assert final_m < SUCCESS_RADIUS_M
    assert float(rows[-1][6]) == pytest.approx(final_m, abs=0.011)
    return convergence_s, final_m


@pytest.fixture(scope="module")
def script_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("example_out")
    elsewhere = tmp_path_factory.mktemp("cwd")  # the script finds the map and model from its own path
    proc = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out)], cwd=elsewhere,
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout, out


def test_script_writes_every_picture(script_run):
    stdout, out = script_run
    frame = cv2.imread(str(out / "frame_rgb.png"))
    assert frame is not None and frame.shape == (480, 848, 3)
    for name in PNGS:
        img = cv2.imread(str(out / f"{name}.png"))
        assert img is not None, f"{name}.png missing or unreadable"
        if name == "localization":
            assert img.shape[1] >= 800 and img.std() > 10
        else:
            assert img.shape == frame.shape
    # Each operation draws on the frame (tints, lines, captions), so no picture is the bare frame.
    for name in PNGS[2:-1]:
        assert (cv2.imread(str(out / f"{name}.png")) != frame).any(axis=2).mean() > 0.001, name
    assert f"wrote {len(PNGS)} PNGs" in stdout


def test_script_prints_widths_and_converges(script_run):
    stdout, _ = script_run
    for title in ("1. Segmentation", "5. Depth", "9. Width", "10. Width correction"):
        assert title in stdout
    _check_widths(stdout)
    _check_localization(stdout)


@pytest.mark.parametrize("args, message", [
    (["--seconds", "1"], "--seconds must be between 5 and 600"),
    (["--model", "{tmp}/missing.onnx"], "model file {tmp}/missing.onnx"),
    (["--out", "{tmp}/file.txt/sub"], "cannot write there"),
])
def test_script_bad_input_is_one_line_not_a_traceback(tmp_path, args, message):
    (tmp_path / "file.txt").write_text("a file, not a folder")
    args = [a.format(tmp=tmp_path) for a in args]
    proc = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=120,
                          check=False)
    assert proc.returncode == 2
    assert message.format(tmp=tmp_path) in proc.stderr
    assert "Traceback" not in proc.stderr


def test_notebook_is_committed_without_outputs():
    nb = json.loads(NOTEBOOK.read_text())
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    assert code and all(not c["outputs"] and c["execution_count"] is None for c in code)


def test_notebook_runs_and_matches_the_script(tmp_path, script_run):
    import nbformat
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager
    from nbclient import NotebookClient

    spec = tmp_path / "kernels" / "seetree-test"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "SeeTree test (this interpreter)", "language": "python"}))
    km = KernelManager(kernel_name="seetree-test",
                       kernel_spec_manager=KernelSpecManager(kernel_dirs=[str(tmp_path / "kernels")]))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    # Runs every cell in examples/ (as Jupyter does); a cell that raises fails the test here.
    try:
        NotebookClient(nb, km=km, timeout=240, resources={"metadata": {"path": str(EXAMPLES)}}).execute()
    finally:  # nbclient leaves a kernel it was handed running (it only stops its own): stop it
        if km.has_kernel:
            km.shutdown_kernel(now=True)

    text, markdown, pngs = [], [], 0
    for cell in nb.cells:
        for o in cell.get("outputs", []):
            if o.output_type == "stream":
                text.append(o.text)
            elif o.output_type in ("display_data", "execute_result"):
                pngs += "image/png" in o.data
                markdown.append(o.data.get("text/markdown", ""))
    text, markdown = "".join(text), "\n".join(markdown)
    assert pngs == 1 + len(OPERATIONS) + 1  # the frame, one per operation, the localization
    for title in ("1. Segmentation", "4. Overlap filter", "8. Position filter", "10. Width correction"):
        assert f"### {title}" in markdown
    rows = _check_widths(text)
    conv = _check_localization(text)
    script_out, _ = script_run
    assert rows == WIDTH_ROW.findall(script_out)
    assert conv == _check_localization(script_out)
