"""Stage 1: input sanitation and per-cloud preprocessing (vrhcf_core.preprocess)."""
import math

from hypothesis import given, settings
from hypothesis import strategies as st
import numpy as np
import pytest

from vrhcf_core.preprocess import (
    InputError,
    as_generator,
    preprocess_cloud,
    sanitize_points,
    voxel_downsample,
)


def _cloud(rng, n=2000, scale=4.0):
    return (rng.random((n, 3)) * scale - scale / 2).astype(np.float32)


# ---- sanitize_points -------------------------------------------------------------------------

def test_sanitize_drops_nan_and_inf_rows_and_keeps_order():
    points = np.array(
        [[0, 0, 0], [np.nan, 1, 1], [1, 2, 3], [1, np.inf, 0], [4, 5, -np.inf], [7, 8, 9]],
        dtype=np.float64,
    )
    out = sanitize_points(points)
    assert out.dtype == np.float32 and out.shape == (3, 3) and out.flags['C_CONTIGUOUS']
    np.testing.assert_array_equal(out, [[0, 0, 0], [1, 2, 3], [7, 8, 9]])


def test_sanitize_takes_xyz_of_wider_rows_and_ignores_nan_in_extra_columns():
    points = np.array([[1, 2, 3, np.nan, 5], [4, 5, 6, 0.5, 1]], dtype=np.float32)
    np.testing.assert_array_equal(sanitize_points(points), [[1, 2, 3], [4, 5, 6]])


def test_sanitize_accepts_lists_ints_and_structured_arrays():
    np.testing.assert_array_equal(sanitize_points([[1, 2, 3]]), [[1, 2, 3]])
    assert sanitize_points(np.ones((4, 3), dtype=np.int16)).dtype == np.float32
    structured = np.zeros(3, dtype=[('x', 'f4'), ('y', 'f4'), ('z', 'f4'), ('rgb', 'f4')])
    structured['x'] = [1, np.nan, 3]
    structured['z'] = [7, 8, 9]
    np.testing.assert_array_equal(sanitize_points(structured), [[1, 0, 7], [3, 0, 9]])


def test_sanitize_drops_values_that_overflow_float32():
    out = sanitize_points(np.array([[1e300, 0, 0], [1, 1, 1]]))
    np.testing.assert_array_equal(out, [[1, 1, 1]])


@pytest.mark.parametrize(
    'bad, fragment',
    [
        (np.zeros(3), 'shape'),
        (np.zeros((5, 2)), 'shape'),
        (np.zeros((2, 3, 3)), 'shape'),
        (np.zeros((0, 3)), 'zero points'),
        (np.full((4, 3), np.nan), 'finite'),
        (np.array([['a', 'b', 'c']]), 'numeric'),
        (np.ones((2, 3), dtype=bool), 'numeric'),
        ([[1, 2, 3], [4, 5]], 'numeric'),
        (np.zeros(2, dtype=[('x', 'f4'), ('y', 'f4')]), 'fields'),
    ],
)
def test_sanitize_rejects_bad_input_naming_the_argument(bad, fragment):
    with pytest.raises(InputError, match=fragment) as info:
        sanitize_points(bad, name='source')
    assert 'source' in str(info.value)
    assert isinstance(info.value, ValueError)


# ---- voxel downsampling ----------------------------------------------------------------------

def test_voxel_downsampling_keeps_one_centroid_per_occupied_voxel(rng):
    points = _cloud(rng, 20000)
    voxel = 0.25
    out = preprocess_cloud(points, voxel_size_m=voxel)
    in_keys = {tuple(k) for k in np.floor(points / voxel).astype(np.int64)}
    out_keys = np.floor(out / voxel).astype(np.int64)
    assert len({tuple(k) for k in out_keys}) == out.shape[0]  # one point per voxel
    assert {tuple(k) for k in out_keys} == in_keys  # every occupied voxel kept
    assert out.dtype == np.float32


def test_voxel_centroid_is_the_mean_of_the_voxel_points():
    points = np.array([[0.1, 0.1, 0.1], [0.3, 0.2, 0.4], [1.5, 1.5, 1.5]], dtype=np.float32)
    out = voxel_downsample(points, 1.0)
    np.testing.assert_allclose(out, [[0.2, 0.15, 0.25], [1.5, 1.5, 1.5]], rtol=1e-6)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 400),
    voxel=st.floats(0.01, 2.0),
    offset=st.floats(-1e3, 1e3),
)
def test_voxel_downsampling_property(seed, n, voxel, offset):
    points = (np.random.default_rng(seed).normal(size=(n, 3)) + offset).astype(np.float32)
    out = voxel_downsample(points, voxel)
    assert 1 <= out.shape[0] <= n
    assert np.isfinite(out).all()
    slack = 1e-4 * (1.0 + abs(offset))
    assert (out >= points.min(axis=0) - slack).all() and (out <= points.max(axis=0) + slack).all()


@pytest.mark.parametrize('scale, voxel', [(4.0, 0.05), (4.0, 0.5), (3000.0, 0.01)])
def test_voxel_downsampling_equals_the_per_voxel_mean_on_compact_and_sparse_grids(scale, voxel):
    # 5000 points in a 4 m cube at 0.5 m fill a compact grid (cells counted); at 5 cm, or over
    # 3 km at 1 cm, the grid has more cells than 4 x the points (cells sorted); either way the
    # result is every occupied voxel's mean, in ascending voxel order
    points = _cloud(np.random.default_rng(3), 5000, scale)
    keys = np.floor(points / voxel).astype(np.int64)
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    expected = np.stack([np.bincount(inverse.ravel(), weights=points[:, i].astype(np.float64))
                         for i in range(3)], axis=1) / np.bincount(inverse.ravel())[:, None]
    out = voxel_downsample(points, voxel)
    np.testing.assert_allclose(out, expected.astype(np.float32), rtol=1e-6, atol=1e-6)


def test_sanitize_keeps_finite_rows_and_copies_clean_input(rng):
    points = _cloud(rng, 100)
    clean = sanitize_points(points)
    np.testing.assert_array_equal(clean, points)
    assert not np.shares_memory(clean, points)  # the caller's array is never handed on
    points[[3, 7], [0, 2]] = [np.nan, np.inf]
    np.testing.assert_array_equal(sanitize_points(points), np.delete(points, [3, 7], axis=0))


# ---- range, crop, cap ------------------------------------------------------------------------

def test_range_limits_keep_points_between_min_and_max_distance(rng):
    points = _cloud(rng, 5000)
    out = preprocess_cloud(points, min_range_m=0.5, max_range_m=1.5)
    distance = np.linalg.norm(out, axis=1)
    assert (distance >= 0.5 - 1e-6).all() and (distance <= 1.5 + 1e-6).all()
    expected = np.count_nonzero(
        (np.linalg.norm(points, axis=1) >= 0.5) & (np.linalg.norm(points, axis=1) <= 1.5)
    )
    assert out.shape[0] == expected


def test_crop_box_is_inclusive_and_either_corner_may_be_given(rng):
    points = _cloud(rng, 5000)
    out = preprocess_cloud(points, crop_min=[-1, -0.5, -math.inf], crop_max=(1, 0.5, 0))
    assert (out >= [-1, -0.5, -np.inf]).all() and (out <= [1, 0.5, 0]).all()
    assert out.shape[0] > 100
    only_min = preprocess_cloud(points, crop_min=[0, 0, 0])
    assert (only_min >= 0).all()
    assert only_min.shape[0] == np.count_nonzero((points >= 0).all(axis=1))


def test_max_points_cap_is_a_deterministic_subset(rng):
    points = _cloud(rng, 3000)
    first = preprocess_cloud(points, max_points=500, rng=np.random.default_rng(7))
    again = preprocess_cloud(points, max_points=500, rng=np.random.default_rng(7))
    other = preprocess_cloud(points, max_points=500, rng=np.random.default_rng(8))
    assert first.shape == (500, 3)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    rows = {tuple(p) for p in points}
    assert all(tuple(p) in rows for p in first)
    assert preprocess_cloud(points, max_points=5000).shape == (3000, 3)  # cap above N: no-op
    np.testing.assert_array_equal(preprocess_cloud(points, max_points=10, rng=3),
                                  preprocess_cloud(points, max_points=10, rng=3))


def test_pipeline_order_sanitize_crop_voxel_cap(rng):
    points = np.vstack([_cloud(rng, 4000), np.full((10, 3), np.nan)])
    out = preprocess_cloud(points, voxel_size_m=0.2, max_range_m=1.0, max_points=100, rng=0)
    assert out.shape == (100, 3)
    assert (np.linalg.norm(out, axis=1) <= 1.0 + 0.2 * math.sqrt(3)).all()


@pytest.mark.parametrize(
    'options, fragment',
    [
        ({'voxel_size_m': -0.1}, 'voxel_size_m'),
        ({'voxel_size_m': float('nan')}, 'voxel_size_m'),
        ({'voxel_size_m': 'big'}, 'voxel_size_m'),
        ({'min_range_m': -1.0}, 'min_range_m'),
        ({'min_range_m': 2.0, 'max_range_m': 1.0}, 'max_range_m'),
        ({'crop_min': [0, 0]}, 'crop_min'),
        ({'crop_min': [1, 1, 1], 'crop_max': [0, 2, 2]}, 'crop_min'),
        ({'crop_max': [0, np.nan, 0]}, 'crop_max'),
        ({'max_points': -5}, 'max_points'),
        ({'max_points': 2.5}, 'max_points'),
        ({'max_points': 10, 'rng': 'seed'}, 'rng'),
    ],
)
def test_invalid_options_raise_clear_errors(options, fragment, rng):
    with pytest.raises(InputError, match=fragment):
        preprocess_cloud(_cloud(rng, 100), **options)


def test_everything_cropped_away_is_an_input_error(rng):
    with pytest.raises(InputError, match='range limits'):
        preprocess_cloud(_cloud(rng, 100), min_range_m=100.0)


def test_as_generator_accepts_seed_generator_and_none():
    generator = np.random.default_rng(1)
    assert as_generator(generator) is generator
    assert as_generator(5).integers(1000) == np.random.default_rng(5).integers(1000)
    assert as_generator(None).integers(1000) == as_generator(None).integers(1000)
