"""Real aerial frames with person boxes, read from their sources (load_sources, summary).

A *source* is a folder with images, labels and `source.toml`:

    name = "visdrone-val"
    format = "visdrone"
    images = "images"          # folder of the images (default: the source folder)
    labels = "annotations"     # folder (voc, yolo, visdrone) or file (coco); default: images
    person_classes = ["person"]  # class names (or YOLO ids) that are persons
    ignore_classes = []        # labelled regions neither required nor penalised
    gsd_cm = 2.0               # ground sample distance at the frame centre, cm per pixel, or:
    hfov_deg = 25.0            # the camera's horizontal field of view, with altitude_m and
    off_nadir_deg = 0.0        # the optical axis' angle from straight down: GSD from these
    altitude_m = 30.0          # flight height above the ground (per-altitude bands)
    view = "oblique"           # nadir | oblique
    terrain = "urban"
    licence = "..."
    origin = "repository@commit:path"
    split_rule = "hit-uav"     # the source's rule in services/detector/splits.py, or:
    test = ["0000001_*", ...]  # globs of the frames in the *test* split; the rest train
    person_px = 40.0           # instead of a GSD: the nominal body width in px (a source
                               # without altitudes: its GSD is 0.5 m / person_px)
    [frames."name.jpg"]        # per-frame overrides of gsd_cm, altitude_m, off_nadir_deg,
                               # view, terrain
    gsd_cm = 1.2

The detector sizes its tiles from the expected body width in pixels (0.5 m / GSD), as the
service does from altitude and intrinsics; a frame without a GSD is an error, because tiling
at the wrong scale measures the tiling, not the detector. A user's own folder without
`source.toml` is read with the format found and a GSD given on the command line.

A clone of the ICG mirror (github.com/nonari/semantic_drone_dataset) is recognised by its
layout (`training_set/low_res_images`, `training_set/gt/bounding_box/label_me_xml`) and read in
place (icg_meta below): its terms forbid redistributing the data, so nothing of it is
copied into the repository.

Each source's labels are read by its format's reader (label_formats.py) into RealFrames
(real_frame.py).
"""
from __future__ import annotations

import tomllib
from pathlib import Path

from services.detector.label_formats import FORMATS, LOADERS, detect_format
from services.detector.real_frame import DatasetError, RealFrame, SourceMeta


def read_meta(folder: Path, gsd_cm: float | None = None, altitude_m: float | None = None,
              fmt: str | None = None) -> SourceMeta:
    """The source.toml of `folder`, or one made from what the folder holds and the given
    GSD (a user's own folder: everything in it is the test split)."""
    folder = Path(folder)
    toml = folder / "source.toml"
    if toml.exists():
        try:
            d = tomllib.loads(toml.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise DatasetError(f"{toml}: {exc}") from None
        unknown = set(d) - {"name", "format", "images", "labels", "person_classes",
                            "ignore_classes", "gsd_cm", "hfov_deg", "off_nadir_deg",
                            "altitude_m", "view", "terrain", "test",
                            "frames", "licence", "origin", "notes", "split_rule",
                            "person_px", "label_scale"}
        if unknown:
            raise DatasetError(f"{toml}: unknown keys {sorted(unknown)}")
        images = folder / d.get("images", ".")
        meta = SourceMeta(
            name=d.get("name", folder.name), format=d.get("format") or detect_format(folder),
            root=folder, images=images, labels=folder / d.get("labels", d.get("images", ".")),
            person_classes=list(d.get("person_classes", ["person"])),
            ignore_classes=list(d.get("ignore_classes", [])),
            gsd_cm=d.get("gsd_cm"), hfov_deg=d.get("hfov_deg"),
            off_nadir_deg=d.get("off_nadir_deg", 0.0), altitude_m=d.get("altitude_m"),
            view=d.get("view", "nadir"),
            terrain=d.get("terrain", ""), test=list(d.get("test", ["*"])),
            frames=dict(d.get("frames", {})), licence=d.get("licence", ""),
            origin=d.get("origin", ""), split_rule=d.get("split_rule", ""),
            person_px=d.get("person_px"), label_scale=d.get("label_scale"))
    elif icg_root(folder) is not None:
        meta = icg_meta(icg_root(folder))
    else:
        # the person class names SAR exports use; "0": YOLO exports of COCO-ordered classes
        # and single-class person sets put persons at id 0
        meta = SourceMeta(name=folder.name, format=fmt or detect_format(folder), root=folder,
                          images=folder, labels=folder,
                          person_classes=["person", "people", "pedestrian", "human", "0"])
    if gsd_cm is not None:
        meta.gsd_cm = gsd_cm
    if altitude_m is not None:
        meta.altitude_m = altitude_m
    if fmt is not None:
        meta.format = fmt
    if meta.format not in FORMATS:
        raise DatasetError(f"{folder}: format must be one of {', '.join(FORMATS)}, got "
                           f"{meta.format!r}")
    if not meta.images.is_dir():
        raise DatasetError(f"{folder}: image folder {meta.images} does not exist")
    return meta


# The ICG Semantic Drone Dataset as mirrored at github.com/nonari/semantic_drone_dataset
# (commit d97b38a0): 400 frames 1500 x 1000 (downscaled from 6000 x 4000), 5-30 m, nadir,
# suburban gardens, streets and roofs; person boxes in LabelMe XML at the original size.
# No altitude per frame: tiles are sized from one nominal body width, ICG_PERSON_PX, set from
# the *train* part's person boxes alone (short side: 10th percentile 27 px, median 53.5 px):
# 40 px brings the median person to 33 px at model input and the small ones to 17 px; a
# service without altitude would use one scale the same way.
ICG_PERSON_PX = 40.0
ICG_LICENCE = ("ICG Semantic Drone Dataset (TU Graz, www.dronedataset.icg.tugraz.at): "
               "non-commercial research and education only; cite the site; the data and "
               "modified versions must not be redistributed; models trained on it may be "
               "distributed for non-commercial use")
ICG_ORIGIN = "github.com/nonari/semantic_drone_dataset@d97b38a0:training_set"


def icg_root(folder: Path) -> Path | None:
    """The `training_set` folder of an ICG clone at or under `folder`, if it is one."""
    for base in (folder, folder / "training_set"):
        if ((base / "low_res_images").is_dir()
                and (base / "gt" / "bounding_box" / "label_me_xml").is_dir()):
            return base
    return None


def icg_meta(root: Path) -> SourceMeta:
    return SourceMeta(name="icg", format="labelme", root=root, images=root / "low_res_images",
                      labels=root / "gt" / "bounding_box" / "label_me_xml",
                      person_classes=["person"], person_px=ICG_PERSON_PX, view="nadir",
                      terrain="suburban", test=[], licence=ICG_LICENCE, origin=ICG_ORIGIN,
                      split_rule="icg")


def source_dirs(root: Path) -> list[Path]:
    """`root` itself if it is a source (source.toml or labels), else its sub-folders that
    have a source.toml."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root} is not a folder")
    if (root / "source.toml").exists() or icg_root(root) is not None:
        return [root]
    subs = sorted(p.parent for p in root.glob("*/source.toml"))
    return subs or [root]


def load_sources(root: Path, gsd_cm: float | None = None, altitude_m: float | None = None,
                 fmt: str | None = None, split: str | None = None, with_gap: bool = False
                 ) -> list[RealFrame]:
    """Every labelled frame under `root` (one source or a folder of sources); `split`:
    'train' | 'val' | 'test' | None (all three; the `gap` frames never)."""
    out = []
    for d in source_dirs(Path(root)):
        meta = read_meta(d, gsd_cm, altitude_m, fmt)
        frames = LOADERS[meta.format](meta)
        if not frames:
            raise DatasetError(f"{d}: no labelled images found ({meta.format} labels in "
                               f"{meta.labels}, images in {meta.images})")
        out += frames
    if split is not None:
        if split not in ("train", "val", "test"):
            raise DatasetError(f"split must be train, val or test, got {split!r}")
        out = [f for f in out if f.split == split]
    return out if with_gap else [f for f in out if f.split != "gap"]


def summary(frames: list[RealFrame]) -> dict:
    """Counts per source and split (what a weights manifest records)."""
    out: dict = {}
    for f in frames:
        s = out.setdefault(f.source, {})
        s.setdefault(f.split, {"frames": 0, "persons": 0})
        s[f.split]["frames"] += 1
        s[f.split]["persons"] += len(f.boxes)
    return out
