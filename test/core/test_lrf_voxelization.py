"""Stages 4-6: local reference frames, spherical voxelization and normalization."""
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import binomtest

from vrhcf_core.config import PatchConfig, VoxelGridConfig
from vrhcf_core.descriptors import describe_keypoints, grids_from_config
from vrhcf_core.lrf import align_patch_set, align_patches, compute_lrf, compute_lrf_set
from vrhcf_core.patches import extract_patch_set, extract_patches
from vrhcf_core.preprocess import InputError
from vrhcf_core.voxelization import normalize_grid, spherical_voxelize, spherical_voxelize_set

RADIUS_M = 0.3
GRID = {'num_radial': 12, 'num_latitude': 9, 'num_longitude': 24}


# ---- simulated surfaces ----------------------------------------------------------------------

def _box_faces(low, high):
    """Top and four side faces of a box standing on z = low[2], as (origin, edge_u, edge_v)."""
    low, high = np.asarray(low, float), np.asarray(high, float)
    dx, dy, dz = np.diag(high - low)
    return [(np.r_[low[:2], high[2]], dx, dy), (low, dx, dz), (low + dy, dx, dz),
            (low, dy, dz), (low + dx, dy, dz)]


def _sample_rectangles(rectangles, n, rng, noise_m):
    """Area-uniform samples on rectangles plus isotropic Gaussian noise, (n, 3) float32."""
    origin, edge_u, edge_v = (np.array([r[i] for r in rectangles], float) for i in range(3))
    area = np.linalg.norm(np.cross(edge_u, edge_v), axis=1)
    which = rng.choice(len(rectangles), n, p=area / area.sum())
    s, t = rng.random((n, 1)), rng.random((n, 1))
    points = origin[which] + s * edge_u[which] + t * edge_v[which]
    return (points + rng.normal(0.0, noise_m, points.shape)).astype(np.float32)


# Corner of two planes (floor z = 0, wall x = -0.15) and a box edge: the keypoints below sit on
# the floor between wall and box, where the frame is unambiguous.
CORNER_SCENE = [((-0.15, -0.6, 0.0), (0.75, 0.0, 0.0), (0.0, 1.2, 0.0)),
                ((-0.15, -0.6, 0.0), (0.0, 1.2, 0.0), (0.0, 0.0, 0.6))]
CORNER_SCENE += _box_faces((0.06, -0.02, 0.0), (0.22, 0.16, 0.12))
CORNER_KEYPOINTS = np.array([[-0.05, -0.1, 0.0], [0.1, -0.1, 0.0], [0.0, 0.2, 0.0]], np.float32)


def _room_scene(rng):
    """A 4 x 3 x 2.4 m room (floor and four walls) with twelve boxes on the floor."""
    width, depth, height = 4.0, 3.0, 2.4
    x, y, z = np.diag([width, depth, height])
    rectangles = [((0, 0, 0), x, y), ((0, 0, 0), x, z), ((0, 0, 0), y, z),
                  (x, y, z), (y, x, z)]
    for _ in range(12):
        size = rng.uniform([0.2, 0.2, 0.2], [0.9, 0.7, 1.0])
        low = np.r_[rng.uniform(0.1, width - 1.0), rng.uniform(0.1, depth - 0.8), 0.0]
        rectangles += _box_faces(low, low + size)
    return rectangles


def _descriptors(cloud, centers, *, num_points, method='msn', use_lrf=True, seed=1):
    """Flattened, L2-normalized handcrafted descriptors (K, D)."""
    patches, counts = extract_patches(cloud, centers, radius_m=RADIUS_M, num_points=num_points,
                                      rng=seed)
    if use_lrf:
        frames = compute_lrf(patches, counts, radius_m=RADIUS_M)
    else:
        frames = np.tile(np.eye(3, dtype=np.float32), (len(centers), 1, 1))
    grid = spherical_voxelize(align_patches(patches, frames), counts, radius_m=RADIUS_M, **GRID)
    flat = normalize_grid(grid, method).reshape(len(centers), -1)
    return flat / np.linalg.norm(flat, axis=1, keepdims=True)


def _curved_patches(rng, num_patches, num_points):
    """Random non-symmetric surface patches z = f(x, y) with noise, keypoint at the origin."""
    xy = rng.uniform(-0.25, 0.25, (num_patches, num_points, 2))
    c = rng.uniform(0.5, 1.5, (num_patches, 4, 1)) * rng.choice([-1, 1], (num_patches, 4, 1))
    x, y = xy[..., 0], xy[..., 1]
    z = c[:, 0] * x**2 + 0.4 * c[:, 1] * y**2 + c[:, 2] * x**2 * y + 2.0 * c[:, 3] * x**3
    patches = np.concatenate([xy, z[..., None]], axis=2)
    patches += rng.normal(0.0, 0.002, patches.shape)
    patches[:, -1] = 0.0
    return patches.astype(np.float32)


def _assert_orthonormal_right_handed(frames):
    assert frames.dtype == np.float32 and np.isfinite(frames).all()
    gram = np.einsum('kij,klj->kil', frames, frames)
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3), gram.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(frames), 1.0, atol=1e-5)
    cross = np.cross(frames[:, 0], frames[:, 1])
    np.testing.assert_allclose(cross, frames[:, 2], atol=1e-5)


# ---- LRF -------------------------------------------------------------------------------------

def test_lrf_is_orthonormal_and_right_handed(rng):
    patches = _curved_patches(rng, 200, 256)
    frames = compute_lrf(patches, np.full(200, 256), radius_m=RADIUS_M)
    assert frames.shape == (200, 3, 3)
    _assert_orthonormal_right_handed(frames)
    # z is the normal-like axis: close to the surface normal at the keypoint, which is +-z here.
    assert np.median(np.abs(frames[:, 2, 2])) > 0.9


def test_lrf_rotates_with_the_patch(rng):
    patches = _curved_patches(rng, 100, 512)
    counts = np.full(100, 512)
    frames = compute_lrf(patches, counts, radius_m=RADIUS_M)
    for seed in range(5):
        rotation = Rotation.random(random_state=seed).as_matrix().astype(np.float32)
        rotated = compute_lrf(patches @ rotation.T, counts, radius_m=RADIUS_M)
        np.testing.assert_allclose(rotated, frames @ rotation.T, atol=2e-3)
        # The aligned coordinates, and so the descriptor input, do not change.
        np.testing.assert_allclose(align_patches(patches @ rotation.T, rotated),
                                   align_patches(patches, frames), atol=2e-3)


def test_degenerate_patches_get_finite_orthonormal_frames(rng):
    patches = np.zeros((6, 32, 3), np.float32)  # 0: only the keypoint
    patches[1, :16] = rng.normal(size=(16, 3)) * 0.05  # 1: enough points but counts says 2
    patches[2, :, 0] = np.linspace(-0.2, 0.2, 32)  # 2: collinear
    patches[3, :31] = [0.1, 0.0, 0.0]  # 3: one repeated neighbour
    patches[4, :31] = rng.normal(size=(31, 3)) * 10.0  # 4: everything outside the sphere
    patches[5, :31] = np.c_[rng.normal(size=(31, 2)) * 0.1, np.zeros(31)]  # 5: exactly flat
    counts = np.array([1, 2, 32, 2, 31, 32])
    frames = compute_lrf(patches, counts, radius_m=RADIUS_M)
    _assert_orthonormal_right_handed(frames)
    np.testing.assert_array_equal(frames[[0, 1, 3, 4]], np.broadcast_to(np.eye(3), (4, 3, 3)))
    assert abs(frames[5, 2, 2]) > 0.999  # flat patch: z is the plane normal
    nan_patch = np.full((1, 8, 3), np.nan, np.float32)
    assert np.isfinite(compute_lrf(nan_patch, None, radius_m=RADIUS_M)).all()


def test_intrinsic_z_sign_puts_the_neighbours_below_the_tangent_plane(rng):
    """The sign rule itself: sum_i (radius - |p_i|) (p_i . z) <= 0, so z points out of the convex
    side. A dome (the keypoint on top) gets z = +e_z, a bowl z = -e_z. The shipped weights were
    trained with this convention, and a rotation-invariance check cannot see a flipped rule."""
    patches = _curved_patches(rng, 200, 256)
    frames = compute_lrf(patches, np.full(200, 256), radius_m=RADIUS_M)
    weight = np.maximum(RADIUS_M - np.linalg.norm(patches, axis=2), 0.0)  # (K, P)
    side = (weight * np.einsum('kpi,ki->kp', patches, frames[:, 2])).sum(axis=1)
    assert (side <= 1e-6).all()
    xy = rng.uniform(-0.25, 0.25, (256, 2))
    dome = np.c_[xy, -np.square(xy).sum(axis=1)]
    dome[-1] = 0.0  # the keypoint
    shapes = np.stack([dome, dome * np.array([1.0, 1.0, -1.0])]).astype(np.float32)
    frames = compute_lrf(shapes, None, radius_m=RADIUS_M)
    assert frames[0, 2, 2] > 0.99 and frames[1, 2, 2] < -0.99


def test_view_vectors_orient_z_towards_the_sensor(rng):
    patches = _curved_patches(rng, 50, 128)
    views = rng.normal(size=(50, 3))
    frames = compute_lrf(patches, None, radius_m=RADIUS_M, view_vectors=views)
    _assert_orthonormal_right_handed(frames)
    assert (np.einsum('ki,ki->k', frames[:, 2], views) >= 0).all()


def test_lrf_arguments_are_validated():
    with pytest.raises(InputError, match='patches'):
        compute_lrf(np.zeros((4, 3)), None, radius_m=0.3)
    with pytest.raises(InputError, match='counts'):
        compute_lrf(np.zeros((4, 8, 3)), np.ones(3), radius_m=0.3)
    with pytest.raises(InputError, match='radius_m'):
        compute_lrf(np.zeros((4, 8, 3)), None, radius_m=-1.0)
    with pytest.raises(InputError, match='lrf'):
        align_patches(np.zeros((4, 8, 3)), np.zeros((3, 3, 3)))


# ---- voxelization ----------------------------------------------------------------------------

@pytest.mark.parametrize('soft', [True, False])
def test_voxel_grids_conserve_the_mass_inside_the_sphere(soft, rng):
    patches = rng.uniform(-0.35, 0.35, (40, 300, 3)).astype(np.float32)
    patches[:, :5] = 0.0  # points at the center
    patches[:, 5] = [0.0, 0.0, RADIUS_M * 0.9999]  # +z pole, just inside the sphere
    patches[:, 6] = [0.0, 0.0, -RADIUS_M * 0.999]  # -z pole
    patches[:, 7] = [-0.1, -1e-9, 0.0]  # longitude -pi: wraps around
    grid = spherical_voxelize(patches, radius_m=RADIUS_M, soft=soft, **GRID)
    assert grid.shape == (40, 12, 9, 24) and grid.dtype == np.float32
    inside = (np.linalg.norm(patches.astype(np.float64), axis=2) <= RADIUS_M).sum(axis=1)
    np.testing.assert_allclose(grid.sum(axis=(1, 2, 3)), inside, rtol=1e-5)
    assert (grid >= 0).all()


def test_hard_binning_puts_points_in_the_expected_voxels():
    r = RADIUS_M
    # (radial, latitude, longitude) of: near +z pole and center; outer shell on the equator at
    # longitude 0 (atan2 = 0 -> bin 12 of 24); longitude just above -pi -> bin 0.
    points = np.array([[[0, 0, 0.01], [r * 0.99, 0, 0], [-0.1, -1e-4, 0.0]]], np.float32)
    grid = spherical_voxelize(points, radius_m=r, soft=False, **GRID)
    assert grid[0, 0, 0, :].sum() == 1.0
    assert grid[0, 11, 4, 12] == 1.0
    assert grid[0, 4, 4, 0] == 1.0


def test_soft_assignment_is_trilinear_and_wraps_longitude():
    r = RADIUS_M
    # At a voxel centre: all mass in that voxel.
    centre = (5 + 0.5) / 12 * r
    polar = (4 + 0.5) / 9 * math.pi
    azimuth = -math.pi + (7 + 0.5) / 24 * 2 * math.pi
    point = centre * np.array([math.sin(polar) * math.cos(azimuth),
                               math.sin(polar) * math.sin(azimuth), math.cos(polar)])
    grid = spherical_voxelize(point[None, None].astype(np.float32), radius_m=r, **GRID)
    assert grid[0, 5, 4, 7] == pytest.approx(1.0, abs=1e-4)
    # Exactly at longitude +-pi (between the last and the first bin): half and half.
    point = centre * np.array([-math.sin(polar), 0.0, math.cos(polar)])
    grid = spherical_voxelize(point[None, None].astype(np.float32), radius_m=r, **GRID)
    assert grid[0, 5, 4, 0] == pytest.approx(0.5, abs=1e-3)
    assert grid[0, 5, 4, 23] == pytest.approx(0.5, abs=1e-3)


@pytest.mark.parametrize('soft', [True, False])
def test_rotation_about_z_rolls_the_longitude_axis(soft, rng):
    patches = rng.uniform(-0.3, 0.3, (10, 400, 3)).astype(np.float32)
    grid = spherical_voxelize(patches, radius_m=RADIUS_M, soft=soft, **GRID)
    shift = 5
    angle = shift * 2 * math.pi / GRID['num_longitude']
    rotation = Rotation.from_euler('z', angle).as_matrix().astype(np.float32)
    rotated = spherical_voxelize(patches @ rotation.T, radius_m=RADIUS_M, soft=soft, **GRID)
    rolled = np.roll(grid, shift, axis=3)
    if soft:
        np.testing.assert_allclose(rotated, rolled, atol=1e-3)
    else:  # a point on a bin boundary may land on either side after float rounding
        assert np.abs(rotated - rolled).sum() <= 2.0


def test_counts_zero_gives_an_empty_grid():
    patches = np.zeros((2, 16, 3), np.float32)
    grid = spherical_voxelize(patches, np.array([0, 1]), radius_m=RADIUS_M, **GRID)
    assert grid[0].sum() == 0.0 and grid[1].sum() == pytest.approx(16.0)


@pytest.mark.parametrize(
    'kwargs, fragment',
    [
        ({'num_radial': 0}, 'num_radial'),
        ({'num_latitude': 2.0}, 'num_latitude'),
        ({'num_longitude': -3}, 'num_longitude'),
        ({'radius_m': 0.0}, 'radius_m'),
    ],
)
def test_voxelization_arguments_are_validated(kwargs, fragment):
    options = {'radius_m': RADIUS_M, **GRID, **kwargs}
    with pytest.raises(InputError, match=fragment):
        spherical_voxelize(np.zeros((1, 4, 3), np.float32), **options)


# ---- normalization ---------------------------------------------------------------------------

def test_msn_divides_each_shell_by_the_mass_of_the_ball_up_to_it(rng):
    grid = rng.random((3, 4, 2, 3)).astype(np.float32)
    grid[1, 2] = 0.0  # an empty middle shell
    grid[2] = 0.0  # an empty sphere
    out = normalize_grid(grid, 'msn')
    shell = grid.sum(axis=(2, 3)).astype(np.float64)  # (K, R)
    for k in range(2):
        for i in range(4):
            denominator = shell[k, :i + 1].sum()  # shells 0 .. i, 0 at the centre
            np.testing.assert_allclose(out[k, i], grid[k, i] / denominator, rtol=1e-5)
    np.testing.assert_allclose(out[0, 0].sum(), 1.0, rtol=1e-5)  # innermost shell by itself
    assert np.isfinite(out).all() and (out[2] == 0).all() and (out[1, 2] == 0).all()


def test_msn_empty_centre_gives_zeros_not_nan():
    grid = np.ones((1, 3, 2, 2), np.float32)
    grid[0, 0] = 0.0  # no mass near the keypoint: the first ball is empty
    out = normalize_grid(grid, 'msn')
    assert (out[0, 0] == 0.0).all()
    np.testing.assert_allclose(out[0, 1].sum(), 1.0, rtol=1e-6)  # shell 1 is the whole ball 0..1
    np.testing.assert_allclose(out[0, 2].sum(), 0.5, rtol=1e-6)


def test_msn_changing_only_the_outer_shell_leaves_the_inner_shells_identical(rng):
    """The property the paper states after eq. 3 (a sparser or denser outer layer, as from a
    different sensor, does not affect the inner layers' features)."""
    grid = rng.random((4, 5, 3, 6)).astype(np.float32)
    changed = grid.copy()
    changed[:, -1] *= rng.uniform(0.1, 5.0, changed[:, -1].shape).astype(np.float32)
    changed[0, -1] = 0.0  # the outer shell emptied altogether
    before, after = normalize_grid(grid, 'msn'), normalize_grid(changed, 'msn')
    np.testing.assert_array_equal(after[:, :-1], before[:, :-1])
    assert np.abs(after[:, -1] - before[:, -1]).max() > 0.01
    # The whole-sphere baseline does not have the property.
    sphere_gap = np.abs(normalize_grid(changed, 'sphere')[:, :-1]
                        - normalize_grid(grid, 'sphere')[:, :-1]).max()
    assert sphere_gap > 1e-3


def _outer_shell_emptied(rng, soft):
    """MSN grids (fast's 8 x 8 x 24 grid, 0.35 m, 384 points) of 200 room patches, and the same
    with every point of the outermost shell moved out of the sphere."""
    radius_m, grid = 0.35, {'num_radial': 8, 'num_latitude': 8, 'num_longitude': 24}
    cloud = _sample_rectangles(_room_scene(rng), 60000, rng, 0.003)
    centers = cloud[rng.choice(len(cloud), 200, replace=False)]
    patches, counts = extract_patches(cloud, centers, radius_m=radius_m, num_points=384, rng=1)
    local = align_patches(patches, compute_lrf(patches, counts, radius_m=radius_m))
    outer = np.linalg.norm(local, axis=2) > 7 / 8 * radius_m
    assert outer.mean() > 0.2  # the outer shell holds a good share of the points
    moved = local.copy()
    moved[outer] *= 10.0

    def msn(points):
        return normalize_grid(spherical_voxelize(points, counts, radius_m=radius_m, soft=soft,
                                                 **grid), 'msn')

    return msn(local), msn(moved)


def test_msn_inner_shells_never_see_the_outer_shells_points():
    """MSN's property in point space, as voxelization.py states it: with soft (trilinear)
    assignment shell k depends only on points within half a shell outside it, so emptying the
    outermost shell leaves shells 0 .. R-3 bit for bit unchanged; shell R-2 sees the outer
    points that lie within half a shell of it (the measured leak below); with hard assignment
    every inner shell is unchanged."""
    before, after = _outer_shell_emptied(np.random.default_rng(5), soft=True)
    np.testing.assert_array_equal(after[:, :-2], before[:, :-2])
    leak = np.abs(after[:, -2] - before[:, -2]).max() / before.max()
    # Measured 0.019 of the grids' maximum here (voxelization.py states it); a leak outside these
    # bounds means the docstring's figure no longer holds.
    assert 0.005 < leak < 0.05
    before, after = _outer_shell_emptied(np.random.default_rng(5), soft=False)
    np.testing.assert_array_equal(after[:, :-1], before[:, :-1])
    assert np.abs(after[:, -1] - before[:, -1]).max() > 0.01


def test_msn_changing_an_inner_shell_changes_the_outer_shells(rng):
    grid = rng.random((4, 5, 3, 6)).astype(np.float32)
    changed = grid.copy()
    changed[:, 1] *= 3.0  # more points in shell 1 only
    before, after = normalize_grid(grid, 'msn'), normalize_grid(changed, 'msn')
    np.testing.assert_array_equal(after[:, 0], before[:, 0])  # inside the change: untouched
    # Every voxel of the changed shell and of every shell outside it moves (relative change;
    # the grid is strictly positive). Outside it the ball's mass grew, so values only shrink.
    assert np.abs(after[:, 1:] / before[:, 1:] - 1.0).min() > 1e-3
    assert (after[:, 2:] < before[:, 2:]).all()


def test_sphere_and_none_normalization():
    grid = np.arange(2 * 3 * 2 * 4, dtype=np.float32).reshape(2, 3, 2, 4)
    np.testing.assert_allclose(normalize_grid(grid, 'sphere').sum(axis=(1, 2, 3)), 1.0,
                               rtol=1e-6)
    np.testing.assert_array_equal(normalize_grid(grid, 'none'), grid)
    assert normalize_grid(np.zeros((1, 2, 2, 2)), 'sphere').sum() == 0.0
    with pytest.raises(InputError, match='method'):
        normalize_grid(grid, 'l2')


# ---- the handcrafted descriptor chain --------------------------------------------------------

def test_same_patch_rotated_gives_the_same_descriptor(rng):
    cloud = _sample_rectangles(CORNER_SCENE, 30000, rng, 0.002)
    reference = _descriptors(cloud, CORNER_KEYPOINTS, num_points=1024)
    for seed in range(3):
        rotation = Rotation.random(random_state=seed).as_matrix().astype(np.float32)
        rotated = _descriptors(cloud @ rotation.T, CORNER_KEYPOINTS @ rotation.T,
                               num_points=1024)
        assert (reference * rotated).sum(axis=1).min() > 0.999


# Measured (the rng fixture): sphere mean 0.94, min 0.87; msn mean 0.74, min 0.61 with the LRF
# (another scene seed: 0.95 / 0.90 and 0.74 / 0.62); without it mean 0.23-0.26. MSN
# counted from the centre divides the innermost shells, which hold few of the 2048 resampled
# points, by their own small mass, so their sampling noise weighs as much as the whole sphere's
# in the flattened descriptor.
@pytest.mark.parametrize('method, min_mean, min_single', [('sphere', 0.9, 0.8),
                                                          ('msn', 0.65, 0.5)])
def test_rotated_resampled_copy_gives_near_identical_descriptors(rng, method, min_mean,
                                                                 min_single):
    """Rotation, translation, 1 mm fresh noise and a different choice of patch points."""
    cloud = _sample_rectangles(CORNER_SCENE, 30000, rng, 0.002)
    with_lrf, without_lrf = [], []
    reference = _descriptors(cloud, CORNER_KEYPOINTS, num_points=2048, method=method)
    reference_raw = _descriptors(cloud, CORNER_KEYPOINTS, num_points=2048, use_lrf=False,
                                 method=method)
    for seed in range(8):
        rotation = Rotation.random(random_state=seed).as_matrix()
        translation = rng.uniform(-2.0, 2.0, 3)
        copy = (cloud + rng.normal(0.0, 0.001, cloud.shape)) @ rotation.T + translation
        centers = CORNER_KEYPOINTS @ rotation.T + translation
        copy, centers = copy.astype(np.float32), centers.astype(np.float32)
        with_lrf.append((reference * _descriptors(copy, centers, num_points=2048,
                                                  method=method, seed=seed + 2)).sum(axis=1))
        without_lrf.append((reference_raw * _descriptors(copy, centers, num_points=2048,
                                                         use_lrf=False, method=method,
                                                         seed=seed + 2)).sum(1))
    with_lrf, without_lrf = np.array(with_lrf), np.array(without_lrf)
    assert with_lrf.mean() > min_mean
    assert with_lrf.min() > min_single
    assert without_lrf.mean() < 0.5


def test_msn_brings_a_patch_and_its_downsampled_copy_closer_than_sphere_normalization(rng):
    cloud = _sample_rectangles(_room_scene(rng), 80000, rng, 0.003)
    sparse = cloud[rng.choice(cloud.shape[0], cloud.shape[0] // 4, replace=False)]
    centers = sparse[rng.choice(sparse.shape[0], 300, replace=False)]
    similarity = {}
    for method in ('msn', 'sphere'):
        dense_desc = _descriptors(cloud, centers, num_points=512, method=method)
        sparse_desc = _descriptors(sparse, centers, num_points=512, method=method)
        similarity[method] = (dense_desc * sparse_desc).sum(axis=1)
    gain = similarity['msn'] - similarity['sphere']  # (300,) paired, patch by patch
    # Measured (MSN from the centre): mean gain 0.050 here, 0.064 .. 0.076 on scene seeds 0-2;
    # counted from the outside 0.021 .. 0.027, so the mean tells the two readings apart.
    assert gain.mean() > 0.03
    # Not chance: the paired mean's one-sided 99.9 % lower bound is above zero (measured 0.026)
    # and more patches gain than lose beyond what a fair coin gives (sign test; 185 of 300
    # measured, p 3e-5; a fraction of patches alone does not tell the readings apart: counted
    # from the outside 70-75 % of the patches gained, each by less).
    assert gain.mean() - 3.09 * gain.std(ddof=1) / np.sqrt(gain.size) > 0.0
    assert binomtest(int((gain > 0).sum()), gain.size, 0.5, alternative='greater').pvalue < 1e-3


def test_grids_from_config_unpacks_the_patch_and_voxel_grid_configs(rng):
    points = rng.uniform(-1.0, 1.0, (4000, 3)).astype(np.float32)
    centers = points[:20]
    patches = PatchConfig(radius_m=0.4, num_points=64)
    voxel_grid = VoxelGridConfig(num_longitude=8, num_latitude=4, num_radial=3, soft=False,
                                 normalization='sphere')
    grids = grids_from_config(points, centers, patches, voxel_grid,
                              rng=np.random.default_rng(1))
    expected = describe_keypoints(points, centers, radius_m=0.4, num_points=64, num_radial=3,
                                  num_latitude=4, num_longitude=8, soft=False,
                                  normalization='sphere', rng=np.random.default_rng(1))
    assert grids.grids.shape == (20, 3, 4, 8)  # (K, R, Lat, Lon)
    np.testing.assert_array_equal(grids.grids, expected.grids)
    np.testing.assert_allclose(grids.grids.sum(axis=(1, 2, 3)), 1.0, rtol=1e-5)  # sphere norm.


def test_lrf_scale_takes_the_frames_from_the_wider_patch_and_the_grid_from_the_patch(rng):
    """patches.lrf_scale 2: the frames are those of the 2 r patches (in the cloud given for
    them), the grids those of the r patches seen in those frames; below 1 is refused."""
    points = rng.uniform(-1.0, 1.0, (4000, 3)).astype(np.float32)
    coarse = points[::2]
    centers = points[:20]
    voxel_grid = VoxelGridConfig(num_longitude=8, num_latitude=4, num_radial=3)
    wide = grids_from_config(points, centers, PatchConfig(radius_m=0.4, num_points=64,
                                                          lrf_scale=2.0), voxel_grid,
                             rng=np.random.default_rng(1), lrf_points=coarse)
    frames = describe_keypoints(coarse, centers, radius_m=0.8, num_points=64, num_radial=3,
                                num_latitude=4, num_longitude=8, soft=True,
                                normalization='msn', rng=np.random.default_rng(2))
    narrow = grids_from_config(points, centers, PatchConfig(radius_m=0.4, num_points=64),
                               voxel_grid, rng=np.random.default_rng(1))
    z_wide, z_frames, z_narrow = wide.lrf[:, 2], frames.lrf[:, 2], narrow.lrf[:, 2]
    # the 0.8 m frames, up to the draw of the wide patch's points (the z axis of a patch of
    # uniform noise is ill-defined, so compare against the narrow frames' disagreement)
    agree_wide = np.abs(np.einsum('ki,ki->k', z_wide, z_frames))
    agree_narrow = np.abs(np.einsum('ki,ki->k', z_narrow, z_frames))
    assert not np.allclose(wide.lrf, narrow.lrf, atol=1e-3)
    assert np.median(agree_wide) > np.median(agree_narrow)
    assert wide.grids.shape == narrow.grids.shape and not np.allclose(wide.grids, narrow.grids)
    np.testing.assert_array_equal(wide.counts, narrow.counts)  # the grids' own r patches
    with pytest.raises(ValueError, match='lrf_scale'):
        PatchConfig(lrf_scale=0.5)


# ---- the weighted layout gives the dense layout's frames and grids ----------------------------

@pytest.mark.parametrize('soft', [True, False])
def test_patch_set_frames_and_grids_equal_the_dense_ones(soft, rng):
    cloud = _sample_rectangles(_room_scene(rng), 30000, rng, 0.003)
    centers = cloud[rng.choice(cloud.shape[0], 400, replace=False)]
    centers = np.concatenate([centers, [[50.0, 50.0, 50.0]]]).astype(np.float32)  # empty patch
    # sparse enough that most lists are shorter than the patch and repeat in the dense layout
    sparse = cloud[rng.choice(cloud.shape[0], 3000, replace=False)]
    for points, num_points in ((sparse, 256), (cloud, 256), (sparse, 16)):
        dense, counts = extract_patches(points, centers, radius_m=RADIUS_M,
                                        num_points=num_points, rng=3)
        patch_set = extract_patch_set(points, centers, radius_m=RADIUS_M,
                                      num_points=num_points, rng=3)
        frames = compute_lrf(dense, counts, radius_m=RADIUS_M)
        set_frames = compute_lrf_set(patch_set, radius_m=RADIUS_M)
        _assert_orthonormal_right_handed(set_frames)
        # float rounding may tip a near-tie of the sign or x-axis rules: allow one patch in 200
        differs = np.abs(set_frames - frames).max(axis=(1, 2)) > 1e-4
        assert differs.mean() <= 0.005
        np.testing.assert_array_equal(set_frames[-1], np.eye(3))  # the empty patch
        grid = spherical_voxelize(align_patches(dense, frames), counts, radius_m=RADIUS_M,
                                  soft=soft, **GRID)
        set_grid = spherical_voxelize_set(align_patch_set(patch_set, frames), patch_set,
                                          radius_m=RADIUS_M, soft=soft, **GRID)
        np.testing.assert_allclose(set_grid, grid, atol=2e-3)  # the same frames: same grids
        np.testing.assert_array_equal(set_grid[-1], 0.0)
        assert grid.sum() > 0
        np.testing.assert_allclose(set_grid.sum(axis=(1, 2, 3))[:-1],
                                   grid.sum(axis=(1, 2, 3))[:-1], rtol=1e-5)


def test_patch_set_stages_validate_their_arguments(rng):
    cloud = _sample_rectangles(_room_scene(rng), 5000, rng, 0.003)
    patch_set = extract_patch_set(cloud, cloud[:5], radius_m=RADIUS_M, num_points=32, rng=0)
    with pytest.raises(InputError, match='radius_m'):
        compute_lrf_set(patch_set, radius_m=0.0)
    with pytest.raises(InputError, match='view_vectors'):
        compute_lrf_set(patch_set, radius_m=RADIUS_M, view_vectors=np.zeros((4, 3)))
    with pytest.raises(InputError, match='lrf'):
        align_patch_set(patch_set, np.zeros((4, 3, 3)))
    with pytest.raises(InputError, match='local_points'):
        spherical_voxelize_set(np.zeros((3, 3)), patch_set, radius_m=RADIUS_M, **GRID)
