"""What a loaded model looks like: its input, which decoder reads its outputs, its classes.

Two output layouts are understood:

- **yolo**, an Ultralytics YOLOv8/YOLO11 segmentation export: a rank-3 output
  [1, 4 + nc + 32, anchors] (box, class scores, mask coefficients) and a rank-4 output
  [1, 32, ph, pw] (mask prototypes).
- **semantic**, the project's own head: one rank-4 output [1, C, h, w] of class logits,
  channel 0 background, at the input resolution or a fraction of it.

Anything else is refused at load with a ModelError that lists what the model has.

A dynamic input size is taken from the settings, else from Ultralytics' `imgsz` metadata,
else the default. A class count the model leaves dynamic (Ultralytics' dynamic exports
declare output0 as [batch, <symbol>, anchors]) is learnt from one trial run at load.
"""

from __future__ import annotations

import ast
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from seetree_appliance.errors import ModelError
from seetree_appliance.perception.providers import ort_reason
from seetree_appliance.perception.settings import DEFAULT_INPUT_SIZE_PX, SegmenterConfig

NUM_MASK_COEFFS = 32  # Ultralytics' Proto head: 32 prototype masks
YOLO_STRIDE_PX = 32  # the largest YOLO feature stride, when the metadata does not say
PROBE_GREY = 114 / 255  # a letterbox-grey frame for the one trial run of a dynamic model
_INPUT_DTYPES = {"tensor(float)": np.float32, "tensor(float16)": np.float16}
_LAYOUT_HELP = ("The segmenter reads an Ultralytics segmentation export (outputs [1, 4+nc+32, anchors] and "
                "[1, 32, h, w]; export with format='onnx', nms=False) or the project's semantic head "
                "(one output [1, C, h, w] of class logits).")


@dataclass(frozen=True)
class ModelLayout:
    """The parts of a model's signature the segmenter relies on."""

    decoder: str  # "yolo" or "semantic"
    input_name: str
    input_size_px: tuple[int, int]  # (height, width) the frame is letterboxed to
    input_dtype: type
    output_names: tuple[str, ...]  # yolo: (detections, prototypes); semantic: (logits,)
    num_classes: int


def check_model_file(model_path: str | Path) -> Path:
    """The path, if it names a non-empty file; a ModelError saying what to do otherwise."""
    path = Path(model_path)
    if not path.exists():
        raise ModelError(str(path), "no such file",
                         hint="Check the model path in the config, or copy the .onnx model there.")
    if not path.is_file():
        raise ModelError(str(path), "is a directory, not an .onnx file",
                         hint="Point the model path at the .onnx file itself.")
    if path.stat().st_size == 0:
        raise ModelError(str(path), "the file is empty (0 bytes)",
                         hint="It is probably an interrupted copy; copy or export the model again.")
    return path


def _describe(args: Sequence[Any]) -> str:
    return ", ".join(f"{a.name} {list(a.shape)}" for a in args) or "none"


def _is_dim(value: Any) -> bool:
    return isinstance(value, int) and value > 0


def _bad_signature(path: Path, problem: str, session: Any) -> ModelError:
    return ModelError(str(path), f"{problem} (inputs: {_describe(session.get_inputs())}; "
                      f"outputs: {_describe(session.get_outputs())})", hint=_LAYOUT_HELP)


def _metadata_size(metadata: Mapping[str, str]) -> tuple[int, int] | None:
    """Ultralytics' `imgsz` entry ("[640, 640]"), the size a dynamic export was made for."""
    try:
        size = ast.literal_eval(metadata.get("imgsz", ""))
    except (ValueError, SyntaxError, MemoryError, RecursionError):
        return None
    if isinstance(size, int):
        size = [size, size]
    if isinstance(size, (list, tuple)) and len(size) == 2 and all(_is_dim(v) for v in size):
        return int(size[0]), int(size[1])
    return None


def _input_size(path: Path, shape: Sequence[Any], config: SegmenterConfig,
                metadata: Mapping[str, str]) -> tuple[int, int]:
    """Fixed sizes come from the model; a dynamic one from the settings, the metadata, or the default."""
    h, w = shape[2], shape[3]
    if _is_dim(h) and _is_dim(w):
        if config.input_size_px is not None and config.input_size_px != (h, w):
            raise ModelError(str(path), f"its input is fixed at {h}x{w} px (height x width), but the settings ask "
                             f"for input_size_px {config.input_size_px}",
                             hint="Remove input_size_px from the settings, or export the model at that size.")
        return h, w
    if _is_dim(h) or _is_dim(w):
        raise ModelError(str(path), f"its input has one fixed and one dynamic side ({list(shape)})",
                         hint="Export it with both sides fixed or both dynamic.")
    return config.input_size_px or _metadata_size(metadata) or DEFAULT_INPUT_SIZE_PX


def _check_stride(path: Path, size_px: tuple[int, int], metadata: Mapping[str, str]) -> None:
    """A YOLO network halves its input five times: a side that is not a stride multiple fails in Concat."""
    stride = int(metadata["stride"]) if metadata.get("stride", "").isdigit() else YOLO_STRIDE_PX
    if any(side % stride for side in size_px):
        raise ModelError(str(path), f"input size {size_px[0]}x{size_px[1]} px is not a multiple of the "
                         f"model's stride ({stride} px)", hint="Set input_size_px to multiples of the stride.")


def _pick_decoder(path: Path, outputs: Sequence[Any], config: SegmenterConfig,
                  session: Any) -> tuple[str, tuple[str, ...], int | None]:
    """(decoder, output names, number of classes or None where the model leaves it dynamic)."""
    rank3 = [o for o in outputs if len(o.shape) == 3]
    protos = [o for o in outputs if len(o.shape) == 4 and o.shape[1] == NUM_MASK_COEFFS]
    looks_yolo = len(outputs) == 2 and len(rank3) == 1 and len(protos) == 1
    looks_semantic = len(outputs) == 1 and len(outputs[0].shape) == 4
    decoder = config.decoder
    if decoder == "auto":
        decoder = "yolo" if looks_yolo else "semantic" if looks_semantic else ""
    if decoder == "yolo":
        if not looks_yolo:
            raise _bad_signature(path, "its outputs are not a YOLO segmentation layout", session)
        batch, channels = rank3[0].shape[:2]
        if (_is_dim(channels) and channels < 4 + 1 + NUM_MASK_COEFFS) or (_is_dim(batch) and batch != 1):
            raise _bad_signature(path, f"its detection output {rank3[0].name} is {list(rank3[0].shape)}; a YOLO "
                                 f"segmentation head gives [1, 4 + classes + {NUM_MASK_COEFFS}, anchors]", session)
        return "yolo", (rank3[0].name, protos[0].name), channels - 4 - NUM_MASK_COEFFS if _is_dim(channels) else None
    if decoder == "semantic":
        if not looks_semantic:
            raise _bad_signature(path, "it does not have exactly one [1, C, h, w] logits output", session)
        batch, channels = outputs[0].shape[:2]
        if (_is_dim(channels) and channels < 2) or (_is_dim(batch) and batch != 1):
            raise _bad_signature(path, f"its logits output is {list(outputs[0].shape)}; it must be [1, C, h, w] "
                                 "with C >= 2 (background plus at least one class)", session)
        return "semantic", (outputs[0].name,), channels if _is_dim(channels) else None
    raise _bad_signature(path, "no decoder understands its outputs", session)


def _probe_num_classes(session: Any, path: Path, layout: ModelLayout) -> int:
    """Run a grey frame once to learn a class count the model declares as dynamic
    (Ultralytics' dynamic exports do: output0 is [batch, <symbol>, anchors])."""
    tensor = np.full((1, 3) + layout.input_size_px, PROBE_GREY, dtype=layout.input_dtype)
    try:
        arrays = session.run(list(layout.output_names), {layout.input_name: tensor})
    except Exception as error:  # noqa: BLE001 - onnxruntime raises its own untyped kinds
        raise ModelError(str(path), f"a trial run at {layout.input_size_px[0]}x{layout.input_size_px[1]} px, to learn "
                         f"its number of classes, failed: {ort_reason(error)}",
                         hint="Export it with a fixed input size, or set input_size_px to a size it accepts.") from None
    first = arrays[0]
    channels = int(first.shape[1]) if first.ndim >= 2 else 0
    num_classes = channels - 4 - NUM_MASK_COEFFS if layout.decoder == "yolo" else channels
    if num_classes < (1 if layout.decoder == "yolo" else 2):
        num_classes = 0  # fails check_outputs below with the shapes in the message
    check_outputs(path, replace(layout, num_classes=num_classes), arrays)
    return num_classes


def inspect_model(session: Any, path: Path, config: SegmenterConfig) -> ModelLayout:
    """The model's layout, checked against what the decoders handle."""
    inputs = session.get_inputs()
    if len(inputs) != 1:
        raise _bad_signature(path, f"it has {len(inputs)} inputs; the segmenter feeds one image tensor", session)
    shape = list(inputs[0].shape)
    batch_ok = len(shape) == 4 and (shape[0] == 1 or not _is_dim(shape[0]))
    if not batch_ok or shape[1] != 3:
        raise _bad_signature(path, f"its input {inputs[0].name} is {shape}; it must be [1, 3, height, width] "
                             "(one RGB image, channels first)", session)
    if inputs[0].type not in _INPUT_DTYPES:
        raise _bad_signature(path, f"its input is {inputs[0].type}; it must be float or float16 "
                             "(RGB scaled to 0..1)", session)
    metadata = session.get_modelmeta().custom_metadata_map
    decoder, output_names, num_classes = _pick_decoder(path, session.get_outputs(), config, session)
    size_px = _input_size(path, shape, config, metadata)
    if decoder == "yolo" and not (_is_dim(shape[2]) and _is_dim(shape[3])):
        _check_stride(path, size_px, metadata)
    layout = ModelLayout(decoder, inputs[0].name, size_px, _INPUT_DTYPES[inputs[0].type], output_names,
                         num_classes if num_classes is not None else 0)
    if num_classes is None:
        layout = replace(layout, num_classes=_probe_num_classes(session, path, layout))
    return layout


def check_outputs(path: Path, layout: ModelLayout, arrays: Sequence[np.ndarray]) -> None:
    """The shapes a run actually returned (dynamic dimensions are only known now)."""
    if layout.decoder == "yolo":
        det, protos = arrays
        det_ok = det.ndim == 3 and det.shape[0] == 1 and det.shape[1] == 4 + layout.num_classes + NUM_MASK_COEFFS
        protos_ok = protos.ndim == 4 and protos.shape[:2] == (1, NUM_MASK_COEFFS) and min(protos.shape[2:]) > 0
        ok = det_ok and protos_ok
    else:
        (logits,) = arrays
        ok = logits.ndim == 4 and logits.shape[:2] == (1, layout.num_classes) and min(logits.shape[2:]) > 0
    if not ok:
        shapes = ", ".join(f"{name} {list(a.shape)}" for name, a in zip(layout.output_names, arrays))
        raise ModelError(str(path), f"for a {list(layout.input_size_px)} px input it returned {shapes}, which the "
                         f"{layout.decoder} decoder cannot read", hint=_LAYOUT_HELP)
