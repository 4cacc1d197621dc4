"""Modes of RegisterNode: on_demand, calibrate, and responsiveness while registering."""
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
import numpy as np
import pytest
from ros_support import (
    LATCHED,
    NODE,
    RELIABLE,
    SOURCE_FRAME,
    T_TARGET_SOURCE,
    TARGET_FRAME,
    GroundTruthRegistrar,
    cloud_msg,
    diagnostics_values,
    factory_for,
    make_T,
    publish_pair,
    rotation_error_deg,
    running,
    setup_io,
    small_clouds,
    stamp_now,
)
from std_srvs.srv import Trigger

from msg_adapters import transform_to_matrix
from vrhcf_core.calibration import load_calibration

pytestmark = pytest.mark.ros


def test_on_demand_registers_latest_pair_only_when_asked(rng):
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE)
    with running(registrar_factory=factory_for(registrar),
                 parameters={'mode': 'on_demand', 'warmup': False}) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        response = peer.call(Trigger, f'{NODE}/register')
        assert not response.success and 'no source/target pair' in response.message

        source, target = small_clouds(rng)
        stamps = [publish_pair(peer, source_pub, target_pub, source, target)]
        assert peer.wait_for(lambda: under_test.node.diagnostics_values()[2]['pairs'] == 1, 10)
        stamps.append(publish_pair(peer, source_pub, target_pub, source, target))
        assert peer.wait_for(lambda: under_test.node.diagnostics_values()[2]['pairs'] == 2, 10)
        # Nothing happens unasked. An absence has no event to wait for: the pairs are counted,
        # so give a registration they would wrongly start half a second to show.
        assert not peer.wait_for(lambda: registrar.calls or transforms, 0.5)

        response = peer.call(Trigger, f'{NODE}/register')
        assert response.success, response.message
        assert 'fitness=0.900' in response.message and 'inliers=80/100' in response.message
        assert peer.wait_for(lambda: len(transforms) == 1, 10.0)
        assert transforms[0].header.stamp == stamps[-1]
        assert registrar.calls == 1

        registrar.pose_failed = True
        response = peer.call(Trigger, f'{NODE}/register')
        assert not response.success and 'quality gate' in response.message


def test_service_answers_fast_while_registering(rng):
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE, delay_s=6.0)
    with running(registrar_factory=factory_for(registrar),
                 parameters={'warmup': False}) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        client = peer.node.create_client(Trigger, f'{NODE}/reset_calibration')
        assert client.wait_for_service(timeout_sec=15.0)
        source, target = small_clouds(rng)
        publish_pair(peer, source_pub, target_pub, source, target)
        assert registrar.started.wait(15.0)
        for _ in range(7):
            assert under_test.node.worker.busy
            future = client.call_async(Trigger.Request())
            assert peer.wait_for(future.done, 5.0, interval_s=0.001)
            assert future.result().success
        # All seven were answered during the 6 s registration: none waited for it. How fast
        # they are depends on the machine's load: `benchmarks/bench_node.py run` reports the
        # node's service round trips while it registers.
        assert under_test.node.worker.busy
        # Pairs arriving meanwhile replace each other in the single slot and are counted.
        pairs = under_test.node.diagnostics_values()[2]['pairs']
        for count in range(1, 4):
            publish_pair(peer, source_pub, target_pub, source, target)
            assert peer.wait_for(
                lambda count=count: under_test.node.diagnostics_values()[2]['pairs']
                == pairs + count, 10.0)
        assert peer.wait_for(
            lambda: under_test.node.diagnostics_values()[2]['pairs_dropped_stale'] >= 2, 10.0)


def test_calibrate_mode_converges_and_saves(rng, tmp_path):
    noise_rng = np.random.default_rng(3)
    counter = {'n': 0}

    def noise():
        counter['n'] += 1
        if counter['n'] % 7 == 0:  # a wrong registration that still passed the gate
            return make_T(noise_rng.normal(0.0, 0.5, 3), noise_rng.normal(0.0, 0.3, 3))
        return make_T(noise_rng.normal(0.0, np.radians(0.5), 3), noise_rng.normal(0.0, 0.005, 3))

    registrar = GroundTruthRegistrar(T_TARGET_SOURCE, noise=noise)
    path = tmp_path / 'rig' / 'extrinsic.yaml'
    # The gate around the running calibration is off: the calibrator's own outlier rejection
    # is under test here (test_converged_calibration_gates_new_results has the gate).
    parameters = {'mode': 'calibrate', 'warmup': False, 'calibration_file': str(path),
                  'calibration.min_samples': 8, 'calibration.rotation_tolerance_deg': 0.3,
                  'calibration.translation_tolerance_m': 0.005, 'prior.max_deviation_deg': 0.0,
                  'prior.max_deviation_m': 0.0}
    factory = factory_for(registrar)
    with running(registrar_factory=factory, parameters=parameters) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        poses = peer.collect(PoseWithCovarianceStamped, f'{NODE}/calibration', LATCHED)
        diagnostics = peer.collect(DiagnosticArray, '/diagnostics')
        response = peer.call(Trigger, f'{NODE}/save_calibration')
        assert not response.success and 'no calibration samples' in response.message

        source, target = small_clouds(rng)
        for index in range(24):
            publish_pair(peer, source_pub, target_pub, source, target)
            assert peer.wait_for(lambda n=index + 1: len(transforms) >= n, 15.0)
        assert peer.wait_for(lambda: len(poses) >= 24, 10.0)

        T = transform_to_matrix(transforms[-1])
        assert rotation_error_deg(T[:3, :3], T_TARGET_SOURCE[:3, :3]) < 0.5
        assert np.linalg.norm(T[:3, 3] - T_TARGET_SOURCE[:3, 3]) < 0.005
        pose = poses[-1]
        assert pose.header.frame_id == TARGET_FRAME
        covariance = np.array(pose.pose.covariance).reshape(6, 6)
        assert np.all(np.diag(covariance) > 0.0) and np.all(np.diag(covariance) < 1e-3)

        def converged_with_all_samples():
            # /diagnostics runs at 1 Hz: wait for a report taken after the 24th sample
            return any(diagnostics_values(d).get('calibration_converged') == 'True'
                       and diagnostics_values(d).get('calibration_samples') == '24'
                       for d in diagnostics)
        assert peer.wait_for(converged_with_all_samples, 5.0), diagnostics_values(diagnostics[-1])
        values = [diagnostics_values(d) for d in diagnostics
                  if diagnostics_values(d).get('calibration_samples') == '24'][-1]
        assert values['calibration_converged'] == 'True'
        assert int(values['calibration_inliers']) <= 24 - 3  # the 3 wrong ones are rejected
        assert 0.1 < float(values['calibration_rotation_spread_deg']) < 2.0

        response = peer.call(Trigger, f'{NODE}/save_calibration')
        assert response.success and 'converged' in response.message, response.message
        T_saved, fields = load_calibration(path)
        assert np.allclose(T_saved, T, atol=1e-6)
        assert fields['parent_frame'] == TARGET_FRAME and fields['child_frame'] == SOURCE_FRAME
        assert fields['converged'] is True
        # The default child frame is the camera cloud's optical frame; without tf to check it
        # has no parent, no URDF joint is written for it.
        assert not path.with_suffix('.urdf').exists()
        assert 'calibration.child_frame is empty' in response.message

        response = peer.call(Trigger, f'{NODE}/reset_calibration')
        assert response.success and 'forgot 24' in response.message


def test_converged_calibration_gates_new_results(rng):
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE)
    parameters = {'mode': 'calibrate', 'warmup': False, 'calibration.min_samples': 3}
    with running(registrar_factory=factory_for(registrar),
                 parameters=parameters) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        source, target = small_clouds(rng)
        for index in range(3):
            publish_pair(peer, source_pub, target_pub, source, target)
            assert peer.wait_for(lambda n=index + 1: len(transforms) >= n, 15.0)
        values = under_test.node.diagnostics_values()[2]
        assert values['calibration_converged'] is True and values['prior'] == 'calibration'
        registrar.noise = lambda: make_T([0.0, 0.3, 0.0], [0.0, 0.0, 0.2])  # 17 deg off
        publish_pair(peer, source_pub, target_pub, source, target)
        assert peer.wait_for(lambda: under_test.node.diagnostics_values()[2][
            'pairs_registered'] == 4, 15.0)
        values = under_test.node.diagnostics_values()[2]
        assert values['quality_rejected.prior_deviation'] == 1
        assert values['calibration_samples'] == 3 and len(transforms) == 3


def test_stale_input_counts_and_every_output_has_a_source_stamp(rng):
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE, delay_s=0.3)
    with running(registrar_factory=factory_for(registrar),
                 parameters={'warmup': False}) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        source, target = small_clouds(rng)
        stamps = set()
        for _ in range(20):
            stamp = stamp_now(peer.node)
            stamps.add((stamp.sec, stamp.nanosec))
            source_pub.publish(cloud_msg(source, SOURCE_FRAME, stamp))
            target_pub.publish(cloud_msg(target, TARGET_FRAME, stamp))
            time.sleep(0.05)  # the input stream's period (20 Hz), faster than 0.3 s registrations
        assert peer.wait_for(lambda: not under_test.node.worker.busy
                             and not under_test.node.worker.has_pending, 15.0)
        # the last accepted pair's transform reaches the peer after the worker is idle
        assert peer.wait_for(lambda: len(transforms) == under_test.node.diagnostics_values()[2][
            'pairs_accepted'], 10.0)
        _, _, values = under_test.node.diagnostics_values()
        assert values['pairs'] == values['pairs_registered'] + values['pairs_dropped_stale']
        assert len(transforms) == values['pairs_accepted'] == values['pairs_registered']
        assert values['pairs_dropped_stale'] > 0
        assert all((t.header.stamp.sec, t.header.stamp.nanosec) in stamps for t in transforms)


def test_sim_time_and_time_jumps(rng):
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock

    registrar = GroundTruthRegistrar(T_TARGET_SOURCE)
    parameters = {'use_sim_time': True, 'warmup': False}
    with running(registrar_factory=factory_for(registrar),
                 parameters=parameters) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        source, target = small_clouds(rng)
        # Before /clock arrives the node's clock reads 0: stamps are not judged "future".
        publish_pair(peer, source_pub, target_pub, source, target, stamp=Time(sec=100))
        assert peer.wait_for(lambda: len(transforms) == 1, 15.0)

        clock_pub = peer.publisher(Clock, '/clock', RELIABLE)
        assert peer.wait_for_subscribers(clock_pub)
        clock_pub.publish(Clock(clock=Time(sec=101)))
        assert peer.wait_for(
            lambda: under_test.node.get_clock().now().nanoseconds == 101 * 10**9, 10.0)
        publish_pair(peer, source_pub, target_pub, source, target, stamp=Time(sec=200))
        assert peer.wait_for(lambda: under_test.node.diagnostics_values()[2].get(
            'rejected.source.future_stamp') == 1, 10.0)

        # The bag loops: time goes back; pairing restarts and keeps working.
        publish_pair(peer, source_pub, target_pub, source, target, stamp=Time(sec=101))
        assert peer.wait_for(lambda: len(transforms) == 2, 15.0)
        publish_pair(peer, source_pub, target_pub, source, target, stamp=Time(sec=50))
        assert peer.wait_for(lambda: len(transforms) == 3, 15.0)
        assert transforms[-1].header.stamp == Time(sec=50)
        assert under_test.node.diagnostics_values()[2]['time_jumps'] >= 1


def test_nothing_published_after_shutdown_begins(rng):
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE, delay_s=1.5)
    with running(registrar_factory=factory_for(registrar),
                 parameters={'warmup': False}) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        diagnostics = peer.collect(DiagnosticArray, '/diagnostics')
        source, target = small_clouds(rng)
        publish_pair(peer, source_pub, target_pub, source, target)
        assert registrar.started.wait(15.0)
        assert peer.wait_for(lambda: len(diagnostics) >= 1, 5.0)
        under_test.node.begin_shutdown()
        seen = len(diagnostics)
        # the registration in flight finishes after shutdown began
        assert peer.wait_for(lambda: registrar.calls == 1 and not under_test.node.worker.busy,
                             15.0)
        # An absence has no event to wait for: give the registration's output, and the
        # diagnostics timer (1 s), which keeps firing, two seconds to show.
        assert not peer.wait_for(lambda: transforms or len(diagnostics) > seen + 1, 2.0)
        assert registrar.calls == 1 and not under_test.node.worker.busy
        assert not transforms
        assert len(diagnostics) <= seen + 1  # at most one already in flight
