"""Local descriptors: patches -> local reference frame -> spherical voxels -> 3DCCN or handcrafted.

`describe_keypoints` runs the geometric stages (numpy) and returns the normalized spherical grids;
`DescriptorExtractor` turns grids into L2-normalized descriptors, either with the 3DCCN network
(batched, `torch.inference_mode`, on the configured device) or with the grid itself flattened
(the `handcrafted` preset: no network, no weights). `describe_fpfh` is the point-based
alternative without spherical voxels (descriptor kind 'fpfh', the paper's "without SV" row):
Open3D's FPFH at the keypoints over the same support radius as the patches.
"""
from __future__ import annotations

from dataclasses import dataclass
import time

import numpy as np

from vrhcf_core.config import DESCRIPTOR_KINDS, PatchConfig, VoxelGridConfig
from vrhcf_core.lrf import align_patch_set, compute_lrf_set
from vrhcf_core.patches import extract_patch_set
from vrhcf_core.voxelization import normalize_grid, spherical_voxelize_set

__all__ = ['DESCRIPTOR_KINDS', 'DescriptorExtractor', 'SphericalGrids', 'describe_fpfh',
           'describe_keypoints', 'grids_from_config', 'resolve_device']

# FPFH normals from a third of the feature radius (0.1 m for the paper's r = 0.3 m: 4 voxels of
# 0.025 m, Open3D's tutorial ratio of normal to feature radius is 2 : 5 voxels).
FPFH_NORMAL_RADIUS_RATIO = 1.0 / 3.0
FPFH_NORMAL_MAX_NN = 30
FPFH_FEATURE_MAX_NN = 200


@dataclass
class SphericalGrids:
    grids: np.ndarray  # (K, R, Lat, Lon) float32, normalized
    lrf: np.ndarray  # (K, 3, 3) rows = local x, y, z axes
    counts: np.ndarray  # (K,) real neighbours per patch
    timings: dict


def describe_keypoints(points: np.ndarray, centers: np.ndarray, *, radius_m: float,
                       num_points: int, num_radial: int, num_latitude: int, num_longitude: int,
                       soft: bool, normalization: str,
                       rng: np.random.Generator | None = None,
                       lrf_radius_m: float | None = None,
                       lrf_points: np.ndarray | None = None) -> SphericalGrids:
    """Normalized spherical voxel grids of the patches around `centers` (K, 3) in `points`.

    `lrf_radius_m` (None: `radius_m`): the frames are computed on the patches of that radius
    in `lrf_points` (None: `points`), the grids still on the `radius_m` patches."""
    timings = {}
    start = time.perf_counter()
    # The patches as distinct points with multiplicities (vrhcf_core.patches.PatchSet): the
    # grids of the dense (K, P, 3) patches for 40 % of the work on 0.05 m clouds.
    patch_set = extract_patch_set(points, centers, radius_m=radius_m, num_points=num_points,
                                  rng=rng)
    counts = patch_set.counts
    timings['patches'] = time.perf_counter() - start
    start = time.perf_counter()
    if lrf_radius_m is None:
        lrf = compute_lrf_set(patch_set, radius_m=radius_m)  # (K, 3, 3)
    else:  # a wider support for the frames (patches.lrf_scale)
        wide = extract_patch_set(points if lrf_points is None else lrf_points, centers,
                                 radius_m=lrf_radius_m, num_points=num_points, rng=rng)
        lrf = compute_lrf_set(wide, radius_m=lrf_radius_m)
    local = align_patch_set(patch_set, lrf)  # (T, 3)
    timings['lrf'] = time.perf_counter() - start
    start = time.perf_counter()
    grids = spherical_voxelize_set(local, patch_set, radius_m=radius_m, num_radial=num_radial,
                                   num_latitude=num_latitude, num_longitude=num_longitude,
                                   soft=soft)  # (K, R, Lat, Lon)
    grids = normalize_grid(grids, method=normalization)
    timings['voxelize'] = time.perf_counter() - start
    return SphericalGrids(grids=grids, lrf=lrf, counts=counts, timings=timings)


def grids_from_config(points: np.ndarray, centers: np.ndarray, patches: PatchConfig,
                      voxel_grid: VoxelGridConfig, *,
                      rng: np.random.Generator | None = None,
                      lrf_points: np.ndarray | None = None) -> SphericalGrids:
    """`describe_keypoints` with the options of the patch and voxel grid stages (the frames'
    wider support of `patches.lrf_scale` taken in `lrf_points`, default `points`)."""
    lrf_radius = None if patches.lrf_scale == 1.0 else patches.radius_m * patches.lrf_scale
    return describe_keypoints(points, centers, radius_m=patches.radius_m,
                              num_points=patches.num_points, num_radial=voxel_grid.num_radial,
                              num_latitude=voxel_grid.num_latitude,
                              num_longitude=voxel_grid.num_longitude, soft=voxel_grid.soft,
                              normalization=voxel_grid.normalization, rng=rng,
                              lrf_radius_m=lrf_radius, lrf_points=lrf_points)


def describe_fpfh(points: np.ndarray, centers: np.ndarray, *, radius_m: float) -> np.ndarray:
    """FPFH (33 bins) of `centers` (K, 3) over the cloud `points` (N, 3), L2-normalized (K, 33).

    Each centre must be a point of `points` (keypoints are sampled from the cloud); its FPFH uses
    the neighbours within `radius_m` (at most FPFH_FEATURE_MAX_NN) and normals estimated within
    `radius_m * FPFH_NORMAL_RADIUS_RATIO`. Computed on the part of the cloud that can influence
    a centre (within 2 radii plus a normal radius), which gives the same features as the whole
    cloud (test_descriptors_fpfh.py compares the two). Open3D's own `indices` argument is not
    used: in Open3D 0.20 it gave histograms different from the whole-cloud computation.
    """
    import open3d as o3d
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    centers = np.asarray(centers, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or centers.ndim != 2 or centers.shape[1] != 3:
        raise ValueError(f'points and centers must have shape (N, 3) and (K, 3), got '
                         f'{points.shape} and {centers.shape}')
    if not (np.isfinite(radius_m) and radius_m > 0.0):
        raise ValueError(f'radius_m must be finite and > 0, got {radius_m}')
    if len(centers) == 0:
        return np.zeros((0, 33), dtype=np.float32)
    tree = cKDTree(points)
    distance, _ = tree.query(centers)
    if distance.max() > 1e-6:
        raise ValueError(f'centers must be points of the cloud; one lies {distance.max():.3g} m '
                         f'from it')
    normal_radius_m = radius_m * FPFH_NORMAL_RADIUS_RATIO
    reach = cKDTree(centers).query(points, distance_upper_bound=2.0 * radius_m
                                   + normal_radius_m)[0]
    support = points[np.isfinite(reach)]  # (N', 3), the centres included (distance 0)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(support))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(
        radius=normal_radius_m, max_nn=FPFH_NORMAL_MAX_NN))
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=FPFH_FEATURE_MAX_NN))
    rows = cKDTree(support).query(centers)[1]  # (K,)
    data = np.asarray(feature.data, dtype=np.float32).T[rows]  # (K, 33)
    norms = np.linalg.norm(data, axis=1, keepdims=True)
    return data / np.maximum(norms, 1e-12)


def resolve_device(device: str) -> str:
    """'auto' -> 'cuda' when available, else 'cpu'; an explicit 'cuda' without CUDA is an error."""
    import torch

    if device == 'auto':
        return 'cuda' if torch.cuda.is_available() else 'cpu'
    if device.startswith('cuda') and not torch.cuda.is_available():
        raise ValueError(f'device: {device!r} requested but CUDA is not available here')
    if device != 'cpu' and not device.startswith('cuda'):
        raise ValueError(f"device: must be 'auto', 'cpu' or 'cuda[:N]', got {device!r}")
    return device


class DescriptorExtractor:
    """Grids (K, R, Lat, Lon) -> descriptors (K, D), L2-normalized float32.

    `model` is the trained `CylindricalConvNet` (kept as `self.model`); descriptors come from its
    inference twin (`inference.fuse_for_inference`) at `precision`, built on first use.
    `calibration`: a callable returning grids (N, R, Lat, Lon) like the ones this extractor
    will see, for an int8 twin's scales (without it, int8 is neither measured nor taken).
    """

    def __init__(self, model=None, *, device: str = 'cpu', batch_size: int = 256,
                 precision: str = 'auto', calibration=None) -> None:
        self.model = model
        self.device = device
        self.batch_size = batch_size
        self.precision = precision
        self.calibration = calibration
        self._runner = None
        if model is not None:
            self.model = model.to(device).eval()

    @property
    def kind(self) -> str:
        """The DESCRIPTOR_KINDS entry this extractor computes ('fpfh' is `describe_fpfh`)."""
        return 'handcrafted' if self.model is None else 'network'

    @property
    def runner(self):
        """The network that computes descriptors (`FusedInferenceNet` or its int8 twin
        `QuantizedInferenceNet`), built once."""
        if self._runner is None and self.model is not None:
            from vrhcf_core.inference import fuse_for_inference

            self._runner = fuse_for_inference(self.model, self.precision,
                                              calibration=self.calibration)
        return self._runner

    def __call__(self, grids: np.ndarray) -> np.ndarray:
        if self.model is None:
            return _handcrafted(grids)
        return self.join([self.describe_batch(grids, rows) for rows in self.batches(len(grids))])

    def batches(self, count: int) -> list[slice]:
        """The row slices of ``count`` grids that `__call__` runs through the network."""
        return [slice(start, min(count, start + self.batch_size))
                for start in range(0, count, self.batch_size)]

    def describe_batch(self, grids: np.ndarray, rows: slice) -> np.ndarray:
        """Descriptors (B, D) of ``grids[rows]``, one of `batches` (network extractors only)."""
        import torch

        with torch.inference_mode():
            batch = torch.from_numpy(np.ascontiguousarray(grids[rows])).to(self.device)
            return self.runner(batch).float().cpu().numpy()

    def join(self, outputs: list[np.ndarray]) -> np.ndarray:
        """`describe_batch` results in batch order as one (K, D) array."""
        if not outputs:
            dim = int(getattr(self.model, 'descriptor_dim', 32))
            return np.zeros((0, dim), dtype=np.float32)
        return np.concatenate(outputs, axis=0)


def _handcrafted(grids: np.ndarray) -> np.ndarray:
    """The normalized grid as a descriptor, made independent of the LRF's x axis.

    A rotation about the local z axis is a circular shift along longitude, and the magnitude of
    the DFT along that axis does not change under circular shifts, so |rfft| over longitude
    plays the role of the network's longitude max-pool: the weakly repeatable x axis of the LRF
    no longer matters. The square root first evens out dense and sparse voxels (measured on the
    real office1 Kinect frame against a 2x sparser rotated copy: nearest-neighbour match recall
    0.64 for the plain flattened grid, 0.86 with |rfft|, 0.97 with |rfft(sqrt)|).
    """
    spectrum = np.abs(np.fft.rfft(np.sqrt(np.maximum(grids, 0.0)), axis=-1))  # (K, R, Lat, F)
    flat = spectrum.reshape(grids.shape[0], -1).astype(np.float32)  # (K, R * Lat * F)
    norms = np.linalg.norm(flat, axis=1, keepdims=True)
    return flat / np.maximum(norms, 1e-12)
