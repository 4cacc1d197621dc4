"""Structure refinement: the last pose stage, on the scene's surfaces at fine resolution.

The registration's ICP polishes on the clouds the descriptors were computed on (the preset's
voxels: 0.25 m for `outdoor`) and matches points to points. Two LiDARs of one rig (a sparse
side sensor against the roof one) see the same walls, poles and ground but never the same
points: their returns lie on different rings. `refine_on_structure` refines a pose by
point-to-plane ICP on finer clouds (`pose.structure_voxel_m`), the planes taken from the
cloud that covers more of the scene (more occupied cells of the ICP distance: the roof LiDAR's,
not a side sensor's rings, however many returns those hold near it): a sparse sensor's
returns are slid along the surfaces they lie on, not pulled to the other sensor's nearest
return. Coarse to fine: twice the ICP distance, then the ICP distance.

With `ground_plane` the ground takes the place of the six-degree ICP (`vrhcf_core.ground`:
tilt and height from the ground both sensors see, then the rotation about it and the shift along
it by point-to-plane ICP on the structure off it).

A refinement that leaves clearly fewer of the moving cloud's points on the model's surfaces
(FITNESS_TOLERANCE) than the pose it started from is not taken (ICP can slide along a
corridor): T_init is returned. A small loss is no sign of a worse pose: point-to-plane ICP
trades a point's nearest neighbour for its surface.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np
from scipy.spatial import cKDTree

from vrhcf_core.ground import GroundPlaneInfo, refine_with_ground_plane
from vrhcf_core.pose import refine_icp
from vrhcf_core.preprocess import occupied_voxels
from vrhcf_core.transforms import apply_transform, inverse_transform

__all__ = ['StructureInfo', 'refine_on_structure']

MIN_POINTS = 16
# the share of the moving cloud within the ICP distance may fall by this much: on the rig pairs
# of real roof scans (MODEL_CARD.md) refinements that improved the pose lost up to 0.004
FITNESS_TOLERANCE = 0.02
# the moving cloud's points the ICP and its fitness use: a random subset bounds the time of a
# full street scan (46-78 k points) and leaves a sparse sensor's returns all in
MAX_MOVING_POINTS = 20000


@dataclass(frozen=True)
class StructureInfo:
    """What `refine_on_structure` did: applied (False: T_init returned, `reason` says why),
    which cloud gave the planes ('source' | 'target'), the fitness (share of the moving cloud's
    points within the ICP distance of the model, higher is better) before and after, and the
    ground step's own info when it ran."""

    applied: bool
    reason: str = ''
    model: str = ''
    fitness_before: float = 0.0
    fitness_after: float = 0.0
    ground: GroundPlaneInfo | None = field(default=None)


def _fitness(moving: np.ndarray, tree: cKDTree, T: np.ndarray, distance_m: float) -> float:
    distance, _ = tree.query(apply_transform(moving, T), distance_upper_bound=distance_m)
    return float(np.isfinite(distance).mean())


def refine_on_structure(source: np.ndarray, target: np.ndarray, T_init: np.ndarray, *,
                        max_correspondence_distance: float, max_iterations: int = 30,
                        ground_plane: bool = False, ground_distance_m: float = 0.04,
                        rng: np.random.Generator | None = None,
                        max_moving_points: int | None = MAX_MOVING_POINTS
                        ) -> tuple[np.ndarray, StructureInfo]:
    """Refine T_init (4, 4, source -> target) by point-to-plane ICP on source (N, 3) and
    target (M, 3) (metres, each in its own frame), normals from the cloud that covers more of
    the scene; see the module docstring. The other, moving cloud takes part with at most
    `max_moving_points` of its points, drawn by `rng` (None: all). Returns (T_target_source
    (4, 4), StructureInfo).
    ValueError for bad arguments; a refinement that does not apply is T_init with the reason."""
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    for name, cloud in (('source', source), ('target', target)):
        if cloud.ndim != 2 or cloud.shape[1] != 3 or not np.all(np.isfinite(cloud)):
            raise ValueError(f'{name} must be a finite (N, 3) array, got shape {cloud.shape}')
    T_init = np.asarray(T_init, dtype=np.float64)
    if T_init.shape != (4, 4) or not np.all(np.isfinite(T_init)):
        raise ValueError(f'T_init must be a finite (4, 4) matrix, got shape {T_init.shape}')
    if not (math.isfinite(max_correspondence_distance) and max_correspondence_distance > 0.0):
        raise ValueError(f'max_correspondence_distance must be > 0, got '
                         f'{max_correspondence_distance}')
    if max_iterations < 1:
        raise ValueError(f'max_iterations must be >= 1, got {max_iterations}')
    if min(len(source), len(target)) < MIN_POINTS:
        return T_init, StructureInfo(False, f'too few points (source {len(source)}, target '
                                            f'{len(target)}; need {MIN_POINTS})')
    # the planes from the cloud that covers more: ICP moves the other one onto them
    source_is_model = (occupied_voxels(source, max_correspondence_distance)
                       >= occupied_voxels(target, max_correspondence_distance))
    model, moving = (source, target) if source_is_model else (target, source)
    if max_moving_points is not None and len(moving) > max_moving_points:
        generator = np.random.default_rng(0) if rng is None else rng
        moving = moving[np.sort(generator.choice(len(moving), max_moving_points, replace=False))]
    tree = cKDTree(model)

    def moving_to_model(T: np.ndarray) -> np.ndarray:
        return inverse_transform(T) if source_is_model else T

    before = _fitness(moving, tree, moving_to_model(T_init), max_correspondence_distance)
    ground = None
    if ground_plane:
        T, ground = refine_with_ground_plane(
            source, target, T_init, distance_threshold_m=ground_distance_m,
            max_correspondence_distance=max_correspondence_distance,
            max_iterations=max_iterations, rng=rng)
        refined = moving_to_model(T)
    else:
        refined = moving_to_model(T_init)
        for distance in (2.0 * max_correspondence_distance, max_correspondence_distance):
            refined, _, _ = refine_icp(moving, model, refined,
                                       max_correspondence_distance=distance,
                                       max_iterations=max_iterations, point_to_plane=True,
                                       target_tree=tree)
    after = _fitness(moving, tree, refined, max_correspondence_distance)
    info = dict(model='source' if source_is_model else 'target', fitness_before=before,
                fitness_after=after, ground=ground)
    if after < before - FITNESS_TOLERANCE:
        return T_init, StructureInfo(False, f'fitness fell from {before:.3f} to {after:.3f}',
                                     **info)
    if ground is not None and not ground.applied:
        return T_init, StructureInfo(False, f'ground plane: {ground.reason}', **info)
    return moving_to_model(refined), StructureInfo(True, **info)
