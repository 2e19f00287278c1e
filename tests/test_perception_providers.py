"""Execution-provider preference and fallback, on this CPU-only machine.

TensorRT and CUDA are simulated by monkeypatching onnxruntime's provider list and session
constructor; the CPU session at the end of each fallback chain is a real one.
"""

from __future__ import annotations

import logging
import warnings

import numpy as np
import onnx
import onnxruntime
import pytest
from onnx import TensorProto, helper, numpy_helper

from seetree_appliance.errors import ConfigError, ModelError
from seetree_appliance.perception import Segmenter, SegmenterConfig

LOGGER = "seetree.perception"
ALL_PROVIDERS = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
REAL_SESSION = onnxruntime.InferenceSession


@pytest.fixture()
def model_path(tmp_path):
    """The smallest model the segmenter accepts: constant background-only semantic logits."""
    logits = np.zeros((1, 3, 8, 8), np.float32)
    node = helper.make_node("Constant", [], ["logits"], value=numpy_helper.from_array(logits))
    graph = helper.make_graph([node], "tiny",
                              [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 32, 32])],
                              [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, 3, 8, 8])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    path = tmp_path / "models" / "tiny.onnx"
    path.parent.mkdir()
    onnx.save(model, str(path))
    return path


def provider_name(entry) -> str:
    return entry[0] if isinstance(entry, tuple) else entry


class FakeOrt:
    """Records each session request; providers in `failing` raise as a broken EP would."""

    def __init__(self, failing: set[str]):
        self.failing = failing
        self.requests: list[list] = []

    def __call__(self, path, sess_options=None, providers=None):
        self.requests.append(list(providers))
        first = provider_name(providers[0])
        if first in self.failing:
            raise RuntimeError(f"[ONNXRuntimeError] : 1 : FAIL : {first} could not be created: "
                               "libnvinfer.so.10 missing")
        return REAL_SESSION(path, sess_options=sess_options, providers=["CPUExecutionProvider"])


def test_default_preference_on_a_cpu_only_machine_runs_on_cpu_and_says_so(model_path, caplog):
    with caplog.at_level(logging.INFO, logger=LOGGER):
        seg = Segmenter(model_path, SegmenterConfig(providers=("tensorrt", "cuda", "cpu")))
    assert seg.active_provider == "CPUExecutionProvider"
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("tensorrt, cuda not available" in m for m in warned)
    assert any("runs on CPUExecutionProvider" in r.getMessage() for r in caplog.records if r.levelno == logging.INFO)
    assert seg.segment(np.zeros((20, 40, 3), np.uint8)) == ()


def test_failing_tensorrt_and_cuda_fall_back_to_cpu(model_path, monkeypatch, caplog):
    fake = FakeOrt(failing={"TensorrtExecutionProvider", "CUDAExecutionProvider"})
    monkeypatch.setattr(onnxruntime, "get_available_providers", lambda: list(ALL_PROVIDERS))
    monkeypatch.setattr(onnxruntime, "InferenceSession", fake)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        seg = Segmenter(model_path, SegmenterConfig(providers=("tensorrt", "cuda", "cpu")))
    assert seg.active_provider == "CPUExecutionProvider"
    # each try asks for the provider and the ones after it, so TensorRT can hand nodes to CUDA
    requested = [[provider_name(e) for e in r] for r in fake.requests]
    assert requested == [ALL_PROVIDERS, ALL_PROVIDERS[1:], ALL_PROVIDERS[2:]]
    messages = [r.getMessage() for r in caplog.records]
    assert any("tensorrt failed to start" in m and "libnvinfer.so.10 missing" in m and "falling back to cuda" in m
               for m in messages)
    assert any("cuda failed to start" in m and "falling back to cpu" in m for m in messages)


def test_tensorrt_is_asked_for_fp16_and_an_engine_cache_beside_the_model(model_path, monkeypatch):
    fake = FakeOrt(failing=set())
    monkeypatch.setattr(onnxruntime, "get_available_providers", lambda: list(ALL_PROVIDERS))
    monkeypatch.setattr(onnxruntime, "InferenceSession", fake)
    Segmenter(model_path, SegmenterConfig(providers=("tensorrt", "cpu")))
    name, options = fake.requests[0][0]
    cache_dir = model_path.parent / "trt_cache"
    assert name == "TensorrtExecutionProvider"
    assert options == {"trt_fp16_enable": "True", "trt_engine_cache_enable": "True",
                       "trt_engine_cache_path": str(cache_dir)}
    assert cache_dir.is_dir()
    assert fake.requests[0][1] == "CPUExecutionProvider"


def test_engine_cache_dir_and_fp16_are_configurable(model_path, tmp_path, monkeypatch):
    fake = FakeOrt(failing=set())
    monkeypatch.setattr(onnxruntime, "get_available_providers", lambda: list(ALL_PROVIDERS))
    monkeypatch.setattr(onnxruntime, "InferenceSession", fake)
    Segmenter(model_path, SegmenterConfig(providers=("tensorrt",), trt_fp16=False,
                                          trt_engine_cache_dir=tmp_path / "engines"))
    _, options = fake.requests[0][0]
    assert options["trt_fp16_enable"] == "False" and options["trt_engine_cache_path"] == str(tmp_path / "engines")


def test_a_provider_onnxruntime_silently_drops_is_reported(model_path, monkeypatch, caplog):
    # the real onnxruntime, told CUDA exists, warns and quietly runs on the CPU
    monkeypatch.setattr(onnxruntime, "get_available_providers", lambda: list(ALL_PROVIDERS[1:]))
    with warnings.catch_warnings(), caplog.at_level(logging.WARNING, logger=LOGGER):
        warnings.simplefilter("ignore")
        seg = Segmenter(model_path, SegmenterConfig(providers=("cuda", "cpu")))
    assert seg.active_provider == "CPUExecutionProvider"
    assert any("requested execution provider cuda" in r.getMessage() and "runs it on CPUExecutionProvider"
               in r.getMessage() for r in caplog.records)


def test_no_requested_provider_available_is_a_config_error(model_path):
    with pytest.raises(ConfigError, match=r"key 'providers': none of the providers tensorrt, cuda is available.*\"cpu"):
        Segmenter(model_path, SegmenterConfig(providers=("tensorrt", "cuda")))


def test_every_provider_failing_is_a_model_error(model_path, monkeypatch):
    monkeypatch.setattr(onnxruntime, "get_available_providers", lambda: list(ALL_PROVIDERS[1:]))
    monkeypatch.setattr(onnxruntime, "InferenceSession", FakeOrt(failing=set(ALL_PROVIDERS[1:])))
    with pytest.raises(ModelError) as caught:
        Segmenter(model_path, SegmenterConfig(providers=("cuda", "cpu")))
    message = str(caught.value)
    assert str(model_path) in message and "no execution provider could run it; cpu failed with" in message
    assert caught.value.__cause__ is None and "\n" not in message


def test_a_corrupt_file_is_not_retried_on_other_providers(tmp_path, monkeypatch):
    path = tmp_path / "corrupt.onnx"
    path.write_bytes(b"\x08\x07 this is not a protobuf model \xff\xfe" * 20)
    requests = []

    def real_session_recording(p, sess_options=None, providers=None):
        requests.append(providers)
        return REAL_SESSION(p, sess_options=sess_options, providers=["CPUExecutionProvider"])

    monkeypatch.setattr(onnxruntime, "get_available_providers", lambda: list(ALL_PROVIDERS))
    monkeypatch.setattr(onnxruntime, "InferenceSession", real_session_recording)
    with pytest.raises(ModelError, match="cannot load it as an ONNX model"):
        Segmenter(path, SegmenterConfig(providers=("tensorrt", "cuda", "cpu")))
    assert len(requests) == 1
