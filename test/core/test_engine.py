"""`vrhcf eval --engine ray`: the same records as the serial run, for the same seeds."""
import numpy as np
import pytest

from vrhcf_core.eval.bench import SimulatedPair
from vrhcf_core.eval.engine import evaluate
from vrhcf_core.transforms import apply_transform, random_transform


def _pairs(count):
    rng = np.random.default_rng(4)
    pairs = []
    for i in range(count):
        # a box room with furniture-like blocks: enough structure for the handcrafted preset
        n = 3000
        room = [np.c_[rng.uniform(0, 4, n), rng.uniform(0, 4, n), np.zeros(n)],
                np.c_[np.zeros(n), rng.uniform(0, 4, n), rng.uniform(0, 2.5, n)],
                np.c_[rng.uniform(0, 4, n), np.zeros(n), rng.uniform(0, 2.5, n)],
                rng.uniform(0, 0.8, (n, 3)) + (1.0 + 0.3 * i, 1.5, 0.0)]
        source = np.concatenate(room).astype(np.float32)
        T = random_transform(rng, max_angle_deg=60.0, max_translation_m=0.5)
        target = apply_transform(source[rng.random(len(source)) < 0.8], T).astype(np.float32)
        pairs.append(SimulatedPair(f'box/{i}', 'box', source, target, T))
    return pairs


@pytest.mark.timeout(900)  # a local Ray cluster starts in 10-60 s on a loaded 2-core machine
def test_ray_engine_on_two_local_workers_matches_the_serial_run():
    pytest.importorskip('ray', reason='ray is in the test extra; install .[test]')
    pairs = _pairs(3)
    kwargs = {'seed': 0, 'device': 'cpu'}
    serial = evaluate('vrhcf:handcrafted', pairs, method_kwargs=kwargs, progress=False)
    parallel = evaluate('vrhcf:handcrafted', pairs, method_kwargs=kwargs, engine='ray',
                        workers=2, chunk_size=1, progress=False)
    assert [r.pair for r in parallel] == [r.pair for r in serial]
    for a, b in zip(serial, parallel):
        assert a.success == b.success and a.converged == b.converged
        # same seeds, same pairs: equal up to float reassociation in the worker processes
        assert a.re_deg == pytest.approx(b.re_deg, abs=1e-6)
        assert a.te_m == pytest.approx(b.te_m, abs=1e-6)
        assert a.num_correspondences == b.num_correspondences
    assert sum(r.success for r in serial) >= 2  # the pairs are registrable: a real comparison


def test_engine_rejects_unknown_engine_and_bad_sizes():
    with pytest.raises(ValueError, match='engine'):
        evaluate('vrhcf:handcrafted', [], engine='dask')
    with pytest.raises(ValueError, match='workers'):
        evaluate('vrhcf:handcrafted', [], engine='ray', workers=0)
