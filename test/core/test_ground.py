"""Ground-plane refinement (vrhcf_core.ground): level the grounds, then the structure on them."""
import numpy as np
import pytest
from rig_scenes import T_ROOF_SIDE, T_SIDE_ROOF, errors, make_T, rig, rotation, street

from vrhcf_core.ground import fit_plane, refine_with_ground_plane
from vrhcf_core.transforms import apply_transform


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
