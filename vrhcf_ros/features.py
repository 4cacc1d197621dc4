"""Per-message cache of cloud features (``Registrar.describe``), so a cloud is described once.

A registration splits into a per-cloud half (`Registrar.describe`: preprocessing, keypoints,
descriptors; most of the time) and a pair half (`Registrar.register_features`). The node keys
each cloud by (side, topic, stamp, frame): the same message met again (the slower sensor paired
with several clouds of the faster one, ``~/register`` on the latest pair, a re-delivery) costs
only the pair half.

`FeatureCache` is thread safe and computes each key at most once at a time: a request for a key
that is being described waits for that computation instead of starting a second one. It is
bounded twice: at most ``max_clouds_per_side`` finished entries per side and at most
``max_bytes`` in all (the arrays held plus the KD-tree estimate), least recently used first
out. No rclpy here (unit-tested alone).
"""
from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
import queue
import threading
import time
from typing import Any, Generic, TypeVar

import numpy as np

F = TypeVar('F')

# scipy's cKDTree holds a float64 copy of the points (24 B), their index (8 B) and about one
# node (~80 B) per 16 points: ~40 B per point, rounded up.
KDTREE_BYTES_PER_POINT = 48
_ARRAY_FIELDS = ('points', 'keypoints', 'descriptors', 'sample', 'structure')


@dataclass(frozen=True)
class CloudKey:
    """One input message: which side it feeds, where it came from, its header."""

    side: str  # 'source' | 'target'
    topic: str
    stamp_ns: int
    frame_id: str


def features_nbytes(features: Any) -> int:
    """Bytes a CloudFeatures-like object holds: its arrays, plus its KD-tree once built."""
    total = 0
    for name in _ARRAY_FIELDS:
        array = getattr(features, name, None)
        if isinstance(array, np.ndarray):
            total += array.nbytes
    if getattr(features, '_tree', None) is not None:
        total += KDTREE_BYTES_PER_POINT * len(features.points)
    return total


@dataclass
class CacheStats:
    """Counters; every `get` is one hit or one miss (a miss that waited on a computation in
    flight for the same key counts as a hit: the cloud was described once)."""

    hits: int = 0
    misses: int = 0
    failures: int = 0  # computations that raised (nothing cached)
    evictions: int = 0
    entries: int = 0
    nbytes: int = 0


class _Entry(Generic[F]):
    def __init__(self) -> None:
        self.done = threading.Event()
        self.value: F | None = None
        self.error: BaseException | None = None
        self.nbytes = 0


class FeatureCache(Generic[F]):
    """Bounded, thread-safe map CloudKey -> features, computing each key once at a time."""

    def __init__(self, *, max_clouds_per_side: int = 3, max_bytes: int = 256 * 2**20,
                 nbytes: Callable[[F], int] = features_nbytes) -> None:
        if max_clouds_per_side < 1:
            raise ValueError(f'max_clouds_per_side must be >= 1, got {max_clouds_per_side}')
        if max_bytes < 1:
            raise ValueError(f'max_bytes must be >= 1, got {max_bytes}')
        self.max_clouds_per_side = int(max_clouds_per_side)
        self.max_bytes = int(max_bytes)
        self._nbytes = nbytes
        self._lock = threading.Lock()
        self._done: OrderedDict[CloudKey, _Entry[F]] = OrderedDict()  # least recent first
        self._pending: dict[CloudKey, _Entry[F]] = {}
        self._stats = CacheStats()

    @property
    def stats(self) -> CacheStats:
        """A copy of the counters."""
        with self._lock:
            return CacheStats(**vars(self._stats))

    def __len__(self) -> int:
        with self._lock:
            return len(self._done)

    def __contains__(self, key: CloudKey) -> bool:
        with self._lock:
            return key in self._done

    def keys(self) -> list[CloudKey]:
        """Finished entries, least recently used first."""
        with self._lock:
            return list(self._done)

    def get(self, key: CloudKey, compute: Callable[[], F]) -> tuple[F, bool]:
        """(features of ``key``, True when they were cached or being computed already).

        On a miss ``compute()`` runs in the calling thread, outside the lock; an exception it
        raises reaches every caller waiting for that key and nothing is cached.
        """
        with self._lock:
            entry = self._done.get(key)
            if entry is not None:
                self._done.move_to_end(key)
                self._stats.hits += 1
                return entry.value, True
            entry = self._pending.get(key)
            owner = entry is None
            if owner:
                entry = self._pending[key] = _Entry()
                self._stats.misses += 1
            else:
                self._stats.hits += 1
        if not owner:
            entry.done.wait()
            if entry.error is not None:
                raise entry.error
            return entry.value, True
        try:
            entry.value = compute()
            entry.nbytes = int(self._nbytes(entry.value))
        except BaseException as error:
            entry.error = error
            with self._lock:
                del self._pending[key]
                self._stats.failures += 1
            entry.done.set()
            raise
        with self._lock:
            del self._pending[key]
            self._done[key] = entry
            self._stats.nbytes += entry.nbytes
            self._evict()
            self._stats.entries = len(self._done)
        entry.done.set()
        return entry.value, False

    def clear(self) -> None:
        """Forget every finished entry (computations in flight finish and are kept)."""
        with self._lock:
            self._done.clear()
            self._stats.entries = 0
            self._stats.nbytes = 0

    def _evict(self) -> None:
        """Drop least recently used entries beyond the per-side count and the byte budget."""
        per_side: dict[str, int] = {}
        for key in self._done:
            per_side[key.side] = per_side.get(key.side, 0) + 1
        for key in list(self._done):
            over_count = per_side[key.side] > self.max_clouds_per_side
            # The newest entry stays even alone over the budget: the pair in flight needs it.
            over_bytes = self._stats.nbytes > self.max_bytes and len(self._done) > 1
            if not (over_count or over_bytes):
                continue
            entry = self._done.pop(key)
            per_side[key.side] -= 1
            self._stats.nbytes -= entry.nbytes
            self._stats.evictions += 1


class PairDescriber:
    """The features of a pair's two clouds, through the cache, both sides at once.

    ``registrar`` has ``describe(points, side=...)``; ``topics`` maps a side to its input topic
    (part of the cache key). With ``parallel`` the target cloud is described in a helper thread
    while the calling thread describes the source (with one torch thread each this uses both
    cores of a small CPU; the numpy stages release the GIL). The target's KD-tree, which the
    pair half searches, is built here too.
    """

    def __init__(self, registrar: Any, cache: FeatureCache, topics: dict[str, str], *,
                 parallel: bool = True) -> None:
        self.registrar = registrar
        self.cache = cache
        self.topics = dict(topics)
        self.parallel = bool(parallel)
        self._lock = threading.Lock()
        self._helper: _Helper | None = None  # started on first use
        self.last_describe_s = float('nan')  # the last cloud actually described

    def key(self, side: str, cloud: Any) -> CloudKey:
        return CloudKey(side, self.topics[side], int(cloud.stamp_ns), cloud.frame_id)

    def features(self, side: str, cloud: Any) -> tuple[Any, bool]:
        """(features of ``cloud`` on ``side``, True when they were cached)."""
        return self.cache.get(self.key(side, cloud), lambda: self._describe(side, cloud))

    def __call__(self, pair: Any) -> tuple[Any, Any]:
        """(source features, target features) of ``pair``; raises what describe raises."""
        if not self.parallel or self.key('target', pair.target) in self.cache:
            return (self.features('source', pair.source)[0],
                    self.features('target', pair.target)[0])
        if self._helper is None:
            self._helper = _Helper('vrhcf-describe-target')
        target = self._helper.submit(self.features, 'target', pair.target)
        try:
            source = self.features('source', pair.source)[0]
        finally:
            target.join()  # never leave a description running behind the caller's back
        return source, target.result()[0]

    def _describe(self, side: str, cloud: Any) -> Any:
        started = time.perf_counter()
        features = self.registrar.describe(cloud.xyz, side=side)
        if side == 'target':
            getattr(features, 'tree', None)  # built once, here rather than in the pair half
        with self._lock:
            self.last_describe_s = time.perf_counter() - started
        return features


class _Helper:
    """One long-lived daemon thread running submitted calls in order (a process may exit while
    one runs). Long-lived on purpose: a new thread per call would give every call fresh
    per-thread allocator state (malloc arenas, BLAS buffers) that is never returned."""

    def __init__(self, name: str) -> None:
        self._calls: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, function: Callable[..., Any], *args: Any) -> _Call:
        call = _Call(function, args)
        self._calls.put(call)
        return call

    def _run(self) -> None:
        while True:
            self._calls.get().run()


class _Call:
    def __init__(self, function: Callable[..., Any], args: tuple) -> None:
        self._function, self._args = function, args
        self._done = threading.Event()
        self._value: Any = None
        self._error: BaseException | None = None

    def run(self) -> None:
        try:
            self._value = self._function(*self._args)
        except BaseException as error:  # handed to the caller of result()
            self._error = error
        finally:
            self._function = self._args = None
            self._done.set()

    def join(self) -> None:
        self._done.wait()

    def result(self) -> Any:
        self._done.wait()
        if self._error is not None:
            raise self._error
        return self._value
