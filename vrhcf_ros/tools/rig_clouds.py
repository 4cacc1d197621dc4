"""The simulated rig's frames (`vrhcf_core.sim`) as rclpy PointCloud2 messages, laid out as the
drivers publish them: what the node's benchmarks and end-to-end tests feed it."""
from __future__ import annotations

from typing import Any

import numpy as np

from msg_adapters import pack_rgb, xyz_to_pointcloud2

__all__ = ['camera_msg', 'lidar_msg']


def camera_msg(frame: Any, frame_id: str, stamp: Any) -> Any:
    """An organized 640 x 480-like cloud with NaN holes and packed rgb, like a driver's."""
    height, width, _ = frame.points.shape
    flat = frame.points.reshape(-1, 3)  # (H * W, 3), NaN where there is no depth
    msg = xyz_to_pointcloud2(flat, frame_id, stamp,
                             extra_fields={'rgb': pack_rgb(frame.rgb.reshape(-1, 3))})
    msg.height, msg.width = height, width
    msg.row_step = width * msg.point_step
    msg.is_dense = False
    return msg


def lidar_msg(scan: Any, frame_id: str, stamp: Any) -> Any:
    """A LiDAR cloud with intensity and ring fields."""
    return xyz_to_pointcloud2(scan.points, frame_id, stamp, extra_fields={
        'intensity': scan.intensity.astype(np.float32), 'ring': scan.ring.astype(np.uint16)})
