"""LiDAR re-scan generators: ring tables, the Livox-style pattern, the trained and the unseen
scan-pair families (tilt, placement, point budget), street scale, and the training refusal."""
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree
from synthetic_scans import synthetic_room

from vrhcf_core.config import PRESETS
from vrhcf_core.eval.scans import (
    HELDOUT_VARIANTS,
    RIG_OVERLAP,
    VARIANTS,
    _principal_axes,
    _scan_up,
    length_scale,
    make_rig_pair,
    make_scan_pair,
)
from vrhcf_core.sim.sensors import LivoxLidar, SpinningLidar, rescan_directions
from vrhcf_core.training.mining import _mine_scan_one
from vrhcf_core.transforms import apply_transform


@pytest.fixture(scope='module')
def room():
    return synthetic_room(np.random.default_rng(0), spacing_m=0.05)


def _elevation_deg(points):
    return np.degrees(np.arcsin(points[:, 2] / np.linalg.norm(points, axis=1)))


def _cylinder(radius_m=4.0, height_m=6.0, spacing_m=0.03):
    angle = np.arange(0.0, 2.0 * np.pi, spacing_m / radius_m)
    height = np.arange(-height_m / 2, height_m / 2, spacing_m)
    a, h = np.meshgrid(angle, height)
    return np.c_[radius_m * np.cos(a.ravel()), radius_m * np.sin(a.ravel()), h.ravel()]


def test_ring_table_and_staggered_azimuths_are_where_the_returns_are():
    table = (-20.0, -5.0, -4.0, -3.0, 0.0, 10.0)
    offsets = (0.0, 0.05, 0.1, 0.15, 0.0, 0.05)
    lidar = SpinningLidar(num_rings=6, elevations_deg=table, ring_azimuth_offsets_deg=offsets,
                          azimuth_step_deg=0.5, noise=False)
    scan = lidar.rescan_points(_cylinder(), np.eye(4), 0, surfel_radius_m=0.03)
    assert len(scan.points) > 1000
    elevation = _elevation_deg(scan.points.astype(np.float64))
    assert np.abs(elevation - np.asarray(table)[scan.ring]).max() < 1e-3
    azimuth = np.degrees(np.arctan2(scan.points[:, 1], scan.points[:, 0]))
    phase = np.mod(azimuth - np.asarray(offsets)[scan.ring], 0.5)
    assert np.minimum(phase, 0.5 - phase).max() < 1e-3  # on each ring's own staggered grid
    assert set(np.unique(scan.ring)) == set(range(6))
    with pytest.raises(ValueError, match='elevations_deg'):
        SpinningLidar(num_rings=3, elevations_deg=(0.0, -1.0, 2.0))
    with pytest.raises(ValueError, match='ring_azimuth_offsets_deg'):
        SpinningLidar(num_rings=3, ring_azimuth_offsets_deg=(0.0,))


@pytest.mark.parametrize('pattern', ['rosette', 'mid360'])
def test_livox_pattern_stays_in_its_field_of_view_and_never_repeats(pattern):
    livox = LivoxLidar(pattern=pattern, fov_deg=60.0, vertical_fov_deg=(-7.0, 52.0),
                       points_per_second=50_000, integration_s=0.1)
    first, later = livox.directions(0.0), livox.directions(0.1)
    assert first.shape == (5000, 3) and np.allclose(np.linalg.norm(first, axis=1), 1.0)
    if pattern == 'rosette':
        off_axis = np.degrees(np.arccos(np.clip(first[:, 0], -1.0, 1.0)))
        assert off_axis.max() <= 30.0 + 1e-6 and off_axis.max() > 25.0
    else:
        elevation = _elevation_deg(first)
        assert elevation.min() >= -7.0 - 1e-6 and elevation.max() <= 52.0 + 1e-6
    # the next frame fires in other directions: its beams are not those of the first
    gap, _ = cKDTree(first).query(later)
    assert np.median(gap) > 1e-4
    cloud = _cylinder(spacing_m=0.05)
    a = livox.rescan_points(cloud, np.eye(4), 3, surfel_radius_m=0.05)
    b = livox.rescan_points(cloud, np.eye(4), 3, surfel_radius_m=0.05)
    assert len(a.points) > 500 and np.array_equal(a.points, b.points)


def test_rescan_directions_returns_the_nearest_surface_on_the_beam():
    plate = np.stack(np.meshgrid(np.linspace(-0.3, 0.3, 41), np.linspace(-0.3, 0.3, 41)),
                     -1).reshape(-1, 2)
    near = np.c_[np.full(len(plate), 1.0), plate]
    far = near * np.array([3.0, 1.0, 1.0])
    beams = LivoxLidar(fov_deg=30.0, points_per_second=20_000).directions()
    points, beam = rescan_directions(np.concatenate([far, near]), np.eye(4), beams, 0,
                                     surfel_radius_m=0.02, range_noise_m=0.0)
    assert len(points) > 100
    assert np.allclose(points / np.linalg.norm(points, axis=1, keepdims=True), beams[beam],
                       atol=1e-6)
    assert np.allclose(points[:, 0], 1.0, atol=0.01)  # the near plate's, none from behind


def _tilt_deg(meta, room):
    """Angle of the sensor's z axis from the scan's up (its axis of least spread)."""
    up = _scan_up(_principal_axes(room)[1])
    z_axis = np.array(meta['T_scan_lidar'])[:3, 2]
    return math.degrees(math.acos(np.clip(z_axis @ up, -1.0, 1.0)))


def test_trained_lidar_family_tilt_placement_budget_and_determinism(room):
    tilts, kinds, places = [], set(), set()
    for index in range(5):
        pair = make_scan_pair(room, name='room', variant='lidar', index=index,
                              overlap=(0.1, 0.7))
        meta = pair.meta
        assert meta['lidar_family'] == 'train' and 0.0 <= meta['lidar_tilt_deg'] <= 45.0
        assert _tilt_deg(meta, room) == pytest.approx(meta['lidar_tilt_deg'], abs=1e-6)
        assert 1000 <= meta['lidar_overlap_points'] <= 10000
        back = apply_transform(pair.source.astype(np.float64), pair.T_target_source)
        distance, _ = cKDTree(back).query(pair.target, distance_upper_bound=0.1)
        assert np.isfinite(distance).sum() <= 1.2 * meta['lidar_overlap_points'] + 50
        if meta['lidar_kind'] == 'spinning':
            local = apply_transform(pair.target.astype(np.float64),
                                    np.linalg.inv(np.array(meta['T_scan_lidar'])))
            rings = np.array(meta['lidar_ring_elevations_deg'])
            gap = np.abs(_elevation_deg(local)[:, None] - rings[None]).min(axis=1)
            assert gap.max() < 1e-3
        tilts.append(meta['lidar_tilt_deg'])
        kinds.add(meta['lidar_kind'].split('_')[0])
        places.add(meta['lidar_placed_near'])
    assert max(tilts) > 20.0  # beyond the 15 deg the previous generator drew
    assert len(kinds) == 2 and 'outside' in places
    again = make_scan_pair(room, name='room', variant='lidar', index=4, overlap=(0.1, 0.7))
    assert np.array_equal(again.target, pair.target)


def test_unseen_family_is_another_model_outside_the_scan_and_never_mined(room, tmp_path):
    assert 'lidar_unseen' in HELDOUT_VARIANTS and 'lidar_unseen' not in VARIANTS
    pair = make_scan_pair(room, name='room', variant='lidar_unseen', index=0,
                          overlap=(0.1, 0.7))
    meta = pair.meta
    assert meta['lidar_family'] == 'unseen' and meta['lidar_kind'] == 'hesai_like'
    position = np.array(meta['lidar_position'])
    low, high = room.min(axis=0), room.max(axis=0)
    assert np.any(position[:2] < low[:2]) or np.any(position[:2] > high[:2])
    local = apply_transform(pair.target.astype(np.float64),
                            np.linalg.inv(np.array(meta['T_scan_lidar'])))
    rings = np.array(meta['lidar_ring_elevations_deg'])
    assert np.all(np.diff(rings) >= 0.0) and len(rings) in (40, 64, 80)
    # 1 cm range quantization moves a return along its beam only: the elevation stays
    assert np.abs(_elevation_deg(local)[:, None] - rings[None]).min(axis=1).max() < 1e-3
    np.save(tmp_path / 'room.npy', room.astype(np.float32))
    job = (0, str(tmp_path / 'room.npy'), 'lidar_unseen', 0, (0.1, 0.7), PRESETS['fast'],
           16, 0, False)
    with pytest.raises(ValueError, match='not trained on'):
        _mine_scan_one(job)


def test_street_scale_pairs_are_room_pairs_scaled_up(room):
    assert length_scale(room) == 1.0 and length_scale(room * 5.0) == 5.0
    small = make_scan_pair(room, name='street', variant='density', index=0, scale=1.0)
    big = make_scan_pair(room * 5.0, name='street', variant='density', index=0)
    assert big.meta['length_scale'] == 5.0 and small.meta['length_scale'] == 1.0
    assert np.allclose(big.source, 5.0 * small.source, atol=1e-4)
    assert np.allclose(big.target, 5.0 * small.target, atol=1e-4)
    assert np.allclose(big.T_target_source[:3, :3], small.T_target_source[:3, :3])
    assert np.allclose(big.T_target_source[:3, 3], 5.0 * small.T_target_source[:3, 3])
    # sensor noise is physical: a street-scale LiDAR re-scan is not a scaled-up room one
    noise = make_scan_pair(room * 5.0, name='street', variant='lidar', index=0)
    assert noise.meta['lidar_blind_zone_m'] <= 1.5 / 5.0


def _street(spacing_m=0.4):
    """(N, 3) a 60 x 60 m ground 1.8 m below the origin (the roof sensor) with building walls
    and posts, in the sensor's frame."""
    g = np.arange(-30.0, 30.0, spacing_m)
    a, b = np.meshgrid(g, g)
    parts = [np.c_[a.ravel(), b.ravel(), np.full(a.size, -1.8)]]
    h = np.arange(-1.8, 6.0, spacing_m)
    for y in (-9.0, 11.0):  # facades on both sides of the street
        u, v = np.meshgrid(g, h)
        parts.append(np.c_[u.ravel(), np.full(u.size, y), v.ravel()])
    for x in np.arange(-25.0, 25.0, 7.0):  # posts
        angle = np.arange(0.0, 2.0 * np.pi, 0.3)
        u, v = np.meshgrid(angle, h)
        parts.append(np.c_[x + 0.2 * np.cos(u.ravel()), 6.0 + 0.2 * np.sin(u.ravel()),
                           v.ravel()])
    return np.concatenate(parts)


def test_rig_pair_is_a_tilted_sparse_side_lidar_with_the_extrinsic_as_ground_truth():
    street = _street()
    assert length_scale(street) == 5.0
    # a uniformly sampled street: less of it in a side sensor's view than of a real roof scan
    pair = make_rig_pair(street, name='street', index=0, overlap=(0.02, 0.6))
    meta = pair.meta
    assert pair.category == 'scans/rig' and meta['rig_side_rings'] in (16, 32)
    assert 0.02 <= meta['overlap'] <= 0.6 and RIG_OVERLAP[0] < RIG_OVERLAP[1]
    T_side_roof = pair.T_target_source
    T_roof_side = np.linalg.inv(T_side_roof)
    # the side sensor: 0.6-1.0 m to the side, below the roof one, spin axis 35-55 deg off up
    assert 0.6 <= abs(T_roof_side[1, 3]) <= 1.0 and -0.8 <= T_roof_side[2, 3] <= -0.3
    tilt = math.degrees(math.acos(T_roof_side[2, 2]))
    assert tilt == pytest.approx(meta['rig_tilt_deg'], abs=1e-6) and 35.0 <= tilt <= 55.0
    # its returns, taken to the roof frame by the ground truth, lie on the roof scan's discs
    back = apply_transform(pair.target.astype(np.float64), T_roof_side)
    distance, _ = cKDTree(street).query(back)
    assert np.percentile(distance, 99) < meta['rig_surfel_radius_m'] + 0.1
    # and lie on its rings, in its own frame
    rings = SpinningLidar.preset('vlp16' if meta['rig_side_rings'] == 16
                                 else 'hdl32').ring_elevations_deg
    gap = np.abs(_elevation_deg(pair.target.astype(np.float64))[:, None] - rings[None])
    assert gap.min(axis=1).max() < 1e-3
    again = make_rig_pair(street, name='street', index=0, overlap=(0.02, 0.6))
    assert np.array_equal(again.target, pair.target)
    # the side returns from the road lie on it (tangent surfels, the default); discs facing
    # the side sensor put them centimetres to decimetres off it, a bias no calibration removes
    assert meta['rig_surfels'] == 'tangent'
    facing = make_rig_pair(street, name='street', index=0, overlap=(0.02, 0.6),
                           surfels='facing')
    assert facing.meta['rig_tilt_deg'] == meta['rig_tilt_deg']  # the same rig drawn
    offsets = {}
    for name, rig in (('tangent', pair), ('facing', facing)):
        back = apply_transform(rig.target.astype(np.float64), T_roof_side)
        road = (np.abs(back[:, 1]) < 8.0) & (np.abs(back[:, 1] - 6.0) > 1.0) & (back[:, 2] < -1.3)
        assert road.sum() > 1000
        offsets[name] = np.median(np.abs(back[road, 2] + 1.8))
    assert offsets['tangent'] < 0.02 < 0.1 < offsets['facing']
    with pytest.raises(ValueError, match='surfels'):
        make_rig_pair(street, name='street', surfels='round')
