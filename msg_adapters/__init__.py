"""ROS message <-> numpy adapters (PointCloud2, TransformStamped, markers, diagnostics).

Reading functions are duck-typed and work on rclpy messages and on messages deserialized by the
`rosbags` library alike; building functions create rclpy message classes (sensor_msgs,
geometry_msgs, visualization_msgs, diagnostic_msgs), imported only when first used, and
`RosbagsMessages` builds their rosbags twins for writing bags without ROS. Nothing here imports
rclpy.node.
"""
from .diagnostics import (
    ERROR,
    OK,
    STALE,
    WARN,
    DiagnosticsError,
    format_value,
    level_to_byte,
    make_diagnostic_array,
    make_diagnostic_status,
)
from .markers import (
    INLIER_ID,
    OUTLIER_ID,
    SOURCE_KEYPOINTS_ID,
    TARGET_KEYPOINTS_ID,
    MarkerError,
    correspondences_to_markers,
    subsample_indices,
)
from .pointcloud2 import (
    CloudLayout,
    PointCloud2Error,
    PointFieldLayout,
    pack_rgb,
    pointcloud2_to_array,
    pointcloud2_to_xyz,
    read_layout,
    unpack_rgb,
    xyz_to_pointcloud2,
)
from .rosbags_msgs import (
    INFINITE_DURATION,
    PointColumn,
    RosbagsMessages,
    offered_qos,
    xyz_columns,
)
from .transforms import (
    NS_PER_S,
    StampError,
    TransformError,
    matrix_to_quaternion,
    matrix_to_transform_stamped,
    quaternion_to_matrix,
    stamp_to_nanoseconds,
    to_time_msg,
    transform_to_matrix,
    validate_rigid,
)

__all__ = [
    'CloudLayout',
    'correspondences_to_markers',
    'DiagnosticsError',
    'ERROR',
    'format_value',
    'INFINITE_DURATION',
    'INLIER_ID',
    'level_to_byte',
    'make_diagnostic_array',
    'make_diagnostic_status',
    'MarkerError',
    'matrix_to_quaternion',
    'matrix_to_transform_stamped',
    'offered_qos',
    'OK',
    'OUTLIER_ID',
    'pack_rgb',
    'PointCloud2Error',
    'PointColumn',
    'pointcloud2_to_array',
    'pointcloud2_to_xyz',
    'PointFieldLayout',
    'quaternion_to_matrix',
    'read_layout',
    'RosbagsMessages',
    'SOURCE_KEYPOINTS_ID',
    'STALE',
    'NS_PER_S',
    'stamp_to_nanoseconds',
    'StampError',
    'subsample_indices',
    'TARGET_KEYPOINTS_ID',
    'to_time_msg',
    'transform_to_matrix',
    'TransformError',
    'unpack_rgb',
    'validate_rigid',
    'WARN',
    'xyz_columns',
    'xyz_to_pointcloud2',
]
