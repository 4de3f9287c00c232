"""Geolocation: exact on synthetic pinhole projections of known ground points, and an
uncertainty that matches Monte Carlo of the same error model."""
import math

import numpy as np
import pytest

from services.common.frames import euler_to_quat
from services.detector.geolocate import PoseErrors, geolocate, ground_intersect
from services.shared.camera_geometry import camera_pose_from_body, mount_rotation

W, H = 1280, 720
FX = 640.0 / math.tan(math.radians(62.2) / 2)
K = np.array([[FX, 0, (W - 1) / 2], [0, FX, (H - 1) / 2], [0, 0, 1.0]])
PERFECT = PoseErrors((0, 0, 0), (0, 0, 0), 0.0, 0.0)


def project(p_world, r_wc, c):
    pc = (np.asarray(p_world) - c) @ r_wc  # R^T (P - c) per row
    uv = pc @ K.T
    return uv[:, :2] / uv[:, 2:3], pc[:, 2]


def test_nadir_mount_convention():
    r = mount_rotation(90.0)
    np.testing.assert_allclose(r[:, 2], [0, 0, -1], atol=1e-12)  # optical axis = body down
    np.testing.assert_allclose(-r[:, 1], [1, 0, 0], atol=1e-12)  # image up = body forward


@pytest.mark.parametrize("roll,pitch,yaw,mount", [(0, 0, 0, 90), (0.1, -0.15, 1.0, 90),
                                                  (-0.05, 0.2, -2.5, 60), (0.0, 0.0, 0.7, 45)])
def test_ground_points_recovered_at_15m_with_perfect_pose(roll, pitch, yaw, mount):
    rng = np.random.default_rng(1)
    q = euler_to_quat(roll, pitch, yaw)
    r_wc, c = camera_pose_from_body(q, np.array([5.0, -3.0, 15.0]), mount, (0.05, 0, -0.05))
    # ground points seen by the camera: cast rays through random pixels, keep the finite ones
    uv = np.column_stack([rng.uniform(0, W - 1, 200), rng.uniform(0, H - 1, 200)])
    truth, rng_m = ground_intersect(uv, K, r_wc, c)
    truth = truth[np.isfinite(rng_m) & (rng_m < 150)]
    assert len(truth) > 20
    uv_proj, depth = project(truth, r_wc, c)
    assert np.all(depth > 0)
    fixes = geolocate(uv_proj, K, r_wc, c, PERFECT, max_range_m=150)
    err = np.array([np.linalg.norm(f.pos - t) for f, t in zip(fixes, truth)])
    assert err.max() < 1.0 and err.max() < 1e-6
    assert all(np.allclose(f.cov_xy, 0, atol=1e-12) for f in fixes)


def test_rays_above_horizon_give_no_fix():
    r_wc, c = camera_pose_from_body(euler_to_quat(0, 0, 0), np.array([0, 0, 15.0]), 0.0)
    fixes = geolocate(np.array([[640.0, 100.0], [640.0, 700.0]]), K, r_wc, c, PERFECT)
    assert fixes[0] is None  # looking forward, upper image = sky
    assert fixes[1] is not None and fixes[1].range_m > 15


def test_uncertainty_matches_monte_carlo_and_scales_sanely():
    q = euler_to_quat(0.05, -0.03, 0.4)
    err = PoseErrors((1.0, 1.0, 0.5), (0.02, 0.02, 0.05), 0.05, 3.0)
    vel, omega = np.array([4.0, 1.0, 0.0]), np.array([0.0, 0.0, 0.3])
    r_wc, c = camera_pose_from_body(q, np.array([0.0, 0.0, 15.0]), 90.0)
    uv = np.array([[1000.0, 600.0]])
    fix, = geolocate(uv, K, r_wc, c, err, velocity=vel, ang_vel_world=omega, heading_rad=0.4)
    # Monte Carlo of the same error model
    rng = np.random.default_rng(0)
    n = 4000
    ch, sh = math.cos(0.4), math.sin(0.4)
    r_head = np.array([[ch, -sh, 0], [sh, ch, 0], [0, 0, 1]])
    dt = rng.normal(0, 0.05, n)
    dc = rng.normal(0, 1, (n, 3)) * [1.0, 1.0, 0.5] + dt[:, None] * vel
    dth = (rng.normal(0, 1, (n, 3)) * [0.02, 0.02, 0.05]) @ r_head.T + dt[:, None] * omega
    from services.detector.geolocate import _rotvec_matrix
    pts, _ = ground_intersect(uv + rng.normal(0, 3.0, (n, 2)), K,
                              _rotvec_matrix(dth) @ r_wc[None], c[None] + dc)
    mc = np.cov(pts[:, :2].T)
    assert np.trace(fix.cov_xy) == pytest.approx(np.trace(mc), rel=0.15)
    np.testing.assert_allclose(fix.cov_xy, mc, atol=0.15 * np.trace(mc))
    # higher = more uncertain; better attitude = less uncertain
    fix30, = geolocate(uv, K, *camera_pose_from_body(q, np.array([0, 0, 30.0]), 90.0), err)
    fix15, = geolocate(uv, K, r_wc, c, err)
    good_att = PoseErrors((1.0, 1.0, 0.5), (0.002, 0.002, 0.005), 0.05, 3.0)
    fix15g, = geolocate(uv, K, r_wc, c, good_att)
    assert np.trace(fix30.cov_xy) > np.trace(fix15.cov_xy) > np.trace(fix15g.cov_xy)
    # position error dominates at 15 m with a good attitude: ~1 m sigma per axis
    assert 0.8 < math.sqrt(fix15g.cov_xy[0, 0]) < 1.3


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="K"):
        geolocate([[1.0, 2.0]], np.eye(2), np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="pixels"):
        geolocate([[1.0, 2.0, 3.0]], K, np.eye(3), np.zeros(3))
