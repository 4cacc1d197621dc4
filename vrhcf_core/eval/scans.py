"""Cross-source pairs derived from real scans, the transform known by construction.

One real scan (a single cloud: RGB-D fragment, laser scan, Kinect frame, ...) is degraded into
two variants of itself:

- source: the scan on a fine voxel grid (U(0.01, 0.02) m), as a Kinect-like cloud;
- target, by `variant`:
  'density'  the scan at another density: a coarse voxel grid (U(0.04, 0.08) m) or a random
             subsample (10-30 % of the points);
  'sfm'      SfM-like: a 0.03-0.05 m grid (finer for scans under 5 m across) thinned by a
             smooth random density field, Gaussian noise (std U(0.005, 0.015) m), 3-10 holes
             (discs of 5-15 % of the scan's size, 0.03-0.4 m) and 5 % outliers (half
             floating within 0.3 m of surfaces, half spread over the bounding box);
  'lidar'    a LiDAR-like re-scan, the family training sees (`_lidar_variant`): 70 % a
             spinning LiDAR of 16 / 32 / 64 / 128 evenly spread rings (vertical field of view
             drawn, `vrhcf_core.sim.SpinningLidar.rescan_points`), 30 % a Livox-style
             non-repetitive pattern (rosette or Mid-360-like, `vrhcf_core.sim.LivoxLidar`);
             placed near the scan's own origin, near its centre or outside the mapped part;
             its spin axis the scan's direction of least spread tilted by 0-45 deg; a blind
             zone of 0.3-1.5 m; returns first hits on discs around the scan's points; the
             target thinned to 1-10 k points within 0.1 of the source (the other sensor's
             view), and the source kept to within 0.5 of what the LiDAR saw;
  'lidar_unseen' (HELDOUT_VARIANTS: evaluation only, `mine_scans` refuses it) another LiDAR
             family: Hesai-like ring tables (a dense band near the horizon, per-ring staggered
             azimuths, or a 104 deg dome), always outside the mapped part beside it, pitched
             5-35 deg, 3 cm range noise quantized to 1 cm, returns thinned with range,
             1.5-11 k points in the overlap;
- 'rig' (`make_rig_pair`, evaluation only): a sparse side LiDAR (16 / 32 rings, tilted 35-55
  deg sideways, mounted beside and below the roof sensor) re-scanning a real roof LiDAR scan;
  source the roof scan within 20-40 m, target the side scan in its own frame, the ground truth
  the extrinsic, no random motion; `sweeps` N > 1: the side sensor's N sweeps of the static
  scene (each at its own firing-azimuth phase and with its own range noise, as a spinning LiDAR
  that is not phase-locked) accumulated by `vrhcf_core.accumulate` (voxel means), the roof the
  one real scan;
- both are cropped to overlapping slabs along a random direction of the scan's main plane and
  redrawn until the measured overlap (`vrhcf_core.sim.overlap.measure_overlap`: min of the
  source- and target-side shares within 0.1 m) lies in `overlap`;
- the source is moved by a random rigid transform (any rotation, up to 1 m):
  T_target_source = its inverse.

Each pair is deterministic per (scan name, variant, index, seed) and built when loaded.

Street scale: a scan with over a tenth of its points beyond `preprocess.STREET_EXTENT_M` (8 m)
of its median (car LiDARs, a factory hall; `preprocess.is_street_scale`) is made pairs at
1 / STREET_SCALE (5) of its size and scaled back, so every room-sized length above (voxels,
holes, crops, the 0.1 m overlap radius, the 1 m motion) is 5x longer, as the `outdoor` preset
is `fast` with every length x5; sensor noise and blind zones stay in metres. Training mines such
pairs at 1 / 5 (`vrhcf_core/training/mining.py`).

Split: whole scans, never parts of one, are held out for evaluation (`HELDOUT_SCANS`); scans of
the same place are kept on one side. Training (`vrhcf train --real DIR`) only ever reads the
'train' split; a scan not named in either list (a user's own scans) counts as 'train'.
"""
from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import replace
import math
import os
from pathlib import Path
import zlib

import numpy as np
from scipy.spatial import cKDTree

from vrhcf_core.accumulate import SweepAccumulator
from vrhcf_core.eval.datasets import DatasetError, read_point_cloud
from vrhcf_core.eval.pair_protocol import InMemoryPair
from vrhcf_core.pose import _neighbourhood_spread
from vrhcf_core.preprocess import is_street_scale, voxel_downsample
from vrhcf_core.sim.overlap import check_overlap_range, measure_overlap
from vrhcf_core.sim.sensors import LivoxLidar, SpinningLidar
from vrhcf_core.transforms import apply_transform, inverse_transform, random_transform

__all__ = ['ALL_VARIANTS', 'DEFAULT_OVERLAP', 'HELDOUT_SCANS', 'HELDOUT_VARIANTS', 'RIG_OVERLAP',
           'RIG_SWEEP_VOXEL_M',
           'SCAN_SUFFIXES', 'SPLITS', 'STREET_SCALE', 'TRAIN_SCANS', 'VALIDATION_FIRST_INDEX',
           'VARIANTS', 'ScanDataset', 'ScanPair', 'find_scans', 'length_scale', 'load_scan',
           'make_rig_pair', 'make_scan_pair', 'scan_split']

VARIANTS = ('density', 'sfm', 'lidar')
# variants no training reads (`mine_scans` refuses them): a LiDAR family to report held-out
# RR on beside the in-distribution 'lidar'
HELDOUT_VARIANTS = ('lidar_unseen', 'rig')
ALL_VARIANTS = VARIANTS + HELDOUT_VARIANTS
# 'validation': pairs of the training scans at pair indices no training or confidence fit
# reads (from VALIDATION_FIRST_INDEX on), for choosing knobs without touching the held-out scans
SPLITS = ('train', 'validation', 'heldout', 'all')
VALIDATION_FIRST_INDEX = 1000
SCAN_SUFFIXES = ('.npy', '.pcd', '.ply')
DEFAULT_OVERLAP = (0.2, 0.7)
RIG_OVERLAP = (0.15, 0.45)  # a side LiDAR sees about a third of what the roof one does
RIG_SWEEP_VOXEL_M = 0.05  # the side sweeps' accumulation grid (`sweeps` > 1)
BASE_VOXEL_M = 0.01  # every scan is brought to this grid first (bounds the cost)
MAX_SCAN_POINTS = 150_000
# Street-scale scans (`preprocess.is_street_scale`: over a tenth of the points farther than
# `preprocess.STREET_EXTENT_M` from the scan's median) are made pairs at 1 / STREET_SCALE of
# their size and scaled back: the room-sized degradations (voxels, holes, overlap radius, the
# source's motion) then grow with them, as the `outdoor` preset is `fast` with every length
# x STREET_SCALE.
STREET_SCALE = 5.0

# Held out for evaluation, never trained or tuned on (the shared real_scans/ and kinect_pcl/
# sets; see their README for sensors and licences). One place per line: scans of one place
# stay together.
HELDOUT_SCANS = {
    'sun3d_home_at_cloud_bin_2': 'indoor RGB-D (3DMatch fragment, fused Xtion)',
    'open3d_feature_cloud_bin_0': 'indoor RGB-D (3DMatch-style fragment; with _1, one place)',
    'open3d_feature_cloud_bin_1': 'indoor RGB-D (3DMatch-style fragment; with _0, one place)',
    'eth_indoor_laser_0': 'indoor tilting laser (with _1, one room)',
    'eth_indoor_laser_1': 'indoor tilting laser (with _0, one room)',
    'office1': 'Kinect frame (organized 640 x 480 PCD)',
    # real_lidar/: one rig, the same instant (OpenCalib lidar2lidar): outdoor held-out scans
    'pandar64_street_c': 'Pandar64 car LiDAR, street (with pandarqt_short_range, one rig)',
    'pandarqt_short_range': 'PandarQT car LiDAR (with pandar64_street_c, one rig)',
}
TRAIN_SCANS = {
    'scannet_scene0000_00': 'indoor RGB-D reconstruction',
    'sunrgbd_000017': 'single depth-camera frame',
    'kitti_000008': 'Velodyne HDL-64E, street',
    'nuscenes_lidar_top': '32-beam LiDAR, street',
    'pcl_table_scene_stereo': 'stereo camera frame, table top',
    'pcl_five_people_kinect': 'Kinect frame, people in a room',
    'frame_20121214T142255.814212': 'Kinect frame (organized PCD; three frames of one scene)',
    'frame_20121214T142256.068683': 'Kinect frame (organized PCD; three frames of one scene)',
    'frame_20121214T142256.332395': 'Kinect frame (organized PCD; three frames of one scene)',
    'pandar64_street_a': 'Pandar64 car LiDAR, street (with _b, one drive)',
    'pandar64_street_b': 'Pandar64 car LiDAR, street (with _a, one drive)',
    'lidar_factory_hall': 'roof LiDAR, a factory calibration hall',
}


def scan_split(name: str) -> str:
    """'heldout' for the scans in HELDOUT_SCANS, else 'train' (a user's own scans included)."""
    return 'heldout' if name in HELDOUT_SCANS else 'train'


def find_scans(root: str | Path, *, split: str = 'all', max_depth: int = 2) -> list[Path]:
    """Scan files (.npy/.pcd/.ply) under `root` (or `root` itself when a file), up to
    `max_depth` folders down, sorted by name; filtered to `split` by file stem."""
    if split not in SPLITS:
        raise DatasetError(f'split must be one of {SPLITS}, got {split!r}')
    root = Path(root)
    if root.is_file():
        found = [root]
    elif root.is_dir():
        found = []
        base = len(root.parts)
        for current, dirs, files in os.walk(root):
            dirs.sort()
            if len(Path(current).parts) - base >= max_depth:
                dirs[:] = []
            found += [Path(current) / f for f in sorted(files)
                      if Path(f).suffix.lower() in SCAN_SUFFIXES]
    else:
        raise DatasetError(f'{root}: no such file or directory')
    names = [p.stem for p in found]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise DatasetError(f'{root}: several scans named {", ".join(duplicates)} (the scan name '
                           f'is the file stem and must be unique)')
    found = sorted(found, key=lambda p: p.stem)
    wanted = 'train' if split == 'validation' else split  # validation: other pairs of these
    return [p for p in found if split == 'all' or scan_split(p.stem) == wanted]


def _pair_rng(name: str, variant: str, index: int, seed: int) -> np.random.Generator:
    key = zlib.crc32(name.encode('utf-8'))  # stable across runs and machines
    return np.random.default_rng(np.random.SeedSequence(
        [key, ALL_VARIANTS.index(variant), int(index), int(seed), 0x5CA7]))


def load_scan(path: Path) -> np.ndarray:
    """(N, 3) float64 scan on the BASE_VOXEL_M grid, at most MAX_SCAN_POINTS (fixed draw)."""
    points = read_point_cloud(path).astype(np.float64)
    points = voxel_downsample(points, BASE_VOXEL_M).astype(np.float64)
    if len(points) > MAX_SCAN_POINTS:  # fixed seed: the base cloud of a scan never varies
        pick = np.random.default_rng(0).choice(len(points), MAX_SCAN_POINTS, replace=False)
        points = points[np.sort(pick)]
    if len(points) < 500:
        raise DatasetError(f'{path}: {len(points)} points on a {BASE_VOXEL_M} m grid; a scan '
                           f'pair needs at least 500')
    return points


def length_scale(scan: np.ndarray) -> float:
    """STREET_SCALE for a street-scale scan (N, 3, metres), else 1.0 (`is_street_scale`)."""
    return STREET_SCALE if is_street_scale(scan) else 1.0


def _thin_to_overlap_points(source: np.ndarray, target: np.ndarray, budget: int,
                            rng: np.random.Generator) -> np.ndarray:
    """The target thinned at random so that about `budget` of its points lie within 0.1 of the
    source (both in the scan frame): a LiDAR's point count in the other sensor's view."""
    distance, _ = cKDTree(source).query(target, distance_upper_bound=0.1)
    inside = int(np.isfinite(distance).sum())
    if inside <= budget:
        return target
    return _subsample(target, budget / inside, rng)


def _principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3,) spreads (std, ascending) and (3, 3) axes as columns, least spread first."""
    centered = points - points.mean(axis=0)
    values, vectors = np.linalg.eigh(np.cov(centered.T))
    return np.sqrt(np.maximum(values, 0.0)), vectors


def _subsample(points: np.ndarray, keep: float, rng: np.random.Generator) -> np.ndarray:
    count = max(1, int(round(keep * len(points))))
    return points[np.sort(rng.choice(len(points), count, replace=False))]


def _density_variant(scan: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    if rng.random() < 0.5:
        voxel = float(rng.uniform(0.04, 0.08))
        return voxel_downsample(scan, voxel).astype(np.float64), {'target_voxel_m': voxel}
    keep = float(rng.uniform(0.1, 0.3))
    return _subsample(scan, keep, rng), {'target_subsample': keep}


def _sfm_variant(scan: np.ndarray, rng: np.random.Generator,
                 outlier_ratio: float = 0.05) -> tuple[np.ndarray, dict]:
    size = float(np.linalg.norm(scan.max(axis=0) - scan.min(axis=0)))
    # coarse, but not so coarse that a table-top scan keeps a few hundred points
    voxel = float(rng.uniform(0.03, 0.05)) * float(np.clip(size / 5.0, 0.4, 1.0))
    points = voxel_downsample(scan, voxel).astype(np.float64)
    waves = rng.normal(0.0, 1.0, (6, 3)) * rng.uniform(1.0, 4.0, (6, 1))  # density field
    phases = rng.uniform(0.0, 2.0 * np.pi, 6)
    field_ = np.sin(points @ waves.T + phases).mean(axis=1) * 2.0
    points = points[rng.random(len(points)) < np.clip(0.6 + 0.4 * field_, 0.1, 1.0)]
    noise = float(rng.uniform(0.005, 0.015))
    points = points + rng.normal(0.0, noise, points.shape)
    num_holes = int(rng.integers(3, 11))
    keep = np.ones(len(points), dtype=bool)
    for _ in range(num_holes):
        center = points[rng.integers(len(points))]
        radius = float(np.clip(rng.uniform(0.05, 0.15) * size, 0.03, 0.4))
        keep &= np.sum((points - center) ** 2, axis=1) > radius ** 2
    points = points[keep]
    num_out = int(round(outlier_ratio / (1.0 - outlier_ratio) * len(points)))
    half = num_out // 2
    floaters = points[rng.integers(len(points), size=half)] + rng.uniform(-0.3, 0.3, (half, 3))
    low, high = points.min(axis=0), points.max(axis=0)
    spread = rng.uniform(low, high, (num_out - half, 3))
    points = np.concatenate([points, floaters, spread])[rng.permutation(len(points) + num_out)]
    return points, {'target_voxel_m': voxel, 'sfm_noise_std_m': noise, 'sfm_holes': num_holes,
                    'sfm_outlier_ratio': outlier_ratio}


def _surfel_radius(scan: np.ndarray) -> float:
    probe = scan[np.random.default_rng(0).choice(len(scan), min(2000, len(scan)),
                                                  replace=False)]
    # the 4th neighbour spans the gap between a LiDAR scan's rings, not only along one
    distance, _ = cKDTree(scan).query(probe, k=5)
    return float(np.clip(max(1.5 * np.median(distance[:, 1]), np.median(distance[:, 4])),
                         0.01, 0.15))


def _sensor_rotation(up: np.ndarray, facing: np.ndarray, tilt_deg: float,
                     rng: np.random.Generator) -> np.ndarray:
    """(3, 3) R_scan_lidar: z the scan's `up` tilted by `tilt_deg` about a random horizontal
    axis, x towards `facing` (the direction the sensor looks) as far as z allows."""
    axis = np.cross(up, rng.normal(size=3))
    axis /= np.linalg.norm(axis)
    angle = math.radians(tilt_deg)
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    z_axis = (np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * K @ K) @ up
    x_axis = facing - (facing @ z_axis) * z_axis
    if np.linalg.norm(x_axis) < 1e-6:
        x_axis = np.cross(z_axis, [1.0, 0.0, 0.0] if abs(z_axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    x_axis /= np.linalg.norm(x_axis)
    return np.stack([x_axis, np.cross(z_axis, x_axis), z_axis], axis=1)


def _outside_position(scan: np.ndarray, axes: np.ndarray, rng: np.random.Generator, *,
                      gap: tuple[float, float], height: tuple[float, float]) -> np.ndarray:
    """A point beyond the scan's extent along one of its two main horizontal axes (a gap of
    `gap` times that extent), at a height share `height` of the scan's vertical extent."""
    along = axes[:, 2] if rng.random() < 0.5 else axes[:, 1]
    side = 1.0 if rng.random() < 0.5 else -1.0
    s = scan @ along
    edge = s.max() if side > 0 else s.min()
    z = scan @ axes[:, 0]
    centre = scan.mean(axis=0)
    position = centre + (edge - centre @ along + side * rng.uniform(*gap)
                         * (s.max() - s.min())) * along
    low, high = np.percentile(z, [2.0, 98.0])
    position += (low + rng.uniform(*height) * (high - low) - centre @ axes[:, 0]) * axes[:, 0]
    return position


def _scan_up(axes: np.ndarray) -> np.ndarray:
    return axes[:, 0] * (1.0 if axes[2, 0] >= 0.0 else -1.0)


def _lidar_variant(scan: np.ndarray, rng: np.random.Generator,
                   metre: float = 1.0) -> tuple[np.ndarray, dict]:
    """The LiDAR family training sees: spinning sensors of 16-128 evenly spread rings or a
    Livox-style non-repetitive pattern, mounted up to 45 deg tilted, inside the mapped part or
    outside it, with a blind zone of 0.3-1.5 m. `metre`: one metre in the scan's units (sensor
    noise and the blind zone are physical lengths)."""
    spreads, axes = _principal_axes(scan)
    up = _scan_up(axes)
    low, high = scan.min(axis=0), scan.max(axis=0)
    center = 0.5 * (low + high)
    origin_gap_m = float(np.linalg.norm(np.maximum(low, 0.0) + np.maximum(-high, 0.0)))
    draw = rng.random()
    if origin_gap_m <= 2.0 and draw < 0.3:  # near where the scan's own sensor stood
        position, where = rng.normal(0.0, 0.15, 3), 'origin'
    elif draw < 0.65:
        position, where = center + (axes * spreads) @ rng.uniform(-0.3, 0.3, 3), 'centre'
    else:
        position = _outside_position(scan, axes, rng, gap=(0.0, 0.3), height=(0.2, 0.9))
        where = 'outside'
    tilt_deg = float(rng.uniform(0.0, 45.0))
    R = _sensor_rotation(up, scan.mean(axis=0) - position, tilt_deg, rng)
    blind_m = float(rng.uniform(0.3, 1.5)) * metre
    T_world_lidar = np.eye(4)
    T_world_lidar[:3, :3], T_world_lidar[:3, 3] = R, position
    surfel = _surfel_radius(scan)
    info = {}
    if rng.random() < 0.7:
        rings = int(rng.choice((16, 32, 64, 128)))
        fov = (float(rng.uniform(-30.0, -10.0)), float(rng.uniform(2.0, 22.0)))
        lidar = SpinningLidar(num_rings=rings, vertical_fov_deg=fov,
                              azimuth_step_deg=float(rng.uniform(0.1, 0.4)),
                              min_range_m=blind_m, max_range_m=120.0,
                              range_noise_m=float(rng.uniform(0.01, 0.03)) * metre)
        local = lidar.rescan_points(scan, T_world_lidar, rng, surfel_radius_m=surfel).points
        info = {'lidar_kind': 'spinning', 'lidar_rings': rings,
                'lidar_ring_elevations_deg': lidar.ring_elevations_deg.tolist()}
    else:
        pattern = 'rosette' if rng.random() < 0.6 else 'mid360'
        livox = LivoxLidar(pattern=pattern, fov_deg=float(rng.uniform(38.0, 80.0)),
                           points_per_second=float(rng.uniform(100_000.0, 240_000.0)),
                           min_range_m=blind_m,
                           range_noise_m=float(rng.uniform(0.01, 0.03)) * metre)
        local = livox.rescan_points(scan, T_world_lidar, rng, surfel_radius_m=surfel,
                                    start_s=float(rng.uniform(0.0, 100.0))).points
        info = {'lidar_kind': f'livox_{pattern}', 'lidar_fov_deg': livox.fov_deg}
    points = apply_transform(local.astype(np.float64), T_world_lidar)
    return points, {**info, 'lidar_family': 'train', 'lidar_position': position.tolist(),
                    'lidar_placed_near': where, 'lidar_tilt_deg': tilt_deg,
                    'lidar_blind_zone_m': blind_m, 'lidar_surfel_radius_m': surfel,
                    'lidar_overlap_points': int(round(math.exp(rng.uniform(math.log(1000.0),
                                                                           math.log(10000.0))))),
                    'T_scan_lidar': T_world_lidar.tolist()}


def _hesai_like_table(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(R,) ascending ring elevations (deg) with a dense band near the horizon, or a wide
    short-range dome; (R,) staggered per-ring azimuth offsets (deg)."""
    if rng.random() < 0.6:
        rings = int(rng.choice((40, 64, 80)))
        dense = rings // 2
        band = (float(rng.uniform(-7.0, -4.0)), float(rng.uniform(1.0, 3.0)))
        below = np.linspace(float(rng.uniform(-26.0, -16.0)), band[0], (rings - dense) // 2,
                            endpoint=False)
        above = np.linspace(band[1], float(rng.uniform(7.0, 15.0)),
                            rings - dense - len(below) + 1)[1:]
        table = np.concatenate([below, np.linspace(band[0], band[1], dense), above])
    else:
        rings = 64
        table = np.linspace(-52.0, 52.0, rings) + rng.normal(0.0, 0.2, rings)
    table = np.sort(table)
    offsets = np.resize(np.array([-3.0, -1.0, 1.0, 3.0]) * float(rng.uniform(0.5, 1.5)), rings)
    return table, offsets


def _lidar_unseen_variant(scan: np.ndarray, rng: np.random.Generator,
                          metre: float = 1.0) -> tuple[np.ndarray, dict]:
    """A second LiDAR family, never trained on: Hesai-like ring tables (a dense band near the
    horizon with staggered per-ring azimuths, or a 104 deg short-range dome), the sensor outside
    the mapped part beside it, pitched 5-35 deg towards it; 3 cm range noise quantized to 1 cm,
    returns thinned with range (the farthest keep ~40 %)."""
    _, axes = _principal_axes(scan)
    up = _scan_up(axes)
    position = _outside_position(scan, axes, rng, gap=(0.02, 0.2), height=(0.5, 1.1))
    table, offsets = _hesai_like_table(rng)
    tilt_deg = float(rng.uniform(5.0, 35.0))
    R = _sensor_rotation(up, scan.mean(axis=0) - position, tilt_deg, rng)
    T_world_lidar = np.eye(4)
    T_world_lidar[:3, :3], T_world_lidar[:3, 3] = R, position
    lidar = SpinningLidar(num_rings=len(table), elevations_deg=tuple(table.tolist()),
                          ring_azimuth_offsets_deg=tuple(offsets.tolist()),
                          azimuth_step_deg=float(rng.uniform(0.2, 0.4)),
                          min_range_m=0.5 * metre, max_range_m=120.0,
                          range_noise_m=0.03 * metre)
    surfel = _surfel_radius(scan)
    local = lidar.rescan_points(scan, T_world_lidar, rng, surfel_radius_m=surfel).points
    local = local.astype(np.float64)
    distance = np.linalg.norm(local, axis=1)
    if len(local):
        far = distance / max(float(distance.max()), 1e-6)
        local = local[rng.random(len(local)) < 1.0 - 0.6 * far ** 2]
        distance = np.linalg.norm(local, axis=1)
        step = 0.01 * metre
        local *= (np.round(distance / step) * step / np.maximum(distance, 1e-9))[:, None]
    points = apply_transform(local, T_world_lidar)
    return points, {'lidar_kind': 'hesai_like', 'lidar_family': 'unseen',
                    'lidar_rings': len(table), 'lidar_ring_elevations_deg': table.tolist(),
                    'lidar_position': position.tolist(), 'lidar_placed_near': 'outside',
                    'lidar_tilt_deg': tilt_deg, 'lidar_surfel_radius_m': surfel,
                    'lidar_overlap_points': int(round(math.exp(rng.uniform(math.log(1500.0),
                                                                           math.log(11000.0))))),
                    'T_scan_lidar': T_world_lidar.tolist()}


def _slab_shares(overlap: float, rng: np.random.Generator) -> tuple[float, float]:
    """Shares a (source: the scan's first a along the crop direction) and b (target: the last
    b) with min((a + b - 1) / a, (a + b - 1) / b) == overlap: the overlap of the crops of an
    evenly sampled scan, before any degradation."""
    overlap = min(overlap, 0.95)
    a = float(rng.uniform(max(0.4, overlap), 0.95))
    if a <= 1.0 / (2.0 - overlap):  # the target is the larger crop
        b = (1.0 - a) / (1.0 - overlap)
    else:
        b = 1.0 - a * (1.0 - overlap)
    return a, min(b, 1.0)


def _slab(points: np.ndarray, direction: np.ndarray, low: float, high: float) -> np.ndarray:
    s = points @ direction
    return points[(s >= low) & (s <= high)]


# A pair built from one real scan: name '<scan>/<variant>/<index>', category 'scans/<variant>';
# source (N, 3), target (M, 3) float32; T_target_source (4, 4); meta: scan, variant, split,
# seed, overlap_source/target, overlap and the degradation drawn.
ScanPair = InMemoryPair


def make_scan_pair(scan: np.ndarray, *, name: str, variant: str, index: int = 0, seed: int = 0,
                   overlap: tuple[float, float] = DEFAULT_OVERLAP, max_attempts: int = 30,
                   scale: float | None = None) -> ScanPair:
    """One cross-source pair from `scan` (N, 3, metres, already on the base grid); see the
    module docstring. `scale`: the pair is made at 1 / scale of the scan's size and scaled back
    (None: `length_scale(scan)`); meta['length_scale'] holds it, and the sensor positions in
    meta are in the scaled-down frame. RuntimeError when no attempt reaches the overlap range."""
    if variant not in ALL_VARIANTS:
        raise ValueError(f'variant must be one of {ALL_VARIANTS}, got {variant!r}')
    overlap = check_overlap_range(overlap)
    scale = length_scale(scan) if scale is None else float(scale)
    if scale <= 0.0:
        raise ValueError(f'scale must be > 0, got {scale}')
    scan = np.asarray(scan, dtype=np.float64) / scale
    rng = _pair_rng(name, variant, index, seed)
    spreads, axes = _principal_axes(scan)
    measured = []
    for attempt in range(max_attempts):
        source_voxel = float(rng.uniform(0.01, 0.02))
        source = voxel_downsample(scan, source_voxel).astype(np.float64)
        if variant == 'density':
            target, info = _density_variant(scan, rng)
        elif variant == 'sfm':
            target, info = _sfm_variant(scan, rng)
        elif variant == 'lidar':
            target, info = _lidar_variant(scan, rng, metre=1.0 / scale)
        else:
            target, info = _lidar_unseen_variant(scan, rng, metre=1.0 / scale)
        if len(target) < 300:
            continue
        seen = scan
        if 'lidar_overlap_points' in info:  # the part of a large scan the LiDAR saw, 0.5 around
            near, _ = cKDTree(target).query(scan, distance_upper_bound=0.5)
            seen = scan[np.isfinite(near)]
            source = source[np.isfinite(cKDTree(target).query(
                source, distance_upper_bound=0.5)[0])]
            if len(seen) < 300:
                continue
        # overlapping slabs along a direction of the scan's main plane
        angle = rng.uniform(0.0, np.pi)
        direction = math.cos(angle) * axes[:, 2] + math.sin(angle) * axes[:, 1]
        s = seen @ direction
        share_source, share_target = _slab_shares(float(rng.uniform(*overlap)), rng)
        cut_source, cut_target = np.quantile(s, [share_source, 1.0 - share_target])
        source = _slab(source, direction, -np.inf, cut_source)
        target = _slab(target, direction, cut_target, np.inf)
        if 'lidar_overlap_points' in info and len(source) and len(target):
            target = _thin_to_overlap_points(source, target, info['lidar_overlap_points'], rng)
        if len(source) < 300 or len(target) < 300:
            continue
        T_source_scan = random_transform(rng, max_angle_deg=180.0, max_translation_m=1.0)
        source = apply_transform(source, T_source_scan)
        T_target_source = inverse_transform(T_source_scan)
        result = measure_overlap(source, target, T_target_source)  # in the scaled-down frame
        measured.append(round(result.overlap, 3))
        if overlap[0] <= result.overlap <= overlap[1]:
            meta = {'scan': name, 'variant': variant, 'index': int(index), 'seed': int(seed),
                    'split': scan_split(name), 'attempt': attempt,
                    'overlap_range': list(overlap), 'source_voxel_m': source_voxel,
                    'crop_direction': direction.tolist(), **info, **result.as_meta(),
                    'num_source': int(len(source)), 'num_target': int(len(target)),
                    'length_scale': scale}
            T_target_source = T_target_source.copy()
            T_target_source[:3, 3] *= scale
            return ScanPair(name=f'{name}/{variant}/{index}', category=f'scans/{variant}',
                            source=(source * scale).astype(np.float32),
                            target=(target * scale).astype(np.float32),
                            T_target_source=T_target_source, meta=meta)
    raise RuntimeError(f'scan {name}: no {variant} pair with overlap in [{overlap[0]}, '
                       f'{overlap[1]}] after {max_attempts} attempts (measured {measured})')


def make_rig_pair(scan: np.ndarray, *, name: str, index: int = 0, seed: int = 0,
                  overlap: tuple[float, float] = RIG_OVERLAP, max_attempts: int = 30,
                  scale: float | None = None, sweeps: int = 1,
                  sweep_voxel_m: float = RIG_SWEEP_VOXEL_M, sweep_set: int = 0,
                  surfels: str = 'tangent') -> ScanPair:
    """A multi-LiDAR rig pair from one real roof LiDAR scan (N, 3, metres, in the roof
    sensor's frame, z up): source the roof scan within 20-40 m, target what a sparse side LiDAR
    (16 or 32 rings, its spin axis tilted 35-55 deg sideways, mounted 0.6-1.0 m to the side and
    0.3-0.8 m below the roof sensor) would return re-scanning it, in that sensor's own frame.
    T_target_source = T_side_roof: the extrinsic calibration, with no initial guess (no random
    motion is added). Redrawn until the measured overlap (at 1 / scale, as make_scan_pair)
    lies in `overlap`. name '<scan>/rig/<index>', category 'scans/rig'.

    `sweeps` N > 1: the target is N sweeps of the side sensor from the same mount (the static
    scene of a parked car) accumulated on a `sweep_voxel_m` grid (`SweepAccumulator`: voxel
    means); each sweep fires at its own azimuth phase (uniform over one azimuth step) with its
    own range noise. The rig (mount, sensor, crop) is the one drawn for sweeps=1, so pairs of
    one index differ only in the sweeps; meta['rig_sweeps'] holds N. `sweep_set` k > 0: another
    N sweeps of the same rig, all at random phases, independent of set 0 and of each other
    (the consecutive registrations of calibrate mode, `vrhcf_core/eval/rig_calibration.py`).

    `surfels` 'tangent': each roof point is a disc in its tangent plane (normal from its
    neighbours within 6 surfel radii), so the side returns lie on the roof scan's surfaces, as
    a real side sensor's lie on the world's; 'facing' (the generator before): discs facing the
    side sensor, which put its returns up to a surfel radius (0.05-0.19 m) off the surface
    where its beams meet it obliquely, in a pattern fixed by the mount, an error no
    calibration can remove (`SpinningLidar.rescan_points`)."""
    if surfels not in ('tangent', 'facing'):
        raise ValueError(f"surfels must be 'tangent' or 'facing', got {surfels!r}")
    if sweeps < 1:
        raise ValueError(f'sweeps must be >= 1, got {sweeps}')
    if sweep_set < 0:
        raise ValueError(f'sweep_set must be >= 0, got {sweep_set}')
    overlap = check_overlap_range(overlap)
    scale = length_scale(scan) if scale is None else float(scale)
    scan = np.asarray(scan, dtype=np.float64)
    rng = _pair_rng(name, 'rig', index, seed)
    up = np.array([0.0, 0.0, 1.0])
    surfel = scale * _surfel_radius(scan / scale)
    normals = _surface_normals(scan, radius_m=6.0 * surfel) if surfels == 'tangent' else None
    measured = []
    for attempt in range(max_attempts):
        reach_m = float(rng.uniform(20.0, 40.0))
        source = scan[np.linalg.norm(scan[:, :2], axis=1) <= reach_m]
        side = 1.0 if rng.random() < 0.5 else -1.0
        position = np.array([rng.uniform(-1.0, 1.5), side * rng.uniform(0.6, 1.0),
                             -rng.uniform(0.3, 0.8)])
        tilt_deg = float(rng.uniform(35.0, 55.0))
        yaw = math.radians(rng.uniform(-20.0, 20.0))
        forward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        roll = math.radians(tilt_deg) * side  # spin axis leans out to the sensor's side
        c, s = math.cos(roll), math.sin(roll)
        left = np.cross(up, forward)
        z_axis = c * up + s * left
        x_axis = forward
        R = np.stack([x_axis, np.cross(z_axis, x_axis), z_axis], axis=1)
        rings = int(rng.choice((16, 32)))
        lidar = SpinningLidar.preset('vlp16' if rings == 16 else 'hdl32', min_range_m=0.5,
                                     max_range_m=reach_m)
        T_roof_side = np.eye(4)
        T_roof_side[:3, :3], T_roof_side[:3, 3] = R, position
        # the re-scan's noise from a stream of its own: the rigs drawn do not depend on it
        scan_rng = np.random.default_rng(int(rng.integers(2 ** 63)))
        target = lidar.rescan_points(scan, T_roof_side, scan_rng, surfel_radius_m=surfel,
                                     normals=normals).points
        target = target.astype(np.float64)
        if len(source) < 300 or len(target) < 300:
            continue
        T_target_source = inverse_transform(T_roof_side)
        result = measure_overlap(source / scale, target / scale, _scaled(T_target_source,
                                                                        1.0 / scale))
        measured.append(round(result.overlap, 3))
        if overlap[0] <= result.overlap <= overlap[1]:
            if sweeps > 1 or sweep_set > 0:  # a stream of their own: the rig is that of set 0
                key = [zlib.crc32(name.encode('utf-8')), int(index), int(seed), 0x5EE95]
                sweep_rng = np.random.default_rng(np.random.SeedSequence(
                    key + [int(sweep_set)] if sweep_set else key))
                target = _accumulated_sweeps(scan, lidar, T_roof_side,
                                             target if sweep_set == 0 else None, sweeps=sweeps,
                                             voxel_size_m=sweep_voxel_m, surfel_radius_m=surfel,
                                             normals=normals, rng=sweep_rng)
            meta = {'scan': name, 'variant': 'rig', 'index': int(index), 'seed': int(seed),
                    'split': scan_split(name), 'attempt': attempt,
                    'overlap_range': list(overlap), 'rig_reach_m': reach_m,
                    'rig_side_rings': rings, 'rig_tilt_deg': tilt_deg,
                    'rig_side_position_m': position.tolist(), 'rig_surfel_radius_m': surfel,
                    'rig_surfels': surfels,
                    'rig_sweeps': int(sweeps), 'rig_sweep_set': int(sweep_set),
                    'rig_sweep_voxel_m': float(sweep_voxel_m) if sweeps > 1 else None,
                    **result.as_meta(), 'num_source': int(len(source)),
                    'num_target': int(len(target)), 'length_scale': scale}
            return ScanPair(name=f'{name}/rig/{index}', category='scans/rig',
                            source=source.astype(np.float32), target=target.astype(np.float32),
                            T_target_source=T_target_source, meta=meta)
    raise RuntimeError(f'scan {name}: no rig pair with overlap in [{overlap[0]}, {overlap[1]}] '
                       f'after {max_attempts} attempts (measured {measured})')


def _surface_normals(points: np.ndarray, *, radius_m: float, max_nn: int = 30) -> np.ndarray:
    """Unit normals (N, 3) of the surfaces a scan samples, zero where its neighbourhood (up to
    `max_nn` points within `radius_m`) is no surface: fewer than 5 points, a line (a single
    ring of a sparse LiDAR scan: middle spread under a tenth of the largest) or a volume
    (vegetation: least spread over a third of the middle)."""
    count, values, vectors = _neighbourhood_spread(points, cKDTree(points), radius_m=radius_m,
                                                   max_nn=max_nn)
    normals = vectors[:, :, 0]
    surface = (count >= 5) & (values[:, 1] >= 0.1 * values[:, 2]) & (
        values[:, 0] <= (1.0 / 3.0) * values[:, 1])
    normals[~surface] = 0.0
    return normals


def _accumulated_sweeps(scan: np.ndarray, lidar: SpinningLidar, T_roof_side: np.ndarray,
                        first: np.ndarray | None, *, sweeps: int, voxel_size_m: float,
                        surfel_radius_m: float, rng: np.random.Generator,
                        normals: np.ndarray | None = None) -> np.ndarray:
    """`first` (the rig's sweep; None: none) and more sweeps from the same mount, `sweeps` in
    all, each at a random firing-azimuth phase, accumulated on a `voxel_size_m` grid: (M, 3)
    float64; a single sweep is returned as it is (no grid)."""
    accumulator = SweepAccumulator(voxel_size_m=voxel_size_m)
    clouds = [] if first is None else [first]
    while len(clouds) < sweeps:
        phase = float(rng.uniform(0.0, lidar.azimuth_step_deg))
        sweep = replace(lidar, ring_azimuth_offsets_deg=(phase,) * lidar.num_rings)
        clouds.append(sweep.rescan_points(scan, T_roof_side, rng, surfel_radius_m=surfel_radius_m,
                                          normals=normals).points)
    if len(clouds) == 1:
        return np.asarray(clouds[0], dtype=np.float64)
    for cloud in clouds:
        accumulator.add(cloud)
    return accumulator.cloud().astype(np.float64)


def _scaled(T: np.ndarray, factor: float) -> np.ndarray:
    out = np.array(T, dtype=np.float64)
    out[:3, 3] *= factor
    return out


class _LazyScanPair:
    """A scan pair built on `load()` (the evaluation loads one pair at a time); the ground
    truth and meta are those of the last build."""

    def __init__(self, *, path: Path, variant: str, index: int, seed: int,
                 overlap: tuple[float, float], sweeps: int = 1,
                 sweep_voxel_m: float = RIG_SWEEP_VOXEL_M):
        self.path, self.variant, self.index = path, variant, index
        self.seed, self.overlap, self.sweeps = seed, overlap, sweeps
        self.sweep_voxel_m = sweep_voxel_m
        self.name = f'{path.stem}/{variant}/{index}'
        self.category = f'scans/{variant}'
        self.meta: dict = {'scan': path.stem, 'variant': variant, 'index': index,
                           'split': scan_split(path.stem)}
        self._T: np.ndarray | None = None

    def build(self) -> ScanPair:
        if self.variant == 'rig':
            pair = make_rig_pair(load_scan(self.path), name=self.path.stem, index=self.index,
                                 seed=self.seed, sweeps=self.sweeps,
                                 sweep_voxel_m=self.sweep_voxel_m)
        else:
            pair = make_scan_pair(load_scan(self.path), name=self.path.stem,
                                  variant=self.variant, index=self.index, seed=self.seed,
                                  overlap=self.overlap)
        self._T, self.meta = pair.T_target_source, pair.meta
        return pair

    def load(self) -> tuple[np.ndarray, np.ndarray]:
        return self.build().load()

    @property
    def T_target_source(self) -> np.ndarray:
        if self._T is None:
            self.build()
        return self._T


class ScanDataset:
    """Scan-derived pairs of the scans under `root` in `split` ('train' | 'validation' |
    'heldout' | 'all'): `pairs_per_scan` pairs per (scan, variant), built lazily and
    deterministically; 'validation' takes the training scans' pairs from index
    VALIDATION_FIRST_INDEX on, which training and the confidence fit never read. `sweeps`:
    the rig variant's side sweeps per pair, accumulated on a `sweep_voxel_m` grid
    (`make_rig_pair`); the other variants have one."""

    def __init__(self, root: str | Path, *, split: str = 'heldout',
                 variants: Sequence[str] = VARIANTS, pairs_per_scan: int = 2, seed: int = 0,
                 overlap: tuple[float, float] = DEFAULT_OVERLAP, sweeps: int = 1,
                 sweep_voxel_m: float = RIG_SWEEP_VOXEL_M):
        variants = tuple(variants)
        bad = [v for v in variants if v not in ALL_VARIANTS]
        if bad or not variants:
            raise DatasetError(f'variants must be a non-empty subset of {ALL_VARIANTS}, got '
                               f'{list(variants)}')
        if pairs_per_scan < 1:
            raise DatasetError(f'pairs_per_scan must be >= 1, got {pairs_per_scan}')
        if sweeps < 1:
            raise DatasetError(f'sweeps must be >= 1, got {sweeps}')
        if not sweep_voxel_m > 0.0:
            raise DatasetError(f'sweep_voxel_m must be > 0, got {sweep_voxel_m}')
        self.overlap = check_overlap_range(overlap)
        self.root = Path(root)
        self.split = split
        self.scans = find_scans(root, split=split)
        if not self.scans:
            raise DatasetError(f'{self.root}: no {split} scans (.npy/.pcd/.ply) found')
        first = VALIDATION_FIRST_INDEX if split == 'validation' else 0
        self.pairs = [_LazyScanPair(path=path, variant=variant, index=first + i, seed=seed,
                                    overlap=self.overlap, sweeps=sweeps,
                                    sweep_voxel_m=sweep_voxel_m)
                      for path in self.scans for variant in variants
                      for i in range(pairs_per_scan)]

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> _LazyScanPair:
        return self.pairs[index]

    def __iter__(self) -> Iterator[_LazyScanPair]:
        return iter(self.pairs)
