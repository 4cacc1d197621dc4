"""Stages 2 and 3: keypoint sampling and patch extraction (vrhcf_core.keypoints, .patches)."""
from collections import Counter

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

from vrhcf_core.config import KeypointConfig
from vrhcf_core.keypoints import keypoint_count, keypoints_from_config, sample_keypoints
from vrhcf_core.patches import extract_patch_set, extract_patches
from vrhcf_core.preprocess import InputError


def _surface(rng, n):
    """Points on three faces of a 2 x 1.5 x 1 m box: a surface-like cloud."""
    u, v = rng.random(n), rng.random(n)
    zero = np.zeros(n)
    faces = np.stack([
        np.c_[2 * u, 1.5 * v, zero],  # floor
        np.c_[2 * u, zero, v],  # wall y = 0
        np.c_[zero, 1.5 * u, v],  # wall x = 0
    ])  # (3, n, 3)
    return faces[rng.integers(0, 3, n), np.arange(n)].astype(np.float32)


# ---- keypoints -------------------------------------------------------------------------------

@pytest.mark.parametrize('method', ['fps', 'random'])
def test_keypoints_are_distinct_valid_int64_indices(method, rng):
    points = _surface(rng, 5000)
    indices = sample_keypoints(points, 300, method=method, rng=1)
    assert indices.dtype == np.int64 and indices.shape == (300,)
    assert np.unique(indices).size == 300
    assert indices.min() >= 0 and indices.max() < 5000


@pytest.mark.parametrize('method', ['fps', 'random'])
def test_keypoints_are_deterministic_per_seed(method, rng):
    points = _surface(rng, 5000)
    first = sample_keypoints(points, 100, method=method, rng=np.random.default_rng(3))
    again = sample_keypoints(points, 100, method=method, rng=np.random.default_rng(3))
    other = sample_keypoints(points, 100, method=method, rng=np.random.default_rng(4))
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)


def test_fps_spreads_keypoints_better_than_random(rng):
    points = _surface(rng, 20000)
    fps = points[sample_keypoints(points, 500, method='fps', rng=0)]
    random = points[sample_keypoints(points, 500, method='random', rng=0)]
    # FPS keeps a minimum spacing; random sampling has near-coincident pairs.
    assert pdist(fps).min() > 3.0 * pdist(random).min()
    # FPS also covers the cloud: every point is close to some keypoint.
    coverage_fps = cKDTree(fps).query(points)[0].max()
    coverage_random = cKDTree(random).query(points)[0].max()
    assert coverage_fps < 0.8 * coverage_random


def test_keypoint_count_is_capped_by_the_cloud_size(rng):
    points = _surface(rng, 50)
    np.testing.assert_array_equal(sample_keypoints(points, 80), np.arange(50))
    assert sample_keypoints(points[:5], 3).shape == (3,)  # tiny clouds use plain FPS



def test_keypoint_spacing_counts_occupied_voxels_within_the_bounds(rng):
    points = _surface(rng, 20000)
    occupied = len(np.unique(np.floor(points / 0.25).astype(np.int64), axis=0))
    assert 30 < occupied < 120  # three faces of a 2 x 1.5 x 1 m box at 0.25 m
    assert keypoint_count(points, num_keypoints=500) == 500  # no spacing: the fixed count
    assert keypoint_count(points, num_keypoints=500, spacing_m=0.25) == occupied
    assert keypoint_count(points, num_keypoints=20, spacing_m=0.25, min_keypoints=3) == 20
    assert keypoint_count(points, num_keypoints=500, spacing_m=5.0, min_keypoints=64) == 64
    config = KeypointConfig(num_keypoints=500, method='random', spacing_m=0.25)
    np.testing.assert_array_equal(
        keypoints_from_config(points, config, rng=np.random.default_rng(4)),
        sample_keypoints(points, occupied, method='random', rng=np.random.default_rng(4)))


def test_fps_on_duplicate_points_still_returns_distinct_indices(rng):
    points = np.repeat(_surface(rng, 10), 40, axis=0)  # 10 distinct positions, 400 rows
    indices = sample_keypoints(points, 30, rng=0)
    assert np.unique(indices).size == 30
    assert np.unique(points[indices[:10]], axis=0).shape[0] == 10  # all positions come first


@pytest.mark.parametrize(
    'args, kwargs, fragment',
    [
        ((np.zeros((10, 3)), 0), {}, 'num_keypoints'),
        ((np.zeros((10, 3)), 2.0), {}, 'num_keypoints'),
        ((np.zeros((10, 3)), 5), {'method': 'harris'}, 'method'),
        ((np.zeros((10, 2)), 5), {}, 'shape'),
        ((np.zeros((0, 3)), 5), {}, 'shape'),
    ],
)
def test_keypoint_arguments_are_validated(args, kwargs, fragment):
    with pytest.raises(InputError, match=fragment):
        sample_keypoints(*args, **kwargs)


# ---- patches ---------------------------------------------------------------------------------

def _brute_neighbours(points, center, radius):
    return np.flatnonzero(np.linalg.norm(points - center, axis=1) <= radius)


def test_patches_hold_only_neighbours_within_radius_and_the_keypoint_last(rng):
    points = _surface(rng, 20000)
    centers = points[sample_keypoints(points, 200, method='random', rng=2)]
    patches, counts = extract_patches(points, centers, radius_m=0.15, num_points=128, rng=0)
    assert patches.shape == (200, 128, 3) and patches.dtype == np.float32
    assert counts.shape == (200,) and counts.dtype == np.int64
    assert (np.linalg.norm(patches, axis=2) <= 0.15 + 1e-5).all()
    np.testing.assert_array_equal(patches[:, -1], 0.0)  # the keypoint, centred
    for k in range(0, 200, 20):
        neighbours = _brute_neighbours(points, centers[k], 0.15)
        assert counts[k] == neighbours.size
        absolute = patches[k, :-1] + centers[k]
        distance, _ = cKDTree(points[neighbours]).query(absolute)
        assert distance.max() < 1e-5  # every slot is one of the true neighbours


def test_dense_patches_choose_distinct_neighbours_sparse_ones_repeat_all(rng):
    points = _surface(rng, 20000)
    centers = np.array([[1.0, 0.75, 0.0], [1.0, 0.75, 0.0]], dtype=np.float32)
    dense, counts = extract_patches(points, centers[:1], radius_m=0.2, num_points=64, rng=1)
    assert counts[0] > 200
    assert np.unique(dense[0, :-1], axis=0).shape[0] == 63  # no repeats when enough points

    sparse, counts = extract_patches(points, centers[:1], radius_m=0.03, num_points=64, rng=1)
    n = int(counts[0])
    assert 2 <= n < 63
    rows = Counter(map(tuple, sparse[0, :-1]))
    assert len(rows) == n  # every neighbour is used ...
    assert max(rows.values()) - min(rows.values()) <= 1  # ... equally often


def test_patch_selection_is_uniform_and_deterministic_per_seed(rng):
    points = _surface(rng, 20000)
    center = np.array([[1.0, 0.75, 0.0]], dtype=np.float32)
    neighbours = _brute_neighbours(points, center[0], 0.07)
    assert neighbours.size >= 20
    picks = Counter()
    for seed in range(300):
        patch, _ = extract_patches(points, center, radius_m=0.07, num_points=11, rng=seed)
        picks.update(map(tuple, np.round(patch[0, :-1] + center[0], 5)))
    expected = 300 * 10 / neighbours.size
    frequencies = np.array(list(picks.values()))
    assert len(picks) == neighbours.size
    assert np.abs(frequencies - expected).max() < 0.5 * expected

    first = extract_patches(points, center, radius_m=0.07, num_points=11, rng=5)[0]
    again = extract_patches(points, center, radius_m=0.07, num_points=11, rng=5)[0]
    np.testing.assert_array_equal(first, again)


def test_center_without_neighbours_gives_an_all_zero_patch():
    points = np.array([[0, 0, 0], [0.1, 0, 0]], dtype=np.float32)
    centers = np.array([[5, 5, 5], [0, 0, 0]], dtype=np.float32)
    patches, counts = extract_patches(points, centers, radius_m=0.05, num_points=8)
    np.testing.assert_array_equal(counts, [0, 1])
    np.testing.assert_array_equal(patches, 0.0)  # only the keypoint itself in both
    assert extract_patches(points, np.zeros((0, 3)), radius_m=0.1, num_points=4)[0].shape == (
        0, 4, 3)


@pytest.mark.parametrize(
    'kwargs, fragment',
    [
        ({'radius_m': 0.0, 'num_points': 8}, 'radius_m'),
        ({'radius_m': float('inf'), 'num_points': 8}, 'radius_m'),
        ({'radius_m': 0.1, 'num_points': 1}, 'num_points'),
        ({'radius_m': 0.1, 'num_points': 8.0}, 'num_points'),
    ],
)
def test_patch_arguments_are_validated(kwargs, fragment):
    with pytest.raises(InputError, match=fragment):
        extract_patches(np.zeros((4, 3)), np.zeros((1, 3)), **kwargs)
    with pytest.raises(InputError, match=fragment):
        extract_patch_set(np.zeros((4, 3)), np.zeros((1, 3)), **kwargs)
    with pytest.raises(InputError, match='centers'):
        extract_patches(np.zeros((4, 3)), np.zeros((1, 2)), radius_m=0.1, num_points=4)


def test_a_point_at_exactly_the_radius_is_a_neighbour():
    points = np.array([[0, 0, 0], [0.25, 0, 0], [0.5, 0, 0], [0, 0.5, 0], [0.5001, 0, 0]],
                      dtype=np.float32)
    _, counts = extract_patches(points, points[:1], radius_m=0.5, num_points=8)
    assert counts[0] == 4  # all but the one at 0.5001 m


# ---- the weighted layout (PatchSet) ----------------------------------------------------------

def test_patch_set_holds_the_dense_patches_distinct_points_with_their_multiplicity(rng):
    points = _surface(rng, 20000)
    centers = points[sample_keypoints(points, 120, method='random', rng=2)]
    centers = np.concatenate([centers, [[9.0, 9.0, 9.0]]]).astype(np.float32)  # no neighbour
    for radius, num_points in ((0.03, 64), (0.15, 128), (0.3, 64)):  # short, mixed, full lists
        dense, counts = extract_patches(points, centers, radius_m=radius,
                                        num_points=num_points, rng=7)
        patch_set = extract_patch_set(points, centers, radius_m=radius, num_points=num_points,
                                      rng=7)
        np.testing.assert_array_equal(patch_set.counts, counts)
        assert patch_set.points.dtype == np.float32 and patch_set.weights.dtype == np.float32
        np.testing.assert_array_equal(np.diff(patch_set.offsets), np.bincount(
            patch_set.patch, minlength=len(centers)))
        np.testing.assert_allclose(patch_set.segment_sum(patch_set.weights), num_points)
        for k in range(len(centers)):
            entries = slice(patch_set.offsets[k], patch_set.offsets[k + 1])
            np.testing.assert_array_equal(patch_set.points[entries][-1], 0.0)  # the center
            expected = Counter(map(tuple, dense[k]))
            got = Counter()
            for row, weight in zip(map(tuple, patch_set.points[entries]),
                                   patch_set.weights[entries]):
                got[row] += int(weight)
            assert got == expected, (radius, k)


def test_patch_set_of_no_centers_is_empty():
    patch_set = extract_patch_set(np.zeros((4, 3)), np.zeros((0, 3)), radius_m=0.1,
                                  num_points=4)
    assert patch_set.num_patches == 0 and patch_set.points.shape == (0, 3)
    assert patch_set.segment_sum(patch_set.weights).shape == (0,)


def test_keypoints_off_the_ground_leave_the_road_to_the_patches():
    """`keypoints.ground_band_m` > 0: no keypoint within the band of the largest plane (a road,
    tilted as a sensor sees it), the same spacing rule over the structures; a cloud that is all
    plane keeps its keypoints rather than losing them all."""
    from dataclasses import replace

    from vrhcf_core.keypoints import off_ground
    from vrhcf_core.transforms import apply_transform, random_transform

    rng = np.random.default_rng(3)
    road = np.c_[rng.uniform(-40, 40, (40_000, 2)), rng.normal(0.0, 0.02, 40_000)]
    boxes = [np.c_[rng.uniform(x, x + 2, (800, 2)), rng.uniform(0.5, 3.0, 800)]
             for x in (-30, -10, 5, 25)]
    scene = np.concatenate([road, *boxes])
    T = random_transform(rng, max_angle_deg=180.0, max_translation_m=5.0)
    cloud = apply_transform(scene, T).astype(np.float32)
    height = scene[:, 2]  # in the road's own frame
    assert off_ground(cloud, 0.3).sum() == (height > 0.3).sum()
    config = KeypointConfig(num_keypoints=500, spacing_m=1.0, min_keypoints=16)
    everywhere = keypoints_from_config(cloud, config, rng=0)
    assert (height[everywhere] < 0.3).mean() > 0.8  # the road takes most of a fixed budget
    kept = keypoints_from_config(cloud, replace(config, ground_band_m=0.3), rng=0)
    assert len(kept) > 16 and np.all(height[kept] > 0.3)
    flat = apply_transform(road, T).astype(np.float32)
    assert len(keypoints_from_config(flat, replace(config, ground_band_m=0.3), rng=0)) == len(
        keypoints_from_config(flat, config, rng=0))
    with pytest.raises(Exception, match='ground_band_m'):
        KeypointConfig(ground_band_m=-1.0)
