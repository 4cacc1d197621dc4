"""Ray-cast sensor models: a Kinect-like depth camera, a spinning LiDAR and an SfM-like
multi-view reconstruction.

Frames: the depth camera works in its optical frame (z forward, x right, y down); the LiDAR in
its own frame (x forward, y left, z up); `T_world_sensor` (4, 4) maps sensor points into the
world frame of the `Scene`. Every `capture` takes a numpy Generator, so the same seed gives the
same arrays; set `noise=False` for the exact (noise-free, dropout-free) geometry.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
import math

import numpy as np
from scipy.spatial import cKDTree

from vrhcf_core.sim.scene import Scene

__all__ = ['DepthCamera', 'DepthFrame', 'LidarScan', 'LivoxLidar', 'SfmCloud',
           'SfmReconstruction', 'SpinningLidar', 'kinect_axial_noise_std_m',
           'rescan_directions']

_OUTDOOR_RGB = np.array([235, 240, 250], dtype=np.float32)  # what the colour camera sees
_LIGHT_DIR = np.array([0.3, 0.2, -0.93]) / np.linalg.norm([0.3, 0.2, -0.93])


# How far (in surfel radii) from its point a beam's hit on the point's tangent plane may lie
# (`SpinningLidar.rescan_points` with normals): a beam meeting a road at 6 deg runs ten times
# its offset on the disc along the road; `make_rig_pair` fits its normals over six radii.
TANGENT_REACH = 6.0


def _as_generator(rng: np.random.Generator | int | None) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    return np.random.default_rng(rng)


def _shade(colors: np.ndarray, normals: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) uint8 colour of surfaces lit by an ambient term plus a fixed ceiling light."""
    lambert = np.abs(normals @ _LIGHT_DIR.astype(np.float32))
    rgb = 255.0 * colors * (0.45 + 0.55 * lambert)[:, None]
    rgb += rng.standard_normal(rgb.shape, dtype=np.float32) * 3.0
    return np.clip(rgb, 0, 255).astype(np.uint8)


def kinect_axial_noise_std_m(depth_m: np.ndarray, incidence_rad: np.ndarray | float = 0.0, *,
                             a_m: float = 0.0012, b_per_m: float = 0.0019,
                             offset_m: float = 0.4) -> np.ndarray:
    """Axial depth noise std of a Kinect v1 (Nguyen, Izadi, Lovell 2012, eq. 2):
    sigma_z = a + b (z - 0.4)^2 + 0.0001 / sqrt(z) * theta^2 / (pi/2 - theta)^2, theta being the
    angle between the ray and the surface normal (clipped at 80 deg)."""
    z = np.asarray(depth_m)
    theta = np.minimum(np.asarray(incidence_rad), math.radians(80.0))
    angle_term = 0.0001 / np.sqrt(np.maximum(z, 1e-3)) * theta ** 2 / (np.pi / 2 - theta) ** 2
    return a_m + b_per_m * (z - offset_m) ** 2 + angle_term


# ---- depth camera ----------------------------------------------------------------------------
@dataclass(eq=False)
class DepthFrame:
    """One depth camera frame, organized like the driver's PointCloud2.

    points (H, W, 3) float32 in the optical frame, NaN where there is no depth; depth_m (H, W)
    float32 (NaN = none); rgb (H, W, 3) uint8 (registered colour, defined everywhere);
    part_index (H, W) int32 scene part hit by the pixel's ray (-1 = the ray left the room);
    intrinsics (3, 3); T_world_camera (4, 4).
    """

    points: np.ndarray
    depth_m: np.ndarray
    rgb: np.ndarray
    part_index: np.ndarray
    intrinsics: np.ndarray
    T_world_camera: np.ndarray

    @property
    def valid_mask(self) -> np.ndarray:
        return np.isfinite(self.depth_m)

    def valid_points(self) -> np.ndarray:
        """(N, 3) float32 finite points, row-major pixel order."""
        return self.points[self.valid_mask]

    def valid_colors(self) -> np.ndarray:
        """(N, 3) uint8 colours of `valid_points()`."""
        return self.rgb[self.valid_mask]


@dataclass(frozen=True)
class DepthCamera:
    """Kinect-v1-like structured-light depth camera.

    Model: pinhole (`fov_x_deg` x `fov_y_deg`, pixel centres, principal point at the centre);
    depth valid in [min_range_m, max_range_m]; axial noise per `kinect_axial_noise_std_m`;
    lateral noise 0.8 px + 0.035 theta/(pi/2 - theta) px (Nguyen et al. 2012); depth
    quantized in disparity (d = f b / z rounded to `disparity_step_px`; step at z is
    z^2 step / (f b), 2.8 mm at 1 m, 45 mm at 4 m); both use the focal length of the
    `sensor_width_px` (640) hardware grid whatever the output size; pixels lost where the IR
    projector, `baseline_m` along +x, cannot see the surface (shadows beside foreground
    edges); dropouts
    rising linearly from `grazing_dropout_start_deg` to certain loss at
    `grazing_dropout_end_deg`, and from `far_dropout_start_m` to `far_dropout_max` at the
    maximum range; plus `random_dropout` speckle.
    """

    width: int = 640
    height: int = 480
    fov_x_deg: float = 57.0
    fov_y_deg: float = 43.0
    min_range_m: float = 0.5
    max_range_m: float = 4.5
    noise: bool = True
    axial_noise_a_m: float = 0.0012
    axial_noise_b_per_m: float = 0.0019
    lateral_noise_px: float = 0.8
    baseline_m: float = 0.075
    disparity_step_px: float = 0.125
    sensor_width_px: int = 640
    projector_shadow: bool = True
    grazing_dropout_start_deg: float = 70.0
    grazing_dropout_end_deg: float = 85.0
    far_dropout_start_m: float = 3.5
    far_dropout_max: float = 0.4
    random_dropout: float = 0.003

    def __post_init__(self) -> None:
        if self.width < 2 or self.height < 2:
            raise ValueError(f'width and height must be >= 2 pixels, got {self.width} x '
                             f'{self.height}')
        for name in ('fov_x_deg', 'fov_y_deg'):
            if not 1.0 <= getattr(self, name) <= 170.0:
                raise ValueError(f'{name} must be in [1, 170] deg, got {getattr(self, name)}')
        if not 0.0 <= self.min_range_m < self.max_range_m:
            raise ValueError('need 0 <= min_range_m < max_range_m, got '
                             f'{self.min_range_m}, {self.max_range_m}')

    @property
    def fx(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.fov_x_deg) / 2.0)

    @property
    def native_fx(self) -> float:
        """Focal length (px) of the IR sensor's own `sensor_width_px` grid: disparity
        quantization and lateral noise belong to the hardware, not the output resolution."""
        return (self.sensor_width_px / 2.0) / math.tan(math.radians(self.fov_x_deg) / 2.0)

    @property
    def fy(self) -> float:
        return (self.height / 2.0) / math.tan(math.radians(self.fov_y_deg) / 2.0)

    @property
    def intrinsics(self) -> np.ndarray:
        """(3, 3) pinhole matrix K; pixel (u, v) centres are integers, cx = (W - 1) / 2."""
        return np.array([[self.fx, 0.0, (self.width - 1) / 2.0],
                         [0.0, self.fy, (self.height - 1) / 2.0],
                         [0.0, 0.0, 1.0]])

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) float64 unit ray directions in the optical frame."""
        K = self.intrinsics
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1],
                         np.ones(u.shape)], axis=-1)
        return rays / np.linalg.norm(rays, axis=-1, keepdims=True)

    def capture(self, scene: Scene, T_world_camera: np.ndarray,
                rng: np.random.Generator | int | None = None) -> DepthFrame:
        """Render one frame from the camera pose `T_world_camera` (4, 4, optical frame)."""
        rng = _as_generator(rng)
        T = np.asarray(T_world_camera, dtype=np.float64)
        H, W = self.height, self.width
        K = self.intrinsics
        rays_cam = self.pixel_rays().reshape(-1, 3).astype(np.float32)  # (HW, 3)
        rays_world = rays_cam @ T[:3, :3].T.astype(np.float32)
        hits = scene.cast_rays(T[:3, 3], rays_world)
        hit = hits.hit
        z_all = hits.t_hit * rays_cam[:, 2]  # depth along the optical axis (inf = miss)
        index = np.flatnonzero(hit & (z_all >= self.min_range_m) & (z_all <= self.max_range_m))
        z = z_all[index]  # (V,) float32
        if self.noise and len(index):
            cos_inc = np.abs(np.einsum('ij,ij->i', hits.normals[index], rays_world[index]))
            theta = np.arccos(np.clip(cos_inc, 0.0, 1.0))
            sigma = kinect_axial_noise_std_m(z, theta, a_m=self.axial_noise_a_m,
                                             b_per_m=self.axial_noise_b_per_m).astype(np.float32)
            z_noisy = z + rng.standard_normal(len(z), dtype=np.float32) * sigma
            if self.disparity_step_px > 0.0:
                fb = self.native_fx * self.baseline_m
                steps = np.maximum(np.round(fb / np.maximum(z_noisy, 1e-3)
                                            / self.disparity_step_px), 1.0)
                z_noisy = fb / (steps * self.disparity_step_px)
            theta_c = np.minimum(theta, math.radians(80.0))
            lateral_px = (self.lateral_noise_px + 0.035 * theta_c / (np.pi / 2 - theta_c)) \
                * (self.width / self.sensor_width_px)
            du = rng.standard_normal(len(z), dtype=np.float32) * lateral_px
            dv = rng.standard_normal(len(z), dtype=np.float32) * lateral_px
            span = max(self.grazing_dropout_end_deg - self.grazing_dropout_start_deg, 1e-6)
            p_grazing = np.clip((np.degrees(theta) - self.grazing_dropout_start_deg) / span,
                                0.0, 1.0)
            far_span = max(self.max_range_m - self.far_dropout_start_m, 1e-6)
            p_far = self.far_dropout_max * np.clip((z - self.far_dropout_start_m) / far_span,
                                                   0.0, 1.0)
            p_keep = (1.0 - p_grazing) * (1.0 - p_far) * (1.0 - self.random_dropout)
            keep = rng.random(len(z), dtype=np.float32) < p_keep
            keep &= (z_noisy >= self.min_range_m) & (z_noisy <= self.max_range_m)
            if self.projector_shadow and self.baseline_m > 0.0 and keep.any():
                projector = T[:3, 3] + T[:3, 0] * self.baseline_m
                kept = np.flatnonzero(keep)
                surface = T[:3, 3] + rays_world[index[kept]] * hits.t_hit[index[kept], None]
                keep[kept[scene.segment_occluded(projector, surface)]] = False
            index, z, du, dv = index[keep], z_noisy[keep], du[keep], dv[keep]
        else:
            du = dv = np.zeros(len(z), dtype=np.float32)
        u = ((index % W).astype(np.float32) + du - float(K[0, 2])) / float(K[0, 0])
        v = ((index // W).astype(np.float32) + dv - float(K[1, 2])) / float(K[1, 1])
        points = np.full((H * W, 3), np.nan, dtype=np.float32)
        points[index] = np.stack([u * z, v * z, z], axis=1)
        depth = np.full(H * W, np.nan, dtype=np.float32)
        depth[index] = z
        rgb = np.empty((H * W, 3), dtype=np.uint8)
        rgb[:] = _OUTDOOR_RGB.astype(np.uint8)
        if hit.any():
            rgb[hit] = _shade(scene.part_colors()[hits.part_index[hit]], hits.normals[hit], rng)
        return DepthFrame(points=points.reshape(H, W, 3), depth_m=depth.reshape(H, W),
                          rgb=rgb.reshape(H, W, 3), part_index=hits.part_index.reshape(H, W),
                          intrinsics=K, T_world_camera=T.copy())


# ---- spinning LiDAR --------------------------------------------------------------------------
@dataclass(eq=False)
class LidarScan:
    """One LiDAR revolution, in firing order (azimuth-major, ring 0 = lowest beam first).

    points (N, 3) float32 in the LiDAR frame; intensity (N,) float32 (calibrated reflectivity
    0-100 for diffuse surfaces); ring (N,) uint16; time_offset_s (N,) float32 from the start of
    the revolution; part_index (N,) int32; T_world_lidar (4, 4). The scan is taken from one pose
    (no motion distortion).
    """

    points: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    time_offset_s: np.ndarray
    part_index: np.ndarray
    T_world_lidar: np.ndarray


_LIDAR_PRESETS = {
    # rings, vertical field of view, azimuth step at 10 Hz, min/max range, range noise std
    'vlp16': dict(num_rings=16, vertical_fov_deg=(-15.0, 15.0), azimuth_step_deg=0.2,
                  min_range_m=0.5, max_range_m=100.0, range_noise_m=0.015),
    'hdl32': dict(num_rings=32, vertical_fov_deg=(-30.67, 10.67), azimuth_step_deg=0.16,
                  min_range_m=0.5, max_range_m=100.0, range_noise_m=0.02),
    'os64': dict(num_rings=64, vertical_fov_deg=(-16.6, 16.6), azimuth_step_deg=360.0 / 2048,
                 min_range_m=0.3, max_range_m=120.0, range_noise_m=0.015),
    'os128': dict(num_rings=128, vertical_fov_deg=(-22.5, 22.5), azimuth_step_deg=360.0 / 2048,
                  min_range_m=0.3, max_range_m=120.0, range_noise_m=0.015),
}


@dataclass(frozen=True)
class SpinningLidar:
    """Multi-beam spinning LiDAR with first-hit returns.

    Ring r (0 = lowest) fires at elevation `ring_elevations_deg[r]` (evenly spread over
    `vertical_fov_deg`), every `azimuth_step_deg` over a full turn, from the sensor origin.
    Range noise is Gaussian along the beam, so a return stays exactly on its ring's cone.
    Returns outside [min_range_m, max_range_m] are dropped, as are grazing ones (linearly from
    `grazing_dropout_start_deg` to certain loss at `grazing_dropout_end_deg`) and a
    `random_dropout` share. `SpinningLidar.preset('vlp16' | 'hdl32' | 'os64' | 'os128')`.
    `elevations_deg` (ascending, one per ring) replaces the even spread (a Hesai / Velodyne
    calibration table with a dense band near the horizon); `ring_azimuth_offsets_deg` (one per
    ring) staggers each ring's firing azimuths, as on sensors whose lasers sit side by side.
    """

    num_rings: int = 16
    vertical_fov_deg: tuple[float, float] = (-15.0, 15.0)
    azimuth_step_deg: float = 0.2
    min_range_m: float = 0.5
    max_range_m: float = 100.0
    range_noise_m: float = 0.015
    rotation_rate_hz: float = 10.0
    noise: bool = True
    grazing_dropout_start_deg: float = 80.0
    grazing_dropout_end_deg: float = 88.0
    random_dropout: float = 0.002
    elevations_deg: tuple[float, ...] | None = None
    ring_azimuth_offsets_deg: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.num_rings < 1:
            raise ValueError(f'num_rings must be >= 1, got {self.num_rings}')
        if self.elevations_deg is not None:
            table = np.asarray(self.elevations_deg, dtype=np.float64)
            if (len(table) != self.num_rings or np.any(np.diff(table) < 0.0)
                    or np.any(np.abs(table) > 90.0)):
                raise ValueError(f'elevations_deg must hold num_rings ({self.num_rings}) '
                                 f'ascending angles within [-90, 90] deg')
        if (self.ring_azimuth_offsets_deg is not None
                and len(self.ring_azimuth_offsets_deg) != self.num_rings):
            raise ValueError(f'ring_azimuth_offsets_deg must hold num_rings ({self.num_rings}) '
                             f'angles, got {len(self.ring_azimuth_offsets_deg)}')
        low, high = self.vertical_fov_deg
        if not -90.0 <= low <= high <= 90.0:
            raise ValueError(f'vertical_fov_deg must be (low, high) within [-90, 90], got '
                             f'{self.vertical_fov_deg}')
        if not 0.0 < self.azimuth_step_deg <= 90.0:
            raise ValueError(f'azimuth_step_deg must be in (0, 90], got {self.azimuth_step_deg}')
        if not 0.0 <= self.min_range_m < self.max_range_m:
            raise ValueError('need 0 <= min_range_m < max_range_m, got '
                             f'{self.min_range_m}, {self.max_range_m}')

    @classmethod
    def preset(cls, name: str, **overrides) -> SpinningLidar:
        """A sensor like a Velodyne VLP-16 / HDL-32E or an Ouster OS-64 / OS-128."""
        if name not in _LIDAR_PRESETS:
            raise ValueError(f'unknown LiDAR preset {name!r}; use one of {sorted(_LIDAR_PRESETS)}')
        return cls(**{**_LIDAR_PRESETS[name], **overrides})

    @property
    def ring_elevations_deg(self) -> np.ndarray:
        """(R,) float64 beam elevation per ring, lowest first."""
        if self.elevations_deg is not None:
            return np.asarray(self.elevations_deg, dtype=np.float64)
        low, high = self.vertical_fov_deg
        if self.num_rings == 1:
            return np.array([(low + high) / 2.0])
        return np.linspace(low, high, self.num_rings)

    @property
    def num_azimuths(self) -> int:
        return int(round(360.0 / self.azimuth_step_deg))

    @property
    def ring_azimuth_offsets_rad(self) -> np.ndarray:
        """(R,) float64 azimuth offset of each ring's firings (zeros unless staggered)."""
        if self.ring_azimuth_offsets_deg is None:
            return np.zeros(self.num_rings)
        return np.radians(np.asarray(self.ring_azimuth_offsets_deg, dtype=np.float64))

    def capture(self, scene: Scene, T_world_lidar: np.ndarray,
                rng: np.random.Generator | int | None = None) -> LidarScan:
        """Simulate one revolution from the pose `T_world_lidar` (4, 4)."""
        rng = _as_generator(rng)
        T = np.asarray(T_world_lidar, dtype=np.float64)
        num_az = self.num_azimuths
        azimuth = np.radians(np.arange(num_az) * (360.0 / num_az))
        elevation = np.radians(self.ring_elevations_deg)
        az, el = np.meshgrid(azimuth, elevation, indexing='ij')  # (A, R)
        az = az + self.ring_azimuth_offsets_rad[None, :]
        dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)],
                        axis=-1).reshape(-1, 3)
        ring = np.tile(np.arange(self.num_rings, dtype=np.uint16), num_az)
        time_offset = np.repeat(np.arange(num_az) / (num_az * self.rotation_rate_hz),
                                self.num_rings)
        dirs_world = dirs @ T[:3, :3].T
        hits = scene.cast_rays(T[:3, 3], dirs_world)
        rng_value = hits.t_hit.astype(np.float64)
        cos_inc = np.clip(np.abs(np.einsum('ij,ij->i', hits.normals, dirs_world)), 0.0, 1.0)
        valid = hits.hit.copy()
        if self.noise:
            rng_value = rng_value + rng.standard_normal(rng_value.shape) * self.range_noise_m
            theta_deg = np.degrees(np.arccos(cos_inc))
            span = max(self.grazing_dropout_end_deg - self.grazing_dropout_start_deg, 1e-6)
            p_grazing = np.clip((theta_deg - self.grazing_dropout_start_deg) / span, 0.0, 1.0)
            valid &= rng.random(valid.shape) < (1.0 - p_grazing) * (1.0 - self.random_dropout)
        valid &= (rng_value >= self.min_range_m) & (rng_value <= self.max_range_m)
        reflectivity = scene.part_reflectivity()[np.maximum(hits.part_index, 0)]
        intensity = 100.0 * reflectivity * cos_inc
        if self.noise:
            intensity = intensity + rng.normal(0.0, 2.0, intensity.shape)
        points = dirs[valid] * rng_value[valid, None]
        return LidarScan(points=points.astype(np.float32),
                         intensity=np.clip(intensity[valid], 0.0, 255.0).astype(np.float32),
                         ring=ring[valid], time_offset_s=time_offset[valid].astype(np.float32),
                         part_index=hits.part_index[valid], T_world_lidar=T.copy())


    def rescan_points(self, points: np.ndarray, T_world_lidar: np.ndarray,
                      rng: np.random.Generator | int | None = None, *,
                      surfel_radius_m: float = 0.02,
                      normals: np.ndarray | None = None) -> LidarScan:
        """Re-scan a point cloud (N, 3, world frame) as this LiDAR at `T_world_lidar` would.

        Each point stands for a disc of `surfel_radius_m` facing the sensor (a surface from the
        points); every beam of the firing pattern returns the nearest disc it passes through
        (first hit, so surfaces behind others are occluded), at that point's range plus the
        beam's range noise, exactly on the beam. Range limits, the random dropout and the
        firing order are those of `capture`; grazing dropout needs normals and is not applied.
        part_index is the index of the returning point in `points`.

        `normals` (N, 3, world frame, unit; zero where unknown): a beam that hits a point's disc
        returns where it meets that point's tangent plane, so the returns lie on the surface
        the points sample, as a real sensor's do (the facing disc alone puts a return up to
        its radius off the surface where the beam meets it obliquely, a road seen from a low
        mount, in a pattern the mount fixes). Which beams hit which point is the facing discs'
        (the coverage does not change); a beam whose plane hit lies more than `TANGENT_REACH`
        disc radii from the point, or that runs within 1 deg of the plane, returns nothing.
        Points with a zero normal keep the facing disc's range.
        """
        rng = _as_generator(rng)
        if surfel_radius_m <= 0.0:
            raise ValueError(f'surfel_radius_m must be > 0, got {surfel_radius_m}')
        T = np.asarray(T_world_lidar, dtype=np.float64)
        local = (np.asarray(points, dtype=np.float64) - T[:3, 3]) @ T[:3, :3]  # (N, 3)
        if normals is not None:
            normals = np.asarray(normals, dtype=np.float64)
            if normals.shape != local.shape:
                raise ValueError(f'normals must have shape {local.shape}, got {normals.shape}')
            normals = normals @ T[:3, :3]  # (N, 3) in the sensor frame
        every = local  # (N, 3), the points all, in the sensor frame
        distance = np.linalg.norm(local, axis=1)
        ok = (distance >= max(self.min_range_m, 1e-6)) & (distance <= self.max_range_m)
        index = np.flatnonzero(ok)
        local, distance = local[index], distance[index]
        azimuth = np.mod(np.arctan2(local[:, 1], local[:, 0]), 2.0 * np.pi)
        elevation = np.arcsin(np.clip(local[:, 2] / distance, -1.0, 1.0))
        half_angle = np.arctan2(surfel_radius_m, distance)  # (V,) angular radius of the disc
        rings = np.radians(self.ring_elevations_deg)
        # every ring whose cone passes through the point's disc: one row per (point, ring)
        low = np.searchsorted(rings, elevation - half_angle, side='left')
        high = np.searchsorted(rings, elevation + half_angle, side='right')
        count = np.maximum(high - low, 0)
        row = np.repeat(np.arange(len(index)), count)
        ring = low[row] + np.arange(len(row)) - np.repeat(np.cumsum(count) - count, count)
        index, distance, azimuth = index[row], distance[row], azimuth[row]
        half_angle, d_el = half_angle[row], np.abs(rings[ring] - elevation[row])
        ring_offset = self.ring_azimuth_offsets_rad[ring]
        azimuth = azimuth - ring_offset  # in the ring's own firing grid
        # the disc's azimuth half-width on that ring's cone
        half_az = np.sqrt(np.maximum(half_angle ** 2 - d_el ** 2, 0.0)) / np.maximum(
            np.cos(rings[ring]), 1e-3)
        num_az = self.num_azimuths
        step = 2.0 * np.pi / num_az
        first = np.ceil((azimuth - half_az) / step).astype(np.int64)
        last = np.floor((azimuth + half_az) / step).astype(np.int64)
        count = np.maximum(last - first + 1, 0)
        owner = np.repeat(np.arange(len(index)), count)  # (B,) one row per beam crossed
        offset = np.arange(len(owner)) - np.repeat(np.cumsum(count) - count, count)
        beam_az = np.mod(first[owner] + offset, num_az)
        beam = beam_az * self.num_rings + ring[owner]  # firing order: azimuth-major
        order = np.lexsort((distance[owner], beam))
        beam, owner = beam[order], owner[order]
        keep = np.ones(len(beam), dtype=bool)
        keep[1:] = beam[1:] != beam[:-1]  # the nearest disc per beam
        beam, owner = beam[keep], owner[keep]
        hit = distance[owner]  # (B,) the facing disc's range
        if normals is not None:  # where the beam meets the point's tangent plane instead
            beam, owner, hit = self._tangent_hits(beam, owner, every[index[owner]],
                                                  normals[index[owner]], surfel_radius_m)
        beam_ring = (beam % self.num_rings).astype(np.uint16)
        dirs = self._beam_directions(beam)
        value = hit
        valid = np.ones(len(beam), dtype=bool)
        if self.noise:
            value = value + rng.standard_normal(len(value)) * self.range_noise_m
            valid &= rng.random(len(value)) >= self.random_dropout
        valid &= (value >= self.min_range_m) & (value <= self.max_range_m)
        time_offset = (beam // self.num_rings) / (num_az * self.rotation_rate_hz)
        return LidarScan(points=(dirs[valid] * value[valid, None]).astype(np.float32),
                         intensity=np.zeros(int(valid.sum()), dtype=np.float32),
                         ring=beam_ring[valid], time_offset_s=time_offset[valid].astype(
                             np.float32), part_index=index[owner[valid]].astype(np.int32),
                         T_world_lidar=T.copy())

    def _beam_directions(self, beam: np.ndarray) -> np.ndarray:
        """Unit directions (B, 3), sensor frame, of beams numbered as `rescan_points` does."""
        ring = beam % self.num_rings
        az = (beam // self.num_rings) * (2.0 * np.pi / self.num_azimuths) + \
            self.ring_azimuth_offsets_rad[ring]
        el = np.radians(np.asarray(self.ring_elevations_deg))[ring]
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)

    def _tangent_hits(self, beam: np.ndarray, owner: np.ndarray, p: np.ndarray, n: np.ndarray,
                      radius_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The hits (beam, owner) of `rescan_points` kept on their point's tangent plane and
        the range of each there; `p`, `n` (B, 3): each hit's point and its normal, in the
        sensor frame."""
        d = self._beam_directions(beam)  # (B, 3)
        facing = np.einsum('ij,ij->i', n, d)  # cos of the beam's angle to the normal
        known = np.einsum('ij,ij->i', n, n) > 0.5
        t = np.linalg.norm(p, axis=1)  # the facing disc's range where no normal is known
        oblique = known & (np.abs(facing) >= math.sin(math.radians(1.0)))
        t[oblique] = np.einsum('ij,ij->i', n[oblique], p[oblique]) / facing[oblique]
        inside = ~known | (oblique & (t > 0.0) & (
            np.linalg.norm(t[:, None] * d - p, axis=1) <= TANGENT_REACH * radius_m))
        return beam[inside], owner[inside], t[inside]


def rescan_directions(points: np.ndarray, T_world_lidar: np.ndarray, directions: np.ndarray,
                      rng: np.random.Generator | int | None = None, *,
                      surfel_radius_m: float = 0.02, min_range_m: float = 0.3,
                      max_range_m: float = 100.0, range_noise_m: float = 0.02,
                      random_dropout: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Re-scan a point cloud (N, 3, world frame) with beams of any pattern.

    `directions` (B, 3) are unit beam directions in the sensor frame. Each point stands for a
    disc of `surfel_radius_m` facing the sensor; a beam returns the nearest disc it passes
    through (first hit) at that point's range plus Gaussian range noise, on the beam. Returns
    (points (M, 3) float32 in the sensor frame, beam index (M,) int64), in beam order.
    """
    rng = _as_generator(rng)
    if surfel_radius_m <= 0.0:
        raise ValueError(f'surfel_radius_m must be > 0, got {surfel_radius_m}')
    T = np.asarray(T_world_lidar, dtype=np.float64)
    beams = np.asarray(directions, dtype=np.float64)  # (B, 3)
    local = (np.asarray(points, dtype=np.float64) - T[:3, 3]) @ T[:3, :3]  # (N, 3)
    distance = np.linalg.norm(local, axis=1)
    index = np.flatnonzero((distance >= max(min_range_m, 1e-6)) & (distance <= max_range_m))
    if len(index) == 0 or len(beams) == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.int64)
    unit = local[index] / distance[index, None]
    half_angle = np.minimum(np.arctan2(surfel_radius_m, distance[index]), math.radians(5.0))
    chord = 2.0 * np.sin(half_angle / 2.0)
    hits = cKDTree(beams).query_ball_point(unit, r=chord, return_sorted=False)
    count = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
    if count.sum() == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.int64)
    owner = np.repeat(np.arange(len(index)), count)  # (H,) point per (point, beam) crossing
    beam = np.concatenate([np.asarray(h, dtype=np.int64) for h in hits if len(h)])
    order = np.lexsort((distance[index][owner], beam))
    beam, owner = beam[order], owner[order]
    keep = np.ones(len(beam), dtype=bool)
    keep[1:] = beam[1:] != beam[:-1]  # the nearest disc per beam
    beam, owner = beam[keep], owner[keep]
    value = distance[index][owner]
    valid = np.ones(len(beam), dtype=bool)
    if range_noise_m > 0.0:
        value = value + rng.standard_normal(len(value)) * range_noise_m
    if random_dropout > 0.0:
        valid &= rng.random(len(value)) >= random_dropout
    valid &= (value >= min_range_m) & (value <= max_range_m)
    return ((beams[beam[valid]] * value[valid, None]).astype(np.float32), beam[valid])


@dataclass(frozen=True)
class LivoxLidar:
    """Non-repetitive scanning LiDAR (Livox-style): the beam pattern never repeats, so each
    frame covers other directions and a longer integration fills the field of view.

    pattern 'rosette' (Avia / Mid-40: two counter-rotating prisms, a circular field of view of
    `fov_deg` around +x; the deflection is (fov/4)(e^{i w1 t} + e^{-i w2 t}) with w2 / w1
    irrational) or 'mid360' (a full turn in azimuth while the elevation sweeps
    `vertical_fov_deg` at an incommensurate rate). `points_per_second` x `integration_s` beams
    from time `start_s` on. Re-scans point clouds with `rescan_points` (`rescan_directions`).
    """

    pattern: str = 'rosette'
    fov_deg: float = 70.4
    vertical_fov_deg: tuple[float, float] = (-7.0, 52.0)
    points_per_second: float = 100_000.0
    integration_s: float = 0.1
    min_range_m: float = 0.5
    max_range_m: float = 200.0
    range_noise_m: float = 0.02
    random_dropout: float = 0.002

    def __post_init__(self) -> None:
        if self.pattern not in ('rosette', 'mid360'):
            raise ValueError(f"pattern must be 'rosette' or 'mid360', got {self.pattern!r}")
        if not 1.0 <= self.fov_deg <= 170.0:
            raise ValueError(f'fov_deg must be in [1, 170], got {self.fov_deg}')
        if self.points_per_second * self.integration_s < 1.0:
            raise ValueError('points_per_second x integration_s must be >= 1 beam')
        if not 0.0 <= self.min_range_m < self.max_range_m:
            raise ValueError('need 0 <= min_range_m < max_range_m, got '
                             f'{self.min_range_m}, {self.max_range_m}')

    def directions(self, start_s: float = 0.0) -> np.ndarray:
        """(B, 3) float64 unit beam directions in firing order, sensor frame (x forward)."""
        count = int(round(self.points_per_second * self.integration_s))
        t = start_s + np.arange(count) / self.points_per_second
        if self.pattern == 'rosette':
            w1, w2 = 2.0 * np.pi * 17.0, 2.0 * np.pi * 17.0 * (1.0 + math.sqrt(5.0)) / 2.0
            half = math.radians(self.fov_deg) / 4.0
            u = half * (np.cos(w1 * t) + np.cos(-w2 * t))
            v = half * (np.sin(w1 * t) + np.sin(-w2 * t))
            off = np.hypot(u, v)  # angle from +x
            phi = np.arctan2(v, u)
            return np.stack([np.cos(off), np.sin(off) * np.cos(phi), np.sin(off) * np.sin(phi)],
                            axis=1)
        low, high = np.radians(self.vertical_fov_deg)
        azimuth = 2.0 * np.pi * 10.0 * t
        elevation = low + (high - low) * (0.5 + 0.5 * np.sin(2.0 * np.pi * 10.0 * math.e * 37.0
                                                              * t))
        return np.stack([np.cos(elevation) * np.cos(azimuth),
                         np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], axis=1)

    def rescan_points(self, points: np.ndarray, T_world_lidar: np.ndarray,
                      rng: np.random.Generator | int | None = None, *,
                      surfel_radius_m: float = 0.02, start_s: float = 0.0) -> LidarScan:
        """Re-scan a point cloud (N, 3, world frame) from `T_world_lidar` (see
        `rescan_directions`); ring is 0, time_offset_s the firing time from `start_s`."""
        rng = _as_generator(rng)
        T = np.asarray(T_world_lidar, dtype=np.float64)
        local, beam = rescan_directions(points, T, self.directions(start_s), rng,
                                        surfel_radius_m=surfel_radius_m,
                                        min_range_m=self.min_range_m,
                                        max_range_m=self.max_range_m,
                                        range_noise_m=self.range_noise_m,
                                        random_dropout=self.random_dropout)
        return LidarScan(points=local, intensity=np.zeros(len(local), np.float32),
                         ring=np.zeros(len(local), np.uint16),
                         time_offset_s=(beam / self.points_per_second).astype(np.float32),
                         part_index=np.full(len(local), -1, np.int32), T_world_lidar=T.copy())


# ---- SfM-like reconstruction -----------------------------------------------------------------
@dataclass(eq=False)
class SfmCloud:
    """A dense multi-view reconstruction: points (N, 3) float32 in the reconstruction frame
    (world frame times `scale`), colors (N, 3) uint8, is_outlier (N,) bool, scale."""

    points: np.ndarray
    colors: np.ndarray
    is_outlier: np.ndarray
    scale: float = 1.0


@dataclass(frozen=True)
class SfmReconstruction:
    """Dense SfM / multi-view-stereo-like sampling of what a set of views sees.

    Each view casts a jittered `image_width` x `image_height` grid of rays; a surface sample is
    kept with probability texture(surface) x a smooth random density field (so plain walls come
    out sparse and density is uneven), and is displaced along its viewing ray by Gaussian noise
    of std `noise_std_m + noise_per_m * range`. Holes: a few random discs of radius
    `hole_radius_range_m` are cut out. Outliers: an `outlier_ratio` share of the output, half
    floating along viewing rays in front of surfaces, half spread over the bounding box.
    `scale` (1.0 = metric, off by default) multiplies the whole reconstruction, as an SfM
    without metric reference would. `noise=False` keeps every visible sample, exact, with no
    holes and no outliers.
    """

    image_width: int = 200
    image_height: int = 150
    fov_x_deg: float = 65.0
    fov_y_deg: float = 50.0
    max_range_m: float = 8.0
    noise_std_m: float = 0.004
    noise_per_m: float = 0.004
    outlier_ratio: float = 0.03
    num_holes_range: tuple[int, int] = (2, 8)
    hole_radius_range_m: tuple[float, float] = (0.08, 0.35)
    density_variation: float = 0.7
    grazing_max_deg: float = 80.0
    scale: float = 1.0
    max_points: int = 300_000
    noise: bool = True

    def __post_init__(self) -> None:
        if not 0.0 <= self.outlier_ratio < 1.0:
            raise ValueError(f'outlier_ratio must be in [0, 1), got {self.outlier_ratio}')
        if self.scale <= 0.0:
            raise ValueError(f'scale must be > 0, got {self.scale}')
        if self.image_width < 2 or self.image_height < 2:
            raise ValueError('image_width and image_height must be >= 2')

    def capture(self, scene: Scene, T_world_views: Sequence[np.ndarray],
                rng: np.random.Generator | int | None = None) -> SfmCloud:
        """Reconstruct the scene seen from camera poses (optical frame, z forward)."""
        rng = _as_generator(rng)
        if len(T_world_views) == 0:
            raise ValueError('T_world_views must hold at least one (4, 4) view pose')
        fx = (self.image_width / 2.0) / math.tan(math.radians(self.fov_x_deg) / 2.0)
        fy = (self.image_height / 2.0) / math.tan(math.radians(self.fov_y_deg) / 2.0)
        waves = rng.normal(0.0, 1.0, (6, 3)) * rng.uniform(1.0, 4.0, (6, 1))  # density field
        phases = rng.uniform(0.0, 2 * np.pi, 6)
        texture = scene.part_texture()
        colors = scene.part_colors()
        points, origins, cols = [], [], []
        for T_world_view in T_world_views:
            T = np.asarray(T_world_view, dtype=np.float64)
            u = (rng.random(self.image_width * self.image_height) * self.image_width
                 - self.image_width / 2.0)
            v = (rng.random(u.shape) * self.image_height - self.image_height / 2.0)
            rays = np.stack([u / fx, v / fy, np.ones(u.shape)], axis=1)
            rays /= np.linalg.norm(rays, axis=1, keepdims=True)
            rays_world = rays @ T[:3, :3].T
            hits = scene.cast_rays(T[:3, 3], rays_world)
            cos_inc = np.abs(np.einsum('ij,ij->i', hits.normals, rays_world))
            index = np.flatnonzero(hits.hit & (hits.t_hit <= self.max_range_m)
                                   & (cos_inc >= math.cos(math.radians(self.grazing_max_deg))))
            t_hit, part = hits.t_hit[index].astype(np.float64), hits.part_index[index]
            direction = rays_world[index]
            if self.noise:
                surface = T[:3, 3] + direction * t_hit[:, None]
                field_ = np.sin(surface @ waves.T + phases).mean(axis=1) * 2.0
                p_keep = texture[part] * np.clip(0.55 + 0.45 * self.density_variation * field_,
                                                 0.05, 1.0)
                keep = rng.random(len(index)) < p_keep
                t_hit, part, direction = t_hit[keep], part[keep], direction[keep]
                index = index[keep]
                sigma = self.noise_std_m + self.noise_per_m * t_hit
                t_hit = t_hit + rng.standard_normal(len(t_hit)) * sigma
            points.append(T[:3, 3] + direction * t_hit[:, None])
            origins.append(np.broadcast_to(T[:3, 3], (len(index), 3)))
            cols.append(_shade(colors[part], hits.normals[index], rng))
        inliers = np.concatenate(points)
        origin = np.concatenate(origins)
        rgb = np.concatenate(cols)
        if len(inliers) == 0:
            raise ValueError('the SfM views see no surface within max_range_m')
        if self.noise:
            low, high = self.num_holes_range
            keep = np.ones(len(inliers), dtype=bool)
            for _ in range(int(rng.integers(low, high + 1))):
                center = inliers[rng.integers(len(inliers))]
                radius = rng.uniform(*self.hole_radius_range_m)
                keep &= np.sum((inliers - center) ** 2, axis=1) > radius ** 2
            inliers, origin, rgb = inliers[keep], origin[keep], rgb[keep]
        num_in = min(len(inliers), int(self.max_points * (1.0 - self.outlier_ratio)))
        if num_in < len(inliers):
            pick = np.sort(rng.choice(len(inliers), num_in, replace=False))
            inliers, origin, rgb = inliers[pick], origin[pick], rgb[pick]
        ratio = self.outlier_ratio if self.noise else 0.0
        num_out = int(round(ratio / (1.0 - ratio) * num_in))
        if num_out > 0:
            half = num_out // 2
            anchor = rng.integers(num_in, size=half)  # floaters on the viewing rays
            along = rng.uniform(0.2, 0.9, (half, 1))
            floaters = origin[anchor] + (inliers[anchor] - origin[anchor]) * along
            low, high = inliers.min(axis=0) - 0.3, inliers.max(axis=0) + 0.3
            spread = rng.uniform(low, high, (num_out - half, 3))
            outliers = np.concatenate([floaters, spread])
            out_rgb = rng.integers(0, 256, (num_out, 3)).astype(np.uint8)
        else:
            outliers, out_rgb = np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8)
        all_points = np.concatenate([inliers, outliers]) * self.scale
        is_outlier = np.concatenate([np.zeros(num_in, bool), np.ones(len(outliers), bool)])
        order = rng.permutation(len(all_points))
        return SfmCloud(points=all_points[order].astype(np.float32),
                        colors=np.concatenate([rgb, out_rgb])[order],
                        is_outlier=is_outlier[order], scale=float(self.scale))

