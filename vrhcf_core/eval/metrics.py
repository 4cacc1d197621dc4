"""Registration metrics as defined in the VRHCF paper's appendix (and its evaluation scripts).

- RE: geodesic rotation error ``arccos((tr(R_est^T R_gt) - 1) / 2)`` in degrees (computed as
  `vrhcf_core.transforms.rotation_angle_deg`, the one rotation angle of the package).
- TE: translation error ``||t_est - t_gt||`` in metres.
- RR (3DCSR): a pair succeeds when RE <= 15 deg and TE <= 0.3 m. The authors' scripts count a
  failure as ``rre > 15 or rte > 0.3``, so the thresholds themselves still succeed.
- IR: share of (final) correspondences with ``||T_gt p - q|| < 0.1 m``; 0 for an empty set.
- FMR: share of pairs whose IR exceeds ``tau = 0.05`` (strictly).
- 3DMatch RR: RMSE of the ground-truth correspondences under ``T_est`` below 0.2 m. With the
  ground-truth correspondences ``(p, T_gt p)`` that RMSE is ``sqrt(mean ||T_est p - T_gt p||^2)``
  (Choi et al. 2015; ``rmse_under_gt``). The official benchmark approximates it from the 6 x 6
  information matrix shipped in ``gt.info`` (``rmse_from_information``), which the VRHCF,
  Predator and GeoTransformer 3DMatch scripts use with ``rmse^2 <= 0.2^2``.

All transforms are (4, 4) ``T_target_source``; all errors are plain Python floats. Records name
them ``re_deg`` and ``te_m`` (as `evaluation.PairRecord`, the regression scorer and the layer
sweep); only `vrhcf register`'s result.json says ``rre_deg`` and ``rte_m``, its public names
(`RESULT_JSON_NAMES`).
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
import math
from typing import Any

import numpy as np

from vrhcf_core.transforms import rotation_angle_deg

__all__ = [
    'feature_match_recall',
    'inlier_ratio',
    'RESULT_JSON_NAMES',
    'pair_record',
    'registration_errors',
    'registration_success',
    'rmse_from_information',
    'rmse_under_gt',
    'rotation_error_deg',
    'summarize',
    'translation_error_m',
]

RR_MAX_ROTATION_DEG = 15.0
RR_MAX_TRANSLATION_M = 0.3
IR_THRESHOLD_M = 0.1
FMR_TAU = 0.05
RMSE_MAX_M = 0.2
# a record's names -> result.json's (`vrhcf register --gt`; docs/cli.md, a public contract)
RESULT_JSON_NAMES = {'re_deg': 'rre_deg', 'te_m': 'rte_m'}


def _rotation_part(R: np.ndarray, name: str) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape == (4, 4):
        R = R[:3, :3]
    if R.shape != (3, 3):
        raise ValueError(f'{name} must have shape (3, 3) or (4, 4), got {R.shape}')
    return R


def _translation_part(t: np.ndarray, name: str) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.shape == (4, 4):
        t = t[:3, 3]
    t = t.reshape(-1)
    if t.shape != (3,):
        raise ValueError(f'{name} must have 3 elements or shape (4, 4), got {t.shape}')
    return t


def _transform(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f'{name} must have shape (4, 4), got {T.shape}')
    return T


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """RE in degrees: the geodesic angle of ``R_est^T R_gt``
    (`vrhcf_core.transforms.rotation_angle_deg`, accurate near 0 and 180 degrees).

    Accepts (3, 3) rotations or (4, 4) transforms (the rotation block is used).
    """
    R_est = _rotation_part(R_est, 'R_est')
    R_gt = _rotation_part(R_gt, 'R_gt')
    return rotation_angle_deg(R_est.T @ R_gt)


def translation_error_m(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """TE in metres: ``||t_est - t_gt||``. Accepts (3,) vectors or (4, 4) transforms."""
    delta = _translation_part(t_est, 't_est') - _translation_part(t_gt, 't_gt')
    return float(np.linalg.norm(delta))


def registration_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """``(RE deg, TE m)`` of two (4, 4) transforms."""
    T_est = _transform(T_est, 'T_est')
    T_gt = _transform(T_gt, 'T_gt')
    return rotation_error_deg(T_est, T_gt), translation_error_m(T_est, T_gt)


def registration_success(
    T_est: np.ndarray,
    T_gt: np.ndarray,
    *,
    max_rotation_deg: float = RR_MAX_ROTATION_DEG,
    max_translation_m: float = RR_MAX_TRANSLATION_M,
) -> bool:
    """RR criterion: ``RE <= max_rotation_deg and TE <= max_translation_m`` (inclusive, as in the
    authors' evaluation scripts)."""
    re_deg, te_m = registration_errors(T_est, T_gt)
    return bool(re_deg <= max_rotation_deg and te_m <= max_translation_m)


def inlier_ratio(
    source_pts: np.ndarray,
    target_pts: np.ndarray,
    T_gt: np.ndarray,
    *,
    threshold_m: float = IR_THRESHOLD_M,
) -> float:
    """IR: share of correspondences ``(p, q)`` with ``||T_gt p - q|| < threshold_m``.

    ``source_pts`` (C, 3) and ``target_pts`` (C, 3) are the paired correspondence points;
    returns 0.0 for ``C == 0``.
    """
    source_pts = np.asarray(source_pts, dtype=np.float64).reshape(-1, 3)
    target_pts = np.asarray(target_pts, dtype=np.float64).reshape(-1, 3)
    if source_pts.shape != target_pts.shape:
        raise ValueError(
            f'source_pts and target_pts must have the same shape, got {source_pts.shape} '
            f'and {target_pts.shape}')
    if source_pts.shape[0] == 0:
        return 0.0
    T_gt = _transform(T_gt, 'T_gt')
    residual_m = np.linalg.norm(source_pts @ T_gt[:3, :3].T + T_gt[:3, 3] - target_pts, axis=1)
    return float(np.mean(residual_m < threshold_m))


def feature_match_recall(inlier_ratios: Iterable[float], *, tau: float = FMR_TAU) -> float:
    """FMR: share of pairs with ``IR > tau`` (strict); 0.0 for no pairs."""
    ratios = np.asarray(list(inlier_ratios), dtype=np.float64)
    if ratios.size == 0:
        return 0.0
    return float(np.mean(ratios > tau))


def rmse_under_gt(source_points: np.ndarray, T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """RMSE of ground-truth correspondences under ``T_est``: ``sqrt(mean ||T_est p - T_gt p||^2)``.

    ``source_points`` (N, 3) are the source points of the ground-truth correspondences (for
    3DMatch: the source points that overlap the target under ``T_gt``; passing the whole source
    cloud gives the GeoTransformer/SG-Reg "re-alignment" variant). 3DMatch RR is ``rmse < 0.2``.
    Returns 0.0 for an empty set.
    """
    points = np.asarray(source_points, dtype=np.float64).reshape(-1, 3)
    if points.shape[0] == 0:
        return 0.0
    T_est = _transform(T_est, 'T_est')
    T_gt = _transform(T_gt, 'T_gt')
    delta = points @ (T_est[:3, :3] - T_gt[:3, :3]).T + (T_est[:3, 3] - T_gt[:3, 3])  # (N, 3)
    return float(np.sqrt(np.mean(np.sum(delta * delta, axis=1))))


def rmse_from_information(T_est: np.ndarray, T_gt: np.ndarray, information: np.ndarray) -> float:
    """3DMatch's closed-form RMSE approximation from the (6, 6) ``gt.info`` matrix.

    With ``dT = T_gt^-1 T_est = [R | t]`` and ``q = (w, x, y, z)`` the unit quaternion of ``R``
    with ``w >= 0``, ``xi = (t, x, y, z)`` and ``rmse^2 = xi^T info xi / info[0, 0]`` (Choi et
    al. 2015, the benchmark's ``computeTransformationErr``). Returns ``sqrt(rmse^2)`` so the same
    0.2 m threshold applies as for ``rmse_under_gt``.
    """
    from scipy.spatial.transform import Rotation

    info = np.asarray(information, dtype=np.float64)
    if info.shape != (6, 6):
        raise ValueError(f'information must have shape (6, 6), got {info.shape}')
    if not info[0, 0] > 0.0:
        raise ValueError(f'information[0, 0] must be > 0, got {info[0, 0]}')
    T_est = _transform(T_est, 'T_est')
    T_gt = _transform(T_gt, 'T_gt')
    R_gt, t_gt = T_gt[:3, :3], T_gt[:3, 3]
    delta_R = R_gt.T @ T_est[:3, :3]
    delta_t = R_gt.T @ (T_est[:3, 3] - t_gt)
    quat_xyzw = Rotation.from_matrix(delta_R).as_quat()
    if quat_xyzw[3] < 0.0:
        quat_xyzw = -quat_xyzw
    xi = np.concatenate([delta_t, quat_xyzw[:3]])  # (6,)
    rmse_sq = float(xi @ info @ xi / info[0, 0])
    return math.sqrt(max(rmse_sq, 0.0))


def pair_record(
    T_est: np.ndarray,
    T_gt: np.ndarray,
    *,
    source_pts: np.ndarray | None = None,
    target_pts: np.ndarray | None = None,
    ir_threshold_m: float = IR_THRESHOLD_M,
    max_rotation_deg: float = RR_MAX_ROTATION_DEG,
    max_translation_m: float = RR_MAX_TRANSLATION_M,
) -> dict[str, Any]:
    """One evaluation record for ``summarize``: ``re_deg``, ``te_m``, ``success`` and, when
    the final correspondences ``source_pts`` / ``target_pts`` (C, 3) are given, ``inlier_ratio``.
    """
    re_deg, te_m = registration_errors(T_est, T_gt)
    record: dict[str, Any] = {
        're_deg': re_deg,
        'te_m': te_m,
        'success': bool(re_deg <= max_rotation_deg and te_m <= max_translation_m),
    }
    if source_pts is not None and target_pts is not None:
        record['inlier_ratio'] = inlier_ratio(
            source_pts, target_pts, T_gt, threshold_m=ir_threshold_m)
    return record


def _field(record: Any, key: str) -> Any:
    if isinstance(record, Mapping):
        return record.get(key)
    return getattr(record, key, None)


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else float('nan')


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else float('nan')


def summarize(
    records: Iterable[Any],
    *,
    max_rotation_deg: float = RR_MAX_ROTATION_DEG,
    max_translation_m: float = RR_MAX_TRANSLATION_M,
    tau: float = FMR_TAU,
) -> dict[str, float | int]:
    """Aggregate per-pair records the way the paper reports them.

    Each record is a mapping (or an object with attributes, as `evaluation.PairRecord`) with
    ``re_deg`` and ``te_m``, and optionally ``success`` (else computed from the thresholds) and
    ``inlier_ratio``. Returns ``num_pairs``, ``num_success``, ``registration_recall``,
    mean/median ``re_deg`` and ``te_m`` over successful pairs (NaN when none),
    ``inlier_ratio_mean`` and ``feature_match_recall`` over the records that carry an IR (NaN
    when none).
    """
    records = list(records)
    successes: list[bool] = []
    re_ok: list[float] = []
    te_ok: list[float] = []
    ratios: list[float] = []
    for record in records:
        re_deg = float(_field(record, 're_deg'))
        te_m = float(_field(record, 'te_m'))
        success = _field(record, 'success')
        if success is None:
            success = re_deg <= max_rotation_deg and te_m <= max_translation_m
        successes.append(bool(success))
        if success:
            re_ok.append(re_deg)
            te_ok.append(te_m)
        ratio = _field(record, 'inlier_ratio')
        if ratio is not None and np.isfinite(ratio):
            ratios.append(float(ratio))
    num_pairs = len(records)
    return {
        'num_pairs': num_pairs,
        'num_success': int(sum(successes)),
        'registration_recall': float(np.mean(successes)) if num_pairs else 0.0,
        're_deg_mean': _mean(re_ok),
        're_deg_median': _median(re_ok),
        'te_m_mean': _mean(te_ok),
        'te_m_median': _median(te_ok),
        'inlier_ratio_mean': _mean(ratios),
        'feature_match_recall': feature_match_recall(ratios, tau=tau) if ratios else float('nan'),
    }
