"""The point-based descriptor of the 'without SV' ablation: FPFH at the keypoints."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vrhcf_core.config import ConfigError, DescriptorConfig
from vrhcf_core.descriptors import (
    FPFH_FEATURE_MAX_NN,
    FPFH_NORMAL_MAX_NN,
    FPFH_NORMAL_RADIUS_RATIO,
    describe_fpfh,
)

RADIUS_M = 0.3


def _corner_room(rng, n=6000):
    """(4n, 3) floor, two walls and a box: surfaces with distinct local shapes."""
    parts = [np.c_[rng.uniform(0, 2, n), rng.uniform(0, 2, n), np.zeros(n)],
             np.c_[np.zeros(n), rng.uniform(0, 2, n), rng.uniform(0, 1.5, n)],
             np.c_[rng.uniform(0, 2, n), np.zeros(n), rng.uniform(0, 1.5, n)]]
    box = rng.uniform(0.0, 0.4, (n, 3))
    axis = rng.integers(0, 3, n)
    box[np.arange(n), axis] = 0.4 * rng.integers(0, 2, n)
    parts.append(box + (0.8, 0.8, 0.0))
    return np.concatenate(parts)


def test_fpfh_at_keypoints_equals_open3d_on_the_whole_cloud(rng):
    import open3d as o3d

    cloud = _corner_room(rng, 3000)
    index = rng.choice(len(cloud), 40, replace=False)
    features = describe_fpfh(cloud, cloud[index], radius_m=RADIUS_M)
    assert features.shape == (40, 33) and features.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(features, axis=1), 1.0, rtol=1e-5)

    whole = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud))
    whole.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(
        radius=RADIUS_M * FPFH_NORMAL_RADIUS_RATIO, max_nn=FPFH_NORMAL_MAX_NN))
    reference = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(
        whole, o3d.geometry.KDTreeSearchParamHybrid(radius=RADIUS_M,
                                                    max_nn=FPFH_FEATURE_MAX_NN)).data).T[index]
    reference /= np.linalg.norm(reference, axis=1, keepdims=True)
    np.testing.assert_allclose(features, reference, atol=1e-5)


def test_fpfh_is_nearly_invariant_to_a_rigid_motion(rng):
    cloud = _corner_room(rng)
    index = rng.choice(len(cloud), 200, replace=False)
    reference = describe_fpfh(cloud, cloud[index], radius_m=RADIUS_M)
    for seed in range(3):
        rotation = Rotation.random(random_state=seed).as_matrix()
        moved = cloud @ rotation.T + rng.uniform(-2.0, 2.0, 3)
        cosine = (reference * describe_fpfh(moved, moved[index], radius_m=RADIUS_M)).sum(1)
        # Measured: mean 0.97-0.98, 10th percentile 0.91-0.97; the few low ones are points
        # whose estimated normal flipped sign (FPFH's Darboux frame depends on it).
        assert cosine.mean() > 0.93
        assert np.percentile(cosine, 10) > 0.85
    # Different places differ: a corner is not a plane.
    assert (reference @ reference.T).min() < 0.5


def test_fpfh_rejects_bad_input(rng):
    cloud = _corner_room(rng, 500)
    with pytest.raises(ValueError, match='points of the cloud'):
        describe_fpfh(cloud, cloud[:3] + 0.01, radius_m=RADIUS_M)
    with pytest.raises(ValueError, match='radius_m'):
        describe_fpfh(cloud, cloud[:3], radius_m=0.0)
    with pytest.raises(ValueError, match='shape'):
        describe_fpfh(cloud[:, :2], cloud[:3], radius_m=RADIUS_M)
    assert describe_fpfh(cloud, np.zeros((0, 3)), radius_m=RADIUS_M).shape == (0, 33)
    assert DescriptorConfig(kind='fpfh').kind == 'fpfh'
    with pytest.raises(ConfigError, match='descriptor.kind'):
        DescriptorConfig(kind='shot')
