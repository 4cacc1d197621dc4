"""How `Registrar` runs its work on two threads: a helper thread, torch threads per thread, and
the two sides' network batches shared between those threads.

`Registrar.register` describes the target in the helper thread while the caller's thread
describes the source (`HelperThread.beside`), each side on half the caller's torch threads
(`side_threads`, `with_threads`), their network batches going to whichever thread is free
(`SharedBatches`); `Registrar.register_features` scores the pose (numpy, KD-trees) in the
helper thread while the caller's thread computes the rival pose (torch, all the caller's
threads). None of this changes a result: each side draws from its own random stream and a batch
is the same computation whichever thread runs it.
"""
from __future__ import annotations

from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass
import threading
from typing import Any

import numpy as np
import torch

__all__ = ['HelperThread', 'SharedBatches', 'side_threads', 'with_threads']


class HelperThread:
    """One worker thread, started on first use, for the work a registrar runs beside the
    caller's (a copy of the registrar shares it: `Registrar.warmup`)."""

    def __init__(self, name: str) -> None:
        self._name = name
        self._lock = threading.Lock()  # creates the thread once
        self._pool: ThreadPoolExecutor | None = None

    def start(self) -> ThreadPoolExecutor:
        """The thread's executor, started now if it was not yet."""
        if self._pool is None:
            with self._lock:
                if self._pool is None:
                    self._pool = ThreadPoolExecutor(max_workers=1,
                                                    thread_name_prefix=self._name)
        return self._pool

    def beside(self, threads: int, background: Callable[[], Any],
               here: Callable[[], Any]) -> tuple[Any, Any]:
        """``(here(), background())``: ``background`` in the helper thread on ``threads`` torch
        threads while ``here`` runs in the caller's thread.

        An error of ``here`` wins, raised once ``background`` has finished (it never runs on
        behind the caller); otherwise an error of ``background`` is raised.
        """
        job = self.start().submit(with_threads, threads, background)
        try:
            value = here()
        finally:
            wait([job])
        return value, job.result()


@dataclass
class _Job:
    """One side's grids in `SharedBatches`: its batches and their outputs as they finish."""

    grids: np.ndarray
    batches: list
    outputs: list
    done: int = 0
    error: BaseException | None = None


class SharedBatches:
    """The network batches of `register`'s two sides, run by whichever of its threads is free.

    Each side calls `side`: its geometry, then `_compute` on its grids, which queues the grids'
    batches (`DescriptorExtractor.batches`) and runs queued batches, of either side, until its
    own are done; then the side helps with the other side's batches until no side can add more
    (each side adds its grids once, or none if it fails or has no network to run). A batch is
    the same computation whichever thread runs it, so the descriptors equal `describe`'s.
    """

    def __init__(self, extractor, *, sides: int) -> None:
        self._extractor = extractor  # a DescriptorExtractor (batches, describe_batch, join)
        self._cond = threading.Condition()
        self._tasks: deque = deque()  # (job, batch index), first in first out
        self._open = sides  # sides that may still queue batches

    def side(self, describe: Callable[[np.ndarray, str, Callable], Any], points: np.ndarray,
             side: str) -> Any:
        """``describe(points, side, network)`` (`Registrar._describe_side`), its grids'
        descriptors from the shared batches."""
        queued = []  # the side's job, once `_compute` queued it
        try:
            if self._extractor.model is None:  # handcrafted: no network batches to share
                return describe(points, side, self._extractor)
            return describe(points, side, lambda grids: self._compute(grids, queued))
        finally:
            if not queued:
                with self._cond:
                    self._open -= 1
                    self._cond.notify_all()
            self._work(None)  # the other side's batches, until nothing more can come

    def _compute(self, grids: np.ndarray, queued: list) -> np.ndarray:
        batches = self._extractor.batches(len(grids))
        job = _Job(grids, batches, [None] * len(batches))
        with self._cond:
            self._tasks.extend((job, index) for index in range(len(batches)))
            queued.append(job)
            self._open -= 1
            self._cond.notify_all()
        self._work(job)
        if job.error is not None:
            raise job.error
        return self._extractor.join(job.outputs)

    def _work(self, until: _Job | None) -> None:
        """Run queued batches until ``until``'s are all done (None: until none can come)."""
        while True:
            with self._cond:
                while True:
                    if until is not None and until.done == len(until.batches):
                        return
                    if self._tasks:
                        job, index = self._tasks.popleft()
                        break
                    if until is None and self._open == 0:
                        return
                    self._cond.wait()
            try:
                output = self._extractor.describe_batch(job.grids, job.batches[index])
            except BaseException as exc:  # the side that owns the batch raises it
                output = None
                job.error = job.error or exc
            with self._cond:
                job.outputs[index] = output
                job.done += 1
                self._cond.notify_all()


def side_threads() -> int:
    """torch threads for each of `register`'s two concurrent sides: half the caller's."""
    return max(1, torch.get_num_threads() // 2)


def with_threads(threads: int, function, *args, **kwargs):
    """``function(*args, **kwargs)`` with torch on ``threads`` intra-op threads in this thread.

    torch's CPU threads are OpenMP's, whose thread count belongs to each calling thread: set
    here, it holds for this thread's operations only (a helper thread's setting leaves the
    caller's alone; `test_registrar.py` checks it), and it is restored afterwards.
    """
    previous = torch.get_num_threads()
    if previous == threads:
        return function(*args, **kwargs)
    torch.set_num_threads(threads)
    try:
        return function(*args, **kwargs)
    finally:
        torch.set_num_threads(previous)
