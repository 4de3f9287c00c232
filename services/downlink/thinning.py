"""What crosses the ground link, thinned (pure: no bus): a rate gate per key, and a camera frame
downscaled with its intrinsics for the ground station's mosaic."""
from __future__ import annotations

import math

import cv2
import numpy as np

from services.common.messages import CameraFrameMsg


class RateGate:
    """Lets one sample through per 1/hz seconds (wall): the first, then the first after each
    period has passed."""

    def __init__(self, hz: float):
        if not (hz > 0 and math.isfinite(hz)):
            raise ValueError(f"rate must be > 0 Hz, got {hz}")
        self.period = 1.0 / hz
        self.next_t = -math.inf

    def passes(self, now: float) -> bool:
        if now < self.next_t:
            return False
        # one period after this one, not after when it was due: a slow source is not
        # followed by a burst
        self.next_t = now + self.period
        return True


def thin_frame(msg: CameraFrameMsg, max_px: int, quality: int) -> CameraFrameMsg:
    """The frame at most `max_px` on its longest side, re-encoded at `quality`; K scaled so that
    pixels still project where they did (fx, fy, cx, cy times the scale). A frame that does not
    decode raises ValueError."""
    img = cv2.imdecode(np.frombuffer(msg.jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"frame {msg.frame_id}: JPEG does not decode")
    h, w = img.shape[:2]
    s = min(1.0, max_px / max(h, w))
    if s < 1.0:
        img = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))),
                         interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"frame {msg.frame_id}: could not encode")
    k = list(msg.K)
    if len(k) == 9:
        for i in (0, 2, 4, 5):   # fx, cx, fy, cy
            k[i] *= s
    return CameraFrameMsg(stamp=msg.stamp, frame_id=msg.frame_id, jpeg=buf.tobytes(),
                          width=img.shape[1], height=img.shape[0], K=k,
                          cam_pos=list(msg.cam_pos), cam_q=list(msg.cam_q))
