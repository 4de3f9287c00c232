"""The readers of the label formats SAR data comes in, each making RealFrames.

Formats (`format` in a source's `source.toml`, or found by looking at the folder):
- `voc`: PASCAL VOC XML, one `.xml` per image (HERIDAL, SARD, many labelling tools);
- `yolo`: one `.txt` per image, `class cx cy w h` normalised (WiSARD, VisDrone / Roboflow
  exports), class names from `classes.txt` / `obj.names` / `data.yaml`;
- `coco`: one COCO JSON file (`images`, `annotations`, `categories`; HIT-UAV, Roboflow);
- `visdrone`: VisDrone-DET txt, `x,y,w,h,score,category,truncation,occlusion` (categories 1
  pedestrian and 2 people are persons; 0 is an ignored region);
- `labelme`: LabelMe XML, one `.xml` per image, each object a polygon (the ICG Semantic
  Drone Dataset's 4-point person boxes); coordinates scaled by `label_scale`, or by the image
  size over the XML's `imagesize` (ICG's are in the 6000 x 4000 originals);
- `negatives`: images known to hold no person (real ground: rocks, bushes, logs), no labels;
  training mines them for hard negatives, the benchmark counts their false alarms.

Each frame gets its ground sample distance from the source's metadata (an error without one:
datasets.py says why), its split from the source's rule, its boxes clipped to the image, and
boxes under MIN_BOX_PX as ignored regions.
"""
from __future__ import annotations

import fnmatch
import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from services.detector.real_frame import DatasetError, RealFrame, SourceMeta

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
FORMATS = ("voc", "yolo", "coco", "visdrone", "labelme", "negatives")
VISDRONE_PERSONS = {1: "pedestrian", 2: "people"}
# boxes this small (longest side, px) are labelled but not detectable at any tiling the
# service uses: kept as "ignore" so they are neither required nor penalised
MIN_BOX_PX = 6.0


def _images_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_EXTS)


def detect_format(folder: Path) -> str:
    """voc | yolo | coco | visdrone, from what the folder holds."""
    files = [p for p in folder.rglob("*") if p.is_file()]
    if any(p.suffix == ".xml" for p in files):
        return "voc"
    for p in files:
        if p.suffix == ".json":
            try:
                d = json.loads(p.read_text())
            except (OSError, ValueError):
                continue
            if isinstance(d, dict) and "images" in d and ("annotations" in d
                                                          or "annotation" in d):
                return "coco"
    for p in files:
        if p.suffix == ".txt" and p.stem not in ("classes", "obj", "README", "LICENSE"):
            first = next((ln for ln in p.read_text().splitlines() if ln.strip()), "")
            if first.count(",") >= 7:
                return "visdrone"
            if len(first.split()) == 5:
                return "yolo"
    raise DatasetError(f"{folder}: no VOC .xml, COCO .json, YOLO or VisDrone .txt labels found")

def _split(meta: SourceMeta, name: str) -> str:
    if meta.split_rule:
        from services.detector.splits import rule
        return rule(meta.split_rule).part(name)
    return "test" if any(fnmatch.fnmatch(name, g) for g in meta.test) else "train"

def _gsd_m(meta: SourceMeta, name: str, width: int) -> tuple[float, float | None, str, str]:
    over = meta.frames.get(name, {})
    gsd = over.get("gsd_cm", meta.gsd_cm)
    if gsd is None and meta.person_px:
        gsd = 100.0 * 0.5 / meta.person_px
    alt = over.get("altitude_m", meta.altitude_m)
    hfov = over.get("hfov_deg", meta.hfov_deg)
    if gsd is None and hfov is not None and alt is not None:
        from services.detector.tiling import ground_range_m
        fx = (width / 2.0) / math.tan(math.radians(hfov) / 2.0)
        rng = ground_range_m(alt, math.radians(over.get("off_nadir_deg", meta.off_nadir_deg)))
        gsd = 100.0 * rng / fx
    if gsd is None or not (gsd > 0 and math.isfinite(gsd)):
        raise DatasetError(f"{meta.root}: frame {name} has no ground sample distance: set "
                           "gsd_cm (or hfov_deg and altitude_m) in source.toml or pass "
                           "--gsd-cm (the detector's tiling needs the person's size in pixels)")
    return gsd / 100.0, alt, over.get("view", meta.view), over.get("terrain", meta.terrain)


def _frame(meta: SourceMeta, img: Path, w: int, h: int, persons: list, ignore: list,
           kind: str = "labelled") -> RealFrame:
    name = img.relative_to(meta.images).as_posix()
    gsd, alt, view, terrain = _gsd_m(meta, name, w)
    b = np.array(persons, float).reshape(-1, 4)
    ig = np.array(ignore, float).reshape(-1, 4)
    if len(b):
        b[:, [0, 2]] = b[:, [0, 2]].clip(0, w)
        b[:, [1, 3]] = b[:, [1, 3]].clip(0, h)
        tiny = np.maximum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]) < MIN_BOX_PX
        ig = np.concatenate([ig, b[tiny]])
        b = b[~tiny]
    return RealFrame(meta.name, name, img, b, ig, w, h, gsd, alt, view, terrain,
                     _split(meta, name), kind, meta.licence, meta.origin, meta.split_rule)


def _is_person(meta: SourceMeta, cls) -> str:
    """'person' | 'ignore' | '' for a class name or id."""
    c = str(cls).strip().lower()
    if c in {str(x).lower() for x in meta.person_classes}:
        return "person"
    if c in {str(x).lower() for x in meta.ignore_classes}:
        return "ignore"
    return ""


def image_size(path: Path) -> tuple[int, int]:
    import cv2
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"cannot read image {path}")
    return img.shape[1], img.shape[0]


def _label_path(meta: SourceMeta, img: Path, ext: str) -> Path:
    rel = img.relative_to(meta.images).with_suffix(ext)
    return meta.labels / rel


def load_voc(meta: SourceMeta) -> list[RealFrame]:
    out = []
    for img in _images_in(meta.images):
        xml = _label_path(meta, img, ".xml")
        if not xml.exists():
            continue   # unlabelled image: not part of the set
        try:
            root = ET.parse(xml).getroot()
        except ET.ParseError as exc:
            raise DatasetError(f"{xml}: {exc}") from None
        size = root.find("size")
        if size is not None and size.findtext("width"):
            w, h = int(float(size.findtext("width"))), int(float(size.findtext("height")))
        else:
            w, h = image_size(img)
        persons, ignore = [], []
        for obj in root.iter("object"):
            kind = _is_person(meta, obj.findtext("name", ""))
            bb = obj.find("bndbox")
            if not kind or bb is None:
                continue
            try:
                box = [float(bb.findtext(k)) for k in ("xmin", "ymin", "xmax", "ymax")]
            except (TypeError, ValueError):
                raise DatasetError(f"{xml}: an object's bndbox lacks xmin/ymin/xmax/ymax") from None
            difficult = obj.findtext("difficult", "0").strip() == "1"
            (ignore if kind == "ignore" or difficult else persons).append(box)
        out.append(_frame(meta, img, w, h, persons, ignore))
    return out


def load_labelme(meta: SourceMeta) -> list[RealFrame]:
    """LabelMe XML: every object named a person class (not `deleted`) becomes the box around
    its polygon's points."""
    out = []
    for img in _images_in(meta.images):
        xml = _label_path(meta, img, ".xml")
        if not xml.exists():
            continue
        try:
            root = ET.parse(xml).getroot()
        except ET.ParseError as exc:
            raise DatasetError(f"{xml}: {exc}") from None
        w, h = image_size(img)
        scale = meta.label_scale
        if scale is None:
            cols = root.findtext("imagesize/ncols")
            scale = w / float(cols) if cols and float(cols) > 0 else 1.0
        persons, ignore = [], []
        for obj in root.iter("object"):
            kind = _is_person(meta, obj.findtext("name", ""))
            if not kind or obj.findtext("deleted", "0").strip() == "1":
                continue
            try:
                pts = [(float(p.findtext("x")), float(p.findtext("y")))
                       for p in obj.iter("pt")]
            except (TypeError, ValueError):
                raise DatasetError(f"{xml}: a polygon point lacks x or y") from None
            if len(pts) < 2:
                raise DatasetError(f"{xml}: an object has {len(pts)} polygon points")
            xs, ys = [p[0] * scale for p in pts], [p[1] * scale for p in pts]
            (ignore if kind == "ignore" else persons).append([min(xs), min(ys), max(xs),
                                                              max(ys)])
        out.append(_frame(meta, img, w, h, persons, ignore))
    return out


def _yolo_names(meta: SourceMeta) -> dict[int, str]:
    for f in ("classes.txt", "obj.names"):
        for base in (meta.labels, meta.root):
            p = base / f
            if p.exists():
                return {i: n.strip() for i, n in enumerate(p.read_text().splitlines())
                        if n.strip()}
    for base in (meta.labels, meta.root):
        p = base / "data.yaml"
        if p.exists():
            import yaml
            names = (yaml.safe_load(p.read_text()) or {}).get("names", [])
            return dict(names) if isinstance(names, dict) else dict(enumerate(names))
    return {}


def _load_txt(meta: SourceMeta, parse) -> list[RealFrame]:
    """One .txt label file per image; parse(line, w, h, where) -> ('person' | 'ignore', box
    xyxy) or None for a line to skip."""
    out = []
    for img in _images_in(meta.images):
        txt = _label_path(meta, img, ".txt")
        if not txt.exists():
            continue
        w, h = image_size(img)
        found = {"person": [], "ignore": []}
        for k, line in enumerate(txt.read_text().splitlines()):
            if line.strip():
                r = parse(line, w, h, f"{txt}:{k + 1}")
                if r is not None:
                    found[r[0]].append(r[1])
        out.append(_frame(meta, img, w, h, found["person"], found["ignore"]))
    return out


def load_yolo(meta: SourceMeta) -> list[RealFrame]:
    names = _yolo_names(meta)

    def parse(line, w, h, where):
        parts = line.split()
        if len(parts) < 5:
            raise DatasetError(f"{where}: a YOLO line is 'class cx cy w h', got {line!r}")
        try:
            cls = int(parts[0]); cx, cy, bw, bh = (float(v) for v in parts[1:5])
        except ValueError:
            raise DatasetError(f"{where}: not numbers: {line!r}") from None
        kind = _is_person(meta, cls) or _is_person(meta, names.get(cls, ""))
        box = [(cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h]
        return (kind, box) if kind else None
    return _load_txt(meta, parse)


def load_coco(meta: SourceMeta) -> list[RealFrame]:
    files = [meta.labels] if meta.labels.is_file() else sorted(meta.labels.glob("*.json"))
    if not files:
        raise DatasetError(f"{meta.root}: no COCO .json in {meta.labels}")
    out = []
    for f in files:
        try:
            d = json.loads(f.read_text())
            cats = {c["id"]: c["name"] for c in d["categories"]}
            images = {im["id"]: im for im in d["images"]}
            # HIT-UAV's own files say 'annotation' and 'filename'
            anns = d["annotations"] if "annotations" in d else d["annotation"]
            for im in images.values():
                im.setdefault("file_name", im.get("filename"))
        except (ValueError, KeyError, TypeError) as exc:
            raise DatasetError(f"{f}: not a COCO detection file ({exc})") from None
        per: dict = {i: ([], []) for i in images}
        for a in anns:
            kind = _is_person(meta, cats.get(a.get("category_id"), ""))
            if not kind or a.get("image_id") not in per:
                continue
            x, y, bw, bh = a["bbox"]
            crowd = bool(a.get("iscrowd", 0))
            per[a["image_id"]][1 if kind == "ignore" or crowd else 0].append(
                [x, y, x + bw, y + bh])
        for i, im in images.items():
            img = meta.images / im["file_name"]
            if not img.exists():
                continue   # the JSON lists the whole set; only the frames present count
            out.append(_frame(meta, img, int(im["width"]), int(im["height"]), *per[i]))
    return out


def load_visdrone(meta: SourceMeta) -> list[RealFrame]:
    def parse(line, w, h, where):
        parts = [p for p in line.replace(" ", "").split(",") if p != ""]
        if len(parts) < 6:
            raise DatasetError(f"{where}: a VisDrone line is 'x,y,w,h,score,category,...', "
                               f"got {line!r}")
        try:
            x, y, bw, bh = (float(v) for v in parts[:4])
            cat = int(parts[5])
            trunc = int(parts[6]) if len(parts) > 6 else 0
            occl = int(parts[7]) if len(parts) > 7 else 0
        except ValueError:
            raise DatasetError(f"{where}: not numbers: {line!r}") from None
        box = [x, y, x + bw, y + bh]
        if cat in VISDRONE_PERSONS:
            # heavily occluded (2: 50-100 %) or truncated persons: not required
            return ("ignore" if occl >= 2 or trunc >= 1 else "person"), box
        return ("ignore", box) if cat == 0 else None
    return _load_txt(meta, parse)


def load_negatives(meta: SourceMeta) -> list[RealFrame]:
    out = []
    for img in _images_in(meta.images):
        w, h = image_size(img)
        out.append(_frame(meta, img, w, h, [], [], kind="negatives"))
    return out


LOADERS = {"voc": load_voc, "yolo": load_yolo, "coco": load_coco, "visdrone": load_visdrone,
           "labelme": load_labelme, "negatives": load_negatives}
