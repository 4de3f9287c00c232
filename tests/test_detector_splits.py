"""The real sources' split rules (services/detector/splits.py): every test frame is apart from
every train and val frame of its group, the ICG test part is fixed, and the leak finder fails a
split made to leak (a frame-level split like the one these rules replaced)."""
from pathlib import Path

import pytest

from services.detector import splits
from services.detector.datasets import load_sources, read_meta

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "data" / "real_aerial"
ICG_IDS = range(0, 600)          # the mirror's ids run 000-598 (400 of them present)


def _icg_names():
    return [f"{i:03d}.jpg" for i in ICG_IDS]


def test_icg_rule_fixes_the_test_part_and_keeps_gaps():
    parts = {n: splits.icg_part(n) for n in _icg_names()}
    ids = {p: [int(n[:3]) for n, q in parts.items() if q == p] for p in splits.PARTS}
    assert ids["test"] == list(range(450, 600))                   # every id >= 450
    assert max(ids["train"] + ids["val"]) <= 429
    assert ids["train"] and ids["val"]
    # blocks, never frame by frame: no train id within 5 of a val id either
    assert min(abs(a - b) for a in ids["train"] for b in ids["val"]) > splits.ICG_RADIUS
    assert splits.rule_leaks(splits.RULES["icg"], parts) == []


def test_every_shipped_rule_is_leak_free_on_its_frames():
    if not SHIPPED.exists():
        pytest.skip("no data/real_aerial in this checkout")
    for d in sorted(p.parent for p in SHIPPED.glob("*/source.toml")):
        meta = read_meta(d)
        assert meta.split_rule, f"{d}: a shipped source names its split rule"
        r = splits.rule(meta.split_rule)
        names = [f.name for f in load_sources(d, with_gap=True)]
        assert splits.rule_leaks(r, names) == [], d
    frames = load_sources(SHIPPED / "hit-uav")
    assert {f.split for f in frames} == {"train", "val", "test"}


def test_leak_finder_fails_a_frame_level_split():
    # every third HIT-UAV frame to test, the rest to train: the kind of split that leaked
    if not (SHIPPED / "hit-uav").exists():
        pytest.skip("no data/real_aerial in this checkout")
    names = sorted(f.name for f in load_sources(SHIPPED / "hit-uav", with_gap=True))
    leaky = {n: ("test" if i % 3 == 0 else "train") for i, n in enumerate(names)}
    found = splits.leaks(leaky, splits.hit_uav_key, splits.HIT_UAV_RADIUS)
    assert found, "a frame-level split must be found to leak"
    # the pair the issue names: test 00045 two ids from train 00043, same day
    pair = {"1_60_30_0_00045.jpg": "test", "1_60_30_0_00043.jpg": "train"}
    assert splits.leaks(pair, splits.hit_uav_key, splits.HIT_UAV_RADIUS) == [
        ("1_60_30_0_00045.jpg", "1_60_30_0_00043.jpg", "train")]
    # ICG every fifth frame to test: leaks; a whole-flight rule: any shared flight leaks
    icg = {n: ("test" if i % 5 == 0 else "val") for i, n in enumerate(_icg_names())}
    assert splits.leaks(icg, splits.icg_key, splits.ICG_RADIUS)
    flight = {"a.jpg": "test", "b.jpg": "train"}
    assert splits.leaks(flight, lambda n: ("caliterra", None), None)


def test_a_rule_that_puts_neighbours_apart_fails():
    bad = splits.SplitRule("bad", lambda n: "test" if int(n[:3]) % 2 else "train",
                           splits.icg_key, splits.ICG_RADIUS, "alternating frames")
    assert splits.rule_leaks(bad, _icg_names())
    with pytest.raises(ValueError, match="unknown split rule"):
        splits.rule("nope")
    with pytest.raises(ValueError, match="HIT-UAV name"):
        splits.hit_uav_part("IMG_0001.jpg")
