"""The `paper` preset: the authors' sizes, runnable on a CPU with given weights, and trainable.

Everything here runs with a few dozen keypoints (config override): the preset's 5000 keypoints
with the ~2.24 M parameter network take minutes per pair on a CPU, which is what the accelerator
is for, not what these checks are about.
"""
from pathlib import Path

import numpy as np
import pytest

from vrhcf_core.config import ConfigError, KeypointConfig, RegistrationConfig
from vrhcf_core.network import network_for
from vrhcf_core.registrar import Registrar
from vrhcf_core.transforms import apply_transform, make_transform
from vrhcf_core.weights import WeightsError, load_weights, save_weights

FIXTURES = Path(__file__).resolve().parents[1] / 'fixtures'
NUM_KEYPOINTS = 24


def _paper(**keypoints) -> RegistrationConfig:
    options = {'num_keypoints': NUM_KEYPOINTS, 'min_keypoints': 3, **keypoints}
    return RegistrationConfig.preset('paper').with_stage(keypoints=options)


def _box_room(rng: np.random.Generator, n: int = 6000) -> np.ndarray:
    """(n, 3) points on the floor, two walls and a box of a 2 m room corner."""
    parts = [np.c_[rng.uniform(0, 2, n // 4), rng.uniform(0, 2, n // 4), np.zeros(n // 4)],
             np.c_[np.zeros(n // 4), rng.uniform(0, 2, n // 4), rng.uniform(0, 1.5, n // 4)],
             np.c_[rng.uniform(0, 2, n // 4), np.zeros(n // 4), rng.uniform(0, 1.5, n // 4)]]
    box = rng.uniform(0.0, 0.4, (n // 4, 3))
    axis = rng.integers(0, 3, n // 4)
    box[np.arange(n // 4), axis] = 0.4 * rng.integers(0, 2, n // 4)
    parts.append(box + (0.8, 0.8, 0.0))
    return np.concatenate(parts).astype(np.float32)


@pytest.fixture(scope='module')
def random_paper_weights(tmp_path_factory):
    """Randomly initialized paper-size weights written as a `vrhcf train` output would be."""
    import torch

    torch.manual_seed(0)
    model = network_for(RegistrationConfig.preset('paper'))
    path = tmp_path_factory.mktemp('paper') / 'paper_random.safetensors'
    return save_weights(model, path, metadata={'preset': 'paper', 'trained_by': 'test'})


def test_paper_preset_is_the_authors_sizes_with_fps_keypoints():
    paper = RegistrationConfig.preset('paper')
    assert paper.network.descriptor_dim == 64  # SCNN(inchan=1, dim=64)
    assert paper.keypoints.method == 'fps' and paper.keypoints.num_keypoints == 5000
    assert paper.network.pooling == 'lat_lon' and paper.network.input_transform == 'none'
    assert paper.voxel_grid.normalization == 'msn'
    assert paper.source_preprocess.voxel_size_m == pytest.approx(0.025)
    # The authors' random sampling is one field away, and a wrong name is refused.
    assert _paper(method='random').keypoints.method == 'random'
    with pytest.raises(ConfigError, match='keypoints.method'):
        KeypointConfig(method='uniform')


def test_paper_preset_runs_end_to_end_on_cpu_with_given_weights(random_paper_weights):
    rng = np.random.default_rng(3)
    source = _box_room(rng)
    T = make_transform(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
                       np.array([0.3, -0.2, 0.1]))
    target = apply_transform(source + rng.normal(0.0, 0.002, source.shape), T)
    registrar = Registrar(_paper(), device='cpu', weights=random_paper_weights)
    assert registrar.extractor.model.descriptor_dim == 64
    result = registrar.register(source, target)
    assert result.transformation.shape == (4, 4) and np.all(np.isfinite(result.transformation))
    assert len(result.source_keypoints) == len(result.target_keypoints) == NUM_KEYPOINTS
    # SCG keeps as many correspondences as source keypoints, each a valid index pair.
    assert result.num_correspondences == NUM_KEYPOINTS
    assert result.correspondences[:, 1].max() < NUM_KEYPOINTS
    for stage in ('keypoints', 'patches', 'lrf', 'voxelize', 'descriptor', 'matching',
                  'filtering', 'pose'):
        assert result.timings[stage] >= 0.0, stage
    assert result.timings['descriptor'] > 0.0


def test_paper_preset_refuses_weights_of_another_architecture(tmp_path):
    fast_model = network_for(RegistrationConfig.preset('fast'))
    path = save_weights(fast_model, tmp_path / 'fast_like.safetensors')
    with pytest.raises(WeightsError):
        Registrar(_paper(), device='cpu', weights=path)


def test_one_training_step_of_the_paper_network_on_cpu(tmp_path):
    """What `vrhcf train --preset paper --device cuda` runs, one step on the CPU: real grids
    mined at paper size, one optimizer step, a validation pass, a loadable weights file."""
    import torch

    from vrhcf_core.training.loop import TrainOptions, train
    from vrhcf_core.training.mining import MinedPatches, mine_pair

    torch.set_num_threads(1)
    config = RegistrationConfig.preset('paper')
    rng = np.random.default_rng(0)
    source = _box_room(rng, 8000)
    T = make_transform(np.eye(3), np.array([0.2, 0.1, 0.0]))
    target = apply_transform(source + rng.normal(0.0, 0.003, source.shape), T)
    mined = mine_pair(source, target, T, config, num_keypoints=24, rng=rng, augment=True)
    assert mined is not None and mined.source.shape[1:] == config.voxel_grid.grid
    val = MinedPatches(mined.source[:8], mined.target[:8], mined.positions[:8], mined.group[:8])

    torch.manual_seed(0)
    initial = network_for(config).state_dict()
    output = tmp_path / 'paper.safetensors'
    opts = TrainOptions(preset='paper', epochs=1, batch_size=8, device='cpu', output=output,
                        max_steps_per_epoch=1, progress=False, seed=0)
    summary = train(opts, data=(mined, val))
    assert len(summary['history']) == 1 and np.isfinite(summary['history'][0]['loss'])
    model = network_for(config)
    meta = load_weights(model, output)
    assert meta['preset'] == 'paper' and meta['normalization'] == 'msn'
    changed = [name for name, tensor in model.state_dict().items()
               if tensor.is_floating_point() and not torch.equal(tensor, initial[name])]
    assert any(name.startswith('blocks_3d.0.conv') for name in changed)  # the step reached it
