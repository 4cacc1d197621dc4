"""`vrhcf bench`: one fixed, seeded suite; presets, baselines and ablations side by side.

The suite is simulated cross-source pairs (kinect-sfm and kinect-lidar, easy and hard) with
fixed seeds, so every number in one run compares methods on identical pairs. Ablations take the
components of the paper's Table 5 out of the best available network preset (`fast` when its
weights are shipped, else `handcrafted`): MSN vs whole-sphere normalization, SCG vs MNN, HCF vs
RANSAC over all matches (and a single-stage SC2).

`run_ablations` (`vrhcf bench --ablations`) is an ablation shaped like the paper's Table 5 (this
project's method and pairs, not the paper's figures): the full method and one row per component
taken out, each on the same pairs, repeated over several suite seeds (each seed a fresh suite and
the pipeline's own seed), reported as mean +- sample standard deviation over the seeds, with
RE / TE before and after ICP and each row's paired RR difference to the full method. See
`ablation_rows` for what replaces each component.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
import logging
import math
import sys
import time

import numpy as np

from vrhcf_core.config import RegistrationConfig
from vrhcf_core.eval.baselines import make_method
from vrhcf_core.eval.evaluation import (
    PairRecord,
    evaluate_method,
    provenance,
    save_report,
    summarize_records,
    write_report,
)
from vrhcf_core.eval.pair_protocol import InMemoryPair
from vrhcf_core.kernels import machine_record
from vrhcf_core.registrar import Registrar
from vrhcf_core.weights import has_shipped_weights

__all__ = ['AblationRow', 'SimulatedPair', 'ablation_markdown', 'ablation_rows',
           'aggregate_ablations', 'bench_base', 'bench_methods', 'make_suite', 'run_ablations',
           'run_bench', 'suite_seed']

LOGGER = logging.getLogger(__name__)
SCENARIOS = ('kinect-sfm', 'kinect-lidar')
DIFFICULTIES = ('easy', 'hard')
SUITE_SEED = 20240710  # fixed: the standard suite never changes between runs
FPFH_VOXELS_M = (0.03, 0.05, 0.08)
SPHERE_ABLATION_WEIGHTS = 'fast_sphere'  # shipped weights of the retrained sphere ablation
ABLATION_SEEDS = (0, 1, 2)
_SUITE_SEED_STRIDE = 10_000_019  # > every offset make_suite adds, so suites never share a pair
# Table columns: the overall statistic and how it is printed (percent or not, digits).
ABLATION_METRICS = (('RR', True, 1), ('IR', True, 1), ('FMR', True, 1),
                    ('RR_before', True, 1), ('RE_before_deg', False, 2),
                    ('TE_before_m', False, 3), ('RE_deg', False, 2), ('TE_m', False, 3),
                    ('time_total_s', False, 2))


# The suite's pairs: in memory, meta = the simulated pair's record (seed, scenario, difficulty,
# overlap, poses).
SimulatedPair = InMemoryPair


def make_suite(pairs_per_category: int, *, seed: int = SUITE_SEED,
               scenarios=SCENARIOS, difficulties=DIFFICULTIES,
               progress: bool = True) -> list[InMemoryPair]:
    from tqdm import tqdm

    from vrhcf_core.sim import make_pair  # imports open3d: only when a suite is simulated

    jobs = [(s, d, i) for s in scenarios for d in difficulties for i in range(pairs_per_category)]
    suite = []
    for k, (scenario, difficulty, i) in enumerate(tqdm(jobs, desc='simulating suite',
                                                       disable=not progress, file=sys.stderr)):
        pair = None
        for retry in range(10):  # a room with no usable view is replaced by the next seed
            try:
                pair = make_pair(seed + 7919 * k + 104729 * retry, scenario=scenario,
                                 difficulty=difficulty)
                break
            except RuntimeError as exc:
                LOGGER.warning('suite pair %d: %s; using the next seed', k, exc)
        if pair is None:
            raise RuntimeError(f'suite pair {k}: no usable {scenario} room in 10 seeds')
        category = f'{scenario.replace("-", "_")}/{difficulty}'
        suite.append(SimulatedPair(f'{category}/{i:03d}', category, pair.source, pair.target,
                                   np.asarray(pair.T_target_source, dtype=np.float64),
                                   meta=dict(pair.meta)))
    return suite


def bench_base() -> str:
    """The preset the suite's ablations take components out of: 'fast' (whatever this CPU's
    default is, so the table means the same everywhere), 'handcrafted' without weights."""
    return 'fast' if has_shipped_weights('fast') else 'handcrafted'


def bench_methods(*, quick: bool, include_paper: bool = False) -> list[tuple[str, object]]:
    """(name, config-or-baseline-spec) in table order."""
    base = bench_base()
    cfg = RegistrationConfig.preset(base)
    methods: list[tuple[str, object]] = []
    if base == 'fast':
        methods.append(('vrhcf:fast', cfg))
        if has_shipped_weights('lite'):  # the default where float32 is the CPU's fast path
            methods.append(('vrhcf:lite', RegistrationConfig.preset('lite')))
    methods.append(('vrhcf:handcrafted', RegistrationConfig.preset('handcrafted')))
    if include_paper:
        methods.append(('vrhcf:paper', RegistrationConfig.preset('paper')))
    methods += [('fpfh-ransac', 'fpfh-ransac'), ('fpfh-fgr', 'fpfh-fgr'), ('icp', 'icp')]
    sphere = cfg.with_stage(voxel_grid={'normalization': 'sphere'})
    if base == 'fast' and has_shipped_weights(SPHERE_ABLATION_WEIGHTS):
        # the paper's ablation: a network trained on sphere-normalized grids (same data, same
        # schedule as the shipped MSN network), not the MSN network fed sphere grids
        methods.append((f'ablation {base} sphere-norm (retrained)',
                        replace(sphere, weights_preset=SPHERE_ABLATION_WEIGHTS)))
    else:
        methods.append((f'ablation {base} sphere-norm', sphere))
    ablations = [
        ('mnn', {'matching': {'method': 'mnn'}}),
        # without HCF a robust estimator still runs: plain SVD over all matches cannot succeed
        ('no-filter ransac', {'filtering': {'method': 'none'}, 'pose': {'method': 'ransac'}}),
    ]
    if not quick:
        ablations.append(('sc2', {'filtering': {'method': 'sc2'}}))
    for label, change in ablations:
        methods.append((f'ablation {base} {label}', cfg.with_stage(**change)))
    if base != 'handcrafted':
        # The same swap on the descriptor that needs no training.
        methods.append(('ablation handcrafted sphere-norm', RegistrationConfig.preset(
            'handcrafted').with_stage(voxel_grid={'normalization': 'sphere'})))
    return methods


def _pick_voxel(spec: str, calibration, *, seed: int) -> float:
    best, best_key = FPFH_VOXELS_M[0], None
    for voxel in FPFH_VOXELS_M:
        records = evaluate_method(make_method(spec, voxel_size_m=voxel, seed=seed), calibration,
                                  method_name=f'{spec}@{voxel}', progress=False)
        rr = np.mean([r.success for r in records])
        re = np.mean([min(r.re_deg, 180.0) for r in records])
        key = (rr, -re)
        if best_key is None or key > best_key:
            best, best_key = voxel, key
    return best


def run_bench(*, pairs_per_category: int, quick: bool, device: str = 'auto', seed: int = 0,
              output: str | None = None, markdown: str | None = None,
              plots: str | None = None, include_paper: bool = False) -> dict:
    start = time.perf_counter()
    suite = make_suite(pairs_per_category)
    records, voxels = [], {}
    for name, spec in bench_methods(quick=quick, include_paper=include_paper):
        if isinstance(spec, str):
            if quick:
                voxel = 0.05
            else:  # each baseline at its best voxel size on a calibration subset of the suite
                calibration = suite[::max(1, pairs_per_category // 2)]
                voxel = _pick_voxel(spec, calibration, seed=seed)
            voxels[name] = voxel
            method = make_method(spec, voxel_size_m=voxel, seed=seed)
            name = f'{name} ({voxel:.2f} m)'
        else:
            method = Registrar(spec, device=device)
        LOGGER.info('bench: %s', name)
        records += evaluate_method(method, suite, method_name=name)
    wall = time.perf_counter() - start
    report = write_report(records, output=output, markdown=markdown, plots=plots,
                          title=f'vrhcf bench ({len(suite)} pairs, wall {wall:.0f} s)',
                          extra={'wall_time_s': wall, 'baseline_voxels_m': voxels,
                                 'pairs_per_category': pairs_per_category, 'quick': quick})
    LOGGER.info('bench wall time %.0f s', wall)
    return report


# ------------------------------------------------------------------------ Table-5-shaped ablations


@dataclass(frozen=True)
class AblationRow:
    """One row of the Table-5-shaped ablation: which components are on, and its configuration."""

    label: str
    msn: str  # 'yes' | 'no' | 'n/a' (no spherical voxels to normalize)
    sv: str  # spherical voxel descriptor: 'yes' | 'no'
    scg: str  # 'yes' | 'no'
    hcf: str  # 'yes' | 'no' | 'G^L->SVD'
    config: RegistrationConfig


def suite_seed(seed: int) -> int:
    """Suite seed of ablation seed `seed`; seed 0 is the standard `vrhcf bench` suite."""
    return SUITE_SEED + _SUITE_SEED_STRIDE * int(seed)


def ablation_rows(base: RegistrationConfig | None = None) -> list[AblationRow]:
    """The full method and one row per component that the paper's Table 5 takes out.

    - without MSN: whole-sphere normalization with the network retrained on sphere grids (the
      shipped `fast_sphere` weights); for the handcrafted descriptor, no training is involved.
      Left out (with a warning) when the base is a network preset and those weights are missing.
    - without SV: FPFH at the same keypoints over the same radius instead of the spherical voxel
      descriptor (descriptor kind 'fpfh'), then SCG + HCF as in the full method.
    - without SCG: mutual nearest neighbours instead of soft correspondences.
    - without HCF: no filtering, RANSAC over all SCG matches (a robust estimator, as in the
      paper's row: plain SVD over all matches cannot succeed and would say nothing).
    - HCF G^L->SVD: the paper's HCF, the hierarchy's last layer straight into SVD, at the
      `paper` preset's depth (15 layers, chosen by `vrhcf bench --layer-sweep`), instead of
      this project's consensus extension (filtering.py).
    """
    base = base if base is not None else RegistrationConfig.preset(bench_base())
    network = base.descriptor.kind == 'network'
    paper_hcf = RegistrationConfig.preset('paper').filtering
    rows = [AblationRow('full', 'yes', 'yes', 'yes', 'yes', base)]
    sphere = base.with_stage(voxel_grid={'normalization': 'sphere'})
    if not network:
        rows.append(AblationRow('w/o MSN (sphere norm.)', 'no', 'yes', 'yes', 'yes', sphere))
    elif has_shipped_weights(SPHERE_ABLATION_WEIGHTS):
        rows.append(AblationRow('w/o MSN (sphere norm., retrained)', 'no', 'yes', 'yes', 'yes',
                                replace(sphere, weights_preset=SPHERE_ABLATION_WEIGHTS)))
    else:
        LOGGER.warning('ablations: no %s weights shipped; the w/o MSN row is left out (an MSN '
                       'network fed sphere grids would not be the ablation)',
                       SPHERE_ABLATION_WEIGHTS)
    rows += [
        AblationRow('w/o SV (FPFH descriptor)', 'n/a', 'no', 'yes', 'yes',
                    base.with_stage(descriptor={'kind': 'fpfh'})),
        AblationRow('w/o SCG (MNN)', 'yes', 'yes', 'no', 'yes',
                    base.with_stage(matching={'method': 'mnn'})),
        AblationRow('w/o HCF (RANSAC on all matches)', 'yes', 'yes', 'yes', 'no',
                    base.with_stage(filtering={'method': 'none'}, pose={'method': 'ransac'})),
        AblationRow('HCF G^L->SVD (paper output)', 'yes', 'yes', 'yes', 'G^L->SVD',
                    base.with_stage(filtering={'method': 'hcf_layers',
                                               'num_layers': paper_hcf.num_layers,
                                               'keep_ratio': paper_hcf.keep_ratio})),
    ]
    return rows


def _spread(values: Sequence[float]) -> dict:
    finite = [float(v) for v in values if v is not None and math.isfinite(v)]
    if not finite:
        return {'mean': float('nan'), 'std': float('nan'), 'min': float('nan'),
                'max': float('nan'), 'n': 0}
    return {'mean': float(np.mean(finite)),
            'std': float(np.std(finite, ddof=1)) if len(finite) > 1 else 0.0,
            'min': float(np.min(finite)), 'max': float(np.max(finite)), 'n': len(finite)}


def aggregate_ablations(per_seed: dict[str, dict[int, dict]]) -> dict[str, dict]:
    """{row: {seed: overall stats}} -> {row: {metric: spread, 'dRR_vs_full': spread}}.

    `dRR_vs_full` is the paired difference (row RR - full RR) seed by seed: the rows share the
    pairs of a seed, so this spread is the one that says whether a row differs from the full
    method; a row whose |mean| is below its std did not differ beyond the seed-to-seed noise.
    """
    full = per_seed.get('full', {})
    out = {}
    for label, seeds in per_seed.items():
        row = {metric: _spread([stats[metric] for stats in seeds.values()])
               for metric, _, _ in ABLATION_METRICS}
        row['dRR_vs_full'] = _spread([stats['RR'] - full[seed]['RR']
                                      for seed, stats in seeds.items() if seed in full])
        out[label] = row
    return out


def _cell(spread: dict, pct: bool, digits: int) -> str:
    if not spread['n']:
        return '-'
    scale = 100.0 if pct else 1.0
    return f'{scale * spread["mean"]:.{digits}f} ± {scale * spread["std"]:.{digits}f}'


def ablation_markdown(rows: Sequence[AblationRow], aggregate: dict, *, seeds: Sequence[int],
                      pairs: int, title: str = '') -> str:
    """Table-5-shaped markdown: component columns, then mean ± std over the seeds."""
    heads = ['RR %', 'IR %', 'FMR %', 'RR before ICP %', 'RE before deg', 'TE before m',
             'RE deg', 'TE m', 'time s']
    lines = [f'### {title}' if title else '', '',
             f'{pairs} pairs per seed, seeds {list(seeds)}; mean ± sample std over the seeds; '
             'RE / TE over the successful pairs; ΔRR: paired difference to the full method '
             '(percentage points).', '',
             '| ablation | MSN | SV | SCG | HCF | ' + ' | '.join(heads) + ' | ΔRR vs full pp |',
             '|' + '---|' * (len(heads) + 6)]
    for row in rows:
        stats = aggregate.get(row.label)
        if stats is None:
            continue
        cells = [_cell(stats[metric], pct, digits) for metric, pct, digits in ABLATION_METRICS]
        lines.append(f'| {row.label} | {row.msn} | {row.sv} | {row.scg} | {row.hcf} | '
                     + ' | '.join(cells) + f' | {_cell(stats["dRR_vs_full"], True, 1)} |')
    return '\n'.join(lines).strip() + '\n'


def run_ablations(*, pairs_per_category: int, seeds: Sequence[int] = ABLATION_SEEDS,
                  device: str = 'auto', output: str | None = None,
                  markdown: str | None = None, base: RegistrationConfig | None = None,
                  scenarios: Sequence[str] = SCENARIOS,
                  difficulties: Sequence[str] = DIFFICULTIES, progress: bool = True,
                  command: str = '') -> dict:
    """The Table-5-shaped ablation over `seeds`; writes JSON / markdown (with `command`, the
    source commit and the machine), prints the table."""
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f'seeds: need distinct suite seeds, got {seeds}')
    if pairs_per_category < 1:
        raise ValueError(f'pairs_per_category: must be >= 1, got {pairs_per_category}')
    start = time.perf_counter()
    rows = ablation_rows(base)
    per_seed: dict[str, dict[int, dict]] = {row.label: {} for row in rows}
    records: list[PairRecord] = []
    for seed in seeds:
        suite = make_suite(pairs_per_category, seed=suite_seed(seed), scenarios=scenarios,
                           difficulties=difficulties, progress=progress)
        for row in rows:
            method = Registrar(replace(row.config, seed=seed), device=device)
            name = f'{row.label} [seed {seed}]'
            LOGGER.info('ablations: %s', name)
            mine = evaluate_method(method, suite, method_name=name, progress=progress)
            per_seed[row.label][seed] = summarize_records(mine)[name]['overall']
            records += mine
    aggregate = aggregate_ablations(per_seed)
    wall = time.perf_counter() - start
    pairs = len(scenarios) * len(difficulties) * pairs_per_category
    table = ablation_markdown(rows, aggregate, seeds=seeds, pairs=pairs,
                              title=f'vrhcf bench --ablations (base {rows[0].config.name}, '
                                    f'wall {wall:.0f} s)')
    footer, made = provenance(command)
    table += footer
    report = {
        **made,
        'base_preset': rows[0].config.name, 'seeds': seeds,
        'suite_seeds': [suite_seed(s) for s in seeds], 'pairs_per_seed': pairs,
        'rows': [{k: v for k, v in asdict(row).items() if k != 'config'} for row in rows],
        'aggregate': aggregate,
        'per_seed': {label: {str(s): stats for s, stats in seeds_.items()}
                     for label, seeds_ in per_seed.items()},
        'records': [asdict(r) for r in records], 'wall_time_s': wall,
        'machine': machine_record(),
    }
    save_report(report, table, output=output, markdown=markdown)
    return report
