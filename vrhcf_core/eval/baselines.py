"""Baseline methods behind the same interface as `Registrar`: `register(source, target)`.

FPFH + RANSAC and FPFH + FGR (Open3D's pipelines.registration) and point-to-point ICP from the
identity, so that every benchmark figure compares methods on identical pairs in one run. Their
results are judged by the same gate as the registrar's (vrhcf_core/scoring.py), with the fast
preset's confidence model (fitted on VRHCF results: for baselines it is a reference, not a
calibration).
"""
from __future__ import annotations

import functools
import time

import numpy as np
from scipy.spatial import cKDTree

from vrhcf_core.config import AcceptanceConfig
from vrhcf_core.preprocess import sanitize_points
from vrhcf_core.registrar import FITNESS_SAMPLE, RegistrationResult
from vrhcf_core.scoring import (
    compute_evidence,
    confidence_model_path,
    inlier_mask,
    judge,
    load_confidence_model,
)

__all__ = ['FpfhFgr', 'FpfhRansac', 'IcpFromIdentity', 'make_method', 'parse_vrhcf_spec']


def _to_o3d(points: np.ndarray):
    import open3d as o3d

    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(points.astype(np.float64))
    return cloud


def _fpfh(points: np.ndarray, voxel_size_m: float):
    """Downsample, estimate normals and compute FPFH (Open3D's tutorial radii: 2x and 5x voxel)."""
    import open3d as o3d

    down = _to_o3d(points).voxel_down_sample(voxel_size_m)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel_size_m,
                                                               max_nn=30))
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel_size_m, max_nn=100))
    return down, feature


class _Baseline:
    name = 'baseline'
    device = 'cpu'

    def __init__(self, *, voxel_size_m: float = 0.05, seed: int = 0) -> None:
        if voxel_size_m <= 0:
            raise ValueError(f'voxel_size_m: must be > 0, got {voxel_size_m}')
        self.voxel_size_m = voxel_size_m
        self.seed = seed

    def register(self, source: np.ndarray, target: np.ndarray) -> RegistrationResult:
        import open3d as o3d

        o3d.utility.random.seed(self.seed)
        source = sanitize_points(source, name='source')
        target = sanitize_points(target, name='target')
        start = time.perf_counter()
        T, corr, timings = self._estimate(source, target)
        timings['total'] = time.perf_counter() - start
        return _result(source, target, T, corr, timings, self.name, 2 * self.voxel_size_m)

    def _estimate(self, source, target):
        raise NotImplementedError


class _FpfhBaseline(_Baseline):
    """FPFH on both clouds, then `_match` (a global registration over the features)."""

    def _estimate(self, source, target):
        start = time.perf_counter()
        source_down, source_f = _fpfh(source, self.voxel_size_m)
        target_down, target_f = _fpfh(target, self.voxel_size_m)
        feature = time.perf_counter() - start
        start = time.perf_counter()
        out = self._match(source_down, target_down, source_f, target_f)
        pose = time.perf_counter() - start
        corr = _corr_points(source_down, target_down, out.correspondence_set)
        return np.asarray(out.transformation), corr, {'feature_total': feature,
                                                      'pose_total': pose}

    def _match(self, source_down, target_down, source_f, target_f):
        raise NotImplementedError


class FpfhRansac(_FpfhBaseline):
    """FPFH features, mutual feature matching and RANSAC (Open3D)."""

    name = 'fpfh-ransac'

    def _match(self, source_down, target_down, source_f, target_f):
        import open3d as o3d

        reg = o3d.pipelines.registration
        distance = 1.5 * self.voxel_size_m
        return reg.registration_ransac_based_on_feature_matching(
            source_down, target_down, source_f, target_f, True, distance,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
             reg.CorrespondenceCheckerBasedOnDistance(distance)],
            reg.RANSACConvergenceCriteria(100000, 0.999))


class FpfhFgr(_FpfhBaseline):
    """FPFH features and Fast Global Registration (Open3D)."""

    name = 'fpfh-fgr'

    def _match(self, source_down, target_down, source_f, target_f):
        import open3d as o3d

        reg = o3d.pipelines.registration
        return reg.registration_fgr_based_on_feature_matching(
            source_down, target_down, source_f, target_f,
            reg.FastGlobalRegistrationOption(
                maximum_correspondence_distance=0.5 * self.voxel_size_m))


class IcpFromIdentity(_Baseline):
    """Point-to-point ICP started at the identity (what a local method does with no guess)."""

    name = 'icp'

    def _estimate(self, source, target):
        import open3d as o3d

        reg = o3d.pipelines.registration
        start = time.perf_counter()
        source_down = _to_o3d(source).voxel_down_sample(self.voxel_size_m)
        target_down = _to_o3d(target).voxel_down_sample(self.voxel_size_m)
        out = reg.registration_icp(source_down, target_down, 4 * self.voxel_size_m, np.eye(4),
                                   reg.TransformationEstimationPointToPoint(),
                                   reg.ICPConvergenceCriteria(max_iteration=50))
        pose = time.perf_counter() - start
        corr = _corr_points(source_down, target_down, out.correspondence_set)
        return np.asarray(out.transformation), corr, {'feature_total': 0.0, 'pose_total': pose}


def _corr_points(source_down, target_down, correspondence_set):
    corr = np.asarray(correspondence_set, dtype=np.int64).reshape(-1, 2)
    return (np.asarray(source_down.points, dtype=np.float32)[corr[:, 0]],
            np.asarray(target_down.points, dtype=np.float32)[corr[:, 1]])


def _result(source, target, T, corr, timings, name, threshold_m) -> RegistrationResult:
    """A baseline's pose judged like the registrar's: the same evidence, model and gate."""
    corr_source, corr_target = corr  # (C, 3) each
    count = len(corr_source)
    T = np.asarray(T, dtype=np.float64)
    rng = np.random.default_rng(0)
    acceptance = AcceptanceConfig()
    source_sample = _cap(source, FITNESS_SAMPLE, rng)  # (<= FITNESS_SAMPLE, 3)
    target_sample = _cap(target, FITNESS_SAMPLE, rng)
    evidence = compute_evidence(
        T, corr_source, corr_target, source_keypoints=corr_source, target_keypoints=corr_target,
        source_sample=source_sample, target_sample=target_sample, target_tree=cKDTree(target),
        inlier_threshold_m=threshold_m, overlap_threshold_m=acceptance.overlap_threshold_m,
        second_inliers=0, rng=rng)
    model = _confidence_model()
    confidence = model.predict(evidence.features()) if model is not None else 0.0
    verdict = judge(num_inliers=evidence.num_inliers, num_correspondences=count,
                    confidence=confidence, acceptance=acceptance)
    return RegistrationResult(
        transformation=T, converged=verdict.accepted, fitness=evidence.fitness,
        inlier_rmse=evidence.inlier_rmse_m, num_inliers=evidence.num_inliers,
        num_correspondences=count,
        correspondences=np.stack([np.arange(count), np.arange(count)], axis=1),
        inlier_mask=inlier_mask(corr_source, corr_target, T, threshold_m=threshold_m),
        source_keypoints=corr_source, target_keypoints=corr_target,
        scores=np.ones(count, np.float32), kept_mask=np.ones(count, bool), timings=timings,
        message=verdict.message, preset=name, confidence=confidence, reason=verdict.reason,
        transformation_before_refine=T, evidence=evidence)


def _cap(points: np.ndarray, limit: int, rng: np.random.Generator) -> np.ndarray:
    return points if len(points) <= limit else points[rng.choice(len(points), limit,
                                                                 replace=False)]


@functools.lru_cache(maxsize=1)
def _confidence_model():
    path = confidence_model_path('fast')
    return load_confidence_model(path) if path.is_file() else None


BASELINES = {'fpfh-ransac': FpfhRansac, 'fpfh-fgr': FpfhFgr, 'icp': IcpFromIdentity}


def _split_top_level(spec: str) -> list[str]:
    """`spec` split at the commas outside brackets: 'vrhcf:fast,patches.scales=(1, 2)' gives
    ['vrhcf:fast', 'patches.scales=(1, 2)']."""
    parts, depth, start = [], 0, 0
    for index, char in enumerate(spec):
        if char in '([{':
            depth += 1
        elif char in ')]}':
            depth = max(depth - 1, 0)
        elif char == ',' and depth == 0:
            parts.append(spec[start:index])
            start = index + 1
    parts.append(spec[start:])
    return parts


def parse_vrhcf_spec(spec: str, *, seed: int = 0):
    """'vrhcf[:preset][,stage.field=value ...]' -> RegistrationConfig.

    The overrides change one field of one stage each, e.g.
    ``vrhcf:fast,keypoints.num_keypoints=1500`` or ``vrhcf:fast,patches.scales=(1, 2)`` (values
    parsed as Python literals, else kept as strings; commas inside brackets belong to the
    value), so a sweep is a list of method names that the reports keep apart.
    """
    import ast

    from vrhcf_core.config import ConfigError, RegistrationConfig
    from vrhcf_core.registrar import default_preset

    head, *assignments = _split_top_level(spec)
    preset = head.split(':', 1)[1] if ':' in head else default_preset()
    cfg = RegistrationConfig.preset(preset, seed=seed)
    stages: dict[str, dict] = {}
    for assignment in assignments:
        key, sep, text = assignment.partition('=')
        stage, dot, field_name = key.strip().partition('.')
        if not sep or not dot or not hasattr(cfg, stage) or not hasattr(getattr(cfg, stage),
                                                                        field_name):
            raise ValueError(f'method {spec!r}: {assignment!r} is not stage.field=value for a '
                             f'field of RegistrationConfig')
        try:
            value = ast.literal_eval(text.strip())
        except (ValueError, SyntaxError):
            value = text.strip()
        stages.setdefault(stage, {})[field_name] = value
    try:
        return cfg.with_stage(**stages) if stages else cfg
    except (ConfigError, TypeError) as exc:
        raise ValueError(f'method {spec!r}: {exc}') from exc


def make_method(spec: str, *, device: str = 'auto', weights=None, voxel_size_m: float = 0.05,
                seed: int = 0, config=None):
    """'vrhcf[:preset][,stage.field=value ...]' -> Registrar (`parse_vrhcf_spec`);
    'fpfh-ransac' | 'fpfh-fgr' | 'icp' -> a baseline."""
    if spec.startswith('vrhcf'):
        from vrhcf_core.registrar import Registrar

        cfg = config or parse_vrhcf_spec(spec, seed=seed)
        return Registrar(cfg, device=device, weights=weights)
    if spec not in BASELINES:
        raise ValueError(f'method: unknown {spec!r}; use vrhcf[:preset] or one of '
                         f'{sorted(BASELINES)}')
    return BASELINES[spec](voxel_size_m=voxel_size_m, seed=seed)
