"""The trunk segmenter: an ONNX model on the best available provider, one frame at a time.

    segmenter = Segmenter("models/trunks.onnx", SegmenterConfig(providers=("tensorrt", "cuda", "cpu")))
    segmenter.active_provider   # e.g. "CPUExecutionProvider"
    detections = segmenter.segment(frame_rgb)   # RGB uint8 (H, W, 3) -> tuple[Detection, ...]

Frames are **RGB** (the RealSense colour stream's rgb8), uint8, (height, width, 3). An OpenCV
BGR image can be passed with `is_bgr=True`. No threads here: the perception worker that will
call this owns the segmenter (docs/architecture.md).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from seetree_appliance.errors import FrameError, ModelError
from seetree_appliance.perception.classmap import class_names, resolve_roles
from seetree_appliance.perception.detection import Detection
from seetree_appliance.perception.letterbox import Letterbox
from seetree_appliance.perception.model_io import (
    PROBE_GREY,
    ModelLayout,
    check_model_file,
    check_outputs,
    inspect_model,
)
from seetree_appliance.perception.providers import create_session, ort_reason
from seetree_appliance.perception.semantic import decode_semantic
from seetree_appliance.perception.settings import SegmenterConfig
from seetree_appliance.perception.yolo import decode_yolo

logger = logging.getLogger("seetree.perception")


def check_frame(image: Any, source: str) -> np.ndarray:
    """The frame if the segmenter can use it; a FrameError saying what is wrong otherwise."""
    if not isinstance(image, np.ndarray):
        raise FrameError(f"{source}: expected a numpy array (height, width, 3), got {type(image).__name__}. "
                         "Pass the colour image as a numpy array.")
    if image.ndim != 3 or image.shape[2] != 3:
        raise FrameError(f"{source}: shape {image.shape} is not (height, width, 3). The segmenter takes RGB "
                         "colour frames; convert grey or RGBA images with cv2.cvtColor first.")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise FrameError(f"{source}: the frame is empty (shape {image.shape}); it was probably truncated "
                         "in transfer. Skip it and take the next frame.")
    if image.dtype != np.uint8:
        raise FrameError(f"{source}: dtype {image.dtype}, but the segmenter takes uint8 (0..255). Convert it, "
                         "e.g. (image * 255).clip(0, 255).astype(np.uint8) for a 0..1 float image.")
    return image


def to_input_tensor(letterboxed_rgb: np.ndarray, dtype: type) -> np.ndarray:
    """(H, W, 3) uint8 -> (1, 3, H, W) scaled to 0..1, as Ultralytics exports expect."""
    return np.ascontiguousarray(letterboxed_rgb.transpose(2, 0, 1)[None], dtype=dtype) / dtype(255.0)


class Segmenter:
    """An ONNX segmentation model, its decoder and its class map."""

    def __init__(self, model_path: str | Path, config: SegmenterConfig | None = None) -> None:
        self.config = config if config is not None else SegmenterConfig()
        self.model_path = check_model_file(model_path)
        self._session, self.active_provider = create_session(self.model_path, self.config)
        self.layout: ModelLayout = inspect_model(self._session, self.model_path, self.config)
        semantic = self.layout.decoder == "semantic"
        names = class_names(self._session.get_modelmeta().custom_metadata_map, self.layout.num_classes,
                            semantic=semantic, model_path=str(self.model_path))
        self.roles: dict[int, str] = resolve_roles(names, self.config.class_map, background_id=0 if semantic else None,
                                                   model_path=str(self.model_path))
        self.class_names = names
        self._trial_run()
        logger.info("segmenter %s: %s decoder, input %dx%d px, classes %s", self.model_path, self.layout.decoder,
                    *self.layout.input_size_px, {i: f"{names[i]}->{r}" for i, r in self.roles.items()})

    def _trial_run(self) -> None:
        """One grey frame through the model at load: a model that declares the shapes a decoder
        reads but computes others (a bad export) is refused now, with the shapes in the message,
        not at every frame of a running appliance that then never localizes. It also warms the
        provider up before the first real frame."""
        self._run(np.full((1, 3) + self.layout.input_size_px, PROBE_GREY, dtype=self.layout.input_dtype))

    @property
    def input_size_px(self) -> tuple[int, int]:
        """(height, width) every frame is letterboxed to."""
        return self.layout.input_size_px

    def segment(self, image: np.ndarray, *, is_bgr: bool = False,
                source: str = "camera frame") -> tuple[Detection, ...]:
        """Trunks and posts in one RGB uint8 frame, best score first; `source` names it in errors."""
        image = check_frame(image, source)
        if is_bgr:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        letterbox = Letterbox.fit(image.shape[:2], self.layout.input_size_px)
        outputs = self._run(to_input_tensor(letterbox.apply(image), self.layout.input_dtype))
        if self.layout.decoder == "yolo":
            detections = decode_yolo(outputs[0], outputs[1], letterbox, self.roles, self.config)
        else:
            detections = decode_semantic(outputs[0], letterbox, self.roles, self.config)
        return tuple(detections)

    def _run(self, tensor: np.ndarray) -> list[np.ndarray]:
        try:
            outputs = self._session.run(list(self.layout.output_names), {self.layout.input_name: tensor})
        except Exception as error:  # noqa: BLE001 - onnxruntime raises its own untyped kinds
            raise ModelError(str(self.model_path), f"inference failed on {self.active_provider}: {ort_reason(error)}",
                             hint="Check the model runs with onnxruntime on this machine; "
                             "try providers=(\"cpu\",).") from None
        check_outputs(self.model_path, self.layout, outputs)
        return outputs
