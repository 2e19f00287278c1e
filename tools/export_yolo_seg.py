"""Export an untrained two-class YOLOv8n-seg to ONNX, to check the segmenter against a real export.

The weights are random, so the detections mean nothing. What the check is for is the
layout: output names and shapes, the `names` metadata, and the input size, exactly as
Ultralytics writes them. `tests/test_perception_yolo_export.py` loads the file when it is
there and skips otherwise.

Needs torch and ultralytics. They are not project dependencies; install them in a separate
environment so that ultralytics' opencv-python does not replace the project's headless
OpenCV:

    python3 -m venv /tmp/export-env
    /tmp/export-env/bin/pip install torch torchvision ultralytics onnx onnxslim
    /tmp/export-env/bin/python tools/export_yolo_seg.py            # -> out/yolov8n-seg-2cls.onnx
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

import yaml

DEFAULT_OUTPUT = Path(__file__).resolve().parents[1] / "out" / "yolov8n-seg-2cls.onnx"
CLASS_NAMES = {0: "trunk", 1: "post"}


def build_model(work_dir: Path):
    """YOLOv8n-seg from Ultralytics' own yaml, with the head sized for our classes."""
    from ultralytics import YOLO
    from ultralytics.nn.tasks import yaml_model_load

    cfg = yaml_model_load("yolov8n-seg.yaml")  # the yaml packaged with ultralytics
    cfg["nc"] = len(CLASS_NAMES)
    cfg_path = work_dir / "yolov8n-seg.yaml"  # the "n" in the name picks the nano scale
    cfg_path.write_text(yaml.safe_dump({k: v for k, v in cfg.items() if k != "yaml_file"}))
    model = YOLO(str(cfg_path), task="segment")
    model.model.names = dict(CLASS_NAMES)  # exported as the `names` metadata entry
    return model


def export(output: Path, imgsz: int, opset: int, dynamic: bool) -> Path:
    output = output.resolve()
    cwd = Path.cwd()
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)  # a yaml-built model is exported into the working directory
        try:
            model = build_model(Path(tmp))
            exported = Path(model.export(format="onnx", imgsz=imgsz, opset=opset, dynamic=dynamic,
                                         simplify=False, device="cpu")).resolve()
            output.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(exported), output)
        finally:
            os.chdir(cwd)
    return output


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT, help="where to write the .onnx file")
    parser.add_argument("--imgsz", type=int, default=640, help="input side in pixels (a multiple of 32)")
    parser.add_argument("--opset", type=int, default=17)
    parser.add_argument("--dynamic", action="store_true", help="export with dynamic batch and input size")
    args = parser.parse_args()
    print(export(args.output, args.imgsz, args.opset, args.dynamic))


if __name__ == "__main__":
    main()
