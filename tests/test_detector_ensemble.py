"""Detector ensembles: weighted boxes fusion by the paper's rule, the ensemble file's checks,
an ensemble of one weights file twice detecting exactly what that file detects alone, the CLI
(write, info, detect) and the frames any member was trained on left out of its benchmark."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from sar_app.cli import main
from services.detector import manifest
from services.detector.config import DetectorConfig
from services.detector.ensemble import (ENSEMBLE_FORMAT, EnsembleDetector, fuse_boxes,
                                        member_weights, open_detector, parse_member,
                                        read_ensemble, write_ensemble)

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "services" / "detector" / "weights" / "ssdlite_sar_finetuned.pt"


def test_fusion_averages_agreeing_boxes_and_discounts_a_lone_one():
    a = np.array([[0, 0, 10, 20], [100, 100, 110, 120]], float)
    b = np.array([[2, 0, 12, 20]], float)
    boxes, scores = fuse_boxes([a, b], [np.array([0.9, 0.8]), np.array([0.3])], n_members=2,
                               iou_threshold=0.55)
    # the two agreeing boxes: one person, box weighted by score, score summed over 2 members
    assert scores.tolist() == pytest.approx([0.6, 0.4])
    assert boxes[0].tolist() == pytest.approx([0.3 * 2 / 1.2, 0, 10 + 0.3 * 2 / 1.2, 20])
    # the box only one member sees keeps half its score
    assert boxes[1].tolist() == [100, 100, 110, 120]
    # under the IoU threshold the two stay apart (IoU of a and b's first boxes is 0.667)
    boxes, scores = fuse_boxes([a, b], [np.array([0.9, 0.8]), np.array([0.3])], 2, 0.7)
    assert len(scores) == 3 and scores.tolist() == pytest.approx([0.45, 0.4, 0.15])
    # more boxes in a cluster than members: only the best n_members count
    boxes, scores = fuse_boxes([a[:1], a[:1], a[:1]], [np.array([0.9]), np.array([0.6]),
                                                        np.array([0.3])], 2)
    assert scores.tolist() == pytest.approx([0.75])
    boxes, scores = fuse_boxes([np.zeros((0, 4)), np.zeros((0, 4))], [np.zeros(0)] * 2, 2)
    assert boxes.shape == (0, 4) and scores.shape == (0,)
    with pytest.raises(ValueError, match="boxes but"):
        fuse_boxes([a], [np.array([0.9])], 1)


def _two_copies(tmp_path) -> tuple[Path, Path]:
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    shutil.copy(SHIPPED, a)
    shutil.copy(SHIPPED, b)
    return a, b


def test_ensemble_file_is_checked(tmp_path):
    a, b = _two_copies(tmp_path)
    ens = write_ensemble(tmp_path / "e.ensemble.json", [a, b], 0.6)
    d = json.loads(ens.read_text())
    assert d["format"] == ENSEMBLE_FORMAT and [m["weights"] for m in d["members"]] == ["a.pt",
                                                                                     "b.pt"]
    e = read_ensemble(ens)
    assert e.members == (a, b) and e.fuse_iou == 0.6 and e.tile_scales == (None, None)
    assert member_weights(ens) == [a, b] and member_weights(a) == [a]
    # a member with its own tile scales: kept in the file, applied to that member alone
    own = write_ensemble(tmp_path / "own.ensemble.json", [a, parse_member(f"{b}@1.0,2.0")])
    assert json.loads(own.read_text())["members"][1]["tile_scales"] == [1.0, 2.0]
    assert read_ensemble(own).tile_scales == (None, [1.0, 2.0])
    det = open_detector(str(own), DetectorConfig().model_copy(update={"threads": 1}))
    assert [m.cfg.tile_scales for m in det.members] == [[1.0], [1.0, 2.0]]
    assert det.members[0].cfg.score_threshold == 0.05 and det.cfg.score_threshold == 0.3
    assert parse_member("x.pt") == ("x.pt", None)
    for bad in ("x.pt@", "x.pt@a", "x.pt@20", "x.pt@1,1,1,1,1"):
        with pytest.raises(ValueError, match="tile scales"):
            parse_member(bad)

    def broken(change, match):
        bad = tmp_path / "bad.ensemble.json"
        bad.write_text(json.dumps(change(json.loads(ens.read_text()))))
        with pytest.raises(ValueError, match=match):
            read_ensemble(bad)
    broken(lambda d: {**d, "format": "x"}, "'format' must be")
    broken(lambda d: {**d, "members": d["members"][:1]}, "at least two")
    broken(lambda d: {**d, "fuse_iou": 1.5}, "fuse_iou")
    broken(lambda d: {**d, "members": [d["members"][0], {**d["members"][1], "tile_scales": [0]}]},
           "member 1: tile_scales")
    broken(lambda d: {**d, "members": [{"weights": "a.pt"}, d["members"][1]]}, "member 0 needs")
    broken(lambda d: {**d, "members": [d["members"][0], {**d["members"][1], "weights": "z.pt"}]},
           "member 1 .* does not exist")
    b.write_bytes(b.read_bytes() + b"x")     # a member changed since the file was written
    with pytest.raises(ValueError, match="member 1 .* has sha256"):
        read_ensemble(ens)
    with pytest.raises(ValueError, match="must end in"):
        write_ensemble(tmp_path / "e.json", [a, a])
    with pytest.raises(ValueError, match="cannot hold an ensemble"):
        write_ensemble(tmp_path / "f.ensemble.json", [a, ens])
    # a bad fuse IoU or one member is refused before anything is written
    for members, iou, match in (([a, a], 1.0, "fuse_iou"), ([a], 0.5, "at least two")):
        with pytest.raises(ValueError, match=match):
            write_ensemble(tmp_path / "g.ensemble.json", members, iou)
        assert not (tmp_path / "g.ensemble.json").exists()


def test_an_ensemble_of_one_weights_file_twice_detects_what_it_detects_alone(tmp_path):
    from services.detector.evaluate import eval_frames
    a, b = _two_copies(tmp_path)
    ens = write_ensemble(tmp_path / "e.ensemble.json", [a, b])
    cfg = DetectorConfig().model_copy(update={"threads": 1})
    single = open_detector(str(a), cfg)
    both = open_detector(str(ens), cfg)
    assert isinstance(both, EnsembleDetector) and len(both.members) == 2
    assert both.target_person_px == single.target_person_px
    frames = eval_frames(2, [15.0], 2)[15.0]
    n = 0
    for lf in frames:
        from services.detector.evaluate import frame_person_px
        ppx = frame_person_px(lf, cfg.person_width_m)
        one = single.detect(lf.image_rgb, person_px=ppx)
        two = both.detect(lf.image_rgb, person_px=ppx)
        assert len(one) == len(two)
        for d1, d2 in zip(sorted(one, key=lambda d: -d.score), two):
            assert d2.score == pytest.approx(d1.score, abs=1e-6)
            assert np.allclose(d2.box_xyxy_px, d1.box_xyxy_px, atol=1e-4)
        n += len(one)
    assert n > 0    # the frames hold persons the weights find: the comparison compared something


def test_ensemble_cli_writes_describes_and_detects(tmp_path, capsys):
    import cv2
    from services.detector.evaluate import eval_frames
    a, b = _two_copies(tmp_path)
    shutil.copy(manifest.manifest_path(SHIPPED), manifest.manifest_path(a))
    ens = tmp_path / "e.ensemble.json"
    assert main(["detector", "ensemble", str(a), str(b), "--out", str(ens),
                 "--fuse-iou", "0.6", "--notes", "test"]) == 0
    assert "2 members, fuse IoU 0.6" in capsys.readouterr().out
    assert main(["detector", "info", "--weights", str(ens), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert [m["weights"] for m in info["members"]] == [str(a), str(b)]
    assert info["fuse_iou"] == 0.6 and "hit-uav" in info["licences"]   # a's manifest's terms
    assert "no manifest" in info["members"][1]["notes"]
    lf = eval_frames(1, [15.0], 1)[15.0][0]
    img = tmp_path / "f.png"
    cv2.imwrite(str(img), cv2.cvtColor(lf.image_rgb, cv2.COLOR_RGB2BGR))
    assert main(["detect", str(img), "--weights", str(ens), "--altitude", "15", "--json"]) == 0
    out, = json.loads(capsys.readouterr().out)
    assert out["image"] == str(img) and all(d["score"] >= 0.3 for d in out["detections"])
    # one network only: a clear error, not a traceback
    assert main(["detector", "quantize", "--weights", str(ens)]) != 0
    assert "an ensemble" in capsys.readouterr().err
    assert main(["detector", "ensemble", str(a), "--out", str(ens)]) != 0
    assert "at least two" in capsys.readouterr().err


def test_frames_any_member_was_trained_on_are_not_scored_for_the_ensemble(tmp_path):
    hit = REPO / "data" / "real_aerial" / "hit-uav"
    if not hit.exists():
        pytest.skip("no data/real_aerial in this checkout")
    from services.detector.datasets import load_sources
    a, b = _two_copies(tmp_path)      # a: no manifest, so nothing known trained on
    ens = write_ensemble(tmp_path / "e.ensemble.json", [a, SHIPPED])
    frames = load_sources(hit, with_gap=True)
    assert manifest.seen_in_training(frames, a) == []
    seen = {f.name for f in manifest.seen_in_training(frames, ens)}
    assert seen == {f.name for f in manifest.seen_in_training(frames, SHIPPED)}
    assert "1_60_30_0_00043.jpg" in seen
