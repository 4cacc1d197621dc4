"""Overlap of a registration pair under its ground truth, measured from both sides.

Definition (used by the simulator, the real-scan pairs and their files):

- both clouds are thinned by a `probe_voxel_m` (0.05 m) centroid filter, so the measure does
  not depend on either cloud's density;
- `overlap_source`: share of the thinned source points, mapped by T_target_source, that have a
  (full-resolution) target point within `radius_m` (0.1 m);
- `overlap_target`: the same from the target side (thinned target points with a source point
  within `radius_m` after the source is mapped into the target frame);
- `overlap` = min(overlap_source, overlap_target): a LiDAR sweep that sees all of the camera's
  view but ten times more besides has a high source-side and a low target-side overlap, and
  the pair is only as easy as its lower side.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from vrhcf_core.preprocess import voxel_downsample
from vrhcf_core.transforms import apply_transform

__all__ = ['OVERLAP_PROBE_VOXEL_M', 'OVERLAP_RADIUS_M', 'Overlap', 'check_overlap_range',
           'measure_overlap']

OVERLAP_RADIUS_M = 0.1
OVERLAP_PROBE_VOXEL_M = 0.05


@dataclass(frozen=True)
class Overlap:
    """Both sides of a pair's overlap (shares in [0, 1]) and the radius they were measured at."""

    source: float
    target: float
    radius_m: float = OVERLAP_RADIUS_M

    @property
    def overlap(self) -> float:
        return min(self.source, self.target)

    def as_meta(self) -> dict:
        """The keys pairs record: overlap, overlap_source, overlap_target, overlap_radius_m."""
        return {'overlap': self.overlap, 'overlap_source': self.source,
                'overlap_target': self.target, 'overlap_radius_m': self.radius_m}


def _share_near(probe: np.ndarray, cloud: np.ndarray, radius_m: float) -> float:
    if len(probe) == 0 or len(cloud) == 0:
        return 0.0
    distance, _ = cKDTree(cloud).query(probe, k=1, distance_upper_bound=radius_m)
    return float(np.mean(np.isfinite(distance)))


def measure_overlap(source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray, *,
                    radius_m: float = OVERLAP_RADIUS_M,
                    probe_voxel_m: float = OVERLAP_PROBE_VOXEL_M) -> Overlap:
    """Overlap of source (N, 3) and target (M, 3) under T_target_source (4, 4); see the module
    docstring for the definition."""
    if radius_m <= 0.0:
        raise ValueError(f'radius_m must be > 0, got {radius_m}')
    if probe_voxel_m <= 0.0:
        raise ValueError(f'probe_voxel_m must be > 0, got {probe_voxel_m}')
    source_in_target = apply_transform(np.asarray(source, dtype=np.float64), T_target_source)
    target = np.asarray(target, dtype=np.float64)
    if len(source_in_target) == 0 or len(target) == 0:
        return Overlap(0.0, 0.0, radius_m)
    source_probe = voxel_downsample(source_in_target, probe_voxel_m)
    target_probe = voxel_downsample(target, probe_voxel_m)
    return Overlap(source=_share_near(source_probe, target, radius_m),
                   target=_share_near(target_probe, source_in_target, radius_m),
                   radius_m=float(radius_m))


def check_overlap_range(overlap: tuple[float, float] | None,
                        name: str = 'overlap') -> tuple[float, float] | None:
    """Validate an (min, max) overlap range: 0 <= min < max <= 1 (None passes)."""
    if overlap is None:
        return None
    try:
        low, high = (float(v) for v in overlap)
    except (TypeError, ValueError) as exc:
        raise ValueError(f'{name} must be (min, max), got {overlap!r}') from exc
    if not 0.0 <= low < high <= 1.0:
        raise ValueError(f'{name} must satisfy 0 <= min < max <= 1, got ({low}, {high})')
    return low, high
