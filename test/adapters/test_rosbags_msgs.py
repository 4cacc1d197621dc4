"""rosbags message builders: CDR bytes that decode to the values given, checked by an
independent struct reader, and clear errors for malformed columns, transforms and stamps."""
import struct

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from msg_adapters import (
    NS_PER_S,
    PointCloud2Error,
    PointColumn,
    RosbagsMessages,
    StampError,
    TransformError,
    offered_qos,
    pointcloud2_to_array,
    pointcloud2_to_xyz,
    transform_to_matrix,
    xyz_columns,
)
from msg_adapters.pointcloud2 import FLOAT32, UINT16

pytest.importorskip('rosbags')


@pytest.fixture(scope='module')
def messages():
    from rosbags.typesys import Stores, get_typestore

    return RosbagsMessages(get_typestore(Stores.ROS2_JAZZY))


def _round_trip(messages, msg):
    data = messages.serialize(msg)
    assert data[:4] == b'\x00\x01\x00\x00'  # little-endian CDR encapsulation
    return messages.store.deserialize_cdr(data, msg.__msgtype__)


def test_velodyne_layout_with_unaligned_fields(messages):
    rng = np.random.default_rng(0)
    points = rng.normal(size=(7, 3)).astype(np.float32)
    intensity = rng.uniform(0, 255, 7).astype(np.float32)
    ring = np.arange(7, dtype=np.uint16) * 3
    time_s = np.linspace(0.0, 0.09, 7, dtype=np.float32)
    columns = xyz_columns(points) + [PointColumn('intensity', intensity, FLOAT32, 12),
                                     PointColumn('ring', ring, UINT16, 16),
                                     PointColumn('time', time_s, FLOAT32, 18)]
    stamp_ns = 1_714_000_000 * NS_PER_S + 123
    msg = _round_trip(messages, messages.pointcloud2(stamp_ns, 'velodyne', 1, 7, columns, 22,
                                                     is_dense=True))
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_714_000_000, 123)
    assert msg.header.frame_id == 'velodyne' and msg.point_step == 22 and msg.row_step == 154
    assert [(f.name, f.offset, f.datatype) for f in msg.fields] == [
        ('x', 0, 7), ('y', 4, 7), ('z', 8, 7), ('intensity', 12, 7), ('ring', 16, 4),
        ('time', 18, 7)]
    raw = bytes(msg.data)
    for k in range(7):  # an independent reader, one struct call per point
        x, y, z, i, r, t = struct.unpack_from('<ffffHf', raw, 22 * k)
        assert (x, y, z) == tuple(points[k]) and i == intensity[k]
        assert r == ring[k] and t == time_s[k]
    assert np.array_equal(pointcloud2_to_xyz(msg), points)
    assert np.array_equal(pointcloud2_to_array(msg, 'ring')['ring'], ring)


def test_organized_cloud_keeps_nan_and_zero_padding(messages):
    points = np.arange(24, dtype=np.float32).reshape(2, 4, 3)
    points[1, 2] = np.nan
    columns = xyz_columns(points.reshape(-1, 3))
    msg = _round_trip(messages, messages.pointcloud2(5, 'cam', 2, 4, columns, 16,
                                                     is_dense=False))
    assert (msg.height, msg.width, msg.row_step, msg.is_dense) == (2, 4, 64, False)
    raw = bytes(msg.data)
    assert all(raw[16 * k + 12:16 * k + 16] == b'\x00' * 4 for k in range(8))
    assert len(pointcloud2_to_xyz(msg)) == 7


@pytest.mark.parametrize('columns,step,match', [
    ([PointColumn('x', np.zeros(3, np.float32), 99, 0)], 4, 'unknown datatype'),
    ([PointColumn('x', np.zeros(3, np.float32), FLOAT32, 2)], 4, 'does not fit'),
    ([PointColumn('x', np.zeros(2, np.float32), FLOAT32, 0)], 4, r'expected \(3,\)'),
    ([PointColumn('x', np.zeros(3, np.float32), FLOAT32, 0),
      PointColumn('y', np.zeros(3, np.float32), FLOAT32, 2)], 8, "'y' at offset 2 overlaps"),
])
def test_malformed_columns_name_the_field(messages, columns, step, match):
    with pytest.raises(PointCloud2Error, match=match):
        messages.pointcloud2(0, 'f', 1, 3, columns, step, is_dense=True)


def test_transform_stamped_and_tf_message(messages):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('xyz', [170.0, -20.0, 95.0], degrees=True).as_matrix()
    T[:3, 3] = [0.2, -0.1, 0.3]
    tf = messages.transform_stamped(T, 'velodyne', 'camera', 7 * NS_PER_S + 9)
    msg = _round_trip(messages, messages.tf_message([tf]))
    (decoded,) = msg.transforms
    assert decoded.header.frame_id == 'velodyne' and decoded.child_frame_id == 'camera'
    assert (decoded.header.stamp.sec, decoded.header.stamp.nanosec) == (7, 9)
    assert decoded.transform.rotation.w >= 0.0
    assert np.allclose(transform_to_matrix(decoded), T, atol=1e-12)


def test_bad_transforms_and_stamps_are_refused(messages):
    scaled = np.diag([2.0, 1.0, 1.0, 1.0])
    with pytest.raises(TransformError, match='orthonormal'):
        messages.transform_stamped(scaled, 'a', 'b', 0)
    with pytest.raises(TransformError, match='child_frame'):
        messages.transform_stamped(np.eye(4), 'a', '', 0)
    with pytest.raises(StampError, match='stamp_ns'):
        messages.time(-1)
    with pytest.raises(StampError, match='integer nanoseconds'):
        messages.time(1.5)
    with pytest.raises(StampError, match='int32'):
        messages.time(2**31 * NS_PER_S)


def test_offered_qos_matches_ros2_bag_record():
    from rosbags.interfaces import QosDurability, QosReliability

    latched = offered_qos(reliable=True, transient_local=True, depth=1)
    assert latched.durability == QosDurability.TRANSIENT_LOCAL and latched.depth == 1
    best = offered_qos(reliable=False)
    assert best.reliability == QosReliability.BEST_EFFORT and best.depth == 10
    assert (best.deadline.sec, best.deadline.nsec) == (9223372036, 854775807)
    with pytest.raises(ValueError, match='depth'):
        offered_qos(depth=0)
