"""Latency and memory of a running register_node under live 10-15 Hz input.

    .venv/bin/python benchmarks/bench_node.py --preset fast --duration 300

Streams simulated rig clouds (depth camera 15 Hz organized 640x480 with NaN and rgb, LiDAR
10 Hz os64 with intensity and ring) into a `register_node` subprocess with best-effort QoS and
reports the message-stamp -> transform-received latency, the node's counters from
/diagnostics and its resident memory every 10 s. Needs the ROS environment of `make env`
(AMENT_PREFIX_PATH=.venv); isolates itself with a random ROS_DOMAIN_ID.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
import random
import statistics
import subprocess
import sys
import threading
import time

os.environ.setdefault('ROS_DOMAIN_ID', str(random.SystemRandom().randint(101, 200)))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'test'))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--preset', default='auto')
    parser.add_argument('--duration', type=float, default=60.0)
    parser.add_argument('--lidar', default='os64')
    args = parser.parse_args()

    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import TransformStamped
    import psutil
    from ros_support import (
        BEST_EFFORT,
        LATCHED,
        Peer,
        camera_msg,
        lidar_msg,
        offset_stamp,
        ros_env,
    )
    from sensor_msgs.msg import PointCloud2

    from vrhcf_core.sim import Rig, SpinningLidar, make_scene, rig_sequence

    rig = Rig(lidar=SpinningLidar.preset(args.lidar))
    frames = list(rig_sequence(make_scene(1), duration_s=1.0, rig=rig, seed=1))
    cams = [camera_msg(f.data, 'camera_depth_optical_frame', offset_stamp(0, 1.0))
            for f in frames if f.sensor == 'camera'][:6]
    lids = [lidar_msg(f.data, 'lidar', offset_stamp(0, 1.0))
            for f in frames if f.sensor == 'lidar'][:4]
    node = subprocess.Popen(
        [sys.executable, '-m', 'vrhcf_ros.register_node', '--ros-args', '-p',
         f'preset:={args.preset}', '-p', 'device:=cpu'],
        env=ros_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(node.stdout), daemon=True).start()
    proc = psutil.Process(node.pid)
    peer = Peer('latency_probe')
    transforms = peer.collect(TransformStamped, '/vrhcf_register/transform', LATCHED)
    diags = peer.collect(DiagnosticArray, '/diagnostics')
    source_pub = peer.publisher(PointCloud2, 'source/points', BEST_EFFORT)
    target_pub = peer.publisher(PointCloud2, 'target/points', BEST_EFFORT)
    if not peer.wait_for(lambda: any('warmed up' in line for line in lines), 60):
        print(''.join(lines), file=sys.stderr)
        return 1
    peer.wait_for_subscribers(source_pub)
    peer.wait_for_subscribers(target_pub)
    time.sleep(1.0)
    start = time.monotonic()
    # per stream: publisher, frames, period (camera 15 Hz, LiDAR 10 Hz), next due time, sent
    streams = [[source_pub, cams, 1 / 15, start, 0], [target_pub, lids, 1 / 10, start, 0]]
    next_rss = start
    rss = []
    while time.monotonic() - start < args.duration:
        now = time.monotonic()
        for stream in streams:
            pub, frames, period, due, sent = stream
            if now >= due:
                msg = frames[sent % len(frames)]
                msg.header.stamp = peer.node.get_clock().now().to_msg()
                pub.publish(msg)
                stream[3:] = [due + period, sent + 1]
        if now >= next_rss:
            rss.append((now - start, proc.memory_info().rss / 2**20))
            next_rss += 10.0
        time.sleep(max(0.0, min(s[3] for s in streams) - time.monotonic()))
    time.sleep(8.0)
    rss.append((time.monotonic() - start, proc.memory_info().rss / 2**20))
    arrivals = peer.arrivals['/vrhcf_register/transform']
    latency = [arrivals[i] - (m.header.stamp.sec + m.header.stamp.nanosec * 1e-9)
               for i, m in enumerate(transforms)]
    values = {kv.key: kv.value for kv in diags[-1].status[0].values}
    print(f"preset={values['preset']} published camera {streams[0][4]} lidar {streams[1][4]}; "
          f"received "
          f"{values['source_received']}/{values['target_received']}; pairs {values['pairs']} "
          f"registered {values['pairs_registered']} accepted {values['pairs_accepted']} "
          f"dropped_stale {values['pairs_dropped_stale']} "
          f"quality_rejects {values['quality_rejected_total']}")
    if latency:
        print(f'latency stamp->transform: n={len(latency)} median '
              f'{statistics.median(latency):.3f} s, min {min(latency):.3f}, max '
              f'{max(latency):.3f}; last registration {values["last_registration_s"]} s')
    print('rss MiB:', ', '.join(f'{t:.0f}s:{m:.0f}' for t, m in rss))
    node.send_signal(2)
    print('exit', node.wait(10))
    peer.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
