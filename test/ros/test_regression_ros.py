"""The regression harness: a bag replayed into a real register_node process, scored against the
ground truth recorded in the bag."""
from __future__ import annotations

import math
import os
import subprocess
import sys

import bag_support as bs
import pytest

from vrhcf_ros.tools.bag_writer import SimBagSpec, write_sim_bag
from vrhcf_ros.tools.regression import format_parameter, parse_diagnostic_value, run_regression

pytestmark = pytest.mark.ros


def test_helpers_format_and_parse():
    assert format_parameter(True) == 'true' and format_parameter([1.0, 2]) == '[1.0, 2]'
    assert format_parameter(float('inf')) == '.inf'
    assert parse_diagnostic_value('12') == 12 and parse_diagnostic_value('False') is False
    assert parse_diagnostic_value('0.5') == 0.5 and parse_diagnostic_value('cpu') == 'cpu'
    assert math.isnan(parse_diagnostic_value('nan'))


def test_regression_scores_an_exact_node(tmp_path):
    """With a registrar that is exact on the synthetic bag, every output must score perfectly:
    this checks the harness itself (pairing of outputs with stamps, ground truth, latency)."""
    bag = bs.write_synthetic_bag(tmp_path / 'syn', frames=30)
    report, collector = run_regression(
        bag, rate=1.0, node_command=bs.kabsch_node_command(0.02),
        parameters={'preset': 'handcrafted', 'warmup': False}, drain_timeout_s=30.0)
    assert report.ok, (report.errors, report.node_log_tail)
    assert report.drained and report.node_returncode == 0
    assert report.parameters['reliable_input'] is True  # the bag offered reliable
    assert report.published[bs.SOURCE_TOPIC] == 30
    assert report.node_received == {'source': 30, 'target': 30}
    assert report.drops['transport_lost_source'] == 0
    assert len(report.outputs) >= 10
    assert report.rr == 1.0
    for output in report.outputs:
        assert output.stamp_is_source
        assert (output.frame_id, output.child_frame_id) == (bs.TARGET_FRAME, bs.SOURCE_FRAME)
        assert output.re_deg < 1e-3 and output.te_m < 1e-4
        assert 0.0 <= output.since_publish_s < 30.0 and output.latency_s >= output.since_publish_s
    d = report.diagnostics
    assert d['pairs'] == d['pairs_registered'] + d['pairs_dropped_stale']
    assert d['pairs_accepted'] == len(report.outputs)
    lines = '\n'.join(report.summary_lines())
    assert 'RR 100.0 %' in lines and 'latency' in lines
    assert report.to_dict()['ok'] is True


@pytest.mark.slow
def test_regression_real_node_on_a_simulated_bag(tmp_path):
    """The shipped preset on a make_bag recording: contracted frames and stamps, most outputs
    within the registration-recall thresholds."""
    bag = write_sim_bag(tmp_path / 'sim', SimBagSpec(frames=10, seed=7, lidar='hdl32')).path
    report, _ = run_regression(bag, rate=0.5, parameters={
        'preset': 'auto', 'min_inliers': 10, 'min_inlier_ratio': 0.0}, drain_timeout_s=90.0)
    assert report.ok, (report.errors, report.node_log_tail)
    assert report.drained
    assert report.node_received == {'source': 15, 'target': 10}
    assert report.outputs
    for output in report.outputs:
        assert output.stamp_is_source
        assert (output.frame_id, output.child_frame_id) == ('velodyne',
                                                            'camera_depth_optical_frame')
        assert output.latency_s > 0.0
    assert report.rr >= 0.5, report.summary_lines()
    print('\n'.join(report.summary_lines()))


def test_regression_cli_rejects_bad_arguments(tmp_path):
    env = dict(os.environ)
    bad = subprocess.run([sys.executable, '-m', 'vrhcf_ros.tools.regression', str(tmp_path), '-p',
                          'nonsense'], capture_output=True, text=True, env=env, timeout=60)
    assert bad.returncode == 2 and 'NAME:=VALUE' in bad.stderr
    missing = subprocess.run([sys.executable, '-m', 'vrhcf_ros.tools.regression',
                              str(tmp_path / 'missing')], capture_output=True, text=True,
                             env=env, timeout=60)
    assert missing.returncode == 1 and 'no such bag' in missing.stderr
