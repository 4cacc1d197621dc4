"""The prior and the covariances of ~/pose, without ROS: URDF rpy, the deviation gate, the
calibration file's base directory, restoring files, ICP from the prior judged by the one gate."""
import math

import numpy as np
import pytest
from ros_support import (
    T_TARGET_SOURCE,
    GroundTruthRegistrar,
    counting_confidence_model,
    make_T,
    small_clouds,
)
from scipy.spatial.transform import Rotation

from vrhcf_core.calibration import (
    ExtrinsicCalibrator,
    compose_covariance,
    fixed_axis_covariance,
    registration_covariance,
    save_calibration,
)
from vrhcf_core.config import AcceptanceConfig, RegistrationConfig
from vrhcf_ros.prior import (
    Prior,
    check_deviation,
    deviation,
    matrix_from_xyz_rpy,
    read_saved_calibration,
    refine_from_prior,
    resolve_calibration_path,
)


def test_matrix_from_xyz_rpy_is_a_urdf_origin():
    roll, pitch, yaw = 0.1, -0.2, 0.3
    T = matrix_from_xyz_rpy([1.0, 2.0, 3.0], [roll, pitch, yaw])
    c, s = math.cos, math.sin
    Rx = np.array([[1, 0, 0], [0, c(roll), -s(roll)], [0, s(roll), c(roll)]])
    Ry = np.array([[c(pitch), 0, s(pitch)], [0, 1, 0], [-s(pitch), 0, c(pitch)]])
    Rz = np.array([[c(yaw), -s(yaw), 0], [s(yaw), c(yaw), 0], [0, 0, 1]])
    assert np.allclose(T[:3, :3], Rz @ Ry @ Rx) and np.allclose(T[:3, 3], [1, 2, 3])
    with pytest.raises(ValueError, match='three numbers'):
        matrix_from_xyz_rpy([1.0], [0, 0, 0])


def test_deviation_gate():
    prior = Prior(T_TARGET_SOURCE, 'lidar', 'camera', 'initial_guess')
    near = T_TARGET_SOURCE @ make_T([0.0, 0.0, math.radians(2.0)], [0.05, 0.0, 0.0])
    far_rotation = T_TARGET_SOURCE @ make_T([0.0, 0.0, math.radians(20.0)], [0.0, 0.0, 0.0])
    far_translation = T_TARGET_SOURCE @ make_T([0.0, 0.0, 0.0], [0.0, 0.5, 0.0])
    angle, distance = deviation(T_TARGET_SOURCE, near)
    assert angle == pytest.approx(2.0) and distance == pytest.approx(0.05)
    gate = dict(max_deviation_deg=10.0, max_deviation_m=0.25)
    assert check_deviation(near, prior, **gate) == ''
    assert 'from the prior (initial_guess)' in check_deviation(far_rotation, prior, **gate)
    assert check_deviation(far_translation, prior, **gate)
    assert check_deviation(far_translation, prior, max_deviation_deg=10.0,
                           max_deviation_m=0.0) == ''  # 0 = off


def test_calibration_path_is_relative_to_ros_home(monkeypatch, tmp_path):
    monkeypatch.setenv('ROS_HOME', str(tmp_path / 'roshome'))
    monkeypatch.chdir(tmp_path)
    assert resolve_calibration_path('rig/cal.yaml') == tmp_path / 'roshome' / 'rig' / 'cal.yaml'
    assert resolve_calibration_path('/abs/cal.yaml') == tmp_path.anchor / \
        type(tmp_path)('abs/cal.yaml')
    monkeypatch.delenv('ROS_HOME')
    assert resolve_calibration_path('cal.yaml').parent.name == '.ros'


def estimate_of(T, count=5):
    calibrator = ExtrinsicCalibrator(min_samples=2)
    for _ in range(count):
        estimate = calibrator.add(T)
    return estimate


def test_saved_calibration_reads_back_both_statements(tmp_path):
    T_parent_child = make_T([0.1, 0.2, 0.3], [1.0, 0.0, 0.0])
    path, _ = save_calibration(tmp_path / 'c.yaml', estimate_of(T_TARGET_SOURCE),
                               parent_frame='lidar_link', child_frame='camera_link',
                               T_parent_child=T_parent_child,
                               measured_frames=('lidar', 'camera_optical'))
    saved = read_saved_calibration(path)
    assert (saved.parent_frame, saved.child_frame) == ('lidar_link', 'camera_link')
    assert (saved.target_frame, saved.source_frame) == ('lidar', 'camera_optical')
    assert np.allclose(saved.T_parent_child, T_parent_child)
    assert np.allclose(saved.T_target_source, T_TARGET_SOURCE)
    assert saved.converged and saved.prior().origin == 'calibration_file'
    # A file written before the two statements were separated: the matrix is the measurement.
    old, _ = save_calibration(tmp_path / 'old.yaml', estimate_of(T_TARGET_SOURCE),
                              parent_frame='lidar', child_frame='camera_optical')
    text = old.read_text().replace('measured: null\n', '')
    old.write_text(text)
    saved = read_saved_calibration(old)
    assert (saved.target_frame, saved.source_frame) == ('lidar', 'camera_optical')
    assert np.allclose(saved.T_target_source, T_TARGET_SOURCE)


def failing_double(rng):
    """A double whose global pose is wrong and unconfident, its correspondences right."""
    wrong = make_T([0.4, 0.0, 0.2], [0.5, -0.3, 0.0])
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE, confidence=0.1,
                                     noise=lambda: wrong, num_inliers=10)
    registrar.config = RegistrationConfig.preset('fast')
    registrar.acceptance = registrar.config.acceptance
    registrar.confidence_model = counting_confidence_model()
    source, target = small_clouds(rng, 3000)
    return registrar, source, target


def test_icp_from_the_prior_is_judged_by_the_one_gate(rng):
    registrar, source, target = failing_double(rng)
    failed = registrar.register(source, target)
    assert failed.reason == 'min_confidence'
    prior = T_TARGET_SOURCE @ make_T([0.0, 0.0, math.radians(0.5)], [0.01, -0.01, 0.0])
    refined = refine_from_prior(registrar, source, target, failed, prior)
    assert refined.converged and refined.reason == ''
    assert deviation(refined.transformation, T_TARGET_SOURCE)[1] < 0.005
    assert refined.num_inliers == 100 and refined.confidence > 0.9
    assert np.allclose(refined.transformation_before_refine, prior)
    # The same gate: demand more than the evidence holds and ICP is rejected too.
    registrar.acceptance = AcceptanceConfig(min_inliers=101)
    assert refine_from_prior(registrar, source, target, failed, prior).reason == 'min_inliers'
    # A prior far from the truth finds no support among the correspondences.
    registrar.acceptance = registrar.config.acceptance
    far = T_TARGET_SOURCE @ make_T([0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    assert not refine_from_prior(registrar, source, target, failed, far).converged
    # Without a confidence model (e.g. another registrar) there is nothing to judge with.
    registrar.confidence_model = None
    assert refine_from_prior(registrar, source, target, failed, prior) is None


def perturb(T, xi):
    """Fixed-axis perturbation: R' = exp(d) R, t' = t + e, xi = [e, d]."""
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = Rotation.from_rotvec(xi[3:]).as_matrix() @ out[:3, :3]
    out[:3, 3] += xi[:3]
    return out


def log_fixed(T, T_mean):
    """[e, d] of T around T_mean in the fixed-axis convention."""
    d = Rotation.from_matrix(T[:3, :3] @ T_mean[:3, :3].T).as_rotvec()
    return np.hstack([T[:3, 3] - T_mean[:3, 3], d])


def test_compose_covariance_matches_sampling(rng):
    T = T_TARGET_SOURCE
    A = make_T([0.0, 0.2, 0.1], [0.5, 0.0, 1.0])
    B = make_T([-1.2, 1.2, -1.2], [0.0, 0.1, 0.3])
    L = np.diag([0.01, 0.02, 0.005, 0.01, 0.005, 0.02])
    covariance = L @ L.T
    samples = rng.multivariate_normal(np.zeros(6), covariance, 20000)
    mean = A @ T @ B
    residuals = np.array([log_fixed(A @ perturb(T, xi) @ B, mean) for xi in samples])
    predicted = compose_covariance(covariance, A, T, B)
    error = np.linalg.norm(np.cov(residuals.T) - predicted) / np.linalg.norm(predicted)
    assert error < 0.03, error
    # Without the lever arm of the child chain the prediction is clearly off.
    lever_free = compose_covariance(covariance, A, T, np.eye(4))
    assert np.linalg.norm(lever_free - predicted) / np.linalg.norm(predicted) > 0.1


def test_fixed_axis_and_registration_covariances(rng):
    R = Rotation.from_rotvec([0.3, -0.5, 1.0]).as_matrix()
    body = np.diag([1e-4, 2e-4, 3e-4, 1e-3, 2e-3, 3e-3])
    fixed = fixed_axis_covariance(body, R)
    assert np.allclose(fixed[3:, 3:], R @ body[3:, 3:] @ R.T)
    assert np.allclose(fixed[:3, :3], body[:3, :3])
    points = rng.uniform(-3.0, 3.0, (200, 3))
    cov = registration_covariance(points, T_TARGET_SOURCE, 0.02)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    # More points, tighter; noisier residuals, looser.
    assert np.trace(registration_covariance(points[:50], T_TARGET_SOURCE, 0.02)) > np.trace(cov)
    assert np.trace(registration_covariance(points, T_TARGET_SOURCE, 0.04)) == pytest.approx(
        4 * np.trace(cov))
    assert np.all(np.isinf(np.diag(registration_covariance(points[:2], np.eye(4), 0.01))))
