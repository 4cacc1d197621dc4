"""Training smoke test on tiny data, and the held-out matching metric."""
from pathlib import Path

import numpy as np
import pytest

from vrhcf_core.config import RegistrationConfig
from vrhcf_core.training.loop import TrainOptions, train
from vrhcf_core.training.loss import (
    distillation_loss,
    evaluate_patch_matching,
    hardest_contrastive_loss,
)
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
    from vrhcf_core.network import network_for
    from vrhcf_core.weights import load_weights

    meta = load_weights(network_for(RegistrationConfig.preset('fast')),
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


def test_distillation_loss_is_zero_only_for_the_teachers_descriptors():
    import torch

    rng = torch.Generator().manual_seed(0)
    teacher = torch.nn.functional.normalize(torch.randn(16, 8, generator=rng), dim=1)
    assert float(distillation_loss(teacher.clone(), teacher)) == pytest.approx(0.0, abs=1e-6)
    # the same descriptors for other patches: pointwise far, similarities the same
    shuffled = distillation_loss(teacher.roll(1, dims=0), teacher)
    # a rotation of the descriptor space keeps every similarity: only the pointwise term is left
    Q, _ = torch.linalg.qr(torch.randn(8, 8, generator=rng))
    rotated = teacher @ Q
    assert float(shuffled) > 0.5 and float(distillation_loss(rotated, teacher)) > 0.5
    relational = (rotated @ rotated.T - teacher @ teacher.T).pow(2).mean()
    assert float(relational) == pytest.approx(0.0, abs=1e-5)


def test_distillation_pulls_the_student_towards_the_teacher(tiny_data, tmp_path):
    """`lite` trained with and without the fast teacher: with it, its descriptors of the
    validation patches end closer to the teacher's, and the weights record their teacher."""
    import torch

    from vrhcf_core.network import network_for
    from vrhcf_core.training.loss import describe_grids
    from vrhcf_core.weights import load_weights, shipped_weights_path

    torch.set_num_threads(1)
    teacher = network_for(RegistrationConfig.preset('fast'))
    load_weights(teacher, shipped_weights_path('fast'))
    val = tiny_data[1].source
    taught = describe_grids(teacher.eval(), val, device='cpu')
    gaps = {}
    for name, distill in (('plain', None), ('distilled', shipped_weights_path('fast'))):
        out = tmp_path / f'{name}.safetensors'
        train(TrainOptions(preset='lite', epochs=2, batch_size=32, lr=3e-3, seed=0,
                           device='cpu', output=out, max_steps_per_epoch=12, progress=False,
                           distill_from=distill, distill_weight=4.0), data=tiny_data)
        student = network_for(RegistrationConfig.preset('lite'))
        meta = load_weights(student, out)
        gaps[name] = float(np.mean(np.sum((describe_grids(student.eval(), val, device='cpu')
                                          - taught) ** 2, axis=1)))
        assert meta['distilled_from'] == ('fast.safetensors' if distill else '')
    assert gaps['distilled'] < 0.5 * gaps['plain'], gaps


def test_distillation_refuses_a_teacher_on_other_grids(tiny_data, tmp_path):
    from vrhcf_core.weights import shipped_weights_path

    opts = TrainOptions(preset='lite', epochs=1, batch_size=32, device='cpu',
                        output=tmp_path / 'w.safetensors', max_steps_per_epoch=1,
                        progress=False, distill_from=shipped_weights_path('fast'),
                        teacher_preset='paper')
    with pytest.raises(ValueError, match='other grids'):
        train(opts, data=tiny_data)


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


def test_partial_overlap_share_spreads_over_scenarios_and_difficulties():
    from vrhcf_core.training.mining import _scenario_of, partial_overlap_of

    scenarios = ('kinect-lidar', 'kinect-sfm')
    chosen = [i for i in range(40) if partial_overlap_of(i, len(scenarios), 0.5)]
    assert len(chosen) == 20
    kinds = {_scenario_of(i, scenarios) for i in chosen}
    assert len(kinds) == 4  # both scenarios, easy and hard
    assert not any(partial_overlap_of(i, 2, 0.0) for i in range(40))
    assert all(partial_overlap_of(i, 2, 1.0) for i in range(40))


def test_mine_scans_mines_training_scans_and_refuses_held_out_ones(tmp_path):
    from synthetic_scans import synthetic_room

    from vrhcf_core.eval.scans import HELDOUT_SCANS
    from vrhcf_core.training.mining import mine_scans

    room = synthetic_room(np.random.default_rng(1)).astype(np.float32)
    np.save(tmp_path / 'my_scan.npy', room)
    config = RegistrationConfig.preset('fast')
    kwargs = dict(variants=('density', 'lidar'), pairs_per_scan=1, overlap=(0.2, 0.7),
                  num_keypoints=16, seed=0, augment=True, group_offset=100, progress=False)
    mined = mine_scans([tmp_path / 'my_scan.npy'], config, **kwargs)
    assert set(np.unique(mined.group)) == {100, 101} and len(mined) > 16
    again = mine_scans([tmp_path / 'my_scan.npy'], config, **kwargs)
    np.testing.assert_array_equal(mined.source, again.source)
    held = tmp_path / f'{sorted(HELDOUT_SCANS)[0]}.npy'
    np.save(held, room)
    with pytest.raises(ValueError, match='held out'):
        mine_scans([held], config, **kwargs)
    from vrhcf_core.eval.scans import VALIDATION_FIRST_INDEX

    with pytest.raises(ValueError, match='validation split'):  # those pairs choose knobs
        mine_scans([tmp_path / 'my_scan.npy'], config,
                   **{**kwargs, 'first_index': VALIDATION_FIRST_INDEX})


def test_train_cli_mixes_real_scans_and_adapts_with_resume(tmp_path, capsys):
    """Smoke: 2 simulated partial-overlap rooms + 1 synthetic 'real' scan (the held-out one
    beside it is never read); then --resume of the finished weights adapts them."""
    import json

    from synthetic_scans import synthetic_room

    from vrhcf_core.cli import main
    from vrhcf_core.eval.scans import HELDOUT_SCANS
    from vrhcf_core.network import network_for
    from vrhcf_core.weights import load_weights

    scans = tmp_path / 'scans'
    scans.mkdir()
    room = synthetic_room(np.random.default_rng(2)).astype(np.float32)
    np.save(scans / 'my_scan.npy', room)
    held = sorted(HELDOUT_SCANS)[0]
    np.save(scans / f'{held}.npy', room[::2])
    common = ['train', '--preset', 'fast', '--epochs', '1', '--batch-size', '16',
              '--train-pairs', '2', '--val-pairs', '1', '--keypoints', '24',
              '--max-steps-per-epoch', '2', '--device', 'cpu', '--data', str(tmp_path / 'cache'),
              '--sim-partial-share', '1.0', '--real', str(scans), '--real-variants',
              'density,sfm', '--real-pairs-per-scan', '1']
    assert main([*common, '--output', str(tmp_path / 'w.safetensors')]) == 0
    network = network_for(RegistrationConfig.preset('fast'))
    meta = load_weights(network, tmp_path / 'w.safetensors')
    assert meta['real_scans'] == 'my_scan'  # the held-out scan is not in the training data
    assert meta['real_variants'] == 'density,sfm' and meta['sim_partial_share'] == '1.0'
    assert int(meta['real_patches']) > 0 and int(meta['sim_patches']) > 0
    cached = sorted(p.name for p in (tmp_path / 'cache').iterdir())
    assert any(n.startswith('real_train_') for n in cached)
    assert any(n.startswith('train_') and '_p' in n for n in cached)
    capsys.readouterr()
    # adaptation: the finished 1-epoch weights, 1 more epoch on the same mix
    assert main([*common, '--resume', str(tmp_path / 'w.safetensors'), '--output',
                 str(tmp_path / 'adapted.safetensors')]) == 0
    summary = json.loads((tmp_path / 'adapted.json').read_text())
    assert [row['epoch'] for row in summary['history']] == [1]
    adapted = load_weights(network, tmp_path / 'adapted.safetensors')
    assert adapted['resumed_from'] == 'w.safetensors'
