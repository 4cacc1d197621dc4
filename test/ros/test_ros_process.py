"""The node as a process: it gets ready, and SIGINT/SIGTERM end it cleanly, also mid-registration.

How long start and exit take depends on the machine's load: `benchmarks/bench_node.py run`
reports both. Here they only have deadlines that a node which hangs, or waits out a registration,
misses.
"""
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading

import pytest
from ros_support import (
    LATCHED,
    NODE,
    SOURCE_FRAME,
    TARGET_FRAME,
    Peer,
    cloud_msg,
    ros_env,
    small_clouds,
    stamp_now,
)
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger
from waiting import wait_for

pytestmark = pytest.mark.ros

READY_LIMIT_S = 45.0
DEFAULTS_FILE = Path(__file__).resolve().parents[2] / 'config' / 'register_node.yaml'
EXIT_LIMIT_S = 20.0  # a third of SLOW_NODE's 60 s registration: a node that waits one out fails

# The real registrar (default preset), wrapped so that each registration keeps the CPU busy for
# a long time in Python and in numpy: a signal must still end the process promptly.
SLOW_NODE = """
import sys, time
import numpy as np
from vrhcf_core import Registrar

class Slow:
    def __init__(self, config, *, device, weights):
        self.inner = Registrar(config, device=device, weights=weights)
        self.device = self.inner.device

    def set_acceptance(self, acceptance):
        self.inner.set_acceptance(acceptance)

    def register(self, source, target):
        print('registration started', flush=True)
        result = self.inner.register(source, target)
        print('registration busy', flush=True)
        end = time.monotonic() + 60.0
        while time.monotonic() < end:
            np.linalg.svd(np.random.default_rng(0).normal(size=(200, 200)))
        return result

from vrhcf_ros.register_node import main
sys.exit(main(sys.argv, registrar_factory=Slow))
"""


class NodeProcess:
    """A node subprocess whose output is collected by a thread."""

    def __init__(self, command, *, env=None):
        self.process = subprocess.Popen(command, env=env or ros_env(), stdout=subprocess.PIPE,
                                        stderr=subprocess.STDOUT, text=True)
        self.lines = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.process.stdout:
            self.lines.append(line)

    @property
    def output(self):
        return ''.join(self.lines)

    def wait_for_line(self, text, timeout_s):
        wait_for(lambda: any(text in line for line in self.lines)
                 or self.process.poll() is not None, timeout_s)
        return any(text in line for line in self.lines)

    def stop(self, sig):
        """Send ``sig``; return the exit status (AssertionError after EXIT_LIMIT_S)."""
        self.process.send_signal(sig)
        try:
            status = self.process.wait(EXIT_LIMIT_S)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            raise AssertionError(f'no exit {EXIT_LIMIT_S} s after {sig!r}; output:\n'
                                 f'{self.output}') from None
        self._reader.join(2.0)
        return status

    def kill(self):
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()


def console_script():
    script = Path(sys.executable).parent / 'register_node'
    if script.exists():
        return [str(script)]
    return [sys.executable, '-m', 'vrhcf_ros.register_node']


@pytest.fixture
def peer():
    peer = Peer('vrhcf_process_test_peer')
    yield peer
    peer.close()


def wait_ready(node, peer):
    """Ready = the node logged 'ready' and its ~/register service is reachable."""
    assert node.wait_for_line('ready:', READY_LIMIT_S), node.output
    client = peer.node.create_client(Trigger, f'{NODE}/register')
    assert client.wait_for_service(timeout_sec=READY_LIMIT_S), node.output
    peer.node.destroy_client(client)


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_console_script_ready_and_exits_cleanly(peer, sig):
    # The shipped defaults file must load through rcl's own YAML parser.
    node = NodeProcess(console_script() + ['--ros-args', '--params-file', str(DEFAULTS_FILE),
                                           '-p', 'mode:=on_demand'])
    try:
        wait_ready(node, peer)
        # Idempotent here (no pair yet): a response lost to discovery is asked for again.
        response = peer.call(Trigger, f'{NODE}/register', attempts=3)
        assert not response.success and 'no source/target pair' in response.message
        assert 'range_m=[0.4, 4.5]' in node.output  # source.*_range_m from the file
        status = node.stop(sig)
    finally:
        node.kill()
    assert status == 0, node.output
    assert 'Traceback' not in node.output, node.output


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_signal_mid_registration_exits_zero(peer, rng, sig):
    node = NodeProcess([sys.executable, '-c', SLOW_NODE, '--ros-args', '-p', 'warmup:=false'])
    try:
        wait_ready(node, peer)
        from geometry_msgs.msg import TransformStamped

        transforms = peer.collect(TransformStamped, f'{NODE}/transform', LATCHED)
        source_pub = peer.publisher(PointCloud2, 'source/points')
        target_pub = peer.publisher(PointCloud2, 'target/points')
        assert peer.wait_for_subscribers(source_pub) and peer.wait_for_subscribers(target_pub)
        source, target = small_clouds(rng, 2000)
        # Best effort: the first clouds can go out before the node has matched the publisher.
        for _ in range(60):
            stamp = stamp_now(peer.node)
            source_pub.publish(cloud_msg(source, SOURCE_FRAME, stamp))
            target_pub.publish(cloud_msg(target, TARGET_FRAME, stamp))
            if node.wait_for_line('registration started', 0.5):
                break
        # the signal comes in SLOW_NODE's Python and numpy loop
        assert node.wait_for_line('registration busy', 30.0), node.output
        status = node.stop(sig)
    finally:
        node.kill()
    assert status == 0, node.output
    assert 'Traceback' not in node.output, node.output
    assert not transforms  # the registration in flight published nothing after shutdown
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
