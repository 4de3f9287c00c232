"""Several weights files run as one detector: each member detects on its own tiles, and their
boxes are fused by weighted boxes fusion (Solovyev, Wang, Gabruseva 2021, "Weighted boxes
fusion: ensembling boxes from different object detection models", Image and Vision
Computing 107).

Fusion, after that paper's Algorithm 1: the boxes of all members, best score first, each joins
the cluster whose fused box it overlaps most, if by IoU > `fuse_iou`, else opens one; a
cluster's box is the score-weighted mean of its boxes, and its score is the sum of its scores
over the number of members N, so a box only one of four members sees keeps a quarter of its
score. (The paper's score, the mean times min(T, N) / N for T boxes, is the same while T <= N;
past that, here, only the N best count.)

An ensemble file (`NAME.ensemble.json`) lists the member weights by path (relative to the file)
and sha256, each optionally with its own `tile_scales` (else the config's: members trained at
different scales may want different ones). Each member keeps its own manifest, so `sar detector
rebuild` makes each again and `sar detector info` gives the terms of all of them. The cost is
one detector's time per member.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ENSEMBLE_FORMAT = "sar-detector-ensemble/1"
ENSEMBLE_SUFFIX = ".ensemble.json"
DEFAULT_FUSE_IOU = 0.55
# members keep boxes down to this score: a person most members score 0.2 still adds up
MEMBER_MIN_SCORE = 0.05


@dataclass(frozen=True)
class EnsembleFile:
    path: Path
    members: tuple[Path, ...]
    sha256: tuple[str, ...]
    fuse_iou: float
    tile_scales: tuple[list[float] | None, ...] = ()   # per member; None = the config's


def is_ensemble(path) -> bool:
    return str(path).endswith(ENSEMBLE_SUFFIX)


def read_ensemble(path) -> EnsembleFile:
    """The ensemble file at `path`, every member present with the sha256 it lists."""
    from services.detector.manifest import sha256_file
    path = Path(path).expanduser()
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"ensemble {path}: cannot read it ({exc})") from exc
    if not isinstance(d, dict) or d.get("format") != ENSEMBLE_FORMAT:
        raise ValueError(f"ensemble {path}: 'format' must be {ENSEMBLE_FORMAT!r}")
    rows = d.get("members")
    try:
        _check_members_and_iou(rows, d.get("fuse_iou", DEFAULT_FUSE_IOU))
    except ValueError as exc:
        raise ValueError(f"ensemble {path}: {exc}") from exc
    fuse_iou = d.get("fuse_iou", DEFAULT_FUSE_IOU)
    members, digests, scales = [], [], []
    for i, row in enumerate(rows):
        if not isinstance(row, dict) or not isinstance(row.get("weights"), str) \
                or not isinstance(row.get("sha256"), str):
            raise ValueError(f"ensemble {path}: member {i} needs 'weights' and 'sha256' strings")
        ts = row.get("tile_scales")
        if ts is not None:
            try:
                ts = check_tile_scales(ts)
            except ValueError as exc:
                raise ValueError(f"ensemble {path}: member {i}: {exc}") from exc
        scales.append(ts)
        p = Path(row["weights"]).expanduser()
        p = p if p.is_absolute() else path.parent / p
        if not p.is_file():
            raise ValueError(f"ensemble {path}: member {i} {p} does not exist")
        digest = sha256_file(p)
        if digest != row["sha256"]:
            raise ValueError(f"ensemble {path}: member {i} {p} has sha256 {digest}, the file "
                             f"lists {row['sha256']} (rebuild it from its manifest)")
        members.append(p)
        digests.append(digest)
    return EnsembleFile(path, tuple(members), tuple(digests), float(fuse_iou), tuple(scales))


def _check_members_and_iou(members, fuse_iou) -> None:
    if not isinstance(members, list) or len(members) < 2:
        raise ValueError("'members' must list at least two weights files")
    if isinstance(fuse_iou, bool) or not isinstance(fuse_iou, (int, float)) \
            or not 0.0 < fuse_iou < 1.0:
        raise ValueError(f"'fuse_iou' must lie in (0, 1), got {fuse_iou!r}")


def check_tile_scales(v) -> list[float]:
    """A member's tile_scales, by the rule DetectorConfig.tile_scales keeps."""
    from services.detector.config import DetectorConfig
    try:
        return list(DetectorConfig(tile_scales=v).tile_scales)
    except Exception as exc:   # pydantic's ValidationError: one line of what is wrong
        raise ValueError(f"tile_scales {v!r} is not a list of 1-4 scales in [0.1, 10]") from exc


def parse_member(text: str) -> tuple[str, list[float] | None]:
    """`WEIGHTS` or `WEIGHTS@S1,S2`: a member and its own tile scales (the CLI's form)."""
    path, sep, scales = text.rpartition("@")
    if not sep:
        return text, None
    try:
        return path, check_tile_scales([float(x) for x in scales.split(",")])
    except ValueError as exc:
        raise ValueError(f"member {text!r}: after '@' give tile scales such as 1.0,2.0 "
                         f"({exc})") from exc


def write_ensemble(out, members, fuse_iou: float = DEFAULT_FUSE_IOU, notes: str = "") -> Path:
    """Write `out` (which must end in .ensemble.json) listing `members` (paths, or (path,
    tile_scales) pairs) by hash; paths are stored relative to its folder where they lie under
    it."""
    from services.detector.manifest import sha256_file
    out = Path(out).expanduser()
    if not is_ensemble(out):
        raise ValueError(f"{out}: an ensemble file's name must end in {ENSEMBLE_SUFFIX}")
    members = list(members)
    _check_members_and_iou(members, fuse_iou)
    rows = []
    for m in members:
        m, scales = m if isinstance(m, tuple) else (m, None)
        p = Path(m).expanduser().resolve()
        if not p.is_file():
            raise ValueError(f"member {m}: no such file")
        if is_ensemble(p):
            raise ValueError(f"member {m}: an ensemble cannot hold an ensemble")
        try:
            name = str(p.relative_to(out.parent.resolve()))
        except ValueError:
            name = str(p)
        rows.append({"weights": name, "sha256": sha256_file(p)}
                    | ({"tile_scales": check_tile_scales(scales)} if scales is not None else {}))
    d = {"format": ENSEMBLE_FORMAT, "members": rows, "fuse_iou": fuse_iou, "notes": notes}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(d, indent=1) + "\n")
    read_ensemble(out)   # what was written must load
    return out


def fuse_boxes(boxes: list[np.ndarray], scores: list[np.ndarray], n_members: int,
               iou_threshold: float = DEFAULT_FUSE_IOU) -> tuple[np.ndarray, np.ndarray]:
    """Weighted boxes fusion of the members' xyxy boxes [N_i, 4] and scores [N_i] (the module
    docstring says how): fused boxes [K, 4] and scores [K], best first."""
    import torch
    from services.detector.boxes import box_iou
    b = np.concatenate([np.asarray(x, float).reshape(-1, 4) for x in boxes])
    s = np.concatenate([np.asarray(x, float).reshape(-1) for x in scores])
    if len(s) != len(b):
        raise ValueError(f"{len(b)} boxes but {len(s)} scores")
    weight_sum: list[float] = []
    weighted: list[np.ndarray] = []
    members: list[list[float]] = []
    fused = np.zeros((0, 4))
    for i in np.argsort(-s, kind="stable"):
        j = -1
        if len(fused):
            iou = box_iou(torch.from_numpy(b[i:i + 1]), torch.from_numpy(fused)).numpy()[0]
            j = int(np.argmax(iou))
            if iou[j] <= iou_threshold:
                j = -1
        if j < 0:
            weight_sum.append(s[i]); weighted.append(s[i] * b[i]); members.append([s[i]])
            fused = np.vstack([fused, b[i]])
        else:
            weight_sum[j] += s[i]; weighted[j] = weighted[j] + s[i] * b[i]; members[j].append(s[i])
            fused[j] = weighted[j] / max(weight_sum[j], 1e-12)
    out_s = np.array([sum(sorted(m, reverse=True)[:n_members]) / n_members for m in members])
    order = np.argsort(-out_s, kind="stable")
    return fused[order], out_s[order]


class EnsembleDetector:
    """The members' detectors behind PersonDetector's `detect`; `cfg` is the shared config
    (its score_threshold applies to the fused scores)."""

    def __init__(self, members: list, cfg, fuse_iou: float = DEFAULT_FUSE_IOU):
        if len(members) < 2:
            raise ValueError("an ensemble needs at least two members")
        self.members = members
        self.cfg = cfg
        self.fuse_iou = fuse_iou

    @property
    def backend(self) -> str:
        return self.members[0].backend

    @property
    def target_person_px(self) -> float:
        """The smallest of the members' tile scales (each member tiles at its own)."""
        return min(m.target_person_px for m in self.members)

    def detect(self, image_rgb: np.ndarray, person_px: float | None = None,
               tiling: bool | None = None) -> list:
        from services.detector.detect import Detection
        per = [m.detect(image_rgb, person_px=person_px, tiling=tiling) for m in self.members]
        boxes = [np.array([d.box_xyxy_px for d in ds], float).reshape(-1, 4) for ds in per]
        scores = [np.array([d.score for d in ds], float) for ds in per]
        fb, fs = fuse_boxes(boxes, scores, len(self.members), self.fuse_iou)
        return [Detection("person", float(sc), tuple(float(v) for v in bx))
                for bx, sc in zip(fb, fs) if sc >= self.cfg.score_threshold]


def open_detector(choice: str, cfg, backend: str | None = None):
    """`choice` (pretrained | finetuned | PATH, or a PATH ending in .ensemble.json) loaded as a
    detector under `cfg`: a PersonDetector, or an EnsembleDetector of its members."""
    from services.detector.convert import load_model
    from services.detector.detect import PersonDetector
    from services.detector.weights import resolve_weights
    path = resolve_weights(choice, cfg.cache_dir, cfg.finetuned_path)
    if not is_ensemble(path):
        return PersonDetector(load_model(path), cfg, backend=backend)
    ens = read_ensemble(path)
    member_cfg = cfg.model_copy(update={"score_threshold": min(cfg.score_threshold,
                                                               MEMBER_MIN_SCORE)})
    members = [PersonDetector(load_model(p), member_cfg if ts is None else
                              member_cfg.model_copy(update={"tile_scales": ts}), backend=backend)
               for p, ts in zip(ens.members, ens.tile_scales)]
    return EnsembleDetector(members, cfg, ens.fuse_iou)


def member_weights(path) -> list[Path]:
    """The weights files behind `path`: its members for an ensemble, else itself."""
    return list(read_ensemble(path).members) if is_ensemble(path) else [Path(path)]
