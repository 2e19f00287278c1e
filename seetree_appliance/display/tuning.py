"""The trunk-width tuning page: the paper's tuning app (REFERENCE.md §7.1) in the browser.

    service = register(http_server, ctx, dataset="/data/orchard_gt")   # GET /tuning, /api/tuning/...

A dataset with ground-truth widths (the original's layout, or `seetree sim dataset`'s export:
rgb/, depth/, data/, optionally masks/) is loaded from a server-side folder. For the image
shown, every operation of the width pipeline has its picture (visualize.py) and a short
explanation; changing a parameter re-runs the pipeline on that image (the segmenter's output
is cached per image, so only the ten operations and the drawing run again). The whole dataset
runs in a background thread with progress and reports the mean width error with the same
matching and counting as `seetree width-analysis` (perception/analysis.py). Its per-image
results filter the image list (contains a post, an operation removed a detection, ranges of
width, depth, x position and width error) and give the histograms the page draws. The tuned
parameters are saved as a `[width_pipeline]` table into the appliance's config file
(`WidthPipelineConfig`; the rest of the file is kept byte for byte, the write is atomic).

Viewing (GET) needs no token; every control (load, params, reset, run, save) needs the
pairing token (`ctx.auth.require`). Routes: docs/display-tuning.md.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import threading
import time
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from seetree_appliance import tomlschema
from seetree_appliance.errors import ConfigError, SeeTreeError
from seetree_appliance.fileio import atomic_write_bytes
from seetree_appliance.outputs.status_http import (
    HttpError,
    Request,
    Response,
    StatusHttpServer,
    json_response,
)
from seetree_appliance.perception.width.visualize import OPERATION_TEXT

if TYPE_CHECKING:
    from seetree_appliance.perception.width.params import WidthPipelineParams

logger = logging.getLogger("seetree.display")

SECTION = "width_pipeline"
_key = tomlschema.key
KEEP_CLASSES = ("trunk,post", "trunk", "post")
# params.ORIGINAL_MAX_IOU, written out so that config.py can import this module without the
# perception stack (cv2, onnxruntime); a test checks that the defaults agree.
ORIGINAL_MAX_IOU = 0.3 / (1.0 - 0.3)


# -- the config section ---------------------------------------------------------------------------
@dataclass(frozen=True)
class WidthPipelineConfig:
    """[width_pipeline] The trunk-width pipeline's tunable parameters (docs/perception.md, docs/display-tuning.md).

    One key per parameter, named <operation>_<parameter>; the camera intrinsics come from the
    camera itself. `pipeline_params(section, intrinsics)` builds the pipeline's settings."""

    segmentation_min_score: float = _key(0.7, lo=0.0, hi=1.0,
                                         doc="1. segmentation: detections scoring below this are dropped")
    class_filter_keep_classes: str = _key("trunk,post", choices=KEEP_CLASSES,
                                          doc="2. class filter: the classes kept")
    largest_segment_connectivity: int = _key(8, choices=(4, 8),
                                             doc="3. largest segment: pixel connectivity of a mask's components")
    overlap_filter_include: bool = _key(True, doc="4. overlap filter: run it")
    overlap_filter_max_iou: float = _key(ORIGINAL_MAX_IOU, lo=0.0, lo_open=True, hi=0.99,
                                         doc="4. overlap filter: a mask overlapping a better-scoring one by more "
                                             "IoU is dropped (3/7 = the original's 0.3 overlap)")
    depth_top_ignore_fraction: float = _key(0.5, lo=0.0, hi=0.95,
                                            doc="5. depth: fraction of the image height at the top not used for depth")
    depth_bottom_ignore_fraction: float = _key(0.2, lo=0.0, hi=0.95,
                                               doc="5. depth: fraction at the bottom not used (top + bottom < 1)")
    depth_min_points: int = _key(500, lo=1, hi=1_000_000,
                                 doc="5. depth: valid depth pixels a mask needs, else it is dropped")
    depth_percentile: float = _key(65.0, unit="%", lo=0.0, hi=100.0,
                                   doc="5. depth: the percentile of the valid depths taken as the depth")
    depth_filter_include: bool = _key(True, doc="6. depth filter: run it")
    depth_filter_max_depth_m: float = _key(2.0, unit="m", lo=0.0, lo_open=True, hi=20.0,
                                           doc="6. depth filter: objects at this depth or farther are dropped")
    edge_filter_include: bool = _key(True, doc="7. edge filter: run it")
    edge_filter_edge_fraction: float = _key(0.05, lo=0.0, hi=0.49,
                                            doc="7. edge filter: each edge zone's share of the image width")
    edge_filter_max_fraction_in_edge: float = _key(0.1, lo=0.0, hi=1.0,
                                                   doc="7. edge filter: a mask with more of its pixels in the zones "
                                                       "is dropped")
    position_filter_include: bool = _key(True, doc="8. position filter: run it")
    position_filter_bottom_fraction: float = _key(0.5, lo=0.0, lo_open=True, hi=1.0,
                                                  doc="8. position filter: the mask must reach within this share of "
                                                      "the height from the bottom")
    position_filter_top_fraction: float = _key(0.65, lo=0.0, lo_open=True, hi=1.0,
                                               doc="8. position filter: the mask must start within this share of "
                                                   "the height from the top")
    width_segment_length_rows: int = _key(15, unit="rows", lo=2, hi=200,
                                          doc="9. width: rows in the window that measures the local lean")
    width_percentile: float = _key(50.0, unit="%", lo=0.0, hi=100.0,
                                   doc="9. width: the percentile of the lean-corrected row widths")
    width_min_rows: int = _key(10, unit="rows", lo=2, hi=1000, doc="9. width: measurable rows a mask needs")
    width_cylinder_axis_offset: bool = _key(True, doc="9. width: range to the trunk axis = surface depth + radius")
    width_full_confidence_rows: int = _key(60, unit="rows", lo=1, hi=2000,
                                           doc="9. width: measurable rows at which row coverage no longer lowers "
                                               "the confidence")
    width_correction_include: bool = _key(True, doc="10. width correction: run it")
    width_correction_scale: float = _key(1.0, lo=0.5, hi=2.0,
                                         doc="10. width correction: width' = scale*width + slope*|u - cx| + intercept")
    width_correction_slope_m_per_px: float = _key(0.0, unit="m/px", lo=-0.001, hi=0.001,
                                                  doc="10. width correction: per pixel of |u - cx|")
    width_correction_intercept_m: float = _key(0.0, unit="m", lo=-0.03, hi=0.03,
                                               doc="10. width correction: added to every width")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "<dict>") -> WidthPipelineConfig:
        """From a parsed [width_pipeline] table (every key checked), then `check(source)`."""
        section = _SCHEMA.from_mapping({SECTION: dict(data)}, source).width_pipeline
        section.check(source)
        return section

    def check(self, source: str) -> None:
        """The checks across keys (top + bottom ignore fractions < 1): a ConfigError naming
        `source`, [width_pipeline] and the key."""
        try:
            pipeline_params(self, None, source)
        except ConfigError as exc:
            raise ConfigError(source, _problem(exc), section=SECTION, key=_config_key_of(exc)) from None

    def to_toml(self, note: str = "") -> str:
        """This section as a TOML table with each key's unit and doc; floats not rounded, so the
        values read back exactly. `note`: a comment line right under the header."""
        text = _SCHEMA.render(_Root(self), comments="inline", ndigits=None)
        if note:
            header, _, rest = text.partition("\n")
            text = f"{header}\n# {note}\n{rest}"
        return text

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class _Root:
    width_pipeline: WidthPipelineConfig = field(default_factory=WidthPipelineConfig)


_SCHEMA = tomlschema.Schema(_Root, {SECTION: WidthPipelineConfig})


# -- the operations as the page shows them ---------------------------------------------------------
@dataclass(frozen=True)
class TunableOperation:
    name: str  # the pipeline step (pipeline.OPERATION_NAMES)
    attr: str  # its WidthPipelineParams attribute; config keys are <attr>_<param>
    optional: bool
    params: tuple[tuple[str, float], ...]  # (parameter, step of the page's control)

    @property
    def title(self) -> str:
        return OPERATION_TEXT[self.name].title

    @property
    def explanation(self) -> str:
        return OPERATION_TEXT[self.name].explanation


# The titles and explanations are perception/width/visualize.py's OPERATION_TEXT.
OPERATIONS: tuple[TunableOperation, ...] = (
    TunableOperation("segmentation", "segmentation", False, (("min_score", 0.02),)),
    TunableOperation("class_filter", "class_filter", False, (("keep_classes", 0),)),
    TunableOperation("largest_segment", "largest_segment", False, (("connectivity", 0),)),
    TunableOperation("overlap_filter", "overlap_filter", True, (("max_iou", 0.01),)),
    TunableOperation("depth_percentile", "depth", False, (("top_ignore_fraction", 0.02), ("bottom_ignore_fraction", 0.02),
                                                          ("min_points", 50), ("percentile", 1))),
    TunableOperation("depth_filter", "depth_filter", True, (("max_depth_m", 0.05),)),
    TunableOperation("edge_filter", "edge_filter", True, (("edge_fraction", 0.01), ("max_fraction_in_edge", 0.02))),
    TunableOperation("position_filter", "position_filter", True, (("bottom_fraction", 0.01), ("top_fraction", 0.01))),
    TunableOperation("width", "width", False, (("segment_length_rows", 1), ("percentile", 1), ("min_rows", 1),
                                               ("cylinder_axis_offset", 0), ("full_confidence_rows", 5))),
    TunableOperation("width_correction", "width_correction", True,
                     (("scale", 0.005), ("slope_m_per_px", 0.000001), ("intercept_m", 0.0005))),
)
OPERATION_BY_NAME = {op.name: op for op in OPERATIONS}
_OP_BY_ATTR = {op.attr: op for op in OPERATIONS}


def config_key(op: TunableOperation, param: str) -> str:
    return f"{op.attr}_{param}"


def pipeline_params(section: WidthPipelineConfig, intrinsics: Any = None,
                    source: str = "[width_pipeline]") -> WidthPipelineParams:
    """The pipeline's settings from the config section; `intrinsics` (geometry.Intrinsics) of
    the camera stream, None for the D435 preset of the frame's size. A value the pipeline
    refuses is a ConfigError naming `source` and the operation's parameter."""
    from seetree_appliance.perception.width.params import WidthPipelineParams

    defaults = WidthPipelineParams()
    parts: dict[str, Any] = {}
    for op in OPERATIONS:
        kwargs: dict[str, Any] = {"source": source}
        names = [p for p, _ in op.params] + (["include"] if op.optional else [])
        for name in names:
            value = getattr(section, config_key(op, name))
            if name == "keep_classes":
                value = tuple(c.strip() for c in str(value).split(",") if c.strip())
            kwargs[name] = value
        parts[op.attr] = type(getattr(defaults, op.attr))(**kwargs)
    return WidthPipelineParams(**parts, intrinsics=intrinsics, source=source)


def _problem(exc: ConfigError) -> str:
    """The problem part of a ConfigError's message (after "config file X, section, key: ")."""
    text = str(exc)
    _, sep, problem = text.partition(": ")
    return (problem if sep else text).rstrip(".")


def _config_key_of(exc: ConfigError) -> str | None:
    """The [width_pipeline] key of a pipeline-params error (section perception.width.<attr>)."""
    attr = (exc.section or "").rpartition(".")[2]
    op = _OP_BY_ATTR.get(attr)
    if op is None or exc.key is None:
        return exc.key
    return config_key(op, exc.key)


def _field_of(exc: ConfigError) -> str:
    """"<operation>.<parameter>" of a pipeline-params error, for the page's message."""
    attr = (exc.section or "").rpartition(".")[2]
    op = _OP_BY_ATTR.get(attr)
    return f"{op.name}.{exc.key}" if op is not None else str(exc.key)


# -- saving into the config file -------------------------------------------------------------------
_HEADER = re.compile(r"^[ \t]*\[\[?[ \t]*([^\[\]]+?)[ \t]*\]\]?[ \t]*(#.*)?$")


def _table_name(line: str) -> str | None:
    m = _HEADER.match(line.rstrip("\r\n"))
    return m.group(1).strip().strip('"').strip("'") if m else None


def replace_table(text: str, name: str, block: str) -> str:
    """`text` with its [name] table replaced by `block` (appended when there is none). Every
    other line stays as it was; comment and blank lines just before the next table header
    belong to what follows and are kept."""
    newline = "\r\n" if "\r\n" in text else "\n"
    block = block.replace("\r\n", "\n").replace("\n", newline)
    lines = text.splitlines(keepends=True)
    start = next((i for i, line in enumerate(lines) if _table_name(line) == name), None)
    if start is None:
        head = text
        if head and not head.endswith(("\n", "\r")):
            head += newline
        if head.strip() and not head.endswith(newline * 2):
            head += newline
        return head + block
    end = next((j for j in range(start + 1, len(lines)) if _table_name(lines[j]) is not None), len(lines))
    keep_from = end
    while keep_from > start + 1 and (not lines[keep_from - 1].strip() or lines[keep_from - 1].lstrip().startswith("#")):
        keep_from -= 1
    tail = "".join(lines[keep_from:])
    if tail and not tail.startswith(("\n", "\r")) and keep_from == end and end < len(lines):
        tail = newline + tail  # a blank line before the next table
    return "".join(lines[:start]) + block + tail


def write_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` atomically (fileio.atomic_write_bytes): a symbolic link is followed
    (the file it names is replaced) and the mode is kept."""
    atomic_write_bytes(path, data)


def save_section(config_path: str | os.PathLike, section: WidthPipelineConfig, note: str = "") -> str:
    """Write `section` as the [width_pipeline] table of the TOML file (created when missing);
    returns the new text. The file must parse before, and after the edit every other table
    and key must read back unchanged, else a ConfigError and nothing is written."""
    path = Path(config_path)
    try:
        old_bytes = path.read_bytes() if path.exists() else b""
    except OSError as exc:
        raise ConfigError(str(path), f"cannot read it ({exc.strerror or exc})") from None
    try:
        old_text = old_bytes.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(str(path), "is not UTF-8 text; save it as UTF-8 first") from None
    old_doc = tomlschema.parse_toml(old_text, str(path), "is not valid TOML; fix it before saving into it")
    new_text = replace_table(old_text, SECTION, section.to_toml(note))
    new_doc = tomlschema.parse_toml(new_text, str(path), "would not be valid TOML after the edit")
    old_doc.pop(SECTION, None)
    saved = new_doc.pop(SECTION, None)
    if new_doc != old_doc or saved != section.as_dict():
        raise ConfigError(str(path), "its [width_pipeline] table could not be replaced without changing other "
                          "keys (a table header inside a multi-line string?); edit the file by hand",
                          section=SECTION)
    try:
        write_atomic(path, new_text.encode("utf-8"))
    except OSError as exc:
        raise ConfigError(str(path), f"cannot write it ({exc.strerror or exc})") from None
    return new_text


# -- the dataset -------------------------------------------------------------------------------------
class _Dataset:
    _ids = 0

    def __init__(self, path: Path) -> None:
        from seetree_appliance.perception import analysis

        self.path = path
        self.images = analysis.dataset_images(path)  # DataError when the layout is wrong
        self.index_of = {name: i for i, (name, *_rest) in enumerate(self.images)}
        _Dataset._ids += 1
        self.id = _Dataset._ids
        self._intrinsics: dict[int, Any] = {}

    def __len__(self) -> int:
        return len(self.images)

    def check_index(self, index: int) -> None:
        if not 0 <= index < len(self.images):
            raise HttpError(404, f"image {index} is out of range: the dataset has {len(self.images)} images "
                                 f"(0 to {len(self.images) - 1})")

    def read(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        from seetree_appliance.perception.images import read_depth, read_rgb

        _, rgb_path, depth_path, _ = self.images[index]
        rgb = read_rgb(rgb_path)
        return rgb, read_depth(depth_path, expect_hw=rgb.shape[:2])

    def ground_truth(self, index: int):
        from seetree_appliance.perception import analysis

        return analysis.read_ground_truth(self.images[index][3])

    def intrinsics(self, index: int):
        """The image's intrinsics from its JSON (the simulator's export writes them), else None
        (the pipeline takes the D435 preset of the frame's size)."""
        if index not in self._intrinsics:
            from seetree_appliance.perception.width.geometry import Intrinsics

            intr = None
            path = self.images[index][3]
            try:
                data = json.loads(path.read_text()).get("intrinsics")
                if isinstance(data, dict):
                    intr = Intrinsics(int(data["width_px"]), int(data["height_px"]), float(data["fx_px"]),
                                      float(data["fy_px"]), float(data["cx_px"]), float(data["cy_px"]),
                                      float(data.get("depth_unit_m", 0.001)), f"{path} intrinsics")
            except (OSError, ValueError, KeyError, TypeError, AttributeError, ConfigError) as exc:
                logger.warning("tuning: %s: intrinsics not usable (%s); using the D435 preset", path, exc)
                intr = None
            self._intrinsics[index] = intr
        return self._intrinsics[index]


class _DetectionCache:
    """The segmenter's detections per image, masks bit-packed, within a byte budget (LRU)."""

    def __init__(self, budget_bytes: int = 64 << 20) -> None:
        self.budget = budget_bytes
        self._lock = threading.Lock()
        self._items: OrderedDict[tuple[int, int], tuple[int, list]] = OrderedDict()
        self._bytes = 0

    def get(self, key: tuple[int, int]):
        from seetree_appliance.perception.detection import Detection

        with self._lock:
            item = self._items.get(key)
            if item is None:
                return None
            self._items.move_to_end(key)
        out = []
        for class_name, class_id, score, box, packed, shape in item[1]:
            mask = np.unpackbits(packed, count=shape[0] * shape[1]).reshape(shape).astype(bool)
            out.append(Detection(class_name, class_id, score, box, mask))
        return tuple(out)

    def put(self, key: tuple[int, int], detections) -> None:
        packed = [(d.class_name, d.class_id, d.score, d.box_xyxy_px, np.packbits(d.mask, axis=None), d.mask.shape)
                  for d in detections]
        size = sum(p[4].nbytes for p in packed) + 200
        with self._lock:
            if key in self._items:
                return
            self._items[key] = (size, packed)
            self._bytes += size
            while self._bytes > self.budget and len(self._items) > 1:
                _, (old, _) = self._items.popitem(last=False)
                self._bytes -= old

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._bytes = 0


@dataclass
class _Rendered:
    key: tuple[int, int, int]  # (dataset id, image, params version)
    rgb: np.ndarray
    depth: np.ndarray
    result: Any  # FrameResult


class _Cancelled(Exception):
    pass


@dataclass
class _Run:
    """One run over the whole dataset and, when done, its per-image results."""

    dataset: _Dataset
    config: WidthPipelineConfig
    version: int
    total: int
    state: str = "running"  # running, done, failed, cancelled
    done: int = 0
    started: float = field(default_factory=time.monotonic)
    finished: float | None = None
    error: str = ""
    results: list = field(default_factory=list)  # analysis.ImageResult per image
    records: list = field(default_factory=list)  # the page's per-image values, same order
    summary: dict = field(default_factory=dict)
    cancel: threading.Event = field(default_factory=threading.Event)
    edges: dict = field(default_factory=dict)  # histogram bin edges over the whole dataset


HISTOGRAMS = {"width_mm": "estimated width (mm)", "error_mm": "width error per image (mm)",
              "x_px": "x position in the image (px)", "depth_m": "depth (m)"}
RANGE_FILTERS = ("width_mm", "depth_m", "x_px", "error_mm")
HIST_BINS = 20


def _image_error_mm(r) -> float | None:
    """Mean |matched - ground truth| (mm) over the image's counted trees that were matched."""
    errs = [abs(r.matched_width_m[k] - r.gt_widths_m[k]) * 1e3 for k, c in enumerate(r.counted)
            if c and r.class_of(k) == "tree" and r.matched_width_m[k] is not None]
    return float(np.mean(errs)) if errs else None


def _record(index: int, name: str, result: Any) -> dict:
    """What the filters and histograms need of one image's result (no masks: a run keeps
    these for every image); `error_mm` is added once the ground truth is matched."""
    removed = sorted({s.name for s in result.steps if s.stats.removed})
    classes = sorted({c.class_name for c in result.step("segmentation").before})  # any score
    return {"image": index, "name": name, "removed_by": removed, "classes": classes,
            "trunks": [{"class": t.class_name, "width_mm": 1e3 * t.width_m, "x_px": t.x_px, "depth_m": t.depth_m}
                       for t in result.trunks],
            "error_mm": None}


def _finite(value: Any) -> Any:
    return None if isinstance(value, float) and not math.isfinite(value) else value


# -- the service -------------------------------------------------------------------------------------
class TuningService:
    """The tuning page's state and routes (module docstring). Thread-safe: each request runs in
    its own server thread; the dataset run in one background thread."""

    def __init__(self, ctx: Any, dataset: str | os.PathLike | None = None, segmenter: Any = None) -> None:
        self.ctx = ctx
        self._lock = threading.Lock()  # the fields below
        self._render_lock = threading.Lock()  # one pipeline run for the pictures at a time
        self._segmenter = segmenter
        self._segmenter_lock = threading.Lock()
        configured = getattr(getattr(ctx, "config", None), SECTION, None)
        self._initial = configured if isinstance(configured, WidthPipelineConfig) else WidthPipelineConfig()
        self._config = self._initial
        self._version = 1
        self._dataset: _Dataset | None = None
        self._dataset_error = ""
        self._detections = _DetectionCache()
        self._rendered: _Rendered | None = None
        self._run: _Run | None = None
        self._run_thread: threading.Thread | None = None
        self._saved: dict[str, Any] | None = None
        if dataset:
            try:
                self.load(dataset)
            except (HttpError, SeeTreeError) as exc:  # the page says so; the appliance runs on
                self._dataset_error = getattr(exc, "message", None) or str(exc)
                logger.warning("tuning: dataset %s not loaded: %s", dataset, self._dataset_error)

    # -- wiring ---------------------------------------------------------------------------------
    def register(self, server: StatusHttpServer) -> TuningService:
        from seetree_appliance.display.web import static_response

        server.add_route("/tuning", lambda request: static_response("tuning.html"))
        routes = {
            "/api/tuning/state": (self._get_state, ("GET", "HEAD")),
            "/api/tuning/frame": (self._get_frame, ("GET", "HEAD")),
            "/api/tuning/vis": (self._get_vis, ("GET", "HEAD")),
            "/api/tuning/results": (self._get_results, ("GET", "HEAD")),
            "/api/tuning/load": (self._post_load, ("POST",)),
            "/api/tuning/params": (self._post_params, ("POST",)),
            "/api/tuning/reset": (self._post_reset, ("POST",)),
            "/api/tuning/save": (self._post_save, ("POST",)),
            "/api/tuning/run": (self._run_route, ("GET", "HEAD", "POST")),
        }
        for path, (handler, methods) in routes.items():
            server.add_route(path, handler, methods)
        return self

    @property
    def config(self) -> WidthPipelineConfig:
        with self._lock:
            return self._config

    @property
    def version(self) -> int:
        with self._lock:
            return self._version

    def close(self, timeout_s: float = 2.0) -> None:
        """Cancel a dataset run and wait for its thread."""
        with self._lock:
            run, thread = self._run, self._run_thread
        if run is not None:
            run.cancel.set()
        if thread is not None:
            thread.join(timeout_s)

    # -- the segmenter ---------------------------------------------------------------------------
    def segmenter(self) -> Any:
        """The given segmenter, else the perception worker's, else one built from [perception]
        (model, providers) on first use; HttpError 503 when the model cannot be loaded."""
        with self._segmenter_lock:
            if self._segmenter is None:
                worker_seg = getattr(getattr(self.ctx, "perception", None), "segmenter", None)
                if worker_seg is not None:
                    self._segmenter = worker_seg
                else:
                    from seetree_appliance.perception import Segmenter, SegmenterConfig

                    perception = self.ctx.config.perception
                    providers = tuple(p.strip() for p in perception.providers.split(",") if p.strip())
                    try:
                        self._segmenter = Segmenter(perception.model, SegmenterConfig(providers=providers))
                    except SeeTreeError as exc:
                        raise HttpError(503, f"the segmenter cannot be loaded ([perception] model = "
                                             f"{perception.model!r}): {exc}") from None
            return self._segmenter

    def _detections_for(self, ds: _Dataset, index: int, rgb: np.ndarray):
        key = (ds.id, index)
        dets = self._detections.get(key)
        if dets is None:
            dets = self.segmenter().segment(rgb, source=str(ds.images[index][1]))
            self._detections.put(key, dets)
        return dets

    # -- loading ---------------------------------------------------------------------------------
    def load(self, path: str | os.PathLike) -> _Dataset:
        p = Path(os.path.expanduser(str(path)))
        if not p.is_dir():
            raise HttpError(404, f"field 'path': dataset folder {str(p)!r} does not exist (or is not a folder)")
        try:
            ds = _Dataset(p.resolve())
        except SeeTreeError as exc:
            raise HttpError(400, f"field 'path': {exc}") from None
        with self._lock:
            old = self._run
            self._dataset, self._dataset_error = ds, ""
            self._run = None
            self._rendered = None
        if old is not None:
            old.cancel.set()
        self._detections.clear()
        logger.info("tuning: dataset %s, %d images", ds.path, len(ds))
        return ds

    def _need_dataset(self) -> _Dataset:
        with self._lock:
            ds = self._dataset
        if ds is None:
            raise HttpError(404, "no dataset is loaded: POST /api/tuning/load {\"path\": \"...\"} "
                                 "(a folder with rgb/, depth/ and data/)")
        return ds

    # -- one image through the pipeline ----------------------------------------------------------
    def render(self, index: int) -> _Rendered:
        """The pipeline's result on image `index` with the current parameters (cached)."""
        from seetree_appliance.perception.width import WidthPipeline

        ds = self._need_dataset()
        ds.check_index(index)
        with self._lock:
            cfg, version = self._config, self._version
        key = (ds.id, index, version)
        with self._render_lock:
            cached = self._rendered
            if cached is not None and cached.key == key:
                return cached
            try:
                rgb, depth = ds.read(index)
                dets = self._detections_for(ds, index, rgb)
                params = pipeline_params(cfg, ds.intrinsics(index))
                result = WidthPipeline(params).run(rgb, depth, dets, source=str(ds.images[index][1]))
            except SeeTreeError as exc:
                raise HttpError(400, f"image {index} ({ds.images[index][0]}): {exc}") from None
            rendered = _Rendered(key, rgb, depth, result)
            self._rendered = rendered
            return rendered

    # -- routes: viewing -------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        with self._lock:
            cfg, version, ds, error = self._config, self._version, self._dataset, self._dataset_error
        specs = _SCHEMA.specs(SECTION)
        defaults = WidthPipelineConfig()
        ops = []
        for op in OPERATIONS:
            params = []
            for name, step in op.params:
                key = config_key(op, name)
                spec = specs[key]
                params.append({"name": name, "key": key, "type": spec.type, "value": getattr(cfg, key),
                               "default": getattr(defaults, key), "unit": spec.unit, "lo": spec.lo, "hi": spec.hi,
                               "lo_open": spec.lo_open, "choices": list(spec.choices) if spec.choices else None,
                               "step": step, "doc": spec.doc})
            ops.append({"name": op.name, "title": op.title, "optional": op.optional, "explanation": op.explanation,
                        "include": getattr(cfg, config_key(op, "include")) if op.optional else True,
                        "params": params})
        return {"version": version, "operations": ops,
                "dataset": None if ds is None else {"path": str(ds.path), "images": len(ds),
                                                    "names": [im[0] for im in ds.images]},
                "dataset_error": error, "savable": bool(self.ctx.config_path),
                "config_path": str(self.ctx.config_path) if self.ctx.config_path else None,
                "run": self.run_status(), "histograms": HISTOGRAMS}

    def _get_state(self, request: Request) -> Response:
        return json_response(self.state(), headers={"Cache-Control": "no-store"})

    def _index(self, request: Request) -> int:
        raw = request.query.get("image")
        if raw is None:
            raise HttpError(400, "query field 'image' is missing (the image number, from 0)")
        try:
            return int(raw)
        except ValueError:
            raise HttpError(400, f"query field 'image' must be a whole number (got {raw!r})") from None

    def frame(self, index: int) -> dict[str, Any]:
        from seetree_appliance.perception import analysis

        ds = self._need_dataset()
        r = self.render(index)
        result = r.result
        try:
            gt = ds.ground_truth(index)
        except SeeTreeError as exc:
            raise HttpError(400, f"image {index}: {exc}") from None
        matched, _ = analysis.match(gt, [t.x_px for t in result.trunks], [t.width_m for t in result.trunks])
        ops = []
        for s in result.steps:
            meta = OPERATION_BY_NAME[s.name]
            st = s.stats
            ops.append({"name": s.name, "title": meta.title, "explanation": meta.explanation,
                        "optional": meta.optional, "included": st.included, "called": st.called,
                        "applied": st.applied, "in": st.instances_in, "out": st.instances_out,
                        "ms": round(1e3 * st.seconds, 2),
                        "removed": [{"index": x.index, "class": x.class_name, "reason": x.reason} for x in st.removed],
                        "metrics": {k: {str(i): _finite(float(v)) for i, v in m.items()} for k, m in st.metrics.items()}})
        return {"image": index, "name": ds.images[index][0], "images": len(ds), "version": r.key[2],
                "intrinsics": result.intrinsics.source,
                "ground_truth": [{"class": gt.class_of(k), "width_mm": 1e3 * w, "x_px": x, "depth_m": gt.depths_m[k],
                                  "near": gt.depths_m[k] is None or gt.depths_m[k] < analysis.MAX_GT_DEPTH_M,
                                  "matched_width_mm": None if m is None else 1e3 * m}
                                 for k, (w, x, m) in enumerate(zip(gt.widths_m, gt.x_px, matched))],
                "trunks": [{"class": t.class_name, "width_mm": round(1e3 * t.width_m, 2), "x_px": round(t.x_px, 1),
                            "depth_m": round(t.depth_m, 3), "confidence": round(t.confidence, 3)}
                           for t in result.trunks],
                "operations": ops, "total_ms": round(1e3 * result.total_seconds, 2)}

    def _get_frame(self, request: Request) -> Response:
        return json_response(self.frame(self._index(request)), headers={"Cache-Control": "no-store"})

    def picture(self, index: int, op: str, fmt: str = "jpg") -> tuple[bytes, str, int]:
        """(encoded image, content type, params version) of operation `op` on image `index`."""
        import cv2

        from seetree_appliance.perception.width.visualize import visualize_step

        if op not in OPERATION_BY_NAME:
            raise HttpError(404, f"query field 'op': unknown operation {op!r}; the operations are "
                                 f"{', '.join(OPERATION_BY_NAME)}")
        if fmt not in ("jpg", "jpeg", "png"):
            raise HttpError(400, f"query field 'format' must be jpg or png (got {fmt!r})")
        r = self.render(index)
        img = visualize_step(r.result, op, r.rgb, r.depth)
        bgr = np.ascontiguousarray(img[:, :, ::-1])
        if fmt == "png":
            ok, data = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            ctype = "image/png"
        else:
            ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 85])
            ctype = "image/jpeg"
        if not ok:
            raise HttpError(500, f"could not encode the {op} picture")
        return data.tobytes(), ctype, r.key[2]

    def _get_vis(self, request: Request) -> Response:
        index = self._index(request)
        op = request.query.get("op")
        if op is None:
            raise HttpError(400, f"query field 'op' is missing (one of {', '.join(OPERATION_BY_NAME)})")
        body, ctype, version = self.picture(index, op, request.query.get("format", "jpg").lower())
        return Response(200, body, ctype, {"Cache-Control": "no-store", "X-Tuning-Version": str(version)})

    # -- routes: controls ------------------------------------------------------------------------
    def _post_load(self, request: Request) -> Response:
        from seetree_appliance.display.web import read_json

        self.ctx.auth.require(request)
        body = read_json(request, {"path": str})
        if not body["path"].strip():
            raise HttpError(400, "field 'path' must not be empty (a folder with rgb/, depth/ and data/)")
        ds = self.load(body["path"])
        return json_response({"ok": True, "path": str(ds.path), "images": len(ds),
                              "names": [im[0] for im in ds.images]})

    def set_values(self, op_name: Any, values: Any) -> int:
        """Change parameters of one operation (the pipeline's step name); returns the new
        version. HttpError 400 naming the field for an unknown operation or parameter, a wrong
        type, or a value outside its bounds."""
        if not isinstance(op_name, str) or op_name not in OPERATION_BY_NAME:
            raise HttpError(400, f"field 'op': unknown operation {op_name!r}; the operations are "
                                 f"{', '.join(OPERATION_BY_NAME)}")
        op = OPERATION_BY_NAME[op_name]
        if not isinstance(values, dict) or not values:
            raise HttpError(400, "field 'values' must be an object of parameter: value, e.g. "
                                 f"{{\"{op.params[0][0]}\": ...}}")
        names = [p for p, _ in op.params] + (["include"] if op.optional else [])
        specs = _SCHEMA.specs(SECTION)
        changes = {}
        for name, raw in values.items():
            if name == "include" and not op.optional:
                raise HttpError(400, f"field 'values.include': operation {op.name!r} is required and cannot be "
                                     "switched off (the optional ones: "
                                     f"{', '.join(o.name for o in OPERATIONS if o.optional)})")
            if name not in names:
                raise HttpError(400, f"field 'values.{name}': operation {op.name!r} has no parameter {name!r}; "
                                     f"its parameters are {', '.join(names)}")
            key = config_key(op, name)
            try:
                changes[key] = tomlschema.check_value(specs[key], raw, "<request>")
            except ConfigError as exc:
                raise HttpError(400, f"{op.name}.{name}: {_problem(exc)} (config key {SECTION}.{key})") from None
        with self._lock:
            new = replace(self._config, **changes)
            try:
                pipeline_params(new, None, "<request>")
            except ConfigError as exc:
                raise HttpError(400, f"{_field_of(exc)}: {_problem(exc)}") from None
            if new != self._config:
                self._config = new
                self._version += 1
            return self._version

    def _post_params(self, request: Request) -> Response:
        from seetree_appliance.display.web import read_json

        self.ctx.auth.require(request)
        body = read_json(request, {"op": str, "values": dict})
        version = self.set_values(body["op"], body["values"])
        return json_response({"ok": True, "version": version, "state": self.state()["operations"]})

    def _post_reset(self, request: Request) -> Response:
        from seetree_appliance.display.web import read_json

        self.ctx.auth.require(request)
        body = read_json(request, {"to": str})
        if body["to"] == "defaults":
            cfg = WidthPipelineConfig()
        elif body["to"] == "saved":
            cfg = self._initial
        else:
            raise HttpError(400, f"field 'to' must be \"defaults\" or \"saved\" (got {body['to']!r})")
        with self._lock:
            if cfg != self._config:
                self._config = cfg
                self._version += 1
        return json_response({"ok": True, "version": self.version})

    def save(self) -> dict[str, Any]:
        path = self.ctx.config_path
        if not path:
            raise HttpError(400, "this appliance runs without a config file (no config_path); nothing to save "
                                 "into: start it with --config FILE")
        cfg = self.config
        note = f"saved by the tuning page {time.strftime('%Y-%m-%d %H:%M:%S')}"
        try:
            save_section(path, cfg, note)
        except ConfigError as exc:
            raise HttpError(400, str(exc)) from None
        with self._lock:
            self._initial = cfg
        logger.info("tuning: saved [%s] into %s", SECTION, path)
        return {"ok": True, "path": str(path), "section": SECTION, "values": cfg.as_dict(),
                "note": "the perception worker uses the saved values after a restart"}

    def _post_save(self, request: Request) -> Response:
        self.ctx.auth.require(request)
        return json_response(self.save())

    # -- the dataset run -------------------------------------------------------------------------
    def start_run(self) -> tuple[bool, dict]:
        """Start a run over the dataset with the current parameters; (started, status)."""
        ds = self._need_dataset()
        with self._lock:
            if self._run is not None and self._run.state == "running":
                return False, self.run_status()
            run = _Run(ds, self._config, self._version, len(ds))
            self._run = run
            self._run_thread = threading.Thread(target=self._run_dataset, args=(run,), name="tuning-run", daemon=True)
            self._run_thread.start()
        return True, self.run_status()

    def cancel_run(self) -> dict:
        with self._lock:
            run = self._run
        if run is not None:
            run.cancel.set()
        return self.run_status()

    def _run_route(self, request: Request) -> Response:
        if request.method != "POST":
            return json_response(self.run_status(), headers={"Cache-Control": "no-store"})
        from seetree_appliance.display.web import read_json

        self.ctx.auth.require(request)
        body = read_json(request) if request.body else {}
        if body.get("cancel"):
            return json_response({"started": False, **self.cancel_run()})
        started, status = self.start_run()
        return json_response({"started": started, **status})

    def run_status(self) -> dict[str, Any]:
        with self._lock:
            run, version = self._run, self._version
        if run is None:
            return {"state": "idle", "done": 0, "total": 0}
        end = run.finished if run.finished is not None else time.monotonic()
        out = {"state": run.state, "done": run.done, "total": run.total, "elapsed_s": round(end - run.started, 2),
               "error": run.error, "params_version": run.version, "stale": run.version != version}
        if run.state == "done":
            out["summary"] = run.summary
            out["mean_width_error_mm"] = run.summary.get("mean_width_error_mm")
        return out

    def _run_dataset(self, run: _Run) -> None:
        from seetree_appliance.perception import analysis
        from seetree_appliance.perception.width import WidthPipeline

        try:  # Linux: a thread is a task with its own nice value; the localizer comes first
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
        except (AttributeError, OSError):
            pass
        ds = run.dataset
        records: dict[str, dict] = {}

        def one(rgb: np.ndarray, depth: np.ndarray, source: str):
            if run.cancel.is_set():
                raise _Cancelled()
            name = Path(source).stem
            index = ds.index_of.get(name)
            if index is None:
                raise SeeTreeError(f"{source} appeared after the dataset was loaded; load it again")
            dets = self._detections_for(ds, index, rgb)
            result = WidthPipeline(pipeline_params(run.config, ds.intrinsics(index))).run(rgb, depth, dets,
                                                                                        source=source)
            records[name] = _record(index, name, result)
            return result

        def progress(n: int) -> None:
            run.done += n

        try:
            results = analysis.analyse(ds.path, one, progress=progress,
                                       edge=pipeline_params(run.config).edge_filter)
            ordered = []
            for r in results:
                rec = records[r.name]
                rec["error_mm"] = _image_error_mm(r)
                near = r.near or r.counted
                gt = {"trunk" if r.class_of(k) == "tree" else r.class_of(k) for k, n in enumerate(near) if n}
                rec["classes"] = sorted(set(rec["classes"]) | gt)  # detected (any score), or near in the truth
                ordered.append(rec)
            run.summary = analysis.finite_or_none(analysis.summarize(results))
            run.edges = _edges(ordered)
            run.results, run.records = results, ordered
            run.state = "done"
        except _Cancelled:
            run.state = "cancelled"
        except (SeeTreeError, HttpError) as exc:
            run.error = getattr(exc, "message", None) or str(exc)
            run.state = "failed"
        except Exception as exc:  # never expected: say so on the page and in the log
            logger.exception("tuning: the dataset run failed")
            run.error = f"internal error: {type(exc).__name__}: {exc}"
            run.state = "failed"
        finally:
            run.finished = time.monotonic()
            logger.info("tuning: dataset run %s after %d/%d images", run.state, run.done, run.total)

    # -- filtering and histograms ----------------------------------------------------------------
    def results(self, query: Mapping[str, str]) -> dict[str, Any]:
        """The images of the last completed run that pass the filters, their summary (mean
        width error, recall) and histograms."""
        filters = _parse_filters(query)
        with self._lock:
            run, version, ds = self._run, self._version, self._dataset
        if run is None or run.state != "done":
            n = len(ds) if ds is not None else 0
            return {"ran": False, "images_total": n, "images": list(range(n)), "count": n, "summary": None,
                    "histograms": {}, "filters": filters,
                    "note": "run the dataset to filter and to see histograms"}
        from seetree_appliance.perception import analysis

        keep = [k for k, rec in enumerate(run.records) if _passes(rec, filters)]
        subset = [run.results[k] for k in keep]
        records = [run.records[k] for k in keep]
        summary = analysis.finite_or_none(analysis.summarize(subset)) if subset else {
            "images": 0, "mean_width_error_mm": None, "recall": None}
        return {"ran": True, "images_total": len(run.records), "images": [r["image"] for r in records],
                "count": len(records), "summary": summary, "filters": filters,
                "mean_width_error_mm": summary.get("mean_width_error_mm"),
                "histograms": _histograms(records, run.edges), "params_version": run.version,
                "stale": run.version != version}

    def _get_results(self, request: Request) -> Response:
        return json_response(self.results(request.query), headers={"Cache-Control": "no-store"})


def _values(records: list[dict], name: str) -> list[float]:
    if name == "error_mm":
        return [r["error_mm"] for r in records if r["error_mm"] is not None]
    return [t[name] for r in records for t in r["trunks"] if t[name] is not None and math.isfinite(t[name])]


def _edges(records: list[dict]) -> dict[str, list[float]]:
    """Bin edges per histogram over the whole run, so that filtering does not move the bins."""
    out = {}
    for name in HISTOGRAMS:
        v = _values(records, name)
        if not v:
            out[name] = []
            continue
        lo, hi = float(min(v)), float(max(v))
        if hi - lo < 1e-9:
            lo, hi = lo - 0.5, hi + 0.5
        out[name] = [float(e) for e in np.linspace(lo, hi, HIST_BINS + 1)]
    return out


def _histograms(records: list[dict], edges: dict[str, list[float]]) -> dict[str, dict]:
    out = {}
    for name, label in HISTOGRAMS.items():
        v = _values(records, name)
        e = edges.get(name) or []
        counts = np.histogram(v, bins=e)[0].tolist() if e else []
        out[name] = {"label": label, "edges": e, "counts": counts, "n": len(v),
                     "mean": float(np.mean(v)) if v else None}
    return out


def _parse_filters(query: Mapping[str, str]) -> dict[str, Any]:
    known = {"contains_post", "contains_trunk", "no_estimate", "removed_by"} | {
        f"{n}_{side}" for n in RANGE_FILTERS for side in ("min", "max")}
    out: dict[str, Any] = {}
    for name, raw in query.items():
        if name in ("v", "_"):
            continue
        if name not in known:
            raise HttpError(400, f"query field {name!r}: unknown filter; the filters are {', '.join(sorted(known))}")
        if name in ("contains_post", "contains_trunk", "no_estimate"):
            if raw not in ("", "0", "1", "true", "false"):
                raise HttpError(400, f"query field {name!r} must be 1 or 0 (got {raw!r})")
            if raw in ("1", "true"):
                out[name] = True
        elif name == "removed_by":
            if raw == "":
                continue
            if raw not in OPERATION_BY_NAME:
                raise HttpError(400, f"query field 'removed_by': unknown operation {raw!r}; the operations are "
                                     f"{', '.join(OPERATION_BY_NAME)}")
            out[name] = raw
        else:
            if raw == "":
                continue
            try:
                value = float(raw)
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                raise HttpError(400, f"query field {name!r} must be a number (got {raw!r})")
            out[name] = value
    for n in RANGE_FILTERS:
        lo, hi = out.get(f"{n}_min"), out.get(f"{n}_max")
        if lo is not None and hi is not None and lo > hi:
            raise HttpError(400, f"query field '{n}_min' ({lo:g}) is above '{n}_max' ({hi:g})")
    return out


def _passes(rec: dict, f: Mapping[str, Any]) -> bool:
    if f.get("contains_post") and "post" not in rec["classes"]:
        return False
    if f.get("contains_trunk") and "trunk" not in rec["classes"]:
        return False
    if f.get("no_estimate") and rec["trunks"]:
        return False
    if "removed_by" in f and f["removed_by"] not in rec["removed_by"]:
        return False
    for n in RANGE_FILTERS:
        lo, hi = f.get(f"{n}_min"), f.get(f"{n}_max")
        if lo is None and hi is None:
            continue
        values = ([rec["error_mm"]] if rec["error_mm"] is not None else []) if n == "error_mm" else \
            [t[n] for t in rec["trunks"]]
        if not any((lo is None or v >= lo) and (hi is None or v <= hi) for v in values):
            return False  # an image passes a range when one of its estimates lies in it
    return True


def register(server: StatusHttpServer, ctx: Any, dataset: str | os.PathLike | None = None,
             segmenter: Any = None) -> TuningService:
    """Serve the tuning page on `server`: GET /tuning and the /api/tuning/... routes.
    `dataset`: a folder loaded at start (the config's choice; a missing one is reported on the
    page, not raised). `segmenter`: None takes the perception worker's (ctx.perception), else
    builds one from ctx.config.perception on first use."""
    return TuningService(ctx, dataset, segmenter).register(server)


__all__ = ["OPERATIONS", "SECTION", "TunableOperation", "TuningService", "WidthPipelineConfig", "pipeline_params",
           "register", "replace_table", "save_section", "write_atomic"]
