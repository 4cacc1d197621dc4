"""CPU a plain rclpy subscriber spends per received cloud: executor kind, decoding or not.

    .venv/bin/python benchmarks/bench_receive.py --executor single
    .venv/bin/python benchmarks/bench_receive.py --executor single --decode
    .venv/bin/python benchmarks/bench_receive.py --executor multi

The clouds of `benchmarks/bench_node.py` (depth camera 15 Hz, LiDAR 10 Hz, 3-5 MB each) come
from a separate sensor process; this process subscribes to both (best effort, the node's input
QoS), with the node's heap setting (vrhcf_ros.memory.keep_large_blocks), and spins the chosen
executor in a thread. `--decode` also decodes each cloud (msg_adapters.pointcloud2_to_xyz) in the
callback, as the node did before it decoded only the clouds it registers. Prints the messages
received in the measured window, the cores this process kept busy and the CPU milliseconds per
message. Needs the ROS environment of `make env` (AMENT_PREFIX_PATH=.venv).
"""
from __future__ import annotations

import argparse
import multiprocessing
import os
import threading
import time

import bench_node  # sets a random ROS_DOMAIN_ID and localhost discovery before rclpy loads


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--executor', choices=('single', 'multi'), default='single',
                        help='SingleThreadedExecutor, or MultiThreadedExecutor(4) as the node')
    parser.add_argument('--decode', action='store_true', help='decode every cloud on arrival')
    parser.add_argument('--duration', type=float, default=20.0)
    parser.add_argument('--lidar', default='os64')
    parser.add_argument('--fastdds-profile', default=str(bench_node.FASTDDS_PROFILE))
    args = parser.parse_args()
    for variable in ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE'):
        if args.fastdds_profile:
            os.environ[variable] = args.fastdds_profile
        else:
            os.environ.pop(variable, None)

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
    sensors = context.Process(target=bench_node.publish_streams,
                              args=(args.lidar, args.duration + 2.0, channel))
    sensors.start()
    if channel.get(timeout=120) != 'streaming':
        return 1
    me = psutil.Process()
    time.sleep(1.0)  # settle
    cpu_before, count_before, started = me.cpu_times(), received[0], time.monotonic()
    time.sleep(args.duration)
    cpu_after, count_after, elapsed = me.cpu_times(), received[0], time.monotonic() - started
    cpu = cpu_after.user + cpu_after.system - cpu_before.user - cpu_before.system
    messages = count_after - count_before
    print(f'executor {args.executor}, decode {args.decode}: {messages} clouds in {elapsed:.0f} s, '
          f'{cpu / elapsed:.3f} cores, {1000 * cpu / max(messages, 1):.2f} ms of CPU per cloud')
    channel.get(timeout=60)
    sensors.join(10)
    os._exit(0)  # the executor thread spins until the process ends


if __name__ == '__main__':
    raise SystemExit(main())
