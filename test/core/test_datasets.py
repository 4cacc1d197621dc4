"""Dataset readers on tiny generated fixtures: 3DCSR (inverse T_gt convention), 3DMatch gt.log,
the CSV pair list, the simulator's writer, and errors that name the path."""
import json

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from vrhcf_core.eval.datasets import (
    DatasetError,
    PairListDataset,
    RegistrationPair,
    ThreeDCSRDataset,
    ThreeDMatchDataset,
    open_dataset,
    read_log,
    read_point_cloud,
)


def _transform(T, points):
    return points @ T[:3, :3].T + T[:3, 3]


def _random_T(rng, angle_deg=40.0):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) / np.sqrt(3)
                                     * np.radians(angle_deg)).as_matrix()
    T[:3, 3] = rng.uniform(-1, 1, 3)
    return T


def _write_ply(path, points):
    path.parent.mkdir(parents=True, exist_ok=True)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    assert o3d.io.write_point_cloud(str(path), cloud)


def _write_matrix(path, T):
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, T, fmt='%.12f')


def _csr_pair(folder, target_name, rng):
    """kinect.ply, target and T_gt.txt = inverse(T_target_source); returns T_target_source."""
    source = rng.uniform(-1, 1, (300, 3))
    T = _random_T(rng)
    _write_ply(folder / 'kinect.ply', source)
    _write_ply(folder / target_name, _transform(T, source))
    _write_matrix(folder / 'T_gt.txt', np.linalg.inv(T))  # 3DCSR stores T_kinect_other
    return T


def _assert_aligned(pair: RegistrationPair):
    source, target = pair.load()
    assert source.dtype == np.float32 and target.dtype == np.float32
    distance, _ = cKDTree(target).query(_transform(pair.T_target_source, source))
    assert distance.max() < 1e-4


# ---- 3DCSR -----------------------------------------------------------------------------------
def test_3dcsr_layout_and_inverse_gt_convention(tmp_path, rng):
    root = tmp_path / '3DCSR'
    truth = {
        'kinect_sfm/easy/duck': _csr_pair(root / 'kinect_sfm/easy/duck', 'sfm.ply', rng),
        'kinect_sfm/hard/lab4': _csr_pair(root / 'kinect_sfm/hard/lab4', 'sfm.ply', rng),
        'kinect_lidar/scene16/pair1': _csr_pair(root / 'kinect_lidar/scene16/pair1',
                                                'lidar.ply', rng),
    }
    dataset = ThreeDCSRDataset(root)
    assert len(dataset) == 3
    assert {p.name for p in dataset} == set(truth)
    assert dataset.categories == ['kinect_lidar', 'kinect_sfm/easy', 'kinect_sfm/hard']
    for pair in dataset:
        assert np.allclose(pair.T_target_source, truth[pair.name], atol=1e-9)
        assert pair.source_path.name == 'kinect.ply'
        assert pair.target_path.name == ('lidar.ply' if 'lidar' in pair.name else 'sfm.ply')
        _assert_aligned(pair)
    # a subset folder and an easy/hard root (the simulator's layout) read the same way
    subset = ThreeDCSRDataset(root / 'kinect_sfm')
    assert sorted(p.category for p in subset) == ['kinect_sfm/easy', 'kinect_sfm/hard']
    assert {p.name for p in subset} == {'easy/duck', 'hard/lab4'}


def test_3dcsr_root_with_easy_and_hard(tmp_path, rng):
    T = _csr_pair(tmp_path / 'sim' / 'easy' / '0000_room1', 'lidar.ply', rng)
    _csr_pair(tmp_path / 'sim' / 'hard' / '0001_room2', 'kinect2.ply', rng)
    dataset = ThreeDCSRDataset(tmp_path / 'sim')
    assert [p.category for p in dataset] == ['kinect_lidar/easy', 'kinect_kinect/hard']
    assert np.allclose(dataset[0].T_target_source, T)


def test_3dcsr_errors_name_the_path(tmp_path, rng):
    root = tmp_path / 'csr'
    with pytest.raises(DatasetError, match='no such directory'):
        ThreeDCSRDataset(root)
    root.mkdir()
    with pytest.raises(DatasetError, match='no 3DCSR pair folders'):
        ThreeDCSRDataset(root)
    folder = root / 'easy' / 'a'
    _csr_pair(folder, 'sfm.ply', rng)
    (folder / 'T_gt.txt').write_text('1 0 0 0\n0 1 0 zero\n')
    with pytest.raises(DatasetError, match=str(folder / 'T_gt.txt')):
        ThreeDCSRDataset(root)
    (folder / 'T_gt.txt').write_text('1 0 0\n0 1 0\n0 0 1\n')
    with pytest.raises(DatasetError, match='T_gt.txt.*16 numbers'):
        ThreeDCSRDataset(root)
    (folder / 'T_gt.txt').write_text('1 0 0 0\n0 1 0 0\n0 0 1 0\n1 1 1 1\n')
    with pytest.raises(DatasetError, match='last row'):
        ThreeDCSRDataset(root)
    (folder / 'T_gt.txt').unlink()
    with pytest.raises(DatasetError, match=str(folder / 'T_gt.txt')):
        ThreeDCSRDataset(root)
    _write_matrix(folder / 'T_gt.txt', np.eye(4))
    (folder / 'sfm.ply').unlink()
    with pytest.raises(DatasetError, match=f'{folder}: no target cloud'):
        ThreeDCSRDataset(root)
    _write_ply(folder / 'sfm.ply', np.full((5, 3), np.nan))  # no finite point at all
    pair = ThreeDCSRDataset(root)[0]
    with pytest.raises(DatasetError, match=str(folder / 'sfm.ply')):
        pair.load()
    (folder / 'kinect.ply').write_text('ply\nformat ascii 1.0\nelement vertex 0\n'
                                       'property float x\nproperty float y\n'
                                       'property float z\nend_header\n')
    with pytest.raises(DatasetError, match=str(folder / 'kinect.ply')):
        pair.load()


def test_simulated_pairs_round_trip_through_the_3dcsr_reader(tmp_path):
    from vrhcf_core.sim import write_pairs

    folders = write_pairs(tmp_path / 'out', scenario='kinect-lidar', num_pairs=1, seed=3,
                          difficulty='easy')
    assert len(folders) == 1 and folders[0].parent.name == 'easy'
    assert {f.name for f in folders[0].iterdir()} == {'kinect.ply', 'lidar.ply', 'T_gt.txt',
                                                     'meta.json'}
    meta = json.loads((folders[0] / 'meta.json').read_text())
    T_target_source = np.array(meta['T_target_source'])
    # T_gt.txt holds the inverse, exactly as the 3DCSR data does
    assert np.allclose(np.loadtxt(folders[0] / 'T_gt.txt'), np.linalg.inv(T_target_source),
                       atol=1e-9)
    pair = ThreeDCSRDataset(tmp_path / 'out')[0]
    assert pair.category == 'kinect_lidar/easy'
    assert np.allclose(pair.T_target_source, T_target_source, atol=1e-8)
    source, target = pair.load()
    assert len(source) == meta['num_source'] and len(target) == meta['num_target']
    distance, _ = cKDTree(target).query(_transform(pair.T_target_source, source))
    assert np.median(distance) < 0.05
    lidar = o3d.t.io.read_point_cloud(str(folders[0] / 'lidar.ply'))
    assert 'intensity' in lidar.point and 'ring' in lidar.point


# ---- 3DMatch ---------------------------------------------------------------------------------
def _log_text(records, rows=4):
    lines = []
    for i, j, n, matrix in records:
        lines.append(f'{i}\t{j}\t{n}')
        lines += ['\t'.join(f'{v:.10f}' for v in row) for row in matrix.reshape(rows, rows)]
    return '\n'.join(lines) + '\n'


def _threedmatch_scene(root, rng, name='7-scenes-redkitchen'):
    """Fragments 0..2 (fragment i = T_i0 * fragment 0) and the gt.log of pairs (0,1), (0,2),
    (1,2); the record "i j n" holds T_ij, mapping fragment j into fragment i."""
    base = rng.uniform(-1, 1, (200, 3))
    poses = [np.eye(4), _random_T(rng), _random_T(rng)]  # T_i0: fragment 0 -> fragment i
    for i, T in enumerate(poses):
        _write_ply(root / name / f'cloud_bin_{i}.ply', _transform(T, base))
    records = [(i, j, 3, poses[i] @ np.linalg.inv(poses[j])) for i, j in ((0, 1), (0, 2), (1, 2))]
    return records


def test_3dmatch_gt_log_convention(tmp_path, rng):
    records = _threedmatch_scene(tmp_path, rng)
    evaluation = tmp_path / '7-scenes-redkitchen-evaluation'
    evaluation.mkdir()
    (evaluation / 'gt.log').write_text(_log_text(records))
    infos = [(i, j, n, np.eye(6) * (k + 1)) for k, (i, j, n, _) in enumerate(records)]
    (evaluation / 'gt.info').write_text(_log_text(infos, rows=6))
    dataset = ThreeDMatchDataset(tmp_path)
    assert len(dataset) == 3
    assert dataset.categories == ['3DMatch/7-scenes-redkitchen']
    for k, (pair, (i, j, _, T)) in enumerate(zip(dataset, records)):
        assert pair.name == f'7-scenes-redkitchen/{i}_{j}'
        assert pair.source_path.name == f'cloud_bin_{j}.ply'
        assert pair.target_path.name == f'cloud_bin_{i}.ply'
        assert np.allclose(pair.T_target_source, T, atol=1e-9)
        assert np.allclose(pair.information, np.eye(6) * (k + 1))
        assert pair.meta['fragments'] == (i, j)
        _assert_aligned(pair)


def test_3dlomatch_and_gt_root_locations(tmp_path, rng):
    records = _threedmatch_scene(tmp_path / 'fragments', rng)
    lo = tmp_path / 'fragments' / '3DLoMatch' / '7-scenes-redkitchen'
    lo.mkdir(parents=True)
    (lo / 'gt.log').write_text(_log_text(records[1:]))
    dataset = ThreeDMatchDataset(tmp_path / 'fragments', benchmark='3DLoMatch')
    assert [p.name for p in dataset] == ['7-scenes-redkitchen/0_2', '7-scenes-redkitchen/1_2']
    assert dataset[0].category == '3DLoMatch/7-scenes-redkitchen'
    assert dataset[0].information is None
    other = tmp_path / 'benchmarks' / '7-scenes-redkitchen'
    other.mkdir(parents=True)
    (other / 'gt.log').write_text(_log_text(records[:1]))
    from_gt_root = ThreeDMatchDataset(tmp_path / 'fragments', gt_root=tmp_path / 'benchmarks')
    assert len(from_gt_root) == 1
    _assert_aligned(from_gt_root[0])
    assert len(open_dataset('3dlomatch', tmp_path / 'fragments')) == 2


def test_3dmatch_errors_name_the_path(tmp_path, rng):
    with pytest.raises(DatasetError, match='no scene folders'):
        ThreeDMatchDataset(tmp_path)
    records = _threedmatch_scene(tmp_path, rng, name='scene')
    with pytest.raises(DatasetError, match=str(tmp_path / 'scene' / 'gt.log')):
        ThreeDMatchDataset(tmp_path)  # no gt.log anywhere: the message lists where it looked
    log = tmp_path / 'scene' / 'gt.log'
    text = _log_text(records)
    log.write_text(text.replace('0\t2\t3', '0\ttwo\t3'))
    with pytest.raises(DatasetError, match=f'{log}:6'):
        ThreeDMatchDataset(tmp_path)
    log.write_text('\n'.join(text.splitlines()[:-1]))
    with pytest.raises(DatasetError, match=f'{log}: 14 non-empty lines'):
        ThreeDMatchDataset(tmp_path)
    log.write_text(text + _log_text([(0, 7, 8, np.eye(4))]))
    with pytest.raises(DatasetError, match=str(tmp_path / 'scene' / 'cloud_bin_7.ply')):
        ThreeDMatchDataset(tmp_path)
    with pytest.raises(DatasetError, match='benchmark'):
        ThreeDMatchDataset(tmp_path, benchmark='3DZeroMatch')
    assert len(read_log(log)) == 4


# ---- pair list -------------------------------------------------------------------------------
def test_pair_list_csv(tmp_path, rng):
    source = rng.uniform(-1, 1, (100, 3))
    T1, T2 = _random_T(rng), _random_T(rng)
    np.save(tmp_path / 'a.npy', source)
    (tmp_path / 'clouds').mkdir()
    np.savetxt(tmp_path / 'clouds' / 'b.xyz', _transform(T1, source))
    _write_ply(tmp_path / 'clouds' / 'c.ply', _transform(T2, source))
    _write_matrix(tmp_path / 'gt' / 'T1.txt', T1)
    flat = ' '.join(f'{v:.12f}' for v in T2.ravel())
    csv_path = tmp_path / 'pairs.csv'
    csv_path.write_text('source,target,gt,name\n'
                        f'a.npy,clouds/b.xyz,gt/T1.txt,first\n'
                        f'a.npy,clouds/c.ply,{flat},\n')
    dataset = PairListDataset(csv_path)
    assert [p.name for p in dataset] == ['first', 'pair0002']
    assert np.allclose(dataset[0].T_target_source, T1)
    assert np.allclose(dataset[1].T_target_source, T2)
    assert dataset.categories == ['pairs']
    for pair in dataset:
        _assert_aligned(pair)
    assert len(open_dataset('pairs', csv_path)) == 2


def test_pair_list_errors_name_the_path(tmp_path, rng):
    csv_path = tmp_path / 'pairs.csv'
    with pytest.raises(DatasetError, match=str(csv_path)):
        PairListDataset(csv_path)
    csv_path.write_text('source,target\na.npy,b.npy\n')
    with pytest.raises(DatasetError, match=f'{csv_path}: missing column.*gt'):
        PairListDataset(csv_path)
    csv_path.write_text('source,target,gt\n')
    with pytest.raises(DatasetError, match=f'{csv_path}: no pairs'):
        PairListDataset(csv_path)
    csv_path.write_text('source,target,gt\na.npy,b.npy,T.txt\n')
    with pytest.raises(DatasetError, match=str(tmp_path / 'a.npy')):
        PairListDataset(csv_path)
    np.save(tmp_path / 'a.npy', rng.uniform(size=(10, 3)))
    np.save(tmp_path / 'b.npy', np.zeros((0, 3)))
    with pytest.raises(DatasetError, match=str(tmp_path / 'T.txt')):
        PairListDataset(csv_path)
    (tmp_path / 'T.txt').write_text('not a matrix')
    with pytest.raises(DatasetError, match=str(tmp_path / 'T.txt')):
        PairListDataset(csv_path)
    _write_matrix(tmp_path / 'T.txt', np.eye(4))
    pair = PairListDataset(csv_path)[0]
    with pytest.raises(DatasetError, match=str(tmp_path / 'b.npy')):
        pair.load()


def test_read_point_cloud_drops_non_finite_rows(tmp_path):
    points = np.array([[0, 0, 1], [np.nan, 0, 0], [1, 2, 3], [np.inf, 1, 1]], dtype=np.float64)
    np.savetxt(tmp_path / 'p.txt', points)
    cloud = read_point_cloud(tmp_path / 'p.txt')
    assert cloud.dtype == np.float32 and cloud.shape == (2, 3)
    with pytest.raises(DatasetError, match=str(tmp_path / 'missing.ply')):
        read_point_cloud(tmp_path / 'missing.ply')
    with pytest.raises(DatasetError, match='dataset kind'):
        open_dataset('kitti', tmp_path)


def test_simulated_partial_overlap_is_recorded_and_read_back(tmp_path):
    from vrhcf_core.sim import write_pairs

    folders = write_pairs(tmp_path / 'out', scenario='kinect-kinect', num_pairs=1, seed=6,
                          overlap=(0.2, 0.7))
    meta = json.loads((folders[0] / 'meta.json').read_text())
    assert 0.2 <= meta['overlap'] <= 0.7
    assert meta['overlap'] == min(meta['overlap_source'], meta['overlap_target'])
    pair = ThreeDCSRDataset(tmp_path / 'out')[0]
    for key in ('overlap', 'overlap_source', 'overlap_target', 'overlap_radius_m'):
        assert pair.meta[key] == meta[key]
    assert pair.meta['overlap_range'] == [0.2, 0.7]
