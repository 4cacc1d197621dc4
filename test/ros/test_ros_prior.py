"""The node's prior and life cycle through the real middleware: initial guess and its gate,
restore on start (relative to $ROS_HOME) and republish, ICP from the prior, ~/pose, stream
diagnostics going WARN within 2 s of a stream stopping."""
import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
import numpy as np
import pytest
from ros_support import (
    FAR,
    LATCHED,
    NODE,
    SOURCE_FRAME,
    T_TARGET_SOURCE,
    TARGET_FRAME,
    FakeTfTree,
    GroundTruthRegistrar,
    RecordingTfSink,
    counting_confidence_model,
    diagnostics_status,
    diagnostics_values,
    factory_for,
    guess_parameters,
    make_T,
    publish_pair,
    registered,
    running,
    setup_io,
    small_clouds,
)

from msg_adapters import transform_to_matrix
from vrhcf_core.calibration import ExtrinsicCalibrator, save_calibration
from vrhcf_ros.prior import deviation

pytestmark = pytest.mark.ros



def test_results_far_from_the_initial_guess_are_rejected(rng):
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE, noise=lambda: FAR)
    parameters = {'warmup': False, **guess_parameters(T_TARGET_SOURCE)}
    with running(registrar_factory=factory_for(registrar),
                 parameters=parameters) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        source, target = small_clouds(rng)
        publish_pair(peer, source_pub, target_pub, source, target)
        assert peer.wait_for(registered(under_test, 1), 15.0)
        level, message, values = under_test.node.diagnostics_values()
        assert values['quality_rejected.prior_deviation'] == 1 and not transforms
        assert values['prior'] == 'initial_guess'
        assert 'from the prior (initial_guess)' in message

        registrar.noise = None  # now it agrees with the guess
        publish_pair(peer, source_pub, target_pub, source, target)
        assert peer.wait_for(lambda: len(transforms) == 1, 15.0)
        # Widening the gate lets the far result through: it is a gate, not a filter.
        under_test.node.set_parameters([_parameter('prior.max_deviation_deg', 45.0),
                                        _parameter('prior.max_deviation_m', 1.0)])
        registrar.noise = lambda: FAR
        publish_pair(peer, source_pub, target_pub, source, target)
        assert peer.wait_for(lambda: len(transforms) == 2, 15.0)


def _parameter(name, value):
    from rclpy.parameter import Parameter

    return Parameter(name, value=value)


def write_calibration(path, T):
    calibrator = ExtrinsicCalibrator(min_samples=2)
    for _ in range(4):
        estimate = calibrator.add(T)
    save_calibration(path, estimate, parent_frame=TARGET_FRAME, child_frame=SOURCE_FRAME,
                     measured_frames=(TARGET_FRAME, SOURCE_FRAME))


def test_calibration_restored_on_start_from_ros_home(rng, tmp_path, monkeypatch):
    ros_home = tmp_path / 'ros_home'
    monkeypatch.setenv('ROS_HOME', str(ros_home))
    monkeypatch.chdir(tmp_path)  # a relative calibration_file must not land here
    write_calibration(ros_home / 'rig' / 'cal.yaml', T_TARGET_SOURCE)
    tree = FakeTfTree({TARGET_FRAME: ('base_link', np.eye(4))})
    sink = RecordingTfSink(tree)
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE, noise=lambda: FAR)
    parameters = {'mode': 'calibrate', 'warmup': False, 'calibration_file': 'rig/cal.yaml'}
    with running(registrar_factory=factory_for(registrar), parameters=parameters,
                 tf_tree=tree, tf_sink=sink) as (under_test, peer):
        restored = peer.collect(TransformStamped, f'{NODE}/transform', LATCHED)
        poses = peer.collect(PoseWithCovarianceStamped, f'{NODE}/pose', LATCHED)
        assert peer.wait_for(lambda: restored and poses, 15.0)
        assert np.allclose(transform_to_matrix(restored[0]), T_TARGET_SOURCE, atol=1e-6)
        assert poses[0].header.frame_id == TARGET_FRAME
        covariance = np.array(poses[0].pose.covariance).reshape(6, 6)
        assert np.all(np.isfinite(covariance)) and np.all(np.diag(covariance) >= 0.0)
        # Republished on /tf_static once tf has settled (the camera frame has no parent here).
        assert peer.wait_for(lambda: sink.sent, 15.0)
        assert sink.sent[0][:2] == (TARGET_FRAME, SOURCE_FRAME) and sink.sent[0][4]

        source_pub, target_pub, transforms = setup_io(peer, under_test)
        source, target = small_clouds(rng)
        publish_pair(peer, source_pub, target_pub, source, target)
        assert peer.wait_for(registered(under_test, 1), 15.0)
        values = under_test.node.diagnostics_values()[2]
        assert values['prior'] == 'calibration_file'
        assert values['quality_rejected.prior_deviation'] == 1  # far from the restored one
        assert len(transforms) == 1  # only the restored transform
        response = _save(peer)
        assert not response.success  # nothing calibrated in this run yet
    assert not (tmp_path / 'rig').exists() and not sink.violations


def _save(peer):
    from std_srvs.srv import Trigger

    return peer.call(Trigger, f'{NODE}/save_calibration')


def test_failed_global_registration_recovered_by_icp_from_the_prior(rng):
    wrong = make_T([0.4, 0.0, 0.2], [0.5, -0.3, 0.0])
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE, confidence=0.1, noise=lambda: wrong)
    registrar.confidence_model = counting_confidence_model()
    guess = T_TARGET_SOURCE @ make_T([0.0, math.radians(0.5), 0.0], [0.01, 0.0, -0.01])
    parameters = {'warmup': False, 'source.min_range_m': 0.0, 'target.min_range_m': 0.0,
                  **guess_parameters(guess)}
    with running(registrar_factory=factory_for(registrar),
                 parameters=parameters) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        poses = peer.collect(PoseWithCovarianceStamped, f'{NODE}/pose', LATCHED)
        source, target = small_clouds(rng, 3000)
        publish_pair(peer, source_pub, target_pub, source, target)
        assert peer.wait_for(lambda: transforms, 30.0)
        T = transform_to_matrix(transforms[0])
        assert deviation(T, T_TARGET_SOURCE)[1] < 0.005  # ICP found the truth
        assert deviation(T, T_TARGET_SOURCE)[0] < 0.1
        assert peer.wait_for(lambda: poses, 10.0)
        covariance = np.array(poses[0].pose.covariance).reshape(6, 6)
        assert poses[0].header.frame_id == TARGET_FRAME
        assert np.all(np.diag(covariance) > 0) and np.all(np.isfinite(covariance))

        # Without a confidence model nothing can judge the ICP pose: no fallback.
        registrar.confidence_model = None
        publish_pair(peer, source_pub, target_pub, source, target)
        assert peer.wait_for(registered(under_test, 2), 30.0)
        values = under_test.node.diagnostics_values()[2]
        assert values['quality_rejected.min_confidence'] == 1 and len(transforms) == 1


def topic_levels(array):
    return {s.name.split(': ', 1)[1]: s.level for s in array.status
            if s.name.endswith('topic status')}


def test_stream_status_warns_within_two_seconds_of_a_stream_stopping(rng):
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE)
    with running(registrar_factory=factory_for(registrar),
                 parameters={'warmup': False}) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        diagnostics = peer.collect(DiagnosticArray, '/diagnostics')
        source, target = small_clouds(rng, 200)
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:  # 10 Hz for 3 s
            stamp = publish_pair(peer, source_pub, target_pub, source, target)
            time.sleep(0.1)  # the streams' period: what is tested is a stream stopping
        stopped_ns = stamp.sec * 10**9 + stamp.nanosec

        def stamped_after(offset_s):
            return [d for d in diagnostics
                    if d.header.stamp.sec * 10**9 + d.header.stamp.nanosec
                    >= stopped_ns + offset_s * 1e9]
        assert peer.wait_for(lambda: len(stamped_after(2.0)) >= 2, 20.0)
        streaming = [d for d in diagnostics if d not in stamped_after(0.0)][-1]
        assert set(topic_levels(streaming).values()) == {DiagnosticStatus.OK}, \
            [(s.name, s.message) for s in streaming.status]
        # Every report computed 2 s or more after the last cloud says the streams stopped.
        for array in stamped_after(2.0):
            levels = topic_levels(array)
            assert set(levels) == {'/source/points topic status', '/target/points topic status'}
            assert all(level >= DiagnosticStatus.WARN for level in levels.values()), levels
            status = diagnostics_status(array, '/source/points topic status')
            assert 'No data for' in status.message
            assert float(diagnostics_values(array, '/source/points topic status')[
                'Seconds since last message']) > 1.0
