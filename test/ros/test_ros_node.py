"""RegisterNode over the real middleware: outputs, quality gate, bad input, QoS, parameters.

The registrar is a test double here (its transform is the ground truth) so that each test checks
the node's behaviour, not the pipeline's accuracy; test_ros_e2e.py runs the real pipeline.
"""
import math

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import TransformStamped
import numpy as np
import pytest
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from ros_support import (
    BEST_EFFORT,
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
    publish_pair,
    running,
    setup_io,
    small_clouds,
    stamp_now,
)
from sensor_msgs.msg import PointCloud2, PointField
from visualization_msgs.msg import Marker, MarkerArray

from msg_adapters import WARN, transform_to_matrix
from vrhcf_core.config import AcceptanceConfig
from vrhcf_ros import params
from vrhcf_ros.estimator import verdict

pytestmark = pytest.mark.ros


def test_node_defaults_are_the_library_acceptance():
    defaults = {spec.name: spec.default for spec in params.GENERAL_SPECS}
    library = AcceptanceConfig()
    assert 'min_fitness' not in defaults
    for name in params.ACCEPTANCE_FIELDS:
        assert defaults[name] == getattr(library, name), name


def test_only_non_quality_checks_in_the_node():
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE)
    result = registrar.register(np.zeros((100, 3), np.float32), None)
    assert verdict(result) == ('', '')
    registrar.confidence = 0.2  # below the library's min_confidence 0.5
    assert verdict(registrar.register(np.zeros((100, 3), np.float32), None))[0] == \
        'min_confidence'
    result.transformation = np.diag([2.0, 1.0, 1.0, 1.0])
    assert verdict(result)[0] == 'invalid_transform'


def test_transform_markers_diagnostics(rng):
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE)
    parameters = {'publish_aligned_points': True, 'max_marker_lines': 50}
    with running(registrar_factory=factory_for(registrar),
                 parameters=parameters) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        markers = peer.collect(MarkerArray, f'{NODE}/correspondences')
        aligned = peer.collect(PointCloud2, f'{NODE}/aligned_points')
        diagnostics = peer.collect(DiagnosticArray, '/diagnostics')
        source, target = small_clouds(rng)
        stamps = []
        for _ in range(3):
            stamps.append(publish_pair(peer, source_pub, target_pub, source, target))
            assert peer.wait_for(lambda n=len(stamps): len(transforms) >= n, 15.0)
        assert peer.wait_for(lambda: len(markers) >= 3 and len(aligned) >= 1, 10.0)

        msg = transforms[-1]
        assert msg.header.frame_id == TARGET_FRAME
        assert msg.child_frame_id == SOURCE_FRAME
        assert msg.header.stamp == stamps[-1]
        assert np.allclose(transform_to_matrix(msg), T_TARGET_SOURCE, atol=1e-6)

        marker_msg = markers[-1]
        assert marker_msg.markers[0].action == Marker.DELETEALL
        lines = [m for m in marker_msg.markers if m.type == Marker.LINE_LIST]
        assert lines and all(m.header.frame_id == TARGET_FRAME for m in lines)
        assert sum(len(m.points) for m in lines) // 2 <= 50
        assert marker_msg.markers[1].header.stamp == stamps[-1]

        cloud = aligned[-1]
        assert cloud.header.frame_id == TARGET_FRAME and cloud.width == len(source)

        # A late subscriber still gets the last transform (transient local, depth 1).
        late = peer.collect(TransformStamped, f'{NODE}/transform', LATCHED)
        assert peer.wait_for(lambda: len(late) == 1, 10.0)
        assert late[0].header.stamp == stamps[-1]

        assert peer.wait_for(lambda: any(
            diagnostics_values(d).get('pairs_accepted') == '3' for d in diagnostics), 5.0)
        array = [d for d in diagnostics if diagnostics_values(d).get('pairs_accepted') == '3'][-1]
        status = array.status[0]
        values = diagnostics_values(array)
        assert status.level == DiagnosticStatus.OK, status.message
        assert status.name.startswith('vrhcf_register')
        assert status.hardware_id == f'{SOURCE_FRAME}+{TARGET_FRAME}'
        assert values['device'] == 'cpu'
        assert 'accepted' in status.message
        for key in ('source_rate_hz', 'target_rate_hz', 'pairs', 'pairs_dropped_stale',
                    'last_latency_s', 'last_fitness', 'last_confidence', 'last_inliers',
                    'device', 'mode', 'rejected_total', 'quality_rejected_total'):
            assert key in values, key
        assert values['last_inliers'] == '80' and float(values['last_fitness']) == 0.9
        assert 0.0 <= float(values['last_latency_s']) < 10.0
        assert values['scale_note'] == ''  # room-sized clouds under a room-sized preset


def test_street_scale_clouds_under_a_room_sized_preset_are_a_warning(rng):
    """Clouds 40 m across (over a tenth of their points beyond 8 m of the median) under the
    default, room-sized preset: the node still registers and publishes, and its registration
    status says WARN, naming the frames and `preset: outdoor`."""
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE)
    with running(registrar_factory=factory_for(registrar)) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        source = rng.uniform(-20.0, 20.0, (500, 3)).astype(np.float32)
        target = (source @ T_TARGET_SOURCE[:3, :3].T + T_TARGET_SOURCE[:3, 3]).astype(np.float32)
        publish_pair(peer, source_pub, target_pub, source, target)
        assert peer.wait_for(lambda: len(transforms) == 1, 15.0)
        level, message, values = under_test.node.diagnostics_values()
        assert level == WARN, message
        assert f'{SOURCE_FRAME} -> {TARGET_FRAME}: both clouds are street-scale' in message
        assert 'parameter preset: outdoor' in message
        assert values['scale_note'].startswith(f'{SOURCE_FRAME} -> {TARGET_FRAME}')


def test_quality_gate_keeps_last_good_transform(rng):
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE)
    with running(registrar_factory=factory_for(registrar),
                 parameters={'min_confidence': 0.5}) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        diagnostics = peer.collect(DiagnosticArray, '/diagnostics')
        source, target = small_clouds(rng)
        good_stamp = publish_pair(peer, source_pub, target_pub, source, target)
        assert peer.wait_for(lambda: len(transforms) == 1, 15.0)

        registrar.confidence = 0.1  # below min_confidence
        registrar.T = np.eye(4)
        publish_pair(peer, source_pub, target_pub, source, target)
        assert peer.wait_for(lambda: registrar.calls >= 2, 10.0)
        registrar.confidence, registrar.pose_failed = 0.9, True
        publish_pair(peer, source_pub, target_pub, source, target)

        def rejected_twice():
            return any(diagnostics_values(d).get('quality_rejected_total') == '2'
                       for d in diagnostics)
        assert peer.wait_for(rejected_twice, 10.0)
        assert len(transforms) == 1 and transforms[0].header.stamp == good_stamp
        array = [d for d in diagnostics
                 if diagnostics_values(d).get('quality_rejected_total') == '2'][-1]
        values = diagnostics_values(array)
        assert values['quality_rejected.min_confidence'] == '1'
        assert values['quality_rejected.pose_failed'] == '1'
        assert array.status[0].level == DiagnosticStatus.WARN
        assert 'keeping the last good transform' in array.status[0].message


def bad_clouds(peer, source):
    """(reason, message) for each malformed or unusable input."""
    stamp = stamp_now(peer.node)
    cases = []
    msg = cloud_msg(source, '', stamp)
    cases.append(('empty_frame_id', msg))
    msg = cloud_msg(source, SOURCE_FRAME, stamp)
    msg.header.stamp.sec, msg.header.stamp.nanosec = 0, 0
    cases.append(('zero_stamp', msg))
    msg = cloud_msg(source, SOURCE_FRAME, stamp)
    msg.header.stamp.sec += 3600
    cases.append(('future_stamp', msg))
    msg = cloud_msg(source, SOURCE_FRAME, stamp)
    msg.data = msg.data[:len(msg.data) // 2]  # truncated payload
    cases.append(('malformed', msg))
    msg = cloud_msg(source, SOURCE_FRAME, stamp)
    msg.fields = [f for f in msg.fields if f.name != 'z']
    cases.append(('malformed', msg))
    msg = cloud_msg(source, SOURCE_FRAME, stamp)
    msg.fields[0].datatype = PointField.INT8
    cases.append(('malformed', msg))
    cases.append(('too_few_points', cloud_msg(source[:10], SOURCE_FRAME, stamp)))
    nan = source.copy()
    nan[10:] = np.nan
    cases.append(('too_few_points', cloud_msg(nan, SOURCE_FRAME, stamp)))  # found when decoded
    msg = cloud_msg(source[:1], SOURCE_FRAME, stamp)
    msg.width, msg.height = 100_000, 100_000  # absurd size claimed in the header
    cases.append(('too_large', msg))
    return cases


def test_bad_input_fuzz(rng):
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE)
    with running(registrar_factory=factory_for(registrar),
                 parameters={'warn_period_s': 60.0}) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        source, target = small_clouds(rng)
        expected = {}
        answered = 0
        def rejected(reason):
            _, _, values = under_test.node.diagnostics_values()
            return (values.get(f'rejected.source.{reason}', 0)
                    + values.get(f'rejected.target.{reason}', 0))

        for round_index in range(3):
            for reason, bad in bad_clouds(peer, source):
                source_pub.publish(bad)
                target_pub.publish(bad)
                expected[reason] = expected.get(reason, 0) + 2
                # The header and layout are checked on arrival; the points (how many are
                # finite) when the pair is registered, before a newer pair can replace it.
                assert peer.wait_for(lambda r=reason: rejected(r) == expected[r], 15.0), (
                    reason, rejected(reason), expected[reason])
                stamp = publish_pair(peer, source_pub, target_pub, source, target)
                answered += 1
                assert peer.wait_for(
                    lambda s=stamp: transforms and transforms[-1].header.stamp == s, 15.0), (
                    f'valid pair after {reason} not answered (round {round_index})')
        assert len(transforms) == answered
        _, _, values = under_test.node.diagnostics_values()
        for reason, count in expected.items():
            got = values[f'rejected.source.{reason}'] + values[f'rejected.target.{reason}']
            assert got == count, (reason, got, count)
        assert values['registration_errors'] == 0


@pytest.mark.parametrize('reliable_input', [False, True])
@pytest.mark.parametrize('publisher_qos', ['best_effort', 'reliable'])
def test_input_qos(rng, reliable_input, publisher_qos):
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE)
    qos = BEST_EFFORT if publisher_qos == 'best_effort' else RELIABLE
    with running(registrar_factory=factory_for(registrar),
                 parameters={'reliable_input': reliable_input}) as (under_test, peer):
        source_pub = peer.publisher(PointCloud2, 'source/points', qos)
        target_pub = peer.publisher(PointCloud2, 'target/points', qos)
        transforms = peer.collect(TransformStamped, f'{NODE}/transform', LATCHED)
        source, target = small_clouds(rng)
        if reliable_input and publisher_qos == 'best_effort':
            # Incompatible: the node must say so rather than stay silent.
            def reported():
                _, _, values = under_test.node.diagnostics_values()
                return values.get('incompatible_qos.source', 0) >= 1
            assert peer.wait_for(reported, 15.0)
            level, message, _ = under_test.node.diagnostics_values()
            assert level == 2 and 'incompatible QoS' in message
            return
        assert peer.wait_for_subscribers(source_pub) and peer.wait_for_subscribers(target_pub)
        # Matching is not atomic: both ends must see each other before best effort delivers.
        subscriptions = under_test.node._subscriptions_by_side.values()
        assert peer.wait_for(lambda: all(s.get_publisher_count() >= 1 for s in subscriptions),
                             15.0)
        assert peer.wait_for(
            lambda: under_test.node.outputs.transform_pub.get_subscription_count() >= 1, 15.0)
        publish_pair(peer, source_pub, target_pub, source, target)
        assert peer.wait_for(lambda: len(transforms) == 1, 15.0)


def test_parameters_map_and_validate(rng):
    captured = {}
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE)
    parameters = {'preset': 'handcrafted', 'source.voxel_size_m': 0.02,
                  'source.max_range_m': 4.5, 'source.crop_min': [-3.0, -3.0, -1.0],
                  'source.crop_max': [3.0, 3.0, 2.0], 'target.voxel_size_m': 0.1,
                  'target.min_range_m': 0.5, 'target.max_points': 5000, 'torch_threads': 1,
                  'max_keypoints': 1234}
    import torch

    threads_before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with running(registrar_factory=factory_for(registrar, captured),
                     parameters=parameters) as (under_test, peer):
            assert torch.get_num_threads() == 1
            _check_parameters(captured, under_test, peer)
    finally:
        torch.set_num_threads(threads_before)


def _check_parameters(captured, under_test, peer):
    config = captured['config']
    assert config.name == 'handcrafted'
    assert config.source_preprocess.voxel_size_m == 0.02
    assert config.source_preprocess.max_range_m == 4.5
    assert config.source_preprocess.crop_min == (-3.0, -3.0, -1.0)
    assert config.source_preprocess.crop_max == (3.0, 3.0, 2.0)
    assert config.target_preprocess.voxel_size_m == 0.1
    assert config.target_preprocess.min_range_m == 0.5
    assert config.target_preprocess.max_points == 5000
    assert config.keypoints.num_keypoints == 1234
    assert config.target_preprocess.crop_min is None
    assert math.isinf(config.target_preprocess.max_range_m)

    def set_remote(name, value):
        request = SetParameters.Request()
        request.parameters = [Parameter(name, value=value).to_parameter_msg()]
        return peer.call(SetParameters, f'{NODE}/set_parameters', request).results[0]

    assert set_remote('sync_slop', 0.1).successful
    assert under_test.node._pairer.sync_slop_s == 0.1
    result = set_remote('mode', 'sideways')
    assert not result.successful and 'mode must be one of' in result.reason
    result = set_remote('min_confidence', 1.5)
    assert not result.successful and 'out of range' in result.reason
    result = set_remote('preset', 'paper')
    assert not result.successful and 'read-only' in result.reason
    result = set_remote('torch_threads', 4)
    assert not result.successful and 'read-only' in result.reason
    result = set_remote('min_input_points', 10_000_000)
    assert not result.successful and 'max_input_points' in result.reason
    assert set_remote('mode', 'on_demand').successful


def test_invalid_startup_parameters_raise(rng):
    from ros_support import NodeUnderTest

    from vrhcf_ros.register_node import StartupError

    registrar = GroundTruthRegistrar(T_TARGET_SOURCE)
    with pytest.raises(StartupError, match='crop_max'):
        NodeUnderTest(registrar_factory=factory_for(registrar),
                      parameters={'source.crop_min': [1.0, 1.0, 1.0],
                                  'source.crop_max': [0.0, 2.0, 2.0]})


def test_sequence_gaps_count_as_lost_in_transport(rng):
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE)
    with running(registrar_factory=factory_for(registrar)) as (under_test, peer):
        source, _ = small_clouds(rng)
        node = under_test.node
        for sequence in (1, 2, 5, 6, 3):  # 3 and 4 lost, then a second publisher's numbering
            msg = cloud_msg(source, SOURCE_FRAME, stamp_now(peer.node))
            node._on_cloud('source', msg, {'publication_sequence_number': sequence})
        _, _, values = node.diagnostics_values()
        assert values['source_lost_in_transport'] == 2
        assert values['target_lost_in_transport'] == 0
        assert values['source_received'] == 5


def test_lowering_min_parameters_changes_what_is_accepted(rng):
    """One gate: the node's min_* configure the library's acceptance (Registrar.set_acceptance);
    the double judges with it exactly as vrhcf_core.Registrar does."""
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE, confidence=0.4, num_inliers=8)
    with running(registrar_factory=factory_for(registrar),
                 parameters={'warmup': False}) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        source, target = small_clouds(rng)

        def registered(count):
            return peer.wait_for(lambda: under_test.node.diagnostics_values()[2][
                'pairs_registered'] >= count, 15.0)

        publish_pair(peer, source_pub, target_pub, source, target)
        assert registered(1)
        values = under_test.node.diagnostics_values()[2]
        assert values['quality_rejected.min_inliers'] == 1 and not transforms  # 8 < 10

        def set_remote(name, value):
            request = SetParameters.Request()
            request.parameters = [Parameter(name, value=value).to_parameter_msg()]
            return peer.call(SetParameters, f'{NODE}/set_parameters', request).results[0]

        assert set_remote('min_inliers', 5).successful
        assert registrar.acceptance.min_inliers == 5
        publish_pair(peer, source_pub, target_pub, source, target)
        assert registered(2)
        values = under_test.node.diagnostics_values()[2]
        assert values['quality_rejected.min_confidence'] == 1 and not transforms  # 0.4 < 0.5

        assert set_remote('min_confidence', 0.3).successful
        assert registrar.acceptance.min_confidence == 0.3
        assert registrar.acceptance.min_inliers == 5  # one change does not undo another
        stamp = publish_pair(peer, source_pub, target_pub, source, target)
        assert peer.wait_for(lambda: len(transforms) == 1, 15.0)
        assert transforms[0].header.stamp == stamp

        result = set_remote('min_inliers', 2)  # the library needs >= 3
        assert not result.successful and 'min_inliers' in result.reason
        assert registrar.acceptance.min_inliers == 5


def test_bench_node_profiles_the_configuration_the_node_runs():
    """benchmarks/bench_node.py run --profile times the registrar a node with the same `-p`
    parameters runs (its keypoint budget, network batch, preprocessing), not the bare preset."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / 'benchmarks' / 'bench_node.py'
    spec = importlib.util.spec_from_file_location('bench_node_under_test', path)
    bench_node = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_node)
    captured = {}
    parameters = {'preset': 'handcrafted', 'max_keypoints': 700, 'target.voxel_size_m': 0.08,
                  'source.crop_min': [-3.0, -3.0, -1.0], 'source.crop_max': [3.0, 3.0, 2.0]}
    with running(registrar_factory=factory_for(GroundTruthRegistrar(T_TARGET_SOURCE), captured),
                 parameters=parameters):
        pass
    node_config = captured['config']
    assert node_config.keypoints.num_keypoints == 700
    assert bench_node.node_config('handcrafted', [
        'max_keypoints:=700', 'target.voxel_size_m:=0.08', 'source.crop_min:=[-3.0, -3.0, -1.0]',
        'source.crop_max:=[3.0, 3.0, 2.0]']) == node_config
    defaults = bench_node.node_config('handcrafted', [])
    assert defaults != node_config
    assert defaults.keypoints.num_keypoints == params.GENERAL_SPECS[
        [spec.name for spec in params.GENERAL_SPECS].index('max_keypoints')].default


def test_the_preset_parameter_offers_every_preset():
    from vrhcf_core import RegistrationConfig
    from vrhcf_ros.params import PRESET_CHOICES

    assert set(PRESET_CHOICES) == {'auto', *RegistrationConfig.preset_names()}
