"""The segmenter's settings: one frozen dataclass, validated when built.

The appliance config (`config.py`) does not have a `[perception]` section yet; when it does,
it builds this dataclass and passes its own file name as `source`, so that a bad value is
reported against that file.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

from seetree_appliance.errors import ConfigError

PROVIDER_NAMES = ("tensorrt", "cuda", "cpu")
DECODERS = ("auto", "yolo", "semantic")
ROLES = ("trunk", "post", "ignored")
DEFAULT_INPUT_SIZE_PX = (640, 640)  # (height, width) when the model's input size is dynamic


def _frozen_map(class_map: Mapping[int | str, str]) -> Mapping[int | str, str]:
    return MappingProxyType(dict(class_map))


@dataclass(frozen=True)
class SegmenterConfig:
    """How to run and decode a trunk segmentation model.

    `class_map` maps a model class, by id (int) or by name (str), to "trunk", "post" or
    "ignored". An id entry wins over a name entry. A class named "trunk" or "post" needs no
    entry. Any other class must be mapped, or loading the model fails (a silently dropped
    class could be the trunk class under another name).
    """

    providers: tuple[str, ...] = PROVIDER_NAMES  # preference order; only available ones are tried
    decoder: str = "auto"  # "yolo" (Ultralytics seg export), "semantic" (our logits head), or by outputs
    input_size_px: tuple[int, int] | None = None  # (height, width); only for a dynamic model input
    score_threshold: float = 0.25  # detections (YOLO) or components (semantic) scoring below are dropped
    iou_threshold: float = 0.7  # NMS: a box overlapping a better one by more than this is dropped
    class_agnostic_nms: bool = False  # True: a trunk box can suppress an overlapping post box
    max_detections: int = 100  # per frame, best scores first
    min_area_px: int = 50  # semantic head: smaller components (original image pixels) are noise
    class_map: Mapping[int | str, str] = field(default_factory=dict)
    trt_fp16: bool = True  # Orin NX: fp16 roughly doubles TensorRT throughput
    trt_engine_cache_dir: Path | None = None  # None: "trt_cache" beside the model file
    intra_op_threads: int = 0  # 0: onnxruntime's default
    source: str = "segmenter settings"  # the file these settings came from, for error messages

    def __post_init__(self) -> None:
        providers = (self.providers,) if isinstance(self.providers, str) else self.providers
        object.__setattr__(self, "providers", tuple(str(p).lower() for p in providers))
        object.__setattr__(self, "class_map", _frozen_map(self.class_map))
        self._check_providers()
        self._check_choice("decoder", self.decoder, DECODERS)
        self._check_input_size()
        self._check_range("score_threshold", self.score_threshold, 0.0, 1.0)
        self._check_range("iou_threshold", self.iou_threshold, 0.0, 1.0)
        if self.max_detections < 1:
            self._fail("max_detections", f"must be >= 1 (got {self.max_detections})")
        if self.min_area_px < 1:
            self._fail("min_area_px", f"must be >= 1 pixel (got {self.min_area_px})")
        if self.intra_op_threads < 0:
            self._fail("intra_op_threads", f"must be >= 0 (got {self.intra_op_threads})")
        self._check_class_map()

    def _fail(self, key: str, problem: str) -> None:
        raise ConfigError(self.source, problem, section="perception", key=key)

    def _check_providers(self) -> None:
        if not self.providers:
            self._fail("providers", f"needs at least one of {', '.join(PROVIDER_NAMES)}")
        for name in self.providers:
            self._check_choice("providers", name, PROVIDER_NAMES)
        if len(set(self.providers)) != len(self.providers):
            self._fail("providers", f"names a provider twice ({', '.join(self.providers)})")

    def _check_choice(self, key: str, value: str, choices: tuple[str, ...]) -> None:
        if value not in choices:
            self._fail(key, f"unknown value {value!r}; use one of {', '.join(choices)}")

    def _check_range(self, key: str, value: float, lo: float, hi: float) -> None:
        if not lo <= value <= hi:
            self._fail(key, f"must be between {lo} and {hi} (got {value})")

    def _check_input_size(self) -> None:
        if self.input_size_px is None:
            return
        size = tuple(self.input_size_px)
        if len(size) != 2 or any(int(s) != s or s < 32 for s in size):
            self._fail("input_size_px", f"must be (height, width), whole pixels >= 32 (got {self.input_size_px})")
        object.__setattr__(self, "input_size_px", (int(size[0]), int(size[1])))

    def _check_class_map(self) -> None:
        for key, role in self.class_map.items():
            if isinstance(key, bool) or not isinstance(key, (int, str)):
                self._fail("class_map", f"key {key!r} must be a class id (int) or a class name (str)")
            if role not in ROLES:
                self._fail("class_map", f"class {key!r} maps to {role!r}; use one of {', '.join(ROLES)}")

    def engine_cache_dir(self, model_path: Path) -> Path:
        """Where TensorRT keeps its built engines (building one takes minutes on a Jetson)."""
        return self.trt_engine_cache_dir if self.trt_engine_cache_dir is not None else model_path.parent / "trt_cache"
