"""Camera geometry and rendering: projection, homography, boxes, attitude, determinism, JPEG."""
import math

import cv2
import numpy as np
import pytest

from services.common.frames import euler_to_quat, quat_to_rotmat
from services.shared.camera import CameraRenderer, encode_jpeg, level_pose
from services.shared.camera_geometry import (camera_to_world, ground_homography, intrinsics,
                                             mount_rotation, pixel_rays, project_points)
from services.shared.camera_config import CameraConfig, WorldConfig
from services.shared.world import generate_world

CLEAN = dict(noise_read_dn=0.0, noise_shot_gain=0.0, vibration_rate_rms_rad_s=0.0,
             optics_blur_sigma_px=0.0)


def small_world(**kw) -> WorldConfig:
    base = dict(size_m=(50.0, 40.0), origin_m=(-25.0, -20.0), scatter_area_m=(-15.0, -10.0, 15.0, 10.0),
                n_persons=0, n_distractors=0, trees_per_ha=0.0, seed=3)
    base.update(kw)
    return WorldConfig(**base)


@pytest.fixture(scope="module")
def plain_world():
    return generate_world(small_world(shadow_strength=0.0, bushes_per_ha=0.0, rocks_per_ha=0.0))


def test_intrinsics_match_pi_camera_v2():
    cfg = CameraConfig()
    k = intrinsics(cfg)
    assert k[0, 0] == pytest.approx(640 / math.tan(math.radians(31.1)))
    assert k[0, 0] == pytest.approx(1061.0, abs=0.5)
    assert k[1, 1] == k[0, 0]
    assert (k[0, 2], k[1, 2]) == (639.5, 359.5)
    assert cfg.vfov_deg == pytest.approx(37.5, abs=0.1)
    with pytest.raises(ValueError, match="sensor_vfov_deg"):
        CameraConfig(width_px=720, height_px=1280)  # portrait would need more than the sensor


def test_mount_rotation_axes():
    for pitch in (0.0, 30.0, 90.0):
        r = mount_rotation(pitch)
        assert np.allclose(r @ r.T, np.eye(3)) and np.linalg.det(r) == pytest.approx(1.0)
    fwd = mount_rotation(0.0)
    assert np.allclose(fwd[:, 2], [1, 0, 0])  # optical axis = body forward
    assert np.allclose(fwd[:, 0], [0, -1, 0])  # image right = body right
    nadir = mount_rotation(90.0)
    assert np.allclose(nadir[:, 2], [0, 0, -1])  # optical axis = body down
    assert np.allclose(-nadir[:, 1], [1, 0, 0])  # image up = body forward
    r45 = mount_rotation(45.0)
    assert np.allclose(r45[:, 2], [math.sqrt(0.5), 0, -math.sqrt(0.5)])


def test_known_ground_point_projects_to_right_pixel():
    cfg = CameraConfig()
    k = intrinsics(cfg)
    # Level, facing east (yaw 0): image up = east, image right = south.
    r, t = camera_to_world(euler_to_quat(0, 0, 0), [10.0, 20.0, 15.0], cfg)
    assert np.allclose(t, [10.0, 20.0, 14.95])
    f, cx, cy = k[0, 0], k[0, 2], k[1, 2]
    pts = np.array([[10, 20, 0], [11, 20, 0], [10, 19, 0], [12, 23, 0]], float)
    uv, z = project_points(pts, r, t, k)
    assert np.allclose(z, 14.95)
    expect = [(cx, cy), (cx, cy - f / 14.95), (cx + f / 14.95, cy), (cx - 3 * f / 14.95, cy - 2 * f / 14.95)]
    assert np.allclose(uv, expect, atol=1e-9)


def test_homography_equals_direct_projection_for_any_pose():
    cfg = CameraConfig(mount_pitch_deg=70.0, mount_offset_m=(0.1, -0.02, -0.05))
    k = intrinsics(cfg)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = euler_to_quat(*rng.uniform(-0.3, 0.3, 2), rng.uniform(-np.pi, np.pi))
        r, t = camera_to_world(q, [*rng.uniform(-50, 50, 2), rng.uniform(5, 40)], cfg)
        for plane in (0.0, 1.4):
            hmat = ground_homography(r, t, k, plane)
            # ground points that the camera sees: cast rays through random pixels
            d = pixel_rays(rng.uniform(0, 1280, 30), rng.uniform(0, 720, 30), r, k)
            d = d[d[:, 2] < -0.05]
            s = (plane - t[2]) / d[:, 2]
            pw = t + d * s[:, None]
            uv, z = project_points(pw, r, t, k)
            hp = np.c_[pw[:, :2], np.ones(len(pw))] @ hmat.T
            assert np.all(z > 0)
            assert np.allclose(hp[:, :2] / hp[:, 2:], uv, atol=1e-6)


def test_camera_to_world_follows_attitude():
    cfg = CameraConfig()
    q = euler_to_quat(0.1, -0.2, 1.0)
    r, t = camera_to_world(q, [1, 2, 3], cfg)
    rb = quat_to_rotmat(q)
    assert np.allclose(r, rb @ mount_rotation(90.0))
    assert np.allclose(t, np.array([1, 2, 3]) + rb @ np.array([0, 0, -0.05]))
    with pytest.raises(ValueError, match="position"):
        camera_to_world(q, [np.nan, 0, 0], cfg)
    with pytest.raises(ValueError, match="quaternion"):
        camera_to_world([1, 0, 0], [0, 0, 0], cfg)


def test_person_appears_at_predicted_box(plain_world):
    """Render with and without a person; the changed pixels must fill the predicted box."""
    world = plain_world
    cam = CameraConfig(**CLEAN)
    renderer = CameraRenderer(cam, world)
    cases = [((0.0, 0.0), "standing", 0.7, (0.0, 0.0)),     # at nadir
             ((-4.0, 6.0), "standing", -0.3, (0.0, 0.0)),   # image corner: parallax of layers
             ((3.0, -2.0), "lying", 2.0, (0.05, -0.04)),     # rolled and pitched vehicle
             ((-2.0, -3.0), "sitting", 1.0, (0.0, 0.0))]
    for (px, py), pose_name, heading, (roll, pitch) in cases:
        world.clear_objects()
        pos, q = level_pose(0.0, 0.0, 15.0, yaw=0.4, roll=roll, pitch=pitch)
        empty = renderer.render(pos, q).image
        person = world.add_person(px, py, pose_name, heading)
        frame = renderer.render(pos, q)
        assert [b.person_id for b in frame.boxes] == [person.id]
        box = frame.boxes[0].box_xyxy_px
        diff = np.abs(frame.image.astype(int) - empty.astype(int)).max(axis=2) > 12
        ys, xs = np.nonzero(diff)
        seen = (xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5)
        ix = max(0, min(box[2], seen[2]) - max(box[0], seen[0]))
        iy = max(0, min(box[3], seen[3]) - max(box[1], seen[1]))
        inter = ix * iy
        union = (box[2] - box[0]) * (box[3] - box[1]) + (seen[2] - seen[0]) * (seen[3] - seen[1]) - inter
        assert inter / union > 0.8, (pose_name, box, seen)
        # true size: a person is ~0.3-0.6 m across at 15 m -> 20-45 px at 1.41 cm/px
        wpx, hpx = box[2] - box[0], box[3] - box[1]
        assert 15 < min(wpx, hpx) and max(wpx, hpx) < (140 if pose_name == "lying" else 80)
    world.clear_objects()


def test_person_outside_view_has_no_box(plain_world):
    world = plain_world
    world.clear_objects()
    world.add_person(14.0, 9.0, "lying", 0.0)
    frame = CameraRenderer(CameraConfig(**CLEAN), world).render(*level_pose(-10, -5, 15.0))
    assert frame.boxes == []
    world.clear_objects()


def test_roll_shifts_the_image(plain_world):
    """Rolling right-wing-down by phi swings the belly, and a nadir camera, to the left: the scene
    moves RIGHT by about f tan(phi) px (a pure rotation; the 5 cm mount offset adds < 1 px)."""
    cam = CameraConfig(**CLEAN)
    renderer = CameraRenderer(cam, plain_world)
    f = intrinsics(cam)[0, 0]
    level = renderer.render(*level_pose(0, 0, 15.0)).image
    phi = math.radians(2.0)
    rolled = renderer.render(*level_pose(0, 0, 15.0, roll=phi)).image
    pitched = renderer.render(*level_pose(0, 0, 15.0, pitch=phi)).image
    g = lambda im: cv2.cvtColor(im, cv2.COLOR_BGR2GRAY).astype(np.float64)
    (du, dv), _ = cv2.phaseCorrelate(g(level), g(rolled))
    assert du == pytest.approx(f * math.tan(phi), abs=2.0) and abs(dv) < 2.0
    # Pitch: compare with the projection of the ground point that was at nadir.
    (du_p, dv_p), _ = cv2.phaseCorrelate(g(level), g(pitched))
    r0, t0 = camera_to_world(level_pose(0, 0, 15.0)[1], [0, 0, 15.0], cam)
    r1, t1 = camera_to_world(level_pose(0, 0, 15.0, pitch=phi)[1], [0, 0, 15.0], cam)
    k = intrinsics(cam)
    nadir_pt = np.array([[t0[0], t0[1], 0.0]])
    expect = project_points(nadir_pt, r1, t1, k)[0][0] - project_points(nadir_pt, r0, t0, k)[0][0]
    assert abs(expect[1]) == pytest.approx(f * math.tan(phi), rel=0.05)
    assert (du_p, dv_p) == pytest.approx(tuple(expect), abs=2.0)


def test_same_seed_same_frame_and_noise_differs_by_seed():
    cfg = small_world(n_persons=3, n_distractors=3, trees_per_ha=30.0, min_object_spacing_m=2.0)
    a, b = generate_world(cfg), generate_world(cfg)
    assert np.array_equal(a.ground, b.ground) and a.ground_truth() == b.ground_truth()
    pos, q = level_pose(1.0, 2.0, 15.0, yaw=0.2, roll=0.02)
    fa = CameraRenderer(CameraConfig(), a, seed=5).render(pos, q, body_rates=(0.2, 0.1, 0.0))
    fb = CameraRenderer(CameraConfig(), b, seed=5).render(pos, q, body_rates=(0.2, 0.1, 0.0))
    assert np.array_equal(fa.image, fb.image)
    fc = CameraRenderer(CameraConfig(), b, seed=6).render(pos, q, body_rates=(0.2, 0.1, 0.0))
    assert not np.array_equal(fa.image, fc.image)
    other = generate_world(cfg.model_copy(update={"seed": cfg.seed + 1}))
    assert not np.array_equal(a.ground, other.ground)


def test_jpeg_round_trip_is_sane():
    world = generate_world(small_world(n_persons=2, n_distractors=2, trees_per_ha=20.0,
                                       min_object_spacing_m=2.0))
    frame = CameraRenderer(CameraConfig(), world).render(*level_pose(0, 0, 15.0))
    assert frame.image.shape == (720, 1280, 3) and frame.image.dtype == np.uint8
    data = encode_jpeg(frame.image, 90)
    assert 30_000 < len(data) < 700_000
    back = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert back.shape == frame.image.shape
    mse = np.mean((back.astype(float) - frame.image.astype(float)) ** 2)
    assert 10 * math.log10(255 ** 2 / mse) > 30.0
    with pytest.raises(ValueError, match="uint8"):
        encode_jpeg(frame.image.astype(np.float32))


def test_forward_camera_sees_sky_above_horizon(plain_world):
    cam = CameraConfig(mount_pitch_deg=0.0, **CLEAN)
    img = CameraRenderer(cam, plain_world).render(*level_pose(0, 0, 10.0)).image
    assert np.all(img[:300] == cam.sky_bgr)  # above the horizon row (359.5)
    assert not np.any(np.all(img[420:] == cam.sky_bgr, axis=2))


def test_motion_blur_grows_with_rate(plain_world):
    cam = CameraConfig(**CLEAN)
    renderer = CameraRenderer(cam, plain_world)
    pos, q = level_pose(0, 0, 15.0)
    still = renderer.render(pos, q)
    moving = renderer.render(pos, q, body_rates=(1.0, 0.0, 0.0))
    assert still.blur_px == 0.0
    assert moving.blur_px == pytest.approx(cam.exposure_s * intrinsics(cam)[0, 0] * 1.0, rel=1e-6)
    sharp = lambda im: cv2.Laplacian(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), cv2.CV_64F).var()
    assert sharp(moving.image) < 0.8 * sharp(still.image)


def test_bad_render_inputs_are_rejected(plain_world):
    renderer = CameraRenderer(CameraConfig(), plain_world)
    with pytest.raises(ValueError, match="above the ground"):
        renderer.render([0, 0, -1.0], [1, 0, 0, 0])
    with pytest.raises(ValueError, match="body_rates"):
        renderer.render([0, 0, 15.0], [1, 0, 0, 0], body_rates=(np.inf, 0, 0))


def test_body_camera_keeps_its_rate_and_publishes_metadata(plain_world):
    from services.shared.camera import BodyCamera
    cam = BodyCamera(CameraConfig(rate_hz=10.0), plain_world)
    pos, q = level_pose(0, 0, 15.0)
    times = [i * 0.01 for i in range(100)]  # a 100 Hz sim loop for 1 s
    frames = [cam.capture(t, pos, q) for t in times if cam.due(t)]
    assert [round(f.sim_time, 2) for f in frames] == [round(0.1 * i, 2) for i in range(10)]
    assert cam.due(1.0) and not cam.due(0.95)
    late = cam.capture(1.35, pos, q)  # a stalled loop: slots 1.0..1.3 are skipped, not queued
    assert late.index == 10 and not cam.due(1.39) and cam.due(1.4)
    meta = late.metadata()
    assert meta["sim_time"] == 1.35 and meta["width_px"] == 1280 and meta["distortion"] is None
    assert np.allclose(meta["k"], intrinsics(CameraConfig()))
    img = cv2.imdecode(np.frombuffer(late.jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (720, 1280, 3)
