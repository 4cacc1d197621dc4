"""RegisterNode describes each cloud once (the per-message feature cache), over the middleware.

A registrar with the per-cloud / pair split (test/support/feature_support.py) counts its
`describe` calls: a target cloud paired with several sources, or one pair registered again on
request, is described once; what the node publishes from cached features equals an uncached
`Registrar.register` of the same clouds; the cache stays bounded.
"""
from feature_support import CountingRegistrar, DescribingRegistrar
import numpy as np
import pytest
from ros_support import (
    NODE,
    SOURCE_FRAME,
    T_TARGET_SOURCE,
    TARGET_FRAME,
    cloud_msg,
    factory_for,
    offset_stamp,
    publish_pair,
    room_pair,
    running,
    setup_io,
    small_clouds,
    stamp_now,
)
from std_srvs.srv import Trigger

from msg_adapters import stamp_to_nanoseconds, transform_to_matrix

pytestmark = pytest.mark.ros


def values_of(under_test):
    return under_test.node.diagnostics_values()[2]


def publish_target_then_sources(peer, source_pub, target_pub, sources, target, transforms,
                                *, timeout_s=15.0):
    """One target, then each source 10 ms later than the last (all within the 50 ms slop),
    each published once the previous one's transform arrived; the stamps used."""
    base_ns = peer.node.get_clock().now().nanoseconds
    target_pub.publish(cloud_msg(target, TARGET_FRAME, offset_stamp(base_ns, 0.0)))
    stamps = []
    for index, source in enumerate(sources):
        stamp = offset_stamp(base_ns, 0.01 * (index + 1))
        source_pub.publish(cloud_msg(source, SOURCE_FRAME, stamp))
        stamps.append(stamp)
        assert peer.wait_for(lambda n=index + 1: len(transforms) >= n, timeout_s), \
            f'no transform for source {index}'
    return stamps


@pytest.mark.parametrize('pipeline, feature_threads', [(False, 1), (True, 2)])
def test_a_target_paired_with_n_sources_is_described_once(rng, pipeline, feature_threads):
    registrar = DescribingRegistrar(T_TARGET_SOURCE)
    parameters = {'warmup': False, 'pair_reuse': True, 'pipeline': pipeline,
                  'feature_threads': feature_threads}
    with running(registrar_factory=factory_for(registrar), parameters=parameters) as (
            under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        sources = [small_clouds(rng)[0] for _ in range(4)]
        target = small_clouds(rng)[1]
        stamps = publish_target_then_sources(peer, source_pub, target_pub, sources, target,
                                             transforms)
        assert [m.header.stamp for m in transforms] == stamps
        assert registrar.describes == {'source': 4, 'target': 1}
        assert registrar.pair_calls == 4
        # the last pair is counted just after its outputs went out
        assert peer.wait_for(lambda: values_of(under_test)['pairs_registered'] == 4, 5.0)
        values = values_of(under_test)
        assert values['pairs'] == 4 and values['pairs_dropped_stale'] == 0
        # each pair needed two clouds: 5 described, 3 times the target again
        assert (values['feature_cache_misses'], values['feature_cache_hits']) == (5, 3)
        for msg in transforms:
            assert np.allclose(transform_to_matrix(msg), T_TARGET_SOURCE, atol=1e-9)
        stages = {name for _, name in registrar.threads}
        assert len(under_test.node.worker.stages) == (2 if pipeline else 1)
        # the first pair's target in the helper thread with feature_threads 2
        assert ('vrhcf-describe-target' in stages) == (feature_threads == 2)


def test_registering_the_latest_pair_again_describes_nothing_new(rng):
    registrar = DescribingRegistrar(T_TARGET_SOURCE)
    parameters = {'warmup': False, 'mode': 'on_demand'}
    with running(registrar_factory=factory_for(registrar), parameters=parameters) as (
            under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        source, target = small_clouds(rng)
        publish_pair(peer, source_pub, target_pub, source, target)
        assert peer.wait_for(lambda: values_of(under_test)['pairs'] == 1, 10.0)
        assert not registrar.describes  # on_demand: nothing is described unasked
        for _ in range(3):
            response = peer.call(Trigger, f'{NODE}/register')
            assert response.success, response.message
        assert registrar.describes == {'source': 1, 'target': 1}
        assert registrar.pair_calls == 3


def test_cached_results_equal_uncached_registration_and_describe_once():
    from vrhcf_core import Registrar

    captured = {}

    def factory(config, *, device, weights):
        captured['config'] = config
        captured['registrar'] = CountingRegistrar(Registrar(config, device='cpu'))
        return captured['registrar']

    rng = np.random.default_rng(21)
    views = [room_pair(rng, source_points=6000, target_points=6000) for _ in range(3)]
    sources, target = [source for source, _ in views], views[0][1]
    parameters = {'preset': 'handcrafted', 'warmup': False, 'pair_reuse': True,
                  'min_confidence': 0.0, 'min_inliers': 3, 'min_inlier_ratio': 0.0,
                  'prior.max_deviation_deg': 0.0, 'prior.max_deviation_m': 0.0}
    with running(registrar_factory=factory, parameters=parameters) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        publish_target_then_sources(peer, source_pub, target_pub, sources, target, transforms,
                                    timeout_s=120.0)
        registrar = captured['registrar']
        assert registrar.describes == {'source': 3, 'target': 1}
    reference = Registrar(captured['config'], device='cpu')
    assert len(registrar.results) == 3
    for source, cached, msg in zip(sources, registrar.results, transforms):
        direct = reference.register(source, target)
        assert np.array_equal(cached.transformation, direct.transformation)
        assert np.array_equal(cached.correspondences, direct.correspondences)
        assert (cached.num_inliers, cached.confidence) == (direct.num_inliers,
                                                           direct.confidence)
        assert np.allclose(transform_to_matrix(msg), direct.transformation, atol=1e-9)


def test_the_node_cache_is_bounded(rng):
    registrar = DescribingRegistrar(T_TARGET_SOURCE)
    parameters = {'warmup': False, 'feature_cache.max_clouds': 2}
    with running(registrar_factory=factory_for(registrar), parameters=parameters) as (
            under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        stamps = []
        for index in range(5):
            source, target = small_clouds(rng)
            stamps.append(publish_pair(peer, source_pub, target_pub, source, target,
                                       stamp=stamp_now(peer.node)))
            assert peer.wait_for(lambda n=index + 1: len(transforms) >= n, 15.0)
        cache = under_test.node.describer.cache
        newest = {stamp_to_nanoseconds(stamp) for stamp in stamps[-2:]}
        assert len(cache) == 4
        assert {(key.side, key.stamp_ns) for key in cache.keys()} == {
            (side, stamp) for side in ('source', 'target') for stamp in newest}
        assert cache.stats.evictions == 6
        assert registrar.describes == {'source': 5, 'target': 5}
        assert values_of(under_test)['feature_cache_entries'] == 4


class SlowPairRegistrar(DescribingRegistrar):
    """A DescribingRegistrar whose pair half takes ``pair_delay_s``; ``spans`` records (thread,
    start, end) of each pair half."""

    def __init__(self, T, *, pair_delay_s: float, **kwargs) -> None:
        super().__init__(T, **kwargs)
        self.pair_delay_s = pair_delay_s
        self.spans: list[tuple[str, float, float]] = []
        self.pairs_started = 0

    def register_features(self, source, target):
        import threading
        import time

        started = time.monotonic()
        with self._count_lock:
            self.pairs_started += 1
        time.sleep(self.pair_delay_s)  # stands for the pair half's duration
        result = super().register_features(source, target)
        with self._count_lock:
            self.spans.append((threading.current_thread().name, started, time.monotonic()))
        return result


def test_two_registration_threads_register_two_pairs_at_once(rng):
    """registration_threads 2: a pair that arrives while another registers starts at once in
    the second thread (each thread describes its own two clouds), and both are published."""
    registrar = SlowPairRegistrar(T_TARGET_SOURCE, pair_delay_s=2.0)
    parameters = {'warmup': False, 'registration_threads': 2}
    with running(registrar_factory=factory_for(registrar), parameters=parameters) as (
            under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        base_ns = peer.node.get_clock().now().nanoseconds
        stamps = []
        for index in range(2):
            source, target = small_clouds(rng)
            stamps.append(publish_pair(peer, source_pub, target_pub, source, target,
                                       stamp=offset_stamp(base_ns, 0.2 * index)))
            # the second pair goes out while the first is in its pair half
            assert peer.wait_for(lambda n=index + 1: registrar.pairs_started >= n, 10.0)
        assert peer.wait_for(lambda: len(transforms) >= 2, 15.0)
        assert sorted((m.header.stamp.sec, m.header.stamp.nanosec) for m in transforms) == [
            (s.sec, s.nanosec) for s in stamps]
        (first_thread, _, first_end), (second_thread, second_start, _) = sorted(
            registrar.spans, key=lambda span: span[1])
        assert first_thread != second_thread
        assert second_start < first_end  # in flight together
        # counted just after its outputs went out
        assert peer.wait_for(lambda: values_of(under_test)['pairs_registered'] == 2, 5.0)
        assert values_of(under_test)['pairs_dropped_stale'] == 0
        # each registration thread described its own clouds (no helper thread for the target)
        assert {name for _, name in registrar.threads} == {first_thread, second_thread}
        assert under_test.node.worker.last.threads == 2


def test_pipeline_and_several_registration_threads_are_refused():
    from ros_support import NodeUnderTest

    from vrhcf_ros.register_node import StartupError

    with pytest.raises(StartupError, match='pipeline and registration_threads'):
        NodeUnderTest(registrar_factory=factory_for(DescribingRegistrar(T_TARGET_SOURCE)),
                      parameters={'pipeline': True, 'registration_threads': 2})
