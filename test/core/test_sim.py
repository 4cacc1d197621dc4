"""Simulator: determinism per seed, sensor physics, rig/trajectory, and pair ground truth."""
import math

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

from vrhcf_core.sim import (
    DepthCamera,
    Rig,
    Scene,
    SfmReconstruction,
    SpinningLidar,
    Trajectory,
    kinect_axial_noise_std_m,
    look_at,
    make_pair,
    make_scene,
    rig_sequence,
)
from vrhcf_core.sim.overlap import measure_overlap
from vrhcf_core.transforms import make_transform

SMALL_CAMERA = DepthCamera(width=160, height=120)


def _box(x0, x1, y0, y1, z0, z1):
    mesh = o3d.geometry.TriangleMesh.create_box(x1 - x0, y1 - y0, z1 - z0)
    mesh.translate((x0, y0, z0))
    return mesh


def _wall_scene(distance_m, hole_half_m=0.0):
    """A 10 x 10 m wall facing a camera at the origin looking along +z, optionally with a
    square hole of half-size hole_half_m centred on the optical axis."""
    z0, z1 = distance_m, distance_m + 0.1
    if hole_half_m <= 0.0:
        return Scene.from_meshes([_box(-5, 5, -5, 5, z0, z1)])
    h = hole_half_m
    return Scene.from_meshes([_box(-5, -h, -5, 5, z0, z1), _box(h, 5, -5, 5, z0, z1),
                              _box(-h, h, -5, -h, z0, z1), _box(-h, h, h, 5, z0, z1)])


def _transform(T, points):
    return points @ T[:3, :3].T + T[:3, 3]


# ---- scenes ----------------------------------------------------------------------------------
def test_scene_is_deterministic_per_seed_and_differs_across_seeds():
    a, b, c = make_scene(5), make_scene(5), make_scene(6)
    assert np.array_equal(a.room_size_m, b.room_size_m)
    assert len(a.parts) == len(b.parts)
    for pa, pb in zip(a.parts, b.parts):
        assert pa.kind == pb.kind and pa.material == pb.material
        assert np.array_equal(np.asarray(pa.mesh.vertices), np.asarray(pb.mesh.vertices))
    assert not np.array_equal(a.room_size_m, c.room_size_m)


def test_scenes_vary_and_stay_plausible():
    kinds = set()
    for seed in range(12):
        scene = make_scene(seed)
        lx, ly, h = scene.room_size_m
        assert 3.0 <= lx <= 8.0 and 3.0 <= ly <= 8.0 and 2.4 <= h <= 3.2
        assert any(o.kind == 'door' for o in scene.openings)
        assert len(scene.objects) >= 2
        kinds |= {o['kind'] for o in scene.objects}
        loop = scene.robot_loop_xy
        assert np.all(loop > 0.5) and np.all(loop < scene.room_size_m[:2] - 0.5)
        # the robot loop is clear of furniture: nothing within 0.3 m of it at 0.5 m height
        probe = np.column_stack([loop[::10], np.full(len(loop[::10]), 0.5)])
        assert scene.distance_to_surface(probe).min() > 0.3
    assert len(kinds) >= 7, kinds


# ---- depth camera ----------------------------------------------------------------------------
def test_depth_frame_is_organized_and_deterministic():
    scene = make_scene(3)
    T_world_camera = Trajectory.from_scene(scene).pose_at(1.0) @ Rig().T_base_camera
    a = SMALL_CAMERA.capture(scene, T_world_camera, np.random.default_rng(1))
    b = SMALL_CAMERA.capture(scene, T_world_camera, np.random.default_rng(1))
    c = SMALL_CAMERA.capture(scene, T_world_camera, np.random.default_rng(2))
    assert a.points.shape == (120, 160, 3) and a.points.dtype == np.float32
    assert a.rgb.shape == (120, 160, 3) and a.rgb.dtype == np.uint8
    assert np.array_equal(a.points, b.points, equal_nan=True)
    assert np.array_equal(a.rgb, b.rgb)
    assert not np.array_equal(a.points, c.points, equal_nan=True)
    missing = np.isnan(a.points)
    assert np.array_equal(missing.any(axis=2), missing.all(axis=2))  # whole points are NaN
    assert np.array_equal(~a.valid_mask, missing[..., 2])
    assert a.valid_mask.mean() > 0.5


def test_depth_is_nan_through_an_opening_and_beyond_range():
    camera = SMALL_CAMERA
    K = camera.intrinsics
    u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    x, y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]  # ray slopes
    margin = 1.5 / K[0, 0]  # 1.5 pixels either side of the hole's edge
    # through the hole: clear of its edges on the wall's far face (z = 2.1) too
    inside = (np.abs(x) * 2.1 < 0.5 - 2.1 * margin) & (np.abs(y) * 2.1 < 0.5 - 2.1 * margin)
    outside = (np.abs(x) * 2.0 > 0.5 + 2.0 * margin) | (np.abs(y) * 2.0 > 0.5 + 2.0 * margin)
    scene = _wall_scene(2.0, hole_half_m=0.5)
    exact = DepthCamera(width=160, height=120, noise=False).capture(scene, np.eye(4))
    assert np.all(np.isnan(exact.depth_m[inside]))
    assert np.all(exact.part_index[inside] == -1)
    assert np.all(np.isfinite(exact.depth_m[outside]))
    assert np.allclose(exact.depth_m[outside], 2.0, atol=1e-4)
    noisy = camera.capture(scene, np.eye(4), 0)
    assert np.all(np.isnan(noisy.depth_m[inside]))
    assert np.isfinite(noisy.depth_m[outside]).mean() > 0.97
    for distance in (5.0, 0.3):  # beyond max range, closer than min range
        frame = camera.capture(_wall_scene(distance), np.eye(4), 0)
        assert np.all(np.isnan(frame.points))
        assert np.all(frame.part_index >= 0)  # the rays did hit: no depth by range limits


@pytest.mark.parametrize('distance_m', [1.0, 3.0])
def test_depth_noise_statistics_match_the_kinect_model(distance_m):
    scene = _wall_scene(distance_m)
    camera = DepthCamera(width=160, height=120)
    exact = DepthCamera(width=160, height=120, noise=False).capture(scene, np.eye(4))
    noisy = camera.capture(scene, np.eye(4), 7)
    center = np.zeros((120, 160), bool)
    center[30:90, 40:120] = True  # incidence < 15 deg
    valid = center & noisy.valid_mask
    assert valid.sum() > 0.95 * center.sum()
    error = noisy.depth_m[valid] - exact.depth_m[valid]
    sigma = kinect_axial_noise_std_m(distance_m, 0.0)
    step = distance_m ** 2 * camera.disparity_step_px / (camera.native_fx * camera.baseline_m)
    expected = math.sqrt(sigma ** 2 + step ** 2 / 12.0)  # noise plus disparity rounding
    assert 0.8 < error.std() / expected < 1.25, (error.std(), expected)
    assert abs(error.mean()) < 0.25 * expected
    # lateral noise moves points sideways only: the points stay on the wall plane
    assert np.allclose(noisy.points[valid][:, 2], noisy.depth_m[valid])


def test_projector_shadow_beside_a_foreground_object():
    wall = _box(-5, 5, -5, 5, 2.5, 2.6)
    post = _box(-0.2, 0.2, -5, 5, 1.0, 1.1)  # a vertical post between camera and wall
    scene = Scene.from_meshes([wall, post])
    K = SMALL_CAMERA.intrinsics
    row = 60
    u = np.arange(160)
    x_wall = 2.5 * (u - K[0, 2]) / K[0, 0]
    # projector at x = +0.075: the post hides wall x in [-0.6125, 0.3875] from it, the camera
    # sees the wall for |x| > 0.5, so the band x in [-0.6, -0.52] is lit by nothing
    band = (x_wall > -0.6) & (x_wall < -0.52)
    assert band.sum() >= 2
    clean = dict(width=160, height=120, random_dropout=0.0, lateral_noise_px=0.0)
    shadowed = DepthCamera(**clean).capture(scene, np.eye(4), 0)
    no_shadow = DepthCamera(projector_shadow=False, **clean).capture(scene, np.eye(4), 0)
    assert np.all(np.isnan(shadowed.depth_m[row, band]))
    assert np.all(np.isfinite(no_shadow.depth_m[row, band]))
    right = (x_wall > 0.55) & (x_wall < 0.9)
    assert np.all(np.isfinite(shadowed.depth_m[row, right]))


# ---- LiDAR -----------------------------------------------------------------------------------
def _lidar_pose(scene):
    return Trajectory.from_scene(scene).pose_at(2.0) @ Rig().T_base_lidar


def test_lidar_points_lie_on_their_rings_and_are_deterministic():
    scene = make_scene(3)
    lidar = SpinningLidar.preset('vlp16', azimuth_step_deg=0.5)
    scan = lidar.capture(scene, _lidar_pose(scene), np.random.default_rng(4))
    again = lidar.capture(scene, _lidar_pose(scene), np.random.default_rng(4))
    assert np.array_equal(scan.points, again.points) and np.array_equal(scan.ring, again.ring)
    assert scan.ring.dtype == np.uint16 and scan.points.dtype == np.float32
    assert len(scan.points) > 0.9 * 16 * 720
    assert set(np.unique(scan.ring)) == set(range(16))
    x, y, z = scan.points.T.astype(np.float64)
    elevation = np.degrees(np.arctan2(z, np.hypot(x, y)))
    assert np.abs(elevation - lidar.ring_elevations_deg[scan.ring]).max() < 0.01
    ranges = np.linalg.norm(scan.points, axis=1)
    assert ranges.min() >= lidar.min_range_m and ranges.max() <= lidar.max_range_m
    assert np.all((scan.intensity >= 0) & (scan.intensity <= 255))
    assert np.all(np.diff(scan.time_offset_s) >= 0) and scan.time_offset_s.max() < 0.1


def test_lidar_range_noise_matches_the_configured_std():
    scene = make_scene(3)
    pose = _lidar_pose(scene)
    lidar = SpinningLidar.preset('vlp16', azimuth_step_deg=0.5, range_noise_m=0.03)
    exact = SpinningLidar.preset('vlp16', azimuth_step_deg=0.5, noise=False)

    def keyed(scan):
        column = np.round(scan.time_offset_s * lidar.rotation_rate_hz * lidar.num_azimuths)
        return column.astype(np.int64) * lidar.num_rings + scan.ring

    noisy, clean = lidar.capture(scene, pose, 0), exact.capture(scene, pose)
    common, i, j = np.intersect1d(keyed(noisy), keyed(clean), return_indices=True)
    assert len(common) > 0.9 * len(clean.points)
    error = (np.linalg.norm(noisy.points[i], axis=1) - np.linalg.norm(clean.points[j], axis=1))
    assert 0.027 < error.std() < 0.033
    assert abs(error.mean()) < 0.003


@pytest.mark.parametrize('preset,rings', [('hdl32', 32), ('os64', 64), ('os128', 128)])
def test_lidar_presets(preset, rings):
    lidar = SpinningLidar.preset(preset)
    assert lidar.num_rings == rings == len(lidar.ring_elevations_deg)
    assert np.all(np.diff(lidar.ring_elevations_deg) > 0)
    with pytest.raises(ValueError):
        SpinningLidar.preset('nope')


# ---- SfM -------------------------------------------------------------------------------------
def _sfm_views(scene, count=6):
    loop = scene.robot_loop_xy
    center = np.array([*scene.room_size_m[:2] / 2.0, 0.8])
    return [look_at(np.array([*loop[k], 1.4]), center)
            for k in np.linspace(0, len(loop) - 1, count).astype(int)]


def test_sfm_outlier_share_and_surface_noise():
    scene = make_scene(4)
    sfm = SfmReconstruction(image_width=120, image_height=90, outlier_ratio=0.05)
    cloud = sfm.capture(scene, _sfm_views(scene), np.random.default_rng(0))
    assert len(cloud.points) > 5000
    assert abs(cloud.is_outlier.mean() - 0.05) < 0.003
    distance = scene.distance_to_surface(cloud.points)
    assert np.quantile(distance[~cloud.is_outlier], 0.95) < 0.06
    far_share = np.mean(distance > 0.1)
    assert 0.025 < far_share < 0.06, far_share
    again = sfm.capture(scene, _sfm_views(scene), np.random.default_rng(0))
    assert np.array_equal(cloud.points, again.points)


def test_sfm_noise_free_and_scaled():
    scene = make_scene(4)
    exact = SfmReconstruction(image_width=60, image_height=45, noise=False, scale=2.0)
    cloud = exact.capture(scene, _sfm_views(scene, 3))
    assert not cloud.is_outlier.any()
    assert scene.distance_to_surface(cloud.points / 2.0).max() < 1e-3


# ---- rig and trajectory ----------------------------------------------------------------------
def test_trajectory_is_a_smooth_closed_loop_at_constant_speed():
    scene = make_scene(2)
    trajectory = Trajectory.from_scene(scene, speed_mps=0.5)
    start, end = trajectory.pose_at(0.0), trajectory.pose_at(trajectory.period_s)
    assert np.allclose(start, end, atol=1e-6)
    dt = 0.1
    a, b = trajectory.pose_at(3.0), trajectory.pose_at(3.0 + dt)
    step = b[:3, 3] - a[:3, 3]
    assert np.linalg.norm(step) == pytest.approx(0.5 * dt, rel=0.02)
    heading = a[:3, 0]  # base x axis points along the path
    assert np.dot(heading, step / np.linalg.norm(step)) > 0.99
    assert np.allclose(a[:3, :3] @ a[:3, :3].T, np.eye(3), atol=1e-9)


def test_rig_extrinsic_and_sequence():
    rig = Rig(camera=DepthCamera(width=64, height=48),
              lidar=SpinningLidar.preset('vlp16', azimuth_step_deg=2.0))
    T = rig.T_lidar_camera
    assert np.allclose(T[:3, 3], [0.2, 0.0, 0.3])
    forward = T[:3, 2]  # optical z in the LiDAR frame: ahead and 15 deg down
    assert np.allclose(forward, [math.cos(math.radians(15)), 0, -math.sin(math.radians(15))])
    scene = make_scene(2)
    frames = list(rig_sequence(scene, duration_s=1.0, rig=rig, seed=3))
    assert sum(f.sensor == 'camera' for f in frames) == 15
    assert sum(f.sensor == 'lidar' for f in frames) == 10
    stamps = [f.stamp_s for f in frames]
    assert stamps == sorted(stamps)
    for f in frames:
        extrinsic = rig.T_base_camera if f.sensor == 'camera' else rig.T_base_lidar
        assert np.allclose(f.T_world_sensor, f.T_world_base @ extrinsic)
    camera_frames = [f for f in frames if f.sensor == 'camera']
    assert camera_frames[0].data.points.shape == (48, 64, 3)
    again = list(rig_sequence(scene, duration_s=1.0, rig=rig, seed=3))
    assert np.array_equal(frames[-1].data.points, again[-1].data.points, equal_nan=True)


# ---- pairs -----------------------------------------------------------------------------------
@pytest.mark.parametrize('scenario,difficulty', [('kinect-lidar', 'easy'),
                                                 ('kinect-sfm', 'easy'),
                                                 ('kinect-kinect', 'easy'),
                                                 ('kinect-sfm', 'hard')])
def test_pair_ground_truth_aligns_the_clouds(scenario, difficulty):
    pair = make_pair(21, scenario=scenario, difficulty=difficulty, camera=SMALL_CAMERA)
    assert pair.source.dtype == np.float32 and pair.target.dtype == np.float32
    assert np.all(np.isfinite(pair.source)) and np.all(np.isfinite(pair.target))
    assert len(pair.source) > 3000 and len(pair.target) > 3000
    T = pair.T_target_source
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    tree = cKDTree(pair.target)
    distance, _ = tree.query(_transform(T, pair.source))
    limit = 0.06 if scenario == 'kinect-lidar' else 0.03
    assert np.median(distance) < limit
    assert np.mean(distance < 2 * limit) > 0.5
    # a 3 deg, 5 cm error is clearly worse
    c, s = math.cos(math.radians(3)), math.sin(math.radians(3))
    wrong = T @ make_transform(np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), (0.05, 0.05, 0.05))
    wrong_distance, _ = tree.query(_transform(wrong, pair.source))
    assert np.median(wrong_distance) > 1.5 * np.median(distance)
    assert pair.meta['scenario'] == scenario and pair.meta['difficulty'] == difficulty


def test_pairs_are_deterministic_per_seed():
    a = make_pair(5, scenario='kinect-sfm', camera=SMALL_CAMERA)
    b = make_pair(5, scenario='kinect-sfm', camera=SMALL_CAMERA)
    c = make_pair(6, scenario='kinect-sfm', camera=SMALL_CAMERA)
    assert np.array_equal(a.source, b.source) and np.array_equal(a.target, b.target)
    assert np.array_equal(a.T_target_source, b.T_target_source)
    assert a.source.shape != c.source.shape or not np.array_equal(a.source, c.source)


def test_hard_pairs_rotate_more_than_easy_ones():
    angles = {}
    for difficulty in ('easy', 'hard'):
        values = []
        for seed in range(4):
            pair = make_pair(seed, scenario='kinect-kinect', difficulty=difficulty,
                             camera=DepthCamera(width=80, height=60))
            R = np.array(pair.meta['T_perturb'])[:3, :3]
            values.append(math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
        angles[difficulty] = values
    assert max(angles['easy']) <= 30.0 + 1e-6
    assert np.mean(angles['hard']) > np.mean(angles['easy'])


def test_make_pair_rejects_bad_options():
    with pytest.raises(ValueError, match='scenario'):
        make_pair(0, scenario='kinect-radar')
    with pytest.raises(ValueError, match='difficulty'):
        make_pair(0, difficulty='medium')


# ---- partial overlap -------------------------------------------------------------------------
@pytest.mark.parametrize('scenario', ['kinect-lidar', 'kinect-sfm', 'kinect-kinect'])
def test_partial_overlap_pairs_fall_in_the_range_and_record_both_sides(scenario):
    pair = make_pair(31, scenario=scenario, difficulty='easy', camera=SMALL_CAMERA,
                     overlap=(0.1, 0.6))
    meta = pair.meta
    assert 0.1 <= meta['overlap'] <= 0.6 and meta['overlap_range'] == [0.1, 0.6]
    assert meta['overlap'] == min(meta['overlap_source'], meta['overlap_target'])
    again = measure_overlap(pair.source, pair.target, pair.T_target_source)
    assert again.source == pytest.approx(meta['overlap_source'])
    assert again.target == pytest.approx(meta['overlap_target'])
    # the ground truth still aligns the part that overlaps
    distance, _ = cKDTree(pair.target).query(_transform(pair.T_target_source, pair.source))
    near = distance[distance < 0.1]
    assert len(near) > 0.1 * len(distance) and np.median(near) < 0.04


def test_partial_lidar_has_a_range_limit_a_sector_and_another_mount():
    pair = make_pair(32, scenario='kinect-lidar', camera=SMALL_CAMERA, overlap=(0.1, 0.6))
    meta = pair.meta
    lidar_points = _transform(np.linalg.inv(np.array(meta['T_perturb'])), pair.target)
    ranges = np.linalg.norm(lidar_points, axis=1)
    assert ranges.max() <= meta['lidar_max_range_m'] + 0.1
    azimuth = np.degrees(np.arctan2(lidar_points[:, 1], lidar_points[:, 0]))
    delta = (azimuth - meta['lidar_sector_center_deg'] + 180.0) % 360.0 - 180.0
    assert np.abs(delta).max() <= meta['lidar_sector_deg'] / 2.0 + 1e-3
    T_world_lidar = np.array(meta['T_world_lidar'])
    assert T_world_lidar[2, 3] == pytest.approx(meta['lidar_height_m'])
    assert meta['lidar']['max_range_m'] == pytest.approx(meta['lidar_max_range_m'])


def test_partial_overlap_pairs_are_deterministic_and_leave_default_pairs_alone():
    a = make_pair(33, scenario='kinect-sfm', camera=SMALL_CAMERA, overlap=(0.1, 0.6))
    b = make_pair(33, scenario='kinect-sfm', camera=SMALL_CAMERA, overlap=(0.1, 0.6))
    default = make_pair(33, scenario='kinect-sfm', camera=SMALL_CAMERA)
    assert np.array_equal(a.source, b.source) and np.array_equal(a.target, b.target)
    assert a.meta['overlap'] == b.meta['overlap']
    assert a.target.shape != default.target.shape or not np.array_equal(a.target, default.target)
    # default pairs record the same overlap keys and their old acceptance measure
    assert default.meta['overlap_range'] is None
    assert default.meta['overlap'] == min(default.meta['overlap_source'],
                                          default.meta['overlap_target'])
    assert default.meta['view_coverage'] >= 0.45  # the easy minimum that accepted it


def test_partial_overlap_out_of_reach_and_bad_ranges():
    with pytest.raises(RuntimeError, match='overlap in'):
        make_pair(34, scenario='kinect-lidar', camera=SMALL_CAMERA, overlap=(0.995, 1.0),
                  max_attempts=2)
    for bad in ((0.6, 0.1), (-0.1, 0.5), (0.2, 1.5), (0.3,)):
        with pytest.raises(ValueError, match='overlap'):
            make_pair(0, overlap=bad)


def test_measure_overlap_of_half_shifted_planes():
    grid = np.stack(np.meshgrid(np.arange(0, 2, 0.02), np.arange(0, 1, 0.02)), -1).reshape(-1, 2)
    source = np.c_[grid, np.zeros(len(grid))]
    target = source[source[:, 0] < 1.0]  # the target is the left half of the source
    result = measure_overlap(source, target, np.eye(4))
    assert result.target == pytest.approx(1.0)
    assert 0.45 < result.source < 0.6 and result.overlap == result.source
    moved = np.eye(4)
    moved[2, 3] = 0.5  # lifted out of reach
    assert measure_overlap(source, target, moved).overlap == 0.0


def test_voxel_downsample_attributes_averages_with_the_same_voxels():
    from vrhcf_core.preprocess import voxel_downsample, voxel_downsample_attributes

    points = np.array([[0.01, 0.01, 0.01], [0.03, 0.02, 0.01], [0.51, 0.0, 0.0]], np.float32)
    colors = np.array([[10, 20, 30], [21, 40, 60], [200, 0, 0]], np.uint8)
    intensity = np.array([1.0, 2.0, 7.0], np.float32)
    centers, mean_colors, mean_intensity = voxel_downsample_attributes(points, 0.1, colors,
                                                                      intensity)
    assert np.array_equal(centers, voxel_downsample(points, 0.1))
    assert mean_colors.dtype == np.uint8 and mean_colors.tolist() == [[16, 30, 45], [200, 0, 0]]
    assert mean_intensity.tolist() == [1.5, 7.0]
    with pytest.raises(ValueError, match='attributes'):
        voxel_downsample_attributes(points, 0.1, colors[:2])


def test_scene_modules_split_world_catalogue_and_layout():
    from vrhcf_core.sim import furniture, layout, scene

    room = layout.make_scene(3)
    assert isinstance(room, scene.Scene) and scene.make_scene is layout.make_scene
    parts, footprint, height = furniture.build_pillar(np.random.default_rng(0), 2.5)
    assert height == 2.5 and len(parts) == 1 and min(footprint) > 0.0
    assert {kind for kind, _, _ in furniture.WALL_KINDS} >= {'cabinet', 'shelf', 'desk'}


def test_simulated_pairs_satisfy_the_pair_protocol():
    from vrhcf_core.eval.pair_protocol import PairLike

    pair = make_pair(21, scenario='kinect-kinect', camera=SMALL_CAMERA)
    assert isinstance(pair, PairLike) and pair.category == 'kinect-kinect/easy'
    source, target = pair.load()
    assert source is pair.source and target is pair.target
