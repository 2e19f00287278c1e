"""Perception: camera frames -> trunk and post detections (docs/perception.md).

Today this is the ONNX segmenter (`segmenter.py`); the trunk-width operations and the camera
model come later. No threads, devices or I/O beyond reading the model file.
"""

from seetree_appliance.perception.detection import Detection
from seetree_appliance.perception.segmenter import Segmenter
from seetree_appliance.perception.settings import SegmenterConfig

__all__ = ["Detection", "Segmenter", "SegmenterConfig"]
