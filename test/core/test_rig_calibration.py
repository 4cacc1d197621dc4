"""Calibrate mode on rig pairs (vrhcf_core.eval.rig_calibration): samples of other sweeps of one
rig, averaged as the node's calibrate mode does."""
import numpy as np
import pytest
from rig_scenes import grid_street, make_T, rotation

from vrhcf_core.eval.rig_calibration import calibrate_rig_pair, main
from vrhcf_core.eval.scans import make_rig_pair

OVERLAP = (0.02, 0.6)  # a uniformly sampled street shows a side sensor less than a real scan


class NoisyTruth:
    """A method double: the rig's extrinsic, off by a known error per call; every third call
    is a wrong result that passed the gate, the fifth one rejected."""

    def __init__(self, T_true, rng):
        self.T_true, self.rng, self.calls, self.sizes = T_true, rng, 0, []

    def register(self, source, target):
        self.calls += 1
        self.sizes.append(len(target))
        if self.calls % 3 == 0:
            noise = make_T(rotation([0, 0, 1], 10.0), [0.5, 0.0, 0.0])
        else:
            noise = make_T(rotation(self.rng.normal(size=3), 0.2), self.rng.normal(0, 0.01, 3))

        class Result:
            transformation = self.T_true @ noise
            converged = self.calls != 5
        return Result()


@pytest.fixture(scope='module')
def street():
    return grid_street()


def test_samples_are_other_sweeps_of_one_rig_averaged_robustly(street, rng):
    T_true = make_rig_pair(street, name='street', index=0, overlap=OVERLAP).T_target_source
    method = NoisyTruth(T_true, rng)
    record = calibrate_rig_pair(method, street, name='street', index=0, samples=7,
                                overlap=OVERLAP)
    assert method.calls == 7 and record['accepted'] == 6  # the fifth was rejected
    assert len(set(method.sizes)) > 1  # each sample its own sweep
    assert [s['accepted'] for s in record['per_sample']] == [True] * 4 + [False, True, True]
    wrong = [s for s in record['per_sample'] if s['te_m'] > 0.3]
    assert len(wrong) == 2
    # the robust mean ignores the two wrong ones
    assert record['re_deg'] < 0.3 and record['te_m'] < 0.02


def test_other_sweep_sets_keep_the_rig(street):
    zero = make_rig_pair(street, name='street', index=0, overlap=OVERLAP)
    one = make_rig_pair(street, name='street', index=0, overlap=OVERLAP, sweep_set=1)
    two = make_rig_pair(street, name='street', index=0, overlap=OVERLAP, sweep_set=2)
    assert np.array_equal(zero.T_target_source, one.T_target_source)
    assert np.array_equal(zero.source, two.source)
    assert not np.array_equal(one.target, zero.target)
    assert not np.array_equal(one.target, two.target)
    assert one.meta['rig_sweep_set'] == 1 and zero.meta['rig_sweep_set'] == 0
    with pytest.raises(ValueError, match='sweep_set'):
        make_rig_pair(street, name='street', sweep_set=-1)
    with pytest.raises(ValueError, match='samples'):
        calibrate_rig_pair(None, street, name='street', index=0, samples=0)


def test_command_line_needs_scans(tmp_path):
    with pytest.raises(SystemExit):
        main(['--samples', '2'])  # --root is required
