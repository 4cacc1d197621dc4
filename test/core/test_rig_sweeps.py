"""Rig pairs with several sweeps of the side LiDAR (make_rig_pair(sweeps=N))."""
import numpy as np
import pytest
from rig_scenes import grid_street
from scipy.spatial import cKDTree

from vrhcf_core.accumulate import accumulate_sweeps
from vrhcf_core.eval.datasets import DatasetError
from vrhcf_core.eval.scans import ScanDataset, make_rig_pair
from vrhcf_core.transforms import apply_transform

OVERLAP = (0.02, 0.6)  # a uniformly sampled street shows a side sensor less than a real scan


@pytest.fixture(scope='module')
def street():
    return grid_street()


def test_one_sweep_is_the_rig_pair_of_today(street):
    default = make_rig_pair(street, name='street', index=0, overlap=OVERLAP)
    one = make_rig_pair(street, name='street', index=0, overlap=OVERLAP, sweeps=1)
    assert np.array_equal(default.target, one.target)
    assert np.array_equal(default.source, one.source)
    assert one.meta['rig_sweeps'] == 1 and one.meta['rig_sweep_voxel_m'] is None


def test_sweeps_share_the_rig_and_fill_in_the_side_scan(street):
    one = make_rig_pair(street, name='street', index=0, overlap=OVERLAP)
    four = make_rig_pair(street, name='street', index=0, overlap=OVERLAP, sweeps=4,
                         sweep_voxel_m=0.05)
    # the same rig: extrinsic, sensor, mount and roof cloud
    assert np.array_equal(four.T_target_source, one.T_target_source)
    assert np.array_equal(four.source, one.source)
    for key in ('rig_side_rings', 'rig_tilt_deg', 'rig_side_position_m', 'rig_reach_m'):
        assert four.meta[key] == one.meta[key]
    assert four.meta['rig_sweeps'] == 4 and four.meta['rig_sweep_voxel_m'] == 0.05
    # other firing azimuths each sweep: the accumulated scan holds more of the scene than one
    # sweep on the same grid (near the sensor one sweep fills the voxels already)
    assert len(four.target) > 1.3 * len(accumulate_sweeps([one.target], voxel_size_m=0.05))
    assert four.meta['num_target'] == len(four.target)
    # every accumulated return still lies on the roof scan's surfaces, in the side frame
    back = apply_transform(four.target.astype(np.float64), np.linalg.inv(four.T_target_source))
    distance, _ = cKDTree(street).query(back)
    assert np.percentile(distance, 99) < four.meta['rig_surfel_radius_m'] + 0.1
    again = make_rig_pair(street, name='street', index=0, overlap=OVERLAP, sweeps=4,
                          sweep_voxel_m=0.05)
    assert np.array_equal(again.target, four.target)  # deterministic


def test_bad_sweeps_are_refused(street, tmp_path):
    with pytest.raises(ValueError, match='sweeps'):
        make_rig_pair(street, name='street', sweeps=0)
    np.save(tmp_path / 'street.npy', street.astype(np.float32))
    with pytest.raises(DatasetError, match='sweeps'):
        ScanDataset(tmp_path, split='all', variants=['rig'], sweeps=0)
    with pytest.raises(DatasetError, match='sweep_voxel_m'):
        ScanDataset(tmp_path, split='all', variants=['rig'], sweeps=2, sweep_voxel_m=0.0)
    dataset = ScanDataset(tmp_path, split='all', variants=['rig'], pairs_per_scan=1, sweeps=3,
                          sweep_voxel_m=0.02)
    assert dataset[0].sweeps == 3 and dataset[0].sweep_voxel_m == 0.02
