"""The node's figures: a running register_node under live input, receiving, throughput, adapters.

    .venv/bin/python benchmarks/bench_node.py run --preset fast --duration 60 [--profile]
    .venv/bin/python benchmarks/bench_node.py run --preset fast --duration 600 -p torch_threads:=2
    .venv/bin/python benchmarks/bench_node.py receive --executor single|multi [--decode]
    .venv/bin/python benchmarks/bench_node.py throughput [--duration 40] [-p name:=value ...]
    .venv/bin/python benchmarks/bench_node.py adapters [--repeats 100] [--check]

The input is the simulated rig's clouds (depth camera 15 Hz organized 640x480 with NaN and rgb,
LiDAR 10 Hz os64 with intensity and ring; `vrhcf_ros.tools.rig_clouds`), published with
best-effort QoS from a separate sensor process, as drivers do. `run` and `receive` need the ROS
environment of `make env` (AMENT_PREFIX_PATH=.venv) and isolate themselves with a random
ROS_DOMAIN_ID; the CPU load of the machine while they run is printed (`os.getloadavg`):
compare runs at similar load only. `-p name:=value` passes a parameter to the node (repeatable);
`throughput` and `run --profile` run the registrar with the configuration such a node runs
(`node_config`). Every command prints the machine line (CPU, ISA, torch, kernels chosen) after
its figures.

`run`: streams the clouds into a `register_node` subprocess and reports

- latency from the source cloud's stamp to the transform's arrival here (p50 / p95 / max);
- how promptly the node answers a service while it registers: round trips of its read-only
  ~/get_parameters, one call every 0.5 s while the clouds stream (p50 / p95 / max);
- the node's counters from /diagnostics: pairs, registered, dropped as stale (and their share of
  the pairs), quality rejects, the per-message feature cache (hit rate = pairs' clouds found
  described / all clouds the pairs needed);
- the CPU the node and the sensor process used while streaming (cores busy on average);
- the node's resident memory, sampled every 0.25 s: min / max, the fitted trend in MB per
  minute after the first 10 s, and the peak of the first and of the second half (a leak raises
  the later peaks; the RSS swings with every registration in flight); the same for the RSS less
  its file-backed pages (the shared libraries' code: ~170 MB of torch and Open3D);
- the node's start (launch to warmed up) and exit (SIGINT to exit) times.

`run --profile` then times the registrar's stages on the same clouds as the node runs them (its
configuration with the same `-p` parameters, torch on one thread) and prints the CPU budget:
one registration's CPU with each stage alone on an idle core, against the cores left after
receiving every cloud and the sensor process, bounds the registrations per second this machine
can do, and so the share of the pairs that must go stale whatever the scheduling.

`receive`: the CPU a plain rclpy subscriber spends per received cloud. This process subscribes
to both streams (best effort, the node's input QoS), with the node's heap setting
(vrhcf_ros.memory.keep_large_blocks), and spins the chosen executor in a thread. `--decode`
also decodes each cloud (msg_adapters.pointcloud2_to_xyz) in the callback, as the node did
before it decoded only the clouds it registers. Prints the messages received in the measured
window, the cores this process kept busy and the CPU milliseconds per message.

`throughput`: registrations per second this CPU sustains on the node's clouds, no ROS involved.
Each worker registers the stream's (camera, LiDAR) pairs (its 12 combinations in turn) with the
node's configuration (torch on one thread), whole registrations one after the other: describe
the camera cloud, describe the LiDAR cloud, the pair half. Three layouts, one after the other:
one worker thread (what one core does); two worker threads in one process, each with its own
registrar (what the node could do with two registrations in flight: the GIL and the process's
allocator are shared); two worker processes (what the two cores do with nothing shared). Prints
each layout's registrations per second and seconds per registration. Compare the rates against
the stream's 10 pairs per second: a node registering R pairs per second drops at least
1 - R / 10 of them as stale.

`adapters`: the PointCloud2 adapters against the foundation issue's budgets (<= 20 ms each).
Reading: a 640 x 480 organized cloud in the layout pcl_conversions gives PointXYZRGB (x, y, z
FLOAT32 at 0, 4, 8; rgb at 16; point_step 32) with the real NaN pattern of a Kinect frame (the
committed fixture frame test/fixtures/kinect_frames.npz upsampled 5 x), as an rclpy message, as
a rosbags-deserialized message (numpy data) and big-endian with row padding. Writing: 100 000
points, xyz only and with intensity + rgb. Prints the minimum and median milliseconds per call;
`--check` exits 1 when a median exceeds its budget.
"""
from __future__ import annotations

import argparse
import array
from collections.abc import Callable
import math
import multiprocessing
import os
from pathlib import Path
import random
import statistics
import subprocess
import sys
import threading
import time

import numpy as np

from vrhcf_core.kernels import machine_summary

os.environ.setdefault('ROS_DOMAIN_ID', str(random.SystemRandom().randint(101, 200)))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
ROOT = Path(__file__).resolve().parents[1]
RSS_PERIOD_S = 0.25
FASTDDS_PROFILE = ROOT / 'config' / 'fastdds_large_data.xml'
ADAPTER_BUDGET_MS = 20.0
KINECT_FIXTURE = ROOT / 'test' / 'fixtures' / 'kinect_frames.npz'  # data, not a test double


def use_fastdds_profile(path: str) -> None:
    """Fast DDS reads this XML profile ('' = its default transports): set before rclpy starts
    here, and inherited by the processes started from here."""
    for variable in ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE'):
        if path:
            os.environ[variable] = path
        else:
            os.environ.pop(variable, None)


def wait_until(predicate: Callable[[], bool], timeout_s: float) -> bool:
    """Poll ``predicate`` until it holds or ``timeout_s`` passed; its last value."""
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.02)
    return predicate()


class Probe:
    """This process's ROS side: one node spun in a thread, publishers and subscriptions that
    keep every message with its arrival time (``time.time()``)."""

    def __init__(self, name: str) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        rclpy.init()
        self.node = Node(name)
        self._executor = SingleThreadedExecutor()
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._executor.spin, daemon=True)
        self._thread.start()

    def publisher(self, msg_type, topic: str, qos):
        return self.node.create_publisher(msg_type, topic, qos)

    def collect(self, msg_type, topic: str, qos) -> list[tuple[float, object]]:
        """The (arrival, message) pairs of ``topic``, in arrival order (appended as they come)."""
        received: list[tuple[float, object]] = []
        self.node.create_subscription(msg_type, topic,
                                      lambda msg: received.append((time.time(), msg)), qos)
        return received

    def wait_for_subscribers(self, publisher, timeout_s: float = 15.0) -> bool:
        return wait_until(lambda: publisher.get_subscription_count() >= 1, timeout_s)

    def round_trips(self, service: str, stop: threading.Event, period_s: float) -> dict:
        """Seconds from call to answer of the node's read-only GetParameters ``service``, one
        call every ``period_s`` until ``stop``: how promptly the node's executor answers while
        it registers ('answered'; 'unanswered': no answer within 5 s)."""
        from rcl_interfaces.srv import GetParameters

        client = self.node.create_client(GetParameters, service)
        trips: dict = {'answered': [], 'unanswered': 0}
        if not client.wait_for_service(timeout_sec=10.0):
            return trips
        while not stop.wait(period_s):
            done = threading.Event()
            started = time.perf_counter()
            future = client.call_async(GetParameters.Request(names=['preset']))
            future.add_done_callback(lambda _, done=done: done.set())
            if done.wait(5.0):
                trips['answered'].append(time.perf_counter() - started)
            else:
                trips['unanswered'] += 1
        return trips

    def close(self) -> None:
        import rclpy

        self._executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown()
        self._thread.join(2.0)


def _qos(depth: int, *, reliable: bool, latched: bool = False):
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from vrhcf_ros.qos import qos_profile

    return qos_profile(depth, ReliabilityPolicy.RELIABLE if reliable
                       else ReliabilityPolicy.BEST_EFFORT,
                       DurabilityPolicy.TRANSIENT_LOCAL if latched
                       else DurabilityPolicy.VOLATILE)


def _ros_env() -> dict[str, str]:
    """The node subprocess's environment: this process's domain, localhost only."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
    env.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    return env


def rss_summary(samples: list[tuple[float, float]], *, settle_s: float = 10.0) -> dict:
    """min / max / trend (MB per minute, fitted after ``settle_s``) / half peaks of (s, MB)."""
    data = np.array(samples, dtype=np.float64).reshape(-1, 2)
    late = data[data[:, 0] >= settle_s]
    trend = float(60.0 * np.polyfit(late[:, 0], late[:, 1], 1)[0]) if len(late) >= 3 else np.nan
    middle = late[0, 0] + (late[-1, 0] - late[0, 0]) / 2.0 if len(late) else np.nan
    first, second = late[late[:, 0] < middle, 1], late[late[:, 0] >= middle, 1]
    return {'min': float(data[:, 1].min()), 'max': float(data[:, 1].max()),
            'trend_mb_per_min': trend,
            'peak_first_half': float(first.max()) if len(first) else np.nan,
            'peak_second_half': float(second.max()) if len(second) else np.nan}


def _median(values: list[float]) -> float:
    return float(np.median(values))


def _number(values: dict, key: str) -> float:
    try:
        return float(values.get(key, 'nan'))
    except ValueError:
        return float('nan')


def _stamp_s(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def run(args) -> int:
    """A register_node subprocess under the live streams: latency, counters, CPU, memory."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import TransformStamped
    import psutil

    from vrhcf_ros.qos import LATCHED

    use_fastdds_profile(args.fastdds_profile)
    node_params = [f'preset:={args.preset}', 'device:=cpu', *args.param]
    command = [sys.executable, '-m', 'vrhcf_ros.register_node', '--ros-args']
    for param in node_params:
        command += ['-p', param]
    launched = time.monotonic()
    node = subprocess.Popen(command, env=_ros_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(node.stdout), daemon=True).start()
    proc = psutil.Process(node.pid)
    probe = Probe('latency_probe')
    transforms = probe.collect(TransformStamped, '/vrhcf_register/transform', LATCHED)
    diags = probe.collect(DiagnosticArray, '/diagnostics', _qos(5, reliable=True))
    if not wait_until(lambda: any('warmed up' in line for line in lines), 90):
        print(''.join(lines), file=sys.stderr)
        return 1
    start_s = time.monotonic() - launched
    # The sensors publish from their own process, as drivers do: publishing 5 MB clouds here
    # would hold this process's GIL and delay the arrival times it records.
    context = multiprocessing.get_context('spawn')
    channel = context.Queue()
    sensors = context.Process(target=publish_streams, args=(args.lidar, args.duration, channel))
    sensors.start()
    if channel.get(timeout=120) != 'streaming':
        return 1
    sensor_proc = psutil.Process(sensors.pid)
    load_before = os.getloadavg()
    rss_before = proc.memory_info().rss / 2**20
    cpu_before, own_before = proc.cpu_times(), sensor_proc.cpu_times()
    start = time.monotonic()
    next_rss = start
    rss, anon = [], []  # (s, MiB): resident, and resident less file-backed pages
    stop_calls, calls = threading.Event(), {}
    caller = threading.Thread(target=lambda: calls.update(probe.round_trips(
        '/vrhcf_register/get_parameters', stop_calls, 0.5)), daemon=True)
    caller.start()
    while time.monotonic() - start < args.duration:
        memory = proc.memory_info()
        rss.append((time.monotonic() - start, memory.rss / 2**20))
        anon.append((time.monotonic() - start, (memory.rss - memory.shared) / 2**20))
        next_rss += RSS_PERIOD_S
        time.sleep(max(0.0, next_rss - time.monotonic()))
    cpu_after, own_after = proc.cpu_times(), sensor_proc.cpu_times()
    streamed_s = time.monotonic() - start
    stop_calls.set()
    caller.join(10.0)
    # The input streams as the node saw them while clouds came (its 5 s windows are empty later).
    streaming_status = diags[-1][1].status[1:] if diags else []
    sent, published_until = channel.get(timeout=60)
    sensors.join(10)
    time.sleep(8.0)  # the figure is the RSS 8 s after the input stopped
    rss_after = proc.memory_info().rss / 2**20
    load_after = os.getloadavg()
    latency = np.array([arrival - _stamp_s(m) for arrival, m in list(transforms)
                        if _stamp_s(m) < published_until])
    values = {kv.key: kv.value for kv in diags[-1][1].status[0].values}
    pairs = int(values['pairs'])
    stale = int(values['pairs_dropped_stale'])
    print(f"preset={values['preset']} params {' '.join(args.param) or '(defaults)'}; transport "
          f"{Path(args.fastdds_profile).name if args.fastdds_profile else 'Fast DDS default'}; "
          f"published "
          f"camera {sent[0]} lidar {sent[1]} in {args.duration:.0f} s; received "
          f"{values['source_received']}/{values['target_received']}; pairs {pairs} registered "
          f"{values['pairs_registered']} accepted {values['pairs_accepted']} dropped_stale "
          f"{stale} ({stale / pairs if pairs else float('nan'):.0%} of the pairs) "
          f"quality_rejects {values['quality_rejected_total']} errors "
          f"{values['registration_errors']}")
    print(f"lost in transport (published, not received): camera "
          f"{sent[0] - int(values['source_received'])}, lidar "
          f"{sent[1] - int(values['target_received'])}")
    for status in streaming_status:  # the input streams: stamp -> callback delay
        stream = {kv.key: kv.value for kv in status.values}
        if 'Largest timestamp delay in window' in stream:
            print(f"input {status.name}: stamp->callback delay latest "
                  f"{_number(stream, 'Latest timestamp delay'):.3f} s, largest in window "
                  f"{_number(stream, 'Largest timestamp delay in window'):.3f} s")
    hits, misses = _number(values, 'feature_cache_hits'), _number(values, 'feature_cache_misses')
    if hits + misses > 0:
        print(f'feature cache: {hits:.0f} hits / {hits + misses:.0f} clouds the described pairs '
              f'needed = hit rate {hits / (hits + misses):.0%}; {misses:.0f} clouds described; '
              f"holds {values.get('feature_cache_entries', '?')} clouds, "
              f"{_number(values, 'feature_cache_mb'):.1f} MB; last describe "
              f"{_number(values, 'last_describe_s'):.2f} s, last pair half "
              f"{_number(values, 'last_pair_s'):.2f} s, last wait for the worker "
              f"{_number(values, 'last_wait_s'):.2f} s")
    if len(latency):
        print(f'latency stamp->transform: n={len(latency)} p50 {np.percentile(latency, 50):.3f} '
              f's, p95 {np.percentile(latency, 95):.3f} s, min {latency.min():.3f}, max '
              f'{latency.max():.3f}; last registration {values["last_registration_s"]} s; the '
              f"node's own stamp->publish latency of its last transform "
              f"{_number(values, 'last_latency_s'):.3f} s")
    else:
        print('latency stamp->transform: no transform received')
    trips = np.array(calls.get('answered', []))
    if len(trips):
        print(f'parameter service round trips while streaming (every 0.5 s): n={len(trips)} '
              f'p50 {1000 * np.percentile(trips, 50):.1f} ms, p95 '
              f'{1000 * np.percentile(trips, 95):.1f} ms, max {1000 * trips.max():.1f} ms; '
              f"unanswered in 5 s {calls.get('unanswered', 0)}")
    summary = rss_summary(rss)
    print(f"rss MiB: before input {rss_before:.0f}, 8 s after it {rss_after:.0f}; while it "
          f"streamed: min {summary['min']:.0f}, max "
          f"{summary['max']:.0f}, trend {summary['trend_mb_per_min']:+.1f} MB/min after 10 s, "
          f"peak first half {summary['peak_first_half']:.0f}, second half "
          f"{summary['peak_second_half']:.0f} (growth "
          f"{summary['peak_second_half'] - summary['peak_first_half']:+.1f})")
    private = rss_summary(anon)
    print(f"rss less file-backed pages (shared libraries) MiB: min {private['min']:.0f}, max "
          f"{private['max']:.0f}, trend {private['trend_mb_per_min']:+.1f} MB/min")
    every_10_s = int(round(10.0 / RSS_PERIOD_S))
    print('rss trace (s: MiB):', ', '.join(f'{t:.0f}:{m:.0f}' for t, m in rss[::every_10_s]))
    node_cpu = (cpu_after.user + cpu_after.system - cpu_before.user - cpu_before.system)
    own_cpu = own_after.user + own_after.system - own_before.user - own_before.system
    print(f'CPU while streaming (cores busy on average): node {node_cpu / streamed_s:.2f}, the '
          f'sensor process {own_cpu / streamed_s:.2f}, of {os.cpu_count()}')
    print(f'load average (1, 5, 15 min) before {load_before[0]:.2f} {load_before[1]:.2f} '
          f'{load_before[2]:.2f}, after {load_after[0]:.2f} {load_after[1]:.2f} '
          f'{load_after[2]:.2f}')
    node.send_signal(2)
    stopping = time.monotonic()
    code = node.wait(10)
    print(f'start (launch to warmed up) {start_s:.1f} s; exit {code} '
          f'{time.monotonic() - stopping:.2f} s after SIGINT')
    probe.close()
    if args.profile:
        cams, lids = stream_messages(args.lidar)
        profile(args.preset, cams, lids, args.param,
                rates=(sent[0] / args.duration, sent[1] / args.duration),
                pairs_per_s=pairs / args.duration, sensor_cores=own_cpu / streamed_s,
                node_cpu_s=node_cpu / max(int(values['pairs_registered']), 1))
    return 0


def stream_messages(lidar: str) -> tuple[list, list]:
    """The simulated rig's clouds: 6 camera and 4 LiDAR PointCloud2 messages, cycled."""
    from msg_adapters import nanoseconds_to_time
    from vrhcf_core.sim import Rig, SpinningLidar, make_scene, rig_sequence
    from vrhcf_ros.tools.rig_clouds import camera_msg, lidar_msg

    rig = Rig(lidar=SpinningLidar.preset(lidar))
    frames = list(rig_sequence(make_scene(1), duration_s=1.0, rig=rig, seed=1))
    one_s = 1_000_000_000  # stamped again as they are sent
    cams = [camera_msg(f.data, 'camera_depth_optical_frame', nanoseconds_to_time(one_s))
            for f in frames if f.sensor == 'camera'][:6]
    lids = [lidar_msg(f.data, 'lidar', nanoseconds_to_time(one_s))
            for f in frames if f.sensor == 'lidar'][:4]
    return cams, lids


def publish_streams(lidar: str, duration_s: float, channel) -> None:
    """The sensor process: camera at 15 Hz and LiDAR at 10 Hz, best effort, stamped at send.

    Puts 'streaming' on ``channel`` when the node subscribes, then ((camera, lidar) sent, the
    wall time publishing ended) after ``duration_s``."""
    from sensor_msgs.msg import PointCloud2

    cams, lids = stream_messages(lidar)
    probe = Probe('sensors')
    source_pub = probe.publisher(PointCloud2, 'source/points', _qos(5, reliable=False))
    target_pub = probe.publisher(PointCloud2, 'target/points', _qos(5, reliable=False))
    probe.wait_for_subscribers(source_pub)
    probe.wait_for_subscribers(target_pub)
    time.sleep(1.0)  # the subscribers' side of the match settles: no condition to wait on here
    channel.put('streaming')
    start = time.monotonic()
    # per stream: publisher, frames, period (camera 15 Hz, LiDAR 10 Hz), next due time, sent
    streams = [[source_pub, cams, 1 / 15, start, 0], [target_pub, lids, 1 / 10, start, 0]]
    while time.monotonic() - start < duration_s:
        now = time.monotonic()
        for stream in streams:
            pub, frames, period, due, sent = stream
            if now >= due:
                msg = frames[sent % len(frames)]
                msg.header.stamp = probe.node.get_clock().now().to_msg()
                pub.publish(msg)
                stream[3:] = [due + period, sent + 1]
        time.sleep(max(0.0, min(s[3] for s in streams) - time.monotonic()))
    channel.put(((streams[0][4], streams[1][4]), time.time()))
    probe.close()


def receive(args) -> int:
    """CPU a plain rclpy subscriber spends per received cloud: executor kind, decoding or not."""
    use_fastdds_profile(args.fastdds_profile)
    import psutil
    import rclpy
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2

    from msg_adapters import pointcloud2_to_xyz
    from vrhcf_ros.memory import keep_large_blocks
    from vrhcf_ros.qos import input_qos

    keep_large_blocks(32 << 20)
    rclpy.init()
    node = Node('receive_probe')
    received = [0]

    def on_cloud(msg) -> None:
        received[0] += 1
        if args.decode:
            pointcloud2_to_xyz(msg)

    for side in ('source', 'target'):
        node.create_subscription(PointCloud2, f'{side}/points', on_cloud,
                                 input_qos(reliable=False, depth=5))
    executor = (MultiThreadedExecutor(num_threads=4) if args.executor == 'multi'
                else SingleThreadedExecutor())
    executor.add_node(node)
    threading.Thread(target=executor.spin, daemon=True).start()

    context = multiprocessing.get_context('spawn')
    channel = context.Queue()
    sensors = context.Process(target=publish_streams,
                              args=(args.lidar, args.duration + 2.0, channel))
    sensors.start()
    if channel.get(timeout=120) != 'streaming':
        return 1
    me = psutil.Process()
    time.sleep(1.0)  # settle: the first clouds' allocations are not the steady state measured
    cpu_before, count_before, started = me.cpu_times(), received[0], time.monotonic()
    time.sleep(args.duration)  # the measured window
    cpu_after, count_after, elapsed = me.cpu_times(), received[0], time.monotonic() - started
    cpu = cpu_after.user + cpu_after.system - cpu_before.user - cpu_before.system
    messages = count_after - count_before
    print(f'executor {args.executor}, decode {args.decode}: {messages} clouds in {elapsed:.0f} s, '
          f'{cpu / elapsed:.3f} cores, {1000 * cpu / max(messages, 1):.2f} ms of CPU per cloud')
    channel.get(timeout=60)
    sensors.join(10)
    print(machine_summary(), file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)  # the executor thread spins until the process ends


def _throughput_worker(params: list[str]):
    """A node-configured registrar and the stream's (camera, LiDAR) pairs as xyz arrays."""
    from msg_adapters import pointcloud2_to_xyz

    cams, lids = stream_messages('os64')
    return node_registrar('fast', params), [
        (pointcloud2_to_xyz(camera), pointcloud2_to_xyz(lidar))
        for camera, lidar in stream_pairs(cams, lids)]


def _registrations(registrar, pairs, start_at: float, duration_s: float) -> tuple[int, float]:
    """(registrations, seconds) of whole registrations from ``start_at`` for ``duration_s``."""
    import torch

    torch.set_num_threads(1)  # per thread: OpenMP's thread count belongs to the calling thread
    while time.time() < start_at:  # every worker starts at the same wall time
        time.sleep(0.005)
    count, started = 0, time.perf_counter()
    while time.perf_counter() - started < duration_s:
        source, target = pairs[count % len(pairs)]
        source_features = registrar.describe(source, side='source')
        target_features = registrar.describe(target, side='target')  # its KD-tree included
        registrar.register_features(source_features, target_features)
        count += 1
    return count, time.perf_counter() - started


def _throughput_process(params: list[str], start_at: float, duration_s: float, results) -> None:
    registrar, pairs = _throughput_worker(params)
    results.put(_registrations(registrar, pairs, start_at, duration_s))


def _report_rate(name: str, runs: list[tuple[int, float]]) -> None:
    rates = [count / seconds for count, seconds in runs]
    each = sum(seconds for _, seconds in runs) / max(sum(count for count, _ in runs), 1)
    print(f'{name:28s} {sum(rates):5.2f} registrations/s ({" + ".join(f"{r:.2f}" for r in rates)}'
          f'), {each:.3f} s per registration in each worker', flush=True)


def throughput(args) -> int:
    """Registrations per second on the node's clouds: one thread, two, two processes."""
    setup_s = 20.0  # time for the workers to build their registrars before they start together
    workers = [_throughput_worker(args.param) for _ in range(2)]
    _report_rate('one thread', [_registrations(*workers[0], time.time(), args.duration)])

    results: list = [None, None]
    start_at = time.time() + 1.0

    def thread(index: int) -> None:
        results[index] = _registrations(*workers[index], start_at, args.duration)

    threads = [threading.Thread(target=thread, args=(index,)) for index in range(2)]
    for worker in threads:
        worker.start()
    for worker in threads:
        worker.join()
    _report_rate('two threads, one process', results)
    workers.clear()  # their memory back before the processes start

    context = multiprocessing.get_context('spawn')
    queue = context.Queue()
    start_at = time.time() + setup_s
    processes = [context.Process(target=_throughput_process,
                                 args=(args.param, start_at, args.duration, queue))
                 for _ in range(2)]
    for process in processes:
        process.start()
    runs = [queue.get(timeout=setup_s + args.duration + 120.0) for _ in processes]
    for process in processes:
        process.join(10.0)
    _report_rate('two processes', runs)
    return 0


def kinect_like_cloud(*, big_endian: bool = False, row_padding: int = 0):
    """A 480 x 640 PointXYZRGB-layout rclpy PointCloud2 with a real Kinect NaN pattern."""
    from sensor_msgs.msg import PointCloud2, PointField

    with np.load(KINECT_FIXTURE) as archive:
        key = next(k for k in archive.files if k.endswith('_xyz'))
        xyz = archive[key].repeat(5, axis=0).repeat(5, axis=1)  # (480, 640, 3)
        color = archive[key.replace('_xyz', '_color')].repeat(5, axis=0).repeat(5, axis=1)
    height, width, _ = xyz.shape
    order = '>' if big_endian else '<'
    record = np.zeros((height, width), dtype=np.dtype({
        'names': ['x', 'y', 'z', 'rgb'], 'formats': [order + 'f4'] * 3 + [order + 'u4'],
        'offsets': [0, 4, 8, 16], 'itemsize': 32}))
    record['x'], record['y'], record['z'] = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    record['rgb'] = color
    rows = np.zeros((height, width * 32 + row_padding), dtype=np.uint8)
    rows[:, :width * 32] = record.view(np.uint8).reshape(height, -1)
    msg = PointCloud2(height=height, width=width, point_step=32, row_step=rows.shape[1],
                      is_bigendian=big_endian, is_dense=False)
    msg.fields = [PointField(name=n, offset=o, datatype=d, count=1)
                  for n, o, d in (('x', 0, 7), ('y', 4, 7), ('z', 8, 7), ('rgb', 16, 7))]
    data = array.array('B')
    data.frombytes(rows.tobytes())
    msg.data = data
    return msg


def as_rosbags(msg):
    """The same message serialized by rclpy and deserialized by rosbags (numpy uint8 data)."""
    from rclpy.serialization import serialize_message
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    return store.deserialize_cdr(serialize_message(msg), 'sensor_msgs/msg/PointCloud2')


def time_ms(func: Callable[[], object], repeats: int) -> tuple[float, float]:
    func()  # warm-up
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        func()
        samples.append((time.perf_counter() - start) * 1e3)
    return min(samples), statistics.median(samples)


def adapters(args) -> int:
    """The PointCloud2 adapters per call against a 20 ms budget."""
    from msg_adapters import pointcloud2_to_array, pointcloud2_to_xyz, xyz_to_pointcloud2

    cloud = kinect_like_cloud()
    cloud_bag = as_rosbags(cloud)
    cloud_be = kinect_like_cloud(big_endian=True, row_padding=64)
    rng = np.random.default_rng(0)
    points = rng.normal(size=(100_000, 3))  # float64, converted on write
    intensity = rng.random(100_000).astype(np.float32)
    rgb = rng.integers(0, 2**24, 100_000, dtype=np.uint32)
    finite = len(pointcloud2_to_xyz(cloud))

    cases = [
        (f'read xyz 640x480 rclpy ({finite} finite)', lambda: pointcloud2_to_xyz(cloud)),
        ('read xyz 640x480 rosbags', lambda: pointcloud2_to_xyz(cloud_bag)),
        ('read xyz 640x480 big-endian, row padding', lambda: pointcloud2_to_xyz(cloud_be)),
        ('read all fields 640x480 (structured)', lambda: pointcloud2_to_array(cloud)),
        ('write 100k xyz', lambda: xyz_to_pointcloud2(points, 'map', 1.0)),
        ('write 100k xyz + intensity + rgb', lambda: xyz_to_pointcloud2(
            points, 'map', 1.0, {'intensity': intensity, 'rgb': rgb})),
    ]
    over = False
    print(f'{"case":48s} {"min ms":>8s} {"median ms":>10s}  budget {ADAPTER_BUDGET_MS:.0f} ms')
    for name, func in cases:
        best, median = time_ms(func, args.repeats)
        verdict = 'ok' if median <= ADAPTER_BUDGET_MS else 'OVER'
        over |= median > ADAPTER_BUDGET_MS
        print(f'{name:48s} {best:8.2f} {median:10.2f}  {verdict}')
    return 1 if over and args.check else 0


def node_config(preset: str, params: list[str]):
    """The RegistrationConfig a register_node with these ``-p name:=value`` parameters runs
    (vrhcf_ros.params: the node's keypoint budget, network batch, preprocessing), not the bare
    preset's."""
    import yaml

    from vrhcf_ros import params as node_params

    _, base = node_params.base_config(preset)
    specs = [*node_params.GENERAL_SPECS,
             *node_params.preprocess_specs('source', base.source_preprocess),
             *node_params.preprocess_specs('target', base.target_preprocess)]
    values = {spec.name: spec.default for spec in specs}
    for param in params:
        name, _, text = param.partition(':=')
        if name in values:
            values[name] = yaml.safe_load(text)  # as rclpy reads a -p value
    return node_params.registration_config(values, base)


def node_registrar(preset: str, params: list[str]):
    """A warmed-up `vrhcf_core.Registrar` as a node with these ``-p`` parameters runs it (its
    configuration, torch on one thread in the calling thread)."""
    import torch

    from vrhcf_core import Registrar
    from vrhcf_core.registrar import default_preset

    torch.set_num_threads(1)
    registrar = Registrar(node_config(default_preset() if preset == 'auto' else preset, params),
                          device='cpu')
    registrar.warmup()
    return registrar


def stream_pairs(cams: list, lids: list) -> list[tuple]:
    """Every (camera, LiDAR) message combination the cycled streams make, once each."""
    return [(cams[index % len(cams)], lids[index % len(lids)])
            for index in range(math.lcm(len(cams), len(lids)))]


def profile(preset: str, cams: list, lids: list, params: list[str], *,
            rates: tuple[float, float], pairs_per_s: float, sensor_cores: float,
            node_cpu_s: float) -> None:
    """Median seconds per stage of describing the camera and LiDAR clouds of the stream and of
    the pair half, over every (camera, LiDAR) combination the stream cycles through (ICP's
    iterations, and so its time, vary from pair to pair), as the node runs them (its
    configuration, torch on one thread), and the CPU budget they make: one registration's CPU,
    each stage alone on an idle core, against the cores left after receiving the clouds and the
    sensor process, gives the most registrations per second this machine can do and so the least
    share of the pairs that must go stale."""
    import rclpy.serialization
    from sensor_msgs.msg import PointCloud2

    from msg_adapters import pointcloud2_to_xyz

    registrar = node_registrar(preset, params)
    runs = []
    for camera, lidar in stream_pairs(cams, lids):
        deserialize_s = []  # camera, LiDAR: what rclpy does with every cloud it takes
        for msg in (camera, lidar):
            wire = rclpy.serialization.serialize_message(msg)
            started = time.perf_counter()
            rclpy.serialization.deserialize_message(wire, PointCloud2)
            deserialize_s.append(time.perf_counter() - started)
        started = time.perf_counter()
        source, target = pointcloud2_to_xyz(camera), pointcloud2_to_xyz(lidar)
        decode_s = time.perf_counter() - started
        started = time.perf_counter()
        source_features = registrar.describe(source, side='source')
        source_s = time.perf_counter() - started
        started = time.perf_counter()
        target_features = registrar.describe(target, side='target')  # its KD-tree included
        target_s = time.perf_counter() - started
        started = time.perf_counter()
        result = registrar.register_features(source_features, target_features)
        runs.append((source_s, target_s, time.perf_counter() - started, source_features.timings,
                     target_features.timings, result.timings, decode_s, deserialize_s))
    keypoints = registrar.config.keypoints.num_keypoints
    print(f'profile ({registrar.config.name} as the node runs it: max_keypoints {keypoints}, '
          f'batch {registrar.config.descriptor.batch_size}; median over the {len(runs)} '
          f'(camera, LiDAR) pairs of the stream): last camera '
          f'{len(source)} points -> {len(source_features.points)} after preprocessing, '
          f'{len(source_features.keypoints)} keypoints; LiDAR {len(target)} -> '
          f'{len(target_features.points)}, {len(target_features.keypoints)} keypoints')
    for name, index in (('describe camera', 0), ('describe LiDAR', 1)):
        stages = ', '.join(f'{key} {_median([run[3 + index][key] for run in runs]):.3f}'
                           for key in runs[0][3 + index])
        print(f'  {name}: {_median([run[index] for run in runs]):.3f} s ({stages})')
    pair_keys = ('matching', 'filtering', 'pose', 'refine', 'scoring')
    stages = ', '.join(f'{key} {_median([run[5].get(key, 0.0) for run in runs]):.3f}'
                       for key in pair_keys)
    print(f'  pair half: {_median([run[2] for run in runs]):.3f} s ({stages})')
    decode = _median([run[6] for run in runs])
    deserialize = [_median([run[7][side] for run in runs]) for side in range(2)]
    per_registration = decode + sum(_median([run[i] for run in runs]) for i in range(3))
    # every cloud of both streams is received, registered or not
    receive_cores = deserialize[0] * rates[0] + deserialize[1] * rates[1]
    left = os.cpu_count() - receive_cores - sensor_cores
    most = left / per_registration
    print(f'  CPU budget: one registration {per_registration:.3f} CPU-s with every stage alone '
          f'on an idle core (decoding both clouds {decode:.3f}, the two descriptions, the pair '
          f'half); receiving every cloud costs at least {receive_cores:.2f} cores (rclpy '
          f'deserializing a camera cloud {deserialize[0]:.4f} s, a LiDAR cloud '
          f'{deserialize[1]:.4f} s; DDS transport not counted) and the sensor process took '
          f'{sensor_cores:.2f}: the {left:.2f} cores left of {os.cpu_count()} allow at most '
          f'{most:.1f} registrations/s with perfect '
          f'parallelism, so at least {max(0.0, 1.0 - most / pairs_per_s):.0%} of the '
          f'{pairs_per_s:.1f} pairs/s must go stale. The running node spent {node_cpu_s:.3f} '
          f'CPU-s per registration, receiving included')


def parser() -> argparse.ArgumentParser:
    main_parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = main_parser.add_subparsers(dest='command', required=True, metavar='COMMAND')
    streams = argparse.ArgumentParser(add_help=False)  # the sensor process's options
    streams.add_argument('--lidar', default='os64')
    streams.add_argument('--fastdds-profile', default=str(FASTDDS_PROFILE),
                         help="Fast DDS XML profile for the node and the sensor process (default"
                              ' config/fastdds_large_data.xml: clouds over shared memory); '
                              "'' = Fast DDS's default transports")
    node = argparse.ArgumentParser(add_help=False)
    node.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                      help='node parameter (repeatable)')

    p = sub.add_parser('run', parents=[streams, node],
                       help='a register_node under live camera and LiDAR streams')
    p.add_argument('--preset', default='auto')
    p.add_argument('--duration', type=float, default=60.0)
    p.add_argument('--profile', action='store_true',
                   help="after the run, time the registrar's stages on these clouds as the "
                        'node runs them (its configuration with these -p parameters, torch on '
                        'one thread, in this process) and print the CPU budget they make')

    p = sub.add_parser('receive', parents=[streams],
                       help='CPU per received cloud in a plain rclpy subscriber')
    p.add_argument('--executor', choices=('single', 'multi'), default='single',
                   help='SingleThreadedExecutor, or MultiThreadedExecutor(4) as the node')
    p.add_argument('--decode', action='store_true', help='decode every cloud on arrival')
    p.add_argument('--duration', type=float, default=20.0)

    p = sub.add_parser('throughput', parents=[node],
                       help="registrations/s on the node's clouds: one thread, two, two "
                            'processes')
    p.add_argument('--duration', type=float, default=40.0, help='seconds per layout')

    p = sub.add_parser('adapters', help='the PointCloud2 adapters against a 20 ms budget')
    p.add_argument('--repeats', type=int, default=30)
    p.add_argument('--check', action='store_true', help='exit 1 if a median is over budget')
    return main_parser


COMMANDS = {'run': run, 'receive': receive, 'throughput': throughput, 'adapters': adapters}


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    return COMMANDS[args.command](args)


if __name__ == '__main__':
    status = main()
    # every figure above is this machine's: name it (CPU, ISA, torch, kernels chosen)
    print(machine_summary(), file=sys.stderr)
    sys.exit(status)
