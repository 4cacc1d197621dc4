"""The vrhcf registration node: `ros2 run vrhcf_ros register_node` (docs/ros_node.md).

Pairs ``source/points`` and ``target/points`` (PointCloud2) by stamp, registers each pair in a
worker thread and publishes what the registrar accepted (its acceptance, configured by the
min_* parameters, is the one gate; the node adds only the prior):

- ``~/transform`` TransformStamped T_target_source (transient local): header frame = the target
  cloud's frame, child = the source cloud's frame, stamp = the source cloud's; in calibrate mode
  the running calibration; ``~/calibration`` that calibration with the covariance of its mean;
- ``~/pose`` PoseWithCovarianceStamped: the result stated in calibration.parent_frame /
  child_frame, fixed-axis covariance (robot_localization's convention);
- ``~/correspondences`` markers, ``~/aligned_points`` (optional);
- tf (vrhcf_ros.publication, vrhcf_ros.tf_tree): /tf_static on a commit, /tf to a distinct
  frame outside calibrate mode, never an edge that gives a frame a second parent;
- ``~/drift`` DiagnosticStatus: continuous mode, each result against the committed calibration
  (vrhcf_ros.drift); ``/diagnostics``: registration, one topic status per input, drift, tf
  (vrhcf_ros.status).

Services (std_srvs/Trigger): ``~/register``, ``~/commit_calibration`` (``~/save_calibration``
is the same), ``~/reset_calibration`` (vrhcf_ros.lifecycle: calibrate mode proposes, a commit
puts the calibration on /tf_static once and writes the rig's files); ``~/enable``
(std_srvs/SetBool) unsubscribes and holds results back, or resumes. ``register_node
--managed`` runs `ManagedRegisterNode`, the same node as a lifecycle node (configure: parameters,
registrar, restored calibration; activate: subscribe; deactivate: hold results back).
Parameters (vrhcf_ros.params) are validated in the on-set and applied in the post-set callback.
Threading: cloud callbacks in one mutually exclusive group (the pairer is not thread safe),
services and the diagnostics timer in a MultiThreadedExecutor, registration in a latest-wins
worker thread that describes each cloud once per message (vrhcf_ros.features) and registers the
pair (vrhcf_ros.jobs); with ``pipeline`` two such threads (vrhcf_ros.worker.Pipeline) describe
the newest pair while the previous one is matched and published. Every publish goes through
vrhcf_ros.outputs, which refuses once shutdown has begun.
"""
from __future__ import annotations

import sys
import threading
import time
from typing import Any

from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import SetBool, Trigger

from msg_adapters import NS_PER_S
from vrhcf_core.calibration import ExtrinsicCalibrator
from vrhcf_ros import params as node_params
from vrhcf_ros import spin
from vrhcf_ros.calibration_files import calibration_path
from vrhcf_ros.estimator import (
    CalibrationSession,
    Estimator,
    RegistrarFactory,
    RegistrarLike,
    describes,
)
from vrhcf_ros.features import FeatureCache, PairDescriber
from vrhcf_ros.inputs import (
    Cloud,
    InputLimits,
    InputRejected,
    StreamMonitor,
    header_delay_s,
    incompatible_qos_text,
    validate_cloud,
)
from vrhcf_ros.jobs import Job, PairJobs
from vrhcf_ros.lifecycle import CalibrationLifecycle
from vrhcf_ros.memory import keep_large_blocks, limit_arenas
from vrhcf_ros.outputs import Outputs, TfBroadcaster, TFMessage
from vrhcf_ros.pairing import ApproximateTimePairer, Pair
from vrhcf_ros.publication import Publication
from vrhcf_ros.qos import input_qos
from vrhcf_ros.status import (
    RegistrationStats,
    StatusFields,
    StreamLimits,
    TfSnapshot,
    drift_status,
    registration_status,
    stream_status,
    tf_status,
)
from vrhcf_ros.sweeps import SweepPairs
from vrhcf_ros.tf_tree import Tf2Tree, TfOutput, TfSink, TfTree
from vrhcf_ros.throttle import Throttle
from vrhcf_ros.worker import Pipeline, Replies

try:  # a real ROS install has tf2_ros; the PyPI wheels do not
    from tf2_ros import Buffer, TransformListener
except ImportError:  # pragma: no cover - depends on the installation
    Buffer = TransformListener = None

__all__ = ['NODE_NAME', 'ManagedRegisterNode', 'RegisterNode', 'StartupError', 'main']

NODE_NAME = 'vrhcf_register'
MALLOC_ARENAS = 2  # vrhcf_ros.memory
GIL_SWITCH_INTERVAL_S = 0.0005  # sys.setswitchinterval in main (Python's default: 0.005)
HEAP_BLOCKS_UP_TO = 32 << 20  # clouds of up to 32 MB reuse heap memory (vrhcf_ros.memory)
HEAP_TRIM_ABOVE = 16 << 20  # and more than 16 MB free at the heap's top goes back to the OS
SOURCE, TARGET = 'source', 'target'


class StartupError(RuntimeError):
    """The node cannot start with this configuration; the message says why."""


def _default_registrar_factory(config: Any, *, device: str,
                               weights: str | None) -> RegistrarLike:
    from vrhcf_core import Registrar  # torch and open3d load here, not at import

    return Registrar(config, device=device, weights=weights)


class _RegisterCore:
    """The node's behaviour, shared by the plain node (`RegisterNode`) and the managed one
    (`ManagedRegisterNode`): `_configure` builds everything but the subscriptions (parameters,
    the registrar, which loads torch, the restored prior, publishers, services, the worker);
    `_set_enabled` subscribes and lets results out, or unsubscribes and holds them."""

    def _init_state(self, registrar_factory: RegistrarFactory | None,
                    tf_tree: TfTree | None, tf_sink: TfSink | None) -> None:
        self._stats_lock = threading.Lock()
        self._stats = RegistrationStats()
        self._latest_pair: Pair | None = None
        self._replies = Replies()
        self._started_s = time.monotonic()
        self._registrar_factory = registrar_factory
        self._tf_tree, self._tf_sink = tf_tree, tf_sink
        self._subscriptions_by_side: dict[str, Any] = {}
        self._enabled = False
        self._configured = False

    def _configure(self) -> None:
        """Everything but the subscriptions; raises StartupError naming what is wrong."""
        try:
            self._values, self._preset, self._config = node_params.declare_all(self)
        except ValueError as error:
            raise StartupError(f'invalid parameters: {error}') from error
        self._throttle = Throttle(self.get_logger(), self._values['warn_period_s'])
        self._calibration = CalibrationSession(
            ExtrinsicCalibrator(**node_params.calibrator_kwargs(self._values)))
        self._pairer: ApproximateTimePairer[Cloud] = ApproximateTimePairer(
            sync_slop_s=self._values['sync_slop'],
            queue_size=self._values['pair_queue_size'], reuse=self._values['pair_reuse'])
        self._sweeps = SweepPairs(sweeps=self._values['calibrate_sweeps'],
                                  voxel_size_m=self._values['calibrate_sweep_voxel_m'])

        if self._values['torch_threads'] > 0:
            import torch  # heavy and optional until asked for

            torch.set_num_threads(self._values['torch_threads'])
        factory = self._registrar_factory or _default_registrar_factory
        started = time.monotonic()
        try:
            self._registrar = factory(self._config, device=self._values['device'],
                                      weights=self._values['weights'] or None)
        except (ValueError, OSError, RuntimeError) as error:
            raise StartupError(f'cannot create the registrar: {error}') from error
        self._device = str(getattr(self._registrar, 'device', self._values['device']))
        self._estimator = Estimator(self._registrar, self._calibration)
        self._stats.preset, self._stats.device = self._preset, self._device
        load_s = time.monotonic() - started

        self._create_interfaces(self._tf_tree, self._tf_sink)
        self._lifecycle.restore(self._values, self.get_clock().now().nanoseconds)
        self._describer: PairDescriber | None = None
        if describes(self._registrar):  # else whole registrations, in one stage
            cache = FeatureCache(
                max_clouds_per_side=self._values['feature_cache.max_clouds'],
                max_bytes=int(self._values['feature_cache.max_mb'] * 2**20))
            self._describer = PairDescriber(
                self._registrar, cache, {side: self._streams[side].topic for side in
                                         (SOURCE, TARGET)},
                # with several registrations in flight each describes its own two clouds
                parallel=(self._values['feature_threads'] > 1
                          and self._values['registration_threads'] == 1))
        self._jobs = PairJobs(
            self._registrar, self._estimator, self._describer, self._lifecycle,
            self._publication, self.outputs, self._throttle, self.get_logger(), self._stats,
            self._stats_lock, values=lambda: self._values,
            now_ns=lambda: self.get_clock().now().nanoseconds, reject=self._reject)
        two_stages = self._describer is not None and self._values['pipeline']
        self._worker: Pipeline[Job] = Pipeline(
            self._jobs.process if two_stages or not self._describer else self._jobs.run,
            prepare=self._jobs.prepare if two_stages else None, name='vrhcf-registration',
            on_error=self._jobs.failed, on_drop=self._jobs.dropped,
            threads=1 if two_stages else self._values['registration_threads'])
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        if self._values['warmup'] and hasattr(self._registrar, 'warmup'):
            # In the worker, so the node answers at once; a pair arriving meanwhile waits.
            self._worker.submit(Job(None))
        self._configured = True
        self._log_configuration(load_s)

    def _set_enabled(self, enabled: bool) -> None:
        """Subscribe and publish results, or unsubscribe and publish only /diagnostics (a
        registration in flight finishes, its results held back). Idempotent."""
        if enabled == self._enabled:
            return
        self._enabled = enabled
        self.outputs.enabled = enabled
        if enabled:
            self._subscribe()
        else:
            for subscription in self._subscriptions_by_side.values():
                self.destroy_subscription(subscription)
            self._subscriptions_by_side = {}
        self.get_logger().info('enabled: subscribed, publishing results' if enabled else
                               'disabled: unsubscribed, results held back')

    @property
    def enabled(self) -> bool:
        return self._enabled

    def _subscribe(self) -> None:
        values = self._values
        qos = input_qos(reliable=values['reliable_input'], depth=values['input_queue_depth'])
        input_group = MutuallyExclusiveCallbackGroup()
        for side in (SOURCE, TARGET):
            events = SubscriptionEventCallbacks(
                incompatible_qos=lambda info, side=side: self._on_incompatible_qos(side, info))
            self._subscriptions_by_side[side] = self.create_subscription(
                PointCloud2, f'{side}/points',
                lambda msg, info, side=side: self._on_cloud(side, msg, info), qos,
                callback_group=input_group, event_callbacks=events)

    def _teardown(self) -> None:
        """Undo `_configure` (the managed node's cleanup); the parameters stay declared."""
        self._set_enabled(False)
        self.begin_shutdown()
        self._worker.stop(timeout_s=1.0)
        self.remove_on_set_parameters_callback(self._validate_parameters)
        self.remove_post_set_parameters_callback(self._apply_parameters)
        for entity in self._configured_entities:
            kind, item = entity
            getattr(self, f'destroy_{kind}')(item)
        self._configured = False
        self._replies = Replies()

    def _create_interfaces(self, tf_tree: TfTree | None, tf_sink: TfSink | None) -> None:
        values = self._values
        before = self._entities()
        self._streams = {side: StreamMonitor(self.resolve_topic_name(f'{side}/points'))
                         for side in (SOURCE, TARGET)}
        self._hardware_id = f'{self._streams[SOURCE].topic}+{self._streams[TARGET].topic}'

        self.outputs = Outputs(self, self._throttle)
        if tf_tree is None and Buffer is not None:
            self._tf_buffer = Buffer()
            self._tf_listener = TransformListener(self._tf_buffer, self)
            tf_tree = Tf2Tree(self._tf_buffer)
        if tf_sink is None and TFMessage is not None:
            tf_sink = TfBroadcaster(self, self.outputs)
        self._publication = Publication(self.outputs, TfOutput(tf_tree, tf_sink),
                                        self._throttle)
        self._lifecycle = CalibrationLifecycle(
            self._estimator, self._calibration, self._publication, self.get_logger(),
            path_for=lambda values: calibration_path(values, self.get_fully_qualified_name()))
        service_group = ReentrantCallbackGroup()
        for name, callback in (('~/register', self._on_register),
                               ('~/commit_calibration', self._on_commit_calibration),
                               # the name before commit existed; the same commit
                               ('~/save_calibration', self._on_commit_calibration),
                               ('~/reset_calibration', self._on_reset_calibration)):
            self.create_service(Trigger, name, callback, callback_group=service_group)
        self.create_timer(values['diagnostics_period_s'], self._publish_diagnostics,
                          callback_group=MutuallyExclusiveCallbackGroup())
        self._configured_entities = [entity for entity in self._entities()
                                     if entity not in before]

    def _entities(self) -> list[tuple[str, Any]]:
        return ([('publisher', p) for p in self.publishers]
                + [('service', s) for s in self.services]
                + [('timer', t) for t in self.timers])

    def _log_configuration(self, load_s: float) -> None:
        tf_state = self._publication.tf.available or 'on' if self._values['publish_tf'] else 'off'
        for line in node_params.describe(self._values, self._config) + [
                f'ready: preset={self._preset}, device={self._device}, mode='
                f'{self._values["mode"]}, inputs {self._streams[SOURCE].topic} and '
                f'{self._streams[TARGET].topic}, tf {tf_state}, registrar created in '
                f'{load_s:.2f} s']:
            self.get_logger().info(line)

    # ------------------------------------------------------------------ parameters

    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """On-set callback: judge the change as a whole; change nothing."""
        changed = dict(self._values)
        changed.update((p.name, p.value) for p in parameters if p.name in changed)
        reason = node_params.validate(changed)
        return SetParametersResult(successful=not reason, reason=reason or '')

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        """Post-set callback: the change was accepted; apply it."""
        previous_mode = self._values['mode']
        changed = dict(self._values)
        changed.update((p.name, p.value) for p in parameters if p.name in changed)
        self._values = changed
        self._pairer.sync_slop_s = changed['sync_slop']
        self._throttle.period_s = changed['warn_period_s']
        self._calibration.configure(**node_params.calibrator_kwargs(changed))
        self._sweeps.configure(sweeps=changed['calibrate_sweeps'],
                               voxel_size_m=changed['calibrate_sweep_voxel_m'])
        if any(p.name in node_params.ACCEPTANCE_FIELDS for p in parameters):
            self._config = node_params.registration_config(changed, self._config)
            self._registrar.set_acceptance(self._config.acceptance)  # the one gate
        if any(p.name in node_params.GUESS_FIELDS for p in parameters):
            self._lifecycle.guess_changed()  # the next pair takes the new guess
        if changed['mode'] != previous_mode and changed['mode'] == 'calibrate':
            self._lifecycle.reset(drop_prior=False)  # a new calibration run starts from scratch
            self._sweeps.reset()
        if changed['mode'] != previous_mode:
            self.get_logger().info(f'mode: {previous_mode} -> {changed["mode"]}')

    # ------------------------------------------------------------------ input

    def _on_cloud(self, side: str, msg: PointCloud2, info: dict | None = None) -> None:
        try:
            now_ns = self.get_clock().now().nanoseconds
            received_s = time.monotonic()
            with self._stats_lock:
                # Ages and rates in ROS time: under `ros2 bag play -r` (sim time) the stream's
                # own pace, not the wall clock's.
                self._streams[side].tick(
                    now_ns / NS_PER_S, delay_s=header_delay_s(msg, now_ns),
                    sequence=(info or {}).get('publication_sequence_number'))
            if self.outputs.closed:
                return
            cloud = validate_cloud(msg, InputLimits.from_values(self._values), now_ns=now_ns,
                                   received_s=received_s)
            add = self._pairer.add_source if side == SOURCE else self._pairer.add_target
            jumps = self._pairer.stats.time_jumps
            pair = add(cloud.stamp_ns / NS_PER_S, cloud)
            if self._pairer.stats.time_jumps != jumps:
                self._throttle.warn('time_jump', f'{side} stamps went backwards: pairing '
                                    'buffers cleared (bag loop or sim-time reset?)')
            if pair is not None:
                self._on_pair(pair)
        except InputRejected as rejected:
            self._reject(side, rejected.reason, rejected.detail)
        except Exception as error:  # the callback must never raise into the executor
            self._reject(side, 'internal_error', f'{type(error).__name__}: {error}')

    def _reject(self, side: str, reason: str, detail: str) -> None:
        with self._stats_lock:
            self._stats.rejected[f'{side}.{reason}'] += 1
        self._throttle.warn(f'reject.{side}.{reason}', f'rejected a cloud on '
                            f'{self._streams[side].topic} ({reason}): {detail}')

    def _on_incompatible_qos(self, side: str, info: Any) -> None:
        try:
            with self._stats_lock:
                self._stats.incompatible_qos[side] += 1
            self._throttle.warn(f'qos.{side}', incompatible_qos_text(
                self._streams[side].topic, info), error=True)
        except Exception as error:  # never raise into the executor
            self.get_logger().error(f'incompatible-QoS handler failed: {error!r}')

    def _on_pair(self, pair: Pair) -> None:
        with self._stats_lock:
            self._stats.pairs += 1
        self._latest_pair = pair
        self._hardware_id = f'{pair.source.frame_id}+{pair.target.frame_id}'  # the sensor pair
        if self._values['mode'] == 'calibrate':
            accumulated = self._sweeps.add(pair)  # the pair itself with calibrate_sweeps = 1
            if accumulated is not None:
                self._worker.submit(Job(accumulated))
        elif self._values['mode'] == 'continuous':
            self._worker.submit(Job(pair))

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
            reply = self._replies.open()
            try:
                if not self._worker.submit(Job(pair, reply)):
                    reply.set(False, 'node is shutting down')
                response.success, response.message = self._replies.wait(
                    reply, self._values['register_timeout_s'])
            finally:
                self._replies.close(reply)
        except Exception as error:  # a service callback must answer, not raise
            response.success, response.message = False, f'internal error: {error!r}'
        return response

    def _on_commit_calibration(self, request: Trigger.Request, response: Trigger.Response
                               ) -> Trigger.Response:
        try:
            response.success, response.message = self._lifecycle.commit(self._values)
            self.get_logger().info(response.message)
        except Exception as error:
            response.success, response.message = False, f'cannot commit the calibration: {error}'
        return response

    def _on_reset_calibration(self, request: Trigger.Request, response: Trigger.Response
                              ) -> Trigger.Response:
        try:
            samples = self._lifecycle.reset(drop_prior=True)
            response.success, response.message = True, (
                f'forgot {samples} calibration samples and the committed prior; the committed '
                'calibration stays on /tf_static until the next commit')
        except Exception as error:
            response.success, response.message = False, f'internal error: {error!r}'
        return response

    # ------------------------------------------------------------------ diagnostics

    def _snapshot(self, now_s: float, uptime_s: float) -> RegistrationStats:
        """``now_s``: the node clock (ROS time) in seconds; ``uptime_s``: wall time since start."""
        with self._stats_lock:
            streams = {side: self._streams[side].snapshot(now_s) for side in (SOURCE, TARGET)}
            return self._stats.snapshot(
                now_s, mode=self._values['mode'], source_topic=streams[SOURCE].topic,
                target_topic=streams[TARGET].topic, sync_slop_s=self._values['sync_slop'],
                source_received=streams[SOURCE].received,
                target_received=streams[TARGET].received,
                source_rate_hz=streams[SOURCE].rate_hz, target_rate_hz=streams[TARGET].rate_hz,
                source_lost_in_transport=streams[SOURCE].lost_in_transport,
                target_lost_in_transport=streams[TARGET].lost_in_transport,
                unpaired_dropped=self._pairer.stats.pruned,
                time_jumps=self._pairer.stats.time_jumps, busy=self._worker.busy,
                calibration=self._calibration.estimate, uptime_s=uptime_s,
                max_time_without_accept_s=self._values['max_time_without_accept_s'],
                prior=self._prior_text(), **self._feature_fields())

    def _feature_fields(self) -> dict[str, Any]:
        if self._describer is None:
            return {}
        cache = self._describer.cache.stats
        return {'feature_cache_hits': cache.hits, 'feature_cache_misses': cache.misses,
                'feature_cache_entries': cache.entries, 'feature_cache_mb': cache.nbytes / 2**20,
                'last_describe_s': self._describer.last_describe_s}

    def _prior_text(self) -> str:
        pair = self._latest_pair
        if pair is None:
            return 'none'
        return self._lifecycle.prior_description(pair.target.frame_id, pair.source.frame_id,
                                                 self._values)

    def diagnostics_values(self) -> tuple[int, str, dict[str, Any]]:
        """(level, message, key values) of the registration task now."""
        status = self.diagnostics()[0]
        return status.level, status.message, status.values

    def diagnostics(self) -> list[StatusFields]:
        """Every status of /diagnostics now: registration, one per input stream, drift, tf."""
        name, hardware_id, values = self.get_name(), self._hardware_id, self._values
        # Ages in ROS time (sim time under bag replay); the start-up grace in wall time.
        now_s = self.get_clock().now().nanoseconds / NS_PER_S
        uptime_s = time.monotonic() - self._started_s
        statuses = [registration_status(f'{name}: registration',
                                        self._snapshot(now_s, uptime_s),
                                        hardware_id=hardware_id)]
        for side in (SOURCE, TARGET):
            limits = StreamLimits(values['input_timeout_s'], values['input_error_timeout_s'],
                                  values[f'{side}.min_rate_hz'], values['input_max_delay_s'])
            with self._stats_lock:
                snapshot = self._streams[side].snapshot(now_s)
            statuses.append(stream_status(f'{name}: {snapshot.topic} topic status', snapshot,
                                          limits, uptime_s=uptime_s,
                                          hardware_id=hardware_id))
        committed = self._lifecycle.committed
        statuses.append(drift_status(
            f'{name}: drift', self._lifecycle.drift.last, mode=values['mode'],
            committed=committed.origin if committed is not None else '',
            hardware_id=hardware_id))
        tf = self._publication.tf
        statuses.append(tf_status(f'{name}: tf', TfSnapshot(
            enabled=values['publish_tf'], unavailable=tf.available,
            edges=[f'{parent} -> {child}' for parent, child in tf.owned], sent=tf.sent,
            error=self._publication.tf_error, conflicts=tf.conflicts()),
            hardware_id=hardware_id))
        return statuses

    def _publish_diagnostics(self) -> None:
        try:
            now = self.get_clock().now()
            self._lifecycle.flush(self._values, time.monotonic() - self._started_s,
                                  now.nanoseconds)
            self.outputs.diagnostics(self.diagnostics(), now)
        except Exception as error:  # never raise into the executor
            self._throttle.warn('diagnostics', f'cannot publish diagnostics: {error!r}')

    # ------------------------------------------------------------------ lifecycle

    @property
    def worker(self) -> Pipeline:
        """The registration pipeline (busy from a pair's description to its publication)."""
        return self._worker

    @property
    def describer(self) -> PairDescriber | None:
        """The feature cache's front (None for a registrar without describe)."""
        return self._describer

    @property
    def registration_config(self) -> Any:
        """The RegistrationConfig the registrar was built with (parameters applied)."""
        return self._config

    def begin_shutdown(self) -> None:
        """Stop publishing and accepting work; wakes waiting service calls. Idempotent."""
        if hasattr(self, 'outputs'):
            self.outputs.close()
        if hasattr(self, '_worker'):
            self._worker.stop(timeout_s=0.0)
        self._replies.cancel_all('node is shutting down')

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


class RegisterNode(_RegisterCore, Node):
    """Cross-source point cloud registration node (see the module docstring): configured and
    subscribed at construction; ``~/enable`` (std_srvs/SetBool) unsubscribes and holds the
    results back, or resumes."""

    def __init__(self, node_name: str = NODE_NAME, *, namespace: str | None = None,
                 context: Any = None, cli_args: list[str] | None = None,
                 parameter_overrides: list[Parameter] | None = None,
                 registrar_factory: RegistrarFactory | None = None,
                 tf_tree: TfTree | None = None, tf_sink: TfSink | None = None) -> None:
        """``tf_tree`` / ``tf_sink``: where tf is read and written; by default a tf2_ros
        Buffer and this node's TfBroadcaster when tf2_ros / tf2_msgs are importable."""
        super().__init__(node_name, namespace=namespace, context=context, cli_args=cli_args,
                         parameter_overrides=parameter_overrides)
        self._init_state(registrar_factory, tf_tree, tf_sink)
        self._configure()
        self.create_service(SetBool, '~/enable', self._on_enable,
                            callback_group=ReentrantCallbackGroup())
        self._set_enabled(True)

    def _on_enable(self, request: SetBool.Request, response: SetBool.Response
                   ) -> SetBool.Response:
        try:
            self._set_enabled(bool(request.data))
            response.success = True
            response.message = 'enabled' if request.data else 'disabled'
        except Exception as error:  # a service callback must answer, not raise
            response.success, response.message = False, f'internal error: {error!r}'
        return response


class ManagedRegisterNode(_RegisterCore, LifecycleNode):
    """The node as a managed (lifecycle) node: the constructor only creates the node (no
    parameters declared, torch not loaded); configure declares the parameters, creates the
    registrar, restores the calibration and creates publishers and services; activate
    subscribes and lets results out; deactivate unsubscribes and holds them back; cleanup
    undoes configure; shutdown stops the worker."""

    def __init__(self, node_name: str = NODE_NAME, *, namespace: str | None = None,
                 context: Any = None, cli_args: list[str] | None = None,
                 parameter_overrides: list[Parameter] | None = None,
                 registrar_factory: RegistrarFactory | None = None,
                 tf_tree: TfTree | None = None, tf_sink: TfSink | None = None) -> None:
        super().__init__(node_name, namespace=namespace, context=context, cli_args=cli_args,
                         parameter_overrides=parameter_overrides)
        self._init_state(registrar_factory, tf_tree, tf_sink)

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._configure()
        except StartupError as error:
            self.get_logger().error(f'configure failed: {error}')
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._set_enabled(True)
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._set_enabled(False)
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.begin_shutdown()
        return TransitionCallbackReturn.SUCCESS


def main(args: list[str] | None = None, *,
         registrar_factory: RegistrarFactory | None = None) -> int:
    """Run the node until SIGINT/SIGTERM; returns the process exit status."""
    # Before the threads allocate: with one malloc arena per thread each keeps its high-water
    # mark (benchmarks/bench_node.py: RSS 510 -> 1600 MB in 60 s with both pipeline stages
    # busy; +21 MB/min with 2 arenas and a trim after each job).
    limit_arenas(MALLOC_ARENAS)
    # The executor thread releases and retakes the GIL many times per message; behind a
    # registration thread each retake waits out the switch interval (a convoy), which starved
    # the executor. benchmarks/bench_node.py run --duration 60, two runs each: latency p95 1.60 /
    # 2.10 s at Python's 5 ms, 1.32 / 1.69 s at 0.5 ms, with 17 % more pairs registered.
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    keep_large_blocks(HEAP_BLOCKS_UP_TO, trim_above=HEAP_TRIM_ABOVE)
    # `register_node --managed`: the lifecycle node, driven by `ros2 lifecycle set` or a
    # lifecycle manager (launch: managed:=true).
    node_class = ManagedRegisterNode if '--managed' in remove_ros_args(
        sys.argv if args is None else args)[1:] else RegisterNode
    return spin.run(lambda: node_class(registrar_factory=registrar_factory), name=NODE_NAME,
                    args=args, startup_errors=(StartupError,))


if __name__ == '__main__':
    raise SystemExit(main())
