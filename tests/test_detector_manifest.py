"""Weights manifests: a tiny model fine-tuned, then rebuilt from its manifest, gives the same
bytes; `sar detector info` prints each training source's terms; the shipped manifest names
every stage; the benchmark never scores a frame the weights were trained on."""
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from sar_app.cli import main
from services.detector import manifest
from services.detector.config import DetectorConfig
from services.detector.weights import fetch_pretrained

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "services" / "detector" / "weights" / "ssdlite_sar_finetuned.pt"
TINY = ["--frames", "1", "--epochs", "1", "--batch", "8", "--train-seed", "7",
        "--augment", "0.5", "--set", "detector.bench_threads=1"]


def _source(d: Path) -> Path:
    d.mkdir()
    img = np.full((600, 800, 3), 90, np.uint8)
    cv2.rectangle(img, (100, 100), (129, 159), (0, 0, 230), -1)
    cv2.imwrite(str(d / "a.jpg"), img)
    (d / "a.xml").write_text("<annotation><size><width>800</width><height>600</height></size>"
                             "<object><name>person</name><bndbox><xmin>100</xmin><ymin>100"
                             "</ymin><xmax>130</xmax><ymax>160</ymax></bndbox></object>"
                             "</annotation>")
    (d / "source.toml").write_text('format = "voc"\ngsd_cm = 2\ntest = []\n'
                                   'licence = "CC0 1.0 (test)"\n')
    return d


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_tiny_model_rebuilt_from_its_manifest_to_the_same_bytes(tmp_path, capsys):
    fetch_pretrained(DetectorConfig().cache_dir, log=lambda m: None)
    src = _source(tmp_path / "mine")
    a = tmp_path / "a.pt"
    assert main(["detector", "finetune", *TINY, "--real", str(src), "--out", str(a)]) == 0
    capsys.readouterr()
    man = json.loads(manifest.manifest_path(a).read_text())
    st, = man["stages"]
    assert st["start"]["name"] == "pretrained" and len(st["start"]["sha256"]) == 64
    assert st["args"]["seed"] == 7 and st["args"]["augment_p"] == 0.5
    assert st["steps"] >= 1 and st["out_sha256"] == _sha(a) == man["sha256"]
    assert st["real"]["mine"]["files"]["a.jpg"] == _sha(src / "a.jpg")
    assert set(st["synthetic"]["code_sha256"]) == {"synth.py", "augment.py", "train.py"}
    assert man["licences"]["mine"] == "CC0 1.0 (test)" and "MIT" in man["licences"]["pretrained"]
    b = tmp_path / "b.pt"
    assert main(["detector", "rebuild", str(manifest.manifest_path(a)), "--out", str(b),
                 "--data", str(src)]) == 0
    rep, = json.loads(capsys.readouterr().out)["rebuild"]
    assert rep["identical"] and _sha(b) == _sha(a)
    # a changed training frame is refused, not silently trained on
    img = cv2.imread(str(src / "a.jpg")); img[0, 0] = 255 - img[0, 0]
    cv2.imwrite(str(src / "a.jpg"), img)
    assert main(["detector", "rebuild", str(manifest.manifest_path(a)), "--out",
                 str(tmp_path / "c.pt"), "--data", str(src)]) != 0
    assert "has changed" in capsys.readouterr().err and not (tmp_path / "c.pt").exists()
    assert main(["detector", "info", "--weights", str(a), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["licences"]["mine"] == "CC0 1.0 (test)" and info["sha256"] == _sha(a)


def test_shipped_manifest_names_every_stage_and_its_terms(capsys):
    m = json.loads(manifest.manifest_path(SHIPPED).read_text())
    assert m["sha256"] == _sha(SHIPPED) == m["stages"][-1]["out_sha256"]
    assert [st["start"]["sha256"] for st in m["stages"][1:]] == [
        st["out_sha256"] for st in m["stages"][:-1]]          # a chain, stage by stage
    for st in m["stages"]:
        assert {"n_frames", "epochs", "lr", "seed", "augment_p"} <= set(st["args"])
    # the default weights stay usable by anyone: no non-commercial source in them
    assert not any("non-commercial" in v for v in m["licences"].values())
    assert main(["detector", "info"]) == 0
    text = capsys.readouterr().out
    assert "CC BY 4.0" in text and "MIT" in text and "stage 3" in text


def test_trained_frames_are_known_by_hash():
    trained = manifest.trained_files(SHIPPED)
    hit = REPO / "data" / "real_aerial" / "hit-uav" / "images"
    if not hit.exists():
        pytest.skip("no data/real_aerial in this checkout")
    assert len(trained) == 75
    assert manifest.sha256_file(hit / "1_60_30_0_00043.jpg") in trained
    assert manifest.sha256_file(hit / "1_60_30_0_00045.jpg") not in trained


def test_frames_beside_training_frames_are_not_scored_for_those_weights():
    hit = REPO / "data" / "real_aerial" / "hit-uav"
    if not hit.exists():
        pytest.skip("no data/real_aerial in this checkout")
    from services.detector.datasets import load_sources
    frames = {f.name: f for f in load_sources(hit, with_gap=True)}
    seen = {f.name for f in manifest.seen_in_training(list(frames.values()), SHIPPED)}
    assert "1_60_30_0_00043.jpg" in seen                 # trained on
    assert "1_60_30_0_00045.jpg" in seen                 # two ids from it: same persons
    assert "1_80_30_0_01145.jpg" not in seen             # no training frame near it
