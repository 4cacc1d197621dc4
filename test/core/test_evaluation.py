"""The evaluation harness: constructed summaries, `vrhcf eval` and `vrhcf bench --quick`."""
import json
import math

import numpy as np
import pytest

from vrhcf_core.cli import main
from vrhcf_core.eval.evaluation import PairRecord, markdown_table, summarize_records


def record(method, category, re, te, ir=0.5, mir=0.1, total=1.0):
    return PairRecord(method=method, pair=f'{category}/{re}', category=category, re_deg=re,
                      te_m=te, success=re <= 15 and te <= 0.3, inlier_ratio=ir,
                      match_inlier_ratio=mir, converged=True, num_correspondences=10,
                      time_feature_s=0.4 * total, time_pose_s=0.6 * total, time_total_s=total)


def test_verdict_figures_count_accepted_right_and_wrong_results():
    rows = [(1.0, True, 0.9), (2.0, True, 0.8), (3.0, False, 0.3), (40.0, True, 0.7),
            (50.0, False, 0.1)]  # (RE, accepted, confidence): 3 right, 1 wrong accepted
    records = []
    for re, accepted, confidence in rows:
        r = record('a', 'x/easy', re, 0.1)
        r.converged, r.confidence = accepted, confidence
        records.append(r)
    o = summarize_records(records)['a']['overall']
    assert o['RR'] == pytest.approx(3 / 5)
    assert o['accepted'] == pytest.approx(3 / 5)
    assert o['accepted_correct_share'] == pytest.approx(2 / 3)  # of the 3 right ones
    assert o['wrong_accepted'] == pytest.approx(1 / 5)  # of all pairs
    brier = np.mean([(0.9 - 1) ** 2, (0.8 - 1) ** 2, (0.3 - 1) ** 2, 0.7 ** 2, 0.1 ** 2])
    assert o['brier'] == pytest.approx(brier)


def test_a_pair_that_cannot_be_built_is_in_no_figure_and_is_counted():
    """A scan pair whose generator reaches no pair in its overlap range is the dataset's
    failure: no method ran on it, so it is no failed registration; a registration error is."""
    from vrhcf_core.eval.evaluation import evaluate_method

    class Pair:
        def __init__(self, name, fail_load):
            self.name, self.category, self.fail_load = name, 'scans/lidar', fail_load
            self.T_target_source = np.eye(4)

        def load(self):
            if self.fail_load:
                raise RuntimeError('no lidar pair with overlap in [0.2, 0.7] after 30 attempts')
            return np.zeros((10, 3), np.float32), np.zeros((10, 3), np.float32)

    class Method:
        def register(self, source, target):
            raise ValueError('too few points')

    records = evaluate_method(Method(), [Pair('a', True), Pair('b', False)], method_name='m',
                              progress=False)
    assert [r.built for r in records] == [False, True]
    o = summarize_records(records)['m']['overall']
    assert o['pairs'] == 1 and o['not_built'] == 1 and o['errors'] == 1 and o['RR'] == 0.0
    right = record('m', 'scans/lidar', 1.0, 0.1)
    o = summarize_records([records[0], right])['m']['overall']
    assert o['pairs'] == 1 and o['RR'] == 1.0 and o['not_built'] == 1
    assert 'not built' in markdown_table(summarize_records(records))
    assert 'not built' not in markdown_table(summarize_records([right]))


def test_summary_follows_the_paper_definitions():
    records = [record('a', 'x/easy', 1.0, 0.1), record('a', 'x/easy', 20.0, 0.1, mir=0.01),
               record('a', 'x/hard', 3.0, 0.5, ir=0.0), record('a', 'x/hard', 5.0, 0.2, ir=1.0)]
    summary = summarize_records(records)['a']
    assert summary['x/easy']['RR'] == 0.5 and summary['x/hard']['RR'] == 0.5
    overall = summary['overall']
    assert overall['RR'] == 0.5
    assert overall['RE_deg'] == pytest.approx(3.0)  # mean over the successful pairs only
    assert overall['TE_m'] == pytest.approx(0.15)
    assert overall['FMR'] == pytest.approx(0.75)  # raw-match IR > 0.05 in 3 of 4
    assert overall['IR'] == pytest.approx(0.5)
    table = markdown_table(summarize_records(records))
    assert '| a | 50.0 | 50.0 | 50.0 |' in table


class _Result:
    """The fields `evaluate_method` reads from a registration result."""

    def __init__(self, T, T_before=None):
        self.transformation = T
        self.transformation_before_refine = T_before
        self.correspondences = np.zeros((0, 2), np.int64)
        self.source_keypoints = self.target_keypoints = np.zeros((0, 3))
        self.kept_mask = None
        self.converged = True
        self.num_correspondences = 0
        self.timings = {'total': 1.0}


class _Method:
    def __init__(self, result):
        self.result = result

    def register(self, source, target):
        return self.result


class _Pair:
    name, category = 'x/easy/000', 'x/easy'
    T_target_source = np.eye(4)

    def load(self):
        return np.zeros((3, 3)), np.zeros((3, 3))


def test_records_keep_the_pose_before_icp_apart_from_the_final_one():
    from vrhcf_core.eval.evaluation import evaluate_method
    from vrhcf_core.transforms import make_transform

    rotation_20deg = np.array([[np.cos(np.radians(20)), -np.sin(np.radians(20)), 0.0],
                               [np.sin(np.radians(20)), np.cos(np.radians(20)), 0.0],
                               [0.0, 0.0, 1.0]])
    before = make_transform(rotation_20deg, np.array([0.0, 0.5, 0.0]))
    final = make_transform(np.eye(3), np.array([0.02, 0.0, 0.0]))
    (rec,) = evaluate_method(_Method(_Result(final, before)), [_Pair()], method_name='m',
                             progress=False)
    assert rec.success and not rec.success_before
    assert rec.re_before_deg == pytest.approx(20.0) and rec.te_before_m == pytest.approx(0.5)
    assert rec.re_deg == pytest.approx(0.0, abs=1e-6) and rec.te_m == pytest.approx(0.02)
    overall = summarize_records([rec])['m']['overall']
    assert overall['RR'] == 1.0 and overall['RR_before'] == 0.0
    assert math.isnan(overall['RE_before_deg'])  # no success before ICP to average over
    # A method without a separate pre-ICP pose (a baseline) counts its final pose for both.
    (plain,) = evaluate_method(_Method(_Result(final)), [_Pair()], method_name='p',
                               progress=False)
    assert plain.success_before and plain.te_before_m == pytest.approx(0.02)


@pytest.fixture(scope='module')
def tiny_3dcsr(tmp_path_factory):
    root = tmp_path_factory.mktemp('3dcsr')
    assert main(['simulate', '--scenario', 'kinect-sfm', '--pairs', '2', '--seed', '3',
                 '--output', str(root), '--difficulty', 'mixed']) == 0
    return root


def test_vrhcf_eval_writes_report_table_and_plots(tiny_3dcsr, tmp_path):
    out, md, plots = tmp_path / 'r.json', tmp_path / 'r.md', tmp_path / 'plots'
    code = main(['eval', '--dataset', '3dcsr', '--root', str(tiny_3dcsr), '--method',
                 'vrhcf:handcrafted', '--method', 'icp', '--output', str(out), '--markdown',
                 str(md), '--plots', str(plots)])
    assert code == 0
    report = json.loads(out.read_text())
    assert set(report['summary']) == {'vrhcf:handcrafted', 'icp'}
    assert len(report['records']) == 4
    for method, per in report['summary'].items():
        assert {'kinect_sfm/easy', 'kinect_sfm/hard', 'overall'} <= set(per)
        mine = [rec for rec in report['records'] if rec['method'] == method]
        # The summary is its records: RR is the share of successes, and each success is the
        # paper's RE < 15 deg and TE < 0.3 m recomputed from the record's own errors.
        assert per['overall']['RR'] == pytest.approx(np.mean([rec['success'] for rec in mine]))
        for rec in mine:
            assert rec['success'] == (rec['re_deg'] < 15.0 and rec['te_m'] < 0.3)
        assert per['overall']['time_total_s'] > 0
    for rec in report['records']:
        assert math.isfinite(rec['re_deg']) and rec['error'] == ''
    assert 'overall RR %' in md.read_text()
    assert (plots / 'error_cdf.png').stat().st_size > 10_000
    assert (plots / 'runtime.png').stat().st_size > 10_000
    assert (plots / 'reliability.png').stat().st_size > 10_000
    assert 'wrong accepted' in md.read_text()


def test_vrhcf_eval_rejects_an_empty_dataset(tmp_path, capsys):
    assert main(['eval', '--dataset', '3dcsr', '--root', str(tmp_path)]) == 2
    assert 'vrhcf: error:' in capsys.readouterr().err


@pytest.mark.slow
def test_vrhcf_bench_quick_compares_methods_on_identical_pairs(tmp_path):
    out = tmp_path / 'bench.json'
    code = main(['bench', '--quick', '--output', str(out), '--markdown', str(tmp_path / 'b.md'),
                 '--plots', str(tmp_path)])
    assert code == 0
    report = json.loads(out.read_text())
    methods = list(report['summary'])
    assert any(m.startswith('fpfh-ransac') for m in methods)
    assert any(m.startswith('fpfh-fgr') for m in methods)
    assert any(m.startswith('icp') for m in methods)
    assert sum('ablation' in m for m in methods) >= 3
    pairs = {}
    for rec in report['records']:
        pairs.setdefault(rec['method'], set()).add(rec['pair'])
    assert len({frozenset(p) for p in pairs.values()}) == 1  # identical pairs for every method
    assert len(next(iter(pairs.values()))) == 4  # 2 scenarios x 2 difficulties x 1 pair
    assert np.isfinite([report['wall_time_s']]).all()
