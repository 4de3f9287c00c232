"""The LabelMe loader and the ICG Semantic Drone Dataset's layout (a tiny clone the test writes),
and, where a clone of the mirror is present (SAR_ICG_DIR, default ../data/icg), its real parts."""
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.detector.datasets import ICG_PERSON_PX, load_sources, read_meta, summary
from services.detector.real_frame import DatasetError

REPO = Path(__file__).resolve().parents[1]
ICG_DIR = Path(os.environ.get("SAR_ICG_DIR", REPO.parent / "data" / "icg"))

# persons in the 6000 x 4000 originals (LabelMe 4-point boxes), as ICG's XML has them
BOXES_6K = [(400, 400, 600, 720), (2000, 1200, 2280, 1360)]


def _labelme(objs, size=True) -> str:
    body = ""
    for name, deleted, (x0, y0, x1, y1) in objs:
        pts = "".join(f"<pt><x>{x}</x><y>{y}</y></pt>"
                      for x, y in ((x0, y1), (x1, y1), (x1, y0), (x0, y0)))
        body += (f"<object><name>{name}</name><deleted>{deleted}</deleted><type>bounding_box"
                 f"</type><polygon><username>t</username>{pts}</polygon></object>")
    sz = "<imagesize><nrows>4000</nrows><ncols>6000</ncols></imagesize>" if size else ""
    return f"<annotation><filename>x.jpg</filename>{body}{sz}</annotation>"


def _clone(root: Path, ids) -> Path:
    ts = root / "training_set"
    (ts / "low_res_images").mkdir(parents=True)
    (ts / "gt" / "bounding_box" / "label_me_xml").mkdir(parents=True)
    for i in ids:
        img = np.full((1000, 1500, 3), 120, np.uint8)
        for x0, y0, x1, y1 in BOXES_6K:
            cv2.rectangle(img, (x0 // 4, y0 // 4), (x1 // 4, y1 // 4), (20, 20, 200), -1)
        cv2.imwrite(str(ts / "low_res_images" / f"{i:03d}.jpg"), img)
        (ts / "gt" / "bounding_box" / "label_me_xml" / f"{i:03d}.xml").write_text(_labelme(
            [("person", 0, BOXES_6K[0]), ("person", 0, BOXES_6K[1]),
             ("person", 1, (10, 10, 200, 200)), ("car", 0, (3000, 3000, 3400, 3400))]))
    return root


def test_labelme_boxes_scaled_from_the_originals_and_deleted_left_out(tmp_path):
    frames = load_sources(_clone(tmp_path, [5, 455]))
    assert [f.name for f in frames] == ["005.jpg", "455.jpg"]
    np.testing.assert_allclose(frames[0].boxes, np.array(BOXES_6K, float) / 4)
    assert frames[0].ignore.shape == (0, 4)
    assert [f.split for f in frames] == ["train", "test"]      # id >= 450: the test part
    assert frames[0].person_px(0.5) == pytest.approx(ICG_PERSON_PX)
    meta = read_meta(tmp_path)
    assert meta.format == "labelme" and meta.split_rule == "icg"
    assert "non-commercial" in meta.licence and frames[0].licence == meta.licence
    # the clone's training_set folder is recognised too; 430-449 is a gap, used by nothing
    assert [f.name for f in load_sources(tmp_path / "training_set", split="test")] == ["455.jpg"]


def test_labelme_in_a_source_folder_and_its_errors(tmp_path):
    (tmp_path / "a.png").write_bytes(cv2.imencode(".png", np.zeros((1000, 1500, 3),
                                                                   np.uint8))[1].tobytes())
    (tmp_path / "a.xml").write_text(_labelme([("person", 0, BOXES_6K[0])], size=False))
    (tmp_path / "source.toml").write_text('format = "labelme"\nlabel_scale = 0.25\n'
                                          'gsd_cm = 1.0\n')
    f, = load_sources(tmp_path)
    np.testing.assert_allclose(f.boxes, [np.array(BOXES_6K[0], float) / 4])
    (tmp_path / "a.xml").write_text("<annotation><object><name>person</name><polygon><pt><x>1"
                                    "</x></pt></polygon></object></annotation>")
    with pytest.raises(DatasetError, match="lacks x or y"):
        load_sources(tmp_path)


@pytest.mark.processes   # the bench's record takes its commit from `git`
def test_bench_detector_real_scores_an_icg_clone_by_part(tmp_path, tmp_path_factory, capsys):
    from sar_app.bench.detector_real import format_detector_real
    from support.bench_record import bench_record
    _clone(tmp_path, [125, 455])          # one val frame, one test frame
    rec = bench_record(capsys, tmp_path_factory.mktemp("records"), "detector-real",
                       "--data", str(tmp_path), "--only-data", "--weights", "finetuned",
                       "--sim-scenes", "0", "--no-heridal", "--no-parity", "--val-threshold")
    assert rec["args"]["val_threshold"] is True and rec["args"]["no_parity"] is True
    out = rec["figures"]
    r = out["weights"]["finetuned"]
    assert "int8_vs_float" not in r and "heridal" not in r
    assert "icg" in format_detector_real(out)
    assert r["real"]["all"]["frames"] == 1 and r["real"]["all"]["persons"] == 2
    assert set(r["real"]["person_size"]["icg"]) <= {"0-24px", "24-48px", "48-96px", ">=96px"}
    assert sum(b["persons"] for b in r["real"]["person_size"]["icg"].values()) == 2
    v = r["val_threshold"].get("icg")
    assert v is not None and ("error" in v or v["val"]["frames"] == 1)
    assert "error" in v or v["test"]["frames"] == 1
    # a choice among candidates on val alone: the val part at its own threshold, no test frame
    rec = bench_record(capsys, tmp_path_factory.mktemp("records"), "detector-real",
                       "--data", str(tmp_path), "--only-data", "--weights", "finetuned",
                       "--sim-scenes", "0", "--no-heridal", "--no-parity", "--val-threshold",
                       "--split", "val")
    r = rec["figures"]["weights"]["finetuned"]
    assert r["real"]["all"]["frames"] == 1
    v = r["val_threshold"]["icg"]
    assert "test" not in v and "test_person_size" not in v
    assert "error" in v or ("icg val at its val threshold" in format_detector_real(
        rec["figures"]) and v["val"]["frames"] == 1)


def test_real_icg_clone_parts():
    if not (ICG_DIR / "training_set" / "low_res_images").is_dir():
        pytest.skip(f"no clone of nonari/semantic_drone_dataset at {ICG_DIR} (SAR_ICG_DIR)")
    s = summary(load_sources(ICG_DIR))["icg"]
    assert s["test"] == {"frames": 98, "persons": 350}
    assert s["train"]["frames"] + s["val"]["frames"] + s["test"]["frames"] <= 400
    assert s["val"]["persons"] >= 200 and s["train"]["persons"] >= 800
