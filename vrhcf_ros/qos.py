"""QoS profiles of the node's topics in one place."""
from __future__ import annotations

from typing import Any

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)


def qos_profile(depth: int, reliability: Any, durability: Any) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=reliability,
                      durability=durability)


# Outputs a late subscriber must still get (the last transform, the calibration).
LATCHED = qos_profile(1, ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE = qos_profile(2, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)
# tf2_ros's StaticTransformBroadcaster and TransformBroadcaster profiles.
TF_STATIC = qos_profile(1, ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)
TF = qos_profile(100, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)


def input_qos(*, reliable: bool, depth: int) -> QoSProfile:
    """Cloud subscriptions: sensor-data QoS (best effort, accepts reliable publishers too) or
    reliable."""
    if reliable:
        return qos_profile(depth, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)
    return qos_profile(depth, qos_profile_sensor_data.reliability,
                       qos_profile_sensor_data.durability)
