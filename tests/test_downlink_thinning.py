"""What the downlink sends the ground over a radio link (services/downlink/thinning.py): the
rate gate and the downscaled frame, whose intrinsics still project a ground point to the same
place in the smaller image."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.common.messages import CameraFrameMsg
from services.downlink.thinning import RateGate, thin_frame


def test_rate_gate_passes_one_sample_per_period_without_bursts():
    g = RateGate(5.0)
    times = np.arange(0.0, 2.0, 0.01)                 # a 100 Hz source for 2 s
    passed = [t for t in times if g.passes(float(t))]
    assert len(passed) == 10 and np.allclose(np.diff(passed), 0.2, atol=0.011)
    g = RateGate(1.0)
    assert g.passes(0.0) and not g.passes(0.5)
    assert g.passes(10.0) and not g.passes(10.5)      # after a silence: one, not a burst
    with pytest.raises(ValueError, match="rate"):
        RateGate(0.0)


def test_thin_frame_downscales_and_scales_the_intrinsics():
    img = np.zeros((720, 1280, 3), np.uint8)
    cv2.circle(img, (1000, 200), 12, (255, 255, 255), -1)   # a ground point's image
    ok, jpg = cv2.imencode(".jpg", img)
    k = [1100.0, 0.0, 640.0, 0.0, 1100.0, 360.0, 0.0, 0.0, 1.0]
    msg = CameraFrameMsg(stamp=3.5, frame_id=9, jpeg=jpg.tobytes(), width=1280, height=720,
                         K=k, cam_pos=[1.0, 2.0, 15.0], cam_q=[1.0, 0.0, 0.0, 0.0])
    out = thin_frame(msg, 480, 60)
    assert (out.width, out.height) == (480, 270) and out.stamp == 3.5 and out.frame_id == 9
    assert len(out.jpeg) < len(msg.jpeg) / 3 and out.cam_pos == msg.cam_pos
    small = cv2.imdecode(np.frombuffer(out.jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    ys, xs = np.nonzero(small > 128)
    # the same ray: (u - cx) / fx is unchanged by the scale
    s = 480 / 1280
    assert out.K[0] == pytest.approx(1100 * s) and out.K[2] == pytest.approx(640 * s)
    u = xs.mean()
    assert (u - out.K[2]) / out.K[0] == pytest.approx((1000 - 640) / 1100, abs=0.01)
    assert thin_frame(msg, 4096, 60).width == 1280        # never upscaled
    bad = CameraFrameMsg(frame_id=1, jpeg=b"\xff\xd8not a jpeg")
    with pytest.raises(ValueError, match="does not decode"):
        thin_frame(bad, 480, 60)
