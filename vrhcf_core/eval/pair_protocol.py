"""The one pair protocol: what evaluation, training and the bench read from any pair.

Simulated pairs (`vrhcf_core.sim.Pair`), the bench suite's pairs (`vrhcf_core.eval.bench.
SimulatedPair`), dataset pairs (`vrhcf_core.eval.datasets.RegistrationPair`), real-scan-derived
pairs (`vrhcf_core.eval.scans`) and bag pairs (`vrhcf_core.eval.bag_dataset.BagPair`) all satisfy
it structurally (no base class; test/core/test_pair_protocol.py checks every one):

    source, target = pair.load()      # (N, 3), (M, 3) float32, each in its own frame
    pair.T_target_source              # (4, 4) float64: maps source points into the target frame
    pair.name, pair.category          # unique name in its set; the reporting group
    pair.meta                         # dict of extras (overlap, seed, poses, file paths, ...)

The clouds come from `load()` rather than from attributes because file- and bag-backed pairs
read them only when asked; in-memory pairs return their arrays (`InMemoryPair` is one).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ['InMemoryPair', 'PairLike']


@runtime_checkable
class PairLike(Protocol):
    """A registration problem with its ground truth (see the module docstring)."""

    @property
    def name(self) -> str: ...

    @property
    def category(self) -> str: ...

    @property
    def meta(self) -> dict: ...

    @property
    def T_target_source(self) -> np.ndarray: ...

    def load(self) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(eq=False)
class InMemoryPair:
    """A `PairLike` whose clouds are already arrays: source (N, 3), target (M, 3) float32,
    T_target_source (4, 4) float64; `load()` returns the arrays themselves."""

    name: str
    category: str
    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    meta: dict = field(default_factory=dict)

    def load(self) -> tuple[np.ndarray, np.ndarray]:
        return self.source, self.target
