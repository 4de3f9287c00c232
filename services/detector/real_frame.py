"""The records of real aerial frames: a labelled frame with its person boxes (RealFrame), the
metadata of the source it comes from (SourceMeta: its source.toml, datasets.py), and the error
for what cannot be read (DatasetError)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class DatasetError(ValueError):
    """A folder, label file or source.toml that cannot be read; the message says which."""


@dataclass
class RealFrame:
    source: str
    name: str                   # path relative to the source's image folder
    path: Path
    boxes: np.ndarray           # [N,4] xyxy px, persons
    ignore: np.ndarray          # [M,4] xyxy px, regions neither required nor penalised
    width: int
    height: int
    gsd_m: float                # metres per pixel at the frame centre
    altitude_m: float | None = None
    view: str = "nadir"
    terrain: str = ""
    split: str = "test"         # train | val | test | gap (services/detector/splits.py)
    kind: str = "labelled"      # labelled | negatives (a frame known to hold no person)
    licence: str = ""           # the source's terms (a weights manifest records them)
    origin: str = ""
    split_rule: str = ""        # the source's rule in services/detector/splits.py, if any

    def load_rgb(self) -> np.ndarray:
        import cv2
        img = cv2.imread(str(self.path), cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetError(f"cannot read image {self.path}")
        if img.shape[1] != self.width or img.shape[0] != self.height:
            raise DatasetError(f"{self.path}: image is {img.shape[1]}x{img.shape[0]}, labels "
                               f"say {self.width}x{self.height}")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def person_px(self, person_width_m: float) -> float:
        return person_width_m / self.gsd_m

    @property
    def area_m2(self) -> float:
        """Ground area imaged, from the centre GSD (an oblique frame's far edge sees more: a
        lower bound there)."""
        return self.width * self.height * self.gsd_m ** 2


@dataclass
class SourceMeta:
    name: str
    format: str
    root: Path
    images: Path
    labels: Path
    person_classes: list = field(default_factory=lambda: ["person"])
    ignore_classes: list = field(default_factory=list)
    gsd_cm: float | None = None
    hfov_deg: float | None = None
    off_nadir_deg: float = 0.0
    altitude_m: float | None = None
    view: str = "nadir"
    terrain: str = ""
    test: list = field(default_factory=lambda: ["*"])
    frames: dict = field(default_factory=dict)
    licence: str = ""
    origin: str = ""
    split_rule: str = ""
    person_px: float | None = None
    label_scale: float | None = None
