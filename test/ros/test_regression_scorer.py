"""The regression scorer on hand-made records: no ROS, no node, exact expected values."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from msg_adapters import NS_PER_S
from vrhcf_core.eval.bag_dataset import BagError
from vrhcf_ros.tools.regression.scorer import (
    ReceivedTransform,
    RegressionReport,
    SourcePublication,
    drained,
    node_received,
    pairs_accounted,
    score_outputs,
)

STAMP = 1_714_000_000 * NS_PER_S


def _pose(yaw_deg: float, x_m: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('z', yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = [x_m, 0.0, 0.0]
    return T


class FakeTruth:
    """Ground truth T_lidar_camera = yaw 10 deg, x 0.2 m, known only from STAMP on."""

    def lookup(self, parent: str, child: str, stamp_ns: int) -> np.ndarray:
        if (parent, child) != ('lidar', 'camera') or stamp_ns < STAMP:
            raise BagError(f'no ground truth for {parent} <- {child} at {stamp_ns}')
        return _pose(10.0, 0.2)


def _received(T: np.ndarray, stamp_ns: int, wall_s: float, child: str = 'camera'):
    return ReceivedTransform(wall_s=wall_s, stamp_ns=stamp_ns, frame_id='lidar',
                             child_frame_id=child, T_target_source=T)


def test_scores_errors_success_and_both_latencies():
    exact = _received(_pose(10.0, 0.2), STAMP, wall_s=100.5)
    wrong = _received(_pose(30.0, 0.2), STAMP + NS_PER_S, wall_s=102.0)
    unpublished = _received(_pose(10.0, 0.25), STAMP + 2 * NS_PER_S, wall_s=103.0)
    publications = {STAMP: SourcePublication(wall_s=100.0, log_ns=STAMP + 25_000_000),
                    STAMP + NS_PER_S: SourcePublication(101.0, STAMP + NS_PER_S)}
    outputs, errors = score_outputs([exact, wrong, unpublished], FakeTruth(), publications,
                                    rate=0.5)
    assert errors == []
    first, second, third = outputs
    assert first.re_deg == pytest.approx(0.0, abs=1e-6) and first.te_m == pytest.approx(0.0)
    assert first.success and first.stamp_is_source
    # 0.5 s after publication; the cloud was logged 25 ms after its stamp: 50 ms at rate 0.5.
    assert first.since_publish_s == pytest.approx(0.5)
    assert first.latency_s == pytest.approx(0.55)
    assert second.re_deg == pytest.approx(20.0) and not second.success
    assert second.latency_s == pytest.approx(1.0)
    assert third.te_m == pytest.approx(0.05) and third.success
    assert not third.stamp_is_source and math.isnan(third.latency_s)
    assert np.allclose(third.T_target_source, _pose(10.0, 0.25))


def test_missing_ground_truth_is_a_failure_with_an_error():
    early = _received(np.eye(4), STAMP - 1, wall_s=1.0)
    outputs, errors = score_outputs([early], FakeTruth(), {}, rate=1.0)
    assert outputs[0].re_deg == math.inf and not outputs[0].success
    assert errors == [f'output at {STAMP - 1}: no ground truth for lidar <- camera at '
                      f'{STAMP - 1}']
    with pytest.raises(ValueError, match='rate'):
        score_outputs([early], FakeTruth(), {}, rate=0.0)


def test_report_rr_drops_latency_and_ok():
    outputs, _ = score_outputs(
        [_received(_pose(10.0, 0.2), STAMP, 10.2), _received(_pose(40.0, 0.2), STAMP + 1, 11.0)],
        FakeTruth(), {STAMP: SourcePublication(10.0, STAMP)}, rate=1.0)
    last = {'pairs': 5, 'pairs_registered': 2, 'pairs_dropped_stale': 3, 'unpaired_dropped': 1,
            'source_received': 8, 'target_received': 6, 'busy': False}
    report = RegressionReport(
        bag='b', source_topic='/s', target_topic='/t', gt_topic='/gt', rate=1.0, parameters={},
        outputs=outputs, published={'/s': 10, '/t': 6}, node_received=node_received(last),
        diagnostics=last, node_returncode=0, node_alive_at_end=True, drained=True,
        playback_wall_s=1.0, play_started_wall_s=0.0)
    assert report.rr == 0.5
    assert report.node_received == {'source': 8, 'target': 6}
    assert report.drops['transport_lost_source'] == 2
    assert report.drops['transport_lost_target'] == 0
    assert report.drops['pairs_dropped_stale'] == 3 and report.drops['unpaired_dropped'] == 1
    assert report.latency_summary() == {'count': 1, 'mean_s': pytest.approx(0.2),
                                        'median_s': pytest.approx(0.2),
                                        'max_s': pytest.approx(0.2),
                                        'min_s': pytest.approx(0.2)}
    assert report.ok and 'RR 50.0 % (1/2 within 15 deg / 0.3 m)' in report.summary_lines()
    report.node_returncode = -2
    assert not report.ok and not report.to_dict()['ok']


def test_drained_needs_two_settled_reports_with_the_same_pair_count():
    settled = {'pairs': 4, 'pairs_registered': 3, 'pairs_dropped_stale': 1, 'busy': False}
    assert pairs_accounted(settled)
    assert not pairs_accounted({**settled, 'busy': True})
    assert not pairs_accounted({**settled, 'pairs': 5})
    assert pairs_accounted({**settled, 'pairs': 5, 'rejected.pair.registration_input': 1})
    assert drained([settled, settled])
    assert not drained([settled])
    assert not drained([{**settled, 'pairs': 3, 'pairs_registered': 2}, settled])
