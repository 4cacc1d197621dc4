"""Subscriptions to what the node under test publishes; the callbacks only store.

Always ``~/transform`` (transient local, so a late subscriber still gets the last one) and the
node's entries of ``/diagnostics`` (its 'NODE: registration' status, which holds the pair
counters, apart from its other statuses); on request ``~/correspondences`` (markers),
``~/aligned_points`` (kept as (header, points (N, 3))) and ``~/calibration``.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
import threading
import time
from typing import Any

from msg_adapters import pointcloud2_to_xyz, stamp_to_nanoseconds, transform_to_matrix
from vrhcf_ros.tools.regression.scorer import ReceivedTransform

OPTIONAL_STREAMS = ('markers', 'aligned', 'calibration')
REGISTRATION_STATUS = 'registration'  # the node's status 'NODE: registration'


def parse_diagnostic_value(text: str) -> Any:
    """int, float, bool or the string itself, from a DiagnosticStatus KeyValue value."""
    if text in ('True', 'False'):
        return text == 'True'
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


@dataclass
class Received:
    """One message received by the harness, with its wall-clock arrival time."""

    wall_s: float
    msg: Any


class Collector:
    """Subscriptions of `node` to what the node named `node_name` publishes.

    markers / aligned / calibration: also subscribe to ~/correspondences, ~/aligned_points and
    ~/calibration. Every message is kept with its arrival time, for scoring and plots.
    """

    def __init__(self, node: Any, node_name: str, *, markers: bool = False,
                 aligned: bool = False, calibration: bool = False) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2
        from visualization_msgs.msg import MarkerArray

        self.node_name = node_name
        self._lock = threading.Lock()
        self.transforms: list[Received] = []
        # (wall, {key: value, '_message': text}) of the node's registration status
        self.diagnostics: list[Received] = []
        self.diagnostic_levels: list[int] = []
        # The node's other statuses by the name after 'NODE: ' (e.g. 'tf'), with '_level'.
        self.other_statuses: dict[str, list[Received]] = {}
        self.markers: list[Received] = []
        self.aligned: list[Received] = []
        self.calibration: list[Received] = []
        latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        reliable = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=20,
                              reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)
        prefix = f'/{node_name}'
        node.create_subscription(TransformStamped, f'{prefix}/transform',
                                 self._store(self.transforms), latched)
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                 reliable)
        if markers:
            node.create_subscription(MarkerArray, f'{prefix}/correspondences',
                                     self._store(self.markers), reliable)
        if aligned:
            node.create_subscription(PointCloud2, f'{prefix}/aligned_points',
                                     self._store(self.aligned, pointcloud2_to_xyz), reliable)
        if calibration:
            node.create_subscription(PoseWithCovarianceStamped, f'{prefix}/calibration',
                                     self._store(self.calibration), latched)

    def _store(self, bucket: list[Received],
               convert: Callable[[Any], Any] | None = None) -> Callable[[Any], None]:
        def callback(msg: Any) -> None:
            now = time.time()
            if convert is not None:
                header = msg.header
                msg = (header, convert(msg))
            with self._lock:
                bucket.append(Received(now, msg))
        return callback

    def _on_diagnostics(self, msg: Any) -> None:
        now = time.time()
        prefix = f'{self.node_name}:'
        for status in msg.status:
            if not status.name.startswith(prefix):
                continue
            part = status.name[len(prefix):].strip()
            values = {kv.key: parse_diagnostic_value(kv.value) for kv in status.values}
            values['_message'] = status.message
            level = (int.from_bytes(status.level, 'little') if isinstance(status.level, bytes)
                     else int(status.level))
            with self._lock:
                if part == REGISTRATION_STATUS:
                    self.diagnostics.append(Received(now, values))
                    self.diagnostic_levels.append(level)
                else:
                    values['_level'] = level
                    self.other_statuses.setdefault(part, []).append(Received(now, values))

    def latest_diagnostics(self, after_wall_s: float = 0.0) -> list[dict[str, Any]]:
        with self._lock:
            return [r.msg for r in self.diagnostics if r.wall_s >= after_wall_s]

    def snapshot(self, bucket: list[Received]) -> list[Received]:
        with self._lock:
            return list(bucket)

    def received_transforms(self) -> list[ReceivedTransform]:
        """The ~/transform messages so far as plain records, in arrival order."""
        return [ReceivedTransform(
            wall_s=received.wall_s, stamp_ns=stamp_to_nanoseconds(received.msg.header.stamp),
            frame_id=received.msg.header.frame_id,
            child_frame_id=received.msg.child_frame_id,
            T_target_source=transform_to_matrix(received.msg))
            for received in self.snapshot(self.transforms)]
