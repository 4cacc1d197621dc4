"""The one pair protocol: every pair type of the project is a `PairLike` (name, category, meta,
T_target_source, load())."""
import bag_support as bs
import numpy as np
import pytest
from synthetic_scans import synthetic_room

from vrhcf_core.eval.bag_dataset import BagPair, BagPairDataset
from vrhcf_core.eval.bench import SimulatedPair, make_suite
from vrhcf_core.eval.datasets import RegistrationPair
from vrhcf_core.eval.pair_protocol import InMemoryPair, PairLike
from vrhcf_core.eval.scans import ScanDataset, ScanPair, make_scan_pair
from vrhcf_core.sim import Pair


def _cloud(seed: int, count: int = 64) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.0, 1.0, (count, 3)).astype(np.float32)


def test_in_memory_and_file_pairs_are_pair_like(tmp_path):
    source, target = _cloud(0), _cloud(1)
    sim = Pair('room', source, target, np.eye(4), meta={'scenario': 'kinect-sfm',
                                                        'difficulty': 'easy'})
    suite = SimulatedPair('box/0', 'box', source, target, np.eye(4))
    np.save(tmp_path / 'cloud.npy', source)
    listed = RegistrationPair('a', 'pairs', tmp_path / 'cloud.npy', tmp_path / 'cloud.npy',
                              np.eye(4), meta={'fragments': (0, 1)})
    for pair in (sim, suite, listed):
        assert isinstance(pair, PairLike), type(pair)
        assert isinstance(pair.meta, dict)
    assert isinstance(suite, InMemoryPair) and suite.load()[0] is source
    assert sim.category == 'kinect-sfm/easy' and suite.meta == {}
    assert listed.meta == {'fragments': (0, 1)}
    assert all(np.array_equal(a, b) for a, b in zip(listed.load(), (source, source)))


def test_scan_pairs_are_pair_like(tmp_path):
    room = synthetic_room(np.random.default_rng(0))
    built = make_scan_pair(room, name='room', variant='density')
    np.save(tmp_path / 'my_scan.npy', room.astype(np.float32))
    lazy = ScanDataset(tmp_path, split='all', variants=['density'], pairs_per_scan=1)[0]
    assert isinstance(built, ScanPair)
    for pair in (built, lazy):
        assert isinstance(pair, PairLike), type(pair)
        assert pair.meta['variant'] == 'density'


def test_bench_suite_pairs_keep_the_simulated_meta(monkeypatch):
    import vrhcf_core.sim

    def fake_make_pair(seed, *, scenario, difficulty):
        return Pair(f'room{seed}', _cloud(seed), _cloud(seed + 1), np.eye(4),
                    meta={'seed': seed, 'scenario': scenario, 'difficulty': difficulty,
                          'overlap': 0.4})

    monkeypatch.setattr(vrhcf_core.sim, 'make_pair', fake_make_pair)
    suite = make_suite(1, seed=7, scenarios=('kinect-lidar',), difficulties=('hard',),
                       progress=False)
    assert len(suite) == 1 and isinstance(suite[0], PairLike)
    assert suite[0].category == 'kinect_lidar/hard' and suite[0].name == 'kinect_lidar/hard/000'
    assert suite[0].meta == {'seed': 7, 'scenario': 'kinect-lidar', 'difficulty': 'hard',
                             'overlap': 0.4}


def test_bag_pairs_are_pair_like(tmp_path):
    path = bs.write_synthetic_bag(tmp_path / 'bag', frames=3, num_points=50)
    with BagPairDataset(path) as dataset:
        assert len(dataset) == 3
        pair = dataset[1]
        assert isinstance(pair, BagPair) and isinstance(pair, PairLike)
        assert pair.meta == {
            'bag': str(path), 'source_topic': bs.SOURCE_TOPIC, 'target_topic': bs.TARGET_TOPIC,
            'source_stamp_ns': pair.source_stamp_ns, 'target_stamp_ns': pair.target_stamp_ns,
            'source_frame': bs.SOURCE_FRAME, 'target_frame': bs.TARGET_FRAME,
            'skew_s': pytest.approx(0.02)}
        source, target = pair.load()
        assert source.shape == (50, 3) and target.shape == (50, 3)
        np.testing.assert_allclose(pair.T_target_source, bs.frame_transform(1), atol=1e-9)


def test_a_pair_without_meta_is_not_pair_like():
    class Bare:
        name, category = 'x', 'y'
        T_target_source = np.eye(4)

        def load(self):
            return _cloud(0), _cloud(1)

    assert not isinstance(Bare(), PairLike)
