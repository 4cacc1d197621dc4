"""End to end with the real pipeline: simulated Kinect + LiDAR rig frames through the middleware.

The node runs the default preset ('auto': 'fast' when trained weights are shipped, else
'handcrafted'). Clouds are driver-like: the camera's organized 640 x 480 with NaN holes and
rgb, the LiDAR's with intensity and ring. Each LiDAR frame is published with the camera frame
taken at the same instant, and the test waits for its registration, so which pairs are
registered does not depend on this machine's speed.
"""
import statistics
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
import numpy as np
import pytest
from ros_support import (
    LATCHED,
    NODE,
    diagnostics_values,
    offset_stamp,
    rotation_error_deg,
    running,
    setup_io,
)
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from msg_adapters import transform_to_matrix
from vrhcf_core.calibration import load_calibration
from vrhcf_ros.tools.rig_clouds import camera_msg, lidar_msg

pytestmark = [pytest.mark.ros, pytest.mark.slow]

CAMERA_FRAME = 'camera_depth_optical_frame'
LIDAR_FRAME = 'lidar'
REGISTRATION_TIMEOUT_S = 90.0


@pytest.fixture(scope='module')
def rig_pairs():
    """(rig, [(camera frame, lidar frame, T_lidar_camera at that instant)]), 10 pairs."""
    from vrhcf_core.sim import Rig, SpinningLidar, make_scene, rig_sequence

    rig = Rig(lidar=SpinningLidar.preset('os64'))
    frames = list(rig_sequence(make_scene(1), duration_s=2.0, rig=rig, seed=1))
    cameras = [f for f in frames if f.sensor == 'camera']
    lidars = [f for f in frames if f.sensor == 'lidar'][::2]  # t = 0, 0.2, ...: a camera too
    pairs = []
    for lidar in lidars:
        camera = min(cameras, key=lambda c: abs(c.stamp_s - lidar.stamp_s))
        assert abs(camera.stamp_s - lidar.stamp_s) < 1e-9
        T_gt = np.linalg.inv(lidar.T_world_sensor) @ camera.T_world_sensor
        pairs.append((camera, lidar, T_gt))
    return rig, pairs


def errors(T, T_gt):
    return (rotation_error_deg(T[:3, :3], T_gt[:3, :3]),
            float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3])))


def registered(under_test):
    return under_test.node.diagnostics_values()[2]['pairs_registered']


def publish_rig_pair(peer, source_pub, target_pub, camera, lidar):
    stamp = peer.node.get_clock().now().nanoseconds
    camera_stamp = offset_stamp(stamp, 0.0)
    source_pub.publish(camera_msg(camera.data, CAMERA_FRAME, camera_stamp))
    target_pub.publish(lidar_msg(lidar.data, LIDAR_FRAME,
                                 offset_stamp(stamp, lidar.stamp_s - camera.stamp_s)))
    return camera_stamp


def test_end_to_end_default_preset(rig_pairs):
    pairs = rig_pairs[1][:5]
    with running(parameters={'preset': 'auto', 'device': 'cpu'}) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        markers = peer.collect(MarkerArray, f'{NODE}/correspondences')
        client = peer.node.create_client(Trigger, f'{NODE}/reset_calibration')
        assert client.wait_for_service(timeout_sec=15.0)
        assert under_test.node.worker.wait_idle(60.0)  # warm-up done
        ground_truth = {}
        round_trips = []
        for index, (camera, lidar, T_gt) in enumerate(pairs):
            stamp = publish_rig_pair(peer, source_pub, target_pub, camera, lidar)
            ground_truth[(stamp.sec, stamp.nanosec)] = T_gt
            assert peer.wait_for(lambda i=index: under_test.node.worker.busy
                                 or registered(under_test) > i, 30.0)
            # Service round trips while the real registration keeps the CPU busy.
            while under_test.node.worker.busy:
                started = time.perf_counter()
                future = client.call_async(Trigger.Request())
                assert peer.wait_for(future.done, 5.0, interval_s=0.001)
                if under_test.node.worker.busy:
                    round_trips.append(time.perf_counter() - started)
            assert peer.wait_for(lambda i=index: registered(under_test) > i,
                                 REGISTRATION_TIMEOUT_S)
        assert peer.wait_for(lambda: len(markers) >= len(transforms), 5.0)

        _, _, values = under_test.node.diagnostics_values()
        print(f'\npreset {values["preset"]}: {values["pairs_accepted"]}/{len(pairs)} accepted, '
              f'quality rejects {values["quality_rejected_total"]}, service round trips '
              f'during registration: median {1000 * statistics.median(round_trips):.1f} ms '
              f'(n={len(round_trips)})')
        assert values['pairs'] == len(pairs) and values['pairs_registered'] == len(pairs)
        assert len(transforms) == values['pairs_accepted'] >= 1
        errors_seen = []
        for msg in transforms:
            assert msg.header.frame_id == LIDAR_FRAME and msg.child_frame_id == CAMERA_FRAME
            key = (msg.header.stamp.sec, msg.header.stamp.nanosec)
            assert key in ground_truth  # stamped with its source cloud's stamp
            rotation_deg, translation_m = errors(transform_to_matrix(msg), ground_truth[key])
            print(f'published: RE {rotation_deg:.2f} deg, TE {translation_m:.3f} m')
            errors_seen.append((rotation_deg, translation_m))
            # The quality gate must never let a gross failure out.
            assert rotation_deg < 15.0 and translation_m < 0.3
        assert statistics.median(e[0] for e in errors_seen) < 5.0
        assert statistics.median(e[1] for e in errors_seen) < 0.1
        # Services were answered during the real registrations (each within 5 s); how fast is
        # `benchmarks/bench_node.py run`'s figure (it depends on the machine's load).
        assert len(round_trips) >= 3, round_trips


def test_calibrate_converges_to_ground_truth(rig_pairs, tmp_path):
    rig, pairs = rig_pairs
    path = tmp_path / 'extrinsic.yaml'
    # Ten pairs give only a handful of accepted estimates on this machine's budget, so the
    # convergence tolerances are looser than the defaults (0.5 deg, 1 cm after 10 samples).
    parameters = {'mode': 'calibrate', 'device': 'cpu', 'calibration_file': str(path),
                  'calibration.min_samples': 3, 'calibration.rotation_tolerance_deg': 1.0,
                  'calibration.translation_tolerance_m': 0.02}
    with running(parameters=parameters) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        poses = peer.collect(PoseWithCovarianceStamped, f'{NODE}/calibration', LATCHED)
        diagnostics = peer.collect(DiagnosticArray, '/diagnostics')
        assert under_test.node.worker.wait_idle(60.0)
        for index, (camera, lidar, _) in enumerate(pairs):
            publish_rig_pair(peer, source_pub, target_pub, camera, lidar)
            assert peer.wait_for(lambda i=index: registered(under_test) > i,
                                 REGISTRATION_TIMEOUT_S)
        # Every accepted estimate has reached the peer before the last one is read.
        assert peer.wait_for(lambda: len(transforms) == under_test.node.diagnostics_values()[2][
            'pairs_accepted'], 10.0)
        assert transforms and poses
        T = transform_to_matrix(transforms[-1])
        rotation_deg, translation_m = errors(T, rig.T_lidar_camera)
        print(f'\ncalibrated from {len(transforms)} accepted estimates: RE {rotation_deg:.2f} '
              f'deg, TE {translation_m:.3f} m')
        assert rotation_deg < 2.0 and translation_m < 0.05

        assert peer.wait_for(lambda: diagnostics and diagnostics_values(diagnostics[-1]).get(
            'calibration_samples') == str(len(transforms)), 5.0)
        values = diagnostics_values(diagnostics[-1])
        calibration = {k: v for k, v in values.items() if k.startswith('calibration')}
        assert calibration['calibration_converged'] == 'True', calibration
        response = peer.call(Trigger, f'{NODE}/save_calibration')
        assert response.success, response.message
        T_saved, fields = load_calibration(path)
        assert np.allclose(T_saved, T, atol=1e-6)
        assert fields['parent_frame'] == LIDAR_FRAME and fields['child_frame'] == CAMERA_FRAME
