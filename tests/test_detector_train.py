"""Fine-tuning pieces: anchor matching, box encoding, the SSD loss, a tiny real fine-tune, and
the bench's JSON shape."""
import json

import numpy as np
import pytest
import torch

from services.common.cli import main
from services.detector.boxes import decode_boxes, ssd_anchor_spec, grid_anchors
from services.detector.config import DetectorConfig
from services.detector.train import encode_boxes, finetune, match_anchors, ssd_loss
from services.detector.weights import fetch_pretrained, load_detector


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


def test_bench_detector_json_shape(capsys):
    fetch_pretrained(DetectorConfig().cache_dir, log=lambda m: None)
    assert main(["bench", "detector", "--json", "--scenes", "1", "--frames-per-altitude", "1",
                 "--n", "3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"altitudes", "tile_ms", "fps"}
    assert set(out["altitudes"]) == {"10", "15", "20"}
    for alt in out["altitudes"].values():
        # the default weights also through the other onnxruntime engine (float vs int8)
        assert set(alt) == {"pretrained", "finetuned", "finetuned@onnxruntime"}
        for r in alt.values():
            assert set(r) == {"precision", "recall", "ap50", "fa_per_km2"}
            assert 0.0 <= r["precision"] <= 1.0 and 0.0 <= r["recall"] <= 1.0
    assert out["tile_ms"]["median"] > 0 and out["fps"] > 0
    by = out["tile_ms"]["by_backend_threads"]
    assert set(by) >= {"onnxruntime-int8", "onnxruntime", "torch"} and by["torch"]["1"] > 0
