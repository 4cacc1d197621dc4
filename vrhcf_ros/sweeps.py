"""Calibrate mode's sweeps: several pairs of a static scene registered as one pair.

A rig calibrated in calibrate mode stands still (a parked car, a robot on its stand), so the
clouds of consecutive pairs are sweeps of one static scene. With ``calibrate_sweeps`` N > 1 the
node accumulates N pairs per sensor (`vrhcf_core.accumulate.SweepAccumulator`: voxel means on a
``calibrate_sweep_voxel_m`` grid, so range noise averages and a sparse sensor's rings fill in)
and registers the accumulated pair; each accumulated registration is one sample of the robust
average. The accumulated pair carries the frames and stamps of its last sweeps. A pair from
other frames than the pending ones starts the accumulation again (the sensors changed); so
does `reset` (a new calibration run, a parameter change).
"""
from __future__ import annotations

import threading
import time

from vrhcf_core.accumulate import SweepAccumulator
from vrhcf_ros.inputs import Cloud
from vrhcf_ros.pairing import Pair

__all__ = ['SweepPairs']


class SweepPairs:
    """Accumulate `sweeps` pairs into one (see the module docstring). Thread safe: the node
    adds from its input callbacks and configures or resets from its parameter callbacks."""

    def __init__(self, *, sweeps: int, voxel_size_m: float) -> None:
        self._lock = threading.RLock()
        self.configure(sweeps=sweeps, voxel_size_m=voxel_size_m)

    def configure(self, *, sweeps: int, voxel_size_m: float) -> None:
        """New settings; drops what was pending when they change."""
        if sweeps < 1:
            raise ValueError(f'calibrate_sweeps must be >= 1, got {sweeps}')
        if not voxel_size_m > 0.0:
            raise ValueError(f'calibrate_sweep_voxel_m must be > 0, got {voxel_size_m}')
        with self._lock:
            if (getattr(self, 'sweeps', None), getattr(self, 'voxel_size_m', None)) != (
                    int(sweeps), float(voxel_size_m)):
                self.sweeps, self.voxel_size_m = int(sweeps), float(voxel_size_m)
                self.reset()

    def reset(self) -> None:
        """Drop the pending sweeps."""
        with self._lock:
            self._frames: tuple[str, str] | None = None
            self._source = SweepAccumulator(voxel_size_m=self.voxel_size_m)
            self._target = SweepAccumulator(voxel_size_m=self.voxel_size_m)

    @property
    def pending(self) -> int:
        """Pairs accumulated towards the next accumulated pair."""
        return self._source.num_sweeps

    def add(self, pair: Pair[Cloud]) -> Pair[Cloud] | None:
        """Add one pair; the accumulated pair once `sweeps` are in, else None. With sweeps = 1
        the pair itself. Decodes the clouds' points (raises their InputRejected)."""
        if self.sweeps == 1:  # today's behaviour: the worker decodes the clouds
            return pair
        source_xyz, target_xyz = pair.source.xyz, pair.target.xyz  # (N, 3), (M, 3)
        with self._lock:
            frames = (pair.source.frame_id, pair.target.frame_id)
            if frames != self._frames:
                self.reset()
                self._frames = frames
            self._source.add(source_xyz)
            self._target.add(target_xyz)
            if self._source.num_sweeps < self.sweeps:
                return None
            received_s = time.monotonic()
            accumulated = Pair(source=_like(pair.source, self._source.cloud(), received_s),
                               target=_like(pair.target, self._target.cloud(), received_s),
                               source_stamp_s=pair.source_stamp_s,
                               target_stamp_s=pair.target_stamp_s)
            self.reset()
            return accumulated


def _like(cloud: Cloud, xyz, received_s: float) -> Cloud:
    """A decoded Cloud of ``xyz`` (N, 3) float32 with ``cloud``'s frame and stamp."""
    return Cloud(xyz, frame_id=cloud.frame_id, stamp=cloud.stamp, stamp_ns=cloud.stamp_ns,
                 received_s=received_s)
