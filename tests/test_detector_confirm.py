"""Confirmation: >= 3 detections within 3 m over >= 2 frames; single-frame alarms never."""
import numpy as np
import pytest

from services.detector.config import ConfirmationConfig
from services.detector.confirm import Confirmer, GroundDetection


def det(frame, x, y, score=0.8, t=None, sigma=1.0):
    return GroundDetection(frame, float(frame if t is None else t), np.array([x, y, 0.0]),
                           np.eye(2) * sigma ** 2, score, crop_ref=(frame, x, y))


def test_single_frame_false_alarms_are_not_confirmed():
    c = Confirmer()
    # a burst of strong detections, all in one frame, all at the same spot
    assert c.update([det(1, 10, 10, 0.99), det(1, 10.2, 10), det(1, 9.9, 10.1)]) == []
    # isolated alarms at different places in later frames
    for f, x in ((2, 50), (3, 90), (4, 130)):
        assert c.update([det(f, x, 0)]) == []
    assert c.confirmed() == []


def test_three_detections_over_two_frames_confirm():
    c = Confirmer()
    assert c.update([det(1, 20.0, 5.0, 0.6)]) == []
    assert c.update([det(2, 21.0, 5.5, 0.9)]) == []
    out = c.update([det(3, 20.5, 4.5, 0.7)])
    assert len(out) == 1
    p = out[0]
    assert p.n_detections == 3 and p.n_frames == 3
    assert np.linalg.norm(p.pos[:2] - [20.5, 5.0]) < 0.5
    assert p.score == 0.9 and p.best_crop == (2, 21.0, 5.5)
    assert p.cov_xy[0, 0] < 1.0  # three 1 m fixes: 1/3 m^2
    # two detections in one frame + one in another also counts (>= 2 frames)
    c2 = Confirmer()
    c2.update([det(1, 0, 0), det(1, 30, 0)])
    c2.update([det(2, 0.5, 0), det(2, 30.4, 0.2)])
    assert c2.update([det(3, 0.2, 0.3)])[0].n_frames == 3


def test_detections_farther_than_radius_do_not_confirm():
    c = Confirmer(ConfirmationConfig(radius_m=3.0))
    for f, x in ((1, 0.0), (2, 4.0), (3, 8.0)):
        assert c.update([det(f, x, 0)]) == []
    assert c.confirmed() == []


def test_two_people_close_together_stay_two():
    c = Confirmer()
    for f in (1, 2, 3):
        out = c.update([det(f, 0, 0), det(f, 2.5, 0)])
    assert len(out) == 2
    xs = sorted(p.pos[0] for p in out)
    assert xs[0] == pytest.approx(0, abs=0.1) and xs[1] == pytest.approx(2.5, abs=0.1)


def test_stale_unconfirmed_tracks_expire_and_bad_input():
    c = Confirmer(ConfirmationConfig(track_timeout_s=5.0))
    c.update([det(1, 0, 0, t=0.0)])
    c.update([det(2, 0.1, 0, t=1.0)])
    c.update([det(9, 100, 100, t=60.0)])  # much later, elsewhere: the first track is gone
    assert c.update([det(10, 0.0, 0.1, t=61.0)]) == []
    with pytest.raises(ValueError, match="one frame"):
        c.update([det(1, 0, 0), det(2, 0, 0)])
    with pytest.raises(ValueError, match="finite"):
        c.update([GroundDetection(3, 0.0, np.array([np.nan, 0, 0]), np.eye(2), 0.5)])


def test_weak_tracks_need_one_strong_detection_to_confirm():
    """Hysteresis: detections >= the detector threshold extend a track; it confirms only once
    one reaches min_peak_score (a textured patch of ground scoring 0.4-0.5 frame after frame
    is not a person)."""
    c = Confirmer(ConfirmationConfig(min_peak_score=0.6))
    for f in range(1, 6):
        assert c.update([det(f, 40.0 + 0.1 * f, 7.0, 0.45)]) == []
    out = c.update([det(6, 40.2, 7.1, 0.75)])
    assert len(out) == 1 and out[0].n_detections == 6 and out[0].score == 0.75
    # with the bar at 0 the weak track would have confirmed at its third detection
    c0 = Confirmer(ConfirmationConfig(min_peak_score=0.0))
    assert [len(c0.update([det(f, 40.0, 7.0, 0.45)])) for f in (1, 2, 3)] == [0, 0, 1]


def test_repeated_views_from_one_spot_do_not_confirm():
    """A hovering camera re-detecting one patch of ground: no baseline, no person; the same
    detections seen from a moving camera confirm."""
    cfg = ConfirmationConfig(min_baseline_m=2.0)
    c = Confirmer(cfg)
    for f in range(1, 8):
        d = det(f, 30.0, 30.0, 0.9)
        d.cam_xy = (30.0 + 0.2 * (f % 2), 28.0)   # hovering: 0.2 m of jitter
        assert c.update([d]) == []
    c2 = Confirmer(cfg)
    out = []
    for f in range(1, 4):
        d = det(f, 30.0, 30.0, 0.9)
        d.cam_xy = (30.0 + 2.5 * f, 28.0)         # a pass at 5 m/s, 2 frames/s
        out = c2.update([d])
    assert len(out) == 1


def test_two_passes_together_confirm_within_the_track_timeout():
    # the pipeline calls update() for every frame, detections or not: time passes between
    c = Confirmer(ConfirmationConfig(track_timeout_s=120.0, min_peak_score=0.55))
    assert c.update([det(1, 5.0, 5.0, 0.45, t=532.0)]) == []
    assert c.update([], now=580.0) == []
    assert c.update([det(2, 5.2, 4.9, 0.6, t=609.6)]) == []
    assert len(c.update([det(3, 4.8, 4.9, 0.6, t=610.6)])) == 1
    short = Confirmer(ConfirmationConfig(track_timeout_s=30.0, min_peak_score=0.55))
    short.update([det(1, 5.0, 5.0, 0.45, t=532.0)])
    short.update([], now=580.0)
    short.update([det(2, 5.2, 4.9, 0.6, t=609.6)])
    assert short.update([det(3, 4.8, 4.9, 0.6, t=610.6)]) == []
