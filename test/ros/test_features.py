"""The per-message feature cache and the pair describer (no ROS)."""
import threading

from feature_support import CountingRegistrar, DescribingRegistrar
import numpy as np
import pytest
from ros_support import T_TARGET_SOURCE, room_pair

from vrhcf_ros.features import (
    KDTREE_BYTES_PER_POINT,
    CloudKey,
    FeatureCache,
    PairDescriber,
    features_nbytes,
)
from vrhcf_ros.inputs import Cloud
from vrhcf_ros.pairing import Pair

TOPICS = {'source': '/camera/points', 'target': '/lidar/points'}


def key(side, stamp_ns, topic=None, frame='f'):
    return CloudKey(side, topic or TOPICS[side], stamp_ns, frame)


def cloud(points, stamp_ns, frame='f'):
    return Cloud(xyz=np.asarray(points, np.float32), frame_id=frame, stamp=None,
                 stamp_ns=stamp_ns, received_s=0.0)


class Computations:
    """compute() callables that count how often each key was computed."""

    def __init__(self):
        self.count = {}

    def __call__(self, name):
        def compute():
            self.count[name] = self.count.get(name, 0) + 1
            return f'features of {name}'
        return compute


def test_a_key_is_computed_once_then_served_from_the_cache():
    cache, computations = FeatureCache(nbytes=lambda value: 10), Computations()
    value, hit = cache.get(key('target', 1), computations('t1'))
    assert (value, hit) == ('features of t1', False)
    for _ in range(3):
        assert cache.get(key('target', 1), computations('t1')) == ('features of t1', True)
    assert computations.count == {'t1': 1}
    stats = cache.stats
    assert (stats.hits, stats.misses, stats.entries, stats.nbytes) == (3, 1, 1, 10)


def test_the_key_is_topic_stamp_frame_and_side():
    cache, computations = FeatureCache(nbytes=lambda value: 1), Computations()
    variants = [key('target', 1), key('target', 2), key('target', 1, frame='other'),
                key('target', 1, topic='/other/points'), key('source', 1)]
    for index, variant in enumerate(variants):
        assert cache.get(variant, computations(index))[1] is False
    assert computations.count == {index: 1 for index in range(len(variants))}


def test_bounded_per_side_least_recently_used_out():
    cache, computations = FeatureCache(max_clouds_per_side=3, nbytes=lambda value: 1), \
        Computations()
    for stamp in range(1, 4):
        cache.get(key('target', stamp), computations(stamp))
    cache.get(key('target', 1), computations(1))  # used again: now the most recent
    cache.get(key('source', 100), computations(100))  # the other side has its own bound
    cache.get(key('target', 4), computations(4))
    cache.get(key('target', 5), computations(5))
    assert cache.keys() == [key('target', 1), key('source', 100), key('target', 4),
                            key('target', 5)]
    assert cache.stats.evictions == 2 and len(cache) == 4
    for stamp in range(6, 50):  # a long stream stays bounded
        cache.get(key('target', stamp), computations(stamp))
    assert len(cache) == 4 and cache.stats.nbytes == 4
    assert cache.get(key('target', 2), computations(2))[1] is False  # evicted: computed again


def test_bounded_in_bytes_but_keeps_the_newest_entry():
    sizes = {'a': 40, 'b': 40, 'c': 40, 'huge': 500}
    cache = FeatureCache(max_clouds_per_side=10, max_bytes=100, nbytes=lambda v: sizes[v])
    for name in ('a', 'b'):
        cache.get(key('target', ord(name)), lambda name=name: name)
    assert cache.stats.nbytes == 80
    cache.get(key('source', 1), lambda: 'c')
    assert cache.keys() == [key('target', ord('b')), key('source', 1)]  # 'a' out: 120 > 100
    cache.get(key('source', 2), lambda: 'huge')
    assert cache.keys() == [key('source', 2)] and cache.stats.nbytes == 500


def test_concurrent_requests_for_one_key_compute_it_once():
    cache = FeatureCache(nbytes=lambda value: 1)
    release, started, calls, results = threading.Event(), threading.Event(), [], []

    def slow():
        calls.append(threading.current_thread().name)
        started.set()
        assert release.wait(10.0)
        return object()

    threads = [threading.Thread(target=lambda: results.append(cache.get(key('target', 7), slow)))
               for _ in range(4)]
    threads[0].start()
    assert started.wait(10.0)
    for thread in threads[1:]:
        thread.start()
    release.set()
    for thread in threads:
        thread.join(10.0)
    assert len(calls) == 1
    assert len({id(value) for value, _ in results}) == 1
    assert sorted(hit for _, hit in results) == [False, True, True, True]
    assert (cache.stats.misses, cache.stats.hits) == (1, 3)


def test_a_failed_computation_reaches_every_waiter_and_is_not_cached():
    cache = FeatureCache(nbytes=lambda value: 1)

    def broken():
        raise ValueError('cloud has no finite points')

    with pytest.raises(ValueError, match='no finite points'):
        cache.get(key('source', 1), broken)
    assert len(cache) == 0 and cache.stats.failures == 1
    assert cache.get(key('source', 1), lambda: 'fixed') == ('fixed', False)


def test_invalid_bounds_are_refused():
    with pytest.raises(ValueError, match='max_clouds_per_side'):
        FeatureCache(max_clouds_per_side=0)
    with pytest.raises(ValueError, match='max_bytes'):
        FeatureCache(max_bytes=0)


def test_features_nbytes_counts_arrays_and_the_tree_once_built(rng):
    from vrhcf_core.registrar import CloudFeatures

    points = rng.uniform(0.0, 1.0, (1000, 3)).astype(np.float32)
    features = CloudFeatures('target', points, points[:100], np.ones((100, 32), np.float32),
                             points[:200])
    arrays = points.nbytes + points[:100].nbytes + 100 * 32 * 4 + points[:200].nbytes
    assert features_nbytes(features) == arrays
    assert features.tree is not None
    assert features_nbytes(features) == arrays + KDTREE_BYTES_PER_POINT * 1000


def test_pair_describer_describes_both_sides_at_once_and_each_cloud_once(rng):
    registrar = DescribingRegistrar(T_TARGET_SOURCE)
    describer = PairDescriber(registrar, FeatureCache(), TOPICS, parallel=True)
    target = cloud(rng.uniform(-2, 2, (300, 3)), 10)
    for index in range(4):  # one target paired with four sources
        source = cloud(rng.uniform(-2, 2, (300, 3)), 10 + index)
        source_features, target_features = describer(Pair(source, target, 0.0, 0.0))
        assert source_features.side == 'source' and target_features.side == 'target'
        assert np.array_equal(source_features.points, source.xyz)
        assert np.array_equal(target_features.points, target.xyz)
        assert target_features._tree is not None  # the pair half's KD-tree is built already
    assert registrar.describes == {'source': 4, 'target': 1}
    # The first pair described its target in the helper thread while the caller did the source
    sides = dict(registrar.threads[:2])
    assert sides['target'] == 'vrhcf-describe-target'
    assert sides['source'] == threading.current_thread().name
    stats = describer.cache.stats
    assert (stats.misses, stats.hits) == (5, 3)


def test_pair_describer_in_sequence_and_errors(rng):
    registrar = DescribingRegistrar(T_TARGET_SOURCE)
    describer = PairDescriber(registrar, FeatureCache(), TOPICS, parallel=False)
    pair = Pair(cloud(rng.uniform(-2, 2, (300, 3)), 1), cloud(rng.uniform(-2, 2, (300, 3)), 1),
                0.0, 0.0)
    describer(pair)
    assert {name for _, name in registrar.threads} == {threading.current_thread().name}

    def broken(points, *, side):
        raise ValueError(f'{side}: unusable')

    registrar.describe = broken
    for parallel in (False, True):
        describer = PairDescriber(registrar, FeatureCache(), TOPICS, parallel=parallel)
        with pytest.raises(ValueError, match='unusable'):
            describer(pair)


def test_cached_registration_equals_the_uncached_one():
    """register_features on cached features == register on the raw clouds, bit for bit."""
    from vrhcf_core import Registrar, RegistrationConfig

    config = RegistrationConfig.preset('handcrafted')
    rng = np.random.default_rng(5)
    clouds = [room_pair(rng, source_points=6000, target_points=6000) for _ in range(3)]
    target = clouds[0][1]
    registrar = CountingRegistrar(Registrar(config, device='cpu'))
    describer = PairDescriber(registrar, FeatureCache(), TOPICS, parallel=True)
    reference = Registrar(config, device='cpu')
    for index, (source, _) in enumerate(clouds):  # three sources against one target
        features = describer(Pair(cloud(source, 100 + index), cloud(target, 100), 0.0, 0.0))
        cached = registrar.register_features(*features)
        direct = reference.register(source, target)
        assert np.array_equal(cached.transformation, direct.transformation)
        assert np.array_equal(cached.correspondences, direct.correspondences)
        assert np.array_equal(cached.inlier_mask, direct.inlier_mask)
        assert (cached.converged, cached.num_inliers, cached.confidence, cached.fitness) == (
            direct.converged, direct.num_inliers, direct.confidence, direct.fitness)
    assert registrar.describes == {'source': 3, 'target': 1}
