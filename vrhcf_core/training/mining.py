"""Training data: patch pairs mined from cross-source pairs with ground-truth correspondences.

The paper's density-inconsistency augmentation: source and target are each voxel-downsampled with
an independent random voxel size ~ U(0, 0.1) m, and each patch is randomly rotated before its
local reference frame is computed. Mined grids are cached on disk so epochs do not re-simulate.
Simulated pairs (a share of them drawn with partial overlap) and real-scan-derived pairs
(`vrhcf_core.eval.scans`, training split only) are mined the same way.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
import functools
import logging
import math
from pathlib import Path
import sys
import zlib

import numpy as np
from scipy.spatial import cKDTree

from vrhcf_core.config import RegistrationConfig
from vrhcf_core.descriptors import describe_keypoints
from vrhcf_core.eval.scans import (
    VALIDATION_FIRST_INDEX,
    VARIANTS,
    load_scan,
    make_scan_pair,
    scan_split,
)
from vrhcf_core.keypoints import sample_keypoints
from vrhcf_core.preprocess import preprocess_cloud
from vrhcf_core.sim.overlap import check_overlap_range
from vrhcf_core.transforms import apply_transform, random_rotation

__all__ = ['MinedPatches', 'mine_pair', 'mine_patches', 'mine_scans', 'mine_simulated',
           'partial_overlap_of', 'simulated_pairs']

LOGGER = logging.getLogger(__name__)
POSITIVE_RADIUS_M = 0.05  # a source keypoint with a target point this close has a match


@dataclass
class MinedPatches:
    source: np.ndarray  # (N, R, Lat, Lon) float32 normalized grids around source keypoints
    target: np.ndarray  # (N, R, Lat, Lon) grids around the corresponding target points
    positions: np.ndarray  # (N, 3) keypoint positions in the target frame (for negatives)
    group: np.ndarray  # (N,) int pair index (held-out evaluation is per pair)

    def __len__(self) -> int:
        return len(self.source)

    def save(self, path: Path) -> None:
        np.savez(path, source=self.source, target=self.target, positions=self.positions,
                 group=self.group)

    @staticmethod
    def load(path: Path) -> MinedPatches:
        with np.load(path, allow_pickle=False) as data:
            return MinedPatches(data['source'], data['target'], data['positions'],
                                data['group'])

    @staticmethod
    def concatenate(parts: Sequence[MinedPatches]) -> MinedPatches:
        return MinedPatches(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                              ('source', 'target', 'positions', 'group')))


def mine_pair(source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray,
              config: RegistrationConfig, *, num_keypoints: int, rng: np.random.Generator,
              augment: bool = True, group: int = 0) -> MinedPatches | None:
    """Grids of corresponding patches of one cross-source pair (None when no overlap)."""
    vg, pc = config.voxel_grid, config.patches
    base_voxel = config.source_preprocess.voxel_size_m
    if augment:  # density inconsistency: independent voxel sizes ~ U(0, 0.1) m
        voxels = rng.uniform(0.0, 0.1, size=2)
        voxels = np.maximum(voxels, 0.5 * base_voxel)
    else:
        voxels = (base_voxel, config.target_preprocess.voxel_size_m)
    source = preprocess_cloud(source, voxel_size_m=float(voxels[0]), max_points=120_000, rng=rng)
    target = preprocess_cloud(target, voxel_size_m=float(voxels[1]), max_points=120_000, rng=rng)
    if len(source) < 50 or len(target) < 50:
        return None
    source_in_target = apply_transform(source, T_target_source)
    tree = cKDTree(target)
    distances, nearest = tree.query(source_in_target, distance_upper_bound=POSITIVE_RADIUS_M)
    has_match = np.flatnonzero(np.isfinite(distances))
    if len(has_match) < 16:
        return None
    chosen = has_match[sample_keypoints(source[has_match], num_keypoints, method='fps', rng=rng)]
    source_centers = source[chosen]
    target_centers = target[nearest[chosen]]
    grids = []
    for cloud, centers in ((source, source_centers), (target, target_centers)):
        if augment:  # rotate the whole cloud: the LRF must absorb it
            R = random_rotation(rng)
            cloud, centers = cloud @ R.T, centers @ R.T
        grids.append(describe_keypoints(
            cloud, centers, radius_m=pc.radius_m, num_points=pc.num_points,
            num_radial=vg.num_radial, num_latitude=vg.num_latitude,
            num_longitude=vg.num_longitude, soft=vg.soft, normalization=vg.normalization,
            rng=rng).grids)
    return MinedPatches(grids[0], grids[1], source_in_target[chosen].astype(np.float32),
                        np.full(len(chosen), group, dtype=np.int64))


def simulated_pairs(seeds: Sequence[int], *, scenarios: Sequence[str]):
    """(source, target, T_target_source) from the simulator, cycling through the scenarios."""
    from vrhcf_core.sim import make_pair

    for i, seed in enumerate(seeds):
        scenario, difficulty = _scenario_of(i, scenarios)
        try:
            pair = make_pair(int(seed), scenario=scenario, difficulty=difficulty)
        except RuntimeError as exc:  # a room with no usable view: skip it, keep the rest
            LOGGER.warning('skipping training scene %d: %s', seed, exc)
            continue
        yield pair.source, pair.target, pair.T_target_source


def _scenario_of(index: int, scenarios: Sequence[str]) -> tuple[str, str]:
    """The i-th training pair cycles through the scenarios, then alternates easy / hard."""
    return scenarios[index % len(scenarios)], 'hard' if (index // len(scenarios)) % 2 else 'easy'


def partial_overlap_of(index: int, num_scenarios: int, share: float) -> bool:
    """Whether the i-th simulated training pair is drawn with partial overlap.

    Whole blocks of (scenarios x easy/hard) pairs are chosen, spread evenly, so every
    scenario and difficulty gets the same `share` (0 = none, 1 = all).
    """
    block = index // (2 * num_scenarios)
    return math.floor((block + 1) * share) > math.floor(block * share)


def _mine_simulated_one(job) -> MinedPatches | None:
    """Worker: simulate pair `index` (room `pair_seed`) and mine it with its own rng."""
    index, pair_seed, scenarios, config, num_keypoints, seed, augment, partial = job
    from vrhcf_core.sim import make_pair

    scenario, difficulty = _scenario_of(index, scenarios)
    share, overlap = partial
    overlap = overlap if partial_overlap_of(index, len(scenarios), share) else None
    try:
        pair = make_pair(int(pair_seed), scenario=scenario, difficulty=difficulty,
                         overlap=overlap)
    except RuntimeError as exc:  # a room with no usable view: skip it, keep the rest
        LOGGER.warning('skipping training scene %d: %s', pair_seed, exc)
        return None
    rng = np.random.default_rng((int(seed), int(pair_seed)))
    return mine_pair(pair.source, pair.target, pair.T_target_source, config,
                     num_keypoints=num_keypoints, rng=rng, augment=augment, group=index)


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def _run_jobs(worker, jobs: list, *, workers: int, desc: str, progress: bool) -> list:
    """worker(job) for every job, in `workers` spawned processes when > 1, in job order."""
    from concurrent.futures import ProcessPoolExecutor
    import multiprocessing

    from tqdm import tqdm

    bar = dict(total=len(jobs), desc=desc, disable=not progress, file=sys.stderr)
    if workers <= 1:
        return [worker(job) for job in tqdm(jobs, **bar)]
    context = multiprocessing.get_context('spawn')  # no forked torch / OpenMP state
    with ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker) as pool:
        return list(tqdm(pool.map(worker, jobs, chunksize=4), **bar))


def mine_simulated(seeds: Sequence[int], config: RegistrationConfig, *, scenarios: Sequence[str],
                   num_keypoints: int, seed: int, augment: bool, cache: Path | None = None,
                   workers: int = 1, progress: bool = True, partial_share: float = 0.0,
                   partial_overlap: tuple[float, float] = (0.1, 0.6)) -> MinedPatches:
    """Simulate and mine one pair per room seed, in `workers` processes (cached when given).

    Each pair draws from its own generator seeded by (seed, room seed), so the mined data does
    not depend on the number of workers; `group` is the pair's index in `seeds`. A
    `partial_share` of the pairs (`partial_overlap_of`) is drawn with
    `make_pair(..., overlap=partial_overlap)`; the others are the default (bench-like) pairs.
    """
    if not 0.0 <= partial_share <= 1.0:
        raise ValueError(f'partial_share must be in [0, 1], got {partial_share}')
    partial_overlap = check_overlap_range(partial_overlap, 'partial_overlap')
    if cache is not None and Path(cache).is_file():
        LOGGER.info('using cached patches %s', cache)
        return MinedPatches.load(Path(cache))
    jobs = [(i, s, tuple(scenarios), config, num_keypoints, seed, augment,
             (float(partial_share), partial_overlap)) for i, s in enumerate(seeds)]
    parts = _run_jobs(_mine_simulated_one, jobs, workers=workers, desc='mining simulated pairs',
                      progress=progress)
    return _collect(parts, cache)


@functools.lru_cache(maxsize=4)
def _scan_points(path: str) -> np.ndarray:
    return load_scan(Path(path))


def _mine_scan_one(job) -> MinedPatches | None:
    """Worker: build scan pair (path, variant, index) and mine it with its own rng."""
    group, path, variant, index, overlap, config, num_keypoints, seed, augment = job
    name = Path(path).stem
    if variant not in VARIANTS:  # e.g. 'lidar_unseen': a generator kept out of training
        raise ValueError(f'variant {variant!r} is not trained on; use one of {VARIANTS}')
    if scan_split(name) != 'train':  # never mine a held-out scan, whatever the caller passed
        raise ValueError(f'{path}: scan {name!r} is held out for evaluation; not mined')
    try:
        pair = make_scan_pair(_scan_points(path), name=name, variant=variant, index=index,
                              seed=seed, overlap=overlap)
    except RuntimeError as exc:  # e.g. an SfM-like variant of a sparse street scan
        LOGGER.warning('skipping scan pair %s/%s/%d: %s', name, variant, index, exc)
        return None
    rng = np.random.default_rng((int(seed), zlib.crc32(name.encode('utf-8')),
                                 VARIANTS.index(variant), int(index)))
    # street-scale pairs are mined at 1 / length_scale of their size: the preset's patches then
    # see them as the `outdoor` preset (every length x STREET_SCALE) does at full size
    scale = float(pair.meta.get('length_scale', 1.0))
    T = pair.T_target_source.copy()
    T[:3, 3] /= scale
    return mine_pair(pair.source / scale, pair.target / scale, T, config,
                     num_keypoints=num_keypoints, rng=rng, augment=augment, group=group)


def mine_scans(scans: Sequence[Path], config: RegistrationConfig, *, variants: Sequence[str],
               pairs_per_scan: int, overlap: tuple[float, float], num_keypoints: int,
               seed: int, augment: bool, first_index: int = 0, group_offset: int = 0,
               cache: Path | None = None, workers: int = 1,
               progress: bool = True) -> MinedPatches:
    """Mine `pairs_per_scan` real-scan-derived pairs per (scan, variant) (`make_scan_pair`
    indices first_index, first_index + 1, ...); only 'train'-split scans are accepted.

    Groups are numbered from `group_offset` so they do not collide with simulated pairs.
    """
    held = [Path(p).stem for p in scans if scan_split(Path(p).stem) != 'train']
    if held:
        raise ValueError(f'real training scans: {", ".join(held)} are held out for evaluation')
    if first_index + pairs_per_scan > VALIDATION_FIRST_INDEX:
        raise ValueError(f'real training pairs: indices {first_index}..'
                         f'{first_index + pairs_per_scan - 1} reach the validation split '
                         f'(from {VALIDATION_FIRST_INDEX}), which training must not read')
    if cache is not None and Path(cache).is_file():
        LOGGER.info('using cached patches %s', cache)
        return MinedPatches.load(Path(cache))
    overlap = check_overlap_range(overlap, 'real overlap')
    jobs = []
    for path in scans:
        for variant in variants:
            for index in range(first_index, first_index + pairs_per_scan):
                jobs.append((group_offset + len(jobs), str(path), variant, index, overlap,
                             config, num_keypoints, seed, augment))
    parts = _run_jobs(_mine_scan_one, jobs, workers=workers, desc='mining real-scan pairs',
                      progress=progress)
    return _collect(parts, cache)


def mine_patches(pairs, config: RegistrationConfig, *, num_keypoints: int, seed: int,
                 augment: bool, cache: Path | None = None,
                 progress: bool = True) -> MinedPatches:
    """Mine every pair (cached to `cache` .npz when given)."""
    from tqdm import tqdm

    if cache is not None and Path(cache).is_file():
        LOGGER.info('using cached patches %s', cache)
        return MinedPatches.load(Path(cache))
    rng = np.random.default_rng(seed)
    parts = []
    for group, (source, target, T) in enumerate(tqdm(pairs, desc='mining patches',
                                                     disable=not progress, file=sys.stderr)):
        mined = mine_pair(source, target, T, config, num_keypoints=num_keypoints, rng=rng,
                          augment=augment, group=group)
        parts.append(mined)
    return _collect(parts, cache)


def _collect(parts: Sequence[MinedPatches | None], cache: Path | None) -> MinedPatches:
    """One MinedPatches from the pairs that had overlap (None: skipped), cached when asked."""
    parts = [p for p in parts if p is not None]
    if not parts:
        raise ValueError('training data: no pair had overlapping patches to mine')
    patches = MinedPatches.concatenate(parts)
    if cache is not None:
        Path(cache).parent.mkdir(parents=True, exist_ok=True)
        patches.save(Path(cache))
    return patches
