"""Perception: camera frames -> trunk and post detections (docs/perception.md).

The ONNX segmenter (`segmenter.py`) and the trunk-width pipeline with the camera model
(`width/`). No threads, devices or I/O beyond reading the model file.
"""

from seetree_appliance.perception.detection import Detection
from seetree_appliance.perception.segmenter import Segmenter
from seetree_appliance.perception.settings import SegmenterConfig

__all__ = ["Detection", "Segmenter", "SegmenterConfig"]
