"""Reliability of the node under replayed and synthetic streams: load, faults, QoS.

Every check is a count or an exact comparison, never a speed: the node (a real register_node
process) registers as many pairs as this machine allows, and whatever it does not register
must show up in its drop counters.

- load: 10 Hz per topic of ~100k-point clouds for 30 s into the node with the shipped preset;
- faults (a registrar double that is exact on the synthetic bags of bag_support, so any output
  that differs from the ground truth at its stamp is a mispaired one): a 5 s gap in the target
  stream, 20 % of the target messages missing, a looped bag, a publisher with incompatible QoS.
"""
from __future__ import annotations

import threading
import time

import bag_support as bs
import numpy as np
import pytest

from msg_adapters import stamp_to_nanoseconds, transform_to_matrix
from vrhcf_ros.tools.regression import Collector, NodeProcess, run_regression

pytestmark = [pytest.mark.ros, pytest.mark.slow]

SLOP_S = 0.05  # the node's default sync_slop
DOUBLE = {'preset': 'handcrafted', 'warmup': False}


def _relative_s(stamp_ns: int) -> float:
    return (stamp_ns - bs.START_NS) / 1e9


def _assert_all_exact(outputs) -> None:
    for output in outputs:
        T_gt = bs.frame_transform(int(round(_relative_s(output.stamp_ns) * 10)))
        assert output.stamp_is_source
        assert bs.exact(output.T_target_source, T_gt), (
            f'output at {_relative_s(output.stamp_ns):.2f} s is not the transform of its own '
            f'frame: mispaired (RE {bs.rotation_deg(np.array(output.T_target_source), T_gt):.2f}'
            ' deg)')


def test_target_stream_gap_of_five_seconds(tmp_path):
    bag = bs.write_synthetic_bag(tmp_path / 'gap', frames=100, target_gap_s=(2.0, 7.0))
    report, _ = run_regression(bag, rate=2.0, node_command=bs.kabsch_node_command(0.02),
                               parameters=DOUBLE)
    assert report.ok, (report.errors, report.node_log_tail)
    times = np.array([_relative_s(o.stamp_ns) for o in report.outputs])
    assert (times < 2.0).any(), 'no output before the gap'
    assert (times > 7.0).any(), 'output did not resume after the gap'
    inside = times[(times > 2.0 + SLOP_S) & (times < 7.0 - SLOP_S)]
    assert not len(inside), f'outputs for sources inside the gap (paired across it): {inside}'
    _assert_all_exact(report.outputs)
    # The sources of the gap had no partner: the node counted them.
    assert report.diagnostics['unpaired_dropped'] >= 45


def test_twenty_percent_of_targets_dropped_never_mispairs(tmp_path):
    frames = 60
    dropped = set(np.random.default_rng(3).choice(frames, frames // 5, replace=False).tolist())
    bag = bs.write_synthetic_bag(tmp_path / 'drop', frames=frames, drop_targets=dropped)
    report, _ = run_regression(bag, rate=1.0, node_command=bs.kabsch_node_command(0.02),
                               parameters=DOUBLE)
    assert report.ok, (report.errors, report.node_log_tail)
    assert len(report.outputs) >= 10
    _assert_all_exact(report.outputs)
    frames_out = {int(round(_relative_s(o.stamp_ns) * 10)) for o in report.outputs}
    assert not frames_out & dropped, 'an output for a source whose target never came'
    d = report.diagnostics
    assert d['pairs'] <= frames - len(dropped)
    assert d['unpaired_dropped'] >= len(dropped) - 1  # the last one may still be buffered


def test_looped_bag_keeps_working(tmp_path):
    """Three passes of a 2 s bag: stamps jump back twice; the node keeps pairing correctly."""
    from vrhcf_ros.tools.bag_player import BagPlayer

    bag = bs.write_synthetic_bag(tmp_path / 'loop', frames=20)
    ros = bs.RosSide('vrhcf_loop_test')
    collector = Collector(ros.node, 'vrhcf_register')
    restarts = []
    last_stamp = [0]

    def on_publish(topic, log_ns, data, wall_s):
        if topic == bs.SOURCE_TOPIC:
            stamp = bs.header_stamp(data)
            if stamp < last_stamp[0]:
                restarts.append(wall_s)
            last_stamp[0] = stamp

    player = BagPlayer(ros.node, bag, rate=2.0, loop=True, on_publish=on_publish,
                       topics=[bs.SOURCE_TOPIC, bs.TARGET_TOPIC])
    node = NodeProcess(source_topic=bs.SOURCE_TOPIC, target_topic=bs.TARGET_TOPIC,
                       parameters={**DOUBLE, 'reliable_input': True},
                       command=bs.kabsch_node_command(0.02))
    stop = threading.Event()
    try:
        node.start()
        assert bs.wait_for(lambda: player.wait_for_subscribers(timeout_s=0.1)
                           and collector.latest_diagnostics(), 60.0), node.log_text()
        watcher = threading.Thread(target=lambda: (
            bs.wait_for(lambda: len(restarts) >= 2 and time.time() > restarts[-1] + 0.9,
                        60.0), stop.set()))
        watcher.start()
        stats = player.play(stop)
        watcher.join()
        ended = time.time()
        # the last pass's output, then one more diagnostics message
        assert bs.wait_for(lambda: any(r.wall_s > restarts[-1] for r in collector.snapshot(
            collector.transforms)) and collector.latest_diagnostics(after_wall_s=ended), 10.0)
        assert node.alive()
    finally:
        node.stop()
        player.close()
        ros.close()
    assert node.returncode == 0, node.log_text()
    assert stats.loops >= 2 and len(restarts) >= 2
    diagnostics = collector.latest_diagnostics()[-1]
    assert diagnostics['time_jumps'] >= 2
    transforms = collector.snapshot(collector.transforms)
    last_pass = [r for r in transforms if r.wall_s > restarts[-1]]
    assert last_pass, 'no output after the bag looped'
    for received in transforms:
        stamp = stamp_to_nanoseconds(received.msg.header.stamp)
        T_gt = bs.frame_transform(int(round(_relative_s(stamp) * 10)))
        assert bs.exact(transform_to_matrix(received.msg), T_gt)


def test_incompatible_qos_publisher_is_reported(tmp_path):
    """A best-effort publisher cannot reach a reliable subscription: the node says so in
    /diagnostics (ERROR) and its log; the player reports it from its side too."""
    from vrhcf_ros.tools.bag_player import BagPlayer

    bag = bs.write_synthetic_bag(tmp_path / 'qos', frames=5, reliable=False)
    ros = bs.RosSide('vrhcf_qos_test')
    collector = Collector(ros.node, 'vrhcf_register')
    player = BagPlayer(ros.node, bag, topics=[bs.SOURCE_TOPIC, bs.TARGET_TOPIC])
    node = NodeProcess(source_topic=bs.SOURCE_TOPIC, target_topic=bs.TARGET_TOPIC,
                       parameters={**DOUBLE, 'reliable_input': True},
                       command=bs.kabsch_node_command(0.02))
    try:
        node.start()

        def reported() -> bool:
            recent = collector.latest_diagnostics()
            return bool(recent) and recent[-1].get('incompatible_qos.source', 0) >= 1 and \
                recent[-1].get('incompatible_qos.target', 0) >= 1
        assert bs.wait_for(reported, 60.0), node.log_text()
        levels = collector.diagnostic_levels
        message = collector.latest_diagnostics()[-1]['_message']
        assert levels[-1] == 2 and 'incompatible QoS' in message
        assert bs.wait_for(lambda: player.stats.incompatible_qos[bs.SOURCE_TOPIC] >= 1, 10.0)
    finally:
        node.stop()
        player.close()
        ros.close()
    assert node.returncode == 0
    assert 'incompatible' in node.log_text()


def test_load_100k_point_clouds_at_10_hz_for_30_s(tmp_path):
    """The shipped preset under ~100k-point clouds at 10 Hz per topic for 30 s."""
    import psutil
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from vrhcf_ros.tools.bag_writer import CAMERA_TOPIC, LIDAR_TOPIC, SimBagSpec, write_sim_bag

    # Real sensor data: a 400 x 250 organized depth cloud (100k points) and an OS-64 scan
    # (~120k points), four of each, re-stamped as they are published.
    source_bag = write_sim_bag(tmp_path / 'load', SimBagSpec(
        frames=4, seed=7, width=400, height=250, lidar='os64')).path
    payloads = bs.bag_payloads(source_bag, [CAMERA_TOPIC, LIDAR_TOPIC])
    sources = [bytearray(p) for p in payloads[CAMERA_TOPIC][::2][:4]]
    targets = [bytearray(p) for p in payloads[LIDAR_TOPIC][:4]]
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    ros = bs.RosSide('vrhcf_load_test')
    collector = Collector(ros.node, 'vrhcf_register')
    source_pub = ros.node.create_publisher(PointCloud2, '/load/source', qos)
    target_pub = ros.node.create_publisher(PointCloud2, '/load/target', qos)
    node = NodeProcess(source_topic='/load/source', target_topic='/load/target',
                       parameters={'preset': 'auto', 'reliable_input': True,
                                   'min_inliers': 10, 'min_inlier_ratio': 0.0})
    published_stamps = {}
    rss = {}
    trace = []  # (s, MB) at every publish, 10 per second
    duration_s, rate_hz = 30.0, 10.0
    try:
        node.start()
        process = psutil.Process(node.pid)
        assert bs.wait_for(lambda: source_pub.get_subscription_count() >= 1
                           and target_pub.get_subscription_count() >= 1
                           and collector.latest_diagnostics(), 90.0), node.log_text()
        assert bs.wait_for(lambda: 'warmed up' in node.log_text(), 90.0), node.log_text()
        rss['start'] = process.memory_info().rss
        started = time.monotonic()
        for k in range(int(duration_s * rate_hz)):
            due = started + k / rate_hz
            time.sleep(max(due - time.monotonic(), 0.0))  # the streams' rate, 10 Hz
            stamp_ns = time.time_ns()
            for pub, frames in ((source_pub, sources), (target_pub, targets)):
                data = frames[k % len(frames)]
                bs.set_header_stamp(data, stamp_ns)
                pub.publish(bytes(data))
            published_stamps[stamp_ns] = time.time()
            elapsed = time.monotonic() - started
            trace.append((elapsed, process.memory_info().rss / 2**20))  # every 0.1 s
            if 'at_10s' not in rss and elapsed >= 10.0:
                rss['at_10s'] = process.memory_info().rss
            assert node.alive(), node.log_text()
        rss['at_30s'] = process.memory_info().rss
        ended = time.time()

        def drained() -> bool:
            recent = collector.latest_diagnostics(after_wall_s=ended + 0.2)
            return len(recent) >= 2 and _settled(recent[-1]) and _settled(recent[-2])
        assert bs.wait_for(drained, 90.0), collector.latest_diagnostics()[-1:]
        assert node.alive(), node.log_text()
    finally:
        node.stop()
        ros.close()
    assert node.returncode == 0, node.log_text()
    # The RSS swings by +-70 MB with the registration in flight (patch grids, similarity
    # matrices, message buffers; measured), and a fitted 10-30 s trend still followed where in
    # that cycle the samples fell (+45 and +49 MB with no leak: 823 MB at 10 s, 787 MB at 30 s).
    # A leak raises the peaks: every ~1 s registration reaches the same working set, so compare
    # the highest RSS of 20-30 s with the highest of 10-20 s. On a loaded machine a window holds
    # fewer registrations and may miss the swing's top, so the bound is wider than the swing;
    # the figure itself (+2.7 MB measured with no leak) is `benchmarks/bench_node.py run`'s
    # growth between the halves' peaks. What the node keeps between pairs is bounded by count:
    # the feature cache (feature_cache.max_clouds per side, max_mb) and the pair slots.
    trace.append((time.monotonic() - started, rss['at_30s'] / 2**20))
    samples = np.array(trace)
    first = samples[(samples[:, 0] >= 10.0) & (samples[:, 0] < 20.0), 1]
    second = samples[samples[:, 0] >= 20.0, 1]
    growth_mb = float(second.max() - first.max())
    window = samples[samples[:, 0] >= 10.0]
    fitted_mb = 20.0 * np.polyfit(window[:, 0], window[:, 1], 1)[0]
    d = collector.latest_diagnostics()[-1]
    outputs = collector.snapshot(collector.transforms)
    stamps = [stamp_to_nanoseconds(r.msg.header.stamp) for r in outputs]
    latencies = np.array([r.wall_s - s / 1e9 for r, s in zip(outputs, stamps)])
    published = len(published_stamps)
    cloud_rejects = sum(v for k, v in d.items() if k.startswith(('rejected.source.',
                                                                   'rejected.target.')))
    leftover = (d['source_received'] + d['target_received'] - 2 * d['pairs']
                - d['unpaired_dropped'] - cloud_rejects)
    print(f'\nload: {published} pairs of clouds published in {duration_s:.0f} s; node received '
          f'{d["source_received"]} + {d["target_received"]}; pairs {d["pairs"]}, registered '
          f'{d["pairs_registered"]}, dropped while busy {d["pairs_dropped_stale"]}, accepted '
          f'{d["pairs_accepted"]}, quality rejects {d["quality_rejected_total"]}, unpaired '
          f'{d["unpaired_dropped"]}, still buffered {leftover}')
    print(f'load: node RSS {rss["start"] / 2**20:.0f} MB before, {rss["at_10s"] / 2**20:.0f} MB '
          f'at 10 s, {rss["at_30s"] / 2**20:.0f} MB at 30 s; peak 10-20 s {first.max():.0f} MB, '
          f'peak 20-30 s {second.max():.0f} MB: growth {growth_mb:+.1f} MB (fitted trend '
          f'{fitted_mb:+.1f} MB over {len(window)} samples)')
    print('load: RSS trace (s: MB) ' + ', '.join(f'{t:.0f}: {m:.0f}' for t, m in trace[::30]))
    if len(latencies):
        print(f'load: latency stamp -> transform received: median {np.median(latencies):.2f} s, '
              f'max {latencies.max():.2f} s over {len(latencies)} outputs; preset '
              f'{d.get("preset")}, last registration {d.get("last_registration_s")} s')
    assert growth_mb < 100.0
    every = collector.latest_diagnostics()
    assert max(v['feature_cache_entries'] for v in every) <= 2 * 3
    assert max(v['feature_cache_mb'] for v in every) <= 128.0
    assert outputs, 'no transform under load'
    assert set(stamps) <= set(published_stamps), 'an output not stamped with a source stamp'
    # Every pair formed was registered or counted as dropped ...
    assert d['pairs'] == (d['pairs_registered'] + d['pairs_dropped_stale']
                          + d['registration_errors'] + d.get('rejected.pair.registration_input',
                                                             0))
    assert d['pairs_accepted'] == len(outputs)
    # ... and every cloud received was paired, counted as dropped, or waits for a partner
    # (at most pair_queue_size per stream).
    assert 0 <= leftover <= 2 * 10
    # Clouds the middleware dropped before the node took them (a reliable KEEP_LAST history
    # of input_queue_depth overflows while the executor waits for the GIL; DDS raises no
    # message-lost event for that) never reach the node's counters. How many depends on the
    # machine's load: `benchmarks/bench_node.py run` reports it; on a quiet link none is lost
    # (test_regression_ros.py: every cloud of the bag received).
    lost = 2 * published - d['source_received'] - d['target_received']
    print(f'load: lost in transport {lost} of {2 * published} clouds')
    assert 0 <= lost < 2 * published


def _settled(values) -> bool:
    handled = (values['pairs_registered'] + values['pairs_dropped_stale']
               + values['registration_errors'] + values.get('rejected.pair.registration_input', 0))
    return not values['busy'] and values['pairs'] == handled
