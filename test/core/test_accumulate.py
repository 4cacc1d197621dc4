"""Sweep accumulation (vrhcf_core.accumulate): voxel means, noise averaging, bounded memory."""
import numpy as np
import pytest

from vrhcf_core.accumulate import SweepAccumulator, accumulate_sweeps

VOXEL_M = 0.2


def scene(rng, count=400):
    """Points at voxel centres, so noise of a few cm never moves a return to another voxel."""
    cells = rng.choice(40 ** 3, count, replace=False)
    index = np.stack(np.unravel_index(cells, (40, 40, 40)), axis=1) - 20
    return (index + 0.5) * VOXEL_M  # (count, 3)


def test_voxel_means_average_the_noise_of_sweeps(rng):
    truth = scene(rng)
    noise_m = 0.02
    sweeps = [truth + rng.normal(0.0, noise_m, truth.shape) for _ in range(9)]
    single = accumulate_sweeps(sweeps[:1], voxel_size_m=VOXEL_M)
    nine = accumulate_sweeps(sweeps, voxel_size_m=VOXEL_M)
    assert single.shape == nine.shape == truth.shape and nine.dtype == np.float32

    def error(cloud):  # order-free: each accumulated point against its true voxel centre
        centre = (np.floor(cloud / VOXEL_M) + 0.5) * VOXEL_M
        return float(np.sqrt(np.mean((cloud - centre) ** 2)))
    assert error(single) == pytest.approx(noise_m, rel=0.15)
    assert error(nine) == pytest.approx(noise_m / 3.0, rel=0.2)  # sqrt(9) sweeps


def test_new_surfaces_add_voxels_and_counts_add_up(rng):
    first, second = scene(rng, 100), scene(rng, 100) + 100.0  # disjoint
    accumulator = SweepAccumulator(voxel_size_m=VOXEL_M)
    accumulator.add(first)
    accumulator.add(np.concatenate([first, second]))
    assert accumulator.num_sweeps == 2 and accumulator.num_voxels == 200
    assert accumulator.num_points == 300 and accumulator.counts().sum() == 300
    assert sorted(set(accumulator.counts().tolist())) == [1, 2]
    cloud = accumulator.cloud()
    assert np.allclose(np.sort(cloud, axis=0),
                       np.sort(np.concatenate([first, second]), axis=0), atol=1e-5)


def test_memory_is_bounded_by_max_voxels(rng):
    accumulator = SweepAccumulator(voxel_size_m=VOXEL_M, max_voxels=150)
    accumulator.add(scene(rng, 100))
    accumulator.add(scene(rng, 100) + 100.0)
    assert accumulator.num_voxels == 150 and len(accumulator.cloud()) == 150
    assert accumulator.num_dropped == 50 and accumulator.num_points == 150


def test_non_finite_points_are_dropped_and_extra_columns_ignored(rng):
    points = np.concatenate([scene(rng, 10), np.full((3, 3), np.nan), [[np.inf, 0.0, 0.0]]])
    with_intensity = np.concatenate([points, np.ones((len(points), 1))], axis=1)
    accumulator = SweepAccumulator(voxel_size_m=VOXEL_M)
    accumulator.add(with_intensity)
    assert accumulator.num_voxels == 10 and accumulator.num_dropped == 4


@pytest.mark.parametrize('kwargs, message', [
    ({'voxel_size_m': 0.0}, 'voxel_size_m'), ({'voxel_size_m': float('nan')}, 'voxel_size_m'),
    ({'voxel_size_m': 0.1, 'max_voxels': 0}, 'max_voxels')])
def test_bad_settings_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SweepAccumulator(**kwargs)


def test_bad_sweeps_raise():
    accumulator = SweepAccumulator(voxel_size_m=0.1)
    with pytest.raises(ValueError, match=r'\(N, 3\)'):
        accumulator.add(np.zeros((5, 2)))
    with pytest.raises(ValueError, match='no sweeps'):
        accumulate_sweeps([], voxel_size_m=0.1)
    assert accumulate_sweeps([np.zeros((0, 3))], voxel_size_m=0.1).shape == (0, 3)
