"""Rigid transform helpers and the paper's registration metrics on hand-computed cases."""
import math

import numpy as np
import pytest

from vrhcf_core.eval.metrics import (
    feature_match_recall,
    inlier_ratio,
    pair_record,
    registration_errors,
    registration_success,
    rmse_from_information,
    rmse_under_gt,
    rotation_error_deg,
    summarize,
    translation_error_m,
)
from vrhcf_core.transforms import (
    apply_transform,
    inverse_transform,
    make_transform,
    random_rotation,
    random_transform,
    rotation_angle_deg,
)


def rot_z(angle_deg):
    a = math.radians(angle_deg)
    return np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0],
                     [0.0, 0.0, 1.0]])


def rot_x(angle_deg):
    a = math.radians(angle_deg)
    return np.array([[1.0, 0.0, 0.0], [0.0, math.cos(a), -math.sin(a)],
                     [0.0, math.sin(a), math.cos(a)]])


# --------------------------------------------------------------------------- transforms


def test_apply_transform_values_and_dtype():
    T = make_transform(rot_z(90.0), [1.0, 2.0, 3.0])
    points = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0]], dtype=np.float32)
    out = apply_transform(points, T)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, [[1.0, 3.0, 3.0], [0.0, 2.0, 4.0]], atol=1e-6)
    assert apply_transform(points.astype(np.float64), T).dtype == np.float64
    assert apply_transform(np.array([[1, 0, 0]]), T).dtype == np.float64
    assert apply_transform(np.zeros((0, 3)), T).shape == (0, 3)
    with pytest.raises(ValueError, match='points'):
        apply_transform(np.zeros((4, 2)), T)
    with pytest.raises(ValueError, match='T'):
        apply_transform(points, np.eye(3))


def test_inverse_and_make_transform(rng):
    T = random_transform(rng, max_angle_deg=180.0, max_translation_m=5.0)
    np.testing.assert_allclose(T @ inverse_transform(T), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(inverse_transform(T), np.linalg.inv(T), atol=1e-12)
    points = rng.normal(size=(20, 3))
    np.testing.assert_allclose(
        apply_transform(apply_transform(points, T), inverse_transform(T)), points, atol=1e-12)
    M = make_transform(T[:3, :3], T[:3, 3])
    np.testing.assert_array_equal(M, T)
    with pytest.raises(ValueError, match='t must'):
        make_transform(np.eye(3), [1.0, 2.0])


def test_random_rotation_respects_angle_limit(rng):
    angles = []
    for _ in range(300):
        R = random_rotation(rng, max_angle_deg=30.0)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        angles.append(rotation_angle_deg(R))
    angles = np.array(angles)
    assert angles.max() <= 30.0 + 1e-9
    # Angle uniform in [0, 30]: mean 15, and both halves populated.
    assert abs(angles.mean() - 15.0) < 1.5
    assert (angles < 5.0).any() and (angles > 25.0).any()
    np.testing.assert_allclose(random_rotation(rng, max_angle_deg=0.0), np.eye(3), atol=1e-12)


def test_random_rotation_180_is_haar_uniform(rng):
    rotations = np.stack([random_rotation(rng) for _ in range(4000)])
    angles = np.radians([rotation_angle_deg(R) for R in rotations])
    # Haar measure: angle density (1 - cos a) / pi on [0, pi], mean pi / 2 + 2 / pi.
    assert abs(angles.mean() - (math.pi / 2 + 2 / math.pi)) < 0.03
    # An angle-uniform sampler would have mean angle pi / 2 (0.64 rad lower); E[R] = 0 as well.
    np.testing.assert_allclose(rotations.mean(axis=0), np.zeros((3, 3)), atol=0.05)


def test_random_transform_translation_bound(rng):
    for _ in range(100):
        T = random_transform(rng, max_angle_deg=10.0, max_translation_m=0.5)
        assert np.linalg.norm(T[:3, 3]) <= 0.5 + 1e-12
        assert rotation_angle_deg(T[:3, :3]) <= 10.0 + 1e-9
        np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match='max_translation_m'):
        random_transform(rng, max_translation_m=-1.0)
    with pytest.raises(ValueError, match='max_angle_deg'):
        random_rotation(rng, max_angle_deg=float('nan'))


def test_rotation_angle_deg_hand_values():
    assert rotation_angle_deg(rot_z(90.0)) == pytest.approx(90.0, abs=1e-12)
    assert rotation_angle_deg(rot_x(-37.0)) == pytest.approx(37.0, abs=1e-12)
    assert rotation_angle_deg(np.diag([1.0, -1.0, -1.0])) == pytest.approx(180.0, abs=1e-12)
    assert rotation_angle_deg(np.eye(3)) == 0.0
    # Accurate near zero, where arccos of the trace alone would round to 0 or to ~1e-6 deg.
    assert rotation_angle_deg(rot_z(1e-7)) == pytest.approx(1e-7, rel=1e-6)


# --------------------------------------------------------------------------- metrics


def test_rotation_and_translation_errors_hand_values():
    assert rotation_error_deg(rot_z(90.0), np.eye(3)) == pytest.approx(90.0, abs=1e-9)
    assert rotation_error_deg(rot_z(30.0), rot_z(-15.0)) == pytest.approx(45.0, abs=1e-9)
    assert rotation_error_deg(rot_x(10.0) @ rot_z(20.0), rot_x(10.0) @ rot_z(20.0)) == 0.0
    # Clipped: a trace rounding just above 3 must not give NaN.
    assert rotation_error_deg(np.eye(3) * (1 + 1e-15), np.eye(3)) == 0.0
    assert translation_error_m([1.0, 2.0, 2.0], [0.0, 0.0, 0.0]) == pytest.approx(3.0)
    T_a = make_transform(rot_z(90.0), [3.0, 0.0, 0.0])
    T_b = make_transform(np.eye(3), [0.0, 4.0, 0.0])
    re_deg, te_m = registration_errors(T_a, T_b)
    assert re_deg == pytest.approx(90.0) and te_m == pytest.approx(5.0)
    assert rotation_error_deg(T_a, T_b) == pytest.approx(90.0)
    assert translation_error_m(T_a, T_b) == pytest.approx(5.0)


def test_registration_success_thresholds_at_boundary():
    T_gt = make_transform(rot_x(5.0), [1.0, -2.0, 0.5])
    assert registration_success(T_gt, T_gt)
    on_rotation = make_transform(rot_x(5.0) @ rot_z(14.9), T_gt[:3, 3])
    over_rotation = make_transform(rot_x(5.0) @ rot_z(15.1), T_gt[:3, 3])
    assert registration_success(on_rotation, T_gt)
    assert not registration_success(over_rotation, T_gt)
    # Inclusive thresholds (the authors count a failure as rre > 15 or rte > 0.3).
    re_exact = rotation_error_deg(over_rotation, T_gt)
    assert registration_success(over_rotation, T_gt, max_rotation_deg=re_exact)
    on_translation = make_transform(np.eye(3), [0.3, 0.0, 0.0])
    assert translation_error_m(on_translation, np.eye(4)) == 0.3
    assert registration_success(on_translation, np.eye(4))
    assert not registration_success(make_transform(np.eye(3), [0.3001, 0, 0]), np.eye(4))
    assert not registration_success(on_translation, np.eye(4), max_translation_m=0.2)


def test_inlier_ratio_hand_values():
    source = np.zeros((4, 3))
    target = np.array([[0.0, 0.0, 0.0], [0.0, 0.05, 0.0], [0.1, 0.0, 0.0], [0.0, 0.0, 0.2]])
    # 0.1 exactly is not below the 0.1 m threshold.
    assert inlier_ratio(source, target, np.eye(4)) == 0.5
    assert inlier_ratio(source, target, np.eye(4), threshold_m=0.15) == 0.75
    shift = make_transform(np.eye(3), [0.0, 0.0, 0.2])
    assert inlier_ratio(source, target, shift) == 0.25
    assert inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), np.eye(4)) == 0.0
    with pytest.raises(ValueError, match='same shape'):
        inlier_ratio(source, target[:3], np.eye(4))


def test_feature_match_recall_is_strict():
    assert feature_match_recall([0.01, 0.05, 0.06, 0.5]) == 0.5
    assert feature_match_recall([0.01, 0.05, 0.06, 0.5], tau=0.0) == 1.0
    assert feature_match_recall([]) == 0.0


def test_rmse_under_gt_hand_values():
    points = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T_gt = make_transform(rot_x(20.0), [0.5, 0.5, 0.5])
    shifted = T_gt.copy()
    shifted[:3, 3] += [0.0, 0.1, 0.0]
    assert rmse_under_gt(points, shifted, T_gt) == pytest.approx(0.1)
    # 90 degrees about z moves every unit-circle point by sqrt(2).
    rotated = T_gt @ make_transform(rot_z(90.0), [0.0, 0.0, 0.0])
    assert rmse_under_gt(points, rotated, T_gt) == pytest.approx(math.sqrt(2.0))
    assert rmse_under_gt(np.zeros((0, 3)), rotated, T_gt) == 0.0


def test_rmse_from_information_matches_point_rmse(rng):
    # Build the 3DMatch information matrix of a point set (sum of J^T J with J = [I, -2 [p]x])
    # and compare its closed form with the exact RMSE for a small error.
    points = rng.uniform(-1.5, 1.5, (500, 3))
    info = np.zeros((6, 6))
    for p in points:
        skew = np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])
        J = np.hstack([np.eye(3), -2.0 * skew])
        info += J.T @ J
    T_gt = random_transform(rng, max_translation_m=2.0)
    delta = random_transform(rng, max_angle_deg=1.0, max_translation_m=0.05)
    T_est = T_gt @ delta
    # info is built in the source frame, where T_gt^-1 T_est = delta acts.
    exact = rmse_under_gt(points, T_est, T_gt)
    assert exact == pytest.approx(rmse_under_gt(points, delta, np.eye(4)))
    assert rmse_from_information(T_est, T_gt, info) == pytest.approx(exact, rel=0.02)
    assert rmse_from_information(T_gt, T_gt, info) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match='information'):
        rmse_from_information(T_est, T_gt, np.eye(4))


def test_summarize_and_pair_record():
    T_gt = np.eye(4)
    good = make_transform(rot_z(2.0), [0.1, 0.0, 0.0])
    bad = make_transform(rot_z(40.0), [0.0, 0.0, 0.0])
    source = np.zeros((4, 3))
    target = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    rec_good = pair_record(good, T_gt, source_pts=source, target_pts=target)
    assert rec_good['success'] is True
    assert rec_good['re_deg'] == pytest.approx(2.0)
    assert rec_good['te_m'] == pytest.approx(0.1)
    assert rec_good['inlier_ratio'] == 0.5
    rec_bad = pair_record(bad, T_gt, source_pts=source[:1], target_pts=target[2:3])
    assert rec_bad['success'] is False and rec_bad['inlier_ratio'] == 0.0
    records = [rec_good, rec_bad, {'re_deg': 4.0, 'te_m': 0.2, 'inlier_ratio': 0.04}]
    summary = summarize(records)
    assert summary['num_pairs'] == 3 and summary['num_success'] == 2
    assert summary['registration_recall'] == pytest.approx(2 / 3)
    assert summary['re_deg_mean'] == pytest.approx(3.0)
    assert summary['re_deg_median'] == pytest.approx(3.0)
    assert summary['te_m_mean'] == pytest.approx(0.15)
    assert summary['inlier_ratio_mean'] == pytest.approx(0.54 / 3)
    assert summary['feature_match_recall'] == pytest.approx(1 / 3)
    empty = summarize([])
    assert empty['num_pairs'] == 0 and empty['registration_recall'] == 0.0
    assert math.isnan(empty['re_deg_mean']) and math.isnan(empty['feature_match_recall'])
