"""The shipped `fast` 3DCCN weights: they load, are the default, and match held-out patches.

Thresholds come from measurements on the held-out simulated kinect-lidar pairs below (scene
seeds 990000+, disjoint from the training seeds 1000-1799 and validation seeds 900000+):
trained IR 0.266, FMR 1.00; handcrafted IR 0.227, FMR 0.83; random init IR 0.038, FMR 0.33.
(On six kinect-sfm rooms of the same seeds: trained 0.154 / 1.00, handcrafted 0.137 / 0.83.)
Mining and both descriptors are deterministic, so the margins below only absorb floating-point
differences between machines (see vrhcf_core/weights/MODEL_CARD.md for the registration
figures).
"""
import numpy as np
import pytest

from vrhcf_core.config import RegistrationConfig
from vrhcf_core.registrar import Registrar, build_network, default_preset
from vrhcf_core.training.loss import describe_grids, evaluate_patch_matching
from vrhcf_core.training.mining import mine_patches, simulated_pairs
from vrhcf_core.weights import has_shipped_weights, load_weights, shipped_weights_path

HELD_OUT_SEEDS = range(990_000, 990_006)


@pytest.fixture(scope='module')
def held_out():
    config = RegistrationConfig.preset('fast')
    return mine_patches(simulated_pairs(HELD_OUT_SEEDS, scenarios=('kinect-lidar',)), config,
                        num_keypoints=256, seed=5, augment=False, progress=False)


def _score(model, patches):
    return evaluate_patch_matching(describe_grids(model, patches.source, device='cpu'),
                                   describe_grids(model, patches.target, device='cpu'),
                                   patches.positions, patches.group)


def test_fast_weights_are_shipped_and_the_default():
    assert has_shipped_weights('fast')
    assert default_preset() == 'fast'
    registrar = Registrar(device='cpu')
    assert registrar.config.name == 'fast' and registrar.extractor.kind == 'network'
    meta = load_weights(build_network(RegistrationConfig.preset('fast')),
                        shipped_weights_path('fast'))
    assert meta['trained_by'] == 'vrhcf train' and meta['preset'] == 'fast'


def test_trained_descriptor_matches_held_out_patches(held_out):
    import torch

    torch.set_num_threads(1)
    config = RegistrationConfig.preset('fast')
    trained = build_network(config)
    load_weights(trained, shipped_weights_path('fast'))
    torch.manual_seed(0)
    random_init = build_network(config)
    scores = {name: _score(model, held_out) for name, model in
              (('trained', trained.eval()), ('random', random_init.eval()),
               ('handcrafted', None))}
    assert scores['trained']['pairs'] >= 5
    assert scores['trained']['IR'] >= 0.24, scores
    assert scores['trained']['FMR'] >= 0.95, scores
    assert scores['random']['IR'] < 0.08, scores
    assert scores['trained']['IR'] > 5 * scores['random']['IR'], scores
    # the trained descriptor clearly beats the handcrafted grid (measured 1.17x, FMR 1.00 vs 0.83)
    assert scores['trained']['IR'] >= 1.1 * scores['handcrafted']['IR'], scores
    assert scores['trained']['FMR'] > scores['handcrafted']['FMR'], scores
    assert np.isfinite(list(scores['trained'].values())).all()


def test_sphere_ablation_weights_are_shipped_and_benched():
    """The bench's MSN-vs-sphere ablation uses a network retrained on sphere-normalized grids
    (same data and schedule as the shipped MSN network), not the MSN network fed sphere grids."""
    from dataclasses import replace

    from vrhcf_core.eval.bench import SPHERE_ABLATION_WEIGHTS, bench_methods

    assert has_shipped_weights(SPHERE_ABLATION_WEIGHTS)
    config = RegistrationConfig.preset('fast').with_stage(voxel_grid={'normalization': 'sphere'})
    meta = load_weights(build_network(config), shipped_weights_path(SPHERE_ABLATION_WEIGHTS))
    assert meta['normalization'] == 'sphere' and meta['trained_by'] == 'vrhcf train'
    shipped = load_weights(build_network(config), shipped_weights_path('fast'))
    assert shipped['normalization'] == 'msn'
    methods = dict(bench_methods(quick=True))
    ablation = methods['ablation fast sphere-norm (retrained)']
    assert ablation.voxel_grid.normalization == 'sphere'
    registrar = Registrar(ablation, device='cpu')  # loads the ablation weights, not fast's
    assert registrar.config.weights_preset == SPHERE_ABLATION_WEIGHTS
    assert replace(ablation, weights_preset=None).voxel_grid == config.voxel_grid
