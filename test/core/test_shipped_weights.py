"""The shipped 3DCCN weights: they load, are the default, and match held-out patches.

Held-out simulated kinect-lidar pairs (scene seeds 990000+, disjoint from the training seeds
1000-1799 and validation seeds 900000+), patch-matching IR / FMR over 6 pairs, measured with the
MSN counted from the centre (commit "MSN counted from the centre"):
    random init             0.026 / 0.17 (msn grids)   0.025 / 0.00 (sphere grids)
    handcrafted grid        0.136 / 0.67 (msn)         0.216 / 0.83 (sphere)
    fast_sphere on sphere   0.266 / 1.00 (its own normalization: a working network)
    fast on msn             0.178 / 0.67 (weights trained on the earlier outside-in MSN
                                          reading: a mismatched, degraded but working network)
The thresholds sit between the two classes with a margin on both sides, so they hold across
retrains instead of tracking one draw: IR >= 0.12 (random fails by 4.6x, the working networks
pass by 1.5-2.2x), FMR >= 0.5 (random 0.17 / 0.00, working 0.67-1.00: at least one pair of 6
either way), IR > 4x the random network's (measured 6.8-10x) and at least the handcrafted grid's
on the same grids (measured 1.2-1.3x; a random network is 5x below it). See
vrhcf_core/weights/MODEL_CARD.md for the registration figures.
"""
import numpy as np
import pytest

from vrhcf_core.config import RegistrationConfig
from vrhcf_core.network import network_for
from vrhcf_core.registrar import Registrar, default_preset
from vrhcf_core.training.loss import describe_grids, evaluate_patch_matching
from vrhcf_core.training.mining import mine_patches, simulated_pairs
from vrhcf_core.weights import has_shipped_weights, load_weights, shipped_weights_path

HELD_OUT_SEEDS = range(990_000, 990_006)


def _held_out(config):
    return mine_patches(simulated_pairs(HELD_OUT_SEEDS, scenarios=('kinect-lidar',)), config,
                        num_keypoints=256, seed=5, augment=False, progress=False)


def _score(model, patches):
    return evaluate_patch_matching(describe_grids(model, patches.source, device='cpu'),
                                   describe_grids(model, patches.target, device='cpu'),
                                   patches.positions, patches.group)


def test_fast_weights_are_shipped_and_the_default_follows_the_measured_precision(monkeypatch):
    """The default is fast where its network's bf16 twin is taken, lite where float32 is (the
    choice forced here as VRHCF_KERNELS does; unforced, it is this CPU's measurement)."""
    from vrhcf_core import kernels

    assert has_shipped_weights('fast') and has_shipped_weights('lite')
    try:
        for forced, expected in (('bf16', 'fast'), ('fp32', 'lite')):
            kernels.reset()
            monkeypatch.setenv('VRHCF_KERNELS', f'network={forced}')
            assert default_preset('cpu') == expected, forced
        # a forced bf16 network is not built here: a CPU without bf16 units would emulate it
        assert Registrar(device='cpu').config.name == 'lite'
    finally:
        kernels.reset()
        monkeypatch.delenv('VRHCF_KERNELS')
    registrar = Registrar(device='cpu')
    assert registrar.config.name == default_preset('cpu') in ('fast', 'lite')
    assert registrar.extractor.kind == 'network'
    meta = load_weights(network_for(RegistrationConfig.preset('fast')),
                        shipped_weights_path('fast'))
    assert meta['trained_by'] == 'vrhcf train' and meta['preset'] == 'fast'


MIN_IR = 0.12
MIN_FMR = 0.5
MIN_GAIN_OVER_RANDOM = 4.0


@pytest.mark.parametrize('weights, normalization', [('fast', 'msn'), ('fast_sphere', 'sphere')])
def test_trained_descriptor_matches_held_out_patches(weights, normalization):
    import torch

    torch.set_num_threads(1)
    config = RegistrationConfig.preset('fast').with_stage(
        voxel_grid={'normalization': normalization})
    held_out = _held_out(config)
    trained = network_for(config)
    load_weights(trained, shipped_weights_path(weights))
    torch.manual_seed(0)
    random_init = network_for(config)
    scores = {name: _score(model, held_out) for name, model in
              (('trained', trained.eval()), ('random', random_init.eval()),
               ('handcrafted', None))}
    assert scores['trained']['pairs'] >= 5
    assert scores['trained']['IR'] >= MIN_IR, scores
    assert scores['trained']['FMR'] >= MIN_FMR, scores
    assert scores['random']['IR'] < MIN_IR and scores['random']['FMR'] < MIN_FMR, scores
    assert scores['trained']['IR'] > MIN_GAIN_OVER_RANDOM * scores['random']['IR'], scores
    assert scores['trained']['IR'] >= scores['handcrafted']['IR'], scores
    assert np.isfinite(list(scores['trained'].values())).all()


def test_sphere_ablation_weights_are_shipped_and_benched():
    """The bench's MSN-vs-sphere ablation uses a network retrained on sphere-normalized grids
    (same data and schedule as the shipped MSN network), not the MSN network fed sphere grids."""
    from dataclasses import replace

    from vrhcf_core.eval.bench import SPHERE_ABLATION_WEIGHTS, bench_methods

    assert has_shipped_weights(SPHERE_ABLATION_WEIGHTS)
    config = RegistrationConfig.preset('fast').with_stage(voxel_grid={'normalization': 'sphere'})
    meta = load_weights(network_for(config), shipped_weights_path(SPHERE_ABLATION_WEIGHTS))
    assert meta['normalization'] == 'sphere' and meta['trained_by'] == 'vrhcf train'
    shipped = load_weights(network_for(config), shipped_weights_path('fast'))
    assert shipped['normalization'] == 'msn'
    methods = dict(bench_methods(quick=True))
    ablation = methods['ablation fast sphere-norm (retrained)']
    assert ablation.voxel_grid.normalization == 'sphere'
    registrar = Registrar(ablation, device='cpu')  # loads the ablation weights, not fast's
    assert registrar.config.weights_preset == SPHERE_ABLATION_WEIGHTS
    assert replace(ablation, weights_preset=None).voxel_grid == config.voxel_grid
