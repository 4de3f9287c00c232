"""`sar detect --json` prints the issue's list format; bad input is one clear error."""
import json
from pathlib import Path

import pytest

from sar_app.cli import main
from services.detector.config import DetectorConfig
from services.detector.weights import fetch_pretrained

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)

FIX = Path(__file__).parent / "fixtures" / "detector"


@pytest.fixture(scope="module", autouse=True)
def weights():
    fetch_pretrained(DetectorConfig().cache_dir, log=lambda m: None)


def test_detect_json_format(capsys):
    imgs = [str(FIX / "astronaut.jpg"), str(FIX / "coffee.jpg")]
    assert main(["detect", *imgs, "--no-tiling", "--json", "--weights", "pretrained"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["image"] for r in out] == imgs
    ast, coffee = out
    assert coffee["detections"] == []
    assert len(ast["detections"]) == 1
    d = ast["detections"][0]
    assert set(d) == {"label", "score", "box_xyxy_px"} and d["label"] == "person"
    assert d["score"] >= 0.3
    x0, y0, x1, y1 = d["box_xyxy_px"]
    assert 0 <= x0 < x1 <= 512 and 0 <= y0 < y1 <= 512  # pixels of the 512 x 512 original
    # the default weights (fine-tuned on the sim's view, committed) through the tiled path
    assert main(["detect", imgs[0], "--json", "--altitude", "15"]) == 0
    tiled = json.loads(capsys.readouterr().out)
    assert tiled[0]["image"] == imgs[0]


def test_detect_bad_inputs(capsys, tmp_path):
    assert main(["detect", str(tmp_path / "missing.jpg")]) == 2
    assert "cannot read image" in capsys.readouterr().err
    bad = tmp_path / "w.pt"
    bad.write_bytes(b"not torch")
    assert main(["detect", str(FIX / "coffee.jpg"), "--weights", str(bad)]) == 2
    assert "not a detector weights file" in capsys.readouterr().err
    assert main(["detect", str(FIX / "coffee.jpg"), "--weights", "nonsense"]) == 2
    assert "not pretrained, finetuned or an existing file" in capsys.readouterr().err
