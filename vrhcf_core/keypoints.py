"""Stage 2: keypoint sampling (farthest point sampling or uniform random).

FPS uses the fpsample library's bucket FPS on a KD-tree ("QuickFPS"), whose inner loop is
compiled; the start index is drawn from `rng`, so a seed fixes the result. The authors' released
code samples keypoints at random (`method='random'`); the paper uses FPS.
"""
from __future__ import annotations

import math

import numpy as np

from vrhcf_core.config import KEYPOINT_METHODS, KeypointConfig
from vrhcf_core.preprocess import InputError, RngLike, as_generator, occupied_voxels

__all__ = ['KEYPOINT_METHODS', 'keypoint_count', 'keypoints_from_config', 'off_ground',
           'sample_keypoints']


def _kdline_height(num_points: int) -> int:
    # fpsample's guidance: bucket size 2**h; h=3 for small, 5-7 medium, 9 large workloads.
    return int(min(9, max(3, round(math.log2(max(num_points, 2)) - 7))))


def sample_keypoints(
    points: np.ndarray,
    num_keypoints: int,
    *,
    method: str = 'fps',
    rng: RngLike = None,
) -> np.ndarray:
    """Pick keypoint indices from a cloud.

    Args:
        points: (N, 3) float array, finite, N >= 1.
        num_keypoints: requested count K' >= 1; K = min(K', N) indices are returned.
        method: 'fps' (farthest point sampling, spreads keypoints evenly) or 'random'
            (uniform without replacement).
        rng: numpy Generator, int seed or None (seed 0).

    Returns:
        (K,) int64 distinct indices into `points`. For 'fps' the order is the sampling order,
        for 'random' ascending; when K == N, all indices ascending.
    """
    if method not in KEYPOINT_METHODS:
        raise InputError(f'method must be one of {KEYPOINT_METHODS}, got {method!r}')
    if isinstance(num_keypoints, bool) or not isinstance(num_keypoints, (int, np.integer)):
        raise InputError(f'num_keypoints must be an int >= 1, got {num_keypoints!r}')
    if num_keypoints < 1:
        raise InputError(f'num_keypoints must be >= 1, got {num_keypoints}')
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
        raise InputError(f'points must have shape (N, 3) with N >= 1, got {points.shape}')
    generator = as_generator(rng)
    num_points = points.shape[0]
    k = int(min(num_keypoints, num_points))
    if k == num_points:
        # Every point is a keypoint; FPS would only reorder them, at full cost.
        return np.arange(num_points, dtype=np.int64)
    if method == 'random':
        return np.sort(generator.choice(num_points, size=k, replace=False)).astype(np.int64)

    import fpsample

    cloud = np.ascontiguousarray(points, dtype=np.float32)
    start = int(generator.integers(num_points))
    height = _kdline_height(num_points)
    if 2**height > num_points:
        indices = fpsample.fps_sampling(cloud, k, start_idx=start)
    else:
        indices = fpsample.bucket_fps_kdline_sampling(cloud, k, h=height, start_idx=start)
    indices = np.asarray(indices, dtype=np.int64)  # (K,)
    return _distinct(indices, num_points, generator)


def _distinct(indices: np.ndarray, num_points: int, generator: np.random.Generator) -> np.ndarray:
    """Drop repeated indices (FPS repeats itself once only duplicate points remain) and top up
    with random unused indices, keeping the order of first occurrence."""
    _, first = np.unique(indices, return_index=True)
    if first.size == indices.size:
        return indices
    kept = indices[np.sort(first)]
    unused = np.setdiff1d(np.arange(num_points, dtype=np.int64), kept, assume_unique=True)
    extra = generator.choice(unused, size=indices.size - kept.size, replace=False)
    return np.concatenate([kept, extra.astype(np.int64)])


def keypoint_count(points: np.ndarray, *, num_keypoints: int, spacing_m: float = 0.0,
                   min_keypoints: int = 3) -> int:
    """Keypoints to sample from `points` (N, 3): `num_keypoints`, or with `spacing_m` > 0 the
    number of occupied `spacing_m` voxels clipped to [min_keypoints, num_keypoints]
    (`KeypointConfig` says why)."""
    if spacing_m <= 0.0:
        return num_keypoints
    occupied = occupied_voxels(points, spacing_m)
    return int(np.clip(occupied, min_keypoints, num_keypoints))


def off_ground(points: np.ndarray, band_m: float) -> np.ndarray:
    """(N,) bool: the points farther than `band_m` from the largest plane of `points` (N, 3)
    (`ground.fit_plane`, RANSAC with a fixed seed: a street scan's road); all True when no plane
    has enough support."""
    from vrhcf_core.ground import fit_plane

    plane = fit_plane(points, distance_threshold_m=band_m, rng=np.random.default_rng(0))
    if plane is None:
        return np.ones(len(points), dtype=bool)
    return np.abs(np.asarray(points, np.float64) @ plane.normal + plane.offset) > band_m


def keypoints_from_config(points: np.ndarray, keypoints: KeypointConfig, *,
                          rng: RngLike = None) -> np.ndarray:
    """`sample_keypoints` of `keypoint_count` keypoints with the options of `keypoints`;
    indices into `points`.

    With `keypoints.ground_band_m` > 0 the keypoints are drawn from the points off the largest
    plane (`off_ground`), counted by the spacing rule over those points, unless fewer than
    `min_keypoints` remain. On a street scan most points are road, whose patches all look alike;
    a fixed keypoint budget spread over the road left too few keypoints on the structures
    (walls, poles, cars) both sensors see: on Pandar64 street pairs 10-17 % of one side's
    keypoints had a partner within 0.5 m under the truth (MODEL_CARD.md, outdoor section)."""
    index = None
    candidates = points
    if keypoints.ground_band_m > 0.0 and len(points) > 0:
        kept = np.flatnonzero(off_ground(points, keypoints.ground_band_m))
        if len(kept) >= keypoints.min_keypoints:
            index, candidates = kept, points[kept]
    count = keypoint_count(candidates, num_keypoints=keypoints.num_keypoints,
                           spacing_m=keypoints.spacing_m, min_keypoints=keypoints.min_keypoints)
    chosen = sample_keypoints(candidates, count, method=keypoints.method, rng=rng)
    return chosen if index is None else index[chosen]
