"""The VRHCF pipeline: one entry point (`Registrar`) and one result type (`RegistrationResult`).

    result = Registrar(RegistrationConfig.preset('fast')).register(source, target)
    result.transformation  # (4, 4) T_target_source: maps source points into the target frame

Stages (each its own module, each configured by its own dataclass): preprocess -> keypoints (FPS)
-> patches -> LRF -> spherical voxels + MSN -> 3DCCN descriptors -> soft correspondences (SCG)
-> hierarchical correspondence filtering (HCF) -> weighted SVD or RANSAC -> optional ICP.

A registration that cannot be trusted is a result with `converged=False` and a `message`, never
an exception; only unusable input (wrong shape, nothing finite) raises `InputError`.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field
import logging
from pathlib import Path
import time
from typing import Optional, Union

import numpy as np
from scipy.spatial import cKDTree

from vrhcf_core.config import RegistrationConfig
from vrhcf_core.descriptors import DescriptorExtractor, describe_keypoints, resolve_device
from vrhcf_core.filtering import filter_correspondences
from vrhcf_core.keypoints import sample_keypoints
from vrhcf_core.matching import match_descriptors
from vrhcf_core.pose import count_inliers, ransac_pose, refine_icp, weighted_svd
from vrhcf_core.preprocess import InputError, preprocess_cloud, sanitize_points
from vrhcf_core.transforms import apply_transform

__all__ = ['InputError', 'Registrar', 'RegistrationResult', 'build_network', 'default_preset']

LOGGER = logging.getLogger(__name__)
MIN_POINTS = 16  # below this after preprocessing no patch statistics make sense
FITNESS_SAMPLE = 5000  # source points used to estimate the overlap fitness
ICP_MAX_POINTS = 10000  # ICP only polishes; a random subset is enough and bounds its time


@dataclass
class RegistrationResult:
    """Outcome of one registration. Higher `fitness`, `num_inliers`, `inlier_ratio` are better."""

    transformation: np.ndarray  # (4, 4) float64, T_target_source
    converged: bool
    fitness: float  # share of source points within overlap_threshold_m of the target
    inlier_rmse: float  # m, over inlier correspondences (lower is better)
    num_inliers: int  # correspondences consistent with the transformation
    num_correspondences: int
    correspondences: np.ndarray  # (C, 2) int64 [source keypoint idx, target keypoint idx]
    inlier_mask: np.ndarray  # (C,) bool
    source_keypoints: np.ndarray  # (Ks, 3) float32
    target_keypoints: np.ndarray  # (Kt, 3) float32
    scores: np.ndarray  # (C,) float32 correspondence scores from matching
    kept_mask: Optional[np.ndarray] = None  # (C,) bool, survived filtering (the final set)
    timings: dict = field(default_factory=dict)  # seconds per stage, 'feature', 'pose', 'total'
    message: str = ''
    preset: str = ''

    @property
    def inlier_ratio(self) -> float:
        return self.num_inliers / self.num_correspondences if self.num_correspondences else 0.0

    def summary(self) -> dict:
        return {
            'transformation': self.transformation.tolist(),
            'converged': bool(self.converged),
            'fitness': float(self.fitness),
            'inlier_rmse': float(self.inlier_rmse),
            'num_correspondences': int(self.num_correspondences),
            'num_inliers': int(self.num_inliers),
            'inlier_ratio': float(self.inlier_ratio),
            'timings': {k: float(v) for k, v in self.timings.items()},
            'message': self.message,
            'preset': self.preset,
        }


def default_preset() -> str:
    """'fast' when its trained weights are shipped, else 'handcrafted' (needs no weights)."""
    from vrhcf_core.weights import has_shipped_weights

    return 'fast' if has_shipped_weights('fast') else 'handcrafted'


def build_network(config: RegistrationConfig):
    """The 3DCCN for `config` (random initial weights; load weights separately)."""
    from vrhcf_core.network import CylindricalConvNet

    return CylindricalConvNet(grid=config.voxel_grid.grid,
                              channels_3d=config.network.channels_3d,
                              channels_2d=config.network.channels_2d,
                              descriptor_dim=config.network.descriptor_dim,
                              input_transform=config.network.input_transform,
                              pooling=config.network.pooling)


def _load_model(config: RegistrationConfig, weights: Optional[Union[str, Path]], device: str):
    from vrhcf_core.weights import WeightsError, load_weights, shipped_weights_path

    preset = config.weights_preset or config.name
    if weights is None:
        path = shipped_weights_path(preset)
        if not path.is_file():
            raise WeightsError(
                f'preset {preset!r} needs trained 3DCCN weights but none are shipped at {path}; '
                f'train them with `vrhcf train --preset {preset}` and pass --weights PATH, '
                f"or use the 'handcrafted' preset, which needs no weights")
    else:
        path = Path(weights)
    model = build_network(config)
    load_weights(model, path)
    LOGGER.info('loaded 3DCCN weights %s', path)
    return model.to(device).eval()


class Registrar:
    """Registers a source cloud to a target cloud with one fixed configuration.

    Construction loads the network weights once (the expensive part); `register` is then
    reentrant for sequential calls and deterministic for the configured seed.
    """

    def __init__(self, config: Optional[RegistrationConfig] = None, *, device: str = 'auto',
                 weights: Optional[Union[str, Path]] = None) -> None:
        self.config = config if config is not None else RegistrationConfig.preset(
            default_preset())
        self.device = resolve_device(device)
        model = None
        if self.config.descriptor.kind == 'network':
            model = _load_model(self.config, weights, self.device)
        self.extractor = DescriptorExtractor(model, device=self.device,
                                             batch_size=self.config.descriptor.batch_size)

    def warmup(self) -> None:
        """Register one synthetic room-sized pair, so lazy library initialisation (Open3D's
        registration pipeline, torch kernels) and the allocator's growth to working size happen
        now rather than during the first real pairs (a node's memory then stays flat)."""
        from dataclasses import replace

        from vrhcf_core.transforms import make_transform

        rng = np.random.default_rng(0)
        n = 6000
        room = [np.c_[rng.uniform(0, 4, n), rng.uniform(0, 4, n), np.zeros(n)],
                np.c_[np.zeros(n), rng.uniform(0, 4, n), rng.uniform(0, 2.5, n)],
                np.c_[rng.uniform(0, 4, n), np.zeros(n), rng.uniform(0, 2.5, n)]]
        for corner in ((1.0, 1.0), (2.5, 1.8), (1.5, 3.0)):  # boxes for some structure
            faces = rng.uniform(0, 0.6, (n // 3, 3)) + (*corner, 0.0)
            axis = rng.integers(0, 3, n // 3)
            faces[np.arange(n // 3), axis] = np.choose(axis, corner + (0.0,)) + 0.6 * rng.integers(
                0, 2, n // 3)
            room.append(faces)
        source = np.concatenate(room).astype(np.float32)  # (~24k, 3)
        T = make_transform(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
                           np.array([0.5, -0.3, 0.1]))
        target = apply_transform(source, T).astype(np.float32)
        kp = self.config.keypoints
        capped = min(kp.num_keypoints, 3000)  # the fast cap; bounds the paper-size preset
        warm = copy.copy(self)
        warm.config = replace(self.config, keypoints=replace(
            kp, num_keypoints=capped, min_keypoints=min(kp.min_keypoints, capped)))
        warm.register(source, target)

    def register(self, source: np.ndarray, target: np.ndarray) -> RegistrationResult:
        """Estimate T_target_source for source (N, 3) and target (M, 3) clouds in metres."""
        cfg = self.config
        rng = np.random.default_rng(cfg.seed)
        timings: dict[str, float] = {}
        start_total = time.perf_counter()

        start = time.perf_counter()
        source_raw = sanitize_points(source, name='source')
        target_raw = sanitize_points(target, name='target')
        source_pts = _preprocess(source_raw, cfg.source_preprocess, rng)  # (N', 3)
        target_pts = _preprocess(target_raw, cfg.target_preprocess, rng)  # (M', 3)
        timings['preprocess'] = time.perf_counter() - start
        if min(len(source_pts), len(target_pts)) < MIN_POINTS:
            return self._failed(timings, start_total,
                                f'too few points after preprocessing (source {len(source_pts)}, '
                                f'target {len(target_pts)}; need {MIN_POINTS})')

        start = time.perf_counter()
        kp = cfg.keypoints
        source_idx = sample_keypoints(source_pts, _keypoint_count(source_pts, kp),
                                      method=kp.method, rng=rng)
        target_idx = sample_keypoints(target_pts, _keypoint_count(target_pts, kp),
                                      method=kp.method, rng=rng)
        source_kp, target_kp = source_pts[source_idx], target_pts[target_idx]  # (Ks, 3), (Kt, 3)
        timings['keypoints'] = time.perf_counter() - start

        source_desc = self._describe(source_pts, source_kp, rng, timings)  # (Ks, D)
        target_desc = self._describe(target_pts, target_kp, rng, timings)  # (Kt, D)

        start = time.perf_counter()
        m = cfg.matching
        pairs, scores = match_descriptors(source_desc, target_desc, method=m.method,
                                          top_k=m.top_k or len(source_kp),
                                          temperature=m.temperature, device=self.device)
        timings['matching'] = time.perf_counter() - start
        corr_source, corr_target = source_kp[pairs[:, 0]], target_kp[pairs[:, 1]]  # (C, 3)

        start = time.perf_counter()
        f = cfg.filtering
        keep, weights = filter_correspondences(corr_source, corr_target, method=f.method,
                                               num_layers=f.num_layers, keep_ratio=f.keep_ratio,
                                               sigma_d_m=f.sigma_d_m)
        timings['filtering'] = time.perf_counter() - start
        kept_mask = np.zeros(len(pairs), dtype=bool)
        kept_mask[keep] = True

        start = time.perf_counter()
        T, message = self._estimate_pose(corr_source[keep], corr_target[keep], weights)
        timings['pose'] = time.perf_counter() - start

        target_tree = cKDTree(target_pts)
        # one fixed subset of the source scores every candidate transform (ICP's and the final)
        fitness_sample = _cap(source_pts, FITNESS_SAMPLE, rng)  # (<= FITNESS_SAMPLE, 3)
        threshold_m = cfg.acceptance.overlap_threshold_m
        fitness = None
        if cfg.pose.icp_refine and message == '':
            start = time.perf_counter()
            T, fitness = self._refine(source_pts, target_pts, T, target_tree, fitness_sample,
                                      rng)
            timings['refine'] = time.perf_counter() - start

        inlier_mask = count_inliers(corr_source, corr_target, T,
                                    threshold_m=cfg.pose.inlier_threshold_m)
        num_inliers = int(inlier_mask.sum())
        residuals = np.linalg.norm(apply_transform(corr_source[inlier_mask], T)
                                   - corr_target[inlier_mask], axis=1)
        rmse = float(np.sqrt(np.mean(residuals ** 2))) if num_inliers else float('inf')
        if fitness is None:
            fitness = _overlap(fitness_sample, target_tree, T, threshold_m)

        acc = cfg.acceptance
        ratio = num_inliers / max(len(pairs), 1)
        if message == '' and num_inliers < acc.min_inliers:
            message = f'only {num_inliers} consistent correspondences (need {acc.min_inliers})'
        elif message == '' and ratio < acc.min_inlier_ratio:
            message = f'inlier ratio {ratio:.3f} below {acc.min_inlier_ratio:.3f}'
        elif message == '' and fitness < acc.min_fitness:
            message = (f'fitness {fitness:.3f} below {acc.min_fitness:.3f}: the aligned source '
                       f'does not lie on the target')
        timings['total'] = time.perf_counter() - start_total
        _derived_timings(timings)
        return RegistrationResult(
            transformation=T, converged=message == '', fitness=fitness, inlier_rmse=rmse,
            num_inliers=num_inliers, num_correspondences=len(pairs), correspondences=pairs,
            inlier_mask=inlier_mask, source_keypoints=source_kp, target_keypoints=target_kp,
            scores=scores, kept_mask=kept_mask, timings=timings, message=message,
            preset=cfg.name)

    def _describe(self, points, centers, rng, timings) -> np.ndarray:
        vg, pc = self.config.voxel_grid, self.config.patches
        spherical = describe_keypoints(points, centers, radius_m=pc.radius_m,
                                       num_points=pc.num_points, num_radial=vg.num_radial,
                                       num_latitude=vg.num_latitude,
                                       num_longitude=vg.num_longitude, soft=vg.soft,
                                       normalization=vg.normalization, rng=rng)
        for key, value in spherical.timings.items():
            timings[key] = timings.get(key, 0.0) + value
        start = time.perf_counter()
        descriptors = self.extractor(spherical.grids)
        timings['descriptor'] = timings.get('descriptor', 0.0) + time.perf_counter() - start
        return descriptors

    def _estimate_pose(self, source: np.ndarray, target: np.ndarray,
                       weights: np.ndarray) -> tuple[np.ndarray, str]:
        pose = self.config.pose
        if len(source) < 3:
            return np.eye(4), f'only {len(source)} correspondences survived filtering (need 3)'
        try:
            if pose.method == 'ransac':
                T, _ = ransac_pose(source, target,
                                   max_correspondence_distance=pose.inlier_threshold_m,
                                   max_iterations=pose.ransac_max_iterations,
                                   confidence=pose.ransac_confidence, seed=self.config.seed)
            else:
                T = weighted_svd(source, target, weights)
        except ValueError as exc:  # degenerate geometry (collinear, zero weights)
            return np.eye(4), f'pose estimation failed: {exc}'
        if not np.all(np.isfinite(T)):
            return np.eye(4), 'pose estimation produced a non-finite transform'
        return T, ''

    def _refine(self, source_pts, target_pts, T, target_tree, fitness_sample,
                rng) -> tuple[np.ndarray, float]:
        """ICP-polished T (or T itself when ICP loses overlap) and that transform's fitness."""
        pose, acc = self.config.pose, self.config.acceptance
        refined, _, _ = refine_icp(_cap(source_pts, ICP_MAX_POINTS, rng),
                                   _cap(target_pts, ICP_MAX_POINTS, rng), T,
                                   max_correspondence_distance=pose.icp_max_correspondence_distance_m,
                                   max_iterations=pose.icp_max_iterations)
        # ICP only polishes: keep it when it does not lose overlap (it can slide on planes).
        before = _overlap(fitness_sample, target_tree, T, acc.overlap_threshold_m)
        after = _overlap(fitness_sample, target_tree, refined, acc.overlap_threshold_m)
        return (refined, after) if after >= before else (T, before)

    def _failed(self, timings, start_total, message) -> RegistrationResult:
        timings['total'] = time.perf_counter() - start_total
        _derived_timings(timings)
        empty3 = np.zeros((0, 3), dtype=np.float32)
        return RegistrationResult(
            transformation=np.eye(4), converged=False, fitness=0.0, inlier_rmse=float('inf'),
            num_inliers=0, num_correspondences=0, correspondences=np.zeros((0, 2), np.int64),
            inlier_mask=np.zeros(0, bool), source_keypoints=empty3, target_keypoints=empty3,
            scores=np.zeros(0, np.float32), kept_mask=np.zeros(0, bool), timings=timings,
            message=message,
            preset=self.config.name)


def _preprocess(points: np.ndarray, cfg, rng) -> np.ndarray:
    return preprocess_cloud(points, voxel_size_m=cfg.voxel_size_m, min_range_m=cfg.min_range_m,
                            max_range_m=cfg.max_range_m, crop_min=cfg.crop_min,
                            crop_max=cfg.crop_max, max_points=cfg.max_points, rng=rng)


def _keypoint_count(points: np.ndarray, cfg) -> int:
    if cfg.spacing_m <= 0.0:
        return cfg.num_keypoints
    occupied = len(np.unique(np.floor(points / cfg.spacing_m).astype(np.int64), axis=0))
    return int(np.clip(occupied, cfg.min_keypoints, cfg.num_keypoints))


def _cap(points: np.ndarray, limit: int, rng) -> np.ndarray:
    if len(points) <= limit:
        return points
    return points[rng.choice(len(points), limit, replace=False)]


def _overlap(sample, target_tree, T, threshold_m) -> float:
    """Share of the source points `sample` (S, 3) within threshold_m of the target under T."""
    distances, _ = target_tree.query(apply_transform(sample, T), k=1,
                                     distance_upper_bound=threshold_m)
    return float(np.mean(np.isfinite(distances)))


def _derived_timings(timings: dict) -> None:
    """The paper's runtime split: 'feature' (up to descriptors) and 'pose' (matching onwards)."""
    feature = ('preprocess', 'keypoints', 'patches', 'lrf', 'voxelize', 'descriptor')
    pose = ('matching', 'filtering', 'pose', 'refine')
    timings['feature_total'] = sum(timings.get(k, 0.0) for k in feature)
    timings['pose_total'] = sum(timings.get(k, 0.0) for k in pose)
