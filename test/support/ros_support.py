"""Helpers for the ROS node tests: a synthetic two-sensor room, a peer node, the node under test.

Every node lives in its own rclpy Context and executor thread, so the node under test and the
test's peer talk through the real middleware (DDS over localhost, in the session's domain).
"""
from __future__ import annotations

from collections.abc import Callable
import contextlib
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any

from geometry_msgs.msg import TransformStamped
import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import PointCloud2
from waiting import wait_for

from msg_adapters import xyz_to_pointcloud2
from vrhcf_core.config import AcceptanceConfig
from vrhcf_core.eval import metrics
from vrhcf_core.registrar import refine_from_initial_guess

# A relative calibration_file lies below $ROS_HOME and the node restores it at start: tests
# must never read (or write) a user's ~/.ros, so every node here gets a fresh ROS_HOME.
os.environ['ROS_HOME'] = tempfile.mkdtemp(prefix='vrhcf-test-ros-home-')

BEST_EFFORT = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5,
                         reliability=ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.VOLATILE)
RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)

SOURCE_FRAME = 'camera_depth_optical_frame'
TARGET_FRAME = 'lidar_link'


def make_T(rotvec, translation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = translation
    return T


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """The package's own rotation angle (tests name it here for the ROS suites)."""
    return metrics.rotation_error_deg(R_a, R_b)


# A camera mounted above and turned against the LiDAR, as on a real rig.
T_TARGET_SOURCE = make_T([0.05, -0.10, 0.40], [0.20, -0.10, 0.15])
T_WORLD_TARGET = make_T([0.0, 0.0, 0.3], [3.0, 2.5, 1.0])


def sample_room(rng: np.random.Generator, count: int) -> np.ndarray:
    """Points (count', 3) on a 6 x 5 x 3 m room: floor, four walls and four boxes."""
    def plane(n, origin, u, v):
        a, b = rng.uniform(0.0, 1.0, (n, 1)), rng.uniform(0.0, 1.0, (n, 1))
        return np.asarray(origin, float) + a * np.asarray(u, float) + b * np.asarray(v, float)

    size_x, size_y, size_z = 6.0, 5.0, 3.0
    parts = [plane(count // 4, [0, 0, 0], [size_x, 0, 0], [0, size_y, 0]),
             plane(count // 8, [0, 0, 0], [size_x, 0, 0], [0, 0, size_z]),
             plane(count // 8, [0, size_y, 0], [size_x, 0, 0], [0, 0, size_z]),
             plane(count // 8, [0, 0, 0], [0, size_y, 0], [0, 0, size_z]),
             plane(count // 8, [size_x, 0, 0], [0, size_y, 0], [0, 0, size_z])]
    for cx, cy, sx, sy, sz in [(1.5, 1.2, 0.8, 0.6, 0.9), (4.2, 3.5, 1.0, 0.5, 1.4),
                               (2.8, 3.9, 0.5, 0.5, 0.5), (4.5, 1.0, 0.4, 0.9, 0.7)]:
        o, m = np.array([cx, cy, 0.0]), count // 40
        parts += [plane(m, o + [0, 0, sz], [sx, 0, 0], [0, sy, 0]),
                  plane(m, o, [sx, 0, 0], [0, 0, sz]),
                  plane(m, o + [0, sy, 0], [sx, 0, 0], [0, 0, sz]),
                  plane(m, o, [0, sy, 0], [0, 0, sz]),
                  plane(m, o + [sx, 0, 0], [0, sy, 0], [0, 0, sz])]
    return np.vstack(parts)


def _view(rng, T_world_sensor, world, count, noise_m, max_range_m):
    inverse = np.linalg.inv(T_world_sensor)
    local = world @ inverse[:3, :3].T + inverse[:3, 3]
    local = local[np.linalg.norm(local, axis=1) < max_range_m]
    local = local[rng.choice(len(local), min(count, len(local)), replace=False)]
    return (local + rng.normal(0.0, noise_m, local.shape)).astype(np.float32)


def room_pair(rng: np.random.Generator, *, T_target_source: np.ndarray = T_TARGET_SOURCE,
              T_world_target: np.ndarray = T_WORLD_TARGET, source_points: int = 30000,
              target_points: int = 25000):
    """(source (N, 3), target (M, 3)) float32: a dense short-range camera-like view (half
    space in front of it, 5 mm noise) and a sparser 360 degree LiDAR-like view (1 cm noise) of
    the same room, each in its own sensor frame; T_target_source maps the first into the
    second."""
    T_world_source = T_world_target @ T_target_source
    source = _view(rng, T_world_source, sample_room(rng, 4 * source_points), 2 * source_points,
                   0.005, 4.0)
    source = source[source[:, 0] > 0.0][:source_points]  # the camera looks along +x
    target = _view(rng, T_world_target, sample_room(rng, 3 * target_points), target_points,
                   0.01, 10.0)
    return source, target


def stamp_now(node: Node):
    return node.get_clock().now().to_msg()


def cloud_msg(points: np.ndarray, frame_id: str, stamp) -> Any:
    return xyz_to_pointcloud2(points, frame_id, stamp)


NODE = '/vrhcf_register'


def small_clouds(rng, count=500):
    """Random source points and their exact image under T_TARGET_SOURCE."""
    source = rng.uniform(-2.0, 2.0, (count, 3)).astype(np.float32)
    target = (source @ T_TARGET_SOURCE[:3, :3].T + T_TARGET_SOURCE[:3, 3]).astype(np.float32)
    return source, target


def publish_pair(peer, source_pub, target_pub, source, target, *, stamp=None):
    stamp = stamp or stamp_now(peer.node)
    source_pub.publish(cloud_msg(source, SOURCE_FRAME, stamp))
    target_pub.publish(cloud_msg(target, TARGET_FRAME, stamp))
    return stamp


def setup_io(peer, under_test, qos=BEST_EFFORT):
    """Input publishers (matched on both sides) and the collected ~/transform messages."""
    source_pub = peer.publisher(PointCloud2, 'source/points', qos)
    target_pub = peer.publisher(PointCloud2, 'target/points', qos)
    transforms = peer.collect(TransformStamped, f'{NODE}/transform', LATCHED)
    assert peer.wait_for_subscribers(source_pub) and peer.wait_for_subscribers(target_pub)
    # Matching is not atomic: wait until the node's subscriptions see the publishers too, or
    # the first best-effort clouds may be dropped.
    subscriptions = under_test.node._subscriptions_by_side.values()
    assert peer.wait_for(lambda: all(s.get_publisher_count() >= 1 for s in subscriptions), 15.0)
    transform_subscribers = under_test.node.outputs.transform_pub
    assert peer.wait_for(lambda: transform_subscribers.get_subscription_count() >= 1, 15.0)
    return source_pub, target_pub, transforms


def offset_stamp(base_ns: int, offset_s: float):
    from builtin_interfaces.msg import Time

    total = base_ns + int(round(offset_s * 1e9))
    return Time(sec=total // 1_000_000_000, nanosec=total % 1_000_000_000)


# ---------------------------------------------------------------- registrar doubles


class GroundTruthRegistrar:
    """Test double of vrhcf_core.Registrar: a fixed transform with fixed quality, optionally
    slowly, JUDGED LIKE THE LIBRARY: `vrhcf_core.scoring.judge` with the acceptance in force
    (the config's, then whatever `set_acceptance` installs), so a node parameter that changes
    the acceptance changes what this double accepts.

    ``pose_failed`` makes it fail before any judgement (reason 'pose_failed'), like a
    registration that found no pose at all.
    """

    def __init__(self, T: np.ndarray, *, delay_s: float = 0.0, pose_failed: bool = False,
                 fitness: float = 0.9, confidence: float = 0.9, num_inliers: int = 80,
                 num_correspondences: int = 100,
                 noise: Callable[[], np.ndarray] | None = None,
                 acceptance: AcceptanceConfig | None = None) -> None:
        self.T = np.asarray(T, dtype=np.float64)
        self.delay_s = delay_s
        self.pose_failed = pose_failed
        self.fitness = fitness
        self.confidence = confidence
        self.num_inliers = num_inliers
        self.num_correspondences = num_correspondences
        self.noise = noise
        self.acceptance = acceptance or AcceptanceConfig()
        self.acceptance_history: list[AcceptanceConfig] = []
        self.config = None  # the RegistrationConfig the node built (set by factory_for)
        self.confidence_model = None  # set one to let the node try ICP from a prior
        self.device = 'cpu'
        self.calls = 0
        self.started = threading.Event()

    def set_acceptance(self, acceptance: AcceptanceConfig) -> None:
        if not isinstance(acceptance, AcceptanceConfig):
            raise TypeError(f'acceptance: expected AcceptanceConfig, got {acceptance!r}')
        self.acceptance = acceptance
        self.acceptance_history.append(acceptance)

    def refine_from(self, source, target, failed, T_init):
        """The library's ICP from an initial guess, when a test gave this double a config and
        a confidence model (vrhcf_core.registrar.refine_from_initial_guess)."""
        config = getattr(self, 'config', None)
        model = getattr(self, 'confidence_model', None)
        if config is None or model is None:
            return None
        return refine_from_initial_guess(source, target, failed, T_init, config=config,
                                         acceptance=getattr(self, 'acceptance',
                                                            config.acceptance),
                                         confidence_model=model)

    def register(self, source: np.ndarray, target: np.ndarray):
        from vrhcf_core.registrar import RegistrationResult
        from vrhcf_core.scoring import judge

        self.calls += 1
        self.started.set()
        if self.delay_s:
            time.sleep(self.delay_s)  # stands for a registration's duration
        T = self.T if self.noise is None else self.T @ self.noise()
        count = self.num_correspondences
        source_kp = np.asarray(source[:count], dtype=np.float32)  # (C, 3)
        target_kp = (source_kp @ self.T[:3, :3].T + self.T[:3, 3]).astype(np.float32)
        mask = np.zeros(count, dtype=bool)
        mask[:self.num_inliers] = True
        if self.pose_failed:
            reason, message = 'pose_failed', 'test double found no pose'
        else:
            verdict = judge(num_inliers=self.num_inliers, num_correspondences=count,
                            confidence=self.confidence, acceptance=self.acceptance)
            reason, message = verdict.reason, verdict.message
        return RegistrationResult(
            transformation=T, converged=reason == '', fitness=self.fitness, inlier_rmse=0.01,
            num_inliers=self.num_inliers, num_correspondences=count,
            correspondences=np.stack([np.arange(count), np.arange(count)], axis=1),
            inlier_mask=mask, source_keypoints=source_kp, target_keypoints=target_kp,
            scores=np.ones(count, np.float32), timings={'total': self.delay_s},
            message=message, confidence=self.confidence, reason=reason,
            transformation_before_refine=T)


def counting_confidence_model():
    """A confidence model that trusts a pose by its inlier count alone: ~0 with no inliers,
    0.5 at 20, ~1 from 40 (for tests of a pose scored by vrhcf_core.scoring)."""
    from vrhcf_core.scoring import ConfidenceModel

    return ConfidenceModel(features=('log_inliers',), mean=(0.0,), scale=(1.0,), coef=(4.0,),
                           intercept=-4.0 * float(np.log1p(20.0)), provenance={'test': True})


def factory_for(registrar: Any, captured: dict[str, Any] | None = None):
    """A registrar_factory returning ``registrar`` (given the config's acceptance, as the real
    Registrar is) and recording the config it was given."""
    def factory(config, *, device, weights):
        if captured is not None:
            captured.update(config=config, device=device, weights=weights)
        registrar.acceptance = config.acceptance
        registrar.config = config
        return registrar
    return factory


# ---------------------------------------------------------------- tf doubles


class FakeTfTree:
    """A tf buffer double: {child: (parent, T_parent_child)} edges, like a URDF-like tree that
    robot_state_publisher and a camera driver put on tf; `lookup` composes along the tree."""

    def __init__(self, edges: dict[str, tuple] | None = None) -> None:
        self._lock = threading.Lock()
        self.edges: dict[str, tuple] = dict(edges or {})

    def parents(self) -> dict[str, str]:
        with self._lock:
            return {child: parent for child, (parent, _) in self.edges.items()}

    def _to_root(self, frame: str):
        T, chain = np.eye(4), [frame]
        with self._lock:
            while chain[-1] in self.edges:
                parent, T_parent_child = self.edges[chain[-1]]
                T = T_parent_child @ T
                chain.append(parent)
        return chain[-1], T  # (root, T_root_frame)

    def lookup(self, target_frame: str, source_frame: str) -> np.ndarray:
        from vrhcf_ros.tf_tree import TfError

        root_t, T_root_target = self._to_root(target_frame)
        root_s, T_root_source = self._to_root(source_frame)
        if root_t != root_s:
            raise TfError(f'{target_frame} and {source_frame} are not connected')
        return np.linalg.inv(T_root_target) @ T_root_source

    def set_edge(self, parent: str, child: str, T: np.ndarray) -> None:
        with self._lock:
            self.edges[child] = (parent, np.asarray(T, dtype=np.float64))


class RecordingTfSink:
    """A tf broadcaster double that feeds what it sends back into ``tree`` (as the node's own
    TransformListener would) and records every edge. It FAILS THE TEST on a second parent:
    an edge whose child already has a different parent in the tree."""

    def __init__(self, tree: FakeTfTree) -> None:
        self.tree = tree
        self.sent: list[tuple] = []  # (parent, child, T, stamp_ns, static)
        self.violations: list[str] = []

    def send(self, parent_frame, child_frame, T_parent_child, stamp_ns, *, static):
        current = self.tree.parents().get(child_frame)
        if current is not None and current != parent_frame:
            self.violations.append(f'{child_frame}: {current} and {parent_frame}')
        self.sent.append((parent_frame, child_frame, np.array(T_parent_child), stamp_ns,
                          static))
        self.tree.set_edge(parent_frame, child_frame, T_parent_child)


# ---------------------------------------------------------------- nodes in their own contexts


def _new_context() -> Context:
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    return context


class Peer:
    """The test's side: publishers, collecting subscriptions and service calls."""

    def __init__(self, name: str = 'vrhcf_test_peer') -> None:
        self.context = _new_context()
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.messages: dict[str, list[Any]] = {}
        self.arrivals: dict[str, list[float]] = {}
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            while self.context.ok():
                self.executor.spin_once(timeout_sec=0.05)
        except Exception:  # the context went down during teardown
            pass

    def publisher(self, msg_type, topic: str, qos: QoSProfile = BEST_EFFORT):
        return self.node.create_publisher(msg_type, topic, qos)

    def collect(self, msg_type, topic: str, qos: QoSProfile = RELIABLE) -> list[Any]:
        bucket: list[Any] = []
        arrivals: list[float] = []
        with self._lock:
            self.messages[topic] = bucket
            self.arrivals[topic] = arrivals

        def callback(msg):
            with self._lock:
                bucket.append(msg)
                arrivals.append(time.time())
        self.node.create_subscription(msg_type, topic, callback, qos)
        return bucket

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float,
                 interval_s: float = 0.02) -> bool:
        return wait_for(predicate, timeout_s, interval_s)

    def wait_for_subscribers(self, publisher, count: int = 1, timeout_s: float = 15.0) -> bool:
        return self.wait_for(lambda: publisher.get_subscription_count() >= count, timeout_s)

    def call(self, srv_type, name: str, request=None, timeout_s: float = 30.0,
             attempts: int = 1):
        """The service's response; with ``attempts`` > 1 (idempotent requests only) the request
        is sent again after ``timeout_s / attempts`` without an answer. wait_for_service only
        says the request can reach the server: a response sent before the server has matched
        the new client's response reader is lost (Fast DDS discovery; ros2/rmw_fastrtps#238,
        ros2/ros2#1017), which a loaded machine made happen once in a full test run."""
        client = self.node.create_client(srv_type, name)
        try:
            if not client.wait_for_service(timeout_sec=timeout_s):
                raise TimeoutError(f'service {name} not available')
            for _ in range(attempts):
                future = client.call_async(request if request is not None
                                           else srv_type.Request())
                done = threading.Event()
                future.add_done_callback(lambda _, done=done: done.set())
                if done.wait(timeout_s / attempts):
                    return future.result()
            raise TimeoutError(f'service {name} did not answer in {timeout_s} s '
                               f'({attempts} attempts)')
        finally:
            self.node.destroy_client(client)

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()
        self._thread.join(2.0)


class NodeUnderTest:
    """A RegisterNode spun by a MultiThreadedExecutor in its own context and thread."""

    def __init__(self, *, parameters: dict[str, Any] | None = None,
                 registrar_factory=None, name: str = 'vrhcf_register', tf_tree=None,
                 tf_sink=None) -> None:
        from rclpy.parameter import Parameter

        from vrhcf_ros.register_node import RegisterNode

        self.context = _new_context()
        overrides = [Parameter(k, value=v) for k, v in (parameters or {}).items()]
        try:
            self.node = RegisterNode(name, context=self.context, parameter_overrides=overrides,
                                     registrar_factory=registrar_factory, tf_tree=tf_tree,
                                     tf_sink=tf_sink)
        except BaseException:
            self.context.try_shutdown()
            raise
        self.executor = MultiThreadedExecutor(num_threads=4, context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # the context went down during teardown
            pass

    def close(self) -> None:
        self.node.begin_shutdown()
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        self.context.try_shutdown()
        self._thread.join(3.0)


@contextlib.contextmanager
def with_peer(under_test: NodeUnderTest):
    """(under_test, a new peer) for the duration of a with block; closes both after it."""
    peer = Peer()
    try:
        yield under_test, peer
    finally:
        peer.close()
        under_test.close()


@contextlib.contextmanager
def running(**kwargs):
    """(node under test, peer) for the duration of a with block."""
    with with_peer(NodeUnderTest(**kwargs)) as pair:
        yield pair


# A plausible-looking wrong pose: 30 deg about z and 0.4 m off.
FAR = make_T([0.0, 0.0, math.radians(30.0)], [0.4, 0.0, 0.0])


def guess_parameters(T: np.ndarray) -> dict[str, list[float]]:
    """The node's initial_guess.xyz / .rpy parameters stating ``T``."""
    rpy = Rotation.from_matrix(T[:3, :3]).as_euler('xyz')
    return {'initial_guess.xyz': [float(v) for v in T[:3, 3]],
            'initial_guess.rpy': [float(v) for v in rpy]}


def registered(under_test: NodeUnderTest, count: int) -> Callable[[], bool]:
    """A predicate: the node has registered at least ``count`` pairs."""
    return lambda: under_test.node.diagnostics_values()[2]['pairs_registered'] >= count


def diagnostics_values(array_msg, task: str = 'registration') -> dict[str, str]:
    """Key values of the node's ``task`` status in a DiagnosticArray."""
    return {kv.key: kv.value for kv in diagnostics_status(array_msg, task).values}


def diagnostics_status(array_msg, task: str = 'registration'):
    """The node's status named '<node>: <task>' in a DiagnosticArray."""
    for status in array_msg.status:
        if status.name.endswith(f': {task}'):
            return status
    raise KeyError(f'no {task!r} status in {[s.name for s in array_msg.status]}')


def ros_env(**extra: str) -> dict[str, str]:
    """Environment for a node subprocess: the session's domain, localhost only."""
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    env['PYTHONUNBUFFERED'] = '1'
    env.update(extra)
    return env


def start_node_process(code: str, *, args: list[str] | None = None) -> subprocess.Popen:
    """Run ``code`` (Python that calls vrhcf_ros.register_node.main) in a subprocess."""
    return subprocess.Popen([sys.executable, '-c', code, *(args or [])], env=ros_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
