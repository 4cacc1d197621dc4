"""Helpers for the bag tests: synthetic bags with exact answers, an exact registrar double, raw
recording of what a player publishes.

The synthetic bags make every pairing mistake visible: source frame k is a fixed random cloud,
target frame k is that cloud moved by T_k (a rotation of 7 deg x k about z and a k-dependent
shift), and /ground_truth/transform holds T_k stamped like source frame k. `KabschRegistrar`
recovers T_target_source exactly when source and target are the same points, so an output that
differs from the ground truth at its stamp can only come from a target of another frame.
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence
import contextlib
import math
from pathlib import Path
import sys
import threading
import time
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation
from waiting import wait_for  # noqa: F401 - the tests' bs.wait_for

from msg_adapters import NS_PER_S, RosbagsMessages, offered_qos, xyz_columns
from vrhcf_core.eval.bag_dataset import header_from_cdr, open_bag, typestore

TEST_DIR = Path(__file__).resolve().parent
SOURCE_TOPIC = '/cam/points'
TARGET_TOPIC = '/lidar/points'
GT_TOPIC = '/ground_truth/transform'
SOURCE_FRAME = 'cam_optical'
TARGET_FRAME = 'lidar'
START_NS = 1_714_000_000 * NS_PER_S


def frame_transform(k: int) -> np.ndarray:
    """(4, 4) T_target_source of synthetic frame k (distinct for every k within 50 frames)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('z', 7.0 * (k % 50), degrees=True).as_matrix()
    T[:3, 3] = [0.3 + 0.01 * (k % 50), -0.2, 0.1]
    return T


def base_cloud(num_points: int = 400, seed: int = 5) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-3.0, 3.0, (num_points, 3)).astype(np.float32)


def _cloud_msg(messages: RosbagsMessages, points: np.ndarray, stamp_ns: int,
               frame_id: str) -> bytes:
    msg = messages.pointcloud2(stamp_ns, frame_id, 1, len(points), xyz_columns(points), 12,
                               is_dense=True)
    return messages.serialize(msg)


def write_synthetic_bag(path: Path, *, frames: int = 40, rate_hz: float = 10.0,
                        target_offset_s: float = 0.02, drop_targets: Iterable[int] = (),
                        target_gap_s: tuple[float, float] | None = None,
                        storage: str = 'mcap', compression: str = 'none', version: int = 9,
                        reliable: bool = True, num_points: int = 400) -> Path:
    """Write a synthetic bag (see the module docstring).

    Frame k: source stamped START + k / rate, target stamped target_offset_s later (and logged
    at its stamp), unless k is in drop_targets or its stamp lies in target_gap_s (seconds from
    the start). The ground truth is logged just before the source cloud.
    """
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    messages = RosbagsMessages(typestore())
    base = base_cloud(num_points)
    drop = set(drop_targets)
    writer = Writer(path, version=version, storage_plugin=(
        StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3))
    if compression != 'none':
        writer.set_compression(getattr(CompressionMode, compression.upper()),
                               CompressionFormat.ZSTD)
    writer.set_custom_data('vrhcf.source_topic', SOURCE_TOPIC)
    writer.set_custom_data('vrhcf.target_topic', TARGET_TOPIC)
    writer.set_custom_data('vrhcf.gt_topic', GT_TOPIC)
    store = messages.store
    cloud_qos = offered_qos(reliable=reliable, depth=10)
    with writer:
        source = writer.add_connection(SOURCE_TOPIC, 'sensor_msgs/msg/PointCloud2',
                                       typestore=store, offered_qos_profiles=[cloud_qos])
        target = writer.add_connection(TARGET_TOPIC, 'sensor_msgs/msg/PointCloud2',
                                       typestore=store, offered_qos_profiles=[cloud_qos])
        gt = writer.add_connection(GT_TOPIC, 'geometry_msgs/msg/TransformStamped',
                                   typestore=store, offered_qos_profiles=[offered_qos(depth=100)])
        for k in range(frames):
            stamp_ns = START_NS + int(round(k / rate_hz * NS_PER_S))
            T = frame_transform(k)
            writer.write(gt, stamp_ns - 1000, messages.serialize(messages.transform_stamped(
                T, TARGET_FRAME, SOURCE_FRAME, stamp_ns)))
            writer.write(source, stamp_ns, _cloud_msg(messages, base, stamp_ns, SOURCE_FRAME))
            target_ns = stamp_ns + int(round(target_offset_s * NS_PER_S))
            t_s = (target_ns - START_NS) / NS_PER_S
            if k in drop or (target_gap_s is not None
                             and target_gap_s[0] <= t_s < target_gap_s[1]):
                continue
            moved = base @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)
            writer.write(target, target_ns, _cloud_msg(messages, moved, target_ns, TARGET_FRAME))
    return path


class KabschRegistrar:
    """Registrar double: the exact rigid fit between same-size clouds, after `delay_s`."""

    def __init__(self, delay_s: float = 0.05) -> None:
        self.delay_s = delay_s
        self.device = 'cpu'

    def warmup(self) -> None:
        pass

    def register(self, source: np.ndarray, target: np.ndarray) -> Any:
        from vrhcf_core.pose import weighted_svd
        from vrhcf_core.registrar import RegistrationResult

        time.sleep(self.delay_s)  # stands for a registration's duration
        count = min(len(source), len(target), 100)
        if len(source) == len(target):
            T = weighted_svd(np.asarray(source, np.float64), np.asarray(target, np.float64))
        else:
            T = np.eye(4)
        return RegistrationResult(
            transformation=T, converged=len(source) == len(target), fitness=1.0,
            inlier_rmse=0.0, num_inliers=count, num_correspondences=count,
            correspondences=np.stack([np.arange(count), np.arange(count)], axis=1),
            inlier_mask=np.ones(count, dtype=bool),
            source_keypoints=np.asarray(source[:count], np.float32),
            target_keypoints=np.asarray(target[:count], np.float32),
            scores=np.ones(count, np.float32), timings={'total': self.delay_s},
            message='' if len(source) == len(target) else 'sizes differ')


def kabsch_node_command(delay_s: float = 0.05) -> list[str]:
    """A register_node process whose registrar is KabschRegistrar (ROS arguments follow)."""
    code = (f'import sys; sys.path.insert(0, {str(TEST_DIR)!r}); import bag_support; '
            'from vrhcf_ros.register_node import main; '
            'sys.exit(main(registrar_factory=lambda config, device, weights: '
            f'bag_support.KabschRegistrar({delay_s!r})))')
    return [sys.executable, '-c', code]


def exact(T: Any, T_gt: np.ndarray, *, rotation_deg: float = 1e-3,
          translation_m: float = 1e-4) -> bool:
    """T equals T_gt to float32 precision."""
    from vrhcf_core.eval.metrics import rotation_error_deg, translation_error_m

    T = np.asarray(T, dtype=np.float64)
    return (rotation_error_deg(T[:3, :3], T_gt[:3, :3]) < rotation_deg
            and translation_error_m(T[:3, 3], T_gt[:3, 3]) < translation_m)


# ---------------------------------------------------------------- rclpy plumbing


class RosSide:
    """An rclpy node in its own context, spun by a thread (publishers, subscriptions)."""

    def __init__(self, name: str = 'vrhcf_bag_test') -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions

        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        with contextlib.suppress(Exception):
            self.executor.spin()

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self._thread.join(2.0)
        self.node.destroy_node()
        self.context.try_shutdown()


class RawRecorder:
    """Raw subscriptions that keep every serialized message with its arrival time."""

    def __init__(self, node: Any, topics: dict[str, Any], *, qos: Any | None = None) -> None:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        # Reliable and volatile matches every recorded offer (latched ones too, for messages
        # published after the subscription).
        qos = qos or QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200,
                                reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.VOLATILE)
        self._lock = threading.Lock()
        self.messages: dict[str, list[tuple[float, bytes]]] = {t: [] for t in topics}
        self.types = dict(topics)
        for topic, msg_type in topics.items():
            node.create_subscription(msg_type, topic, self._callback(topic), qos, raw=True)

    def _callback(self, topic: str):
        def callback(data: bytes) -> None:
            with self._lock:
                self.messages[topic].append((time.time(), bytes(data)))
        return callback

    def count(self, topic: str) -> int:
        with self._lock:
            return len(self.messages[topic])

    def payloads(self, topic: str) -> list[bytes]:
        with self._lock:
            return [data for _, data in self.messages[topic]]

    def write_bag(self, path: Path, msgtypes: dict[str, str]) -> None:
        """Write what was received as a rosbag2 bag (serialized data as received)."""
        from rosbags.rosbag2 import StoragePlugin, Writer

        with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            for topic, msgtype in msgtypes.items():
                connection = writer.add_connection(topic, msgtype, typestore=typestore())
                with self._lock:
                    received = list(self.messages[topic])
                for wall_s, data in received:
                    writer.write(connection, int(wall_s * NS_PER_S), data)


def bag_payloads(path: Path, topics: Sequence[str] | None = None) -> dict[str, list[bytes]]:
    """{topic: [serialized messages in log order]} of a bag."""
    out: dict[str, list[bytes]] = {}
    with contextlib.closing(open_bag(path)) as reader:
        connections = [c for c in reader.connections if topics is None or c.topic in topics]
        for connection, _, data in reader.messages(connections=connections):
            out.setdefault(connection.topic, []).append(bytes(data))
    return out


def rotation_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    R = np.asarray(T_a)[:3, :3].T @ np.asarray(T_b)[:3, :3]
    return math.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec()))


def header_stamp(data: bytes) -> int:
    """Header stamp (ns) of a serialized Header-first message."""
    return header_from_cdr(data)[0]


def set_header_stamp(data: bytearray, stamp_ns: int) -> None:
    """Overwrite the header stamp of a serialized (little-endian CDR) Header-first message."""
    import struct

    assert data[1] & 1, 'little-endian CDR expected'
    struct.pack_into('<iI', data, 4, stamp_ns // NS_PER_S, stamp_ns % NS_PER_S)
