"""`register_node` in a subprocess: its ROS arguments, environment, log file, start and stop."""
from __future__ import annotations

from collections.abc import Sequence
import contextlib
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
from typing import Any

NODE_NAME = 'vrhcf_register'


def ros_environment(base: dict[str, str] | None = None) -> dict[str, str]:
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
                 parameters: dict[str, Any] | None = None, node_name: str = NODE_NAME,
                 command: Sequence[str] | None = None, log_path: Path | None = None,
                 env: dict[str, str] | None = None) -> None:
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
        self.process: subprocess.Popen | None = None
        self.returncode: int | None = None

    def start(self) -> NodeProcess:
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

    def stop(self, timeout_s: float = 10.0) -> int | None:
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

    def __enter__(self) -> NodeProcess:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()
