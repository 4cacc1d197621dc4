"""Real-scan-derived pairs: ground truth by construction, variants, overlap, split, CLI."""
import json
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from synthetic_scans import synthetic_room

from vrhcf_core.cli import main
from vrhcf_core.eval.datasets import DatasetError
from vrhcf_core.eval.scans import (
    HELDOUT_SCANS,
    TRAIN_SCANS,
    ScanDataset,
    find_scans,
    make_scan_pair,
    scan_split,
)
from vrhcf_core.sim.overlap import measure_overlap
from vrhcf_core.sim.sensors import TANGENT_REACH, SpinningLidar
from vrhcf_core.transforms import apply_transform

# The shared real scans (real_scans/ and kinect_pcl/ beside the repository, or
# VRHCF_REAL_SCANS); the tests that need them skip when they are absent.
SHARED_DATA = Path(os.environ.get('VRHCF_REAL_SCANS',
                                  Path(__file__).resolve().parents[3] / 'shared' / 'data'))


@pytest.fixture(scope='module')
def room():
    return synthetic_room(np.random.default_rng(0))


@pytest.mark.parametrize('variant', ['density', 'sfm', 'lidar'])
def test_scan_pair_ground_truth_overlap_and_determinism(room, variant):
    pair = make_scan_pair(room, name='room', variant=variant, index=1, overlap=(0.2, 0.7))
    meta = pair.meta
    assert pair.category == f'scans/{variant}' and pair.name == f'room/{variant}/1'
    assert 0.2 <= meta['overlap'] <= 0.7
    again = measure_overlap(pair.source, pair.target, pair.T_target_source)
    assert again.overlap == pytest.approx(meta['overlap'])
    assert again.source == pytest.approx(meta['overlap_source'])
    # the source, moved back by the ground truth, lies on the scan
    back = apply_transform(pair.source.astype(np.float64), pair.T_target_source)
    distance, _ = cKDTree(room).query(back)
    assert np.percentile(distance, 99) < 0.03
    # and the source was really moved (any rotation)
    assert not np.allclose(pair.T_target_source, np.eye(4), atol=0.05)
    same = make_scan_pair(room, name='room', variant=variant, index=1, overlap=(0.2, 0.7))
    other = make_scan_pair(room, name='room', variant=variant, index=2, overlap=(0.2, 0.7))
    assert np.array_equal(pair.source, same.source) and np.array_equal(pair.target, same.target)
    assert pair.target.shape != other.target.shape or not np.array_equal(pair.target,
                                                                          other.target)


def test_sfm_variant_is_coarse_noisy_and_has_five_percent_outliers(room):
    pair = make_scan_pair(room, name='room', variant='sfm', overlap=(0.2, 0.7))
    distance, _ = cKDTree(room).query(pair.target)
    far = np.mean(distance > 0.1)  # outliers off the surfaces (floaters may land near one)
    assert 0.015 < far < 0.06
    assert pair.meta['sfm_outlier_ratio'] == 0.05
    assert 0.005 <= pair.meta['sfm_noise_std_m'] <= 0.015
    spacing, _ = cKDTree(pair.target).query(pair.target, k=2)
    assert np.median(spacing[:, 1]) > 0.02  # coarser than the 0.02 m scan


def test_lidar_variant_returns_lie_on_the_beams_of_its_rings(room):
    pair = make_scan_pair(room, name='room', variant='lidar', index=1, overlap=(0.2, 0.7))
    assert pair.meta['lidar_kind'] == 'spinning'
    T_scan_lidar = np.array(pair.meta['T_scan_lidar'])
    local = apply_transform(pair.target.astype(np.float64), np.linalg.inv(T_scan_lidar))
    elevation = np.degrees(np.arcsin(local[:, 2] / np.linalg.norm(local, axis=1)))
    rings = np.array(pair.meta['lidar_ring_elevations_deg'])
    assert len(rings) == pair.meta['lidar_rings'] in (16, 32, 64, 128)
    assert np.abs(elevation[:, None] - rings[None]).min(axis=1).max() < 1e-3
    distance, _ = cKDTree(room).query(pair.target)
    assert np.median(distance) < 0.03  # on the surfaces, up to range noise


def test_rescan_points_occludes_what_is_behind(room):
    plate = np.stack(np.meshgrid(np.linspace(-0.3, 0.3, 61), np.linspace(-0.3, 0.3, 61)),
                     -1).reshape(-1, 2)
    near = np.c_[np.full(len(plate), 1.0), plate]
    far = near * np.array([3.0, 1.0, 1.0])  # the same plate 3 m away, right behind
    lidar = SpinningLidar.preset('os64', noise=False)
    scan = lidar.rescan_points(np.concatenate([far, near]), np.eye(4), 0,
                               surfel_radius_m=0.02)
    assert len(scan.points) > 100
    assert np.all(scan.part_index >= len(far))  # every return is the near plate
    assert np.allclose(np.linalg.norm(scan.points, axis=1),
                       np.linalg.norm(np.concatenate([far, near])[scan.part_index], axis=1))


def test_rescan_points_tangent_surfels_put_returns_on_the_surface():
    # a road sampled every 0.1 m, seen by a tilted sensor 1.5 m above it: a disc facing the
    # sensor returns at the sampled point's range on a beam that meets the road obliquely, so
    # off the road; a disc in the road's tangent plane returns where the beam meets the road
    grid = np.stack(np.meshgrid(np.arange(-15.0, 15.0, 0.1), np.arange(-15.0, 15.0, 0.1)),
                    -1).reshape(-1, 2)
    road = np.c_[grid, np.zeros(len(grid))]
    normals = np.tile([0.0, 0.0, 1.0], (len(road), 1))
    T = np.eye(4)
    c, s = np.cos(np.radians(40.0)), np.sin(np.radians(40.0))
    T[:3, :3] = [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]  # spin axis tilted 40 deg
    T[:3, 3] = [0.0, 0.0, 1.5]
    lidar = SpinningLidar.preset('vlp16', noise=False)
    facing = lidar.rescan_points(road, T, 0, surfel_radius_m=0.08)
    tangent = lidar.rescan_points(road, T, 0, surfel_radius_m=0.08, normals=normals)
    height = {name: np.abs(apply_transform(scan.points.astype(np.float64), T)[:, 2])
              for name, scan in (('facing', facing), ('tangent', tangent))}
    assert len(tangent.points) > 0.8 * len(facing.points) > 500
    assert np.percentile(height['facing'], 90) > 0.02  # centimetres off the road
    assert height['tangent'].max() < 1e-3  # on it
    # every tangent return lies within reach of the point it names
    world = apply_transform(tangent.points.astype(np.float64), T)
    assert np.linalg.norm(world - road[tangent.part_index], axis=1).max() <= \
        TANGENT_REACH * 0.08 + 1e-4
    with pytest.raises(ValueError, match='normals'):
        lidar.rescan_points(road, T, 0, normals=normals[:10])


def test_split_find_scans_and_dataset(tmp_path, room):
    held = sorted(HELDOUT_SCANS)[0]
    np.save(tmp_path / f'{held}.npy', room.astype(np.float32))
    (tmp_path / 'mine').mkdir()
    np.save(tmp_path / 'mine' / 'my_scan.npy', room[::2].astype(np.float32))
    assert scan_split(held) == 'heldout' and scan_split('my_scan') == 'train'
    assert set(HELDOUT_SCANS).isdisjoint(TRAIN_SCANS)
    assert [p.stem for p in find_scans(tmp_path, split='heldout')] == [held]
    assert [p.stem for p in find_scans(tmp_path, split='train')] == ['my_scan']
    assert len(find_scans(tmp_path, split='all')) == 2
    data = ScanDataset(tmp_path, split='train', variants=['density'], pairs_per_scan=2)
    assert [p.name for p in data] == ['my_scan/density/0', 'my_scan/density/1']
    source, target = data[0].load()
    assert data[0].meta['split'] == 'train' and data[0].T_target_source.shape == (4, 4)
    assert len(source) > 300 and len(target) > 300
    # validation: the training scans' pairs that training and the confidence fit never read
    validation = ScanDataset(tmp_path, split='validation', variants=['density'],
                             pairs_per_scan=2)
    assert [p.name for p in validation] == ['my_scan/density/1000', 'my_scan/density/1001']
    assert [p.stem for p in find_scans(tmp_path, split='validation')] == ['my_scan']
    other_source, _ = validation[0].load()
    assert other_source.shape != source.shape or not np.allclose(other_source, source)
    with pytest.raises(DatasetError, match='variants'):
        ScanDataset(tmp_path, variants=['mesh'])
    with pytest.raises(DatasetError, match='split'):
        find_scans(tmp_path, split='test')
    np.save(tmp_path / 'my_scan.npy', room[::3].astype(np.float32))
    with pytest.raises(DatasetError, match='my_scan'):
        find_scans(tmp_path)


def test_eval_cli_scores_scan_pairs(tmp_path, room, capsys):
    np.save(tmp_path / 'my_scan.npy', room.astype(np.float32))
    report = tmp_path / 'report.json'
    code = main(['eval', '--dataset', 'scans', '--root', str(tmp_path), '--split', 'all',
                 '--variants', 'density,sfm', '--pairs-per-scan', '1', '--method', 'icp',
                 '--output', str(report)])
    assert code == 0
    summary = json.loads(report.read_text())['summary']['icp']
    assert set(summary) == {'scans/density', 'scans/sfm', 'overall'}
    assert summary['overall']['pairs'] == 2
    code = main(['eval', '--dataset', 'scans', '--root', str(tmp_path), '--split', 'heldout',
                 '--method', 'icp'])
    assert code != 0 and 'heldout' in capsys.readouterr().err


@pytest.mark.skipif(not (SHARED_DATA / 'real_scans').is_dir(),
                    reason='shared real scans absent (set VRHCF_REAL_SCANS to the folder '
                           'holding real_scans/ and kinect_pcl/)')
def test_shared_scans_are_all_split_and_held_out_ones_build():
    names = {p.stem for p in find_scans(SHARED_DATA, split='all')}
    assert set(HELDOUT_SCANS) <= names
    assert names <= set(HELDOUT_SCANS) | set(TRAIN_SCANS)  # none falls to 'train' by default
    held = ScanDataset(SHARED_DATA, split='heldout', pairs_per_scan=1)
    assert {p.meta['split'] for p in held} == {'heldout'}
    pair = next(p for p in held if p.name == 'sun3d_home_at_cloud_bin_2/lidar/0')
    source, target = pair.load()
    assert 0.2 <= pair.meta['overlap'] <= 0.7 and len(source) > 1000 and len(target) > 1000


def test_scan_and_dataset_pairs_satisfy_the_pair_protocol(tmp_path, room):
    from vrhcf_core.eval.datasets import RegistrationPair
    from vrhcf_core.eval.pair_protocol import PairLike

    np.save(tmp_path / 'my_scan.npy', room.astype(np.float32))
    lazy = ScanDataset(tmp_path, split='all', variants=['density'], pairs_per_scan=1)[0]
    built = make_scan_pair(room, name='room', variant='density')
    listed = RegistrationPair('a', 'pairs', tmp_path / 'my_scan.npy', tmp_path / 'my_scan.npy',
                              np.eye(4))
    for pair in (lazy, built, listed):
        assert isinstance(pair, PairLike), type(pair)
