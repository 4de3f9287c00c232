"""Real-frame pieces: the VOC / YOLO / COCO / VisDrone loaders, the real-frame scorer (with a
detector that must fail it), the photometric augmentations, and `sar bench detector-real`."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from services.detector import augment
from services.detector.datasets import load_sources, read_meta, summary
from services.detector.label_formats import detect_format
from services.detector.real_frame import DatasetError
from services.detector.detect import Detection
from services.detector.evaluate import (altitude_band, detect_real, evaluate_real, match_frame,
                                        score_real)

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "data" / "real_aerial"

# two persons in an 800 x 600 frame, in pixels (xyxy)
BOXES = [(100, 100, 130, 160), (500, 300, 560, 330)]


def _image(path: Path, w=800, h=600):
    img = np.full((h, w, 3), 90, np.uint8)
    for x0, y0, x1, y1 in BOXES:
        cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), (0, 0, 230), -1)
    cv2.imwrite(str(path), img)


def _voc(d: Path, name="a"):
    _image(d / f"{name}.jpg")
    objs = "".join(f"<object><name>{n}</name><difficult>{diff}</difficult><bndbox><xmin>{b[0]}"
                   f"</xmin><ymin>{b[1]}</ymin><xmax>{b[2]}</xmax><ymax>{b[3]}</ymax></bndbox>"
                   "</object>" for n, diff, b in (("person", 0, BOXES[0]), ("human", 0, BOXES[1]),
                                                  ("car", 0, (1, 1, 50, 50)),
                                                  ("person", 1, (600, 500, 640, 560))))
    (d / f"{name}.xml").write_text(f"<annotation><size><width>800</width><height>600</height>"
                                   f"</size>{objs}</annotation>")


def test_voc_loader_persons_difficult_and_classes(tmp_path):
    _voc(tmp_path)
    (tmp_path / "source.toml").write_text(
        'format = "voc"\nperson_classes = ["person", "human"]\ngsd_cm = 2.0\naltitude_m = 30\n'
        'view = "oblique"\ntest = ["a*"]\n')
    f, = load_sources(tmp_path)
    np.testing.assert_allclose(f.boxes, np.array(BOXES, float))
    assert f.ignore.tolist() == [[600, 500, 640, 560]]   # difficult: neither required nor FA
    assert (f.width, f.height, f.gsd_m, f.view, f.split) == (800, 600, 0.02, "oblique", "test")
    assert f.person_px(0.5) == pytest.approx(25.0)
    assert f.area_m2 == pytest.approx(800 * 600 * 0.02 ** 2)
    assert f.load_rgb().shape == (600, 800, 3)


def test_yolo_loader_with_data_yaml_and_split(tmp_path):
    (tmp_path / "images").mkdir(); (tmp_path / "labels").mkdir()
    for name in ("s1_0001", "s2_0001"):
        _image(tmp_path / "images" / f"{name}.jpg")
        lines = [f"{c} {(b[0] + b[2]) / 1600} {(b[1] + b[3]) / 1200} {(b[2] - b[0]) / 800} "
                 f"{(b[3] - b[1]) / 600}" for c, b in ((1, BOXES[0]), (1, BOXES[1]), (0, BOXES[0]))]
        (tmp_path / "labels" / f"{name}.txt").write_text("\n".join(lines) + "\n")
    (tmp_path / "data.yaml").write_text("names:\n  0: car\n  1: person\n")
    (tmp_path / "source.toml").write_text('format = "yolo"\nimages = "images"\nlabels = "labels"\n'
                                          'gsd_cm = 1.5\ntest = ["s2_*"]\n')
    frames = load_sources(tmp_path)
    assert [f.split for f in frames] == ["train", "test"]
    np.testing.assert_allclose(frames[0].boxes, np.array(BOXES, float), atol=1e-6)
    assert summary(frames)[tmp_path.name] == {"train": {"frames": 1, "persons": 2},
                                              "test": {"frames": 1, "persons": 2}}
    assert [f.name for f in load_sources(tmp_path, split="test")] == ["s2_0001.jpg"]


def test_coco_and_visdrone_loaders(tmp_path):
    coco = tmp_path / "coco"; coco.mkdir()
    _image(coco / "f.jpg")
    (coco / "ann.json").write_text(json.dumps({
        "images": [{"id": 7, "file_name": "f.jpg", "width": 800, "height": 600},
                   {"id": 8, "file_name": "absent.jpg", "width": 800, "height": 600}],
        "categories": [{"id": 1, "name": "Person"}, {"id": 2, "name": "Car"}],
        "annotations": [{"image_id": 7, "category_id": 1, "bbox": [100, 100, 30, 60]},
                        {"image_id": 7, "category_id": 1, "bbox": [500, 300, 60, 30],
                         "iscrowd": 1},
                        {"image_id": 7, "category_id": 2, "bbox": [0, 0, 9, 9]},
                        {"image_id": 8, "category_id": 1, "bbox": [0, 0, 9, 9]}]}))
    assert detect_format(coco) == "coco"
    f, = load_sources(coco, gsd_cm=2.0)
    assert f.boxes.tolist() == [list(map(float, BOXES[0]))]
    assert f.ignore.tolist() == [list(map(float, BOXES[1]))]     # a crowd box
    vis = tmp_path / "vis"; vis.mkdir()
    _image(vis / "0001.jpg")
    (vis / "0001.txt").write_text("100,100,30,60,1,1,0,0\n500,300,60,30,1,2,0,1\n"
                                  "600,500,40,60,1,1,0,2\n10,10,50,50,0,0,0,0\n1,1,20,20,1,4,0,0\n")
    assert detect_format(vis) == "visdrone"
    f, = load_sources(vis, gsd_cm=3.0)
    np.testing.assert_allclose(f.boxes, np.array(BOXES, float))   # pedestrian and people
    assert len(f.ignore) == 2                                       # occluded + ignored region


def test_loader_errors_say_what_is_wrong(tmp_path):
    _voc(tmp_path)
    with pytest.raises(DatasetError, match="ground sample distance"):
        load_sources(tmp_path)                  # no gsd: the tiling would be guesswork
    (tmp_path / "source.toml").write_text('gsd_cm = 2\nformat = "kitti"\n')
    with pytest.raises(DatasetError, match="format must be one of"):
        load_sources(tmp_path)
    (tmp_path / "source.toml").write_text('gsd_cm = 2\ncolour = "red"\n')
    with pytest.raises(DatasetError, match="unknown keys"):
        read_meta(tmp_path)
    (tmp_path / "source.toml").write_text('gsd_cm = 2\n')
    (tmp_path / "a.xml").write_text("<annotation><object>")
    with pytest.raises(DatasetError, match="a.xml"):
        load_sources(tmp_path)
    empty = tmp_path / "empty"; empty.mkdir()
    with pytest.raises(DatasetError, match="no VOC"):
        load_sources(empty, gsd_cm=2)


class _FixedDetector:
    """Stands in for PersonDetector in the scorer test: returns the given detections."""

    class cfg:
        person_width_m = 0.5

    def __init__(self, dets):
        self.dets = dets

    def detect(self, img, person_px=None):
        return self.dets


def test_real_scorer_counts_and_a_detector_that_must_fail(tmp_path):
    _voc(tmp_path)
    (tmp_path / "source.toml").write_text('person_classes = ["person", "human"]\ngsd_cm = 2\n'
                                          "altitude_m = 15\n")
    frames = load_sources(tmp_path)
    good = _FixedDetector([Detection("person", 0.9, BOXES[0]), Detection("person", 0.8, BOXES[1]),
                           Detection("person", 0.7, (600, 500, 640, 560))])  # on the ignored box
    r = evaluate_real(good, frames, 0.5)["all"]
    assert (r["recall"], r["precision"], r["false_alarms"], r["ap50"]) == (1.0, 1.0, 0, 1.0)
    # boxes beside the persons (IoU < 0.5) and a rock: nothing found, three false alarms
    bad = _FixedDetector([Detection("person", 0.9, (120, 130, 150, 190)),
                          Detection("person", 0.8, (300, 300, 330, 360)),
                          Detection("person", 0.6, (700, 50, 720, 90))])
    r = evaluate_real(bad, frames, 0.5)
    assert r["all"]["recall"] == 0.0 and r["all"]["precision"] == 0.0
    assert r["all"]["false_alarms"] == 3 and r["all"]["fa_per_frame"] == 3.0
    assert r["all"]["fa_per_12mp_frame"] == pytest.approx(3 * 12e6 / (800 * 600), abs=0.01)
    assert r["all"]["fa_per_km2"] == pytest.approx(3 / (800 * 600 * 0.02 ** 2 / 1e6), rel=1e-3)
    assert list(r["altitude_band"]) == ["10-20"]
    # the threshold counts: the good detections scored under it are not found
    assert score_real(detect_real(good, frames), 0.95)["recall"] == 0
    assert altitude_band(None) == "unknown" and altitude_band(75) == ">=60"
    # boxes beside a person point at nobody either
    assert r["all"]["pointing"] == {"recall": 0.0, "precision": 0.0, "false_alarms": 3}


def test_pointing_criterion_counts_a_loose_box_on_the_person_only(tmp_path):
    _voc(tmp_path)
    (tmp_path / "source.toml").write_text('person_classes = ["person", "human"]\ngsd_cm = 2\n')
    frames = load_sources(tmp_path)
    # a box twice the person's size around it (IoU 0.25), one around both persons' centres
    # at once (it can find only one of them), and one half on the first person (IoU 0.33)
    # whose centre lies on the person's edge
    det = _FixedDetector([Detection("person", 0.9, (95, 90, 160, 200)),
                          Detection("person", 0.8, (110, 120, 540, 320)),
                          Detection("person", 0.7, (115, 100, 145, 160))])
    r = evaluate_real(det, frames, 0.5)["all"]
    assert r["recall"] == 0.0 and r["false_alarms"] == 3  # none bounds a person at IoU 0.5
    # pointing: the loose box finds person 0, the wide box person 1 (its centre 325, 220 is in
    # neither box, but person 1's centre is inside it), the half box nobody (person 0 is taken)
    assert r["pointing"] == {"recall": 1.0, "precision": round(2 / 3, 4), "false_alarms": 1}
    with pytest.raises(ValueError, match="criterion"):
        match_frame(np.zeros((0, 4)), np.ones(0), np.zeros((0, 4)), np.zeros((0, 4)),
                    criterion="centre")


def test_augmentations_keep_geometry_and_change_appearance():
    rng = np.random.default_rng(3)
    img = np.zeros((300, 300, 3), np.uint8)
    img[100:160, 120:150] = (200, 40, 40)
    img[:, :60] = (60, 140, 60)
    for f in augment.PIPELINE:
        out = f(img.copy(), np.random.default_rng(1))
        assert out.shape == img.shape and out.dtype == np.uint8, f.__name__
        assert np.abs(out.astype(int) - img).mean() > 0.3, f"{f.__name__} changed nothing"
        # geometry kept: the red person's centroid moves < 2 px
        red = (out[..., 0].astype(int) - out[..., 1]) > 60
        if red.any():
            ys, xs = np.nonzero(red)
            assert abs(ys.mean() - 129.5) < 2 and abs(xs.mean() - 134.5) < 2, f.__name__
    a = augment.augment_tile(img, rng, p=1.0)
    b = augment.augment_tile(img, np.random.default_rng(3), p=1.0)
    assert np.array_equal(a, b)                                   # seeded: reproducible
    assert np.array_equal(augment.augment_tile(img, rng, p=0.0), img)
    with pytest.raises(ValueError, match="uint8 RGB"):
        augment.augment_tile(img.astype(np.float32), rng)


@pytest.mark.processes   # the bench's record takes its commit from `git`
def test_bench_detector_real_record(tmp_path, tmp_path_factory, capsys):
    from sar_app.bench.detector_real import format_detector_real
    from support.bench_record import bench_record
    _voc(tmp_path)
    (tmp_path / "source.toml").write_text('person_classes = ["person", "human"]\ngsd_cm = 2\n'
                                          "altitude_m = 15\n")
    records = tmp_path_factory.mktemp("records")   # not in --data: the records are no source
    rec = bench_record(capsys, records, "detector-real", "--data", str(tmp_path), "--only-data",
                       "--weights", "finetuned", "--sim-scenes", "0", "--no-heridal")
    assert rec["command"] == ("sar bench detector-real --data " + str(tmp_path) + " --only-data "
                              "--weights finetuned --sim-scenes 0 --no-heridal")
    assert rec["args"]["weights"] == ["finetuned"] and rec["args"]["sim_scenes"] == 0
    assert rec["seeds"] == []          # no synthetic scenes scored
    out = rec["figures"]
    assert set(out) == {"data", "split", "threshold", "backend", "sets", "weights", "wall_s"}
    r = out["weights"]["finetuned"]["real"]
    head = rec["headline"]
    assert head["detector recall, real frames (test parts), finetuned"] == r["all"]["recall"]
    assert head["detector false alarms per frame, real frames (test parts), finetuned"] == \
        r["all"]["fa_per_frame"]
    text = format_detector_real(out)    # what a person reads without --json
    row = out["weights"]["finetuned"]
    assert row["members"] == 1 and row["detect_s_per_frame"] > 0
    assert text.splitlines()[1] == f"finetuned: {row['detect_s_per_frame']} s per frame"
    assert "  all: 1 frames, 2 persons: recall" in text
    assert r["all"]["persons"] == 2 and r["all"]["frames"] == 1
    assert set(r) == {"all", "altitude_band", "source", "view", "person_size"}
    assert sum(b["persons"] for b in r["person_size"][tmp_path.name].values()) == 2


def test_shipped_real_sets_load_with_their_licence():
    if not SHIPPED.exists():
        pytest.skip("no data/real_aerial in this checkout")
    frames = load_sources(SHIPPED)
    test = [f for f in frames if f.split == "test"]
    assert len(test) >= 20 and sum(len(f.boxes) for f in test) >= 100
    for d in sorted(p.parent for p in SHIPPED.glob("*/source.toml")):
        meta = read_meta(d)
        assert meta.licence and meta.origin, f"{d}: licence and origin must be recorded"


def _pretrained_and_one_real_frame(tmp_path):
    """1-thread config, the pretrained SSD and the VOC frame of _voc as a real train source."""
    from services.detector.config import DetectorConfig
    from services.detector.weights import fetch_pretrained, load_detector
    cfg = DetectorConfig(threads=1)
    fetch_pretrained(cfg.cache_dir, log=lambda m: None)
    model = load_detector("pretrained", cfg.cache_dir, cfg.finetuned_path)
    _voc(tmp_path)
    (tmp_path / "source.toml").write_text('person_classes = ["person", "human"]\ngsd_cm = 2\n'
                                          'test = []\n')
    return cfg, model, load_sources(tmp_path)


def test_finetune_mixes_real_train_frames_and_refuses_test_frames(tmp_path):
    from services.detector.train import build_tiles, finetune, split_point
    from services.detector.manifest import real_record
    cfg, model, real = _pretrained_and_one_real_frame(tmp_path)
    assert [f.split for f in real] == ["train"]
    k = split_point(model, "expanded_conv_5")
    base = build_tiles(model, cfg, 1, k, frames_per_scene=1, empty_keep=1.0, log=lambda m: None)
    mixed = build_tiles(model, cfg, 1, k, frames_per_scene=1, empty_keep=1.0,
                        real_frames=real, log=lambda m: None)
    assert base.n_real_tiles == 0 and mixed.n_real_tiles >= 2     # both persons, in some tile
    assert mixed.n_real_persons >= 2
    assert len(mixed.labels) == len(base.labels) + mixed.n_real_tiles
    # a person-free real source is mined for hard negatives, never labelled as persons
    neg = tmp_path / "neg"; neg.mkdir()
    _image(neg / "rocks.jpg")
    (neg / "source.toml").write_text('format = "negatives"\ngsd_cm = 2\ntest = []\n')
    negs = load_sources(neg)
    assert [(f.kind, len(f.boxes)) for f in negs] == [("negatives", 0)]
    mined = build_tiles(model, cfg, 1, k, frames_per_scene=1, empty_keep=1.0,
                        real_frames=real + negs, mine_score=0.0, log=lambda m: None)
    assert mined.n_hard_negatives >= 1 and mined.n_real_tiles == mixed.n_real_tiles
    augmented = build_tiles(model, cfg, 1, k, frames_per_scene=1, empty_keep=1.0, augment_p=0.5,
                            real_frames=real, log=lambda m: None)
    assert len(augmented.labels) == len(mixed.labels)              # the same tiles, degraded
    assert not torch.equal(augmented.features, mixed.features)
    real[0].split = "test"
    with pytest.raises(ValueError, match="train"):
        finetune(model, cfg, n_frames=1, epochs=1, real_frames=real, log=lambda m: None)
    # the manifest names every real frame by hash
    rec = real_record(real)
    assert rec[tmp_path.name]["persons"] == 2
    assert len(rec[tmp_path.name]["files"]["a.jpg"]) == 64


def test_real_frames_person_free_tiles_mined_by_score(tmp_path):
    """--mine-real-empty: a labelled real frame's person-free tiles are kept by the start
    weights' score (all at mine_score 0, none above 1 with no random keep), features and labels
    stay aligned, and the tiles with a person are the same as without mining."""
    from services.detector.train import build_tiles, split_point
    cfg, model, real = _pretrained_and_one_real_frame(tmp_path)
    k = split_point(model, "expanded_conv_5")
    quiet = dict(frames_per_scene=1, real_frames=real, log=lambda m: None)  # no sim frame
    every = build_tiles(model, cfg, 0, k, empty_keep=1.0, **quiet)
    persons_only = build_tiles(model, cfg, 0, k, empty_keep=0.0, **quiet)
    n_empty = every.n_real_tiles - persons_only.n_real_tiles
    assert n_empty >= 1
    base_neg = persons_only.n_hard_negatives
    all_mined = build_tiles(model, cfg, 0, k, empty_keep=0.0, mine_real_empty=True,
                            mine_score=0.0, **quiet)
    n_mined = all_mined.n_hard_negatives - base_neg
    # every empty tile but those holding part of a cut person (an ignore region, not background)
    assert 1 <= n_mined <= n_empty
    assert all_mined.n_real_tiles == persons_only.n_real_tiles + n_mined
    assert len(all_mined.features) == len(all_mined.labels) == len(all_mined.targets)
    # the mined tiles are all background; the person tiles keep their positives
    assert int((all_mined.labels > 0).sum()) == int((every.labels > 0).sum())
    none_mined = build_tiles(model, cfg, 0, k, empty_keep=0.0, mine_real_empty=True,
                             mine_score=1.01, **quiet)
    assert none_mined.n_real_tiles == persons_only.n_real_tiles
    assert none_mined.n_hard_negatives == base_neg


def test_frames_over_real_ground_keep_the_photo_and_add_the_scene(tmp_path):
    """render_frames(real_ground=...): the photo is the ground, seen from the height that gives
    the sim camera its GSD; the scene's persons are drawn on it with their boxes."""
    from services.detector.synth import render_frames
    neg = tmp_path / "neg"; neg.mkdir()
    rng = np.random.default_rng(0)
    photo = rng.integers(60, 120, (800, 1400, 3), dtype=np.uint8)     # textured, no person
    cv2.imwrite(str(neg / "g.png"), photo)
    (neg / "source.toml").write_text('format = "negatives"\ngsd_cm = 2\ntest = []\n')
    ground = load_sources(neg)
    frames = render_frames(100003, "meadow", [(7.0, 25.0)], 3, real_ground=ground)
    fx = None
    for lf in frames:
        fx = lf.k[0, 0]
        assert lf.altitude_m == pytest.approx(0.02 * fx, rel=0.02)   # the photo's GSD
        # most of the frame is the photo (noise and blur aside): its grey level, not the
        # world's ground texture
        assert abs(float(lf.image_rgb.mean()) - float(photo.mean())) < 25
    assert sum(len(lf.boxes) for lf in frames) >= 1                    # persons drawn on it
    small = tmp_path / "small"; small.mkdir()
    cv2.imwrite(str(small / "s.png"), photo[:100, :100])
    (small / "source.toml").write_text('format = "negatives"\ngsd_cm = 2\ntest = []\n')
    with pytest.raises(ValueError, match="at least"):
        render_frames(100003, "meadow", [(7.0, 25.0)], 1, real_ground=load_sources(small))
