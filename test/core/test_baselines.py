"""Baselines behind the Registrar interface recover a same-source transform."""
from pathlib import Path

import numpy as np
import pytest

from vrhcf_core.eval.baselines import FpfhFgr, FpfhRansac, IcpFromIdentity, make_method
from vrhcf_core.eval.metrics import rotation_error_deg, translation_error_m
from vrhcf_core.transforms import apply_transform, make_transform, random_transform

FIXTURES = Path(__file__).resolve().parents[1] / 'fixtures'


@pytest.fixture(scope='module')
def office():
    with np.load(FIXTURES / 'kinect_frames.npz') as data:
        xyz = data['office1_xyz'].reshape(-1, 3)
    return xyz[np.all(np.isfinite(xyz), axis=1)]


@pytest.mark.parametrize('method', [FpfhRansac, FpfhFgr])
def test_fpfh_baselines_recover_a_rotated_noisy_copy(office, method):
    rng = np.random.default_rng(0)
    T = random_transform(rng, max_angle_deg=90.0, max_translation_m=0.5)
    target = apply_transform(office + rng.normal(0.0, 0.003, office.shape), T)
    result = method(voxel_size_m=0.05).register(office, target)
    R = result.transformation
    assert rotation_error_deg(R[:3, :3], T[:3, :3]) < 3.0
    assert translation_error_m(R[:3, 3], T[:3, 3]) < 0.1
    assert result.converged and {'feature_total', 'pose_total', 'total'} <= set(result.timings)
    assert result.kept_mask.shape == (result.num_correspondences,)


def test_icp_from_identity_only_fixes_small_offsets(office):
    small = make_transform(np.eye(3), np.array([0.03, -0.02, 0.01]))
    result = IcpFromIdentity(voxel_size_m=0.03).register(office, apply_transform(office, small))
    assert translation_error_m(result.transformation[:3, 3], small[:3, 3]) < 0.01


def test_make_method_names():
    assert make_method('fpfh-ransac').name == 'fpfh-ransac'
    assert make_method('vrhcf:handcrafted').config.name == 'handcrafted'
    with pytest.raises(ValueError, match='unknown'):
        make_method('teaser')
    with pytest.raises(ValueError, match='voxel_size_m'):
        FpfhRansac(voxel_size_m=0.0)


def test_vrhcf_spec_overrides_stage_fields():
    from vrhcf_core.eval.baselines import parse_vrhcf_spec

    cfg = parse_vrhcf_spec('vrhcf:fast,keypoints.num_keypoints=1500,descriptor.precision=fp32',
                           seed=4)
    assert cfg.name == 'fast' and cfg.seed == 4
    assert cfg.keypoints.num_keypoints == 1500 and cfg.descriptor.precision == 'fp32'
    assert cfg.patches == parse_vrhcf_spec('vrhcf:fast').patches  # the rest is the preset
    for bad in ('vrhcf:fast,keypoints.nope=3', 'vrhcf:fast,num_keypoints=3',
                'vrhcf:fast,keypoints.num_keypoints', 'vrhcf:fast,descriptor.precision=fp8'):
        with pytest.raises(ValueError, match='method'):
            parse_vrhcf_spec(bad)


def test_vrhcf_spec_values_may_hold_bracketed_tuples():
    from vrhcf_core.eval.baselines import parse_vrhcf_spec

    cfg = parse_vrhcf_spec('vrhcf:fast,patches.scales=(1, 2.5),keypoints.num_keypoints=900')
    assert cfg.patches.scales == (1.0, 2.5) and cfg.keypoints.num_keypoints == 900
    assert parse_vrhcf_spec('vrhcf:fast,patches.scales=[1,3]').patches.scales == (1.0, 3.0)
    with pytest.raises(ValueError, match='patches.scales'):
        parse_vrhcf_spec('vrhcf:fast,patches.scales=(1,1)')
