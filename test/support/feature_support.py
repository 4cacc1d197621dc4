"""Registrar doubles with the per-cloud / pair split (vrhcf_ros.estimator.FeatureRegistrar).

`DescribingRegistrar` answers like ros_support.GroundTruthRegistrar (a fixed transform judged by
the library's gate) and counts its `describe` calls per side; `CountingRegistrar` wraps a real
vrhcf_core.Registrar and counts the same, recording every result it returned.
"""
from __future__ import annotations

from collections import Counter
import threading
import time
from typing import Any

import numpy as np
from ros_support import GroundTruthRegistrar


class DescribingRegistrar(GroundTruthRegistrar):
    """GroundTruthRegistrar that honours the FeatureRegistrar protocol.

    `describe` returns a real `vrhcf_core.registrar.CloudFeatures` of the cloud (its points as
    keypoints, after ``describe_delay_s``); `register_features` answers like `register` on the
    features' points. ``describes`` counts calls per side, ``described`` records
    (side, first point) per call, ``threads`` the thread each call ran in.
    """

    def __init__(self, T: np.ndarray, *, describe_delay_s: float = 0.0, **kwargs: Any) -> None:
        super().__init__(T, **kwargs)
        self.describe_delay_s = describe_delay_s
        self.describes: Counter = Counter()
        self.described: list[tuple[str, tuple]] = []
        self.threads: list[tuple[str, str]] = []
        self.pair_calls = 0
        self._count_lock = threading.Lock()

    def describe(self, points: np.ndarray, *, side: str):
        from vrhcf_core.registrar import CloudFeatures

        with self._count_lock:
            self.describes[side] += 1
            self.described.append((side, tuple(np.asarray(points)[0].tolist())))
            self.threads.append((side, threading.current_thread().name))
        if self.describe_delay_s:
            time.sleep(self.describe_delay_s)  # stands for describing a cloud
        xyz = np.asarray(points, dtype=np.float32)
        return CloudFeatures(side, xyz, xyz[:self.num_correspondences],
                             np.ones((min(len(xyz), self.num_correspondences), 4), np.float32),
                             xyz[:50])

    def register_features(self, source: Any, target: Any):
        with self._count_lock:
            self.pair_calls += 1
        return self.register(source.points, target.points)


class CountingRegistrar:
    """A real vrhcf_core.Registrar, counting describe calls per side and keeping each result."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.describes: Counter = Counter()
        self.results: list[Any] = []
        self._lock = threading.Lock()

    def __getattr__(self, name: str) -> Any:  # device, config, confidence_model, warmup ...
        return getattr(self.inner, name)

    def describe(self, points: np.ndarray, *, side: str):
        with self._lock:
            self.describes[side] += 1
        return self.inner.describe(points, side=side)

    def register_features(self, source: Any, target: Any):
        result = self.inner.register_features(source, target)
        with self._lock:
            self.results.append(result)
        return result

    def register(self, source: np.ndarray, target: np.ndarray):
        return self.inner.register(source, target)

    def set_acceptance(self, acceptance: Any) -> None:
        self.inner.set_acceptance(acceptance)
