"""Fine-tuning pieces: anchor matching, box encoding, the SSD loss, a tiny real fine-tune, and
the bench's JSON shape."""
import json

import numpy as np
import pytest
import torch

from sar_app.cli import main
from services.detector.boxes import decode_boxes, ssd_anchor_spec, grid_anchors
from services.detector.config import DetectorConfig
from services.detector.evaluate import choose_threshold, precision_gate, pr_curve, recall_at_precision
from services.detector.synth import render_frames
from services.detector.train import (build_tiles, encode_boxes, finetune, match_anchors,
                                     split_point, ssd_loss)
from services.detector.weights import fetch_pretrained, load_detector

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)


@pytest.fixture(scope="module")
def anchors():
    return grid_anchors(ssd_anchor_spec(), [(19, 19), (10, 10), (5, 5), (3, 3), (2, 2), (1, 1)])


def test_encode_inverts_decode(anchors):
    rng = np.random.default_rng(0)
    idx = torch.from_numpy(rng.integers(0, len(anchors), 50))
    a = anchors[idx]
    c = torch.from_numpy(rng.uniform(0.2, 0.8, (50, 2))).float()
    hw = torch.from_numpy(rng.uniform(0.03, 0.4, (50, 2))).float()
    gt = torch.cat([c - hw / 2, c + hw / 2], dim=1)
    np.testing.assert_allclose(decode_boxes(encode_boxes(gt, a), a).numpy(), gt.numpy(), atol=1e-5)


def test_matching_forces_small_boxes_and_ignores_cut_persons(anchors):
    # a person 20 px wide in a 300 px tile: below every anchor's IoU 0.5, still gets one anchor
    small = np.array([[0.50, 0.50, 0.5667, 0.5667]], np.float32)
    lab, tgt = match_anchors(anchors, small, np.zeros((0, 4)))
    assert int((lab == 1).sum()) == 1
    i = int(torch.nonzero(lab == 1)[0, 0])
    np.testing.assert_allclose(decode_boxes(tgt[i:i + 1], anchors[i:i + 1]).numpy(), small, atol=1e-5)
    big = np.array([[0.2, 0.2, 0.5, 0.5]], np.float32)
    lab, _ = match_anchors(anchors, big, np.zeros((0, 4)))
    assert int((lab == 1).sum()) > 1
    # a person cut by the tile edge: anchors on it are neither positive nor negative
    lab, _ = match_anchors(anchors, np.zeros((0, 4)), big)
    assert int((lab == 1).sum()) == 0 and int((lab == -1).sum()) > 0
    # the loss: perfect logits/boxes cost ~nothing, wrong ones a lot
    lab, tgt = match_anchors(anchors, big, np.zeros((0, 4)))
    logits = torch.zeros(1, len(anchors), 2)
    logits[0, :, 1] = torch.where(lab == 1, 8.0, -8.0)
    c_good, b_good = ssd_loss(tgt[None], logits, lab[None], tgt[None])
    c_bad, b_bad = ssd_loss(torch.zeros(1, len(anchors), 4), -logits, lab[None], tgt[None])
    assert float(c_good) < 1e-3 and float(b_good) == 0.0
    assert float(c_bad) > 1.0 and float(b_bad) > 0.1


def test_tiny_finetune_lowers_the_loss():
    cfg = DetectorConfig()
    fetch_pretrained(cfg.cache_dir, log=lambda m: None)
    model = load_detector("pretrained", cfg.cache_dir, cfg.finetuned_path)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    s = finetune(model, cfg, n_frames=3, epochs=3, batch=8, lr=5e-4, log=lambda m: None)
    assert s["tiles"] > 0 and s["persons"] > 0
    h = s["history"]
    assert h[-1]["cls"] + h[-1]["box"] < h[0]["cls"] + h[0]["box"]
    after = model.state_dict()
    frozen = [k for k in after if k.startswith(("features.Conv.", "features.expanded_conv_5."))]
    trained = [k for k in after if k.startswith("box_predictors.0.")]
    assert frozen and trained
    assert all(torch.equal(after[k], before[k]) for k in frozen)
    assert any(not torch.equal(after[k], before[k]) for k in trained)
    with pytest.raises(ValueError, match="freeze_through"):
        finetune(model, cfg, n_frames=1, epochs=1, freeze_through="expanded_conv_14")


def test_clutter_scenes_and_hard_negative_mining():
    # clutter scenes hold no person, and many more bushes/rocks than the ordinary scenes
    lf = render_frames(200_000, "meadow", [15.0], 1, clutter=True)[0]
    assert len(lf.boxes) == 0 and len(lf.ignore) == 0
    cfg = DetectorConfig()
    fetch_pretrained(cfg.cache_dir, log=lambda m: None)
    model = load_detector("finetuned", cfg.cache_dir, cfg.finetuned_path)
    k = split_point(model, "expanded_conv_5")
    base = build_tiles(model, cfg, 3, k, seed=0, empty_keep=0.0, log=lambda m: None)
    assert base.n_hard_negatives == 0 and base.n_persons > 0
    with pytest.raises(ValueError, match="no training tiles"):
        build_tiles(model, cfg, 0, k, seed=0, clutter_frames=1, mine_score=1.01, empty_keep=0.0,
                    log=lambda m: None)
    # mine_score 0 keeps every clutter tile, > 1 none (random extras off): all-background
    every = build_tiles(model, cfg, 3, k, seed=0, empty_keep=0.0, clutter_frames=1,
                        mine_score=0.0, log=lambda m: None)
    none = build_tiles(model, cfg, 3, k, seed=0, empty_keep=0.0, clutter_frames=1,
                       mine_score=1.01, log=lambda m: None)
    assert none.n_hard_negatives == 0 and len(none.labels) == len(base.labels)
    assert every.n_hard_negatives >= 4
    assert len(every.labels) == len(base.labels) + every.n_hard_negatives
    mined = every.labels[len(base.labels):]
    assert int((mined != 0).sum()) == 0
    assert every.features.shape[0] == len(every.labels)
    with pytest.raises(ValueError, match="altitude"):
        finetune(model, cfg, n_frames=1, epochs=1, altitude_m=(20.0, 10.0))


# slow (make test-all): the bench's record over every backend (~30 s); the backends'
# figures themselves are tested in test_detector_runtime.py
@pytest.mark.slow
def test_bench_detector_record_shape(tmp_path, capsys):
    from sar_app.bench.detector import format_detector
    from services.detector.evaluate import EVAL_SEED_BASE
    from support.bench_record import bench_record
    fetch_pretrained(DetectorConfig().cache_dir, log=lambda m: None)
    rec = bench_record(capsys, tmp_path, "detector", "--scenes", "1", "--frames-per-altitude",
                       "1", "--n", "3")
    assert rec["seeds"] == [EVAL_SEED_BASE]         # the held-out scene scored
    assert rec["args"]["scenes"] == 1 and rec["config"]["run"] is not None
    out = rec["figures"]
    assert rec["headline"]["detector recall, synthetic held-out scenes, 15 m, finetuned"] == \
        out["altitudes"]["15"]["finetuned"]["recall"]
    assert rec["headline"]["detector frames/s through the pipeline, synthetic frames"] == \
        out["fps"]
    assert set(out) == {"altitudes", "tile_ms", "fps"}
    assert set(out["altitudes"]) == {"10", "15", "20"}
    for alt in out["altitudes"].values():
        # the default weights also through the other onnxruntime engine (float vs int8)
        assert set(alt) == {"pretrained", "finetuned", "finetuned@onnxruntime"}
        for r in alt.values():
            assert set(r) == {"precision", "recall", "ap50", "recall_at_p90", "fa_per_km2"}
            assert 0.0 <= r["precision"] <= 1.0 and 0.0 <= r["recall"] <= 1.0
    assert out["tile_ms"]["median"] > 0 and out["fps"] > 0
    by = out["tile_ms"]["by_backend_threads"]
    assert set(by) >= {"onnxruntime-int8", "onnxruntime", "torch"} and by["torch"]["1"] > 0
    assert "finetuned@onnxruntime" in format_detector(out)


@pytest.mark.slow   # every backend at 1 and 2 threads, side by side
def test_bench_detector_latency_record_shape(tmp_path, capsys):
    from sar_app.bench.detector import format_latency
    from support.bench_record import bench_record
    fetch_pretrained(DetectorConfig().cache_dir, log=lambda m: None)
    rec = bench_record(capsys, tmp_path, "detector-latency", "--n", "3", "--altitude", "20")
    assert rec["command"] == "sar bench detector-latency --n 3 --altitude 20.0"
    assert rec["seeds"] == []
    out = rec["figures"]
    assert set(out) == {"weights", "threads", "backend", "tile_ms", "frame", "fps",
                        "tile_ms_by_backend_threads"}
    assert out["frame"]["altitude_m"] == 20.0 and out["fps"] == out["frame"]["fps"] > 0
    assert out["tile_ms"]["median"] > 0
    assert rec["headline"] == {"detector tile latency, 300 x 300, median [ms]":
                               out["tile_ms"]["median"],
                               "detector frames/s, tiled 1280 x 720 frame": out["fps"]}
    assert set(out["tile_ms_by_backend_threads"]) >= {"onnxruntime-int8", "onnxruntime",
                                                      "torch", "torch_over_onnxruntime"}
    assert "frame at 20 m:" in format_latency(out)


def test_pr_curve_threshold_choice_and_recall_at_precision():
    # 10 persons; detections by score: 6 hits, a false alarm, 2 hits, 2 false alarms, 1 hit
    scores = np.array([.95, .9, .85, .8, .75, .7, .65, .6, .55, .5, .45, .4])
    tp = np.array([1, 1, 1, 1, 1, 1, 0, 1, 1, 0, 0, 1])
    th, prec, rec = pr_curve(scores, tp, 10)
    assert th[0] == .95 and prec[0] == 1.0 and rec[0] == 0.1
    assert rec[8] == 0.8 and prec[8] == 8 / 9
    # balanced point: at 0.55, precision 8/9 and recall 0.8; at 0.4, 9/12 and 0.9
    c = choose_threshold(scores, tp, 10)
    assert c["precision"] == round(8 / 9, 4) and c["recall"] == 0.8
    assert .5 < c["threshold"] < .55          # midway below the last detection kept
    assert recall_at_precision(scores, tp, 10, 0.9) == 0.6    # 6/6 before the first false alarm
    assert recall_at_precision(scores, tp, 10, 0.85) == 0.8
    # tied scores count together: a hit and a false alarm at the same score
    th, prec, rec = pr_curve(np.array([.9, .8, .8]), np.array([1, 1, 0]), 2)
    assert list(th) == [.9, .8] and prec[1] == 2 / 3
    with pytest.raises(ValueError, match="no scored detections"):
        choose_threshold(np.zeros(0), np.zeros(0, np.int8), 3)
    # the peak gate: lowest score down to which precision never falls under p_min
    g = precision_gate(scores, tp, 10, 0.9)
    assert g["score"] == .7 and g["precision"] == 1.0     # the false alarm at .65 gives 6/7
    g = precision_gate(scores, tp, 10, 0.85)
    assert g["score"] == .55 and g["precision"] == round(8 / 9, 4)
    with pytest.raises(ValueError, match="no score keeps"):
        precision_gate(np.array([.9]), np.array([0]), 1, 0.5)


def test_detector_calibrate_json(capsys, tmp_path):
    rec = tmp_path / "run.json"
    assert main(["detector", "calibrate", "--json", "--scenes", "1", "--frames-per-scene",
                 "1", "--record", str(rec)]) == 0
    out = json.loads(capsys.readouterr().out)["calibration"]
    assert out["seeds"].startswith("800000") and out["frames"] == 1 and out["persons"] > 0
    assert 0.0 < out["threshold"] < 1.0 and 0.0 <= out["precision"] <= 1.0
    assert out["peak_gate"]["p_min"] == 0.98 and (out["peak_gate"]["score"] is None
                                                  or 0.0 < out["peak_gate"]["score"] <= 1.0)
    # the recorded run gives the same choice again without running anything
    run = json.loads(rec.read_text())
    assert len(run["scores"]) == len(run["tp"]) > 0 and run["persons"] == out["persons"]
    assert main(["detector", "calibrate", "--json", "--from-record", str(rec)]) == 0
    again = json.loads(capsys.readouterr().out)["calibration"]
    assert (again["threshold"], again["precision"], again["recall"]) == (
        out["threshold"], out["precision"], out["recall"])


def test_configured_threshold_and_peak_gate_come_from_the_recorded_validation_run():
    """services/detector/weights/ssdlite_sar_finetuned.calibration.json is the run of
    `sar detector calibrate --json --record ...` (24 validation scenes, seeds 800000+, the
    default weights and engine): the config's frame_threshold and min_peak_score must be what
    calibrate's rules choose from it, and it must be a run of the shipped weights."""
    import hashlib
    from pathlib import Path
    from sar_app.commands.detector import choices_from_run
    weights = Path(__file__).resolve().parents[1] / DetectorConfig().finetuned_path
    run = json.loads(weights.with_suffix(".calibration.json").read_text())
    assert run["weights_sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()
    from services.detector.runtime import CALIBRATION_VERSION
    assert run["seeds"].startswith("800000") and run["backend"] == DetectorConfig().backend
    assert run["int8_calibration"] == CALIBRATION_VERSION      # the graph the run used
    got = choices_from_run(run)
    assert got["threshold"] == DetectorConfig().frame_threshold
    assert got["peak_gate"]["score"] == DetectorConfig().confirmation.min_peak_score
