"""Pose estimation: weighted SVD, RANSAC on correspondences, ICP refinement, inlier counting."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vrhcf_core.config import PoseConfig
from vrhcf_core.eval.metrics import registration_errors
from vrhcf_core.pose import pose_from_config, ransac_pose, refine_icp, weighted_svd
from vrhcf_core.scoring import inlier_mask
from vrhcf_core.transforms import apply_transform, make_transform, random_transform


def _clean_pairs(rng, count=50):
    T = random_transform(rng, max_angle_deg=180.0, max_translation_m=3.0)
    source = rng.uniform(-2.0, 2.0, (count, 3))
    return source, apply_transform(source, T), T


def test_svd_recovers_random_transform_exactly(rng):
    for _ in range(5):
        source, target, T = _clean_pairs(rng)
        T_est = weighted_svd(source, target)
        assert T_est.dtype == np.float64
        np.testing.assert_allclose(T_est, T, atol=1e-10)


def test_weighted_svd_ignores_zero_weight_outliers(rng):
    source, target, T = _clean_pairs(rng, count=30)
    outliers_source = rng.uniform(-2.0, 2.0, (20, 3))
    outliers_target = rng.uniform(-2.0, 2.0, (20, 3))
    all_source = np.vstack([source, outliers_source])
    all_target = np.vstack([target, outliers_target])
    weights = np.r_[rng.uniform(0.5, 2.0, 30), np.zeros(20)]
    np.testing.assert_allclose(weighted_svd(all_source, all_target, weights), T, atol=1e-10)
    # The same outliers with weight 1 do move the estimate, so the check above is meaningful.
    re_deg, te_m = registration_errors(weighted_svd(all_source, all_target), T)
    assert re_deg > 1.0 or te_m > 0.05


def test_weighted_svd_uses_weights(rng):
    # Duplicating a correspondence equals doubling its weight.
    source = rng.uniform(-1.0, 1.0, (10, 3))
    target = source + rng.normal(0.0, 0.1, (10, 3))
    weights = np.ones(10)
    weights[0] = 2.0
    duplicated = weighted_svd(np.vstack([source, source[:1]]), np.vstack([target, target[:1]]))
    np.testing.assert_allclose(weighted_svd(source, target, weights), duplicated, atol=1e-10)


def test_reflection_is_corrected(rng):
    # A mirrored target is fit best by a reflection; Kabsch must return a proper rotation.
    source = rng.uniform(-1.0, 1.0, (40, 3))
    target = source * np.array([1.0, 1.0, -1.0])
    T = weighted_svd(source, target)
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-10)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-10)
    # It is the best proper rotation: scipy's align_vectors solves the same problem.
    source_c = source - source.mean(axis=0)
    target_c = target - target.mean(axis=0)
    R_ref, _ = Rotation.align_vectors(target_c, source_c)
    cost = np.sum((source_c @ R.T - target_c) ** 2)
    cost_ref = np.sum((source_c @ R_ref.as_matrix().T - target_c) ** 2)
    assert cost == pytest.approx(cost_ref, rel=1e-9)


def test_batched_svd_corrects_reflections_like_the_numpy_twin(rng):
    """`weighted_svd_batched` (the solver of every filter) on mirrored targets: each batch
    entry is the numpy twin's proper rotation, never the reflection the SVD prefers."""
    import torch

    from vrhcf_core.pose import weighted_svd_batched

    batch = 4
    source = rng.uniform(-1.0, 1.0, (batch, 40, 3))
    mirror = np.diag([1.0, 1.0, -1.0])
    motion = [random_transform(rng, max_angle_deg=180.0, max_translation_m=1.0)
              for _ in range(batch)]
    target = np.stack([apply_transform(source[b] @ mirror, motion[b]) for b in range(batch)])
    weights = rng.uniform(0.2, 1.0, (batch, 40))
    T = weighted_svd_batched(torch.from_numpy(source), torch.from_numpy(target),
                             torch.from_numpy(weights)).numpy()
    assert T.shape == (batch, 4, 4) and T.dtype == np.float64
    for b in range(batch):
        R = T[b, :3, :3]
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        np.testing.assert_allclose(T[b], weighted_svd(source[b], target[b], weights[b]),
                                   atol=1e-9)


def test_weighted_svd_rejects_bad_input(rng):
    source = rng.uniform(size=(5, 3))
    with pytest.raises(ValueError, match='at least 3'):
        weighted_svd(source[:2], source[:2])
    with pytest.raises(ValueError, match='all be zero'):
        weighted_svd(source, source, np.zeros(5))
    with pytest.raises(ValueError, match='>= 0'):
        weighted_svd(source, source, -np.ones(5))
    with pytest.raises(ValueError, match='shape'):
        weighted_svd(source, source[:4])
    with pytest.raises(ValueError, match='weights must have shape'):
        weighted_svd(source, source, np.ones(4))


def test_inlier_mask_hand_values():
    source = np.zeros((4, 3))
    target = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.3, 0.0]])
    mask = inlier_mask(source, target, np.eye(4), threshold_m=0.1)
    assert mask.dtype == bool
    assert mask.tolist() == [True, True, False, False]
    T = make_transform(np.eye(3), [0.0, 0.3, 0.0])
    assert inlier_mask(source, target, T, threshold_m=0.1).tolist() == [False] * 3 + [True]


def _pairs_with_outliers(rng, count, outlier_fraction, noise_m=0.01):
    T = random_transform(rng, max_angle_deg=180.0, max_translation_m=1.0)
    source = rng.uniform(-2.0, 2.0, (count, 3))
    target = apply_transform(source, T) + rng.normal(0.0, noise_m, (count, 3))
    is_outlier = rng.uniform(size=count) < outlier_fraction
    target[is_outlier] = rng.uniform(-2.0, 2.0, (int(is_outlier.sum()), 3))
    return source, target, ~is_outlier, T


def test_ransac_recovers_transform_with_70_percent_outliers(rng):
    source, target, is_inlier, T = _pairs_with_outliers(rng, 1000, 0.7)
    T_est, mask = ransac_pose(source, target, max_correspondence_distance=0.05, seed=3)
    re_deg, te_m = registration_errors(T_est, T)
    assert re_deg < 2.0 and te_m < 0.05
    assert mask.shape == (1000,) and mask.dtype == bool
    assert np.mean(is_inlier[mask]) > 0.95
    assert mask[is_inlier].mean() > 0.9
    np.testing.assert_array_equal(
        mask, inlier_mask(source, target, T_est, threshold_m=0.05))


def test_ransac_is_deterministic_with_seed(rng):
    source, target, _, _ = _pairs_with_outliers(rng, 600, 0.7)
    first, first_mask = ransac_pose(source, target, max_correspondence_distance=0.05, seed=11)
    for _ in range(3):
        again, again_mask = ransac_pose(source, target, max_correspondence_distance=0.05,
                                        seed=11)
        np.testing.assert_array_equal(again, first)
        np.testing.assert_array_equal(again_mask, first_mask)



def test_pose_from_config_runs_the_configured_method(rng):
    source, target, _, _ = _pairs_with_outliers(rng, 400, 0.5)
    weights = rng.uniform(0.1, 1.0, 400)
    np.testing.assert_array_equal(
        pose_from_config(source, target, weights, PoseConfig(method='svd')),
        weighted_svd(source, target, weights))
    ransac = PoseConfig(method='ransac', inlier_threshold_m=0.05, ransac_max_iterations=2000,
                        ransac_confidence=0.99)
    expected, _ = ransac_pose(source, target, max_correspondence_distance=0.05,
                              max_iterations=2000, confidence=0.99, seed=5)
    np.testing.assert_array_equal(pose_from_config(source, target, None, ransac, seed=5),
                                  expected)
    with pytest.raises(ValueError, match='at least 3'):
        pose_from_config(source[:2], target[:2], None, PoseConfig())


def test_ransac_rejects_too_few_correspondences():
    with pytest.raises(ValueError, match='at least 3'):
        ransac_pose(np.zeros((2, 3)), np.zeros((2, 3)))


def _three_planes(rng, per_plane=1500):
    """Floor and two walls of a 2 m room corner: a cloud that constrains all six DoF."""
    a = rng.uniform(0.0, 2.0, (per_plane, 2))
    floor = np.c_[a, np.zeros(per_plane)]
    b = rng.uniform(0.0, 2.0, (per_plane, 2))
    wall_x = np.c_[np.zeros(per_plane), b]
    c = rng.uniform(0.0, 2.0, (per_plane, 2))
    wall_y = np.c_[c[:, 0], np.zeros(per_plane), c[:, 1]]
    return np.vstack([floor, wall_x, wall_y])


@pytest.mark.parametrize('point_to_plane', [False, True])
def test_icp_refines_small_perturbation(rng, point_to_plane):
    target = _three_planes(rng)
    T_gt = random_transform(rng, max_angle_deg=180.0, max_translation_m=1.0)
    # The source is an independent sampling of the same planes, expressed in its own frame.
    source = apply_transform(_three_planes(rng), np.linalg.inv(T_gt))
    perturbation = random_transform(rng, max_angle_deg=4.0, max_translation_m=0.08)
    T_init = perturbation @ T_gt
    re0, te0 = registration_errors(T_init, T_gt)
    T_est, fitness, rmse_m = refine_icp(source, target, T_init, max_correspondence_distance=0.2,
                                        max_iterations=50, point_to_plane=point_to_plane)
    re_deg, te_m = registration_errors(T_est, T_gt)
    assert re_deg < 0.5 and te_m < 0.01
    assert re_deg < re0 / 3 or te_m < te0 / 3
    assert 0.9 < fitness <= 1.0
    assert 0.0 <= rmse_m < 0.05


def test_icp_rejects_bad_input(rng):
    cloud = rng.uniform(size=(10, 3))
    with pytest.raises(ValueError, match='source_cloud'):
        refine_icp(np.zeros((0, 3)), cloud, np.eye(4), max_correspondence_distance=0.1)
    with pytest.raises(ValueError, match='T_init'):
        refine_icp(cloud, cloud, np.eye(3), max_correspondence_distance=0.1)
    with pytest.raises(ValueError, match='max_correspondence_distance'):
        refine_icp(cloud, cloud, np.eye(4), max_correspondence_distance=0.0)



def test_icp_uses_the_callers_tree_of_the_target(rng):
    from scipy.spatial import cKDTree

    target = _three_planes(rng).astype(np.float32)
    T_gt = random_transform(rng, max_angle_deg=10.0, max_translation_m=0.1)
    source = apply_transform(_three_planes(rng), np.linalg.inv(T_gt))
    own = refine_icp(source, target, np.eye(4), max_correspondence_distance=0.2)
    given = refine_icp(source, target, np.eye(4), max_correspondence_distance=0.2,
                       target_tree=cKDTree(target))
    np.testing.assert_array_equal(given[0], own[0])
    assert given[1:] == own[1:]
    with pytest.raises(ValueError, match='target_tree holds'):
        refine_icp(source, target, np.eye(4), max_correspondence_distance=0.2,
                   target_tree=cKDTree(target[:-1]))

@pytest.mark.parametrize('point_to_plane', [False, True])
def test_icp_agrees_with_open3d(rng, point_to_plane):
    """refine_icp (scipy) follows Open3D's registration_icp loop: same pose, fitness and RMSE."""
    o3d = pytest.importorskip('open3d')
    reg = o3d.pipelines.registration
    target = _three_planes(rng)
    T_gt = random_transform(rng, max_angle_deg=180.0, max_translation_m=1.0)
    source = apply_transform(_three_planes(rng), np.linalg.inv(T_gt))
    T_init = random_transform(rng, max_angle_deg=3.0, max_translation_m=0.05) @ T_gt
    T_est, fitness, rmse_m = refine_icp(source, target, T_init, max_correspondence_distance=0.15,
                                        max_iterations=30, point_to_plane=point_to_plane)
    source_o3d = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
    target_o3d = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
    if point_to_plane:
        target_o3d.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.3, max_nn=30))
        estimation = reg.TransformationEstimationPointToPlane()
    else:
        estimation = reg.TransformationEstimationPointToPoint(False)
    expected = reg.registration_icp(source_o3d, target_o3d, 0.15, T_init, estimation,
                                    reg.ICPConvergenceCriteria(max_iteration=30))
    re_deg, te_m = registration_errors(T_est, np.asarray(expected.transformation))
    assert re_deg < 0.05 and te_m < 1e-3
    assert abs(fitness - expected.fitness) < 0.01
    assert abs(rmse_m - expected.inlier_rmse) < 1e-3


def test_normals_of_some_points_and_lazily_equal_those_of_all(rng):
    """`_normals(at=...)` and ICP's lazy normals give each point the value of the whole run."""
    from scipy.spatial import cKDTree

    from vrhcf_core.pose import _LazyNormals, _normals

    points = _three_planes(rng) + np.array([40.0, -25.0, 3.0])  # far from the origin
    tree = cKDTree(points)
    every = _normals(points, tree, radius_m=0.3, max_nn=30)
    assert np.allclose(np.linalg.norm(every, axis=1), 1.0)
    some = rng.choice(len(points), 50, replace=False)
    assert np.allclose(_normals(points, tree, radius_m=0.3, max_nn=30, at=some), every[some],
                       atol=1e-12)
    lazy = _LazyNormals(points, tree, radius_m=0.3, max_nn=30)
    first = lazy[some[:20]]
    again = lazy[np.concatenate([some, some[:5]])]  # known ones and new ones, repeated
    assert np.allclose(first, every[some[:20]], atol=1e-12)
    assert np.allclose(again, every[np.concatenate([some, some[:5]])], atol=1e-12)
