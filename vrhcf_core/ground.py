"""Ground-plane refinement: the last pose stage for sensors that both see the ground.

Two LiDARs on one vehicle both see the road or the floor, and a plane fitted to thousands of
returns is far more exact than any point match: it fixes the relative tilt (roll, pitch) and the
height between the sensors. `refine_with_ground_plane` takes a registration's pose and

1. finds the ground in the source (the largest plane, RANSAC), maps it into the target frame
   with the pose, and fits the target's ground among the target points near that prediction
   (so the two planes are the same surface);
2. rotates and shifts the source so that its ground lies on the target's (the smallest rotation
   between the two normals, about the source ground's centroid);
3. refines the three motions that keep the ground in place (the rotation about its normal, the
   translation along it) by point-to-plane ICP on the points off the ground (walls, poles,
   cars), with normals from the denser of the two clouds; a direction the structure does not
   constrain keeps the pose it had.

No Open3D (the node does not load it): the plane fit and ICP are numpy / scipy. The result is
the refined T_target_source and a `GroundPlaneInfo` saying what was done; when the refinement
cannot apply (no plane, the planes disagree by more than the limits, too few points) T is
returned unchanged with the reason, never an exception for a low-quality input.
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np
from scipy.spatial import cKDTree

from vrhcf_core.pose import _normals
from vrhcf_core.transforms import apply_transform

__all__ = ['GroundPlaneInfo', 'Plane', 'fit_plane', 'refine_with_ground_plane']

MIN_PLANE_POINTS = 50  # a ground plane from fewer returns is not worth trusting
_CONDITION_LIMIT = 1e-3  # a direction whose information is below this share of the largest


@dataclass(frozen=True)
class Plane:
    """normal (3,) unit, offset: the plane {x : normal . x + offset = 0}; num_inliers: points
    within the fit's distance of it; rms_m: their RMS distance to it (lower is better)."""

    normal: np.ndarray
    offset: float
    num_inliers: int
    rms_m: float

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) signed distances of points (N, 3) to the plane, along `normal`."""
        return points @ self.normal + self.offset


@dataclass(frozen=True)
class GroundPlaneInfo:
    """What `refine_with_ground_plane` did: applied (False: T was returned unchanged, `reason`
    says why), the planes' inliers, the tilt and height it corrected (deg, m), the in-plane
    correction (deg about the normal, m along the ground), the ICP's pairs and which in-plane
    directions the structure constrained (rotation, two translations)."""

    applied: bool
    reason: str = ''
    source_ground_points: int = 0
    target_ground_points: int = 0
    tilt_correction_deg: float = 0.0
    height_correction_m: float = 0.0
    yaw_correction_deg: float = 0.0
    shift_correction_m: float = 0.0
    num_structure_pairs: int = 0
    constrained: tuple[bool, bool, bool] = (False, False, False)

    def as_dict(self) -> dict:
        return {'applied': self.applied, 'reason': self.reason,
                'source_ground_points': self.source_ground_points,
                'target_ground_points': self.target_ground_points,
                'tilt_correction_deg': self.tilt_correction_deg,
                'height_correction_m': self.height_correction_m,
                'yaw_correction_deg': self.yaw_correction_deg,
                'shift_correction_m': self.shift_correction_m,
                'num_structure_pairs': self.num_structure_pairs,
                'constrained': list(self.constrained)}


def _check_points(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise ValueError(f'{name} must be a finite (N, 3) array, got shape {points.shape}')
    return points


def _least_squares_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    centroid = points.mean(axis=0)
    _, vectors = np.linalg.eigh(np.cov((points - centroid).T))
    normal = vectors[:, 0]
    return normal, float(-normal @ centroid)


def fit_plane(points: np.ndarray, *, distance_threshold_m: float, num_iterations: int = 300,
              rng: np.random.Generator | None = None) -> Plane | None:
    """The plane with the most points (N, 3) within `distance_threshold_m`: RANSAC over point
    triples, then least squares on the inliers, twice (the second time on the points within
    half the threshold, so a curb or the foot of a wall does not tilt it). None when fewer than
    MIN_PLANE_POINTS points support any plane."""
    points = _check_points(points, 'points')
    if not distance_threshold_m > 0.0:
        raise ValueError(f'distance_threshold_m must be > 0, got {distance_threshold_m}')
    if len(points) < MIN_PLANE_POINTS:
        return None
    rng = np.random.default_rng(0) if rng is None else rng
    triples = points[rng.integers(len(points), size=(num_iterations, 3))]  # (I, 3, 3)
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])  # (I, 3)
    length = np.linalg.norm(normals, axis=1)
    good = length > 1e-9
    normals = normals[good] / length[good, None]
    offsets = -np.einsum('ij,ij->i', normals, triples[good, 0])
    if len(normals) == 0:
        return None
    probe = points if len(points) <= 20_000 else points[rng.choice(len(points), 20_000,
                                                                   replace=False)]
    support = (np.abs(probe @ normals.T + offsets) <= distance_threshold_m).sum(axis=0)
    best = int(np.argmax(support))
    normal, offset = normals[best], float(offsets[best])
    for band in (distance_threshold_m, 0.5 * distance_threshold_m):
        inliers = np.abs(points @ normal + offset) <= band
        if inliers.sum() < MIN_PLANE_POINTS:
            return None
        normal, offset = _least_squares_plane(points[inliers])
    inliers = np.abs(points @ normal + offset) <= distance_threshold_m
    rms = float(np.sqrt(np.mean((points[inliers] @ normal + offset) ** 2)))
    return Plane(normal=normal, offset=offset, num_inliers=int(inliers.sum()), rms_m=rms)


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking unit vector a onto unit vector b (not opposite)."""
    axis = np.cross(a, b)
    sine, cosine = np.linalg.norm(axis), float(a @ b)
    if sine < 1e-12:
        return np.eye(3)
    return _axis_angle(axis / sine, math.atan2(sine, cosine))


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * K @ K


def _in_plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(normal, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(normal, e1)


def _planar_icp(moving: np.ndarray, fixed: np.ndarray, normals: np.ndarray, tree: cKDTree, *,
                axis: np.ndarray, max_correspondence_distance: float, max_iterations: int
                ) -> tuple[np.ndarray, int, tuple[bool, bool, bool]]:
    """(4, 4) D moving -> fixed by point-to-plane ICP over the rotation about `axis` (through
    the origin) and the translations perpendicular to it, which keep the plane
    {axis . x = const} in place; directions with too little information stay unchanged."""
    e1, e2 = _in_plane_basis(axis)
    D = np.eye(4)
    used, constrained = 0, (False, False, False)
    for _ in range(max_iterations):
        moved = apply_transform(moving, D)
        distance, index = tree.query(moved, distance_upper_bound=max_correspondence_distance)
        ok = np.isfinite(distance)
        ok[ok] &= np.any(normals[index[ok]] != 0.0, axis=1)
        if ok.sum() < 10:
            break
        p, q, n = moved[ok], fixed[index[ok]], normals[index[ok]]  # (C, 3) each
        residual = np.einsum('ij,ij->i', p - q, n)  # (C,)
        jacobian = np.stack([np.einsum('ij,ij->i', n, np.cross(axis, p)), n @ e1, n @ e2],
                            axis=1)  # (C, 3): d residual / d (angle, shift e1, shift e2)
        hessian = jacobian.T @ jacobian
        scale = np.sqrt(np.diag(hessian)) + 1e-12
        values, vectors = np.linalg.eigh(hessian / np.outer(scale, scale))
        keep = values > _CONDITION_LIMIT * values.max()
        # the pseudo-inverse over the well-constrained directions only
        step = -(vectors[:, keep] / values[keep]) @ (vectors[:, keep].T @ (
            jacobian.T @ residual / scale)) / scale
        constrained = tuple(bool(v) for v in np.abs(vectors[:, keep]).max(axis=1) > 0.5) \
            if keep.any() else (False, False, False)
        used = int(ok.sum())
        update = np.eye(4)
        update[:3, :3] = _axis_angle(axis, float(step[0]))
        update[:3, 3] = step[1] * e1 + step[2] * e2
        D = update @ D
        if abs(step[0]) < 1e-7 and math.hypot(step[1], step[2]) < 1e-6:
            break
    return D, used, constrained


def refine_with_ground_plane(source: np.ndarray, target: np.ndarray, T_init: np.ndarray, *,
                             distance_threshold_m: float, max_correspondence_distance: float,
                             max_iterations: int = 30, max_tilt_deg: float = 5.0,
                             max_height_m: float | None = None,
                             rng: np.random.Generator | None = None
                             ) -> tuple[np.ndarray, GroundPlaneInfo]:
    """Refine T_init (4, 4, source -> target) with both clouds' ground plane; see the module
    docstring. source (N, 3), target (M, 3) in metres, each in its own frame.
    `distance_threshold_m`: the plane fit's inlier distance (the returns' noise on the ground);
    `max_correspondence_distance`: the structure ICP's pair distance; corrections beyond
    `max_tilt_deg` or `max_height_m` (None: `max_correspondence_distance`) mean T_init is not
    near enough, or the two planes are not one surface: T_init is returned unchanged.
    Returns (T_target_source (4, 4), GroundPlaneInfo)."""
    source = _check_points(source, 'source')
    target = _check_points(target, 'target')
    T_init = np.asarray(T_init, dtype=np.float64)
    if T_init.shape != (4, 4) or not np.all(np.isfinite(T_init)):
        raise ValueError(f'T_init must be a finite (4, 4) matrix, got shape {T_init.shape}')
    for name, value in (('distance_threshold_m', distance_threshold_m),
                        ('max_correspondence_distance', max_correspondence_distance),
                        ('max_tilt_deg', max_tilt_deg)):
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f'{name} must be a finite number > 0, got {value}')
    if max_iterations < 1:
        raise ValueError(f'max_iterations must be >= 1, got {max_iterations}')
    max_height_m = max_correspondence_distance if max_height_m is None else max_height_m
    rng = np.random.default_rng(0) if rng is None else rng

    source_plane = fit_plane(source, distance_threshold_m=distance_threshold_m, rng=rng)
    if source_plane is None:
        return T_init, GroundPlaneInfo(False, 'no plane in the source')
    moved = apply_transform(source, T_init)  # (N, 3) in the target frame
    ground_source = np.abs(source_plane.distance(source)) <= distance_threshold_m
    normal_s, offset_s = _least_squares_plane(moved[ground_source])
    # the target's ground: only among the target points near where the pose puts it
    near = np.abs(target @ normal_s + offset_s) <= max(max_height_m, 2.0 * distance_threshold_m)
    target_plane = fit_plane(target[near], distance_threshold_m=distance_threshold_m, rng=rng)
    if target_plane is None:
        return T_init, GroundPlaneInfo(False, 'no ground plane in the target near the pose',
                                       source_ground_points=int(ground_source.sum()))
    normal_t, offset_t = target_plane.normal, target_plane.offset
    if normal_t @ normal_s < 0.0:
        normal_t, offset_t = -normal_t, -offset_t
    ground_target = np.abs(target @ normal_t + offset_t) <= distance_threshold_m
    # a street or a hall floor is not one plane to a tenth of a degree over 40 m: both fits
    # only over the ground both sensors see (each side's ground within `region` of the other's)
    region = 4.0 * max_correspondence_distance
    both_source = ground_source.copy()
    both_source[ground_source] = np.isfinite(cKDTree(target[ground_target]).query(
        moved[ground_source], distance_upper_bound=region)[0])
    both_target = ground_target.copy()
    both_target[ground_target] = np.isfinite(cKDTree(moved[both_source]).query(
        target[ground_target], distance_upper_bound=region)[0]) if both_source.any() else False
    if min(both_source.sum(), both_target.sum()) < MIN_PLANE_POINTS:
        return T_init, GroundPlaneInfo(False, 'too little ground seen by both sensors',
                                       source_ground_points=int(both_source.sum()),
                                       target_ground_points=int(both_target.sum()))
    normal_s, offset_s = _least_squares_plane(moved[both_source])
    normal_t, offset_t = _least_squares_plane(target[both_target])
    if normal_t @ normal_s < 0.0:
        normal_t, offset_t = -normal_t, -offset_t
    ground_source = both_source | ground_source
    tilt_deg = math.degrees(math.acos(float(np.clip(normal_s @ normal_t, -1.0, 1.0))))
    centroid = moved[both_source].mean(axis=0)  # on the source's ground
    centroid -= (normal_s @ centroid + offset_s) * normal_s
    height_m = float(normal_t @ centroid + offset_t)  # its height over the target's ground
    counts = dict(source_ground_points=int(both_source.sum()),
                  target_ground_points=int(both_target.sum()))
    if tilt_deg > max_tilt_deg or abs(height_m) > max_height_m:
        return T_init, GroundPlaneInfo(
            False, f'the grounds disagree by {tilt_deg:.2f} deg / {height_m:.3f} m (limits '
                   f'{max_tilt_deg} deg / {max_height_m} m)', **counts)
    level = np.eye(4)  # the source's ground onto the target's
    level[:3, :3] = _rotation_between(normal_s, normal_t)
    level[:3, 3] = centroid - level[:3, :3] @ centroid - height_m * normal_t
    T_level = level @ T_init

    source_rest = apply_transform(source[~ground_source], T_level)  # off the ground
    target_rest = target[~ground_target]
    if min(len(source_rest), len(target_rest)) < MIN_PLANE_POINTS:
        return T_level, GroundPlaneInfo(True, 'too little structure off the ground: tilt and '
                                              'height only', tilt_correction_deg=tilt_deg,
                                        height_correction_m=-height_m, **counts)
    source_is_fixed = len(source_rest) >= len(target_rest)  # normals from the denser cloud
    fixed, moving = (source_rest, target_rest) if source_is_fixed else (target_rest,
                                                                         source_rest)
    tree = cKDTree(fixed)
    normals = _normals(fixed, tree, radius_m=2.0 * max_correspondence_distance, max_nn=30)
    D, pairs, constrained = _planar_icp(moving, fixed, normals, tree, axis=normal_t,
                                        max_correspondence_distance=max_correspondence_distance,
                                        max_iterations=max_iterations)
    if source_is_fixed:  # D maps the target onto the levelled source
        D = np.linalg.inv(D)
    T = D @ T_level
    yaw_deg = math.degrees(math.atan2(float(normal_t @ np.array([D[2, 1] - D[1, 2],
                                                                  D[0, 2] - D[2, 0],
                                                                  D[1, 0] - D[0, 1]])),
                                      float(np.trace(D[:3, :3]) - 1.0)))
    return T, GroundPlaneInfo(True, tilt_correction_deg=tilt_deg, height_correction_m=-height_m,
                              yaw_correction_deg=yaw_deg,
                              shift_correction_m=float(np.linalg.norm(D[:3, 3])),
                              num_structure_pairs=pairs, constrained=constrained, **counts)
