"""The node's pure pieces without ROS: input validation, stream bookkeeping, the status builder."""
import math

import numpy as np
import pytest

from msg_adapters import ERROR, OK, WARN, xyz_to_pointcloud2
from vrhcf_core.calibration import ExtrinsicCalibrator
from vrhcf_ros.inputs import InputLimits, InputRejected, StreamMonitor, validate_cloud
from vrhcf_ros.status import (
    RegistrationStats,
    StreamLimits,
    registration_status,
    stream_status,
)

LIMITS = InputLimits(min_points=10, max_points=1000, max_future_stamp_s=5.0)


class Stamp:
    def __init__(self, sec, nanosec=0):
        self.sec, self.nanosec = sec, nanosec


def cloud(points, frame_id='cam', sec=100):
    return xyz_to_pointcloud2(np.asarray(points, np.float32), frame_id, Stamp(sec))


def reason_of(msg, now_ns=100 * 10**9):
    with pytest.raises(InputRejected) as caught:
        validate_cloud(msg, LIMITS, now_ns=now_ns, received_s=0.0)
    return caught.value.reason


def test_validate_cloud_accepts_and_rejects(rng):
    points = rng.uniform(-1, 1, (50, 3))
    good = validate_cloud(cloud(points), LIMITS, now_ns=100 * 10**9, received_s=3.0)
    assert good.xyz.shape == (50, 3) and good.frame_id == 'cam'
    assert good.stamp_ns == 100 * 10**9 and good.received_s == 3.0
    assert reason_of(cloud(points, frame_id='')) == 'empty_frame_id'
    assert reason_of(cloud(points, sec=0)) == 'zero_stamp'
    assert reason_of(cloud(points, sec=200)) == 'future_stamp'
    # The clock reads 0 under use_sim_time before /clock: no future check then.
    assert validate_cloud(cloud(points, sec=200), LIMITS, now_ns=0, received_s=0.0)
    assert reason_of(cloud(points[:5])) == 'too_few_points'
    big = cloud(points)
    big.width = 5000
    assert reason_of(big) == 'too_large'
    bad = cloud(points)
    bad.data = bytes(bad.data)[:10]
    assert reason_of(bad) == 'malformed'


def test_points_are_decoded_once_when_used(rng):
    points = rng.uniform(-1, 1, (50, 3)).astype(np.float32)
    points[::7] = np.nan  # 8 of 50 rows
    msg = cloud(points)
    received = validate_cloud(msg, LIMITS, now_ns=100 * 10**9, received_s=0.0)
    assert not received.decoded  # arrival checked the header and the layout only
    np.testing.assert_array_equal(received.xyz, points[np.isfinite(points).all(axis=1)])
    assert received.decoded and received.xyz is received.xyz
    # Too few finite points is found when the points are decoded, and every time they are read.
    points[10:] = np.nan
    sparse = validate_cloud(cloud(points), LIMITS, now_ns=100 * 10**9, received_s=0.0)
    for _ in range(2):
        with pytest.raises(InputRejected) as caught:
            _ = sparse.xyz
        assert caught.value.reason == 'too_few_points' and '8 finite points' in str(caught.value)
    # A layout that cannot be read is rejected on arrival, as pointcloud2_to_xyz would.
    no_z = cloud(points)
    no_z.fields = [f for f in no_z.fields if f.name != 'z']
    assert reason_of(no_z) == 'malformed'


def test_stream_monitor_rate_age_delay_and_gaps():
    monitor = StreamMonitor('/cam', window_s=5.0)
    assert monitor.snapshot(0.0).age_s is None
    for i, sequence in enumerate([1, 2, 5, 6]):  # 3 and 4 lost
        monitor.tick(10.0 + 0.1 * i, delay_s=0.05 * i, sequence=sequence)
    snap = monitor.snapshot(10.3)
    assert snap.received == 4 and snap.lost_in_transport == 2
    assert snap.rate_hz == pytest.approx(10.0)
    assert snap.age_s == pytest.approx(0.0) and snap.last_delay_s == pytest.approx(0.15)
    later = monitor.snapshot(20.0)  # the window has emptied
    assert later.events_in_window == 0 and later.rate_hz == 0.0
    assert later.age_s == pytest.approx(9.7)


def stream_level(age_s, *, rate_hz=10.0, delay_s=0.05, uptime_s=100.0, limits=StreamLimits()):
    monitor = StreamMonitor('/cam')
    if age_s is not None:
        for i in range(20):
            monitor.tick(50.0 - age_s - (19 - i) / rate_hz, delay_s=delay_s)
    status = stream_status('n: /cam topic status', monitor.snapshot(50.0), limits,
                           uptime_s=uptime_s, hardware_id='cam+lidar')
    assert status.hardware_id == 'cam+lidar'
    return status.level, status.message


def test_stream_status_stale_late_and_slow():
    assert stream_level(0.05)[0] == OK
    level, message = stream_level(1.5)  # stopped 1.5 s ago: WARN before 2 s
    assert level == WARN and 'No data for 1.5 s' in message
    assert stream_level(6.0)[0] == ERROR
    assert stream_level(None, uptime_s=1.0)[0] == WARN  # starting up
    assert stream_level(None, uptime_s=60.0) == (ERROR, 'No events recorded.')
    level, message = stream_level(0.05, delay_s=7.0)
    assert level == WARN and 'Timestamps too late' in message
    slow = StreamLimits(min_rate_hz=5.0)
    assert stream_level(0.05, rate_hz=10.0, limits=slow)[0] == OK
    level, message = stream_level(0.05, rate_hz=2.0, limits=slow)
    assert level == WARN and 'Frequency too low' in message


def stats(**fields):
    base = dict(mode='continuous', preset='fast', device='cpu', source_topic='/s',
                target_topic='/t', sync_slop_s=0.05)
    base.update(fields)
    return RegistrationStats(**base)


def test_registration_status_levels_and_values():
    status = registration_status('n: registration', stats(), hardware_id='hw')
    assert status.level == WARN and 'waiting for clouds on /s and /t' in status.message
    status = registration_status('n', stats(source_received=3, target_received=3),
                                 hardware_id='hw')
    assert status.level == WARN and 'no pair within sync_slop' in status.message

    s = stats(source_received=3, target_received=3, pairs=3)
    s.record_published(0.2, 10.0)
    status = registration_status('n', s.snapshot(12.5), hardware_id='hw')
    assert status.level == OK and 'accepted 2.5 s ago' in status.message
    assert status.values['pairs_accepted'] == 1 and status.values['last_latency_s'] == 0.2

    never = stats(source_received=3, target_received=3, pairs=12, consecutive_rejects=12,
                  last_reject_text='confidence 0.1')
    status = registration_status('n', never, hardware_id='hw')
    assert status.level == ERROR and 'no transform published' in status.message
    qos = stats(source_received=0, incompatible_qos={'source': 1})
    status = registration_status('n', qos, hardware_id='hw')
    assert status.level == ERROR and 'incompatible QoS on /s' in status.message
    assert status.values['incompatible_qos.source'] == 1


def test_registration_status_reports_calibration(rng):
    calibrator = ExtrinsicCalibrator(min_samples=2)
    for _ in range(3):
        estimate = calibrator.add(np.eye(4))
    status = registration_status('n', stats(mode='calibrate', calibration=estimate),
                                 hardware_id='hw')
    assert status.values['calibration_samples'] == 3
    assert status.values['calibration_converged'] is True
    assert 'calibration converged' in status.message
    status = registration_status('n', stats(mode='calibrate'), hardware_id='hw')
    assert status.values['calibration_samples'] == 0
    assert math.isnan(status.values['last_fitness'])
