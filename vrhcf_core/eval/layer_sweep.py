"""`vrhcf bench --layer-sweep`: how many HCF layers the paper's G^L -> pose needs.

The paper's HCF keeps the top ``keep_ratio`` (80 %) of the correspondences per layer and hands
the last layer's set G^L to a weighted SVD (or RANSAC). Each layer drops only the bottom 20 %, so
G^L holds ``ceil(0.8^L * C)`` of the C correspondences: a plain SVD on it is right only once G^L
is mostly inliers, which takes more layers the more outliers there are. This sweep measures the
pose from G^L for L = 1 .. 15, by SVD and by RANSAC, on

- synthetic correspondences (`outlier_correspondences`: inliers with 1-2 cm noise among
  outliers uniform in a 4 m cube), at 90 % and 95 % outliers, with C = 2000 and C = 5000 (the
  `paper` preset's 5000 keypoints give 5000 SCG correspondences);
- simulated cross-source pairs (the bench's scenarios and difficulties, on a suite seed of their
  own, disjoint from the standard `vrhcf bench` suite);
- optionally (``--scans ROOT``) pairs made from the training split of real scans (the held-out
  scans stay held out: `vrhcf_core/eval/scans.py`).

The pairs' correspondences are SCG matches of the shipped `fast` network (the `paper` network
has no shipped weights), computed once per pair; every L then filters the same correspondences.
Reference rows: RANSAC over all correspondences (no layers) and the consensus extension
(``filtering.method='hcf'``, the `fast` preset's filter) into weighted SVD.

Errors are before ICP (the paper's pipeline has none). RR: RE <= 15 deg and TE <= 0.3 m.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
import logging
import time

import numpy as np

from vrhcf_core.config import FilterConfig, PoseConfig, RegistrationConfig
from vrhcf_core.eval.evaluation import provenance, save_report
from vrhcf_core.eval.metrics import inlier_ratio, pair_record
from vrhcf_core.filtering import filter_from_config, hierarchical_layers
from vrhcf_core.kernels import machine_record
from vrhcf_core.pose import ransac_pose, weighted_svd
from vrhcf_core.transforms import apply_transform, random_transform

__all__ = ['LAYERS', 'SYNTHETIC_SETTINGS', 'SWEEP_SUITE_SEED', 'SweepCase', 'layer_sets',
           'outlier_correspondences', 'pair_cases', 'run_layer_sweep', 'summarize_sweep',
           'sweep_case', 'sweep_markdown', 'synthetic_cases']

LOGGER = logging.getLogger(__name__)
LAYERS = tuple(range(1, 16))
SYNTHETIC_SETTINGS = ((2000, 0.90), (2000, 0.95), (5000, 0.95))  # (C, outlier fraction)
SWEEP_SUITE_SEED = 31_337  # simulated pairs of the sweep; not the standard bench suite's seed


def outlier_correspondences(rng: np.random.Generator, count: int = 2000,
                            outlier_fraction: float = 0.95, noise_m=(0.01, 0.02),
                            box_m: float = 4.0):
    """``(source (C, 3), target (C, 3), is_inlier (C,), T_target_source (4, 4))``: inliers with
    1-2 cm noise, outliers uniform in a ``box_m`` cube around the target, shuffled."""
    T = random_transform(rng, max_angle_deg=180.0, max_translation_m=2.0)
    num_inliers = int(round(count * (1.0 - outlier_fraction)))
    source = rng.uniform(-box_m / 2, box_m / 2, (count, 3))
    target = apply_transform(source, T)
    sigma = rng.uniform(noise_m[0], noise_m[1], (num_inliers, 1)) / np.sqrt(3.0)
    target[:num_inliers] += rng.normal(size=(num_inliers, 3)) * sigma
    target[num_inliers:] = rng.uniform(-box_m / 2, box_m / 2, (count - num_inliers, 3)) + T[:3, 3]
    is_inlier = np.zeros(count, dtype=bool)
    is_inlier[:num_inliers] = True
    perm = rng.permutation(count)
    return source[perm], target[perm], is_inlier[perm], T


def layer_sets(source: np.ndarray, target: np.ndarray, *, num_layers: int,
               keep_ratio: float = 0.8, sigma_d_m: float = 0.1,
               min_keep: int = 10) -> list[np.ndarray]:
    """``[G^1, ..., G^num_layers]``: indices (n_l,) ascending into the correspondences (C, 3).

    One pass: layer l + 1 is one layer of `hierarchical_layers` on G^l (the compatibility of a
    subset is the subset of the compatibility), so G^L equals
    ``hierarchical_layers(..., num_layers=L)`` at the cost of a single L = num_layers run."""
    sets, current = [], np.arange(len(source))
    for _ in range(num_layers):
        step = hierarchical_layers(source[current], target[current], num_layers=1,
                                   keep_ratio=keep_ratio, sigma_d_m=sigma_d_m, min_keep=min_keep)
        current = current[step]
        sets.append(current)
    return sets


@dataclass(frozen=True)
class SweepCase:
    """One set of putative correspondences ``source[i] <-> target[i]`` (C, 3) with its truth."""

    name: str
    category: str
    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray


def synthetic_cases(seeds: Sequence[int],
                    settings: Sequence[tuple[int, float]] = SYNTHETIC_SETTINGS
                    ) -> list[SweepCase]:
    cases = []
    for count, outliers in settings:
        category = f'synthetic C={count} {round(100 * outliers)} % outliers'
        for seed in seeds:
            rng = np.random.default_rng([int(seed), count, round(1000 * outliers)])
            source, target, _, T = outlier_correspondences(rng, count=count,
                                                           outlier_fraction=outliers)
            cases.append(SweepCase(f'{category}/{seed}', category, source, target, T))
    return cases


def pair_cases(pairs: Sequence, config: RegistrationConfig, *,
               device: str = 'auto') -> list[SweepCase]:
    """The SCG (or `config.matching`) correspondences of each pair (`PairLike`) under
    `config`'s descriptor, matched once."""
    from vrhcf_core.matching import match_from_config
    from vrhcf_core.registrar import Registrar

    registrar = Registrar(config, device=device)
    cases = []
    for pair in pairs:
        source_cloud, target_cloud = pair.load()
        source = registrar.describe(source_cloud, side='source')
        target = registrar.describe(target_cloud, side='target')
        if min(len(source.keypoints), len(target.keypoints)) == 0:
            LOGGER.warning('layer sweep: %s has no keypoints; left out', pair.name)
            continue
        matches, _ = match_from_config(source.descriptors, target.descriptors, config.matching,
                                       device=registrar.device)
        cases.append(SweepCase(pair.name, pair.category,
                               np.asarray(source.keypoints[matches[:, 0]], np.float64),
                               np.asarray(target.keypoints[matches[:, 1]], np.float64),
                               np.asarray(pair.T_target_source, np.float64)))
    return cases


def _errors(T: np.ndarray | None, T_gt: np.ndarray) -> dict:
    if T is None:  # no pose: fewer than 3 correspondences or degenerate
        return {'re_deg': None, 'te_m': None, 'success': False}
    return pair_record(T, T_gt)  # re_deg, te_m, success (RE <= 15 deg and TE <= 0.3 m)


def _svd(source, target, weights=None) -> np.ndarray | None:
    try:
        return weighted_svd(source, target, weights)
    except ValueError:
        return None


def _ransac(source, target, pose: PoseConfig, seed: int) -> np.ndarray | None:
    if len(source) < 3:
        return None
    T, _ = ransac_pose(source, target, max_correspondence_distance=pose.inlier_threshold_m,
                       max_iterations=pose.ransac_max_iterations,
                       confidence=pose.ransac_confidence, seed=seed)
    return T


def sweep_case(case: SweepCase, *, layers: Sequence[int] = LAYERS,
               filtering: FilterConfig | None = None, pose: PoseConfig | None = None,
               seed: int = 0) -> dict:
    """Per L: |G^L|, its inlier ratio under the truth, and the errors of SVD and RANSAC on it;
    plus the references 'ransac_all' (no layers) and 'consensus' ('hcf' into weighted SVD).
    `filtering` gives keep_ratio, sigma_d_m, min_keep and the consensus step's options (default
    the `fast` preset's), `pose` RANSAC's threshold and iterations."""
    filtering = filtering or RegistrationConfig.preset('fast').filtering
    pose = pose or PoseConfig()
    source, target, T_gt = case.source, case.target, case.T_target_source
    sets = layer_sets(source, target, num_layers=max(layers), keep_ratio=filtering.keep_ratio,
                      sigma_d_m=filtering.sigma_d_m, min_keep=filtering.min_keep)
    per_layer = {}
    for L in layers:
        keep = sets[L - 1]
        per_layer[str(L)] = {
            'size': int(keep.size),
            'ir': inlier_ratio(source[keep], target[keep], T_gt),
            'svd': _errors(_svd(source[keep], target[keep]), T_gt),
            'ransac': _errors(_ransac(source[keep], target[keep], pose, seed), T_gt),
        }
    keep, weights = filter_from_config(source, target, replace(filtering, method='hcf'))
    return {
        'name': case.name, 'category': case.category, 'correspondences': int(len(source)),
        'ir': inlier_ratio(source, target, T_gt), 'layers': per_layer,
        'ransac_all': _errors(_ransac(source, target, pose, seed), T_gt),
        'consensus': {'size': int(keep.size),
                      'ir': inlier_ratio(source[keep], target[keep], T_gt),
                      'svd': _errors(_svd(source[keep], target[keep], weights), T_gt)},
    }


def _median(values: Sequence[float | None]) -> float | None:
    """Median with a missing pose counted as infinitely wrong; None where that is the median."""
    value = float(np.median([np.inf if v is None else v for v in values]))
    return value if np.isfinite(value) else None


def _stats(errors: Sequence[dict]) -> dict:
    return {'rr': float(np.mean([e['success'] for e in errors])),
            'median_re_deg': _median([e['re_deg'] for e in errors]),
            'median_te_m': _median([e['te_m'] for e in errors])}


def summarize_sweep(results: Sequence[dict]) -> dict:
    """{category: {'cases', 'correspondences', 'ir', 'layers': {L: ...}, 'ransac_all',
    'consensus'}}: RR and median RE / TE over the category's cases, mean |G^L| and IR."""
    summary = {}
    for category in dict.fromkeys(r['category'] for r in results):
        mine = [r for r in results if r['category'] == category]
        layers = {}
        for L in mine[0]['layers']:
            rows = [r['layers'][L] for r in mine]
            layers[L] = {'size': float(np.mean([x['size'] for x in rows])),
                         'ir': float(np.mean([x['ir'] for x in rows])),
                         'svd': _stats([x['svd'] for x in rows]),
                         'ransac': _stats([x['ransac'] for x in rows])}
        summary[category] = {
            'cases': len(mine),
            'correspondences': float(np.mean([r['correspondences'] for r in mine])),
            'ir': float(np.mean([r['ir'] for r in mine])), 'layers': layers,
            'ransac_all': _stats([r['ransac_all'] for r in mine]),
            'consensus': {'size': float(np.mean([r['consensus']['size'] for r in mine])),
                          'ir': float(np.mean([r['consensus']['ir'] for r in mine])),
                          'svd': _stats([r['consensus']['svd'] for r in mine])}}
    return summary


def _cells(stats: dict) -> str:
    if stats['median_re_deg'] is None or stats['median_te_m'] is None:
        return f'{100 * stats["rr"]:.0f} | -'
    return (f'{100 * stats["rr"]:.0f} | {stats["median_re_deg"]:.2f} / '
            f'{stats["median_te_m"]:.3f}')


def sweep_markdown(summary: dict, *, title: str = '') -> str:
    lines = [f'### {title}' if title else '', '',
             'G^L: the survivors of L layers keeping 80 % each; pose by plain SVD or RANSAC on '
             'G^L, before ICP. RR %: RE <= 15 deg and TE <= 0.3 m; RE / TE: medians over the '
             'cases (deg / m); IR: share of the set within 0.1 m under the truth.', '']
    for category, block in summary.items():
        lines += [f'**{category}** ({block["cases"]} cases, {block["correspondences"]:.0f} '
                  f'correspondences, IR {100 * block["ir"]:.1f} %)', '',
                  '| L | G^L size | G^L IR % | SVD RR % | SVD RE / TE | RANSAC RR % '
                  '| RANSAC RE / TE |', '|---|---|---|---|---|---|---|']
        for L, row in block['layers'].items():
            lines.append(f'| {L} | {row["size"]:.0f} | {100 * row["ir"]:.1f} | '
                         f'{_cells(row["svd"])} | {_cells(row["ransac"])} |')
        consensus = block['consensus']
        lines += [f'| RANSAC on all (no layers) | {block["correspondences"]:.0f} | '
                  f'{100 * block["ir"]:.1f} | | | {_cells(block["ransac_all"])} |',
                  f'| consensus extension (hcf) -> weighted SVD | {consensus["size"]:.0f} | '
                  f'{100 * consensus["ir"]:.1f} | {_cells(consensus["svd"])} | | |', '']
    return '\n'.join(lines).strip() + '\n'


def run_layer_sweep(*, synthetic_seeds: Sequence[int] = (0, 1, 2),
                    settings: Sequence[tuple[int, float]] = SYNTHETIC_SETTINGS,
                    pairs_per_category: int = 3, scans_root: str | None = None,
                    scan_pairs: int = 2, layers: Sequence[int] = LAYERS,
                    correspondence_preset: str = 'fast', device: str = 'auto',
                    output: str | None = None, markdown: str | None = None,
                    command: str = '', progress: bool = True) -> dict:
    """The sweep (module docstring); writes JSON / markdown, prints the table."""
    from vrhcf_core.eval.bench import make_suite

    layers = sorted({int(L) for L in layers})
    if not layers or layers[0] < 1:
        raise ValueError(f'layers: need values >= 1, got {layers}')
    start = time.perf_counter()
    config = RegistrationConfig.preset(correspondence_preset)
    cases = synthetic_cases(synthetic_seeds, settings)
    if pairs_per_category > 0:
        suite = make_suite(pairs_per_category, seed=SWEEP_SUITE_SEED, progress=progress)
        cases += pair_cases(suite, config, device=device)
    if scans_root:
        from vrhcf_core.eval.scans import ScanDataset

        built = []
        for lazy in ScanDataset(scans_root, split='train', pairs_per_scan=scan_pairs, seed=0):
            try:
                built.append(lazy.build())
            except RuntimeError as exc:  # no pair of the scan has the overlap asked for
                LOGGER.warning('layer sweep: %s left out: %s', lazy.name, exc)
        cases += [replace(case, category='real scans (train split)')
                  for case in pair_cases(built, config, device=device)]
    results = []
    for index, case in enumerate(cases):
        results.append(sweep_case(case, layers=layers, filtering=config.filtering,
                                  pose=config.pose, seed=config.seed))
        if progress:
            LOGGER.info('layer sweep %d/%d: %s', index + 1, len(cases), case.name)
    # Pooled rows first: the simulated pairs of every scenario and difficulty together.
    simulated = [dict(r, category='simulated pairs (all)') for r in results
                 if not r['category'].startswith(('synthetic', 'real'))]
    summary = {**summarize_sweep(simulated), **summarize_sweep(results)}
    wall = time.perf_counter() - start
    footer, made = provenance(command)
    table = sweep_markdown(summary, title=f'vrhcf bench --layer-sweep (wall {wall:.0f} s)')
    table += footer
    report = {**made, 'layers': layers,
              'keep_ratio': config.filtering.keep_ratio,
              'correspondence_preset': correspondence_preset,
              'synthetic_seeds': [int(s) for s in synthetic_seeds],
              'synthetic_settings': [list(s) for s in settings],
              'suite_seed': SWEEP_SUITE_SEED, 'pairs_per_category': pairs_per_category,
              'scan_pairs': scan_pairs if scans_root else 0,
              'summary': summary, 'cases': results, 'wall_time_s': wall,
              'machine': machine_record()}
    save_report(report, table, output=output, markdown=markdown, compact=True)
    return report
