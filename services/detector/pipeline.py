"""One camera frame -> geolocated detections and confirmed persons: the detector service's
work, without the bus (services/detector/service.py wraps it; tests drive it directly).

Per frame (a services.common.messages.CameraFrameMsg):
1. check it: the JPEG must decode to the declared width x height, K must be a finite pinhole
   with fx, fy > 0, cam_pos finite, cam_q a finite non-zero quaternion (optical -> ENU; a zero
   quaternion = "no pose at capture"). A bad frame is dropped with a reason (FrameRejected),
   counted by the caller, never fatal. Frames taken below `min_altitude_m` are skipped;
2. tile by altitude: the expected body width in px from cam_pos z, the optical axis' angle off
   nadir and fx (tiling.person_width_px), so a person is `target_person_px` wide at model input;
3. detect (all tiles batched, merged across tiles), geolocate each box on the ground plane
   z = 0 with its uncertainty (geolocate.py; velocity and body rate from the state at the frame's capture, if
   any, for the time-skew term), cut a small JPEG crop;
4. confirm across frames (confirm.Confirmer: >= 3 detections within 3 m over >= 2 frames).

Person ids: the Confirmer's track ids restart with the process, so each confirmed person gets a
stable id when first confirmed: `<vehicle>-E<x>N<y>-T<first_seen>` (ENU metres rounded to 1 m,
first-seen sim time in 0.1 s). A restarted detector that re-finds a person issues a new id at
(almost) the same place: consumers (planner, ground station) merge persons by position (within
`confirmation.radius_m`), not only by id.
"""
from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass

import cv2
import numpy as np

from services.common.frames import quat_to_rotmat
from services.common.messages import (CameraFrameMsg, ConfirmedPersonMsg, DetectionBatchMsg,
                                      DetectionMsg)
from services.detector.config import DetectorConfig
from services.detector.confirm import ConfirmedPerson, Confirmer, GroundDetection
from services.detector.detect import Detection, PersonDetector
from services.detector.geolocate import PoseErrors, box_point, geolocate
from services.detector.tiling import ground_range_m, person_width_px


class FrameRejected(ValueError):
    """A frame that cannot be used; `reason` is the counter it goes to."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass
class FrameInput:
    frame_id: int
    stamp: float
    image_bgr: np.ndarray
    k: np.ndarray
    cam_pos: np.ndarray
    r_wc: np.ndarray


def check_frame(msg: CameraFrameMsg) -> FrameInput:
    """Decode and validate a camera frame; raises FrameRejected(reason)."""
    q = np.asarray(msg.cam_q, float)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-6:
        raise FrameRejected("missing_pose", f"cam_q {msg.cam_q!r} is not a rotation")
    pos = np.asarray(msg.cam_pos, float)
    if pos.shape != (3,) or not np.all(np.isfinite(pos)):
        raise FrameRejected("missing_pose", f"cam_pos {msg.cam_pos!r} is not a position")
    k = np.asarray(msg.K, float)
    if k.shape != (9,) or not np.all(np.isfinite(k)):
        raise FrameRejected("bad_intrinsics", f"K {msg.K!r} is not 9 finite numbers")
    k = k.reshape(3, 3)
    if k[0, 0] <= 0 or k[1, 1] <= 0 or abs(k[2, 2] - 1.0) > 1e-6 or np.any(k[2, :2] != 0):
        raise FrameRejected("bad_intrinsics", f"K {msg.K!r} is not a pinhole matrix")
    if not (16 <= msg.width <= 8192 and 16 <= msg.height <= 8192):
        raise FrameRejected("wrong_size", f"declared size {msg.width} x {msg.height}")
    if not msg.jpeg:
        raise FrameRejected("corrupt_jpeg", "empty image")
    img = cv2.imdecode(np.frombuffer(msg.jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise FrameRejected("corrupt_jpeg", f"{len(msg.jpeg)} bytes do not decode as JPEG")
    if img.shape[:2] != (msg.height, msg.width):
        raise FrameRejected("wrong_size", f"image is {img.shape[1]} x {img.shape[0]}, declared "
                                          f"{msg.width} x {msg.height}")
    r = quat_to_rotmat(q / np.linalg.norm(q))
    return FrameInput(msg.frame_id, float(msg.stamp), img, k, pos, r)


def expected_person_px(fi: FrameInput, person_width_m: float) -> float | None:
    """Body width in px at the frame centre; None when the optical axis misses the ground."""
    axis = fi.r_wc[:, 2]
    if axis[2] >= -0.05 or fi.cam_pos[2] <= 0:
        return None
    off_nadir = math.acos(min(1.0, -axis[2]))
    return person_width_px(float(fi.k[0, 0]), ground_range_m(float(fi.cam_pos[2]), off_nadir),
                           person_width_m)


def crop_jpeg(image_bgr: np.ndarray, box_xyxy, margin: float, max_px: int, quality: int) -> bytes:
    h, w = image_bgr.shape[:2]
    x0, y0, x1, y1 = box_xyxy
    bw, bh = max(x1 - x0, 8.0), max(y1 - y0, 8.0)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half = max(bw, bh) * (1 + margin) / 2
    u0, v0 = max(0, int(cx - half)), max(0, int(cy - half))
    u1, v1 = min(w, int(math.ceil(cx + half))), min(h, int(math.ceil(cy + half)))
    crop = image_bgr[v0:v1, u0:u1]
    if crop.size == 0:
        return b""
    s = max_px / max(crop.shape[:2])
    if s < 1:
        crop = cv2.resize(crop, (max(1, round(crop.shape[1] * s)), max(1, round(crop.shape[0] * s))),
                          interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", crop, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    return buf.tobytes() if ok else b""


def enu_to_latlon(pos, home: tuple[float, float, float] | None) -> tuple[float, float]:
    if home is None:
        return math.nan, math.nan
    import pymap3d
    lat, lon, _ = pymap3d.enu2geodetic(float(pos[0]), float(pos[1]), 0.0, *home)
    return float(lat), float(lon)


class FramePipeline:
    """Stateful: holds the Confirmer and the stable person ids (see module docstring)."""

    def __init__(self, detector: PersonDetector, cfg: DetectorConfig, vehicle: str = "v0"):
        self.detector = detector
        self.cfg = cfg
        self.vehicle = vehicle
        self.errors = PoseErrors.from_config(cfg.geolocation)
        self.confirmer = Confirmer(cfg.confirmation)
        self.person_ids: dict[str, str] = {}      # confirmer id -> stable id
        self.persons: dict[str, ConfirmedPersonMsg] = {}  # stable id -> last message
        self.rejected: Counter = Counter()
        self.processed = 0
        self.skipped_low = 0
        self.detections_total = 0
        self.last_ms = 0.0
        self._new: list[ConfirmedPersonMsg] = []

    def stable_id(self, p: ConfirmedPerson) -> str:
        if p.person_id not in self.person_ids:
            self.person_ids[p.person_id] = (f"{self.vehicle}-E{p.pos[0]:.0f}N{p.pos[1]:.0f}"
                                            f"-T{p.first_seen:.1f}")
        return self.person_ids[p.person_id]

    def process(self, msg: CameraFrameMsg, home=None, velocity=(0.0, 0.0, 0.0),
                ang_vel_world=(0.0, 0.0, 0.0)
                ) -> tuple[DetectionBatchMsg | None, list[ConfirmedPersonMsg]]:
        """(detections of the frame, persons confirmed or updated by it). A rejected frame is
        counted in self.rejected and gives (None, [])."""
        t0 = time.perf_counter()
        try:
            fi = check_frame(msg)
        except FrameRejected as exc:
            self.rejected[exc.reason] += 1
            return None, []
        ppx = expected_person_px(fi, self.cfg.person_width_m)
        if fi.cam_pos[2] < self.cfg.min_altitude_m or ppx is None:
            self.skipped_low += 1
            return None, []
        rgb = cv2.cvtColor(fi.image_bgr, cv2.COLOR_BGR2RGB)
        dets: list[Detection] = self.detector.detect(rgb, person_px=ppx)
        dets = [d for d in dets if d.score >= self.cfg.score_threshold]
        out: list[DetectionMsg] = []
        ground: list[GroundDetection] = []
        if dets:
            uv = np.array([box_point(d.box_xyxy_px, self.cfg.geolocation.box_point) for d in dets])
            fixes = geolocate(uv, fi.k, fi.r_wc, fi.cam_pos, self.errors, velocity=velocity,
                              ang_vel_world=ang_vel_world,
                              max_range_m=self.cfg.geolocation.max_range_m)
            for d, fix in zip(dets, fixes):
                if fix is None:
                    continue
                crop = crop_jpeg(fi.image_bgr, d.box_xyxy_px, self.cfg.crop_margin,
                                 self.cfg.crop_max_px, self.cfg.crop_jpeg_quality)
                cov = np.asarray(fix.cov_xy, float)
                out.append(DetectionMsg(stamp=fi.stamp, frame_id=fi.frame_id, label=d.label,
                                        score=float(d.score),
                                        box_xyxy_px=[float(v) for v in d.box_xyxy_px],
                                        world_pos=[float(v) for v in fix.pos],
                                        cov_xy=[float(v) for v in cov.ravel()], crop_jpeg=crop))
                if np.all(np.isfinite(cov)):
                    ground.append(GroundDetection(fi.frame_id, fi.stamp, np.asarray(fix.pos),
                                                  cov, float(d.score), crop,
                                                  cam_xy=(float(fi.cam_pos[0]),
                                                          float(fi.cam_pos[1]))))
        confirmed = self.confirmer.update(ground, now=fi.stamp)
        persons = [self._person_msg(p, home) for p in confirmed]
        self.processed += 1
        self.detections_total += len(out)
        self.last_ms = (time.perf_counter() - t0) * 1e3
        batch = DetectionBatchMsg(stamp=fi.stamp, frame_id=fi.frame_id, detections=out,
                                  latency_s=self.last_ms / 1e3)
        return batch, persons

    def _person_msg(self, p: ConfirmedPerson, home) -> ConfirmedPersonMsg:
        pid = self.stable_id(p)
        lat, lon = enu_to_latlon(p.pos, home)
        m = ConfirmedPersonMsg(stamp=p.last_seen, person_id=pid,
                               world_pos=[float(v) for v in p.pos],
                               cov_xy=[float(v) for v in np.asarray(p.cov_xy).ravel()],
                               lat=lat, lon=lon, n_detections=p.n_detections,
                               n_frames=p.n_frames, score=float(p.score),
                               first_seen=float(p.first_seen),
                               crop_jpeg=p.best_crop if isinstance(p.best_crop, bytes) else b"",
                               verified=float(p.score) >= self.cfg.confirmation.verify_score)
        if pid not in self.persons:
            self._new.append(m)
        self.persons[pid] = m
        return m

    def take_new(self) -> list[ConfirmedPersonMsg]:
        """Persons confirmed for the first time since the last call."""
        new, self._new = self._new, []
        return new

    def all_persons(self, home=None) -> list[ConfirmedPersonMsg]:
        """Every confirmed person, lat/lon filled once home is
        known."""
        out = []
        for m in self.persons.values():
            if home is not None and not math.isfinite(m.lat):
                m.lat, m.lon = enu_to_latlon(m.world_pos, home)
            out.append(m)
        return out

    def info(self) -> dict:
        return {"frames_processed": self.processed, "frames_rejected": dict(self.rejected),
                "frames_below_min_altitude": self.skipped_low,
                "detections": self.detections_total, "confirmed_persons": len(self.persons),
                "last_frame_ms": round(self.last_ms, 1),
                # the detector process's CPU seconds so far (all threads): what a mission costs
                "cpu_s": round(time.process_time(), 1)}
