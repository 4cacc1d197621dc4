"""`vrhcf bench --ablations`: a Table-5-shaped ablation over several suite seeds, mean ± spread."""
from dataclasses import fields
import json

import numpy as np
import pytest

from vrhcf_core.config import RegistrationConfig
from vrhcf_core.eval import bench
from vrhcf_core.eval.bench import (
    ABLATION_METRICS,
    ablation_markdown,
    ablation_rows,
    aggregate_ablations,
    run_ablations,
    suite_seed,
)


def _stats(rr, **values):
    stats = {metric: 0.5 for metric, _, _ in ABLATION_METRICS}
    stats.update(RR=rr, **values)
    return stats


def test_aggregate_gives_mean_sample_std_and_the_paired_difference():
    per_seed = {
        'full': {0: _stats(0.8, RE_deg=2.0), 1: _stats(0.6, RE_deg=4.0), 2: _stats(0.7)},
        'w/o SCG (MNN)': {0: _stats(0.5), 1: _stats(0.5), 2: _stats(0.2, RE_deg=float('nan'))},
    }
    aggregate = aggregate_ablations(per_seed)
    full = aggregate['full']
    assert full['RR']['mean'] == pytest.approx(0.7)
    assert full['RR']['std'] == pytest.approx(0.1)  # sample std (ddof 1) of 0.8, 0.6, 0.7
    assert (full['RR']['min'], full['RR']['max'], full['RR']['n']) == (0.6, 0.8, 3)
    assert full['RE_deg']['mean'] == pytest.approx((2.0 + 4.0 + 0.5) / 3)
    mnn = aggregate['w/o SCG (MNN)']
    # Paired per seed: -0.3, -0.1, -0.5 -> mean -0.3, std 0.2.
    assert mnn['dRR_vs_full']['mean'] == pytest.approx(-0.3)
    assert mnn['dRR_vs_full']['std'] == pytest.approx(0.2)
    assert mnn['RE_deg']['n'] == 2  # a seed without successes has no RE: left out, not 0
    assert full['dRR_vs_full']['mean'] == 0.0 and full['dRR_vs_full']['std'] == 0.0


def _differing_stages(config, reference):
    return {f.name for f in fields(RegistrationConfig)
            if getattr(config, f.name) != getattr(reference, f.name)}


def test_each_ablation_row_takes_out_one_component():
    base = RegistrationConfig.preset('fast')
    rows = {row.label: row for row in ablation_rows(base)}
    full = rows['full'].config
    assert full == base
    expected = {
        'w/o SV (FPFH descriptor)': {'descriptor'},
        'w/o SCG (MNN)': {'matching'},
        'w/o HCF (RANSAC on all matches)': {'filtering', 'pose'},
        'HCF G^L->SVD (paper output)': {'filtering'},
    }
    for label, stages in expected.items():
        assert _differing_stages(rows[label].config, full) == stages, label
    assert rows['w/o SV (FPFH descriptor)'].config.descriptor.kind == 'fpfh'
    assert rows['w/o SCG (MNN)'].config.matching.method == 'mnn'
    no_hcf = rows['w/o HCF (RANSAC on all matches)'].config
    assert no_hcf.filtering.method == 'none' and no_hcf.pose.method == 'ransac'
    paper_output = rows['HCF G^L->SVD (paper output)'].config.filtering
    paper = RegistrationConfig.preset('paper').filtering
    assert paper_output.method == 'hcf_layers'  # at the paper preset's depth, not fast's 3
    assert (paper_output.num_layers, paper_output.keep_ratio) == (paper.num_layers,
                                                                  paper.keep_ratio)
    sphere = [row for label, row in rows.items() if label.startswith('w/o MSN')]
    if sphere:  # the retrained sphere network, never the MSN weights fed sphere grids
        assert sphere[0].config.voxel_grid.normalization == 'sphere'
        assert sphere[0].config.weights_preset == bench.SPHERE_ABLATION_WEIGHTS
    handcrafted = ablation_rows(RegistrationConfig.preset('handcrafted'))
    assert handcrafted[1].label == 'w/o MSN (sphere norm.)'
    assert handcrafted[1].config.weights_preset is None


def test_suite_seeds_start_at_the_standard_suite_and_never_overlap():
    assert suite_seed(0) == bench.SUITE_SEED
    # make_suite offsets a suite's pairs by at most 7919 k + 104729 retry (k < 1000, retry < 10)
    assert suite_seed(1) - suite_seed(0) > 7919 * 1000 + 104729 * 10


def test_markdown_table_has_the_component_columns_and_spreads():
    rows = ablation_rows(RegistrationConfig.preset('handcrafted'))
    per_seed = {row.label: {0: _stats(0.5), 1: _stats(0.7)} for row in rows}
    table = ablation_markdown(rows, aggregate_ablations(per_seed), seeds=[0, 1], pairs=4)
    lines = [line for line in table.splitlines() if line.startswith('| ')]
    assert lines[0].startswith('| ablation | MSN | SV | SCG | HCF | RR % |')
    assert len(lines) == 1 + len(rows)
    assert '| full | yes | yes | yes | yes | 60.0 ± 14.1 |' in table
    assert '| w/o SV (FPFH descriptor) | n/a | no | yes | yes |' in table


def test_cli_runs_the_ablations_with_the_given_seeds(monkeypatch):
    from vrhcf_core.cli import bench as cli_bench
    from vrhcf_core.cli import main

    calls = []
    monkeypatch.setattr(cli_bench, 'run_ablations', lambda **kwargs: calls.append(kwargs))
    assert main(['bench', '--ablations', '--seeds', '3', '4', '5', '--pairs', '2']) == 0
    assert calls[0]['seeds'] == [3, 4, 5] and calls[0]['pairs_per_category'] == 2
    assert calls[0]['output'] == 'bench/ablations.json'
    # the report carries the command that reproduces it
    assert calls[0]['command'] == 'vrhcf bench --ablations --seeds 3 4 5 --pairs 2'


@pytest.mark.slow
def test_tiny_ablation_run_compares_rows_on_identical_pairs(tmp_path):
    base = RegistrationConfig.preset('handcrafted').with_stage(
        keypoints={'num_keypoints': 300, 'min_keypoints': 64})
    out, md = tmp_path / 'ablations.json', tmp_path / 'ablations.md'
    report = run_ablations(pairs_per_category=1, seeds=(0, 1), device='cpu', base=base,
                           scenarios=('kinect-sfm',), difficulties=('easy',), progress=False,
                           output=str(out), markdown=str(md), command='vrhcf bench --x')
    saved = json.loads(out.read_text())
    assert saved['seeds'] == [0, 1] and saved['command'] == 'vrhcf bench --x'
    from vrhcf_core.kernels import source_commit

    assert saved['commit'] == source_commit() and f'Commit: {saved["commit"]}' in md.read_text()
    labels = [row['label'] for row in report['rows']]
    assert labels[0] == 'full' and len(labels) == 6
    assert set(report['aggregate']) == set(labels)
    pairs = {}
    for record in report['records']:
        label, seed = record['method'].rsplit(' [seed ', 1)
        pairs.setdefault(seed, {}).setdefault(label, set()).add(record['pair'])
        assert np.isfinite(record['re_before_deg']) and np.isfinite(record['te_before_m'])
    assert len(pairs) == 2
    for per_row in pairs.values():  # within a seed, every row saw the same pair
        assert len({frozenset(p) for p in per_row.values()}) == 1 and len(per_row) == 6
    for label in labels:
        assert report['aggregate'][label]['RR']['n'] == 2
    assert 'RR before ICP %' in md.read_text()


def test_plain_bench_has_no_straw_man_row():
    """Without a filter a robust estimator still runs: no row of plain `vrhcf bench` is plain
    SVD over all matches (it cannot succeed and says nothing)."""
    methods = bench.bench_methods(quick=False)
    configs = {name: spec for name, spec in methods if isinstance(spec, RegistrationConfig)}
    assert configs
    for name, config in configs.items():
        assert not (config.filtering.method == 'none' and config.pose.method == 'svd'), name
    no_filter = [c for c in configs.values() if c.filtering.method == 'none']
    assert no_filter and all(c.pose.method == 'ransac' for c in no_filter)


def test_the_suite_ablates_fast_whatever_this_cpus_default(monkeypatch):
    """Where float32 is all the CPU has the default is 'lite'; the table still takes components
    out of 'fast' (its sphere row loads fast_sphere, which only fits fast's network) and lists
    lite beside it."""
    from vrhcf_core import kernels
    from vrhcf_core.registrar import default_preset

    kernels.reset()
    monkeypatch.setenv('VRHCF_KERNELS', 'network=fp32')
    try:
        assert default_preset('cpu') == 'lite'
        rows = bench.ablation_rows()
        assert {row.config.name for row in rows} == {'fast'}
        names = [name for name, _ in bench.bench_methods(quick=True)]
        assert names[:2] == ['vrhcf:fast', 'vrhcf:lite']
        assert all('lite' not in name for name in names if name.startswith('ablation'))
    finally:
        kernels.reset()
