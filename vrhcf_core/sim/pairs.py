"""Cross-source registration pairs with exact ground truth, and the 3DCSR directory writer.

`make_pair(seed, scenario=..., difficulty=...)` renders one pair in a fresh room
(`make_scene(seed)`):

- source: the Kinect-like depth camera cloud in its optical frame (finite points only);
- target: 'kinect-lidar' the LiDAR scan in the LiDAR frame, 'kinect-sfm' an SfM-like
  reconstruction in the world (reconstruction) frame, 'kinect-kinect' a second depth frame in
  its optical frame; in each case further moved by a random rigid `T_perturb` (mild for
  'easy', any rotation for 'hard') so the answer is never a constant extrinsic;
- T_target_source (4, 4): maps source points into the target frame.

'hard' also lowers the overlap (the LiDAR scans from a pose further along the trajectory, the
SfM views look from other sides, the second Kinect is further away) and raises SfM noise and
outliers. Clouds are thinned by a `voxel_size_m` (0.01 m) centroid filter to keep files small;
the 0.025 m voxel of the evaluation sees nearly the same density.

`write_pairs` writes the 3DCSR layout `DIR/<easy|hard>/<name>/kinect.ply` + `lidar.ply` |
`sfm.ply` | `kinect2.ply` + `T_gt.txt` (+ `meta.json`). T_gt.txt follows 3DCSR: it holds
T_source_target (= T_kinect_other), the INVERSE of the map from kinect into the other cloud, as
in the authors' evaluation (GuiyuZhao/VRHCF 3DCSR/eval_3DCSR_*.py invert it after reading).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
import json
import logging
import math
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from vrhcf_core.preprocess import voxel_downsample, voxel_downsample_attributes
from vrhcf_core.sim.layout import make_scene
from vrhcf_core.sim.overlap import check_overlap_range, measure_overlap
from vrhcf_core.sim.rig import Rig, Trajectory, look_at, optical_rotation
from vrhcf_core.sim.scene import Scene, rotation_z
from vrhcf_core.sim.sensors import DepthCamera, SfmReconstruction, SpinningLidar
from vrhcf_core.transforms import make_transform

__all__ = ['DIFFICULTIES', 'SCENARIOS', 'TARGET_FILES', 'Pair', 'make_pair', 'pair_seed',
           'write_pair', 'write_pairs']

logger = logging.getLogger(__name__)

SCENARIOS = ('kinect-lidar', 'kinect-sfm', 'kinect-kinect')
DIFFICULTIES = ('easy', 'hard')
TARGET_FILES = {'kinect-lidar': 'lidar.ply', 'kinect-sfm': 'sfm.ply',
                'kinect-kinect': 'kinect2.ply'}
SOURCE_FILE = 'kinect.ply'
GT_FILE = 'T_gt.txt'


@dataclass(frozen=True)
class _Profile:
    max_rotation_deg: float
    max_translation_m: float
    min_overlap: float
    lidar_preset: str
    lidar_offset_m: tuple[float, float]  # how far along the loop the LiDAR pose is
    sfm_views: int
    sfm_azimuth_offset_deg: tuple[float, float]
    sfm_noise_std_m: float
    sfm_noise_per_m: float
    sfm_outlier_ratio: float
    sfm_holes: tuple[int, int]
    kinect_baseline_m: tuple[float, float]
    kinect_turn_deg: tuple[float, float]


_PROFILES = {
    'easy': _Profile(max_rotation_deg=30.0, max_translation_m=0.5, min_overlap=0.45,
                     lidar_preset='os64', lidar_offset_m=(0.0, 0.0), sfm_views=10,
                     sfm_azimuth_offset_deg=(0.0, 30.0), sfm_noise_std_m=0.004,
                     sfm_noise_per_m=0.004, sfm_outlier_ratio=0.02, sfm_holes=(2, 6),
                     kinect_baseline_m=(0.15, 0.4), kinect_turn_deg=(0.0, 15.0)),
    'hard': _Profile(max_rotation_deg=180.0, max_translation_m=2.0, min_overlap=0.2,
                     lidar_preset='hdl32', lidar_offset_m=(0.4, 1.2), sfm_views=6,
                     sfm_azimuth_offset_deg=(30.0, 75.0), sfm_noise_std_m=0.008,
                     sfm_noise_per_m=0.006, sfm_outlier_ratio=0.05, sfm_holes=(4, 10),
                     kinect_baseline_m=(0.5, 1.0), kinect_turn_deg=(15.0, 40.0)),
}


@dataclass(eq=False)
class Pair:
    """A simulated registration pair (satisfies `vrhcf_core.eval.pair_protocol.PairLike`).

    source (N, 3) float32 Kinect points (sensor frame), target (M, 3) float32 points,
    T_target_source (4, 4) float64; colours (uint8, or None) and the LiDAR's intensity and ring
    where the sensor has them; meta: seed, scenario, difficulty, scene, overlap and the poses.
    """

    name: str
    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    meta: dict = field(default_factory=dict)
    source_colors: np.ndarray | None = None
    target_colors: np.ndarray | None = None
    target_intensity: np.ndarray | None = None
    target_ring: np.ndarray | None = None

    @property
    def category(self) -> str:
        """Reporting group '<scenario>/<difficulty>' (e.g. 'kinect-lidar/easy')."""
        return f"{self.meta.get('scenario', 'sim')}/{self.meta.get('difficulty', '')}".rstrip('/')

    def load(self) -> tuple[np.ndarray, np.ndarray]:
        """(source, target): the pair protocol's access (`vrhcf_core.eval.pair_protocol`)."""
        return self.source, self.target


def pair_seed(seed: int, index: int) -> int:
    """Scene seed of pair `index` in a set made with `seed`: hashed, so sets made with
    different seeds share no rooms."""
    state = np.random.SeedSequence([int(seed), int(index)]).generate_state(1, np.uint32)[0]
    return int(state) & 0x7FFFFFFF


def _thin(points: np.ndarray, voxel_size_m: float,
          *attributes: np.ndarray) -> tuple[np.ndarray, ...]:
    """Centroids and averaged attributes per `voxel_size_m` voxel (0 = no thinning)."""
    if voxel_size_m <= 0.0 or len(points) == 0:
        return (points, *attributes)
    return voxel_downsample_attributes(points, voxel_size_m, *attributes)


def _apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return (points @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def _random_transform(rng: np.random.Generator, max_rotation_deg: float,
                      max_translation_m: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = math.radians(rng.uniform(0.0, max_rotation_deg))
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    translation = direction * max_translation_m * rng.random() ** (1.0 / 3.0)
    return make_transform(Rotation.from_rotvec(axis * angle).as_matrix(), translation)


def _overlap(source_in_target: np.ndarray, target: np.ndarray, radius_m: float) -> float:
    """View coverage: share of (0.05 m thinned) source points with a target point within
    `radius_m` (the default pairs' acceptance test; `measure_overlap` is the recorded one)."""
    probe = voxel_downsample(source_in_target, 0.05)
    distance, _ = cKDTree(target).query(probe, k=1, distance_upper_bound=radius_m)
    return float(np.mean(np.isfinite(distance)))


# Room shell parts: a view of nothing but these is a floor/wall corner that no local
# descriptor can register (it slides along the planes); such views are redrawn.
SHELL_KINDS = frozenset({'wall', 'floor', 'ceiling', 'trim', 'rug', 'picture', 'light'})
MIN_OBJECT_SHARE = 0.2


def _object_share(scene: Scene, frame) -> float:
    """Share of valid pixels that hit furniture or clutter rather than the room shell."""
    hit = frame.part_index[frame.valid_mask]
    if hit.size == 0:
        return 0.0
    is_shell = np.array([part.kind in SHELL_KINDS for part in scene.parts] + [True])
    return float(np.mean(~is_shell[np.where(hit >= 0, hit, -1)]))


def _usable_view(frame, min_valid: float, min_points_25mm: int, scene: Scene | None = None,
                 min_object_share: float = MIN_OBJECT_SHARE) -> bool:
    valid = frame.valid_mask
    if valid.sum() < min_valid or np.median(frame.depth_m[valid]) < 1.0:
        return False
    if scene is not None and _object_share(scene, frame) < min_object_share:
        return False
    return len(voxel_downsample(frame.valid_points(), 0.025)) >= min_points_25mm


def _handheld_pose(scene: Scene, trajectory: Trajectory,
                   rng: np.random.Generator) -> np.ndarray | None:
    base = trajectory.pose_at_distance(rng.uniform(0.0, trajectory.length_m))
    position = base[:3, 3] + np.array([*rng.normal(0.0, 0.2, 2), rng.uniform(0.9, 1.7)])
    if not scene.is_free(position, 0.25):
        return None
    R = optical_rotation(rng.uniform(-np.pi, np.pi), math.radians(rng.uniform(-5.0, 35.0)),
                         math.radians(rng.normal(0.0, 3.0)))
    return make_transform(R, position)


def _sfm_views(scene: Scene, T_world_camera: np.ndarray, look_at_point: np.ndarray,
               profile: _Profile, rng: np.random.Generator) -> list[np.ndarray]:
    """Views around the point the Kinect looks at, from other sides for 'hard'."""
    back = T_world_camera[:2, 3] - look_at_point[:2]
    azimuth0 = math.atan2(back[1], back[0])
    offset = math.radians(rng.uniform(*profile.sfm_azimuth_offset_deg)) * rng.choice([-1, 1])
    views = []
    for _ in range(profile.sfm_views * 6):
        if len(views) == profile.sfm_views:
            break
        azimuth = azimuth0 + offset + math.radians(rng.uniform(-60.0, 60.0))
        distance = rng.uniform(1.2, 3.0)
        eye = np.array([look_at_point[0] + distance * math.cos(azimuth),
                        look_at_point[1] + distance * math.sin(azimuth),
                        rng.uniform(0.6, min(2.0, scene.room_size_m[2] - 0.3))])
        if not scene.is_free(eye, 0.2):
            continue
        views.append(look_at(eye, look_at_point + rng.normal(0.0, 0.3, 3),
                             roll_rad=math.radians(rng.normal(0.0, 5.0))))
    return views


@dataclass(frozen=True)
class _PartialProfile:
    """How `make_pair(..., overlap=...)` draws partial-overlap geometry (both sides)."""

    lidar_presets: tuple[str, ...] = ('vlp16', 'hdl32', 'os64')
    lidar_max_range_m: tuple[float, float] = (3.0, 12.0)  # short-range units, or a cut-off
    lidar_height_m: tuple[float, float] = (0.3, 1.9)  # low bumper mount .. mast / roof
    lidar_mount_offset_m: float = 0.4  # horizontal offset of the mount from the camera
    lidar_trajectory_offset_m: tuple[float, float] = (0.0, 2.0)  # the sweep taken elsewhere
    lidar_sector_deg: tuple[float, float] = (60.0, 360.0)  # azimuth kept (cropped to a view)
    lidar_sector_jitter_deg: float = 60.0
    sfm_look_offset_m: tuple[float, float] = (0.0, 2.5)  # the SfM models another part
    sfm_views: tuple[int, int] = (4, 10)
    sfm_max_range_m: tuple[float, float] = (2.5, 6.0)
    kinect_baseline_m: tuple[float, float] = (0.3, 2.0)
    kinect_turn_deg: tuple[float, float] = (10.0, 70.0)
    kinect_look_offset_m: tuple[float, float] = (0.0, 1.5)
    max_attempts: int = 60
    second_view_tries: int = 4  # target-sensor poses drawn per usable camera view


PARTIAL = _PartialProfile()


def _lidar_sector(points: np.ndarray, center_rad: float, width_deg: float) -> np.ndarray:
    """Mask of LiDAR points (N, 3, LiDAR frame) whose azimuth lies in the sector."""
    if width_deg >= 360.0:
        return np.ones(len(points), dtype=bool)
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    delta = np.angle(np.exp(1j * (azimuth - center_rad)))
    return np.abs(delta) <= math.radians(width_deg) / 2.0


def _partial_lidar(scene: Scene, trajectory: Trajectory, distance: float,
                   T_world_camera: np.ndarray, lidar: SpinningLidar | None,
                   rng: np.random.Generator) -> tuple[np.ndarray, SpinningLidar, dict] | None:
    """A LiDAR pose and sensor that see only part of the camera's view (and much else)."""
    step = rng.uniform(*PARTIAL.lidar_trajectory_offset_m) * rng.choice([-1.0, 1.0])
    base = trajectory.pose_at_distance(distance + step)
    base[:3, :3] = base[:3, :3] @ rotation_z(rng.uniform(-np.pi, np.pi))
    offset = rng.uniform(-PARTIAL.lidar_mount_offset_m, PARTIAL.lidar_mount_offset_m, 2)
    height = rng.uniform(*PARTIAL.lidar_height_m)
    position = base[:3, 3] + base[:3, :3] @ np.array([offset[0], offset[1], 0.0])
    position[2] = min(height, scene.room_size_m[2] - 0.25)
    if not scene.is_free(position, 0.15):
        return None
    if lidar is None:
        preset = str(rng.choice(PARTIAL.lidar_presets))
        lidar = SpinningLidar.preset(preset, max_range_m=float(
            rng.uniform(*PARTIAL.lidar_max_range_m)))
    T_world_lidar = make_transform(base[:3, :3], position)
    # the sector kept is centred near the direction of what the camera looks at
    look = T_world_camera[:3, 3] + 2.0 * T_world_camera[:3, 2]
    look_lidar = np.linalg.inv(T_world_lidar)[:3, :3] @ (look - position)
    center = math.atan2(look_lidar[1], look_lidar[0]) + math.radians(
        rng.uniform(-PARTIAL.lidar_sector_jitter_deg, PARTIAL.lidar_sector_jitter_deg))
    sector = float(rng.uniform(*PARTIAL.lidar_sector_deg))
    info = {'lidar_height_m': float(position[2]), 'lidar_trajectory_offset_m': float(step),
            'lidar_max_range_m': float(lidar.max_range_m), 'lidar_sector_deg': sector,
            'lidar_sector_center_deg': math.degrees(center)}
    return T_world_lidar, lidar, info


def _partial_look_point(scene: Scene, look: np.ndarray, rng: np.random.Generator,
                        offset_m: tuple[float, float] = PARTIAL.sfm_look_offset_m) -> np.ndarray:
    """A point the other sensor looks at: the Kinect's, moved to a neighbouring part of the
    room by a horizontal offset drawn from `offset_m`."""
    distance = rng.uniform(*offset_m)
    heading = rng.uniform(-np.pi, np.pi)
    moved = look + distance * np.array([math.cos(heading), math.sin(heading), 0.0])
    moved[:2] = np.clip(moved[:2], 0.3, scene.room_size_m[:2] - 0.3)
    moved[2] = np.clip(moved[2], 0.2, scene.room_size_m[2] - 0.3)
    return moved


def make_pair(seed: int, *, scenario: str = 'kinect-lidar', difficulty: str = 'easy',
              voxel_size_m: float = 0.01, camera: DepthCamera | None = None,
              lidar: SpinningLidar | None = None, sfm: SfmReconstruction | None = None,
              rig: Rig | None = None, max_attempts: int | None = None, name: str | None = None,
              min_source_points_25mm: int = 6000,
              overlap: tuple[float, float] | None = None) -> Pair:
    """One pair in room `make_scene(seed)`; deterministic per (seed, scenario, difficulty,
    overlap).

    camera / lidar / sfm / rig override the sensors (defaults: 640x480 Kinect; LiDAR 'os64'
    for easy, 'hard' 'hdl32'; SfM with the difficulty's noise, outlier share and holes).
    Poses are redrawn up to `max_attempts` times (default 40, 60 with `overlap`) until the
    Kinect view is usable (a quarter of the pixels valid, median depth >= 1 m, at least
    `min_source_points_25mm` points after a 0.025 m voxel filter, scaled by the image size).

    Without `overlap` (the bench's pairs, unchanged): the attempt is kept once its view
    coverage (share of the 0.05 m-thinned Kinect points with a target point within 0.1 m for
    LiDAR, 0.05 m otherwise; meta['view_coverage']) reaches the difficulty's minimum (0.45
    easy, 0.2 hard); otherwise the best attempt is returned.

    With `overlap=(min, max)`: the geometry is drawn for partial overlap both ways (a LiDAR
    with a realistic vertical field of view, a range limit, another mount height and pose,
    its sweep cropped to an azimuth sector; SfM views of a neighbouring part of the room with
    a limited range; a second Kinect further away and turned further), and attempts are
    redrawn until the measured `overlap` (`vrhcf_core.sim.overlap.measure_overlap`: the min of
    the source-side and target-side shares within 0.1 m under the ground truth) lies in
    [min, max]; RuntimeError when no attempt does.

    Every pair records meta['overlap'], ['overlap_source'], ['overlap_target'] and
    ['overlap_radius_m'] (the definition above) whichever mode made it.
    """
    if scenario not in SCENARIOS:
        raise ValueError(f'scenario must be one of {SCENARIOS}, got {scenario!r}')
    if difficulty not in DIFFICULTIES:
        raise ValueError(f'difficulty must be one of {DIFFICULTIES}, got {difficulty!r}')
    if voxel_size_m < 0.0:
        raise ValueError(f'voxel_size_m must be >= 0, got {voxel_size_m}')
    overlap = check_overlap_range(overlap)
    partial = overlap is not None
    if max_attempts is None:
        max_attempts = PARTIAL.max_attempts if partial else 40
    if max_attempts < 1:
        raise ValueError(f'max_attempts must be >= 1, got {max_attempts}')
    profile = _PROFILES[difficulty]
    scene = make_scene(seed)
    stream = [int(seed), SCENARIOS.index(scenario), DIFFICULTIES.index(difficulty), 0xC5]
    if partial:  # its own stream: the default pairs stay exactly what they were
        stream += [0x0F, int(round(overlap[0] * 1000)), int(round(overlap[1] * 1000))]
    rng = np.random.default_rng(np.random.SeedSequence(stream))
    camera = camera or (rig.camera if rig is not None else DepthCamera())
    rig = rig or Rig(camera=camera)
    fixed_lidar = lidar
    lidar = lidar or SpinningLidar.preset(profile.lidar_preset)
    sfm = sfm or SfmReconstruction(noise_std_m=profile.sfm_noise_std_m,
                                   noise_per_m=profile.sfm_noise_per_m,
                                   outlier_ratio=profile.sfm_outlier_ratio,
                                   num_holes_range=profile.sfm_holes)
    trajectory = Trajectory.from_scene(scene)
    min_valid = 0.25 * camera.width * camera.height
    # a camera facing a nearby wall sees one plane: too little to register against
    min_source_points = int(min_source_points_25mm * camera.width * camera.height / 307200)

    best: Pair | None = None
    measured = []
    for attempt in range(max_attempts):
        meta: dict = {'seed': int(seed), 'scenario': scenario, 'difficulty': difficulty,
                      'scene': scene.name, 'room_size_m': scene.room_size_m.tolist(),
                      'attempt': attempt, 'voxel_size_m': voxel_size_m,
                      'overlap_range': list(overlap) if partial else None}
        if scenario == 'kinect-lidar':
            distance = rng.uniform(0.0, trajectory.length_m)
            base = trajectory.pose_at_distance(distance)
            # the robot turns on the spot: any heading at a point of the loop
            base[:3, :3] = base[:3, :3] @ rotation_z(rng.uniform(-np.pi, np.pi))
            T_world_camera = base @ rig.T_base_camera
        else:
            T_world_camera = _handheld_pose(scene, trajectory, rng)
            if T_world_camera is None:
                continue
        frame = camera.capture(scene, T_world_camera, rng)
        if not _usable_view(frame, min_valid, min_source_points, scene):
            continue
        source, source_colors = _thin(frame.valid_points(), voxel_size_m,
                                                 frame.valid_colors())
        T_perturb = _random_transform(rng, profile.max_rotation_deg, profile.max_translation_m)
        target_colors = intensity = ring = None
        if scenario == 'kinect-lidar':
            if partial:
                for _ in range(PARTIAL.second_view_tries):
                    drawn = _partial_lidar(scene, trajectory, distance, T_world_camera,
                                           fixed_lidar, rng)
                    if drawn is not None:
                        break
                if drawn is None:
                    continue
                T_world_lidar, used_lidar, info = drawn
                meta.update(info)
            else:
                step = rng.uniform(*profile.lidar_offset_m) * rng.choice([-1.0, 1.0])
                lidar_base = base if step == 0.0 else trajectory.pose_at_distance(
                    distance + step)
                T_world_lidar = lidar_base @ rig.T_base_lidar
                used_lidar = lidar
            scan = used_lidar.capture(scene, T_world_lidar, rng)
            target, intensity, ring = scan.points, scan.intensity, scan.ring
            if partial:
                keep = _lidar_sector(target, math.radians(meta['lidar_sector_center_deg']),
                                     meta['lidar_sector_deg'])
                target, intensity, ring = target[keep], intensity[keep], ring[keep]
                if len(target) < 500:
                    continue
            T_target_source = T_perturb @ np.linalg.inv(T_world_lidar) @ T_world_camera
            meta['T_world_lidar'] = T_world_lidar.tolist()
            meta['lidar'] = {'num_rings': used_lidar.num_rings,
                             'vertical_fov_deg': list(used_lidar.vertical_fov_deg),
                             'azimuth_step_deg': used_lidar.azimuth_step_deg,
                             'max_range_m': used_lidar.max_range_m}
            radius = 0.1
        elif scenario == 'kinect-sfm':
            look = np.median(_apply(T_world_camera, frame.valid_points()), axis=0)
            used_sfm, used_profile = sfm, profile
            if partial:
                look = _partial_look_point(scene, look, rng)
                used_profile = replace(profile, sfm_views=int(rng.integers(
                    PARTIAL.sfm_views[0], PARTIAL.sfm_views[1] + 1)))
                used_sfm = replace(sfm, max_range_m=float(rng.uniform(
                    *PARTIAL.sfm_max_range_m)))
                meta['sfm_look_at'] = look.tolist()
                meta['sfm_max_range_m'] = used_sfm.max_range_m
            views = _sfm_views(scene, T_world_camera, look, used_profile, rng)
            if len(views) < 3:
                continue
            try:
                cloud = used_sfm.capture(scene, views, rng)
            except ValueError:  # the views see nothing within range
                if not partial:
                    raise
                continue
            target, target_colors = _thin(cloud.points, voxel_size_m, cloud.colors)
            T_target_source = T_perturb @ T_world_camera
            meta['T_world_views'] = [v.tolist() for v in views]
            meta['sfm_outlier_ratio'] = sfm.outlier_ratio
            radius = 0.05
        else:
            turn_range = PARTIAL.kinect_turn_deg if partial else profile.kinect_turn_deg
            baseline_range = PARTIAL.kinect_baseline_m if partial else profile.kinect_baseline_m
            # partial overlap: a few second views per first one (far views are often blocked)
            look = np.median(_apply(T_world_camera, frame.valid_points()), axis=0)
            for _ in range(PARTIAL.second_view_tries if partial else 1):
                turn = math.radians(rng.uniform(*turn_range)) * rng.choice([-1, 1])
                heading = rng.uniform(-np.pi, np.pi)
                move = rng.uniform(*baseline_range) * np.array(
                    [math.cos(heading), math.sin(heading), rng.uniform(-0.2, 0.2)])
                tilt = Rotation.from_euler('x', rng.normal(0.0, 5.0), degrees=True).as_matrix()
                R2 = rotation_z(turn) @ T_world_camera[:3, :3] @ tilt  # turn about z, tilt optics
                T_world_camera2 = make_transform(R2, T_world_camera[:3, 3] + move)
                if partial:  # from elsewhere, at a point beside what the first view sees
                    aim = _partial_look_point(scene, look, rng,
                                              PARTIAL.kinect_look_offset_m)
                    T_world_camera2 = look_at(T_world_camera[:3, 3] + move, aim,
                                              roll_rad=math.radians(rng.normal(0.0, 5.0)))
                    meta['kinect2_look_at'] = aim.tolist()
                frame2 = None
                if not scene.is_free(T_world_camera2[:3, 3], 0.2):
                    continue
                frame2 = camera.capture(scene, T_world_camera2, rng)
                if _usable_view(frame2, min_valid, min_source_points, scene):
                    break
                frame2 = None
            if frame2 is None:
                continue
            target, target_colors = _thin(frame2.valid_points(), voxel_size_m,
                                                     frame2.valid_colors())
            T_target_source = T_perturb @ np.linalg.inv(T_world_camera2) @ T_world_camera
            meta['T_world_camera2'] = T_world_camera2.tolist()
            radius = 0.05
        target = _apply(T_perturb, target)
        coverage = _overlap(_apply(T_target_source, source), target, radius)
        measured_overlap = measure_overlap(source, target, T_target_source)
        meta.update({'T_world_camera': T_world_camera.tolist(), 'T_perturb': T_perturb.tolist(),
                     'view_coverage': coverage, 'view_coverage_radius_m': radius,
                     **measured_overlap.as_meta(),
                     'num_source': int(len(source)), 'num_target': int(len(target))})
        pair = Pair(name=name or scene.name, source=source, target=target,
                    T_target_source=T_target_source, meta=meta, source_colors=source_colors,
                    target_colors=target_colors, target_intensity=intensity, target_ring=ring)
        if partial:
            measured.append(round(measured_overlap.overlap, 3))
            if overlap[0] <= measured_overlap.overlap <= overlap[1]:
                return pair
            continue
        if coverage >= profile.min_overlap:
            return pair
        if best is None or coverage > best.meta['view_coverage']:
            best = pair
    if partial:
        raise RuntimeError(f'no {scenario} pair in scene {scene.name} with overlap in '
                           f'[{overlap[0]}, {overlap[1]}] after {max_attempts} attempts '
                           f'(measured {measured})')
    if best is None:
        raise RuntimeError(f'no usable {scenario} pair in scene {scene.name} after '
                           f'{max_attempts} attempts')
    logger.warning('pair %s: view coverage %.2f below the %s minimum %.2f', best.name,
                   best.meta['view_coverage'], difficulty, profile.min_overlap)
    return best


def _write_ply(path: Path, points: np.ndarray, colors: np.ndarray | None = None,
               **scalars: np.ndarray | None) -> None:
    import open3d as o3d

    cloud = o3d.t.geometry.PointCloud()
    cloud.point.positions = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
    if colors is not None:
        cloud.point.colors = o3d.core.Tensor(np.ascontiguousarray(colors, dtype=np.uint8))
    for key, values in scalars.items():
        if values is not None:
            cloud.point[key] = o3d.core.Tensor(np.ascontiguousarray(values).reshape(-1, 1))
    if not o3d.t.io.write_point_cloud(str(path), cloud):
        raise OSError(f'{path}: could not write the point cloud')


def write_pair(pair: Pair, directory: str | Path) -> Path:
    """Write one pair as a 3DCSR scene folder; returns the folder.

    kinect.ply (xyz + rgb), the target file of the scenario (lidar.ply with intensity and ring,
    sfm.ply / kinect2.ply with rgb), T_gt.txt = inverse(T_target_source) = T_kinect_other (the
    3DCSR convention), meta.json (seed, poses, overlap).
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    scenario = pair.meta.get('scenario', 'kinect-lidar')
    _write_ply(directory / SOURCE_FILE, pair.source, pair.source_colors)
    _write_ply(directory / TARGET_FILES[scenario], pair.target, pair.target_colors,
               intensity=pair.target_intensity, ring=pair.target_ring)
    np.savetxt(directory / GT_FILE, np.linalg.inv(pair.T_target_source), fmt='%.10f')
    meta = {**pair.meta, 'T_target_source': pair.T_target_source.tolist(),
            'T_gt_convention': 'T_gt.txt = inverse(T_target_source): maps the other cloud '
                               'into the kinect frame (3DCSR)'}
    (directory / 'meta.json').write_text(json.dumps(meta, indent=1))
    return directory


def write_pairs(output_dir: str | Path, *, scenario: str, num_pairs: int, seed: int,
                difficulty: str = 'easy', voxel_size_m: float = 0.01,
                start_index: int = 0,
                overlap: tuple[float, float] | None = None) -> list[Path]:
    """Simulate `num_pairs` pairs and write them as `output_dir/<easy|hard>/<name>/`.

    Pair i uses room `pair_seed(seed, i)` and is named f'{i:04d}_room<seed>'. difficulty
    'easy' | 'hard' | 'mixed' (even i easy, odd i hard). Returns the pair folders. Read them
    back with `vrhcf_core.eval.datasets.ThreeDCSRDataset(output_dir)`. With `overlap=(min,
    max)` each pair is drawn for partial overlap in that range (see `make_pair`); meta.json
    records the measured overlap_source, overlap_target and overlap.
    """
    if num_pairs < 0:
        raise ValueError(f'num_pairs must be >= 0, got {num_pairs}')
    if difficulty not in (*DIFFICULTIES, 'mixed'):
        raise ValueError(f"difficulty must be 'easy', 'hard' or 'mixed', got {difficulty!r}")
    if scenario not in SCENARIOS:
        raise ValueError(f'scenario must be one of {SCENARIOS}, got {scenario!r}')
    output_dir = Path(output_dir)
    folders = []
    for i in range(start_index, start_index + num_pairs):
        level = difficulty if difficulty != 'mixed' else DIFFICULTIES[i % 2]
        scene_seed = pair_seed(seed, i)
        pair = make_pair(scene_seed, scenario=scenario, difficulty=level,
                         voxel_size_m=voxel_size_m, name=f'{i:04d}_room{scene_seed}',
                         overlap=overlap)
        pair.meta.update({'set_seed': int(seed), 'index': i})
        folders.append(write_pair(pair, output_dir / level / pair.name))
    return folders

