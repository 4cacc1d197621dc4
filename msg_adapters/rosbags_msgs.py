"""ROS 2 messages as `rosbags` objects, serialized to CDR: what a rosbag2 bag stores.

The bag writer (and the tests' synthetic bags) build messages without a ROS install, with the
message classes of a rosbags type store. These builders are the rosbags twins of the rclpy ones
in this package and share their checks and maths: `matrix_to_quaternion` and `validate_rigid`
for transforms, the PointField datatype table for clouds. A PointCloud2 is built from explicit
columns (name, values, datatype, byte offset) so that a driver's exact layout can be recorded,
unaligned offsets included (the velodyne driver's ring at 16 and time at 18 of a 22-byte point).

Stamps are integer nanoseconds here (bag log times and header stamps are both ns in rosbag2).
`offered_qos` writes the QoS offer `ros2 bag record` stores per connection.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from numbers import Integral
from typing import Any

import numpy as np

from .pointcloud2 import _DATATYPE_CODES, DATATYPE_NAMES, FLOAT32, PointCloud2Error
from .transforms import (
    NS_PER_S,
    StampError,
    TransformError,
    matrix_to_quaternion,
    validate_rigid,
)

# rmw's "infinite" duration (sec, nsec), as `ros2 bag record` writes it into
# offered_qos_profiles.
INFINITE_DURATION = (9223372036, 854775807)
_MAX_SEC = 2**31 - 1  # builtin_interfaces/Time.sec is int32


@dataclass(frozen=True)
class PointColumn:
    """One PointField of a cloud to build: its values for every point and where they go."""

    name: str
    values: np.ndarray  # (N,) one value per point, cast to the datatype's dtype
    datatype: int  # sensor_msgs/PointField datatype (FLOAT32, UINT16, ...)
    offset: int  # byte offset inside the point


def xyz_columns(points: Any) -> list[PointColumn]:
    """FLOAT32 x, y, z columns at offsets 0, 4, 8 for points (N, 3)."""
    xyz = np.asarray(points, dtype=np.float32)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise PointCloud2Error(f'points: expected shape (N, 3), got {xyz.shape}')
    return [PointColumn(axis, xyz[:, k], FLOAT32, 4 * k) for k, axis in enumerate('xyz')]


def offered_qos(*, reliable: bool = True, transient_local: bool = False,
                depth: int = 10) -> Any:
    """rosbags Qos of a publisher's offer: KEEP_LAST `depth`, infinite deadlines and leases."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    if isinstance(depth, bool) or not isinstance(depth, Integral) or depth < 1:
        raise ValueError(f'depth: expected an integer >= 1, got {depth!r}')
    infinite = QosTime(*INFINITE_DURATION)
    return Qos(QosHistory.KEEP_LAST, int(depth),
               QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
               infinite, infinite, QosLiveliness.AUTOMATIC, infinite, False)


def _check_frame(label: str, frame: Any) -> None:
    if not isinstance(frame, str) or not frame:
        raise TransformError(f'{label}: expected a non-empty frame id string, got {frame!r}')


class RosbagsMessages:
    """Builds messages of a rosbags type store and serializes them to CDR.

    store: a rosbags Typestore holding the message definitions (e.g.
    `rosbags.typesys.get_typestore(Stores.ROS2_JAZZY)`); pass the one the bag's connections
    are added with.
    """

    def __init__(self, store: Any) -> None:
        self.store = store
        self.types = store.types

    def serialize(self, msg: Any) -> bytes:
        """Little-endian CDR bytes of `msg`, as `ros2 bag record` stores them."""
        return bytes(self.store.serialize_cdr(msg, msg.__msgtype__))

    def time(self, stamp_ns: int) -> Any:
        """builtin_interfaces/Time of a non-negative stamp in integer nanoseconds."""
        if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, Integral):
            raise StampError(f'stamp_ns: expected integer nanoseconds, got {stamp_ns!r}')
        if stamp_ns < 0 or stamp_ns // NS_PER_S > _MAX_SEC:
            raise StampError(f'stamp_ns: {stamp_ns} is outside [0, 2^31 s) (int32 Time.sec)')
        return self.types['builtin_interfaces/msg/Time'](sec=int(stamp_ns // NS_PER_S),
                                                         nanosec=int(stamp_ns % NS_PER_S))

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        if not isinstance(frame_id, str):
            raise ValueError(f'frame_id: expected a string, got {frame_id!r}')
        return self.types['std_msgs/msg/Header'](stamp=self.time(stamp_ns), frame_id=frame_id)

    def pointcloud2(self, stamp_ns: int, frame_id: str, height: int, width: int,
                    columns: Sequence[PointColumn], point_step: int, is_dense: bool) -> Any:
        """A little-endian PointCloud2 of height x width points laid out as `columns` say.

        Every column holds height * width values; columns must fit in `point_step` bytes and
        not overlap; padding bytes are zero; row_step = point_step * width. Raises
        PointCloud2Error naming the column otherwise.
        """
        for label, value in (('height', height), ('width', width), ('point_step', point_step)):
            if isinstance(value, bool) or not isinstance(value, Integral) or value < 0:
                raise PointCloud2Error(f'{label}: expected an integer >= 0, got {value!r}')
        count = int(height) * int(width)
        formats, end_by_offset = [], {}
        for column in columns:
            code = _DATATYPE_CODES.get(column.datatype)
            if code is None:
                raise PointCloud2Error(f'field {column.name!r}: unknown datatype '
                                       f'{column.datatype!r}; expected one of '
                                       f'{sorted(DATATYPE_NAMES)}')
            dtype = np.dtype(code).newbyteorder('<')
            if column.offset < 0 or column.offset + dtype.itemsize > point_step:
                raise PointCloud2Error(
                    f'field {column.name!r}: {DATATYPE_NAMES[column.datatype]} at offset '
                    f'{column.offset} does not fit in a point of {point_step} bytes')
            if np.shape(column.values) != (count,):
                raise PointCloud2Error(f'field {column.name!r}: expected ({count},) values '
                                       f'(height x width), got {np.shape(column.values)}')
            formats.append(dtype)
            end_by_offset[column.offset] = (column.offset + dtype.itemsize, column.name)
        previous_end, previous_name = 0, ''
        for offset in sorted(end_by_offset):
            end, name = end_by_offset[offset]
            if offset < previous_end:
                raise PointCloud2Error(f'field {name!r} at offset {offset} overlaps field '
                                       f'{previous_name!r}')
            previous_end, previous_name = end, name
        if len(end_by_offset) != len(columns) or len({c.name for c in columns}) != len(columns):
            raise PointCloud2Error('columns: every field needs its own name and offset')
        dtype = np.dtype({'names': [c.name for c in columns], 'formats': formats,
                          'offsets': [c.offset for c in columns], 'itemsize': point_step})
        record = np.zeros(count, dtype=dtype)  # (N,) padding bytes stay zero
        for column in columns:
            record[column.name] = column.values
        PointField = self.types['sensor_msgs/msg/PointField']
        fields = [PointField(name=c.name, offset=c.offset, datatype=c.datatype, count=1)
                  for c in columns]
        return self.types['sensor_msgs/msg/PointCloud2'](
            header=self.header(stamp_ns, frame_id), height=int(height), width=int(width),
            fields=fields, is_bigendian=False, point_step=int(point_step),
            row_step=int(point_step) * int(width), data=record.view(np.uint8),
            is_dense=bool(is_dense))

    def transform_stamped(self, T: Any, parent_frame: str, child_frame: str,
                          stamp_ns: int) -> Any:
        """geometry_msgs/TransformStamped of T_parent_child (4, 4): header frame = parent.

        Like `matrix_to_transform_stamped`: refuses non-rigid matrices and empty frame ids
        (TransformError); the quaternion has w >= 0.
        """
        M = validate_rigid(T)
        _check_frame('parent_frame', parent_frame)
        _check_frame('child_frame', child_frame)
        types = self.types
        qx, qy, qz, qw = (float(v) for v in matrix_to_quaternion(M[:3, :3]))
        tx, ty, tz = (float(v) for v in M[:3, 3])
        return types['geometry_msgs/msg/TransformStamped'](
            header=self.header(stamp_ns, parent_frame), child_frame_id=child_frame,
            transform=types['geometry_msgs/msg/Transform'](
                translation=types['geometry_msgs/msg/Vector3'](x=tx, y=ty, z=tz),
                rotation=types['geometry_msgs/msg/Quaternion'](x=qx, y=qy, z=qz, w=qw)))

    def tf_message(self, transforms: Sequence[Any]) -> Any:
        """tf2_msgs/TFMessage of TransformStamped messages (what /tf and /tf_static carry)."""
        return self.types['tf2_msgs/msg/TFMessage'](transforms=list(transforms))
