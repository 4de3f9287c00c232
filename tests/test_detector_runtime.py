"""The int8 onnxruntime graph (the service's default backend, services/detector/runtime.py)
against the float graph it was quantised from, on held-out synthetic scenes (evaluation seeds
and terrain, never used in training or calibration): the same recall at 15 m, precision not
far below, and the cached graph is named by the weights' content."""
import numpy as np
import pytest

from services.detector.config import DetectorConfig
from services.detector.detect import PersonDetector
from services.detector.evaluate import eval_frames, evaluate
from services.detector.runtime import int8_path, model_digest
from services.detector.weights import load_detector


@pytest.fixture(scope="module")
def model():
    cfg = DetectorConfig()
    return load_detector("finetuned", cfg.cache_dir, cfg.finetuned_path)


def test_int8_keeps_recall_of_the_float_graph_on_held_out_scenes(model):
    cfg = DetectorConfig()
    frames = eval_frames(3, (15.0,), 3)[15.0]
    r = {b: evaluate(PersonDetector(model, cfg, backend=b), frames, cfg.score_threshold)
         for b in ("onnxruntime", "onnxruntime-int8")}
    f32, i8 = r["onnxruntime"], r["onnxruntime-int8"]
    assert f32["recall"] >= 0.7, f32  # the float graph itself works on these scenes
    assert i8["recall"] >= f32["recall"] - 0.05, r
    assert i8["precision"] >= f32["precision"] - 0.1, r


def test_int8_graph_is_cached_per_weights_content(model):
    cfg = DetectorConfig()
    det = PersonDetector(model, cfg, backend="onnxruntime-int8")
    assert det.runner.path == int8_path(model, cfg.cache_dir) and det.runner.path.is_file()
    other = load_detector("finetuned", cfg.cache_dir, cfg.finetuned_path)
    assert model_digest(other) == model_digest(model)
    with np.errstate(all="ignore"):
        p = next(other.parameters())
        p.data[0].add_(1.0)  # different weights -> a different cached graph
    assert model_digest(other) != model_digest(model)
