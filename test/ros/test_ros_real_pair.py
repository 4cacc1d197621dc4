"""The node publishes on a real partial-overlap cross-source pair (issue: real data).

The pair is built from the committed real Kinect frame (test/fixtures/kinect_frames.npz, PCL's
office1, BSD) by vrhcf_core.eval.scans.make_scan_pair: the scan degraded into two variants of
itself (a denser and a sparser resampling), cropped to a partial overlap and the source rotated
arbitrarily, so the transform is known by construction. Before the confidence gate, a verdict
fitted where the camera view lies inside a whole-room scan rejected every such pair and the
node published nothing.
"""
from pathlib import Path

import numpy as np
import pytest
from ros_support import (
    SOURCE_FRAME,
    TARGET_FRAME,
    cloud_msg,
    rotation_error_deg,
    running,
    setup_io,
    stamp_now,
)

from msg_adapters import transform_to_matrix
from vrhcf_core.eval.scans import make_scan_pair
from vrhcf_core.preprocess import voxel_downsample
from vrhcf_core.weights import has_shipped_weights

pytestmark = [pytest.mark.ros, pytest.mark.slow]

FIXTURES = Path(__file__).resolve().parents[1] / 'fixtures'


def office_scan() -> np.ndarray:
    with np.load(FIXTURES / 'kinect_frames.npz') as data:
        name = next(n for n in data.files if n.startswith('office') and n.endswith('_xyz'))
        xyz = data[name].reshape(-1, 3)
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)].astype(np.float64)
    return voxel_downsample(xyz, 0.01)


@pytest.mark.skipif(not has_shipped_weights('fast'), reason='needs the shipped fast weights')
def test_node_publishes_a_correct_transform_for_a_real_partial_overlap_pair():
    pair = make_scan_pair(office_scan(), name='office1', variant='density', index=0, seed=3,
                          overlap=(0.3, 0.7))
    overlap = pair.meta['overlap']
    assert 0.3 <= overlap <= 0.7  # partial from both sides, recorded by construction
    with running(parameters={'preset': 'fast', 'device': 'cpu'}) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        assert under_test.node.worker.wait_idle(90.0)  # warm-up done
        stamp = stamp_now(peer.node)
        source_pub.publish(cloud_msg(pair.source, SOURCE_FRAME, stamp))
        target_pub.publish(cloud_msg(pair.target, TARGET_FRAME, stamp))
        assert peer.wait_for(lambda: len(transforms) >= 1, 120.0), \
            under_test.node.diagnostics_values()[2]
        msg = transforms[-1]
        assert (msg.header.frame_id, msg.child_frame_id) == (TARGET_FRAME, SOURCE_FRAME)
        T = transform_to_matrix(msg)
        T_gt = pair.T_target_source
        rotation_deg = rotation_error_deg(T[:3, :3], T_gt[:3, :3])
        translation_m = float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3]))
        _, _, values = under_test.node.diagnostics_values()
        print(f'\nreal pair (overlap {overlap:.2f}): RE {rotation_deg:.2f} deg, TE '
              f'{translation_m:.3f} m, confidence {values.get("last_confidence")}')
        assert rotation_deg < 5.0 and translation_m < 0.1
