"""Regression harness: replay a bag into a real `register_node` process and score its output.

`run_regression(bag, ...)` starts the node as a subprocess (the same executable a robot runs,
with its inputs remapped to the bag's topics), replays the bag into it with `BagPlayer`,
collects everything the node publishes (``~/transform``, ``/diagnostics`` and optionally
``~/correspondences``, ``~/aligned_points``, ``~/calibration``), waits until every pair the
node formed is registered or counted as dropped, stops the node with SIGINT and compares each
published transform with the ground truth recorded in the bag (the TransformStamped or
/tf_static chain at the output's stamp). The report holds, per output, RE / TE / success and
two latencies - from the source cloud's publication, and from its stamp on the playback clock
(what `now - stamp` reads on a live robot at rate 1) - plus RR, the drop counters of the node's
diagnostics and the messages lost in transport.

`python -m vrhcf_ros.regression BAG` runs it from the command line (see `main`).
"""
from __future__ import annotations

import argparse
import contextlib
from dataclasses import asdict, dataclass, field
import json
import logging
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

from msg_adapters import pointcloud2_to_xyz, transform_to_matrix
from vrhcf_core.eval.bag_dataset import (
    CUSTOM_GT_TOPIC,
    CUSTOM_SOURCE_TOPIC,
    CUSTOM_TARGET_TOPIC,
    BagError,
    GroundTruth,
    custom_data,
    header_from_cdr,
    open_bag,
)
from vrhcf_core.eval.metrics import registration_success, rotation_error_deg, translation_error_m

LOGGER = logging.getLogger('vrhcf_ros.regression')
NODE_NAME = 'vrhcf_register'
_NS_PER_S = 1_000_000_000


class RegressionError(RuntimeError):
    """The regression could not run (node did not start, bag unusable); the message says why."""


def ros_environment(base: Optional[Dict[str, str]] = None) -> Dict[str, str]:
    """Environment for a node subprocess: this process's ROS settings, localhost discovery,
    unbuffered output."""
    env = dict(os.environ if base is None else base)
    env.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env['PYTHONUNBUFFERED'] = '1'
    return env


def format_parameter(value: Any) -> str:
    """A parameter value as `-p name:=VALUE` wants it (YAML)."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(format_parameter(v) for v in value) + ']'
    if isinstance(value, float) and math.isinf(value):
        return '.inf' if value > 0 else '-.inf'
    return str(value)


class NodeProcess:
    """`register_node` in a subprocess, its inputs remapped, its output logged to a file.

    command: the program to run (default: this interpreter with -m vrhcf_ros.register_node);
    ROS arguments (node name, parameters, remaps) are appended after --ros-args.
    """

    def __init__(self, *, source_topic: str, target_topic: str,
                 parameters: Optional[Dict[str, Any]] = None, node_name: str = NODE_NAME,
                 command: Optional[Sequence[str]] = None, log_path: Optional[Path] = None,
                 env: Optional[Dict[str, str]] = None) -> None:
        self.node_name = node_name
        self.command = list(command or [sys.executable, '-m', 'vrhcf_ros.register_node'])
        self.ros_args = ['--ros-args', '-r', f'__node:={node_name}',
                         '-r', f'source/points:={source_topic}',
                         '-r', f'target/points:={target_topic}']
        for name, value in (parameters or {}).items():
            self.ros_args += ['-p', f'{name}:={format_parameter(value)}']
        self._own_log = log_path is None
        self.log_path = Path(log_path) if log_path else Path(
            tempfile.mkstemp(prefix='vrhcf_node_', suffix='.log')[1])
        self.env = ros_environment(env)
        self.process: Optional[subprocess.Popen] = None
        self.returncode: Optional[int] = None

    def start(self) -> 'NodeProcess':
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, 'w', encoding='utf-8') as log:
            self.process = subprocess.Popen(self.command + self.ros_args, env=self.env,
                                            stdout=log, stderr=subprocess.STDOUT)
        return self

    @property
    def pid(self) -> int:
        return self.process.pid if self.process is not None else -1

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def stop(self, timeout_s: float = 10.0) -> Optional[int]:
        """SIGINT, then SIGKILL after `timeout_s`; returns the exit status (-9 when killed)."""
        if self.process is None:
            return None
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5.0)
        self.returncode = self.process.returncode
        return self.returncode

    def log_text(self, tail_chars: int = 4000) -> str:
        try:
            text = self.log_path.read_text(encoding='utf-8', errors='replace')
        except OSError:
            return ''
        return text[-tail_chars:]

    def cleanup(self) -> None:
        if self._own_log:
            with contextlib.suppress(OSError):
                self.log_path.unlink()

    def __enter__(self) -> 'NodeProcess':
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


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
    """Subscriptions to what the node under test publishes; callbacks only store."""

    def __init__(self, node: Any, node_name: str, *, markers: bool = False,
                 aligned: bool = False, calibration: bool = False) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2
        from visualization_msgs.msg import MarkerArray

        self.node_name = node_name
        self._lock = threading.Lock()
        self.transforms: List[Received] = []
        self.diagnostics: List[Received] = []  # (wall, {key: value}) of the node's status
        self.diagnostic_levels: List[int] = []
        self.markers: List[Received] = []
        self.aligned: List[Received] = []
        self.calibration: List[Received] = []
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

    def _store(self, bucket: List[Received],
               convert: Optional[Callable[[Any], Any]] = None) -> Callable[[Any], None]:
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
        for status in msg.status:
            if status.name.startswith(f'{self.node_name}:'):
                values = {kv.key: parse_diagnostic_value(kv.value) for kv in status.values}
                values['_message'] = status.message
                with self._lock:
                    self.diagnostics.append(Received(now, values))
                    self.diagnostic_levels.append(int.from_bytes(status.level, 'little')
                                                  if isinstance(status.level, bytes)
                                                  else int(status.level))

    def latest_diagnostics(self, after_wall_s: float = 0.0) -> List[Dict[str, Any]]:
        with self._lock:
            return [r.msg for r in self.diagnostics if r.wall_s >= after_wall_s]

    def snapshot(self, bucket: List[Received]) -> List[Received]:
        with self._lock:
            return list(bucket)


@dataclass
class OutputRecord:
    """One ~/transform the node published, scored against the ground truth."""

    stamp_ns: int
    frame_id: str
    child_frame_id: str
    received_wall_s: float
    latency_s: float  # from the source cloud's stamp on the playback clock
    since_publish_s: float  # from the source cloud's publication by the player
    re_deg: float
    te_m: float
    success: bool
    stamp_is_source: bool  # the stamp is the stamp of a played source cloud
    T_target_source: List[List[float]]


@dataclass
class RegressionReport:
    """Everything a regression run measured (see the module docstring)."""

    bag: str
    source_topic: str
    target_topic: str
    gt_topic: str
    rate: float
    parameters: Dict[str, Any]
    outputs: List[OutputRecord]
    published: Dict[str, int]  # by the player, per topic
    node_received: Dict[str, int]  # per side, from diagnostics
    diagnostics: Dict[str, Any]  # the node's last diagnostics values
    node_returncode: Optional[int]
    node_alive_at_end: bool
    drained: bool  # every pair the node formed was registered or counted as dropped
    playback_wall_s: float
    play_started_wall_s: float
    source_frame: str = ''
    target_frame: str = ''
    node_log_tail: str = ''
    errors: List[str] = field(default_factory=list)

    @property
    def rr(self) -> float:
        """Share of published transforms within RE < 15 deg and TE < 0.3 m (nan if none)."""
        if not self.outputs:
            return math.nan
        return sum(o.success for o in self.outputs) / len(self.outputs)

    @property
    def drops(self) -> Dict[str, int]:
        """Where inputs went other than into a published transform (node counters plus
        messages lost between player and node)."""
        d = self.diagnostics
        drops = {key: int(d.get(key, 0)) for key in (
            'pairs_dropped_stale', 'unpaired_dropped', 'rejected_total',
            'quality_rejected_total', 'registration_errors', 'time_jumps')}
        drops['transport_lost_source'] = max(
            self.published.get(self.source_topic, 0) - self.node_received.get('source', 0), 0)
        drops['transport_lost_target'] = max(
            self.published.get(self.target_topic, 0) - self.node_received.get('target', 0), 0)
        return drops

    def latency_summary(self) -> Dict[str, float]:
        values = np.array([o.latency_s for o in self.outputs if math.isfinite(o.latency_s)])
        if not len(values):
            return {'count': 0}
        return {'count': int(len(values)), 'mean_s': float(values.mean()),
                'median_s': float(np.median(values)), 'max_s': float(values.max()),
                'min_s': float(values.min())}

    @property
    def ok(self) -> bool:
        """The node ran and exited cleanly and published at least one transform."""
        return (not self.errors and self.node_returncode == 0 and bool(self.outputs))

    def summary_lines(self) -> List[str]:
        lat = self.latency_summary()
        d = self.diagnostics
        lines = [
            f'bag {self.bag}: {self.source_topic} -> {self.target_topic}, ground truth '
            f'{self.gt_topic}, rate {self.rate:g}',
            f'published {dict(self.published)}; node received {dict(self.node_received)}',
            f'pairs formed {d.get("pairs", "?")}, registered {d.get("pairs_registered", "?")}, '
            f'accepted {d.get("pairs_accepted", "?")}, transforms received {len(self.outputs)}',
            f'RR {100.0 * self.rr:.1f} % ({sum(o.success for o in self.outputs)}/'
            f'{len(self.outputs)} within 15 deg / 0.3 m)' if self.outputs else 'RR: no output',
            'drops ' + ', '.join(f'{k} {v}' for k, v in self.drops.items()),
        ]
        if lat.get('count'):
            lines.append(f'latency from the source stamp (playback clock): median '
                         f'{lat["median_s"]:.3f} s, mean {lat["mean_s"]:.3f} s, max '
                         f'{lat["max_s"]:.3f} s over {lat["count"]} outputs')
        lines.append(f'node exit status {self.node_returncode}'
                     + ('' if self.drained else '; NOT drained (pairs still unaccounted)'))
        lines += [f'error: {e}' for e in self.errors]
        return lines

    def to_dict(self) -> Dict[str, Any]:
        data = asdict(self)
        data.update(rr=self.rr, drops=self.drops, latency=self.latency_summary(), ok=self.ok)
        return data


def _topics_from_bag(bag: Path, source_topic: Optional[str], target_topic: Optional[str],
                     gt_topic: Optional[str]):
    with contextlib.closing(open_bag(bag)) as reader:
        custom = custom_data(reader)
        source_topic = source_topic or custom.get(CUSTOM_SOURCE_TOPIC)
        target_topic = target_topic or custom.get(CUSTOM_TARGET_TOPIC)
        gt_topic = gt_topic or custom.get(CUSTOM_GT_TOPIC)
        if not (source_topic and target_topic and gt_topic):
            topics = sorted({c.topic for c in reader.connections})
            raise BagError(f'{bag}: pass source_topic, target_topic and gt_topic (the bag does '
                           f'not name them); topics: {topics}')
        truth = GroundTruth.from_bag(reader, gt_topic)
    return source_topic, target_topic, gt_topic, truth


def _accounted(values: Dict[str, Any]) -> bool:
    """Every pair the node formed has been registered or counted as dropped, none running."""
    handled = (int(values.get('pairs_registered', 0)) + int(values.get('pairs_dropped_stale', 0))
               + int(values.get('registration_errors', 0))
               + int(values.get('rejected.pair.registration_input', 0)))
    return not values.get('busy', True) and int(values.get('pairs', -1)) <= handled


def run_regression(bag: str | Path, *, source_topic: Optional[str] = None,
                   target_topic: Optional[str] = None, gt_topic: Optional[str] = None,
                   rate: float = 1.0, parameters: Optional[Dict[str, Any]] = None,
                   node_name: str = NODE_NAME, node_command: Optional[Sequence[str]] = None,
                   start_offset_s: float = 0.0, startup_timeout_s: float = 90.0,
                   drain_timeout_s: float = 60.0, collect_markers: bool = False,
                   collect_aligned: bool = False, collect_calibration: bool = False,
                   log_path: Optional[Path] = None,
                   progress: Optional[Callable[[str], None]] = None,
                   on_collector: Optional[Callable[[Collector], None]] = None
                   ) -> tuple[RegressionReport, Collector]:
    """Replay `bag` into a fresh node process and score it; returns (report, collector).

    parameters: node parameters (`-p name:=value`); unless given, reliable_input is set when
    the bag's cloud topics were recorded with reliable offers (best-effort delivery of
    MB-sized clouds drops many of them under load, which would blur the node's own
    numbers). node_command replaces the executable
    (tests run a node with a registrar double this way). The collector keeps every message
    received (markers, aligned clouds, calibration when asked for), for plots.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    from vrhcf_ros.bag_tools import BagPlayer

    say = progress or (lambda text: LOGGER.info(text))
    bag = Path(bag)
    source_topic, target_topic, gt_topic, truth = _topics_from_bag(
        bag, source_topic, target_topic, gt_topic)
    parameters = dict(parameters or {})
    process = NodeProcess(source_topic=source_topic, target_topic=target_topic,
                          parameters=parameters, node_name=node_name, command=node_command,
                          log_path=log_path)
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = Node('vrhcf_regression', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=_spin, args=(executor,), daemon=True)
    publications: Dict[tuple, tuple] = {}  # (topic, stamp_ns) -> (wall, log_ns)
    published_lock = threading.Lock()

    def on_publish(topic: str, log_ns: int, data: bytes, wall_s: float) -> None:
        if topic in (source_topic, target_topic):
            stamp_ns = header_from_cdr(data)[0]
            with published_lock:
                publications[(topic, stamp_ns)] = (wall_s, log_ns)

    player = None
    errors: List[str] = []
    drained = False
    play_started = playback_wall = 0.0
    alive_at_end = False
    try:
        collector = Collector(node, node_name, markers=collect_markers, aligned=collect_aligned,
                              calibration=collect_calibration)
        if on_collector is not None:
            on_collector(collector)
        player = BagPlayer(node, bag, rate=rate, start_offset_s=start_offset_s,
                           on_publish=on_publish,
                           topics=[t for t in (source_topic, target_topic, gt_topic)])
        if 'reliable_input' not in parameters and all(
                player.topics[t][2].reliability == ReliabilityPolicy.RELIABLE
                for t in (source_topic, target_topic)):
            # Best-effort delivery of MB-sized clouds loses many of them on a loaded host;
            # the bag's publishers offered reliable QoS, so the node may ask for it.
            parameters['reliable_input'] = True
            process.ros_args += ['-p', 'reliable_input:=true']
        spinner.start()
        started = time.monotonic()
        process.start()
        say(f'started {" ".join(process.command[-2:])} as /{node_name} (pid {process.pid})')
        ready = False
        while time.monotonic() - started < startup_timeout_s and process.alive():
            if (player.wait_for_subscribers([source_topic, target_topic], timeout_s=0.2)
                    and collector.latest_diagnostics()):
                ready = True
                break
        if not ready:
            raise RegressionError(
                f'the node did not come up within {startup_timeout_s:.0f} s (alive: '
                f'{process.alive()}); its log ends with:\n{process.log_text(2000)}')
        say(f'node ready after {time.monotonic() - started:.1f} s; playing {bag.name} at rate '
            f'{rate:g} ({player.duration_s:.1f} s)')
        play_started = time.time()
        stats = player.play()
        playback_wall = stats.wall_s
        player.wait_for_acked(5.0)
        ended = time.time()
        deadline = time.monotonic() + drain_timeout_s
        while time.monotonic() < deadline and process.alive():
            recent = collector.latest_diagnostics(after_wall_s=ended + 0.2)
            if len(recent) >= 2 and _accounted(recent[-1]) and _accounted(recent[-2]) and (
                    recent[-1].get('pairs') == recent[-2].get('pairs')):
                drained = True
                break
            time.sleep(0.1)
        time.sleep(0.3)  # the last transform is published before the counters settle
        alive_at_end = process.alive()
        if not alive_at_end:
            errors.append(f'the node exited during the run (status {process.process.poll()})')
        elif not drained:
            errors.append(f'the node did not finish its pairs within {drain_timeout_s:.0f} s '
                          'after playback')
        published = dict(stats.published)
    finally:
        returncode = process.stop()
        if player is not None:
            player.close()
        executor.shutdown(timeout_sec=1.0)
        spinner.join(2.0)
        node.destroy_node()
        context.try_shutdown()
    if returncode != 0:
        errors.append(f'the node exited with status {returncode}')

    diagnostics = collector.latest_diagnostics()
    last = dict(diagnostics[-1]) if diagnostics else {}
    with published_lock:
        source_stamps = {stamp: value for (topic, stamp), value in publications.items()
                         if topic == source_topic}
    outputs = []
    for received in collector.snapshot(collector.transforms):
        msg = received.msg
        stamp_ns = int(msg.header.stamp.sec) * _NS_PER_S + int(msg.header.stamp.nanosec)
        T = transform_to_matrix(msg)
        try:
            T_gt = truth.lookup(msg.header.frame_id, msg.child_frame_id, stamp_ns)
            re_deg = float(rotation_error_deg(T[:3, :3], T_gt[:3, :3]))
            te_m = float(translation_error_m(T[:3, 3], T_gt[:3, 3]))
            success = bool(registration_success(T, T_gt))
        except BagError as error:
            errors.append(f'output at {stamp_ns}: {error}')
            re_deg = te_m = math.inf
            success = False
        publication = source_stamps.get(stamp_ns)
        if publication is not None:
            wall_s, log_ns = publication
            since_publish = received.wall_s - wall_s
            latency = since_publish + (log_ns - stamp_ns) / _NS_PER_S / rate
        else:
            since_publish = latency = math.nan
        outputs.append(OutputRecord(
            stamp_ns=stamp_ns, frame_id=msg.header.frame_id, child_frame_id=msg.child_frame_id,
            received_wall_s=received.wall_s, latency_s=latency, since_publish_s=since_publish,
            re_deg=re_deg, te_m=te_m, success=success,
            stamp_is_source=publication is not None, T_target_source=T.tolist()))
    report = RegressionReport(
        bag=str(bag), source_topic=source_topic, target_topic=target_topic, gt_topic=gt_topic,
        rate=rate, parameters=parameters, outputs=outputs, published=published,
        node_received={'source': int(last.get('source_received', 0)),
                       'target': int(last.get('target_received', 0))},
        diagnostics=last, node_returncode=returncode, node_alive_at_end=alive_at_end,
        drained=drained, playback_wall_s=playback_wall, play_started_wall_s=play_started,
        node_log_tail=process.log_text(), errors=errors)
    process.cleanup()
    return report, collector


def _spin(executor: Any) -> None:
    try:
        executor.spin()
    except Exception:  # the context went down at the end of the run
        pass


def main(argv: Optional[List[str]] = None) -> int:
    """`python -m vrhcf_ros.regression BAG`: exit 0 when the node ran cleanly and RR reached
    --min-rr, 1 when the node failed, 3 when RR is too low, 2 on bad arguments."""
    parser = argparse.ArgumentParser(
        prog='python -m vrhcf_ros.regression',
        description='Replay a bag into register_node and score its transforms against the '
        'recorded ground truth.')
    parser.add_argument('bag')
    parser.add_argument('--source-topic', default=None)
    parser.add_argument('--target-topic', default=None)
    parser.add_argument('--gt-topic', default=None,
                        help='TransformStamped or TFMessage topic holding T_target_source')
    parser.add_argument('--rate', type=float, default=1.0)
    parser.add_argument('--preset', default='auto')
    parser.add_argument('--mode', default='continuous',
                        choices=('continuous', 'calibrate'))
    parser.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                        help='extra node parameter (repeatable)')
    parser.add_argument('--min-rr', type=float, default=0.0, help='fail below this RR (0-1)')
    parser.add_argument('--output', default=None, help='write the report as JSON here')
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format='regression: %(message)s')
    parameters: Dict[str, Any] = {'preset': args.preset, 'mode': args.mode}
    for item in args.param:
        name, sep, value = item.partition(':=')
        if not sep or not name:
            print(f'regression: error: --param {item!r}: expected NAME:=VALUE', file=sys.stderr)
            return 2
        parameters[name] = value
    try:
        report, _ = run_regression(args.bag, source_topic=args.source_topic,
                                   target_topic=args.target_topic, gt_topic=args.gt_topic,
                                   rate=args.rate, parameters=parameters)
    except (BagError, RegressionError, ValueError) as error:
        print(f'regression: error: {error}', file=sys.stderr)
        return 1
    for line in report.summary_lines():
        print(line)
    if args.output:
        Path(args.output).write_text(json.dumps(report.to_dict(), indent=1, default=str))
    if not report.ok:
        print(report.node_log_tail, file=sys.stderr)
        return 1
    return 3 if report.rr < args.min_rr else 0


if __name__ == '__main__':
    raise SystemExit(main())
