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
from dataclasses import dataclass, field, replace
import logging
import math
from pathlib import Path
import time

import numpy as np
from scipy.spatial import cKDTree

from vrhcf_core.concurrency import HelperThread, SharedBatches, side_threads, with_threads
from vrhcf_core.config import AcceptanceConfig, RegistrationConfig
from vrhcf_core.descriptors import (
    DescriptorExtractor,
    describe_fpfh,
    grids_from_config,
    resolve_device,
)
from vrhcf_core.filtering import filter_from_config
from vrhcf_core.keypoints import keypoints_from_config
from vrhcf_core.matching import match_from_config
from vrhcf_core.network import network_for
from vrhcf_core.pose import pose_from_config, refine_icp, weighted_svd
from vrhcf_core.preprocess import InputError, preprocess_cloud, voxel_downsample
from vrhcf_core.scoring import (
    ConfidenceModel,
    Evidence,
    compute_evidence,
    confidence_model_path,
    fitness,
    inlier_mask,
    judge,
    load_confidence_model,
)
from vrhcf_core.structure import refine_on_structure
from vrhcf_core.transforms import apply_transform, make_transform

__all__ = ['CloudFeatures', 'InputError', 'Registrar', 'RegistrationResult', 'default_preset',
           'refine_from_initial_guess', 'synthetic_room_pair']

LOGGER = logging.getLogger(__name__)
MIN_POINTS = 16  # below this after preprocessing no patch statistics make sense
FITNESS_SAMPLE = 5000  # source points used to estimate the overlap fitness
ICP_MAX_POINTS = 10000  # ICP only polishes; a random subset is enough and bounds its time


SIDES = ('source', 'target')


@dataclass
class CloudFeatures:
    """One cloud, preprocessed and described: what `Registrar.describe` returns."""

    side: str  # 'source' | 'target' (each side has its own preprocessing)
    points: np.ndarray  # (N, 3) float32 after preprocessing
    keypoints: np.ndarray  # (K, 3) float32
    descriptors: np.ndarray  # (K, D) float32, L2-normalized
    sample: np.ndarray  # (S, 3) fixed subset of points that scores candidate poses
    timings: dict = field(default_factory=dict)  # seconds of preprocess .. descriptor
    _tree: cKDTree | None = field(default=None, repr=False)
    # (N'', 3) float32 at pose.structure_voxel_m, with pose.structure_refine (else None)
    structure: np.ndarray | None = field(default=None, repr=False)

    @property
    def tree(self) -> cKDTree:
        """KD-tree of `points`, built once on first use (cached with the features)."""
        if self._tree is None:
            self._tree = cKDTree(self.points)
        return self._tree


@dataclass
class RegistrationResult:
    """Outcome of one registration. Higher `fitness`, `num_inliers`, `inlier_ratio` are better."""

    transformation: np.ndarray  # (4, 4) float64, T_target_source
    converged: bool
    # fitness, inlier_rmse, num_inliers, inlier_mask, confidence and evidence are those of the
    # pose the verdict judged: `transformation`, or with pose.structure_refine the pose before
    # that last polish (see Registrar.register_features)
    fitness: float  # share of source points within overlap_threshold_m of the target
    inlier_rmse: float  # m, over inlier correspondences (lower is better)
    num_inliers: int  # correspondences consistent with the transformation
    num_correspondences: int
    correspondences: np.ndarray  # (C, 2) int64 [source keypoint idx, target keypoint idx]
    inlier_mask: np.ndarray  # (C,) bool
    source_keypoints: np.ndarray  # (Ks, 3) float32
    target_keypoints: np.ndarray  # (Kt, 3) float32
    scores: np.ndarray  # (C,) float32 correspondence scores from matching
    kept_mask: np.ndarray | None = None  # (C,) bool, survived filtering (the final set)
    timings: dict = field(default_factory=dict)  # s per stage; feature_total, pose_total, total
    message: str = ''
    preset: str = ''
    confidence: float = 0.0  # calibrated probability that the pose is right (higher is better)
    reason: str = ''  # '' when converged, else a key of vrhcf_core.scoring.REASONS
    transformation_before_refine: np.ndarray | None = None  # (4, 4) pose before ICP
    evidence: Evidence | None = None  # what confidence and the verdict were computed from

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
            'confidence': float(self.confidence),
            'reason': self.reason,
            'evidence': self.evidence.to_dict() if self.evidence is not None else None,
        }


def default_preset(device: str = 'auto') -> str:
    """The preset a user gets without naming one, chosen for this machine.

    - 'fast' on a GPU, or where its network runs as its bf16 twin (the precision probe of
      `vrhcf_core.inference` measured bf16 faster than float32 on this CPU: bf16 / AMX units);
    - 'lite' where float32 is all this CPU runs fast: `fast` with the network distilled from
      it at a third of its float32 cost (same grids, matching, filtering and verdict), run as
      its int8 twin where a registrar's probe measures that faster (AVX2 CPUs);
    - 'handcrafted' when no trained weights are shipped (it needs none).

    The decision is logged once; `vrhcf info` and every result's `preset` name it. Naming a
    preset (`--preset`, the node's `preset`) overrides it.
    """
    from vrhcf_core.weights import has_shipped_weights

    if not has_shipped_weights('fast'):
        return 'handcrafted'
    if not has_shipped_weights('lite') or resolve_device(device) != 'cpu':
        return 'fast'
    from vrhcf_core.inference import network_precision
    from vrhcf_core.network import network_for

    precision = network_precision(network_for(RegistrationConfig.preset('fast')).eval())
    name = 'fast' if precision == 'bf16' else 'lite'
    if name not in _DEFAULT_LOGGED:
        _DEFAULT_LOGGED.add(name)
        LOGGER.info("default preset: %s (fast's network runs in %s on this CPU)", name,
                    precision)
    return name


_DEFAULT_LOGGED: set[str] = set()


def _load_model(config: RegistrationConfig, weights: str | Path | None, device: str):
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
    model = network_for(config)
    load_weights(model, path)
    LOGGER.info('loaded 3DCCN weights %s', path)
    return model.to(device).eval()


def _load_confidence(config: RegistrationConfig) -> ConfidenceModel | None:
    """The configured confidence model, else the one shipped for the preset, else the one
    shipped for its weights' preset (a preset made with `config.scaled` judges with its weights'
    model until it has its own: its evidence is relative to its scaled thresholds); None when
    there is none: the preset refuses to judge and every result is rejected, since a model
    calibrated on other weights' evidence would not be calibrated."""
    if config.acceptance.confidence_model:
        return load_confidence_model(config.acceptance.confidence_model)
    for preset in dict.fromkeys(p for p in (config.name, config.weights_preset) if p):
        path = confidence_model_path(preset)
        if path.is_file():
            return load_confidence_model(path)
    path = confidence_model_path(config.weights_preset or config.name)
    LOGGER.warning('no confidence model for preset %r (%s is not shipped): every result is '
                   'rejected until one is fitted with `vrhcf fit-confidence --preset %s` or '
                   'given as acceptance.confidence_model', config.name, path.name, config.name)
    return None


class Registrar:
    """Registers a source cloud to a target cloud with one fixed configuration.

    Construction loads the network weights once (the expensive part); `register` is then
    reentrant for sequential calls and deterministic for the configured seed.
    """

    def __init__(self, config: RegistrationConfig | None = None, *, device: str = 'auto',
                 weights: str | Path | None = None) -> None:
        self.config = config if config is not None else RegistrationConfig.preset(
            default_preset(device))
        self.device = resolve_device(device)
        model = None
        if self.config.descriptor.kind == 'network':
            model = _load_model(self.config, weights, self.device)
        self.extractor = DescriptorExtractor(model, device=self.device,
                                             batch_size=self.config.descriptor.batch_size,
                                             precision=self.config.descriptor.precision,
                                             calibration=self.calibration_grids)
        self.confidence_model = _load_confidence(self.config)
        self._helper = HelperThread('vrhcf-describe')  # `register`'s helper thread

    @property
    def acceptance(self) -> AcceptanceConfig:
        """The acceptance in force; `set_acceptance` replaces it for later registrations."""
        return self.config.acceptance

    def set_acceptance(self, acceptance: AcceptanceConfig) -> None:
        """Use `acceptance` from the next `register` call on (one attribute swap, so a call in
        progress on another thread finishes with the configuration it started with)."""
        if not isinstance(acceptance, AcceptanceConfig):
            raise TypeError(f'acceptance: expected AcceptanceConfig, got '
                            f'{type(acceptance).__name__}')
        self.config = replace(self.config, acceptance=acceptance)

    def warmup(self) -> None:
        """Register one synthetic room-sized pair, so lazy library initialisation (Open3D's
        registration pipeline, torch kernels) and the allocator's growth to working size happen
        now rather than during the first real pairs (a node's memory then stays flat)."""
        source, target, _ = synthetic_room_pair()
        kp = self.config.keypoints
        capped = min(kp.num_keypoints, 3000)  # the fast cap; bounds the paper-size preset
        self._helper.start()  # the copy below shares the helper thread
        warm = copy.copy(self)
        warm.config = replace(self.config, keypoints=replace(
            kp, num_keypoints=capped, min_keypoints=min(kp.min_keypoints, capped)))
        warm.register(source, target)

    def grids(self, points: np.ndarray, *, side: str) -> np.ndarray:
        """The normalized spherical grids (S x K, R, Lat, Lon) float32 that `describe(points,
        side=side)` gives the network, without running it (S = len(patches.scales), the
        scales' grids one after the other)."""
        grids = []

        def keep(side_grids: np.ndarray) -> np.ndarray:  # the network, not run
            grids.append(np.asarray(side_grids, dtype=np.float32))
            dim = getattr(self.extractor.model, 'descriptor_dim', 1)
            return np.zeros((len(side_grids), dim), np.float32)

        self._describe_side(points, side, keep)
        if not grids:  # too few points for any keypoint
            vg = self.config.voxel_grid
            return np.zeros((0, vg.num_radial, vg.num_latitude, vg.num_longitude), np.float32)
        return np.concatenate(grids)

    def calibration_grids(self) -> np.ndarray:
        """The normalized grids (N, R, Lat, Lon) of both sides of the synthetic room pair
        (`synthetic_room_pair`) through this configuration's geometry: what an int8 network's
        activation scales are measured on (`vrhcf_core.inference.QuantizedInferenceNet`), the
        same for every run of one configuration."""
        source, target, _ = synthetic_room_pair()
        return np.concatenate([self.grids(source, side='source'),
                               self.grids(target, side='target')])

    def describe(self, points: np.ndarray, *, side: str) -> CloudFeatures:
        """Preprocess one cloud and describe its keypoints (the per-cloud half of `register`).

        `side` ('source' | 'target') picks that side's preprocessing. The result depends only on
        the cloud, the configuration and the seed, so a caller that pairs one cloud with several
        others (a 10 Hz LiDAR against a 30 Hz camera) computes it once and passes it to
        `register_features`.
        """
        return self._describe_side(points, side, self.extractor)

    def _describe_side(self, points: np.ndarray, side: str, network) -> CloudFeatures:
        """`describe`, the grids' descriptors from ``network(grids)``."""
        if side not in SIDES:
            raise ValueError(f'side: must be one of {SIDES}, got {side!r}')
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, SIDES.index(side)])  # one stream per side
        timings: dict[str, float] = {}
        start = time.perf_counter()
        preprocess = cfg.source_preprocess if side == 'source' else cfg.target_preprocess
        cloud = _preprocess(points, preprocess, rng, side)  # (N', 3), sanitized as `side`
        timings['preprocess'] = time.perf_counter() - start
        if len(cloud) < MIN_POINTS:
            empty = np.zeros((0, 3), np.float32)
            return CloudFeatures(side, cloud, empty, np.zeros((0, 1), np.float32), cloud,
                                 timings)
        start = time.perf_counter()
        idx = keypoints_from_config(cloud, cfg.keypoints, rng=rng)
        keypoints = cloud[idx]  # (K, 3)
        timings['keypoints'] = time.perf_counter() - start
        descriptors = self._describe(cloud, keypoints, rng, timings, network,
                                     voxel_m=preprocess.voxel_size_m)  # (K, D)
        sample = _cap(cloud, FITNESS_SAMPLE, rng)  # (<= FITNESS_SAMPLE, 3) scores every pose
        # the pair half searches the target's KD-tree: built here, in the side's own thread
        tree = cKDTree(cloud) if side == 'target' else None
        structure = None
        if cfg.pose.structure_refine:  # the structure stage's own, finer cloud
            start = time.perf_counter()
            structure = _preprocess(points, replace(
                preprocess, voxel_size_m=cfg.pose.structure_voxel_m, max_points=0), rng, side)
            timings['preprocess'] += time.perf_counter() - start
        return CloudFeatures(side, cloud, keypoints, descriptors, sample, timings, _tree=tree,
                             structure=structure)

    def register(self, source: np.ndarray, target: np.ndarray) -> RegistrationResult:
        """Estimate T_target_source for source (N, 3) and target (M, 3) clouds in metres.

        The two clouds are described at once, the target in a helper thread: each side's
        geometric stages (numpy, one core) and then its network (torch). Whichever side is
        through its geometry first runs its network while the other still works on its own;
        with the sides in turn (the network after both geometries) registrations on held-out
        real pairs took 35 ms longer at the median on this project's 2-core CPU. Each side
        runs torch on half the caller's torch threads (at least 1), so the two together use
        what the caller allows; the pair half runs on all of them. The network's batches of
        both sides go to whichever of the two threads is free: a camera view often has twice
        the keypoints of its LiDAR partner, and the thread done first would otherwise wait
        (`vrhcf_core.concurrency`). Each side draws from its own random stream, so the result
        is the same as `register_features(describe(source), describe(target))`.
        """
        start_total = time.perf_counter()
        threads = side_threads()
        network = SharedBatches(self.extractor, sides=len(SIDES))
        # the source's error wins, as when the sides ran in turn; then the target's, if any
        source_features, target_features = self._helper.beside(
            threads, lambda: network.side(self._describe_side, target, 'target'),
            lambda: with_threads(threads, network.side, self._describe_side, source, 'source'))
        return self.register_features(source_features, target_features, start_time=start_total)

    def register_features(self, source: CloudFeatures, target: CloudFeatures, *,
                          start_time: float | None = None) -> RegistrationResult:
        """The pair half of `register`: matching, filtering, pose, refinement and the verdict.

        `timings` counts the clouds' own description time too (it was spent for this result,
        even when a cache computed it earlier)."""
        if (source.side, target.side) != ('source', 'target'):
            raise ValueError(f'register_features: expected source and target features, got '
                             f'{source.side} and {target.side}')
        cfg = self.config  # one snapshot: set_acceptance on another thread affects the next call
        start_total = time.perf_counter() if start_time is None else start_time
        rng = np.random.default_rng([cfg.seed, len(SIDES)])
        timings: dict[str, float] = {}
        for features in (source, target):
            for key, value in features.timings.items():
                timings[key] = timings.get(key, 0.0) + value
        source_pts, target_pts = source.points, target.points
        if min(len(source.keypoints), len(target.keypoints)) == 0:
            return self._failed(timings, start_total,
                                f'too few points after preprocessing (source {len(source_pts)}, '
                                f'target {len(target_pts)}; need {MIN_POINTS})',
                                'too_few_points')
        source_kp, target_kp = source.keypoints, target.keypoints  # (Ks, 3), (Kt, 3)
        source_desc, target_desc = source.descriptors, target.descriptors  # (Ks, D), (Kt, D)

        start = time.perf_counter()
        pairs, scores = match_from_config(source_desc, target_desc, cfg.matching,
                                          device=self.device)
        timings['matching'] = time.perf_counter() - start
        corr_source, corr_target = source_kp[pairs[:, 0]], target_kp[pairs[:, 1]]  # (C, 3)

        start = time.perf_counter()
        keep, weights = filter_from_config(corr_source, corr_target, cfg.filtering,
                                           device=self.device)
        timings['filtering'] = time.perf_counter() - start
        kept_mask = np.zeros(len(pairs), dtype=bool)
        kept_mask[keep] = True

        start = time.perf_counter()
        T, message = self._estimate_pose(corr_source[keep], corr_target[keep], weights)
        timings['pose'] = time.perf_counter() - start
        T_before_refine = T

        target_tree = target.tree
        # one fixed subset of each cloud scores every candidate transform (ICP's and the final)
        source_sample, target_sample = source.sample, target.sample
        if cfg.pose.icp_refine and message == '':
            start = time.perf_counter()
            T = self._refine(source_pts, target_pts, T, target_tree, source_sample, rng)
            timings['refine'] = time.perf_counter() - start
        # The verdict judges this pose: the structure refinement below polishes it on the
        # surfaces (and is not taken where it loses fitness), but it polishes a wrong pose as
        # well, so its fitness no longer tells a right pose from a wrong one (a half-turned
        # street scan refined onto its own surfaces was accepted at 0.96 by a model fitted on
        # refined poses; MODEL_CARD.md, "Structure refinement on street pairs").
        T_judged = T
        if cfg.pose.structure_refine and message == '':  # vrhcf_core/structure.py
            start = time.perf_counter()
            pose = cfg.pose
            T, _ = refine_on_structure(
                source.structure if source.structure is not None else source_pts,
                target.structure if target.structure is not None else target_pts, T,
                max_correspondence_distance=pose.icp_max_correspondence_distance_m,
                max_iterations=pose.icp_max_iterations, ground_plane=pose.ground_plane,
                ground_distance_m=pose.ground_plane_distance_m,
                rng=np.random.default_rng([cfg.seed, len(SIDES) + 2]))
            timings['refine'] = timings.get('refine', 0.0) + time.perf_counter() - start

        start = time.perf_counter()
        # the rival (a filter run: torch) here on all the caller's threads, the evidence (numpy
        # and KD-tree searches, no torch) in the helper thread. The rival is the longer of the
        # two (a second HCF run over the correspondences T leaves): on two threads it took 0.020
        # against 0.027 s on one at the median of held-out real pairs (AVX2), the same count.
        # An error here wins; the evidence never runs on behind the caller.
        second_inliers, evidence = self._helper.beside(
            1,
            lambda: compute_evidence(
                T_judged, corr_source, corr_target, source_keypoints=source_kp,
                target_keypoints=target_kp, source_sample=source_sample,
                target_sample=target_sample, target_tree=target_tree,
                inlier_threshold_m=cfg.pose.inlier_threshold_m,
                overlap_threshold_m=cfg.acceptance.overlap_threshold_m, second_inliers=0,
                rng=rng),
            lambda: self._second_hypothesis_inliers(T_judged, corr_source, corr_target))
        evidence = replace(evidence, second_inliers=second_inliers)
        confidence = (self.confidence_model.predict(evidence.features())
                      if self.confidence_model is not None else 0.0)
        timings['scoring'] = time.perf_counter() - start
        mask = inlier_mask(corr_source, corr_target, T_judged,
                           threshold_m=cfg.pose.inlier_threshold_m)
        if message:
            reason = 'pose_failed'
        else:
            verdict = judge(num_inliers=evidence.num_inliers, num_correspondences=len(pairs),
                            confidence=confidence, acceptance=cfg.acceptance)
            reason, message = verdict.reason, verdict.message
            if self.confidence_model is None and reason == 'min_confidence':
                message = 'no confidence model: fit one with `vrhcf fit-confidence`'
        timings['total'] = time.perf_counter() - start_total
        _derived_timings(timings)
        return RegistrationResult(
            transformation=T, converged=reason == '', fitness=evidence.fitness,
            inlier_rmse=evidence.inlier_rmse_m, num_inliers=evidence.num_inliers,
            num_correspondences=len(pairs), correspondences=pairs, inlier_mask=mask,
            source_keypoints=source_kp, target_keypoints=target_kp, scores=scores,
            kept_mask=kept_mask, timings=timings, message=message, preset=cfg.name,
            confidence=confidence, reason=reason, transformation_before_refine=T_before_refine,
            evidence=evidence)

    def refine_from(self, source: np.ndarray, target: np.ndarray, failed: RegistrationResult,
                    T_init: np.ndarray) -> RegistrationResult | None:
        """ICP from ``T_init`` (an initial guess: a prior, a committed calibration) after
        ``failed``, this registrar's result for the same clouds, judged by the same verdict
        (`refine_from_initial_guess` with this registrar's configuration, acceptance and
        confidence model)."""
        return refine_from_initial_guess(source, target, failed, T_init, config=self.config,
                                         acceptance=self.acceptance,
                                         confidence_model=self.confidence_model)

    def _second_hypothesis_inliers(self, T, corr_source, corr_target) -> int:
        """Inliers of the best pose among the correspondences that T does not explain.

        Repetitive structure (parallel walls, a row of shelves) gives a wrong pose a rival
        nearly as good; a right pose usually has none. The rival comes from the same filter
        and pose estimator run on the correspondences left once T's inliers (at twice the
        threshold) are removed.
        """
        cfg = self.config
        threshold = cfg.pose.inlier_threshold_m
        rest = ~inlier_mask(corr_source, corr_target, T, threshold_m=2.0 * threshold)
        if rest.sum() < max(cfg.acceptance.min_inliers, 3):
            return 0
        keep, weights = filter_from_config(corr_source[rest], corr_target[rest], cfg.filtering,
                                           device=self.device)
        if len(keep) < 3:
            return 0
        try:
            rival = weighted_svd(corr_source[rest][keep], corr_target[rest][keep], weights)
        except ValueError:  # degenerate remainder
            return 0
        return int(inlier_mask(corr_source[rest], corr_target[rest], rival,
                               threshold_m=threshold).sum())

    def _describe(self, points, centers, rng, timings, network, *,
                  voxel_m: float = 0.0) -> np.ndarray:
        """Descriptors (K, S x D) of `centers` in `points` (S = len(patches.scales)); adds the
        stages' times to `timings`. `voxel_m`: the side's preprocessing voxel; a patch of
        factor f > 1 is taken on the cloud voxel-downsampled at f x voxel_m (0: on `points`)."""
        vg, pc = self.config.voxel_grid, self.config.patches
        if self.config.descriptor.kind == 'fpfh':  # the 'w/o SV' ablation: a point descriptor
            start = time.perf_counter()
            descriptors = describe_fpfh(points, centers, radius_m=pc.radius_m)
            timings['descriptor'] = timings.get('descriptor', 0.0) + time.perf_counter() - start
            return descriptors
        grids = []
        for factor in pc.scales:  # patches.scales: one patch per radius around each keypoint
            patches, cloud = pc, points
            if factor != 1.0:  # a larger patch on a coarser grid: the same points per patch
                patches = replace(pc, radius_m=pc.radius_m * factor)
                if factor > 1.0 and voxel_m > 0.0:
                    cloud = voxel_downsample(points, voxel_m * factor).astype(np.float32)
            lrf_cloud = None  # patches.lrf_scale: the frames' wider patch on a coarser grid
            if patches.lrf_scale != 1.0 and voxel_m > 0.0:
                lrf_cloud = voxel_downsample(points, voxel_m * max(factor, 1.0)
                                             * patches.lrf_scale).astype(np.float32)
            spherical = grids_from_config(cloud, centers, patches, vg, rng=rng,
                                          lrf_points=lrf_cloud)
            for key, value in spherical.timings.items():
                timings[key] = timings.get(key, 0.0) + value
            grids.append(spherical.grids)
        start = time.perf_counter()
        # one network call for every scale (a side queues its batches once: SharedBatches)
        descriptors = network(grids[0] if len(grids) == 1 else np.concatenate(grids))
        timings['descriptor'] = timings.get('descriptor', 0.0) + time.perf_counter() - start
        if len(grids) == 1:
            return descriptors  # (K, D)
        # (S, K, D) -> (K, S * D): the scales' unit descriptors side by side, scaled to a unit
        # vector, so a squared distance is the mean of the scales'
        per_scale = descriptors.reshape(len(grids), len(centers), -1)
        return (np.concatenate(list(per_scale), axis=1)
                / np.float32(math.sqrt(len(grids)))).astype(np.float32)

    def _estimate_pose(self, source: np.ndarray, target: np.ndarray,
                       weights: np.ndarray) -> tuple[np.ndarray, str]:
        pose = self.config.pose
        if len(source) < 3:
            return np.eye(4), f'only {len(source)} correspondences survived filtering (need 3)'
        try:
            T = pose_from_config(source, target, weights, pose, seed=self.config.seed)
        except ValueError as exc:  # degenerate geometry (collinear, zero weights)
            return np.eye(4), f'pose estimation failed: {exc}'
        if not np.all(np.isfinite(T)):
            return np.eye(4), 'pose estimation produced a non-finite transform'
        return T, ''

    def _refine(self, source_pts, target_pts, T, target_tree, source_sample, rng) -> np.ndarray:
        """ICP-polished T, or T itself when ICP loses overlap (it can slide along planes)."""
        pose, acc = self.config.pose, self.config.acceptance
        source_icp = _cap(source_pts, ICP_MAX_POINTS, rng)
        target_icp = _cap(target_pts, ICP_MAX_POINTS, rng)
        refined, _, _ = refine_icp(source_icp, target_icp, T,
                                   max_correspondence_distance=pose.icp_max_correspondence_distance_m,
                                   max_iterations=pose.icp_max_iterations,
                                   target_tree=target_tree if target_icp is target_pts else None)
        before = fitness(source_sample, target_tree, T, acc.overlap_threshold_m)
        after = fitness(source_sample, target_tree, refined, acc.overlap_threshold_m)
        return refined if after >= before else T

    def _failed(self, timings, start_total, message, reason) -> RegistrationResult:
        timings['total'] = time.perf_counter() - start_total
        _derived_timings(timings)
        empty3 = np.zeros((0, 3), dtype=np.float32)
        return RegistrationResult(
            transformation=np.eye(4), converged=False, fitness=0.0, inlier_rmse=float('inf'),
            num_inliers=0, num_correspondences=0, correspondences=np.zeros((0, 2), np.int64),
            inlier_mask=np.zeros(0, bool), source_keypoints=empty3, target_keypoints=empty3,
            scores=np.zeros(0, np.float32), kept_mask=np.zeros(0, bool), timings=timings,
            message=message, preset=self.config.name, confidence=0.0, reason=reason,
            transformation_before_refine=np.eye(4))


def refine_from_initial_guess(source: np.ndarray, target: np.ndarray,
                              failed: RegistrationResult, T_init: np.ndarray, *,
                              config: RegistrationConfig, acceptance: AcceptanceConfig,
                              confidence_model: ConfidenceModel | None
                              ) -> RegistrationResult | None:
    """ICP from ``T_init`` after ``failed`` (a registration of the same clouds with `config`),
    judged by the same verdict.

    The clouds get `config`'s preprocessing; the evidence is `compute_evidence` over
    ``failed``'s correspondences scored under the ICP pose, and the rival hypothesis is
    ``failed``'s own pose over the correspondences the ICP pose does not explain, so an initial
    guess that explains the correspondences no better than chance is rejected like any other
    result. Returns a copy of ``failed`` with the new pose and verdict, or None when a cloud has
    too few points after preprocessing.
    """
    rng = np.random.default_rng([config.seed, len(SIDES) + 1])  # a stream of its own
    source_pts = _preprocess(source, config.source_preprocess, rng, 'source')  # (N', 3)
    target_pts = _preprocess(target, config.target_preprocess, rng, 'target')  # (M', 3)
    if min(len(source_pts), len(target_pts)) < MIN_POINTS:
        return None
    pose = config.pose
    T_init = np.asarray(T_init, dtype=np.float64)
    T, _, _ = refine_icp(_cap(source_pts, ICP_MAX_POINTS, rng),
                         _cap(target_pts, ICP_MAX_POINTS, rng), T_init,
                         max_correspondence_distance=pose.icp_max_correspondence_distance_m,
                         max_iterations=pose.icp_max_iterations)
    pairs = np.asarray(failed.correspondences, dtype=np.int64).reshape(-1, 2)  # (C, 2)
    source_kp = np.asarray(failed.source_keypoints, dtype=np.float64)
    target_kp = np.asarray(failed.target_keypoints, dtype=np.float64)
    corr_source, corr_target = source_kp[pairs[:, 0]], target_kp[pairs[:, 1]]  # (C, 3)
    threshold = pose.inlier_threshold_m
    rest = ~inlier_mask(corr_source, corr_target, T, threshold_m=2.0 * threshold)
    rival = int(inlier_mask(corr_source[rest], corr_target[rest],
                            np.asarray(failed.transformation), threshold_m=threshold).sum())
    evidence = compute_evidence(
        T, corr_source, corr_target, source_keypoints=source_kp, target_keypoints=target_kp,
        source_sample=_cap(source_pts, FITNESS_SAMPLE, rng),
        target_sample=_cap(target_pts, FITNESS_SAMPLE, rng),
        target_tree=cKDTree(target_pts), inlier_threshold_m=threshold,
        overlap_threshold_m=acceptance.overlap_threshold_m, second_inliers=rival, rng=rng)
    confidence = (confidence_model.predict(evidence.features())
                  if confidence_model is not None else 0.0)
    verdict = judge(num_inliers=evidence.num_inliers, num_correspondences=len(pairs),
                    confidence=confidence, acceptance=acceptance)
    return replace(failed, transformation=T, converged=verdict.accepted, reason=verdict.reason,
                   message=verdict.message or 'ICP from the prior', confidence=confidence,
                   fitness=evidence.fitness, inlier_rmse=evidence.inlier_rmse_m,
                   num_inliers=evidence.num_inliers,
                   inlier_mask=inlier_mask(corr_source, corr_target, T, threshold_m=threshold),
                   transformation_before_refine=T_init, evidence=evidence)


def synthetic_room_pair(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(source (~24k, 3), target, T_target_source)``: a 4 x 4 x 2.5 m room with three boxes,
    the target the source moved by a 90 deg turn and a shift (warm-up and `vrhcf info`)."""
    rng = np.random.default_rng(seed)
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
    return source, apply_transform(source, T).astype(np.float32), T


def _preprocess(points: np.ndarray, cfg, rng, name: str) -> np.ndarray:
    return preprocess_cloud(points, voxel_size_m=cfg.voxel_size_m, min_range_m=cfg.min_range_m,
                            max_range_m=cfg.max_range_m, crop_min=cfg.crop_min,
                            crop_max=cfg.crop_max, max_points=cfg.max_points, rng=rng, name=name)


def _cap(points: np.ndarray, limit: int, rng) -> np.ndarray:
    if len(points) <= limit:
        return points
    return points[rng.choice(len(points), limit, replace=False)]


def _derived_timings(timings: dict) -> None:
    """The paper's runtime split: 'feature' (up to descriptors) and 'pose' (matching onwards)."""
    feature = ('preprocess', 'keypoints', 'patches', 'lrf', 'voxelize', 'descriptor')
    pose = ('matching', 'filtering', 'pose', 'refine')
    timings['feature_total'] = sum(timings.get(k, 0.0) for k in feature)
    timings['pose_total'] = sum(timings.get(k, 0.0) for k in pose)
