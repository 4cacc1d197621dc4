"""Pose from correspondences: weighted SVD (Kabsch), RANSAC (open3d) and ICP refinement (scipy).

All functions take and return numpy arrays; transforms are (4, 4) float64 ``T_target_source``.
open3d is imported lazily, by RANSAC only, so that the SVD and ICP path needs numpy and scipy.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from vrhcf_core.config import POSE_METHODS, PoseConfig
from vrhcf_core.scoring import inlier_mask

if TYPE_CHECKING:
    import torch

__all__ = ['POSE_METHODS', 'pose_from_config', 'ransac_pose', 'refine_icp',
           'weighted_svd', 'weighted_svd_batched']


def _check_pairs(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.ndim != 2 or source.shape[1] != 3:
        raise ValueError(f'source must have shape (C, 3), got {source.shape}')
    if target.shape != source.shape:
        raise ValueError(
            f'target must have the shape of source {source.shape}, got {target.shape}')
    if not (np.all(np.isfinite(source)) and np.all(np.isfinite(target))):
        raise ValueError('source and target must be finite')
    return source, target


def _check_cloud(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
        raise ValueError(f'{name} must have shape (N, 3) with N >= 1, got {points.shape}')
    if not np.all(np.isfinite(points)):
        raise ValueError(f'{name} must be finite')
    return points


def _check_search(max_correspondence_distance: float, max_iterations: int) -> None:
    """The options RANSAC and ICP share."""
    if not max_correspondence_distance > 0.0:
        raise ValueError(
            f'max_correspondence_distance must be > 0, got {max_correspondence_distance}')
    if max_iterations < 1:
        raise ValueError(f'max_iterations must be >= 1, got {max_iterations}')


def weighted_svd(
    source: np.ndarray,
    target: np.ndarray,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """Rigid transform minimizing ``sum_i w_i ||R p_i + t - q_i||^2`` (Kabsch, no scale).

    ``source`` (C, 3), ``target`` (C, 3), ``weights`` (C,) >= 0 (None: all ones). A reflection
    solution of the SVD is corrected to a proper rotation (det = +1). Raises ``ValueError`` for
    fewer than 3 correspondences, negative or non-finite weights, or all-zero weights.
    """
    source, target = _check_pairs(source, target)
    count = source.shape[0]
    if count < 3:
        raise ValueError(f'weighted_svd needs at least 3 correspondences, got {count}')
    if weights is None:
        w = np.ones(count)
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape != (count,):
            raise ValueError(f'weights must have shape ({count},), got {w.shape}')
        if not np.all(np.isfinite(w)) or np.any(w < 0.0):
            raise ValueError('weights must be finite and >= 0')
    w_sum = w.sum()
    if not w_sum > 0.0:
        raise ValueError('weights must not all be zero')
    w = w / w_sum
    source_mean = w @ source  # (3,)
    target_mean = w @ target  # (3,)
    H = (source - source_mean).T @ ((target - target_mean) * w[:, None])  # (3, 3)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = target_mean - R @ source_mean
    return T


def weighted_svd_batched(
    source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor
) -> torch.Tensor:
    """Torch twin of `weighted_svd`, batched (the filters solve many hypotheses at once).

    Kabsch per batch: ``source``/``target`` (B, k, 3), ``weights`` (B, k) -> (B, 4, 4), in
    float64 (the 3 x 3 SVD is cheap and float32 centroids lose precision)."""
    import torch  # torch only where the filters call it; numpy users never load it

    source = source.double()
    target = target.double()
    w = weights.double()
    w = w / (w.sum(dim=1, keepdim=True) + 1e-12)
    source_mean = (w[:, :, None] * source).sum(dim=1, keepdim=True)  # (B, 1, 3)
    target_mean = (w[:, :, None] * target).sum(dim=1, keepdim=True)
    H = (source - source_mean).transpose(1, 2) @ ((target - target_mean) * w[:, :, None])
    U, _, Vh = torch.linalg.svd(H)
    V = Vh.transpose(1, 2)
    sign = torch.sign(torch.det(V @ U.transpose(1, 2)))
    sign[sign == 0] = 1.0
    D = torch.diag_embed(torch.stack([torch.ones_like(sign), torch.ones_like(sign), sign], 1))
    R = V @ D @ U.transpose(1, 2)
    t = target_mean.transpose(1, 2) - R @ source_mean.transpose(1, 2)  # (B, 3, 1)
    T = torch.eye(4, dtype=torch.float64, device=source.device).repeat(source.shape[0], 1, 1)
    T[:, :3, :3] = R
    T[:, :3, 3:] = t
    return T


def _to_o3d_cloud(points: np.ndarray):
    import open3d as o3d

    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
    return cloud


def ransac_pose(
    source: np.ndarray,
    target: np.ndarray,
    *,
    max_correspondence_distance: float = 0.1,
    max_iterations: int = 50000,
    confidence: float = 0.999,
    seed: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC on given correspondences ``source[i] <-> target[i]`` (C, 3) via open3d.

    Uses ``registration_ransac_based_on_correspondence`` with 3-point samples, point-to-point
    estimation, an edge-length checker (0.9) and a distance checker at
    ``max_correspondence_distance``. With ``seed`` set, open3d's global RNG is seeded and the
    search runs on one thread (open3d's parallel sampling is otherwise not reproducible), so that
    repeated calls give the same transform; this briefly changes open3d's global thread limit.

    Returns ``(T (4, 4), inlier_mask (C,) bool)`` where the mask is
    ``scoring.inlier_mask(..., threshold_m=max_correspondence_distance)`` under the returned ``T``.
    Raises ``ValueError`` for fewer than 3 correspondences.
    """
    import open3d as o3d

    source, target = _check_pairs(source, target)
    count = source.shape[0]
    if count < 3:
        raise ValueError(f'ransac_pose needs at least 3 correspondences, got {count}')
    _check_search(max_correspondence_distance, max_iterations)
    if not 0.0 < confidence <= 1.0:
        raise ValueError(f'confidence must be in (0, 1], got {confidence}')
    reg = o3d.pipelines.registration
    index = np.arange(count, dtype=np.int32)
    corres = o3d.utility.Vector2iVector(np.stack([index, index], axis=1))
    # open3d's RANSAC samples in parallel threads, so a seed alone does not fix which hypothesis
    # wins; a seeded call therefore runs on one thread (restored afterwards).
    single_thread = seed is not None and hasattr(o3d.utility, 'set_max_threads')
    previous_threads = o3d.utility.get_max_threads() if single_thread else 0
    try:
        if single_thread:
            o3d.utility.set_max_threads(1)
        if seed is not None:
            o3d.utility.random.seed(int(seed))
        result = reg.registration_ransac_based_on_correspondence(
            _to_o3d_cloud(source),
            _to_o3d_cloud(target),
            corres,
            max_correspondence_distance,
            estimation_method=reg.TransformationEstimationPointToPoint(False),
            ransac_n=3,
            checkers=[
                reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                reg.CorrespondenceCheckerBasedOnDistance(max_correspondence_distance),
            ],
            criteria=reg.RANSACConvergenceCriteria(int(max_iterations), float(confidence)),
        )
    finally:
        if single_thread:
            o3d.utility.set_max_threads(previous_threads)
    T = np.array(result.transformation, dtype=np.float64)
    mask = inlier_mask(source, target, T, threshold_m=max_correspondence_distance)
    return T, mask


def _neighbourhood_spread(points: np.ndarray, tree, *, radius_m: float, max_nn: int,
                          at: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(count (N,), eigenvalues (N, 3) ascending, eigenvectors (N, 3, 3))`` of the scatter of
    each point's neighbourhood: up to `max_nn` neighbours within `radius_m`, the point itself
    included (Open3D's hybrid search). `tree` holds `points`; `at` (Q,): only these points'
    (the same values as their rows of the whole result)."""
    centres = points if at is None else points[at]
    distance, index = tree.query(centres, k=min(max_nn, len(points)),
                                 distance_upper_bound=radius_m, workers=-1)
    distance, index = distance.reshape(len(centres), -1), index.reshape(len(centres), -1)
    valid = np.isfinite(distance)  # (N, k)
    count = valid.sum(axis=1)  # (N,)
    # offsets from the point itself (short vectors: no cancellation far from the origin), the
    # missing neighbours' zero; scatter about the mean = sum o o^T - (sum o)(sum o)^T / count
    offsets = points[np.where(valid, index, 0)] - centres[:, None, :]  # (N, k, 3)
    offsets[~valid] = 0.0
    total = offsets.sum(axis=1)  # (N, 3)
    scatter = (np.matmul(offsets.transpose(0, 2, 1), offsets)
               - total[:, :, None] * total[:, None, :] / np.maximum(count, 1)[:, None, None])
    values, vectors = np.linalg.eigh(scatter)
    return count, values, vectors


def _normals(points: np.ndarray, tree, *, radius_m: float, max_nn: int,
             at: np.ndarray | None = None) -> np.ndarray:
    """Unoriented unit normals (N, 3), or only those of the points `at` (Q,): the
    least-variance axis of each point's neighbourhood (`_neighbourhood_spread`). Points with
    fewer than 3 neighbours get a zero normal (they drop out of point-to-plane)."""
    count, _, vectors = _neighbourhood_spread(points, tree, radius_m=radius_m, max_nn=max_nn,
                                              at=at)
    normals = vectors[:, :, 0]
    normals[count < 3] = 0.0
    return normals


class _LazyNormals:
    """`_normals` of a cloud computed for a point when first asked for (ICP asks only for the
    points nearest the moving cloud: on a street pair a fraction of the model's), the same
    values as computing all of them at once."""

    def __init__(self, points: np.ndarray, tree, *, radius_m: float, max_nn: int):
        self._points, self._tree, self._radius, self._max_nn = points, tree, radius_m, max_nn
        self._normals = np.zeros((len(points), 3))
        self._known = np.zeros(len(points), dtype=bool)

    def __getitem__(self, index: np.ndarray) -> np.ndarray:
        new = np.unique(index[~self._known[index]])
        if len(new):
            self._normals[new] = _normals(self._points, self._tree, radius_m=self._radius,
                                          max_nn=self._max_nn, at=new)
            self._known[new] = True
        return self._normals[index]


def _point_to_plane_step(source: np.ndarray, target: np.ndarray,
                         normals: np.ndarray) -> np.ndarray:
    """Linearized point-to-plane update (4, 4) minimizing sum(((R p + t - q) . n)^2)."""
    jacobian = np.hstack([np.cross(source, normals), normals])  # (C, 6)
    residual = np.einsum('ij,ij->i', source - target, normals)  # (C,)
    try:
        x = np.linalg.solve(jacobian.T @ jacobian, -jacobian.T @ residual)
    except np.linalg.LinAlgError:
        return np.eye(4)
    from scipy.spatial.transform import Rotation

    update = np.eye(4)
    update[:3, :3] = Rotation.from_euler('xyz', x[:3]).as_matrix()  # Rz(gamma) Ry(beta) Rx(alpha)
    update[:3, 3] = x[3:]
    return update


def refine_icp(
    source_cloud: np.ndarray,
    target_cloud: np.ndarray,
    T_init: np.ndarray,
    *,
    max_correspondence_distance: float,
    max_iterations: int = 30,
    point_to_plane: bool = False,
    relative_fitness: float = 1e-6,
    relative_rmse: float = 1e-6,
    target_tree=None,
) -> tuple[np.ndarray, float, float]:
    """ICP refinement of ``T_init`` (4, 4) on full clouds (N, 3) and (M, 3).

    Open3D's `registration_icp` loop on a scipy k-d tree (so the node does not load Open3D, about
    160 MB of resident memory, for the one stage that used it): correspondences are each source
    point's nearest target point within ``max_correspondence_distance``; every iteration solves
    the update from them (point-to-point Kabsch, or linearized point-to-plane with target
    normals from radius ``2 * max_correspondence_distance``, 30 neighbours) and stops when
    fitness and inlier RMSE change by less than ``relative_fitness`` / ``relative_rmse``.
    Returns ``(T, fitness, inlier_rmse)``: fitness = share of source points with a target point
    within ``max_correspondence_distance`` under T (higher is better), inlier_rmse in metres over
    those points (lower is better). test_pose.py checks it against Open3D on the same input.
    ``target_tree``: a `cKDTree` of ``target_cloud`` the caller already has (built here if None).
    """
    from scipy.spatial import cKDTree

    source_cloud = _check_cloud(source_cloud, 'source_cloud')
    target_cloud = _check_cloud(target_cloud, 'target_cloud')
    T_init = np.asarray(T_init, dtype=np.float64)
    if T_init.shape != (4, 4) or not np.all(np.isfinite(T_init)):
        raise ValueError(f'T_init must be a finite (4, 4) matrix, got shape {T_init.shape}')
    _check_search(max_correspondence_distance, max_iterations)
    tree = cKDTree(target_cloud) if target_tree is None else target_tree
    if tree.n != len(target_cloud):
        raise ValueError(f'target_tree holds {tree.n} points, target_cloud {len(target_cloud)}')
    normals = (_LazyNormals(target_cloud, tree, radius_m=2.0 * max_correspondence_distance,
                            max_nn=30) if point_to_plane else None)

    def correspondences(moved: np.ndarray):
        distance, index = tree.query(moved, distance_upper_bound=max_correspondence_distance,
                                     workers=-1)
        inlier = np.isfinite(distance)
        fitness_ = float(inlier.mean())
        rmse = float(np.sqrt(np.mean(distance[inlier] ** 2))) if inlier.any() else 0.0
        return inlier, index, fitness_, rmse

    T = T_init.copy()
    moved = source_cloud @ T[:3, :3].T + T[:3, 3]
    inlier, index, fit, rmse = correspondences(moved)
    for _ in range(int(max_iterations)):
        if inlier.sum() < 3:
            break
        if point_to_plane:
            update = _point_to_plane_step(moved[inlier], target_cloud[index[inlier]],
                                          normals[index[inlier]])
        else:
            try:
                update = weighted_svd(moved[inlier], target_cloud[index[inlier]])
            except ValueError:  # degenerate (collinear) correspondences
                break
        T = update @ T
        moved = moved @ update[:3, :3].T + update[:3, 3]
        previous_fit, previous_rmse = fit, rmse
        inlier, index, fit, rmse = correspondences(moved)
        if (abs(previous_fit - fit) < relative_fitness
                and abs(previous_rmse - rmse) < relative_rmse):
            break
    return T, fit, rmse


def pose_from_config(
    source: np.ndarray,
    target: np.ndarray,
    weights: np.ndarray | None,
    pose: PoseConfig,
    *,
    seed: int | None = None,
) -> np.ndarray:
    """T_target_source (4, 4) from correspondences (C, 3) by `pose.method`.

    'svd': `weighted_svd` with `weights` (C,); 'ransac': `ransac_pose` with the config's inlier
    threshold, iterations and confidence (`weights` unused, `seed` fixes the draw). Raises
    ``ValueError`` where those do (fewer than 3 correspondences, degenerate weights).
    """
    if pose.method not in POSE_METHODS:
        raise ValueError(f'pose.method must be one of {POSE_METHODS}, got {pose.method!r}')
    if pose.method == 'ransac':
        T, _ = ransac_pose(source, target, max_correspondence_distance=pose.inlier_threshold_m,
                           max_iterations=pose.ransac_max_iterations,
                           confidence=pose.ransac_confidence, seed=seed)
        return T
    return weighted_svd(source, target, weights)
