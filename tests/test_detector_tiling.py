"""Tiling geometry, cross-tile merge, and tiled detection mapping boxes back to the frame."""
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from services.detector.boxes import box_iou
from services.detector.config import DetectorConfig
from services.detector.detect import PersonDetector, merge_across_tiles
from services.detector.tiling import (ground_range_m, person_width_px, plan_tiles,
                                      tile_overlap_px)
from services.detector.weights import fetch_pretrained, load_detector

FX_PI_1280 = 640.0 / math.tan(math.radians(62.2) / 2)  # 1061 px


@pytest.mark.parametrize("altitude", [10.0, 15.0, 20.0, 25.0])
def test_person_spans_target_pixels_at_model_input(altitude):
    ppx = person_width_px(FX_PI_1280, ground_range_m(altitude), 0.5)
    ov = tile_overlap_px(ppx, 0.5, 1.8, 32)
    tiles = plan_tiles((720, 1280), ppx, (300, 300), target_px=30.0, overlap_px=ov, max_tiles=64)
    for t in tiles:
        scale = 300.0 / t.w
        assert ppx * scale >= 30.0 - 0.5, (altitude, t)
        assert 0 <= t.x0 and t.x0 + t.w <= 1280 and 0 <= t.y0 and t.y0 + t.h <= 720
    # every pixel covered; neighbours overlap by a person's length (lying person fits whole)
    cover = np.zeros((720, 1280), bool)
    for t in tiles:
        cover[t.y0:t.y0 + t.h, t.x0:t.x0 + t.w] = True
    assert cover.all()
    xs = sorted({t.x0 for t in tiles})
    if len(xs) > 1:
        w = tiles[0].w
        assert min(w - (b - a) for a, b in zip(xs, xs[1:])) >= min(ov, w // 2)


def test_more_tiles_with_altitude_and_cap_holds():
    n = [len(plan_tiles((720, 1280), person_width_px(FX_PI_1280, a), overlap_px=0))
         for a in (10.0, 15.0, 25.0)]
    assert n[0] <= n[1] <= n[2]  # higher = smaller persons = smaller, more tiles
    # a person far away (3 px) would need hundreds of tiles: the cap grows the tiles instead
    tiles = plan_tiles((2250, 4000), 3.0, max_tiles=20, overlap_px=0)
    assert len(tiles) <= 20
    assert plan_tiles((720, 1280), None)[0].w == 300  # no altitude: 1:1 tiles
    with pytest.raises(ValueError, match="altitude"):
        ground_range_m(-1.0)
    with pytest.raises(ValueError, match="person_px"):
        plan_tiles((720, 1280), -2.0)


def test_merge_drops_duplicates_and_cut_halves_keeps_neighbours():
    boxes = np.array([[100, 100, 140, 200],    # whole person (tile A)
                      [102, 101, 141, 199],    # same person from tile B
                      [100, 150, 140, 200],    # lower half, cut by tile B's top edge
                      [300, 100, 340, 200]],   # another person
                     dtype=float)
    scores = np.array([0.9, 0.8, 0.85, 0.7])
    touch = np.array([False, False, True, False])
    keep = merge_across_tiles(boxes, scores, touch, iou_threshold=0.5)
    assert sorted(keep.tolist()) == [0, 3]
    # the same half box NOT at a tile border is a separate detection (IoU 0.5 not > 0.5)
    keep = merge_across_tiles(boxes, scores, np.zeros(4, bool), iou_threshold=0.5)
    assert 2 in keep.tolist()


@pytest.fixture(scope="module")
def detector():
    cfg = DetectorConfig()
    fetch_pretrained(cfg.cache_dir, log=lambda m: None)
    return PersonDetector(load_detector("pretrained", cfg.cache_dir, cfg.finetuned_path), cfg)


def test_tiled_detection_maps_back_to_frame_pixels(detector):
    """Paste a real photo of a person into a large grey frame: tiled detection finds it where
    it was pasted (one batched pass over all tiles)."""
    fix = Path(__file__).parent / "fixtures" / "detector" / "camera.jpg"
    person = cv2.cvtColor(cv2.imread(str(fix)), cv2.COLOR_BGR2RGB)
    person = cv2.resize(person, (256, 256), interpolation=cv2.INTER_AREA)
    frame = np.full((720, 1280, 3), 128, np.uint8)
    x0, y0 = 700, 300
    frame[y0:y0 + 256, x0:x0 + 256] = person
    whole = detector.detect_whole(person)
    assert whole, "the pasted photo alone must be detected"
    bx = whole[0].box_xyxy_px
    want = torch.tensor([[bx[0] + x0, bx[1] + y0, bx[2] + x0, bx[3] + y0]])
    # person_px 60: tiles of 600 px source, several of them over the 1280 x 720 frame
    assert len(detector.plan(frame.shape[:2], 60.0)) > 1
    dets = detector.detect_tiled(frame, person_px=60.0)
    assert dets
    ious = box_iou(want, torch.tensor([d.box_xyxy_px for d in dets]))[0]
    assert float(ious.max()) >= 0.7


def test_tile_scales_tile_the_frame_again_and_merge(detector):
    """Each of detector.tile_scales plans the frame's tiles at that multiple of the expected
    body width; the detections of all scales are merged as across tiles, so a scale given
    twice changes nothing, and a second scale finds the pasted person at its own size too."""
    fix = Path(__file__).parent / "fixtures" / "detector" / "camera.jpg"
    person = cv2.resize(cv2.cvtColor(cv2.imread(str(fix)), cv2.COLOR_BGR2RGB), (256, 256),
                        interpolation=cv2.INTER_AREA)
    frame = np.full((720, 1280, 3), 128, np.uint8)
    frame[300:556, 700:956] = person
    one = detector.detect_tiled(frame, person_px=60.0)
    model, cfg = detector.model, detector.cfg

    def with_scales(scales):
        return PersonDetector(model, cfg.model_copy(update={"tile_scales": scales}),
                              backend=detector.backend)
    twice = with_scales([1.0, 1.0]).detect_tiled(frame, person_px=60.0)
    # (a different batching of the same tiles may move a score in its last bits)
    assert len(twice) == len(one) and one
    assert np.allclose([d.box_xyxy_px for d in twice], [d.box_xyxy_px for d in one], atol=0.5)
    assert np.allclose([d.score for d in twice], [d.score for d in one], atol=1e-3)
    two = with_scales([1.0, 2.0])
    assert len(two.plan(frame.shape[:2], 60.0)) + len(two.plan(frame.shape[:2], 120.0)) > len(
        detector.plan(frame.shape[:2], 60.0))
    assert two.detect_tiled(frame, person_px=60.0)
    with pytest.raises(ValueError, match="tile_scales"):
        DetectorConfig(tile_scales=[0.0])


def test_tiles_follow_the_scale_the_weights_were_trained_at(tmp_path):
    from services.detector.convert import load_model, save_weights
    shipped = (Path(__file__).resolve().parents[1] / "services" / "detector" / "weights"
               / "ssdlite_sar_finetuned.pt")
    model = load_model(shipped)
    assert model.tile_person_px == 25.0  # the shipped file records its training scale
    sd = model.state_dict()
    save_weights(model.spec, sd, tmp_path / "zoom.pt", finetune={"tile_person_px": 40.0})
    save_weights(model.spec, sd, tmp_path / "none.pt")

    def side(path, **cfg):
        det = PersonDetector(load_model(path), DetectorConfig(**cfg), backend="torch")
        return det.plan((1000, 1500), 40.0)[0].w
    assert side(tmp_path / "zoom.pt") == 300               # 40 px persons at 40 px: 1:1
    assert side(tmp_path / "none.pt") == side(shipped) == 480  # the default 25 px
    assert side(tmp_path / "zoom.pt", target_person_px=25.0) == 480  # the config overrides
