"""Inference backends for the SSD's network (box encodings + class logits; decoding and NMS
stay in torch, services.detector.model.SSD.postprocess).

- `onnxruntime` (the default): the torch model is exported to ONNX in memory when a detector
  is made (about a second) and run by onnxruntime's CPU engine, which fuses conv + ReLU6 and
  picks depthwise kernels that eager torch lacks: 14 ms per 300 x 300 tile on one thread
  against 27.5 ms for eager torch (channels-last), 10.4 against 15.2 ms on two (measured side
  by side with `sar bench detector-latency --json`, which prints both).
- `torch`: eager torch, the reference; fine-tuning uses it because its weights change.

Both give the same outputs to float rounding (tests/test_detector_parity.py runs both).
"""
from __future__ import annotations

import copy
import io
import warnings

import numpy as np
import torch
import torch.nn.functional as F

from services.detector.model import SSD, TFConv2d

BACKENDS = ("onnxruntime", "torch")


class TorchRunner:
    name = "torch"

    def __init__(self, model: SSD, threads: int):
        self.model = model.eval().to(memory_format=torch.channels_last)
        self.threads = threads

    def __call__(self, x: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        torch.set_num_threads(self.threads)
        xt = torch.from_numpy(x).contiguous(memory_format=torch.channels_last)
        # Dark or flat image regions drive activations into float32 denormals, which are
        # ~10x slower on x86. Flushing them changes no detection; it is a process-wide FPU
        # mode, so it is switched on around the forward pass only.
        torch.set_flush_denormal(True)
        try:
            with torch.inference_mode():
                return self.model(xt)
        finally:
            torch.set_flush_denormal(False)


def export_onnx(model: SSD) -> bytes:
    """The network as ONNX bytes (dynamic batch, the spec's input size). TFConv2d's grown
    SAME-padding kernels are materialised first: the exporter cannot take a weight that is
    padded at run time."""
    m = copy.deepcopy(model).eval().to(memory_format=torch.contiguous_format)
    for mod in m.modules():
        if isinstance(mod, TFConv2d) and mod.grow != (0, 0):
            mod.weight = torch.nn.Parameter(
                F.pad(mod.weight.data, (mod.grow[1], 0, mod.grow[0], 0)), requires_grad=False)
            mod.grow = (0, 0)
    h, w = model.spec.input_hw
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # the tracer warns about TFConv2d's shape test: the export is for the planned size
        warnings.simplefilter("ignore")
        torch.onnx.export(m, (torch.zeros(1, 3, h, w),), buf, dynamo=False,
                          input_names=["image"], output_names=["box_encodings", "class_logits"],
                          dynamic_axes={"image": {0: "batch"}}, opset_version=17)
    return buf.getvalue()


class OnnxRunner:
    name = "onnxruntime"

    def __init__(self, model: SSD, threads: int):
        import onnxruntime as ort
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # Worker threads that spin for work steal a core from the sim and the controller on
        # a 2-core machine; denormals: see TorchRunner.
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        so.add_session_config_entry("session.set_denormal_as_zero", "1")
        self.session = ort.InferenceSession(export_onnx(model), so,
                                            providers=["CPUExecutionProvider"])

    def __call__(self, x: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        rel, logits = self.session.run(None, {"image": np.ascontiguousarray(x, np.float32)})
        return torch.from_numpy(rel), torch.from_numpy(logits)


def make_runner(model: SSD, backend: str, threads: int):
    if backend == "onnxruntime":
        return OnnxRunner(model, threads)
    if backend == "torch":
        return TorchRunner(model, threads)
    raise ValueError(f"detector backend must be one of {BACKENDS}, got {backend!r}")
