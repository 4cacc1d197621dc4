"""The vrhcf registration node: `ros2 run vrhcf_ros register_node`.

Pairs two PointCloud2 streams (``source/points``, ``target/points``) by stamp, registers each pair
with the VRHCF pipeline in a worker thread and publishes T_target_source:

- ``~/transform`` geometry_msgs/TransformStamped (reliable, transient local, depth 1): header
  frame = the target cloud's frame, child frame = the source cloud's frame, stamp = the source
  cloud's stamp; only results that pass the quality gate are published;
- ``~/correspondences`` visualization_msgs/MarkerArray of the accepted result's correspondences,
  source ends moved into the target frame (inliers short and green, outliers red);
- ``~/aligned_points`` (optional) the source cloud moved into the target frame;
- ``~/calibration`` geometry_msgs/PoseWithCovarianceStamped, the running calibrated extrinsic and
  the covariance of its mean (calibrate mode);
- ``/tf`` through tf2_ros when it is importable and ``publish_tf`` is set;
- ``/diagnostics`` at ``diagnostics_period_s``.

Services (std_srvs/Trigger): ``~/register`` registers the latest pair now and answers with a
summary; ``~/save_calibration`` writes the calibration (YAML + URDF joint);
``~/reset_calibration`` forgets the accumulated samples.

Threading: cloud callbacks (one mutually exclusive group: the pairer is not thread safe),
services and the diagnostics timer run in a MultiThreadedExecutor; registration runs in the
worker thread, which publishes its results itself. Every publish goes through `_publish`, which
refuses once shutdown has begun, so nothing leaves the node after that.
"""
from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field
import math
import os
import sys
import threading
import time
import traceback
from typing import Any, Callable, Deque, Dict, List, Optional, Tuple

from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
import numpy as np
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from msg_adapters import (
    ERROR,
    OK,
    WARN,
    PointCloud2Error,
    correspondences_to_markers,
    make_diagnostic_array,
    make_diagnostic_status,
    matrix_to_quaternion,
    matrix_to_transform_stamped,
    pointcloud2_to_xyz,
    validate_rigid,
    xyz_to_pointcloud2,
)
from vrhcf_core.calibration import CalibrationEstimate, ExtrinsicCalibrator, save_calibration
from vrhcf_ros import params as node_params
from vrhcf_ros.pairing import ApproximateTimePairer, Pair
from vrhcf_ros.worker import LatestWinsWorker

try:  # a real ROS install has tf2_ros; the PyPI wheels do not
    from tf2_ros import TransformBroadcaster
except ImportError:  # pragma: no cover - depends on the installation
    TransformBroadcaster = None

NODE_NAME = 'vrhcf_register'
SOURCE, TARGET = 'source', 'target'
_NS_PER_S = 1_000_000_000

RegistrarFactory = Callable[..., Any]


class StartupError(RuntimeError):
    """The node cannot start with this configuration; the message says why."""


@dataclass(frozen=True)
class Cloud:
    """A validated input cloud."""

    xyz: np.ndarray  # (N, 3) float32, finite
    frame_id: str
    stamp: TimeMsg
    stamp_ns: int
    received_s: float  # time.monotonic() at arrival


class _Reply:
    """One-shot answer slot for a ~/register call waiting on the worker."""

    def __init__(self) -> None:
        self.done = threading.Event()
        self.success = False
        self.message = ''

    def set(self, success: bool, message: str) -> None:
        if not self.done.is_set():
            self.success, self.message = success, message
            self.done.set()


@dataclass
class _Job:
    pair: Optional[Pair]  # None: warm the registrar up
    reply: Optional[_Reply] = None


@dataclass
class _Stats:
    """Everything /diagnostics reports; guarded by RegisterNode._stats_lock."""

    received: Counter = field(default_factory=Counter)  # per side
    lost_in_transport: Counter = field(default_factory=Counter)  # per side, sequence gaps
    rejected: Counter = field(default_factory=Counter)  # '<side>.<reason>'
    quality_rejects: Counter = field(default_factory=Counter)  # reason
    incompatible_qos: Counter = field(default_factory=Counter)  # per side
    pairs: int = 0
    dropped_stale: int = 0  # pairs replaced in the worker slot by a newer one
    registered: int = 0
    accepted: int = 0
    errors: int = 0
    consecutive_rejects: int = 0
    last_reject_text: str = ''
    last_error: str = ''
    last_latency_s: float = math.nan
    last_registration_s: float = math.nan
    last_fitness: float = math.nan
    last_inliers: int = 0
    last_correspondences: int = 0
    last_inlier_ratio: float = math.nan
    last_accepted_monotonic: float = math.nan
    last_published_stamp_ns: int = 0


class _RateMeter:
    """Message rate over a sliding window of arrival times (monotonic seconds)."""

    def __init__(self, window_s: float = 5.0) -> None:
        self._window_s = window_s
        self._times: Deque[float] = deque()

    def tick(self, now_s: float) -> None:
        self._times.append(now_s)
        self._trim(now_s)

    def rate_hz(self, now_s: float) -> float:
        self._trim(now_s)
        if len(self._times) < 2:
            return 0.0
        span = max(now_s - self._times[0], self._times[-1] - self._times[0])
        return (len(self._times) - 1) / span if span > 0 else 0.0

    def _trim(self, now_s: float) -> None:
        while self._times and self._times[0] < now_s - self._window_s:
            self._times.popleft()


class _Throttle:
    """Rate-limited warnings, one budget per key, with a count of what was suppressed."""

    def __init__(self, logger: Any, period_s: float) -> None:
        self._logger = logger
        self.period_s = period_s
        self._last: Dict[str, float] = {}
        self._suppressed: Counter = Counter()
        self._lock = threading.Lock()

    def warn(self, key: str, text: str, *, error: bool = False) -> None:
        now = time.monotonic()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.period_s:
                self._suppressed[key] += 1
                return
            self._last[key] = now
            suppressed = self._suppressed.pop(key, 0)
        if suppressed:
            text += f' ({suppressed} more like this since the last warning)'
        (self._logger.error if error else self._logger.warning)(text)


class _Rejected(Exception):
    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


def check_quality(result: Any, *, min_inliers: int, min_inlier_ratio: float,
                  min_fitness: float) -> Tuple[str, str]:
    """('', '') when ``result`` may be published, else (reason key, human-readable reason)."""
    if not result.converged:
        return 'not_converged', f'not converged: {result.message or "no reason given"}'
    inliers = int(result.num_inliers)
    correspondences = int(result.num_correspondences)
    ratio = inliers / correspondences if correspondences else 0.0
    if inliers < min_inliers:
        return 'min_inliers', f'{inliers} inliers < min_inliers {min_inliers}'
    if ratio < min_inlier_ratio:
        return 'min_inlier_ratio', f'inlier ratio {ratio:.3f} < min_inlier_ratio ' \
                                   f'{min_inlier_ratio:.3f}'
    if float(result.fitness) < min_fitness:
        return 'min_fitness', f'fitness {float(result.fitness):.3f} < min_fitness ' \
                              f'{min_fitness:.3f}'
    try:
        validate_rigid(result.transformation)
    except ValueError as error:
        return 'invalid_transform', f'transformation is not rigid: {error}'
    return '', ''


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * _NS_PER_S + int(stamp.nanosec)


def _default_registrar_factory(config: Any, *, device: str, weights: Optional[str]) -> Any:
    from vrhcf_core import Registrar

    return Registrar(config, device=device, weights=weights)


class RegisterNode(Node):
    """Cross-source point cloud registration node (see the module docstring)."""

    def __init__(self, node_name: str = NODE_NAME, *, namespace: Optional[str] = None,
                 context: Any = None, cli_args: Optional[List[str]] = None,
                 parameter_overrides: Optional[List[Parameter]] = None,
                 registrar_factory: Optional[RegistrarFactory] = None) -> None:
        super().__init__(node_name, namespace=namespace, context=context, cli_args=cli_args,
                         parameter_overrides=parameter_overrides)
        self._shutting_down = False
        self._publish_lock = threading.Lock()
        self._stats_lock = threading.Lock()
        self._stats = _Stats()
        self._rates = {SOURCE: _RateMeter(), TARGET: _RateMeter()}
        self._latest_pair: Optional[Pair] = None
        self._last_sequence: Dict[str, int] = {}
        self._pending_replies: List[_Reply] = []
        self._reply_lock = threading.Lock()
        self._calibration_frames: Optional[Tuple[str, str]] = None
        self._last_calibration_stamp: Optional[TimeMsg] = None

        self._values = self._declare_parameters()
        self._throttle = _Throttle(self.get_logger(), self._values['warn_period_s'])
        self._calibrator = self._make_calibrator(self._values)
        self._calibration_lock = threading.Lock()  # worker adds, services read and reset
        self._pairer: ApproximateTimePairer[Cloud] = ApproximateTimePairer(
            sync_slop_s=self._values['sync_slop'],
            queue_size=self._values['pair_queue_size'])

        if self._values['torch_threads'] > 0:
            import torch

            torch.set_num_threads(self._values['torch_threads'])
        factory = registrar_factory or _default_registrar_factory
        started = time.monotonic()
        try:
            self._registrar = factory(self._config, device=self._values['device'],
                                      weights=self._values['weights'] or None)
        except (ValueError, OSError, RuntimeError) as error:
            raise StartupError(f'cannot create the registrar: {error}') from error
        self._device = str(getattr(self._registrar, 'device', self._values['device']))
        load_s = time.monotonic() - started

        self._create_interfaces()
        self._worker: LatestWinsWorker[_Job] = LatestWinsWorker(
            self._process_job, name='vrhcf-registration', on_error=self._on_worker_error,
            on_drop=self._on_job_dropped)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        if self._values['warmup'] and hasattr(self._registrar, 'warmup'):
            # In the worker, so the node answers at once; a pair arriving meanwhile waits.
            self._worker.submit(_Job(None))
        self._log_configuration(load_s)

    # ------------------------------------------------------------------ setup

    def _declare_parameters(self) -> Dict[str, Any]:
        from vrhcf_core import RegistrationConfig

        values = node_params.declare(self, node_params.GENERAL_SPECS)
        reason = node_params.validate(values)
        if reason:
            raise StartupError(f'invalid parameters: {reason}')
        preset = values['preset']
        if preset == 'auto':
            from vrhcf_core.registrar import default_preset

            preset = default_preset()
        self._preset = preset
        base = RegistrationConfig.preset(preset)
        specs = (node_params.preprocess_specs(SOURCE, base.source_preprocess)
                 + node_params.preprocess_specs(TARGET, base.target_preprocess))
        values.update(node_params.declare(self, specs))
        reason = node_params.validate(values)
        if reason:
            raise StartupError(f'invalid parameters: {reason}')
        try:
            self._config = node_params.registration_config(values, base)
        except ValueError as error:
            raise StartupError(f'invalid preprocessing parameters: {error}') from error
        return values

    @staticmethod
    def _make_calibrator(values: Dict[str, Any]) -> ExtrinsicCalibrator:
        return ExtrinsicCalibrator(
            min_samples=values['calibration.min_samples'],
            max_samples=values['calibration.max_samples'],
            outlier_mad_scale=values['calibration.outlier_mad_scale'],
            rotation_floor_deg=values['calibration.rotation_floor_deg'],
            translation_floor_m=values['calibration.translation_floor_m'],
            rotation_tolerance_deg=values['calibration.rotation_tolerance_deg'],
            translation_tolerance_m=values['calibration.translation_tolerance_m'])

    def _create_interfaces(self) -> None:
        values = self._values
        if values['reliable_input']:
            input_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST,
                                   depth=values['input_queue_depth'],
                                   reliability=ReliabilityPolicy.RELIABLE,
                                   durability=DurabilityPolicy.VOLATILE)
        else:
            input_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST,
                                   depth=values['input_queue_depth'],
                                   reliability=qos_profile_sensor_data.reliability,
                                   durability=qos_profile_sensor_data.durability)
        self._input_qos = input_qos
        self._input_group = MutuallyExclusiveCallbackGroup()
        self._service_group = ReentrantCallbackGroup()
        self._timer_group = MutuallyExclusiveCallbackGroup()
        self._subscriptions_by_side = {}
        for side in (SOURCE, TARGET):
            events = SubscriptionEventCallbacks(
                incompatible_qos=lambda info, side=side: self._on_incompatible_qos(side, info))
            self._subscriptions_by_side[side] = self.create_subscription(
                PointCloud2, f'{side}/points',
                lambda msg, info, side=side: self._on_cloud(side, msg, info), input_qos,
                callback_group=self._input_group, event_callbacks=events)

        latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        reliable = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2,
                              reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)
        self._transform_pub = self.create_publisher(TransformStamped, '~/transform', latched)
        self._markers_pub = self.create_publisher(MarkerArray, '~/correspondences', reliable)
        self._aligned_pub = self.create_publisher(PointCloud2, '~/aligned_points', reliable)
        self._calibration_pub = self.create_publisher(
            PoseWithCovarianceStamped, '~/calibration', latched)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._tf_broadcaster = None
        if TransformBroadcaster is not None:
            self._tf_broadcaster = TransformBroadcaster(self)
        self.create_service(Trigger, '~/register', self._on_register,
                            callback_group=self._service_group)
        self.create_service(Trigger, '~/save_calibration', self._on_save_calibration,
                            callback_group=self._service_group)
        self.create_service(Trigger, '~/reset_calibration', self._on_reset_calibration,
                            callback_group=self._service_group)
        self._diagnostics_timer = self.create_timer(
            values['diagnostics_period_s'], self._publish_diagnostics,
            callback_group=self._timer_group)

    def _log_configuration(self, load_s: float) -> None:
        values = self._values
        cfg = self._config
        general = ', '.join(f'{spec.name}={values[spec.name]!r}'
                            for spec in node_params.GENERAL_SPECS)
        self.get_logger().info(f'parameters: {general}')
        for side in (SOURCE, TARGET):
            pre = getattr(cfg, f'{side}_preprocess')
            self.get_logger().info(
                f'{side} preprocessing: voxel_size_m={pre.voxel_size_m}, '
                f'range_m=[{pre.min_range_m}, {pre.max_range_m}], crop=[{pre.crop_min}, '
                f'{pre.crop_max}], max_points={pre.max_points}')
        qos = 'reliable' if values['reliable_input'] else 'best effort (sensor data)'
        tf_state = 'on' if self._tf_broadcaster is not None and values['publish_tf'] else (
            'off' if self._tf_broadcaster is not None else 'unavailable (tf2_ros not importable)')
        self.get_logger().info(
            f'ready: preset={self._preset}, device={self._device}, mode={values["mode"]}, '
            f'inputs {self._subscriptions_by_side[SOURCE].topic_name} and '
            f'{self._subscriptions_by_side[TARGET].topic_name} ({qos}), /tf {tf_state}, '
            f'registrar created in {load_s:.2f} s')

    # ------------------------------------------------------------------ parameters

    def _on_set_parameters(self, parameters: List[Parameter]) -> SetParametersResult:
        changed = dict(self._values)
        for parameter in parameters:
            if parameter.name in changed:
                changed[parameter.name] = parameter.value
        reason = node_params.validate(changed)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        previous_mode = self._values['mode']
        self._values = changed
        self._pairer.sync_slop_s = changed['sync_slop']
        self._throttle.period_s = changed['warn_period_s']
        with self._calibration_lock:
            for parameter in parameters:
                if parameter.name.startswith('calibration.'):
                    attribute = parameter.name.split('.', 1)[1]
                    setattr(self._calibrator, attribute, changed[parameter.name])
            if changed['mode'] != previous_mode and changed['mode'] == 'calibrate':
                self._calibrator.reset()  # a new calibration run starts from scratch
                self._calibration_frames = None
        if changed['mode'] != previous_mode:
            self.get_logger().info(f'mode: {previous_mode} -> {changed["mode"]}')
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ input

    def _on_cloud(self, side: str, msg: PointCloud2, info: Optional[dict] = None) -> None:
        try:
            self._rates[side].tick(time.monotonic())
            sequence = (info or {}).get('publication_sequence_number')
            with self._stats_lock:
                self._stats.received[side] += 1
                last = self._last_sequence.get(side)
                # Gaps in the writer's sequence numbers are clouds lost in transport (best
                # effort, full queues). Exact with one publisher per topic; a restarted or
                # second publisher only resets the baseline.
                if sequence is not None and last is not None and sequence > last + 1:
                    self._stats.lost_in_transport[side] += sequence - last - 1
                if sequence is not None:
                    self._last_sequence[side] = sequence
            if self._shutting_down:
                return
            cloud = self._validate(side, msg)
            add = self._pairer.add_source if side == SOURCE else self._pairer.add_target
            jumps = self._pairer.stats.time_jumps
            pair = add(cloud.stamp_ns / _NS_PER_S, cloud)
            if self._pairer.stats.time_jumps != jumps:
                self._throttle.warn('time_jump', f'{side} stamps went backwards: pairing '
                                    'buffers cleared (bag loop or sim-time reset?)')
            if pair is not None:
                self._on_pair(pair)
        except _Rejected as rejected:
            self._reject(side, rejected.reason, rejected.detail)
        except Exception as error:  # the callback must never raise into the executor
            self._reject(side, 'internal_error', f'{type(error).__name__}: {error}')

    def _validate(self, side: str, msg: PointCloud2) -> Cloud:
        values = self._values
        frame_id = msg.header.frame_id
        if not frame_id:
            raise _Rejected('empty_frame_id', 'header.frame_id is empty')
        stamp_ns = _stamp_ns(msg.header.stamp)
        if stamp_ns <= 0:
            raise _Rejected('zero_stamp', 'header.stamp is zero')
        now_ns = self.get_clock().now().nanoseconds
        # With use_sim_time the clock reads 0 until /clock arrives: no future check then.
        limit_ns = now_ns + int(values['max_future_stamp_s'] * _NS_PER_S)
        if now_ns > 0 and stamp_ns > limit_ns:
            raise _Rejected('future_stamp', f'header.stamp is {(stamp_ns - now_ns) / 1e9:.1f} s '
                            f'ahead of the node clock (max_future_stamp_s '
                            f'{values["max_future_stamp_s"]})')
        count = int(msg.width) * int(msg.height)
        if count > values['max_input_points']:
            raise _Rejected('too_large', f'{msg.width} x {msg.height} = {count} points > '
                            f'max_input_points {values["max_input_points"]}')
        try:
            xyz = pointcloud2_to_xyz(msg)  # (N, 3) float32, finite
        except PointCloud2Error as error:
            raise _Rejected('malformed', str(error)) from None
        if len(xyz) < values['min_input_points']:
            raise _Rejected('too_few_points', f'{len(xyz)} finite points < min_input_points '
                            f'{values["min_input_points"]}')
        return Cloud(xyz=xyz, frame_id=frame_id, stamp=msg.header.stamp, stamp_ns=stamp_ns,
                     received_s=time.monotonic())

    def _reject(self, side: str, reason: str, detail: str) -> None:
        with self._stats_lock:
            self._stats.rejected[f'{side}.{reason}'] += 1
        topic = self._subscriptions_by_side[side].topic_name
        self._throttle.warn(f'reject.{side}.{reason}',
                            f'rejected a cloud on {topic} ({reason}): {detail}')

    def _on_incompatible_qos(self, side: str, info: Any) -> None:
        try:
            with self._stats_lock:
                self._stats.incompatible_qos[side] += 1
            policy = getattr(info, 'last_policy_kind', '?')
            policy_name = getattr(policy, 'name', str(policy))
            topic = self._subscriptions_by_side[side].topic_name
            self._throttle.warn(
                f'qos.{side}',
                f'a publisher on {topic} offers QoS incompatible with this subscription '
                f'({policy_name}, total {getattr(info, "total_count", "?")}): its clouds will '
                f'not arrive; set reliable_input to match or change the publisher',
                error=True)
        except Exception as error:  # never raise into the executor
            self.get_logger().error(f'incompatible-QoS handler failed: {error!r}')

    def _on_pair(self, pair: Pair) -> None:
        with self._stats_lock:
            self._stats.pairs += 1
        self._latest_pair = pair
        if self._values['mode'] in ('continuous', 'calibrate'):
            self._worker.submit(_Job(pair))

    # ------------------------------------------------------------------ worker

    def _on_job_dropped(self, job: _Job) -> None:
        if job.pair is None:  # a superseded warm-up is no dropped pair
            return
        with self._stats_lock:
            self._stats.dropped_stale += 1
        if job.reply is not None:
            job.reply.set(False, 'superseded by a newer registration request')

    def _on_worker_error(self, error: Exception) -> None:
        with self._stats_lock:
            self._stats.errors += 1
            self._stats.last_error = f'{type(error).__name__}: {error}'
        self._throttle.warn('registration_error', 'registration failed: '
                            + ''.join(traceback.format_exception(error)).rstrip(), error=True)

    def _process_job(self, job: _Job) -> None:
        if job.pair is None:
            started = time.monotonic()
            self._registrar.warmup()
            self.get_logger().info(f'registrar warmed up in {time.monotonic() - started:.2f} s')
            return
        try:
            message = self._register(job.pair)
            if job.reply is not None:
                job.reply.set(*message)
        except Exception as error:
            if job.reply is not None:
                job.reply.set(False, f'registration failed: {type(error).__name__}: {error}')
            raise
        finally:
            if job.reply is not None:
                job.reply.set(False, 'registration did not finish')

    def _register(self, pair: Pair) -> Tuple[bool, str]:
        """Register one pair and publish what passes the gate; returns (success, summary)."""
        from vrhcf_core import InputError

        if self._shutting_down:
            return False, 'node is shutting down'
        source: Cloud = pair.source
        target: Cloud = pair.target
        started = time.monotonic()
        try:
            result = self._registrar.register(source.xyz, target.xyz)
        except InputError as error:
            with self._stats_lock:
                self._stats.rejected['pair.registration_input'] += 1
            self._throttle.warn('registration_input', f'pair rejected by the registrar: {error}')
            return False, f'input rejected by the registrar: {error}'
        duration_s = time.monotonic() - started
        if self._shutting_down:
            return False, 'node is shutting down'
        values = self._values
        reason, text = check_quality(result, min_inliers=values['min_inliers'],
                                     min_inlier_ratio=values['min_inlier_ratio'],
                                     min_fitness=values['min_fitness'])
        ratio = (result.num_inliers / result.num_correspondences
                 if result.num_correspondences else 0.0)
        summary = (f'fitness={float(result.fitness):.3f}, inliers={int(result.num_inliers)}/'
                   f'{int(result.num_correspondences)} (ratio {ratio:.3f}), '
                   f'registration {duration_s:.2f} s')
        with self._stats_lock:
            stats = self._stats
            stats.registered += 1
            stats.last_registration_s = duration_s
            stats.last_fitness = float(result.fitness)
            stats.last_inliers = int(result.num_inliers)
            stats.last_correspondences = int(result.num_correspondences)
            stats.last_inlier_ratio = ratio
            if reason:
                stats.quality_rejects[reason] += 1
                stats.consecutive_rejects += 1
                stats.last_reject_text = text
        if reason:
            self._throttle.warn(f'quality.{reason}', f'result rejected by the quality gate '
                                f'({text}); keeping the last good transform')
            return False, f'rejected by the quality gate: {text} ({summary})'

        T = np.asarray(result.transformation, dtype=np.float64)  # (4, 4) T_target_source
        published_T = T
        calibration_text = ''
        if values['mode'] == 'calibrate':
            estimate = self._add_calibration_sample(source, target, T)
            published_T = estimate.transformation
            calibration_text = (f'; calibration {estimate.num_inliers}/{estimate.num_samples} '
                                f'samples, spread {estimate.rotation_spread_deg:.2f} deg / '
                                f'{estimate.translation_spread_m:.3f} m, '
                                f'converged={estimate.converged}')
        transform = matrix_to_transform_stamped(published_T, target.frame_id, source.frame_id,
                                                source.stamp)
        if not self._publish(self._transform_pub, transform):
            return False, 'node is shutting down'
        if self._tf_broadcaster is not None and values['publish_tf']:
            self._publish_tf(transform)
        latency_s = (self.get_clock().now().nanoseconds - source.stamp_ns) / _NS_PER_S
        with self._stats_lock:
            stats = self._stats
            stats.accepted += 1
            stats.consecutive_rejects = 0
            stats.last_latency_s = latency_s
            stats.last_accepted_monotonic = time.monotonic()
            stats.last_published_stamp_ns = source.stamp_ns
        self._publish_visuals(source, target, T, result)
        return True, (f'published {target.frame_id} <- {source.frame_id}: {summary}, latency '
                      f'{latency_s:.2f} s{calibration_text}')

    def _publish_visuals(self, source: Cloud, target: Cloud, T: np.ndarray, result: Any) -> None:
        correspondences = np.asarray(result.correspondences, dtype=np.int64)  # (C, 2)
        if len(correspondences):
            source_kp = np.asarray(result.source_keypoints, dtype=np.float64)[
                correspondences[:, 0]]  # (C, 3) in the source frame
            target_kp = np.asarray(result.target_keypoints, dtype=np.float64)[
                correspondences[:, 1]]  # (C, 3) in the target frame
            source_in_target = source_kp @ T[:3, :3].T + T[:3, 3]  # (C, 3)
            markers = correspondences_to_markers(
                source_in_target, target_kp, np.asarray(result.inlier_mask, dtype=bool),
                target.frame_id, source.stamp, max_lines=int(self._values['max_marker_lines']))
            self._publish(self._markers_pub, markers)
        if self._values['publish_aligned_points']:
            aligned = source.xyz @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)
            self._publish(self._aligned_pub,
                          xyz_to_pointcloud2(aligned, target.frame_id, source.stamp))

    def _add_calibration_sample(self, source: Cloud, target: Cloud,
                                T: np.ndarray) -> CalibrationEstimate:
        frames = (target.frame_id, source.frame_id)
        with self._calibration_lock:
            if self._calibration_frames is not None and frames != self._calibration_frames:
                self._throttle.warn('calibration_frames', f'calibration frames changed from '
                                    f'{self._calibration_frames} to {frames}: samples reset')
                self._calibrator.reset()
            self._calibration_frames = frames
            estimate = self._calibrator.add(T)
            self._last_calibration_stamp = source.stamp
        pose = PoseWithCovarianceStamped()
        pose.header.frame_id = target.frame_id
        pose.header.stamp = source.stamp
        E = estimate.transformation
        pose.pose.pose.position.x, pose.pose.pose.position.y, pose.pose.pose.position.z = (
            float(v) for v in E[:3, 3])
        qx, qy, qz, qw = (float(v) for v in matrix_to_quaternion(E[:3, :3]))
        orientation = pose.pose.pose.orientation
        orientation.x, orientation.y, orientation.z, orientation.w = qx, qy, qz, qw
        pose.pose.covariance = [float(v) for v in estimate.covariance.reshape(-1)]
        self._publish(self._calibration_pub, pose)
        return estimate

    def _publish_tf(self, transform: TransformStamped) -> None:
        with self._publish_lock:
            if self._shutting_down:
                return
            try:
                self._tf_broadcaster.sendTransform(transform)
            except Exception as error:  # a TF failure must not stop the node
                self._throttle.warn('tf', f'cannot broadcast on /tf: {error!r}')

    def _publish(self, publisher: Any, msg: Any) -> bool:
        """Publish unless shutdown has begun; True when published."""
        with self._publish_lock:
            if self._shutting_down:
                return False
            try:
                publisher.publish(msg)
            except Exception as error:  # e.g. the context went down under a signal
                if not self._shutting_down and self.context.ok():
                    self._throttle.warn(f'publish.{publisher.topic_name}',
                                        f'publishing on {publisher.topic_name} failed: '
                                        f'{error!r}')
                return False
            return True

    # ------------------------------------------------------------------ services

    def _on_register(self, request: Trigger.Request, response: Trigger.Response
                     ) -> Trigger.Response:
        try:
            pair = self._latest_pair
            if pair is None:
                response.success, response.message = False, (
                    'no source/target pair received yet (check the topics, sync_slop and '
                    '/diagnostics)')
                return response
            reply = _Reply()
            with self._reply_lock:
                self._pending_replies.append(reply)
            try:
                if not self._worker.submit(_Job(pair, reply)):
                    reply.set(False, 'node is shutting down')
                deadline = time.monotonic() + self._values['register_timeout_s']
                # Wake up now and then so shutdown never waits on a parked service thread.
                while not reply.done.wait(0.1):
                    if self._shutting_down:
                        reply.set(False, 'node is shutting down')
                    elif time.monotonic() > deadline:
                        reply.set(False, f'registration took longer than register_timeout_s '
                                  f'({self._values["register_timeout_s"]} s)')
            finally:
                with self._reply_lock:
                    self._pending_replies.remove(reply)
            response.success, response.message = reply.success, reply.message
        except Exception as error:  # a service callback must answer, not raise
            response.success, response.message = False, f'internal error: {error!r}'
        return response

    def _on_save_calibration(self, request: Trigger.Request, response: Trigger.Response
                             ) -> Trigger.Response:
        try:
            with self._calibration_lock:
                estimate = self._calibrator.estimate
                frames = self._calibration_frames
                stamp = self._last_calibration_stamp
            if estimate is None or frames is None:
                response.success, response.message = False, (
                    'no calibration samples yet (mode must be calibrate and results must pass '
                    'the quality gate)')
                return response
            parent, child = frames
            stamp_s = None if stamp is None else _stamp_ns(stamp) / _NS_PER_S
            yaml_path, urdf_path = save_calibration(
                self._values['calibration_file'], estimate, parent_frame=parent,
                child_frame=child, stamp_s=stamp_s)
            state = 'converged' if estimate.converged else 'NOT converged yet'
            response.success = True
            response.message = (
                f'wrote {yaml_path} and {urdf_path}: {parent} <- {child}, {state}, '
                f'{estimate.num_inliers}/{estimate.num_samples} samples, spread '
                f'{estimate.rotation_spread_deg:.3f} deg / {estimate.translation_spread_m:.4f} m')
            self.get_logger().info(response.message)
        except Exception as error:
            response.success, response.message = False, f'cannot save the calibration: {error}'
        return response

    def _on_reset_calibration(self, request: Trigger.Request, response: Trigger.Response
                              ) -> Trigger.Response:
        try:
            with self._calibration_lock:
                samples = self._calibrator.num_samples
                self._calibrator.reset()
                self._calibration_frames = None
            response.success, response.message = True, f'forgot {samples} calibration samples'
        except Exception as error:
            response.success, response.message = False, f'internal error: {error!r}'
        return response

    # ------------------------------------------------------------------ diagnostics

    def diagnostics_values(self) -> Tuple[int, str, Dict[str, Any]]:
        """(level, message, key values) of the node's current state."""
        now_s = time.monotonic()
        values = self._values
        with self._stats_lock:
            stats = self._stats
            rejected = dict(stats.rejected)
            quality = dict(stats.quality_rejects)
            qos = dict(stats.incompatible_qos)
            snapshot = {
                'mode': values['mode'],
                'preset': self._preset,
                'device': self._device,
                'source_rate_hz': self._rates[SOURCE].rate_hz(now_s),
                'target_rate_hz': self._rates[TARGET].rate_hz(now_s),
                'source_received': stats.received[SOURCE],
                'target_received': stats.received[TARGET],
                'source_lost_in_transport': stats.lost_in_transport[SOURCE],
                'target_lost_in_transport': stats.lost_in_transport[TARGET],
                'pairs': stats.pairs,
                'pairs_registered': stats.registered,
                'pairs_accepted': stats.accepted,
                'pairs_dropped_stale': stats.dropped_stale,
                'unpaired_dropped': self._pairer.stats.pruned,
                'time_jumps': self._pairer.stats.time_jumps,
                'registration_errors': stats.errors,
                'rejected_total': sum(rejected.values()),
                'quality_rejected_total': sum(quality.values()),
                'last_latency_s': stats.last_latency_s,
                'last_registration_s': stats.last_registration_s,
                'last_fitness': stats.last_fitness,
                'last_inliers': stats.last_inliers,
                'last_correspondences': stats.last_correspondences,
                'last_inlier_ratio': stats.last_inlier_ratio,
                'busy': self._worker.busy,
            }
            consecutive = stats.consecutive_rejects
            last_reject_text = stats.last_reject_text
            last_error = stats.last_error
            accepted = stats.accepted
            since_accepted = now_s - stats.last_accepted_monotonic
            received = stats.received[SOURCE] + stats.received[TARGET]
        for key in sorted(rejected):
            snapshot[f'rejected.{key}'] = rejected[key]
        for key in sorted(quality):
            snapshot[f'quality_rejected.{key}'] = quality[key]
        for key in sorted(qos):
            snapshot[f'incompatible_qos.{key}'] = qos[key]
        snapshot['last_error'] = last_error
        estimate = self._calibrator.estimate
        if values['mode'] == 'calibrate' or estimate is not None:
            snapshot['calibration_samples'] = 0 if estimate is None else estimate.num_samples
            if estimate is not None:
                snapshot['calibration_inliers'] = estimate.num_inliers
                snapshot['calibration_rotation_spread_deg'] = estimate.rotation_spread_deg
                snapshot['calibration_translation_spread_m'] = estimate.translation_spread_m
                snapshot['calibration_rotation_stderr_deg'] = estimate.rotation_stderr_deg
                snapshot['calibration_translation_stderr_m'] = estimate.translation_stderr_m
                snapshot['calibration_last_change_rotation_deg'] = estimate.change_rotation_deg
                snapshot['calibration_last_change_translation_m'] = (
                    estimate.change_translation_m)
                snapshot['calibration_converged'] = estimate.converged

        level, parts = OK, []
        if qos:
            level = ERROR
            parts.append('incompatible QoS on ' + ', '.join(
                self._subscriptions_by_side[side].topic_name for side in sorted(qos)))
        if last_error and consecutive == 0 and accepted == 0:
            level = ERROR
            parts.append(f'registration failing: {last_error}')
        if received == 0:
            level = max(level, WARN)
            parts.append('waiting for clouds on '
                         f'{self._subscriptions_by_side[SOURCE].topic_name} and '
                         f'{self._subscriptions_by_side[TARGET].topic_name}')
        elif snapshot['pairs'] == 0:
            level = max(level, WARN)
            parts.append(f'no pair within sync_slop {values["sync_slop"]} s yet')
        if consecutive:
            # Many rejects in a row with nothing ever published means the setup is wrong.
            level = max(level, ERROR if not accepted and consecutive >= 10 else WARN)
            keep = 'keeping the last good transform' if accepted else 'no transform published'
            parts.append(f'last {consecutive} result(s) rejected ({last_reject_text}); {keep}')
        elif accepted:
            parts.append(f'last transform accepted {since_accepted:.1f} s ago (fitness '
                         f'{snapshot["last_fitness"]:.3f}, {snapshot["last_inliers"]} inliers, '
                         f'{snapshot["last_registration_s"]:.2f} s)')
        elif values['mode'] == 'on_demand' and snapshot['pairs']:
            parts.append('on_demand: call ~/register to register the latest pair')
        if estimate is not None:
            parts.append('calibration converged' if estimate.converged
                         else f'calibrating ({estimate.num_inliers} samples)')
        return level, '; '.join(parts) or 'ok', snapshot

    def _publish_diagnostics(self) -> None:
        try:
            level, message, snapshot = self.diagnostics_values()
            status = make_diagnostic_status(f'{self.get_name()}: registration', level, message,
                                            snapshot, hardware_id=self._device)
            array = make_diagnostic_array([status], self.get_clock().now())
            self._publish(self._diagnostics_pub, array)
        except Exception as error:  # never raise into the executor
            self._throttle.warn('diagnostics', f'cannot publish diagnostics: {error!r}')

    # ------------------------------------------------------------------ lifecycle

    @property
    def worker(self) -> LatestWinsWorker:
        return self._worker

    @property
    def registration_config(self) -> Any:
        """The RegistrationConfig the registrar was built with (parameters applied)."""
        return self._config

    def begin_shutdown(self) -> None:
        """Stop publishing and accepting work; wakes waiting service calls. Idempotent."""
        with self._publish_lock:
            self._shutting_down = True
        if hasattr(self, '_worker'):
            self._worker.stop(timeout_s=0.0)
        with self._reply_lock:
            for reply in self._pending_replies:
                reply.set(False, 'node is shutting down')

    @property
    def registration_in_flight(self) -> bool:
        """True while the worker thread still runs (e.g. a registration during shutdown)."""
        return hasattr(self, '_worker') and self._worker.alive

    def destroy_node(self) -> None:
        self.begin_shutdown()
        if hasattr(self, '_worker'):
            # A registration cannot be interrupted; it publishes nothing after begin_shutdown.
            self._worker.stop(timeout_s=1.0)
        super().destroy_node()


def main(args: Optional[List[str]] = None, *,
         registrar_factory: Optional[RegistrarFactory] = None) -> int:
    """Run the node until SIGINT/SIGTERM; returns the process exit status."""
    # rclpy's default signal handlers turn SIGINT and SIGTERM into a context shutdown, which
    # ends spin() cleanly; KeyboardInterrupt is still caught for a signal during start-up.
    rclpy.init(args=args)
    node: Optional[RegisterNode] = None
    executor: Optional[MultiThreadedExecutor] = None
    status = 0
    try:
        node = RegisterNode(registrar_factory=registrar_factory)
        executor = MultiThreadedExecutor(num_threads=4)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (StartupError, ParameterException) as error:
        if rclpy.ok():
            get_logger(NODE_NAME).fatal(str(error))
            status = 1
    except Exception:
        # A signal can shut the context down while spin() builds its wait set (RCLError:
        # context is not valid); that is a normal shutdown. Anything else is a real failure.
        if rclpy.ok():
            get_logger(NODE_NAME).fatal('node failed:\n' + traceback.format_exc())
            status = 1
    finally:
        if node is not None:
            node.begin_shutdown()
        if executor is not None:
            executor.shutdown(timeout_sec=2.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    if node is not None and node.registration_in_flight:
        # The worker is still inside native code (torch, Open3D, numpy). Letting the
        # interpreter finalize under it runs C++ static destructors beneath a live thread,
        # which aborts the process; the ROS side is already shut down, so leave at once.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    return status


if __name__ == '__main__':
    raise SystemExit(main())
