"""Train / val / test split of every real source: one rule per source, defined here only.

A real source is split by *group* (a flight, a sequence of one video, a block of consecutive
capture ids), never frame by frame: neighbouring frames of one flight see the same ground and
the same persons, so a test frame beside a train frame measures memory, not detection. Each
rule gives a frame's part from its name alone:

- ``train``: may be trained on;
- ``val``: chooses things (thresholds, the peak gate, verify_score, int8 calibration, weights
  among candidates, augmentation settings); never trained on;
- ``test``: reported, never looked at to decide;
- ``gap``: frames between parts, used by nothing (so no part has a neighbour in another).

`leaks` finds every test frame with a train or val frame of the same group within the rule's
neighbour radius; tests/test_detector_splits.py runs it on every shipped rule and on split
made to leak.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import PurePosixPath
from typing import Callable

PARTS = ("train", "val", "test")


@dataclass(frozen=True)
class SplitRule:
    name: str
    part: Callable[[str], str]            # frame name -> train | val | test | gap
    key: Callable[[str], tuple]           # frame name -> (group, index or None)
    radius: int | None                    # same group and |index difference| <= radius: a
    # neighbour (None: every frame of the group is a neighbour: whole flights)
    doc: str


def _stem_id(name: str) -> int:
    m = re.search(r"(\d+)$", PurePosixPath(name).stem)
    if m is None:
        raise ValueError(f"{name!r}: no capture id at the end of the name")
    return int(m.group(1))


# --- ICG Semantic Drone Dataset: ids 000-598 are one capture sequence (consecutive ids are
# the same garden or street seconds apart). The test part is fixed by the issue that brought
# it in: every id >= 450; no train or val id above 429. Below, blocks of ids with 10-id gaps.
ICG_TEST_FROM = 450
ICG_TRAINVAL_TO = 429
ICG_BLOCKS = ((0, 109, "train"), (110, 119, "gap"), (120, 159, "val"), (160, 169, "gap"),
              (170, 289, "train"), (290, 299, "gap"), (300, 339, "val"), (340, 349, "gap"),
              (350, ICG_TRAINVAL_TO, "train"), (ICG_TRAINVAL_TO + 1, ICG_TEST_FROM - 1, "gap"))
ICG_RADIUS = 5


def icg_part(name: str) -> str:
    i = _stem_id(name)
    if i >= ICG_TEST_FROM:
        return "test"
    for lo, hi, part in ICG_BLOCKS:
        if lo <= i <= hi:
            return part
    raise ValueError(f"{name!r}: ICG id {i} is in no block")


def icg_key(name: str) -> tuple:
    return ("icg", _stem_id(name))


# --- HIT-UAV: names are <day>_<altitude>_<angle>_<0>_<capture id>; the capture id counts
# through a day's flights, a day/altitude/angle prefix being one run of it. Parts are blocks of
# 100 ids (two train, then val, then test, repeating), the first and last 10 ids of every
# block left out: parts of one run are >= 20 ids apart (the frame-level split this replaces
# had test frames 2 ids from train frames with the same persons).
HIT_UAV_BLOCK = 100
HIT_UAV_EDGE = 10
HIT_UAV_CYCLE = ("train", "train", "val", "test")
HIT_UAV_RADIUS = 10
_HIT_UAV = re.compile(r"^(\d+)_(\d+)_(\d+)_(\d+)_(\d+)$")


def _hit_uav_fields(name: str) -> tuple[str, int]:
    m = _HIT_UAV.match(PurePosixPath(name).stem)
    if m is None:
        raise ValueError(f"{name!r} is not a HIT-UAV name <day>_<alt>_<angle>_<n>_<id>")
    return m.group(1), int(m.group(5))


def hit_uav_part(name: str) -> str:
    _, i = _hit_uav_fields(name)
    if not HIT_UAV_EDGE <= i % HIT_UAV_BLOCK < HIT_UAV_BLOCK - HIT_UAV_EDGE:
        return "gap"
    return HIT_UAV_CYCLE[(i // HIT_UAV_BLOCK) % len(HIT_UAV_CYCLE)]


def hit_uav_key(name: str) -> tuple:
    # grouped by day, not by prefix: stricter (a frame of another altitude pass of the same day
    # within the radius counts as a neighbour too)
    day, i = _hit_uav_fields(name)
    return ("hit-uav", day), i


# --- person-free RGB flights (OpenDroneMap samples): every frame of one flight overlaps its
# neighbours' ground, so a whole flight is one part.
def _whole(part: str, source: str) -> SplitRule:
    return SplitRule(source, lambda name: part, lambda name: (source, None), None,
                     f"the whole flight is {part}")


RULES: dict[str, SplitRule] = {
    "icg": SplitRule("icg", icg_part, icg_key, ICG_RADIUS,
                     f"test: ids >= {ICG_TEST_FROM}; train/val: blocks of ids <= "
                     f"{ICG_TRAINVAL_TO} with 10-id gaps ({ICG_BLOCKS})"),
    "hit-uav": SplitRule("hit-uav", hit_uav_part, hit_uav_key, HIT_UAV_RADIUS,
                         f"blocks of {HIT_UAV_BLOCK} capture ids cycling {HIT_UAV_CYCLE}, "
                         f"{HIT_UAV_EDGE} ids at each block edge left out"),
    "odm-caliterra": _whole("train", "odm-caliterra"),
    "odm-garfield-park": _whole("val", "odm-garfield-park"),
    # CC BY-SA: never trained on
    "odm-coal-oil-point": _whole("test", "odm-coal-oil-point"),
}


def rule(name: str) -> SplitRule:
    try:
        return RULES[name]
    except KeyError:
        raise ValueError(f"unknown split rule {name!r} (rules: {', '.join(RULES)})") from None


def leaks(parts: dict[str, str], key: Callable[[str], tuple], radius: int | None
          ) -> list[tuple[str, str, str]]:
    """(test frame, its train/val neighbour, that neighbour's part) for every test frame that
    has a train or val frame of the same group within `radius` index steps (radius None: any
    frame of the group)."""
    by_group: dict = {}
    for name, part in parts.items():
        if part in ("train", "val"):
            g, i = key(name)
            by_group.setdefault(g, []).append((i, name, part))
    out = []
    for name, part in sorted(parts.items()):
        if part != "test":
            continue
        g, i = key(name)
        for j, other, opart in by_group.get(g, ()):
            if radius is None or i is None or j is None or abs(i - j) <= radius:
                out.append((name, other, opart))
    return out


def rule_leaks(r: SplitRule, names) -> list[tuple[str, str, str]]:
    """`leaks` of rule r over the given frame names."""
    return leaks({n: r.part(n) for n in names}, r.key, r.radius)
