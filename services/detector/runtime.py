"""Inference backends for the SSD's network (box encodings + class logits; decoding and NMS
stay in torch, services.detector.model.SSD.postprocess).

- `onnxruntime` (the default): the torch model is exported to ONNX in memory when a detector
  is made (about a second) and run by onnxruntime's CPU engine, which fuses conv + ReLU6 and
  picks depthwise kernels that eager torch lacks (`sar bench detector-latency --json` times
  every backend side by side; services/detector/README.md has the figures).
- `onnxruntime-int8`: the same graph quantised to int8 (static, per-channel weights, QDQ)
  with onnxruntime's quantisation tool, calibrated on tiles the sim's renderer makes from
  training scenes (never the held-out evaluation seeds); faster per tile than float where
  the CPU has int8 dot-product instructions (VNNI). Built once per weights file and
  onnxruntime version and cached under `detector.cache_dir`/onnx (`sar detector quantize`,
  also run by `make venv`; the service builds it itself if it is missing). Its accuracy is
  measured, not assumed: `sar bench detector` evaluates every backend on the held-out scenes.
- `torch`: eager torch, the reference; fine-tuning uses it because its weights change.

torch and onnxruntime give the same outputs to float rounding (tests/test_detector_parity.py
runs both); int8 is checked against the held-out scenes (tests/test_detector_runtime.py).
"""
from __future__ import annotations

import contextlib
import copy
import hashlib
import io
import json
import logging
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from services.detector.config import target_person_px
from services.detector.model import SSD, TFConv2d

BACKENDS = ("onnxruntime-int8", "onnxruntime", "torch")
FLOAT_BACKENDS = ("onnxruntime", "torch")  # reproduce the TF graph to float rounding
log = logging.getLogger("sar.detector")


@contextlib.contextmanager
def denormals_flushed():
    """Flush float32 denormals to zero inside the block only. Dark or flat image regions drive
    activations into denormals, ~10x slower on x86; flushing them changes no detection. It is
    the calling thread's FPU mode, which other code on the thread (a PX4 INT32 parameter
    carried in a float is a denormal) must not inherit."""
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


class TorchRunner:
    name = "torch"

    def __init__(self, model: SSD, threads: int):
        self.model = model.eval().to(memory_format=torch.channels_last)
        self.threads = threads

    def __call__(self, x: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        torch.set_num_threads(self.threads)
        xt = torch.from_numpy(x).contiguous(memory_format=torch.channels_last)
        with denormals_flushed(), torch.inference_mode():
            return self.model(xt)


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


def _session(model_bytes_or_path, threads: int):
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Worker threads that spin for work steal a core from the sim and the controller on
    # a 2-core machine; denormals: see denormals_flushed.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.set_denormal_as_zero", "1")
    src = str(model_bytes_or_path) if isinstance(model_bytes_or_path, Path) else model_bytes_or_path
    try:
        return ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])
    finally:
        # the session sets denormals-as-zero on the thread that made it and leaves it so:
        # cleared here, and set around each run only (denormals_flushed)
        torch.set_flush_denormal(False)


class OnnxRunner:
    name = "onnxruntime"

    def __init__(self, model: SSD, threads: int):
        self.session = _session(export_onnx(model), threads)

    def __call__(self, x: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        with denormals_flushed():
            rel, logits = self.session.run(None, {"image": np.ascontiguousarray(x, np.float32)})
        return torch.from_numpy(rel), torch.from_numpy(logits)


def model_digest(model: SSD) -> str:
    """Content hash of a model (spec + weights): names the cached int8 graph."""
    h = hashlib.sha256(json.dumps(model.spec.to_dict(), sort_keys=True).encode())
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def int8_path(model: SSD, cache_dir: str | os.PathLike) -> Path:
    import onnxruntime as ort
    return (Path(cache_dir).expanduser() / "onnx"
            / f"ssd-{model_digest(model)}-int8-{CALIBRATION_VERSION}-ort{ort.__version__}.onnx")


# Calibration: tiles of training-distribution scenes (seeds above the fine-tuning set's, on
# its terrains; the held-out evaluation seeds are never used), cut as the service cuts them,
# and tiles of the real frames' *train* part (data/real_aerial, services/detector/splits.py)
# when the checkout has it, so the ranges cover what real frames bring too (how well int8
# follows the float graph on real frames: services/detector/README.md).
CALIBRATION_SEED_BASE = 500_000
CALIBRATION_FRAMES = 12
CALIBRATION_REAL_FRAMES = 12
# in the cached graph's name: a new calibration, a new file (c3: the train part of the group
# split, which differs from the frame-level split c2 took its real tiles from)
CALIBRATION_VERSION = "c3"


def calibration_batch(model: SSD, cfg, n_frames: int = CALIBRATION_FRAMES) -> np.ndarray:
    from services.detector.synth import TRAIN_TERRAINS, frame_person_px, render_frames
    from services.detector.tiling import cut_tiles, plan_tiles, tile_overlap_px
    tiles_out = []
    for i in range(n_frames):
        lf, = render_frames(CALIBRATION_SEED_BASE + i, TRAIN_TERRAINS[i % len(TRAIN_TERRAINS)],
                            [(10.0, 25.0)], 1)
        ppx = frame_person_px(lf, cfg.person_width_m)
        ov = tile_overlap_px(ppx, cfg.person_width_m, cfg.person_length_m, cfg.tile_overlap_px)
        tiles = plan_tiles(lf.image_rgb.shape[:2], ppx, model.spec.input_hw,
                           target_person_px(cfg, model), ov, cfg.max_tiles)
        tiles_out.append(cut_tiles(lf.image_rgb, tiles, model.spec.input_hw)[:4])
    tiles_out += _real_calibration_tiles(model, cfg)
    batch = np.concatenate(tiles_out)
    return model.preprocess(torch.from_numpy(batch)).numpy()


def _real_calibration_tiles(model: SSD, cfg) -> list[np.ndarray]:
    """4 tiles (the first with a person, then spread over the frame) of every k-th real
    train-split frame, up to CALIBRATION_REAL_FRAMES."""
    from services.detector.datasets import load_sources
    from services.detector.real_frame import DatasetError
    from services.detector.tiling import cut_tiles, plan_tiles, tile_overlap_px
    root = Path(__file__).resolve().parents[2] / "data" / "real_aerial"
    if not root.is_dir():
        return []
    try:
        frames = load_sources(root, split="train")
    except DatasetError as exc:
        log.warning("int8 calibration without real frames: %s", exc)
        return []
    step = max(1, len(frames) // CALIBRATION_REAL_FRAMES)
    out = []
    for f in frames[::step][:CALIBRATION_REAL_FRAMES]:
        img = f.load_rgb()
        ppx = f.person_px(cfg.person_width_m)
        ov = tile_overlap_px(ppx, cfg.person_width_m, cfg.person_length_m, cfg.tile_overlap_px)
        tiles = plan_tiles(img.shape[:2], ppx, model.spec.input_hw,
                           target_person_px(cfg, model), ov, cfg.max_tiles)
        pick = [i for i, t in enumerate(tiles) if any(
            t.x0 <= (b[0] + b[2]) / 2 < t.x0 + t.w and t.y0 <= (b[1] + b[3]) / 2 < t.y0 + t.h
            for b in f.boxes)][:1]
        pick += [int(i) for i in np.linspace(0, len(tiles) - 1, 4 - len(pick))]
        out.append(cut_tiles(img, [tiles[i] for i in pick], model.spec.input_hw))
    return out


def build_int8(model: SSD, cfg, out: Path) -> Path:
    """Quantise the exported graph with onnxruntime's static quantiser; writes `out`."""
    from onnxruntime.quantization import (CalibrationDataReader, QuantFormat, QuantType,
                                          quantize_static)
    from onnxruntime.quantization.shape_inference import quant_pre_process
    calib = calibration_batch(model, cfg)

    class Reader(CalibrationDataReader):
        def __init__(self):
            self._it = iter(calib[i:i + 1] for i in range(len(calib)))

        def get_next(self):
            x = next(self._it, None)
            return None if x is None else {"image": x}

    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        f32, pre, q = Path(tmp) / "f32.onnx", Path(tmp) / "pre.onnx", Path(tmp) / "int8.onnx"
        f32.write_bytes(export_onnx(model))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            quant_pre_process(str(f32), str(pre))
            # Min-max calibration: percentile calibration and float box predictors were tried
            # and gained little (services/detector/README.md).
            quantize_static(str(pre), str(q), Reader(), quant_format=QuantFormat.QDQ,
                            per_channel=True, activation_type=QuantType.QUInt8,
                            weight_type=QuantType.QInt8)
        os.replace(q, out)  # atomic: a concurrent reader never sees half a file
    return out


class OnnxInt8Runner(OnnxRunner):
    name = "onnxruntime-int8"

    def __init__(self, model: SSD, threads: int, cfg=None):
        from services.detector.config import DetectorConfig
        cfg = cfg or DetectorConfig()
        path = int8_path(model, cfg.cache_dir)
        if not path.is_file():
            log.info("building the int8 detector graph %s (once per weights file)", path.name)
            build_int8(model, cfg, path)
        self.path = path
        self.session = _session(path, threads)


def make_runner(model: SSD, backend: str, threads: int, cfg=None):
    if backend == "onnxruntime-int8":
        return OnnxInt8Runner(model, threads, cfg)
    if backend == "onnxruntime":
        return OnnxRunner(model, threads)
    if backend == "torch":
        return TorchRunner(model, threads)
    raise ValueError(f"detector backend must be one of {BACKENDS}, got {backend!r}")
