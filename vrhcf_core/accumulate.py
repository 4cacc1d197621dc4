"""Several sweeps of a static scene from one sensor, accumulated into one cloud.

A sensor that stands still in front of a static scene (a car parked for its extrinsic
calibration) returns nearly the same surfaces sweep after sweep, each time with fresh range
noise and, on a spinning LiDAR that is not phase-locked, at other firing azimuths. The
accumulated cloud keeps one point per occupied voxel, the mean of every return that fell into it
over all sweeps, so range noise averages down with the number of sweeps while the memory stays
that of one voxel grid (at most `max_voxels` voxels; returns in new voxels beyond it are
dropped and counted).

    accumulator = SweepAccumulator(voxel_size_m=0.05)
    for sweep in sweeps:            # (N_i, 3) float, metres, all in the sensor's frame
        accumulator.add(sweep)
    cloud = accumulator.cloud()     # (M, 3) float32 voxel means
"""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np

__all__ = ['SweepAccumulator', 'accumulate_sweeps']

_BITS = 21  # voxel index bits per axis in the packed key: +-2^20 voxels (52 km at 5 cm)
_HALF = 1 << (_BITS - 1)


class SweepAccumulator:
    """Voxel-mean accumulation of sweeps of a static scene (see the module docstring)."""

    def __init__(self, *, voxel_size_m: float, max_voxels: int = 1_000_000) -> None:
        if not (np.isfinite(voxel_size_m) and voxel_size_m > 0.0):
            raise ValueError(f'voxel_size_m must be a finite number > 0, got {voxel_size_m}')
        if max_voxels < 1:
            raise ValueError(f'max_voxels must be >= 1, got {max_voxels}')
        self.voxel_size_m = float(voxel_size_m)
        self.max_voxels = int(max_voxels)
        self._keys = np.zeros(0, dtype=np.int64)  # (V,) sorted packed voxel keys
        self._sums = np.zeros((0, 3), dtype=np.float64)  # (V, 3)
        self._counts = np.zeros(0, dtype=np.int64)  # (V,)
        self.num_sweeps = 0
        self.num_points = 0  # returns accumulated (finite, within the grid, kept)
        self.num_dropped = 0  # returns dropped: non-finite, off the grid or over max_voxels

    @property
    def num_voxels(self) -> int:
        return len(self._keys)

    def add(self, points: np.ndarray) -> None:
        """Add one sweep, (N, 3+) float in metres (columns past the third are ignored);
        non-finite rows are dropped. ValueError for anything but a 2-D array of >= 3 columns."""
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] < 3:
            raise ValueError(f'a sweep must be an (N, 3) array of points, got shape '
                             f'{points.shape}')
        xyz = points[:, :3].astype(np.float64)
        finite = np.all(np.isfinite(xyz), axis=1)
        index = np.floor(xyz[finite] / self.voxel_size_m).astype(np.int64)  # (n, 3)
        on_grid = np.all(np.abs(index) < _HALF, axis=1)
        self.num_dropped += int(len(xyz) - on_grid.sum())
        xyz, index = xyz[finite][on_grid], index[on_grid]
        self.num_sweeps += 1
        if len(xyz) == 0:
            return
        key = ((index[:, 0] + _HALF) << (2 * _BITS)) | ((index[:, 1] + _HALF) << _BITS) | (
            index[:, 2] + _HALF)  # (n,)
        new_keys, inverse = np.unique(key, return_inverse=True)
        sums = np.zeros((len(new_keys), 3))
        for axis in range(3):
            sums[:, axis] = np.bincount(inverse, weights=xyz[:, axis], minlength=len(new_keys))
        counts = np.bincount(inverse, minlength=len(new_keys)).astype(np.int64)
        position = np.searchsorted(self._keys, new_keys)  # (u,)
        known = np.zeros(len(new_keys), dtype=bool)
        if len(self._keys):
            known = self._keys[np.minimum(position, len(self._keys) - 1)] == new_keys
        self._sums[position[known]] += sums[known]
        self._counts[position[known]] += counts[known]
        room = self.max_voxels - len(self._keys)
        fresh = np.flatnonzero(~known)
        if len(fresh) > room:  # bounded memory: the scene's voxels came with the first sweeps
            self.num_dropped += int(counts[fresh[room:]].sum())
            fresh = fresh[:room]
        self.num_points += int(counts[known].sum() + counts[fresh].sum())
        if len(fresh):
            keys = np.concatenate([self._keys, new_keys[fresh]])
            order = np.argsort(keys, kind='stable')
            self._keys = keys[order]
            self._sums = np.concatenate([self._sums, sums[fresh]])[order]
            self._counts = np.concatenate([self._counts, counts[fresh]])[order]

    def cloud(self) -> np.ndarray:
        """(M, 3) float32: the mean of each occupied voxel's returns, in voxel-key order."""
        if len(self._keys) == 0:
            return np.zeros((0, 3), dtype=np.float32)
        return (self._sums / self._counts[:, None]).astype(np.float32)

    def counts(self) -> np.ndarray:
        """(M,) int64: returns per voxel of `cloud()`, in the same order."""
        return self._counts.copy()


def accumulate_sweeps(sweeps: Iterable[np.ndarray], *, voxel_size_m: float,
                      max_voxels: int = 1_000_000) -> np.ndarray:
    """(M, 3) float32 voxel means of `sweeps` ((N_i, 3) arrays of one static scene from one
    sensor, metres, in the sensor's frame); see `SweepAccumulator`. ValueError for no sweeps."""
    accumulator = SweepAccumulator(voxel_size_m=voxel_size_m, max_voxels=max_voxels)
    for sweep in sweeps:
        accumulator.add(sweep)
    if accumulator.num_sweeps == 0:
        raise ValueError('accumulate_sweeps: no sweeps given')
    return accumulator.cloud()
