"""Cross-frame confirmation of detections in world coordinates.

A track gathers detections whose ground positions lie within `radius_m` of its mean (each
frame gives a track at most one detection: two persons close together in one frame start two
tracks). A track is a confirmed person once it holds >= min_detections detections from
>= min_frames distinct frames (issue 5: 3 detections within 3 m over 2 frames), so a
single-frame false alarm, however strong, is never confirmed. It also needs one detection of
at least `min_peak_score` (hysteresis: weak detections extend a track, a strong one confirms it),
and, when the detections carry the camera position, views spanning `min_baseline_m` (a hovering
camera that sees the same patch of ground frame after frame confirms nothing by repetition).

Track position = inverse-covariance weighted mean of its detections; its covariance = the
inverse of the summed information (independent errors assumed: optimistic if pose errors are
correlated over time, so it is floored at `min_sigma_m`).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from services.detector.config import ConfirmationConfig


@dataclass
class GroundDetection:
    frame_id: int
    stamp: float                 # [s] capture time
    pos: np.ndarray              # [3] ENU, m
    cov_xy: np.ndarray           # [2,2] m^2
    score: float
    crop_ref: object = None      # whatever the caller uses to find the crop (frame, box, JPEG)
    cam_xy: tuple[float, float] | None = None  # camera position at capture (viewpoint check)


@dataclass
class ConfirmedPerson:
    person_id: str
    pos: np.ndarray
    cov_xy: np.ndarray
    n_detections: int
    n_frames: int
    score: float                 # best detection score
    first_seen: float
    last_seen: float
    best_crop: object = None


@dataclass
class _Track:
    track_id: int
    dets: list[GroundDetection] = field(default_factory=list)
    confirmed: bool = False

    def estimate(self, min_sigma_m: float) -> tuple[np.ndarray, np.ndarray]:
        info = np.zeros((2, 2)); acc = np.zeros(2); z = []
        for d in self.dets:
            c = np.asarray(d.cov_xy, float)
            if not np.all(np.isfinite(c)) or np.linalg.det(c) <= 1e-12:
                c = np.eye(2) * max(min_sigma_m, 1.0) ** 2
            inv = np.linalg.inv(c)
            info += inv; acc += inv @ d.pos[:2]; z.append(d.pos[2])
        cov = np.linalg.inv(info)
        floor = min_sigma_m ** 2 - float(np.min(np.linalg.eigvalsh(cov)))
        if floor > 0:
            cov = cov + np.eye(2) * floor
        xy = np.linalg.solve(info, acc)
        return np.array([xy[0], xy[1], float(np.mean(z))]), cov

    @property
    def frames(self) -> set[int]:
        return {d.frame_id for d in self.dets}


class Confirmer:
    def __init__(self, cfg: ConfirmationConfig | None = None, min_sigma_m: float = 0.3):
        self.cfg = cfg or ConfirmationConfig()
        self.min_sigma_m = min_sigma_m
        self.tracks: list[_Track] = []
        self._ids = itertools.count(1)

    @staticmethod
    def _baseline(dets: list[GroundDetection]) -> float:
        """Largest horizontal distance between the camera positions of the detections (inf
        when the caller gave none: no viewpoint check)."""
        xy = [d.cam_xy for d in dets if d.cam_xy is not None]
        if len(xy) < len(dets) or not xy:
            return float("inf")
        a = np.asarray(xy, float)
        return float(np.max(np.linalg.norm(a[:, None, :] - a[None, :, :], axis=-1)))

    def _person(self, t: _Track) -> ConfirmedPerson:
        pos, cov = t.estimate(self.min_sigma_m)
        best = max(t.dets, key=lambda d: d.score)
        return ConfirmedPerson(f"P{t.track_id}", pos, cov, len(t.dets), len(t.frames),
                               best.score, min(d.stamp for d in t.dets),
                               max(d.stamp for d in t.dets), best.crop_ref)

    def update(self, detections: list[GroundDetection], now: float | None = None
               ) -> list[ConfirmedPerson]:
        """Add one frame's detections; returns the persons confirmed or updated by them."""
        frames = {d.frame_id for d in detections}
        if len(frames) > 1:
            raise ValueError(f"update() takes one frame's detections, got frames {sorted(frames)}")
        for d in detections:
            if np.shape(d.pos) != (3,) or not np.all(np.isfinite(d.pos)):
                raise ValueError(f"detection position must be 3 finite numbers, got {d.pos!r}")
        means = [t.estimate(self.min_sigma_m)[0][:2] for t in self.tracks]
        pairs = []
        for i, d in enumerate(detections):
            for j, m in enumerate(means):
                dist = float(np.linalg.norm(d.pos[:2] - m))
                if dist <= self.cfg.radius_m:
                    pairs.append((dist, i, j))
        pairs.sort()
        used_d, used_t, touched = set(), set(), set()
        for dist, i, j in pairs:  # greedy nearest-first, one detection per track per frame
            if i in used_d or j in used_t:
                continue
            used_d.add(i); used_t.add(j)
            self.tracks[j].dets.append(detections[i]); touched.add(j)
        for i, d in enumerate(detections):
            if i not in used_d:
                self.tracks.append(_Track(next(self._ids), [d])); touched.add(len(self.tracks) - 1)
        out = []
        for j in sorted(touched):
            t = self.tracks[j]
            # members must stay within the radius of the (moving) mean
            pos, _ = t.estimate(self.min_sigma_m)
            close = [d for d in t.dets if np.linalg.norm(d.pos[:2] - pos[:2]) <= self.cfg.radius_m]
            if (len(close) >= self.cfg.min_detections
                    and len({d.frame_id for d in close}) >= self.cfg.min_frames
                    and max(d.score for d in close) >= self.cfg.min_peak_score
                    and self._baseline(close) >= self.cfg.min_baseline_m):
                t.confirmed = True
            if t.confirmed:
                out.append(self._person(t))
        if now is None and detections:
            now = max(d.stamp for d in detections)
        if now is not None:
            self.tracks = [t for t in self.tracks if t.confirmed or
                           now - max(d.stamp for d in t.dets) <= self.cfg.track_timeout_s]
        return out

    def confirmed(self) -> list[ConfirmedPerson]:
        return [self._person(t) for t in self.tracks if t.confirmed]
