"""Ground-plane refinement (vrhcf_core.ground): level the grounds, then the structure on them."""
import numpy as np
import pytest

from vrhcf_core.ground import fit_plane, refine_with_ground_plane
from vrhcf_core.transforms import apply_transform, inverse_transform


def rotation(axis, angle_deg):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    a = np.radians(angle_deg)
    return np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * K @ K


def make_T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def street(rng, count, *, noise_m=0.01):
    """(count, 3) a street in the roof sensor's frame (z up, the ground 1.8 m below it): road,
    two facades, a cross wall and poles, sampled at random with Gaussian noise."""
    share = rng.choice(4, count, p=[0.55, 0.25, 0.1, 0.1])
    points = np.empty((count, 3))
    n = (share == 0).sum()
    points[share == 0] = np.column_stack([rng.uniform(-20, 20, n), rng.uniform(-8, 8, n),
                                          np.full(n, -1.8)])
    n = (share == 1).sum()
    points[share == 1] = np.column_stack([rng.uniform(-20, 20, n),
                                          rng.choice([-8.0, 8.0], n), rng.uniform(-1.8, 6, n)])
    n = (share == 2).sum()
    points[share == 2] = np.column_stack([np.full(n, 15.0), rng.uniform(-8, 8, n),
                                          rng.uniform(-1.8, 4, n)])
    n = (share == 3).sum()
    centres = np.array([[-10.0, 5.0], [3.0, -6.0], [9.0, 4.0], [-4.0, -5.0]])
    pick = centres[rng.integers(4, size=n)]
    angle = rng.uniform(0, 2 * np.pi, n)
    points[share == 3] = np.column_stack([pick[:, 0] + 0.15 * np.cos(angle),
                                          pick[:, 1] + 0.15 * np.sin(angle),
                                          rng.uniform(-1.8, 3, n)])
    return points + rng.normal(0.0, noise_m, points.shape)


# the side sensor: 0.8 m beside and 0.5 m below the roof one, tilted 45 deg sideways
T_ROOF_SIDE = make_T(rotation([1, 0, 0], 45.0), [0.5, 0.8, -0.5])
T_SIDE_ROOF = inverse_transform(T_ROOF_SIDE)


def rig(rng):
    source = street(rng, 30_000)  # the roof scan, its own frame
    target = apply_transform(street(rng, 8_000), T_SIDE_ROOF)  # another sampling, side frame
    return source, target


def errors(T, T_true):
    delta = inverse_transform(T_true) @ T
    angle = np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
    return angle, np.linalg.norm(T[:3, 3] - T_true[:3, 3])


def test_refinement_recovers_tilt_height_yaw_and_shift(rng):
    source, target = rig(rng)
    # off by 1.5 deg of tilt, 0.8 deg of yaw and 12 cm: what a registration leaves
    error = make_T(rotation([1, 1, 0], 1.5) @ rotation([0, 0, 1], 0.8), [0.07, -0.06, 0.08])
    T_init = T_SIDE_ROOF @ error
    before = errors(T_init, T_SIDE_ROOF)
    T, info = refine_with_ground_plane(source, target, T_init, distance_threshold_m=0.05,
                                       max_correspondence_distance=0.3)
    angle, shift = errors(T, T_SIDE_ROOF)
    assert info.applied and info.reason == '' and info.constrained == (True, True, True)
    assert before[0] > 1.5 and before[1] > 0.1
    assert angle < 0.05 and shift < 0.01, (angle, shift, info)
    assert info.tilt_correction_deg == pytest.approx(1.5, abs=0.2)
    assert info.source_ground_points > 1000 and info.target_ground_points > 1000


def test_ground_alone_fixes_tilt_and_height_but_not_yaw(rng):
    source, target = rig(rng)
    keep_s = source[:, 2] < -1.7  # only the road: nothing constrains yaw or the shift
    keep_t = apply_transform(target, T_ROOF_SIDE)[:, 2] < -1.7
    T_init = T_SIDE_ROOF @ make_T(rotation([1, 0, 0], 1.0), [0.0, 0.0, 0.05])
    T, info = refine_with_ground_plane(source[keep_s], target[keep_t], T_init,
                                       distance_threshold_m=0.05,
                                       max_correspondence_distance=0.3)
    assert info.applied and 'tilt and height only' in info.reason
    angle, _ = errors(T, T_SIDE_ROOF)
    assert angle < 0.05
    # the road's points land on the road (the height is right); along it nothing is known
    road = np.array([[x, y, -1.8] for x in (-15.0, 0.0, 15.0) for y in (-6.0, 6.0)])
    heights = apply_transform(apply_transform(road, T), T_ROOF_SIDE)[:, 2]
    assert np.all(np.abs(heights + 1.8) < 0.005), heights
    assert info.yaw_correction_deg == 0.0


def test_grounds_too_far_apart_leave_the_pose_unchanged(rng):
    source, target = rig(rng)
    T_init = T_SIDE_ROOF @ make_T(rotation([1, 0, 0], 8.0), [0.0, 0.0, 0.0])
    T, info = refine_with_ground_plane(source, target, T_init, distance_threshold_m=0.05,
                                       max_correspondence_distance=0.3, max_tilt_deg=5.0)
    assert not info.applied and np.array_equal(T, T_init)
    assert 'disagree' in info.reason or 'no ground plane' in info.reason


def test_no_plane_leaves_the_pose_unchanged(rng):
    blob = rng.normal(0.0, 1.0, (2000, 3))
    T, info = refine_with_ground_plane(blob, blob, np.eye(4), distance_threshold_m=0.01,
                                       max_correspondence_distance=0.1)
    assert not info.applied and np.array_equal(T, np.eye(4))
    assert info.reason
    assert info.as_dict()['applied'] is False


def test_fit_plane_finds_the_largest_plane(rng):
    source = street(rng, 20_000)
    plane = fit_plane(source, distance_threshold_m=0.05, rng=rng)
    assert abs(abs(plane.normal[2]) - 1.0) < 1e-3
    assert abs(plane.distance(np.array([[0.0, 0.0, -1.8]]))[0]) < 0.005
    assert plane.num_inliers > 0.5 * len(source) and plane.rms_m < 0.015
    assert fit_plane(source[:10], distance_threshold_m=0.05) is None


@pytest.mark.parametrize('kwargs, message', [
    ({'distance_threshold_m': 0.0}, 'distance_threshold_m'),
    ({'max_correspondence_distance': -1.0}, 'max_correspondence_distance'),
    ({'max_iterations': 0}, 'max_iterations'),
    ({'T_init': np.eye(3)}, 'T_init'),
    ({'source': np.zeros((10, 2))}, 'source'),
    ({'target': np.full((10, 3), np.nan)}, 'target')])
def test_bad_input_raises_naming_the_argument(rng, kwargs, message):
    arguments = {'source': rng.normal(size=(100, 3)), 'target': rng.normal(size=(100, 3)),
                 'T_init': np.eye(4), 'distance_threshold_m': 0.05,
                 'max_correspondence_distance': 0.3, **kwargs}
    with pytest.raises(ValueError, match=message):
        refine_with_ground_plane(**arguments)
