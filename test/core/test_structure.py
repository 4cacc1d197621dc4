"""Structure refinement (vrhcf_core.structure): point-to-plane ICP on the wider cloud's planes."""
import numpy as np
import pytest
from rig_scenes import T_SIDE_ROOF, errors, make_T, rotation, street

from vrhcf_core import Registrar, RegistrationConfig
from vrhcf_core.config import ConfigError
from vrhcf_core.registrar import synthetic_room_pair
import vrhcf_core.structure as structure
from vrhcf_core.structure import refine_on_structure
from vrhcf_core.transforms import apply_transform, inverse_transform

# what a registration leaves: 0.8 deg and 10 cm off
OFF = make_T(rotation([1, 2, 0], 0.5) @ rotation([0, 0, 1], 0.6), [0.06, -0.05, 0.06])


def sparse_side(rng, count=4000):
    """The side sensor's view: few returns, each on the street's surfaces, its own frame."""
    return apply_transform(street(rng, count, noise_m=0.015), T_SIDE_ROOF)


def test_sparse_returns_slide_onto_the_dense_clouds_planes(rng):
    source, target = street(rng, 30_000), sparse_side(rng)
    T_init = T_SIDE_ROOF @ OFF
    assert errors(T_init, T_SIDE_ROOF)[1] > 0.09
    T, info = refine_on_structure(source, target, T_init, max_correspondence_distance=0.3)
    angle, shift = errors(T, T_SIDE_ROOF)
    assert info.applied and info.model == 'source' and info.ground is None
    assert angle < 0.05 and shift < 0.01, (angle, shift)
    assert info.fitness_after >= info.fitness_before


def test_the_denser_cloud_gives_the_planes_either_way(rng):
    # the roof cloud as target this time: T maps the side sensor's returns into the roof frame
    source, target = sparse_side(rng), street(rng, 30_000)
    T_true = inverse_transform(T_SIDE_ROOF)
    T, info = refine_on_structure(source, target, T_true @ OFF, max_correspondence_distance=0.3)
    assert info.applied and info.model == 'target'
    angle, shift = errors(T, T_true)
    assert angle < 0.05 and shift < 0.01


def test_ground_plane_takes_the_place_of_the_six_degree_icp(rng):
    source, target = street(rng, 30_000), sparse_side(rng, 8000)
    T, info = refine_on_structure(source, target, T_SIDE_ROOF @ OFF,
                                  max_correspondence_distance=0.3, ground_plane=True,
                                  ground_distance_m=0.05)
    assert info.applied and info.ground is not None and info.ground.applied
    angle, shift = errors(T, T_SIDE_ROOF)
    assert angle < 0.1 and shift < 0.02


def test_a_refinement_that_loses_the_overlap_is_not_taken(rng, monkeypatch):
    source, target = street(rng, 20_000), sparse_side(rng)
    T_init = T_SIDE_ROOF @ OFF
    far = make_T(rotation([0, 0, 1], 20.0), [3.0, 0.0, 0.0])
    monkeypatch.setattr(structure, 'refine_icp', lambda *args, **kwargs: (far, 0.0, 0.0))
    T, info = refine_on_structure(source, target, T_init, max_correspondence_distance=0.3)
    assert not info.applied and 'fitness fell' in info.reason and np.array_equal(T, T_init)


def test_too_few_points_leave_the_pose_unchanged(rng):
    T, info = refine_on_structure(street(rng, 10), street(rng, 1000), np.eye(4),
                                  max_correspondence_distance=0.3)
    assert not info.applied and 'too few points' in info.reason and np.array_equal(T, np.eye(4))


@pytest.mark.parametrize('kwargs, message', [
    ({'max_correspondence_distance': 0.0}, 'max_correspondence_distance'),
    ({'max_iterations': 0}, 'max_iterations'), ({'T_init': np.ones((4, 4)) * np.nan}, 'T_init'),
    ({'source': np.zeros((5, 4))}, 'source'), ({'target': np.zeros(3)}, 'target')])
def test_bad_input_raises_naming_the_argument(rng, kwargs, message):
    arguments = {'source': street(rng, 100), 'target': street(rng, 100), 'T_init': np.eye(4),
                 'max_correspondence_distance': 0.3, **kwargs}
    with pytest.raises(ValueError, match=message):
        refine_on_structure(**arguments)


def test_config_checks_the_structure_fields():
    with pytest.raises(ConfigError, match='structure_voxel_m'):
        RegistrationConfig.preset('fast').with_stage(pose={'structure_voxel_m': -1.0})
    with pytest.raises(ConfigError, match='ground_plane'):
        RegistrationConfig.preset('fast').with_stage(pose={'ground_plane': True})
    outdoor = RegistrationConfig.preset('outdoor').pose
    assert outdoor.structure_refine and not outdoor.ground_plane  # street pairs: on
    assert not RegistrationConfig.preset('fast').pose.structure_refine
    assert outdoor.ground_plane_distance_m == pytest.approx(5.0 * 0.04)


def test_registrar_runs_the_stage_on_its_own_finer_clouds():
    source, target, T_true = synthetic_room_pair(seed=1)
    base = RegistrationConfig.preset('fast')
    on = base.with_stage(pose={'structure_refine': True, 'structure_voxel_m': 0.01})
    registrar = Registrar(on, device='cpu')
    features = registrar.describe(source, side='source')
    assert features.structure is not None and len(features.structure) > len(features.points)
    assert Registrar(base, device='cpu').describe(source, side='source').structure is None
    plain = Registrar(base, device='cpu').register(source, target)
    refined = registrar.register(source, target)
    assert plain.converged and refined.converged
    assert not np.allclose(refined.transformation, plain.transformation)
    # the verdict judges the pose before the polish: the same evidence as without the stage
    assert refined.evidence == plain.evidence and refined.confidence == plain.confidence
    assert np.array_equal(refined.inlier_mask, plain.inlier_mask)
    assert refined.num_inliers == plain.num_inliers == int(refined.inlier_mask.sum())
    assert errors(refined.transformation, T_true)[1] <= errors(plain.transformation, T_true)[1]
    assert errors(refined.transformation, T_true)[1] < 0.01


def test_a_large_moving_cloud_takes_part_with_a_random_subset(rng, monkeypatch):
    source, target = street(rng, 30_000), sparse_side(rng, 12_000)
    T_init = T_SIDE_ROOF @ OFF
    sizes = []
    icp = structure.refine_icp

    def counting(moving, *args, **kwargs):
        sizes.append(len(moving))
        return icp(moving, *args, **kwargs)

    monkeypatch.setattr(structure, 'refine_icp', counting)
    results = [refine_on_structure(source, target, T_init, max_correspondence_distance=0.3,
                                   rng=np.random.default_rng(seed), max_moving_points=cap)
               for seed, cap in ((1, 3000), (1, 3000), (2, None))]
    assert sizes == [3000, 3000, 3000, 3000, 12_000, 12_000]  # two ICP stages per call
    assert np.array_equal(results[0][0], results[1][0])  # the same draw, the same pose
    for T, info in results:
        angle, shift = errors(T, T_SIDE_ROOF)
        assert info.applied and angle < 0.05 and shift < 0.01, (angle, shift)
    assert structure.MAX_MOVING_POINTS >= 12_000  # a sparse side sensor's sweep stays whole
