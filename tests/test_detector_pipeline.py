"""The detector service's frame pipeline without the bus: frame checks, geolocation against the
sim's ground truth (perfect and noisy pose), confirmation across frames, stable person ids."""
import math

import numpy as np
import pytest

from services.common.frames import quat_multiply, rotmat_to_quat, euler_to_quat
from services.detector.config import DetectorConfig
from services.detector.detect import PersonDetector
from services.detector.geolocate import PoseErrors, box_point, geolocate
from services.detector.pipeline import FramePipeline, FrameRejected, check_frame
from services.detector.synth import LabelledFrame, camera_message, footprint_area_m2
from services.detector.weights import load_detector
from services.shared.camera import CameraRenderer, level_pose
from services.shared.camera_config import CameraConfig, WorldConfig
from services.shared.world import generate_world

import cv2


def _world(seed=5, persons=((10.0, 10.0, "lying"), (14.0, 7.0, "sitting"), (6.0, 13.0, "standing"))):
    w = generate_world(WorldConfig(seed=seed, terrain="heath", origin_m=(-20, -20), size_m=(60, 60),
                                   scatter_area_m=(0, 0, 20, 20), n_persons=0, n_distractors=6,
                                   min_object_spacing_m=3.0, trees_per_ha=0))
    for i, (x, y, pose) in enumerate(persons):
        w.add_person(x, y, pose, heading_rad=0.7 * i, oid=100 + i)
    return w


def _frame(renderer, x, y, alt, yaw=0.3, roll=0.0, pitch=0.0, rates=(0.0, 0.0, 0.0)):
    pos, q = level_pose(x, y, alt, yaw=yaw, roll=roll, pitch=pitch)
    fr = renderer.render(pos, q, body_rates=rates)
    rgb = cv2.cvtColor(fr.image, cv2.COLOR_BGR2RGB)
    boxes = np.array([b.box_xyxy_px for b in fr.boxes], float).reshape(-1, 4)
    return LabelledFrame(rgb, float(fr.pose.t_world_cam[2]), fr.pose.k, fr, boxes,
                         np.zeros((0, 4)), footprint_area_m2(fr.pose.r_world_cam,
                                                             fr.pose.t_world_cam, fr.pose.k,
                                                             1280, 720))


@pytest.fixture(scope="module")
def finetuned():
    cfg = DetectorConfig()
    return PersonDetector(load_detector("finetuned", cfg.cache_dir, cfg.finetuned_path), cfg)


def test_check_frame_rejects_bad_frames():
    world = _world()
    lf = _frame(CameraRenderer(CameraConfig(), world, seed=1), 10, 10, 15)
    good = camera_message(lf, 1, 0.5)
    fi = check_frame(good)
    assert fi.image_bgr.shape == (720, 1280, 3) and fi.frame_id == 1
    np.testing.assert_allclose(fi.r_wc, lf.frame.pose.r_world_cam, atol=1e-9)

    def rejected(**change):
        m = camera_message(lf, 1, 0.5)
        for k, v in change.items():
            setattr(m, k, v)
        with pytest.raises(FrameRejected) as e:
            check_frame(m)
        return e.value.reason

    assert rejected(jpeg=good.jpeg[: len(good.jpeg) // 3]) in ("corrupt_jpeg", "wrong_size")
    assert rejected(jpeg=b"\x00garbage" * 10) == "corrupt_jpeg"
    assert rejected(jpeg=b"") == "corrupt_jpeg"
    assert rejected(cam_q=[0.0, 0.0, 0.0, 0.0]) == "missing_pose"
    assert rejected(cam_pos=[float("nan"), 0.0, 15.0]) == "missing_pose"
    assert rejected(width=640) == "wrong_size"
    assert rejected(K=[0.0] * 9) == "bad_intrinsics"


def test_geolocation_error_against_ground_truth():
    """Box centres of the rendered ground-truth boxes, geolocated with the capture pose: < 1 m
    at 15 m with the perfect pose; with pose errors drawn from the configured (GNSS/AHRS-like)
    noise about 1.5-2 m rms, and the predicted covariance matches the actual scatter."""
    cfg = DetectorConfig()
    world = _world()
    truth = {p.id: np.array([p.x, p.y]) for p in world.persons}
    cam = CameraConfig(vibration_rate_rms_rad_s=0.3)
    renderer = CameraRenderer(cam, world, seed=2)
    rng = np.random.default_rng(0)
    errors = PoseErrors.from_config(cfg.geolocation)
    perfect, noisy, maha = [], [], []
    for i in range(30):
        lf = _frame(renderer, rng.uniform(6, 14), rng.uniform(6, 14), 15.0,
                    yaw=rng.uniform(-3, 3), roll=rng.normal(0, 0.04), pitch=rng.normal(0, 0.04))
        pose = lf.frame.pose
        for b in lf.frame.boxes:
            if b.visible_fraction < 0.99:
                continue
            uv = np.array([box_point(b.box_xyxy_px, "centre")])
            fix, = geolocate(uv, pose.k, pose.r_world_cam, pose.t_world_cam, errors)
            perfect.append(np.linalg.norm(fix.pos[:2] - truth[b.person_id]))
            # the same pixel with a pose carrying the configured errors
            dp = rng.normal(0, errors.pos_sigma_m)
            dq = euler_to_quat(*rng.normal(0, errors.att_sigma_rad))
            q_noisy = quat_multiply(dq, rotmat_to_quat(pose.r_world_cam))
            from services.common.frames import quat_to_rotmat
            fix_n, = geolocate(uv + rng.normal(0, errors.pixel_sigma_px, 2), pose.k,
                               quat_to_rotmat(q_noisy), pose.t_world_cam + dp, errors)
            e = fix_n.pos[:2] - truth[b.person_id]
            noisy.append(np.linalg.norm(e))
            maha.append(float(e @ np.linalg.solve(fix_n.cov_xy, e)))
    assert len(perfect) >= 30
    assert max(perfect) < 1.0, f"perfect-pose error up to {max(perfect):.2f} m"
    rms = math.sqrt(np.mean(np.square(noisy)))
    assert 1.0 < rms < 2.5, f"noisy-pose rms error {rms:.2f} m"
    # chi-square with 2 dof has mean 2: the predicted covariance is neither far too small nor
    # too large (the box-centre parallax adds a little)
    assert 1.0 < np.mean(maha) < 4.0, np.mean(maha)


def test_pipeline_confirms_persons_and_not_single_frame_alarms(finetuned):
    cfg = DetectorConfig()
    world = _world()
    truth = np.array([[p.x, p.y] for p in world.persons])
    renderer = CameraRenderer(CameraConfig(), world, seed=3)
    pipe = FramePipeline(finetuned, cfg, "v0")
    # frames far away from each other, each seen once: whatever fires is never confirmed
    lone = FramePipeline(finetuned, cfg, "v0")
    for i, (x, y) in enumerate([(10, 10), (40, 40), (-10, 35), (35, -12)]):
        batch, persons = lone.process(camera_message(_frame(renderer, x, y, 15.0), i, 0.1 * i))
        assert batch is not None and persons == []
    assert lone.persons == {}
    # the same three persons over five frames of a pass at 15 m
    seen = {}
    for i in range(5):
        lf = _frame(renderer, 7.0 + 1.5 * i, 10.0, 15.0, yaw=0.0, roll=0.01 * i,
                    rates=(0.05, -0.03, 0.0))
        batch, persons = pipe.process(camera_message(lf, i, 0.1 * i), home=(47.0, 8.0, 400.0))
        assert batch.frame_id == i and batch.stamp == pytest.approx(0.1 * i)
        for d in batch.detections:
            assert d.crop_jpeg[:2] == b"\xff\xd8" and len(d.crop_jpeg) < 20000
        for p in persons:
            seen[p.person_id] = p
    assert len(seen) >= 2, f"confirmed {len(seen)} of 3 persons"
    for p in seen.values():
        err = np.min(np.linalg.norm(truth - np.array(p.world_pos[:2]), axis=1))
        assert err < 1.5, f"{p.person_id} {err:.2f} m from the nearest true person"
        assert p.n_frames >= 2 and p.n_detections >= 3
        assert math.isfinite(p.lat) and abs(p.lat - 47.0) < 0.01 and abs(p.lon - 8.0) < 0.01
        assert p.person_id.startswith("v0-E")
    # ids stay stable as the track refines, and all_persons() gives them for the republish
    assert {m.person_id for m in pipe.all_persons()} == set(seen)
    info = pipe.info()
    assert info["frames_processed"] == 5 and info["confirmed_persons"] == len(seen)


def test_pipeline_counts_rejections_and_skips_low_frames(finetuned):
    pipe = FramePipeline(finetuned, DetectorConfig(), "v0")
    world = _world()
    lf = _frame(CameraRenderer(CameraConfig(), world, seed=4), 10, 10, 15)
    bad = camera_message(lf, 1)
    bad.jpeg = b"not a jpeg"
    assert pipe.process(bad) == (None, [])
    nopose = camera_message(lf, 2)
    nopose.cam_q = [0.0, 0.0, 0.0, 0.0]
    assert pipe.process(nopose) == (None, [])
    low = camera_message(_frame(CameraRenderer(CameraConfig(), world, seed=4), 10, 10, 1.0), 3)
    assert pipe.process(low) == (None, [])
    assert pipe.rejected == {"corrupt_jpeg": 1, "missing_pose": 1}
    assert pipe.skipped_low == 1 and pipe.processed == 0
