"""An onnxruntime session on the best execution provider that works.

Preference is a tuple of short names, e.g. ("tensorrt", "cuda", "cpu"). Names this
onnxruntime build does not offer are skipped with a warning. The rest are tried in order;
each try requests the provider *and those after it*, so that TensorRT can hand the nodes it
cannot run to CUDA, and CUDA to the CPU. A try that raises is logged and the next one is
made. A file that is not a loadable model fails at once: another provider would not help.
"""

from __future__ import annotations

import logging
from pathlib import Path

import onnxruntime as ort

from seetree_appliance.errors import ConfigError, ModelError
from seetree_appliance.perception.settings import SegmenterConfig

logger = logging.getLogger("seetree.perception")

ORT_PROVIDER_NAMES = {
    "tensorrt": "TensorrtExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "cpu": "CPUExecutionProvider",
}
# onnxruntime's own error kinds that mean "this file is not a usable model", whatever the provider
_MODEL_LOAD_ERRORS = ("InvalidProtobuf", "InvalidGraph", "NoModel", "NoSuchFile", "ModelLoadCanceled")


def ort_reason(error: Exception) -> str:
    """onnxruntime's message without its '[ONNXRuntimeError] : 7 : KIND :' prefix, one line."""
    text = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
    if "failed:" in text:
        text = text.split("failed:", 1)[1]
    elif " : " in text:
        text = text.rsplit(" : ", 1)[1]
    text = text.strip().rstrip(".")
    return text if len(text) <= 240 else text[:237] + "..."


def is_model_load_error(error: Exception) -> bool:
    return type(error).__name__ in _MODEL_LOAD_ERRORS or "Load model from" in str(error)


def session_options(config: SegmenterConfig) -> ort.SessionOptions:
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3  # errors only: failures reach the user as ModelError instead
    if config.intra_op_threads:
        options.intra_op_num_threads = config.intra_op_threads
    return options


def provider_entry(name: str, config: SegmenterConfig, model_path: Path) -> str | tuple[str, dict[str, str]]:
    """The `providers=` entry for one short name; TensorRT gets fp16 and an engine cache."""
    ort_name = ORT_PROVIDER_NAMES[name]
    if name != "tensorrt":
        return ort_name
    cache_dir = config.engine_cache_dir(model_path)
    cache_dir.mkdir(parents=True, exist_ok=True)  # an OSError here counts as TensorRT failing
    return ort_name, {
        "trt_fp16_enable": "True" if config.trt_fp16 else "False",
        "trt_engine_cache_enable": "True",
        "trt_engine_cache_path": str(cache_dir),
    }


def usable_providers(config: SegmenterConfig) -> list[str]:
    """The configured short names this onnxruntime build offers, in preference order."""
    available = ort.get_available_providers()
    usable = [n for n in config.providers if ORT_PROVIDER_NAMES[n] in available]
    missing = [n for n in config.providers if n not in usable]
    if missing:
        logger.warning("execution provider(s) %s not available in this onnxruntime build (it offers %s); skipped",
                       ", ".join(missing), ", ".join(available))
    if not usable:
        raise ConfigError(config.source, f"none of the providers {', '.join(config.providers)} is available "
                          f"(this onnxruntime offers {', '.join(available)}); add \"cpu\" to the list",
                          section="perception", key="providers")
    return usable


def create_session(model_path: Path, config: SegmenterConfig) -> tuple[ort.InferenceSession, str]:
    """(session, active onnxruntime provider name) for a model file that exists."""
    candidates = usable_providers(config)
    options = session_options(config)
    for i, name in enumerate(candidates):
        try:
            entries = [provider_entry(n, config, model_path) for n in candidates[i:]]
            session = ort.InferenceSession(str(model_path), sess_options=options, providers=entries)
        except Exception as error:  # noqa: BLE001 - a provider's start-up can raise anything
            if is_model_load_error(error):
                raise ModelError(str(model_path), f"onnxruntime cannot load it as an ONNX model ({ort_reason(error)})",
                                 hint="Check that the file is a complete .onnx export "
                                 "(re-copy or re-export it).") from None
            if i == len(candidates) - 1:
                raise ModelError(str(model_path), f"no execution provider could run it; {name} failed with: "
                                 f"{ort_reason(error)}", hint="Re-export the model for onnxruntime "
                                 f"{ort.__version__} (opset 17 is known to work).") from None
            logger.warning("execution provider %s failed to start for %s (%s); falling back to %s",
                           name, model_path, ort_reason(error), candidates[i + 1])
            continue
        active = session.get_providers()[0]
        if active != ORT_PROVIDER_NAMES[name]:
            logger.warning("requested execution provider %s for %s, but onnxruntime runs it on %s",
                           name, model_path, active)
        logger.info("segmenter model %s runs on %s", model_path, active)
        return session, active
    raise AssertionError("unreachable: usable_providers never returns an empty list")
