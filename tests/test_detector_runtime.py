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


def test_int8_agrees_box_by_box_with_the_float_graph(model):
    """Not only the same recall: the same boxes. Every float detection >= the score threshold
    on held-out frames is reproduced by the int8 engine (IoU >= 0.5), few new ones appear."""
    from services.detector.evaluate import box_agreement
    from services.detector.synth import frame_person_px
    cfg = DetectorConfig()
    frames = eval_frames(2, (15.0,), 3)[15.0]
    dets = {b: [PersonDetector(model, cfg, backend=b).detect(
                lf.image_rgb, person_px=frame_person_px(lf, cfg.person_width_m))
                for lf in frames] for b in ("onnxruntime", "onnxruntime-int8")}
    r = box_agreement(dets["onnxruntime"], dets["onnxruntime-int8"], cfg.frame_threshold)
    assert r["ref_boxes"] >= 10, r
    assert r["reproduced"] >= 0.9 and r["new"] <= 0.15, r
    assert r["score_diff_median"] <= 0.05, r
    # the measure can fail: against boxes shifted by their own width, nothing is reproduced
    from services.detector.detect import Detection

    def shift(b):
        w = b[2] - b[0]
        return (b[0] + w, b[1], b[2] + w, b[3])
    shifted = [[Detection("person", d.score, shift(d.box_xyxy_px)) for d in f]
               for f in dets["onnxruntime"]]
    assert box_agreement(dets["onnxruntime"], shifted, cfg.frame_threshold)["reproduced"] == 0.0


def test_engines_leave_the_callers_fpu_mode_as_they_found_it(model):
    """Each engine flushes denormals around its own forward pass only: after making and running
    one, the thread reads a float32 denormal as itself (onnxruntime's session otherwise leaves
    denormals-as-zero set on the thread that made it, and a PX4 INT32 parameter 7, carried
    in a float, read 0 in the same process)."""
    import struct

    def denormal_survives() -> bool:
        x = struct.unpack("<f", struct.pack("<i", 7))[0]
        return struct.unpack("<i", struct.pack("<f", x))[0] == 7

    cfg = DetectorConfig()
    tile = np.zeros((1, 3, 300, 300), np.float32)
    for backend in ("torch", "onnxruntime", "onnxruntime-int8"):
        runner = PersonDetector(model, cfg, backend=backend).runner
        assert denormal_survives(), backend
        runner(tile)
        assert denormal_survives(), backend
