"""`run_regression`: replay a bag into a real `register_node` process and score its output.

The steps, each in its own piece: read the topics and the ground truth from the bag; start
the node as a subprocess (`NodeProcess`: the same executable a robot runs, its inputs
remapped to the bag's topics); subscribe to what it publishes (`Collector`); once it is
subscribed and its warm-up is done, replay the bag with `BagPlayer`, logging when each cloud
went out; wait until every pair the node formed is
registered or counted as dropped; stop the node with SIGINT; score the received transforms
against the ground truth recorded in the bag (`scorer`: the TransformStamped or /tf_static
chain at the output's stamp).

`python -m vrhcf_ros.tools.regression BAG` runs it from the command line (see `main`).
"""
from __future__ import annotations

import argparse
from collections.abc import Callable, Collection, Sequence
import contextlib
from dataclasses import dataclass, field
import json
import logging
from pathlib import Path
import sys
import threading
import time
from typing import Any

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
from vrhcf_ros.tools.bag_player import BagPlayer
from vrhcf_ros.tools.regression.collector import OPTIONAL_STREAMS, Collector
from vrhcf_ros.tools.regression.node_process import NODE_NAME, NodeProcess
from vrhcf_ros.tools.regression.scorer import (
    RegressionReport,
    SourcePublication,
    drained,
    node_received,
    score_outputs,
)

LOGGER = logging.getLogger('vrhcf_ros.tools.regression')


class RegressionError(RuntimeError):
    """The regression could not run (node did not start, bag unusable); the message says why."""


@dataclass(frozen=True)
class BagTopics:
    """The source, target and ground-truth topics of a run; '' takes the bag's own."""

    source: str = ''
    target: str = ''
    gt: str = ''


def resolve_topics(bag: Path, topics: BagTopics | None) -> tuple[BagTopics, GroundTruth]:
    """The topics (given ones, the rest from the bag's custom data) and the ground truth."""
    topics = topics or BagTopics()
    with contextlib.closing(open_bag(bag)) as reader:
        custom = custom_data(reader)
        resolved = BagTopics(source=topics.source or custom.get(CUSTOM_SOURCE_TOPIC, ''),
                             target=topics.target or custom.get(CUSTOM_TARGET_TOPIC, ''),
                             gt=topics.gt or custom.get(CUSTOM_GT_TOPIC, ''))
        if not (resolved.source and resolved.target and resolved.gt):
            names = sorted({c.topic for c in reader.connections})
            raise BagError(f'{bag}: pass the source, target and ground-truth topics (the bag '
                           f'does not name them); topics: {names}')
        truth = GroundTruth.from_bag(reader, resolved.gt)
    return resolved, truth


class PublicationLog:
    """The player's on_publish hook: when each cloud of `topics` went out, by header stamp."""

    def __init__(self, topics: Collection[str]) -> None:
        self._topics = set(topics)
        self._lock = threading.Lock()
        self._published: dict[tuple[str, int], SourcePublication] = {}

    def __call__(self, topic: str, log_ns: int, data: bytes, wall_s: float) -> None:
        if topic in self._topics:
            stamp_ns = header_from_cdr(data)[0]
            with self._lock:
                self._published[(topic, stamp_ns)] = SourcePublication(wall_s, log_ns)

    def of_topic(self, topic: str) -> dict[int, SourcePublication]:
        """{stamp (ns): publication} of one topic (the last publication of each stamp)."""
        with self._lock:
            return {stamp: value for (name, stamp), value in self._published.items()
                    if name == topic}


class _RosSide:
    """The harness's own rclpy node in a private context, spun by a thread once started."""

    def __init__(self, name: str) -> None:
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
        self._spinner = threading.Thread(target=self._spin, daemon=True)

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # the context went down at the end of the run
            pass

    def start(self) -> None:
        self._spinner.start()

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        if self._spinner.is_alive():
            self._spinner.join(2.0)
        self.node.destroy_node()
        self.context.try_shutdown()


@dataclass
class _Live:
    """What the live phase (node running, bag playing) measured."""

    published: dict[str, int] = field(default_factory=dict)
    drained: bool = False
    alive_at_end: bool = False
    playback_wall_s: float = 0.0
    play_started_wall_s: float = 0.0
    errors: list[str] = field(default_factory=list)


def _wait_until_ready(process: NodeProcess, player: BagPlayer, collector: Collector,
                      topics: BagTopics, timeout_s: float) -> None:
    """Until the node subscribes to both inputs and reports diagnostics saying it is idle (its
    warm-up registration done, so the first pairs of the bag are not dropped while it runs);
    RegressionError when it does not within `timeout_s` or dies."""
    started = time.monotonic()
    while time.monotonic() - started < timeout_s and process.alive():
        if player.wait_for_subscribers([topics.source, topics.target], timeout_s=0.2):
            reports = collector.latest_diagnostics()
            if reports and not reports[-1].get('busy', False):
                return
    raise RegressionError(
        f'the node did not come up (subscribed, warmed up) within {timeout_s:.0f} s (alive: '
        f'{process.alive()}); its log ends with:\n{process.log_text(2000)}')


def _wait_until_drained(process: NodeProcess, collector: Collector, ended_wall_s: float,
                        timeout_s: float) -> bool:
    """Until diagnostics taken after playback show every pair accounted for; False on
    timeout or when the node died."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and process.alive():
        if drained(collector.latest_diagnostics(after_wall_s=ended_wall_s + 0.2)):
            return True
        time.sleep(0.1)
    return False


def _replay(process: NodeProcess, player: BagPlayer, collector: Collector, topics: BagTopics,
            *, startup_timeout_s: float, drain_timeout_s: float,
            say: Callable[[str], None]) -> _Live:
    """Start the node, play the bag into it, wait until it is done; the node keeps running."""
    live = _Live()
    started = time.monotonic()
    process.start()
    say(f'started {" ".join(process.command[-2:])} as /{process.node_name} (pid {process.pid})')
    _wait_until_ready(process, player, collector, topics, startup_timeout_s)
    say(f'node ready after {time.monotonic() - started:.1f} s; playing {player.bag.name} at '
        f'rate {player.rate:g} ({player.duration_s:.1f} s)')
    live.play_started_wall_s = time.time()
    stats = player.play()
    live.playback_wall_s = stats.wall_s
    player.wait_for_acked(5.0)
    live.drained = _wait_until_drained(process, collector, time.time(), drain_timeout_s)
    time.sleep(0.3)  # the last transform is published before the counters settle
    live.alive_at_end = process.alive()
    if not live.alive_at_end:
        live.errors.append(f'the node exited during the run (status {process.process.poll()})')
    elif not live.drained:
        live.errors.append(f'the node did not finish its pairs within {drain_timeout_s:.0f} s '
                           'after playback')
    live.published = dict(stats.published)
    return live


def _reliable_input_offered(player: BagPlayer, topics: BagTopics) -> bool:
    from rclpy.qos import ReliabilityPolicy

    return all(player.topics[t][2].reliability == ReliabilityPolicy.RELIABLE
               for t in (topics.source, topics.target))


def run_regression(bag: str | Path, *, rate: float = 1.0,
                   parameters: dict[str, Any] | None = None,
                   node_command: Sequence[str] | None = None, topics: BagTopics | None = None,
                   collect: Collection[str] = (), start_offset_s: float = 0.0,
                   startup_timeout_s: float = 90.0, drain_timeout_s: float = 60.0,
                   log_path: Path | None = None, progress: Callable[[str], None] | None = None
                   ) -> tuple[RegressionReport, Collector]:
    """Replay `bag` into a fresh node process and score it; returns (report, collector).

    parameters: node parameters (`-p name:=value`); unless given, reliable_input is set when
    the bag's cloud topics were recorded with reliable offers (best-effort delivery of
    MB-sized clouds drops many of them under load, which would blur the node's own numbers).
    node_command replaces the executable (tests run a node with a registrar double this way).
    topics: override the bag's own source / target / ground-truth topics. collect: optional
    streams the collector also keeps ('markers', 'aligned', 'calibration'), for plots.
    """
    unknown = set(collect) - set(OPTIONAL_STREAMS)
    if unknown:
        raise ValueError(f'collect: unknown streams {sorted(unknown)}; expected some of '
                         f'{OPTIONAL_STREAMS}')
    say = progress or LOGGER.info
    bag = Path(bag)
    topics, truth = resolve_topics(bag, topics)
    parameters = dict(parameters or {})
    publications = PublicationLog((topics.source, topics.target))
    ros = _RosSide('vrhcf_regression')
    player = process = None
    try:
        collector = Collector(ros.node, NODE_NAME, **{name: True for name in collect})
        player = BagPlayer(ros.node, bag, rate=rate, start_offset_s=start_offset_s,
                           on_publish=publications,
                           topics=[topics.source, topics.target, topics.gt])
        if 'reliable_input' not in parameters and _reliable_input_offered(player, topics):
            # Best-effort delivery of MB-sized clouds loses many of them on a loaded host;
            # the bag's publishers offered reliable QoS, so the node may ask for it.
            parameters['reliable_input'] = True
        process = NodeProcess(source_topic=topics.source, target_topic=topics.target,
                              parameters=parameters, command=node_command, log_path=log_path)
        ros.start()
        live = _replay(process, player, collector, topics, startup_timeout_s=startup_timeout_s,
                       drain_timeout_s=drain_timeout_s, say=say)
    finally:
        returncode = process.stop() if process is not None else None
        if player is not None:
            player.close()
        ros.close()
    errors = live.errors
    if returncode != 0:
        errors.append(f'the node exited with status {returncode}')
    diagnostics = collector.latest_diagnostics()
    last = dict(diagnostics[-1]) if diagnostics else {}
    outputs, scoring_errors = score_outputs(collector.received_transforms(), truth,
                                            publications.of_topic(topics.source), rate=rate)
    report = RegressionReport(
        bag=str(bag), source_topic=topics.source, target_topic=topics.target,
        gt_topic=topics.gt, rate=rate, parameters=parameters, outputs=outputs,
        published=live.published, node_received=node_received(last), diagnostics=last,
        node_returncode=returncode, node_alive_at_end=live.alive_at_end,
        drained=live.drained, playback_wall_s=live.playback_wall_s,
        play_started_wall_s=live.play_started_wall_s, node_log_tail=process.log_text(),
        errors=errors + scoring_errors)
    process.cleanup()
    return report, collector


def main(argv: list[str] | None = None) -> int:
    """`python -m vrhcf_ros.tools.regression BAG`: exit 0 when the node ran cleanly and RR
    reached --min-rr, 1 when the node failed, 3 when RR is too low, 2 on bad arguments."""
    parser = argparse.ArgumentParser(
        prog='python -m vrhcf_ros.tools.regression',
        description='Replay a bag into register_node and score its transforms against the '
        'recorded ground truth.')
    parser.add_argument('bag')
    parser.add_argument('--source-topic', default='')
    parser.add_argument('--target-topic', default='')
    parser.add_argument('--gt-topic', default='',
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
    parameters: dict[str, Any] = {'preset': args.preset, 'mode': args.mode}
    for item in args.param:
        name, sep, value = item.partition(':=')
        if not sep or not name:
            print(f'regression: error: --param {item!r}: expected NAME:=VALUE', file=sys.stderr)
            return 2
        parameters[name] = value
    topics = BagTopics(source=args.source_topic, target=args.target_topic, gt=args.gt_topic)
    try:
        report, _ = run_regression(args.bag, topics=topics, rate=args.rate,
                                   parameters=parameters)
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
