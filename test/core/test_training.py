"""Training smoke test on tiny data, and the held-out matching metric."""
from pathlib import Path

import numpy as np
import pytest

from vrhcf_core.config import RegistrationConfig
from vrhcf_core.training.loop import TrainOptions, train
from vrhcf_core.training.loss import evaluate_patch_matching, hardest_contrastive_loss
from vrhcf_core.training.mining import MinedPatches, mine_pair
from vrhcf_core.transforms import apply_transform, random_transform

FIXTURES = Path(__file__).resolve().parents[1] / 'fixtures'


def office_frames():
    with np.load(FIXTURES / 'kinect_frames.npz') as data:
        clouds = [data[n].reshape(-1, 3) for n in data.files if n.endswith('_xyz')]
    return [c[np.all(np.isfinite(c), axis=1)] for c in clouds]


@pytest.fixture(scope='module')
def tiny_data():
    """Patch pairs mined from the real Kinect frames against noisy, moved copies of themselves."""
    config = RegistrationConfig.preset('fast')
    rng = np.random.default_rng(0)
    parts = []
    for group, cloud in enumerate(office_frames() * 2):
        T = random_transform(rng, max_angle_deg=180.0, max_translation_m=1.0)
        target = apply_transform(cloud + rng.normal(0.0, 0.004, cloud.shape), T)
        mined = mine_pair(cloud, target, T, config, num_keypoints=96, rng=rng, augment=True,
                          group=group)
        assert mined is not None
        parts.append(mined)
    data = MinedPatches.concatenate(parts)
    is_val = data.group >= 6

    def pick(mask):
        return MinedPatches(data.source[mask], data.target[mask], data.positions[mask],
                            data.group[mask])

    return pick(~is_val), pick(is_val)


def test_mined_patches_are_consistent(tiny_data):
    train_set, val_set = tiny_data
    grid = RegistrationConfig.preset('fast').voxel_grid.grid
    assert train_set.source.shape[1:] == grid and train_set.target.shape == train_set.source.shape
    assert len(train_set) > 300 and len(val_set) > 100
    assert np.all(np.isfinite(train_set.source)) and np.all(np.isfinite(train_set.target))


def test_loss_goes_down_in_a_few_dozen_steps(tiny_data, tmp_path):
    import torch

    torch.set_num_threads(1)
    opts = TrainOptions(preset='fast', epochs=4, batch_size=32, lr=3e-3, seed=0, device='cpu',
                        output=tmp_path / 'w.safetensors', max_steps_per_epoch=10,
                        progress=False)
    summary = train(opts, data=tiny_data)
    losses = [row['loss'] for row in summary['history']]
    assert losses[-1] < 0.9 * losses[0], losses  # measured: 1.47 -> 1.19 in 40 steps
    assert (tmp_path / 'w.safetensors').is_file() and (tmp_path / 'w.csv').is_file()
    assert (tmp_path / 'w.png').is_file()
    from vrhcf_core.registrar import build_network
    from vrhcf_core.weights import load_weights

    meta = load_weights(build_network(RegistrationConfig.preset('fast')),
                        tmp_path / 'w.safetensors')
    assert meta['preset'] == 'fast' and int(meta['epoch']) >= 1


def test_resume_continues_from_the_saved_epoch(tiny_data, tmp_path):
    opts = TrainOptions(preset='fast', epochs=1, batch_size=32, device='cpu',
                        output=tmp_path / 'a.safetensors', max_steps_per_epoch=3, progress=False)
    train(opts, data=tiny_data)
    resumed = TrainOptions(preset='fast', epochs=2, batch_size=32, device='cpu',
                           output=tmp_path / 'b.safetensors', max_steps_per_epoch=3,
                           resume=tmp_path / 'a.safetensors', progress=False)
    summary = train(resumed, data=tiny_data)
    assert [row['epoch'] for row in summary['history']] == [2]


def test_hardest_contrastive_loss_prefers_matching_descriptors():
    import torch

    rng = torch.Generator().manual_seed(0)
    anchor = torch.nn.functional.normalize(torch.randn(16, 8, generator=rng), dim=1)
    good, _, _ = hardest_contrastive_loss(anchor, anchor.clone())
    bad, _, _ = hardest_contrastive_loss(anchor, anchor.roll(1, dims=0))
    assert float(good) < float(bad)


def test_patch_matching_metric_on_constructed_cases():
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]], dtype=np.float32)
    eye = np.eye(4, dtype=np.float32)
    perfect = evaluate_patch_matching(eye, eye, positions, np.zeros(4, int))
    assert perfect == {'FMR': 1.0, 'IR': 1.0, 'top1': 1.0, 'pairs': 1}
    shifted = evaluate_patch_matching(eye, np.roll(eye, 1, axis=0), positions, np.zeros(4, int))
    assert shifted['IR'] == 0.0 and shifted['FMR'] == 0.0


def test_parallel_mining_matches_serial_mining(tmp_path):
    """Each simulated pair draws from its own (seed, room) generator: 2 workers mine exactly
    what 1 worker mines, and the cache returns the same arrays."""
    from vrhcf_core.training.mining import mine_simulated

    config = RegistrationConfig.preset('fast')
    kwargs = dict(scenarios=('kinect-lidar', 'kinect-sfm'), num_keypoints=24, seed=3,
                  augment=True, progress=False)
    serial = mine_simulated(range(1000, 1003), config, workers=1, **kwargs)
    cache = tmp_path / 'mined.npz'
    parallel = mine_simulated(range(1000, 1003), config, workers=2, cache=cache, **kwargs)
    assert cache.is_file() and len(serial) > 0
    for name in ('source', 'target', 'positions', 'group'):
        np.testing.assert_array_equal(getattr(serial, name), getattr(parallel, name))
    assert set(np.unique(serial.group)) <= {0, 1, 2}
    cached = mine_simulated(range(1000, 1003), config, workers=2, cache=cache, **kwargs)
    np.testing.assert_array_equal(cached.source, serial.source)
    other_seed = mine_simulated(range(1000, 1003), config, workers=1, **{**kwargs, 'seed': 4})
    assert not np.array_equal(other_seed.source[:24], serial.source[:24])
