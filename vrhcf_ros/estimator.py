"""What the node needs of a registrar (a Protocol) and the per-pair decision, without ROS.

The node is handed any object with this shape (`vrhcf_core.Registrar` in production, test
doubles in test/support), built by a factory ``factory(config, *, device, weights)``.
"""
from __future__ import annotations

from dataclasses import dataclass
import threading
import time
from typing import Any, Callable, Mapping, Optional, Protocol

import numpy as np

from msg_adapters import NS_PER_S, validate_rigid
from vrhcf_core.calibration import CalibrationEstimate, ExtrinsicCalibrator, save_calibration
from vrhcf_core.config import AcceptanceConfig
from vrhcf_ros.inputs import Cloud


class RegistrationOutcome(Protocol):
    """The fields of `vrhcf_core.RegistrationResult` the node reads."""

    transformation: np.ndarray  # (4, 4) T_target_source
    converged: bool
    message: str
    fitness: float
    num_inliers: int
    num_correspondences: int
    correspondences: np.ndarray  # (C, 2) int64 [source keypoint, target keypoint]
    inlier_mask: np.ndarray  # (C,) bool
    source_keypoints: np.ndarray  # (Ks, 3)
    target_keypoints: np.ndarray  # (Kt, 3)


class RegistrarLike(Protocol):
    """A registrar: `register` estimates T_target_source; `set_acceptance` swaps the gate."""

    device: Any

    def register(self, source: np.ndarray, target: np.ndarray) -> RegistrationOutcome: ...

    def set_acceptance(self, acceptance: AcceptanceConfig) -> None: ...


RegistrarFactory = Callable[..., RegistrarLike]


def check_quality(result: RegistrationOutcome, *, min_inliers: int, min_inlier_ratio: float,
                  min_fitness: float) -> tuple[str, str]:
    """('', '') when ``result`` may be published, else (reason key, human-readable reason)."""
    if not result.converged:
        return 'not_converged', f'not converged: {result.message or "no reason given"}'
    inliers = int(result.num_inliers)
    correspondences = int(result.num_correspondences)
    ratio = inliers / correspondences if correspondences else 0.0
    if inliers < min_inliers:
        return 'min_inliers', f'{inliers} inliers < min_inliers {min_inliers}'
    if ratio < min_inlier_ratio:
        return 'min_inlier_ratio', (f'inlier ratio {ratio:.3f} < min_inlier_ratio '
                                    f'{min_inlier_ratio:.3f}')
    if float(result.fitness) < min_fitness:
        return 'min_fitness', (f'fitness {float(result.fitness):.3f} < min_fitness '
                               f'{min_fitness:.3f}')
    try:
        validate_rigid(result.transformation)
    except ValueError as error:
        return 'invalid_transform', f'transformation is not rigid: {error}'
    return '', ''


@dataclass(frozen=True)
class Outcome:
    """What one pair's registration gave and whether it may be published."""

    result: RegistrationOutcome
    accepted: bool
    reason: str  # '' when accepted, else the reason key diagnostics count
    text: str  # why it was rejected ('' when accepted)
    summary: str  # one line: quality and duration
    duration_s: float
    T_measured: np.ndarray  # (4, 4) T_target_source of this pair
    T_published: np.ndarray  # (4, 4) what ~/transform carries (the calibration in calibrate mode)
    estimate: Optional[CalibrationEstimate] = None  # calibrate mode: after this sample


class CalibrationSession:
    """The running calibration: samples of one (target frame, source frame) pair. Thread safe."""

    def __init__(self, calibrator: ExtrinsicCalibrator) -> None:
        self._calibrator = calibrator
        self._lock = threading.Lock()
        self.frames: Optional[tuple[str, str]] = None  # (target frame, source frame)
        self.last_stamp_ns: Optional[int] = None

    @property
    def estimate(self) -> Optional[CalibrationEstimate]:
        return self._calibrator.estimate

    def configure(self, **settings: Any) -> None:
        """Change the calibrator's settings (ExtrinsicCalibrator attribute names)."""
        with self._lock:
            for name, value in settings.items():
                setattr(self._calibrator, name, value)

    def add(self, T_target_source: np.ndarray, frames: tuple[str, str],
            stamp_ns: int) -> tuple[CalibrationEstimate, bool]:
        """Add one sample; (estimate, True when the frames changed and older samples went)."""
        with self._lock:
            changed = self.frames is not None and frames != self.frames
            if changed:
                self._calibrator.reset()
            self.frames = frames
            self.last_stamp_ns = stamp_ns
            return self._calibrator.add(T_target_source), changed

    def reset(self) -> int:
        """Forget every sample; returns how many there were."""
        with self._lock:
            count = self._calibrator.num_samples
            self._calibrator.reset()
            self.frames = None
            return count

    def save(self, path: str) -> tuple[bool, str]:
        """Write the estimate (YAML + URDF joint); (success, message for the caller)."""
        with self._lock:
            estimate, frames, stamp_ns = self._calibrator.estimate, self.frames, self.last_stamp_ns
        if estimate is None or frames is None:
            return False, ('no calibration samples yet (mode must be calibrate and results must '
                           'pass the quality gate)')
        parent, child = frames
        yaml_path, urdf_path = save_calibration(
            path, estimate, parent_frame=parent, child_frame=child,
            stamp_s=None if stamp_ns is None else stamp_ns / NS_PER_S)
        state = 'converged' if estimate.converged else 'NOT converged yet'
        return True, (f'wrote {yaml_path} and {urdf_path}: {parent} <- {child}, {state}, '
                      f'{estimate.num_inliers}/{estimate.num_samples} samples, spread '
                      f'{estimate.rotation_spread_deg:.3f} deg / '
                      f'{estimate.translation_spread_m:.4f} m')


class Estimator:
    """Registers one pair, applies the gate and feeds the calibration (ROS-free)."""

    def __init__(self, registrar: RegistrarLike, calibration: CalibrationSession) -> None:
        self.registrar = registrar
        self.calibration = calibration

    def register(self, source: Cloud, target: Cloud, values: Mapping[str, Any]) -> Outcome:
        """The outcome for one pair; raises the registrar's InputError for unusable clouds."""
        started = time.monotonic()
        result = self.registrar.register(source.xyz, target.xyz)
        duration_s = time.monotonic() - started
        reason, text = check_quality(result, min_inliers=values['min_inliers'],
                                     min_inlier_ratio=values['min_inlier_ratio'],
                                     min_fitness=values['min_fitness'])
        inliers, count = int(result.num_inliers), int(result.num_correspondences)
        ratio = inliers / count if count else 0.0
        summary = (f'fitness={float(result.fitness):.3f}, inliers={inliers}/{count} (ratio '
                   f'{ratio:.3f}), registration {duration_s:.2f} s')
        T = np.asarray(result.transformation, dtype=np.float64)  # (4, 4) T_target_source
        if reason:
            return Outcome(result, False, reason, text, summary, duration_s, T, T)
        estimate = None
        published = T
        if values['mode'] == 'calibrate':
            estimate, _ = self.calibration.add(T, (target.frame_id, source.frame_id),
                                               source.stamp_ns)
            published = estimate.transformation
        return Outcome(result, True, '', '', summary, duration_s, T, published, estimate)
