"""Input side of the register node: validation of one PointCloud2 and per-stream bookkeeping.

`validate_cloud` turns a message into a `Cloud` or raises `InputRejected` with a reason key (the
key diagnostics count under ``rejected.<side>.<reason>``); the cloud's points are decoded only when
it is registered, which may reject it then (``too_few_points`` finite points). `StreamMonitor`
keeps what the per-stream frequency and timestamp checks of /diagnostics need (vrhcf_ros.status
builds them): arrival times, the delay of each header stamp behind the node clock, sequence-number
gaps. No rclpy here: the node passes clock readings in, so both are tested without ROS.
"""
from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
import math
import threading
from typing import Any

import numpy as np

from msg_adapters import (
    NS_PER_S,
    CloudLayout,
    PointCloud2Error,
    layout_to_xyz,
    stamp_to_nanoseconds,
    xyz_layout,
)

REJECT_REASONS = ('empty_frame_id', 'zero_stamp', 'future_stamp', 'too_large', 'malformed',
                  'too_few_points')


class InputRejected(ValueError):
    """A cloud the node cannot use; ``reason`` is one of REJECT_REASONS."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


class Cloud:
    """An input cloud whose header and layout passed `validate_cloud`.

    Its points are decoded on first use of `xyz`, in the thread that uses them: a node fed at
    sensor rates receives far more clouds than it registers, and decoding one (a strided copy
    and the finite filter) costs about as much CPU as receiving it (`benchmarks/bench_node.py
    receive`). Decoding happens once (thread safe); when fewer than ``min_points`` points are
    finite, `xyz` raises InputRejected('too_few_points') every time it is read.
    """

    __slots__ = ('frame_id', 'stamp', 'stamp_ns', 'received_s', '_xyz', '_layout', '_min_points',
                 '_error', '_lock')

    def __init__(self, xyz: np.ndarray | None = None, *, frame_id: str, stamp: Any,
                 stamp_ns: int, received_s: float, layout: CloudLayout | None = None,
                 min_points: int = 0) -> None:
        """``xyz`` (N, 3) float32 finite points, or ``layout`` (msg_adapters.xyz_layout) to
        decode them from."""
        if (xyz is None) == (layout is None):
            raise ValueError('Cloud needs exactly one of xyz and layout')
        self.frame_id = frame_id
        self.stamp = stamp  # builtin_interfaces/Time of the header
        self.stamp_ns = int(stamp_ns)
        self.received_s = received_s  # time.monotonic() at arrival
        self._xyz = xyz
        self._layout = layout
        self._min_points = int(min_points)
        self._error: InputRejected | None = None
        self._lock = threading.Lock()

    @property
    def decoded(self) -> bool:
        """True once the points are decoded (or found unusable)."""
        return self._layout is None

    @property
    def xyz(self) -> np.ndarray:
        """(N, 3) float32, finite; raises InputRejected when the cloud has too few of them."""
        with self._lock:
            if self._layout is not None:
                xyz = layout_to_xyz(self._layout)
                self._layout = None  # releases the message's buffer
                if len(xyz) < self._min_points:
                    self._error = InputRejected(
                        'too_few_points', f'{len(xyz)} finite points < min_input_points '
                        f'{self._min_points}')
                else:
                    self._xyz = xyz
            if self._error is not None:
                raise self._error
            return self._xyz


@dataclass(frozen=True)
class InputLimits:
    """What a usable cloud must satisfy (the node's min/max_input_points, max_future_stamp_s)."""

    min_points: int
    max_points: int
    max_future_stamp_s: float

    @staticmethod
    def from_values(values: Mapping[str, Any]) -> InputLimits:
        return InputLimits(min_points=int(values['min_input_points']),
                           max_points=int(values['max_input_points']),
                           max_future_stamp_s=float(values['max_future_stamp_s']))


def validate_cloud(msg: Any, limits: InputLimits, *, now_ns: int, received_s: float) -> Cloud:
    """The usable cloud in ``msg``; raises InputRejected naming what is wrong.

    ``now_ns`` is the node clock; 0 (use_sim_time before /clock arrives) skips the future check.
    Everything but the points themselves is checked here: the header, the size it claims
    (before anything else is read), the layout (msg_adapters.xyz_layout) and that the claimed
    size reaches ``min_points``. The points are decoded when the cloud is used (`Cloud.xyz`),
    which checks how many of them are finite.
    """
    frame_id = msg.header.frame_id
    if not frame_id:
        raise InputRejected('empty_frame_id', 'header.frame_id is empty')
    stamp_ns = stamp_to_nanoseconds(msg.header.stamp)
    if stamp_ns <= 0:
        raise InputRejected('zero_stamp', 'header.stamp is zero')
    limit_ns = now_ns + int(limits.max_future_stamp_s * NS_PER_S)
    if now_ns > 0 and stamp_ns > limit_ns:
        raise InputRejected('future_stamp', f'header.stamp is {(stamp_ns - now_ns) / 1e9:.1f} s '
                            f'ahead of the node clock (max_future_stamp_s '
                            f'{limits.max_future_stamp_s})')
    count = int(msg.width) * int(msg.height)
    if count > limits.max_points:
        raise InputRejected('too_large', f'{msg.width} x {msg.height} = {count} points > '
                            f'max_input_points {limits.max_points}')
    try:
        layout = xyz_layout(msg)
    except PointCloud2Error as error:
        raise InputRejected('malformed', str(error)) from None
    if count < limits.min_points:
        raise InputRejected('too_few_points', f'{msg.width} x {msg.height} = {count} points < '
                            f'min_input_points {limits.min_points}')
    return Cloud(frame_id=frame_id, stamp=msg.header.stamp, stamp_ns=stamp_ns,
                 received_s=received_s, layout=layout, min_points=limits.min_points)


@dataclass(frozen=True)
class StreamSnapshot:
    """One input stream as /diagnostics sees it at ``now_s`` (the node clock, seconds)."""

    topic: str
    received: int  # messages since start (valid or not)
    lost_in_transport: int  # gaps in the publisher's sequence numbers
    rate_hz: float  # over the sliding window
    window_s: float
    events_in_window: int
    age_s: float | None  # since the last message arrived; None before the first
    last_delay_s: float | None  # node clock at arrival - header stamp of the last message
    max_delay_s: float | None  # largest such delay in the window


class StreamMonitor:
    """Arrivals of one stream: rate over a sliding window, stamp delays, sequence gaps.

    Not thread safe: the node updates and reads it under its statistics lock.
    """

    def __init__(self, topic: str, *, window_s: float = 5.0) -> None:
        if not window_s > 0.0:
            raise ValueError(f'window_s must be > 0, got {window_s}')
        self.topic = topic
        self.window_s = float(window_s)
        self.received = 0
        self.lost_in_transport = 0
        self._arrivals: deque[tuple[float, float | None]] = deque()  # (arrival, delay)
        self._last_arrival_s: float | None = None
        self._last_delay_s: float | None = None
        self._last_sequence: int | None = None

    def tick(self, now_s: float, *, delay_s: float | None = None,
             sequence: int | None = None) -> None:
        """Record one message arriving at ``now_s``; ``delay_s`` = clock - stamp when known.

        ``now_s`` is the node clock (ROS time); when it went back (a bag loop, a sim-time
        reset) the window starts again.
        """
        self.received += 1
        if self._last_arrival_s is not None and now_s < self._last_arrival_s:
            self._arrivals.clear()
        # Gaps in the writer's sequence numbers are clouds lost in transport (best effort, full
        # queues). Exact with one publisher per topic; a restarted or second publisher only
        # resets the baseline.
        if sequence is not None:
            if self._last_sequence is not None and sequence > self._last_sequence + 1:
                self.lost_in_transport += sequence - self._last_sequence - 1
            self._last_sequence = sequence
        self._arrivals.append((now_s, delay_s))
        self._last_arrival_s = now_s
        if delay_s is not None:
            self._last_delay_s = delay_s
        self._trim(now_s)

    def rate_hz(self, now_s: float) -> float:
        self._trim(now_s)
        if len(self._arrivals) < 2:
            return 0.0
        first, last = self._arrivals[0][0], self._arrivals[-1][0]
        span = max(now_s - first, last - first)
        return (len(self._arrivals) - 1) / span if span > 0 else 0.0

    def snapshot(self, now_s: float) -> StreamSnapshot:
        rate = self.rate_hz(now_s)  # trims the window
        delays = [d for _, d in self._arrivals if d is not None]
        return StreamSnapshot(
            topic=self.topic, received=self.received, lost_in_transport=self.lost_in_transport,
            rate_hz=rate, window_s=self.window_s, events_in_window=len(self._arrivals),
            age_s=(None if self._last_arrival_s is None
                   else max(now_s - self._last_arrival_s, 0.0)),
            last_delay_s=self._last_delay_s, max_delay_s=max(delays) if delays else None)

    def _trim(self, now_s: float) -> None:
        while self._arrivals and self._arrivals[0][0] < now_s - self.window_s:
            self._arrivals.popleft()


def stamp_delay_s(now_ns: int, stamp_ns: int) -> float | None:
    """Node clock minus header stamp in seconds; None while the clock reads 0 (sim time)."""
    if now_ns <= 0 or stamp_ns <= 0:
        return None
    delay = (now_ns - stamp_ns) / NS_PER_S
    return delay if math.isfinite(delay) else None


def header_delay_s(msg: Any, now_ns: int) -> float | None:
    """`stamp_delay_s` of a message's header; None when the stamp is unusable (validation
    rejects the message and says why)."""
    try:
        return stamp_delay_s(now_ns, stamp_to_nanoseconds(msg.header.stamp))
    except (ValueError, AttributeError):
        return None


def incompatible_qos_text(topic: str, info: Any) -> str:
    """The warning for an incompatible-QoS event on a cloud subscription."""
    policy = getattr(info, 'last_policy_kind', '?')
    return (f'a publisher on {topic} offers QoS incompatible with this subscription '
            f'({getattr(policy, "name", policy)}, total {getattr(info, "total_count", "?")}): '
            'its clouds will not arrive; set reliable_input to match or change the publisher')
