"""Evaluation harness: `vrhcf eval` (one method on a dataset) and `vrhcf bench` (the fixed suite).

Metrics follow the paper's appendix: RE (geodesic, deg) and TE (m) against the ground truth,
RR (RE < 15 deg and TE < 0.3 m), IR (share of the final, filtered correspondences within 0.1 m
under the ground truth), FMR (share of pairs whose raw feature matches have IR > 0.05), plus the
runtime split into feature / pose / total as in the paper's runtime table. RE / TE / RR are also
kept for the pose before ICP (`transformation_before_refine`; a method without one counts its
final pose), so that the global registration and the refinement can be told apart.
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
import json
import logging
import math
from pathlib import Path
import sys
import time

import numpy as np

from vrhcf_core.eval.confidence_fit import plot_reliability
from vrhcf_core.eval.metrics import (
    inlier_ratio,
    registration_success,
    rotation_error_deg,
    translation_error_m,
)
from vrhcf_core.kernels import machine_record, machine_summary, source_commit

__all__ = ['PairRecord', 'evaluate_method', 'markdown_table', 'plot_records', 'provenance',
           'save_report', 'summarize_records', 'write_report']

LOGGER = logging.getLogger(__name__)
IR_THRESHOLD_M = 0.1
FMR_TAU = 0.05


@dataclass
class PairRecord:
    method: str
    pair: str
    category: str
    re_deg: float
    te_m: float
    success: bool
    inlier_ratio: float  # final (filtered) correspondences, under the ground truth
    match_inlier_ratio: float  # raw feature matches, under the ground truth (FMR input)
    converged: bool
    num_correspondences: int
    time_feature_s: float
    time_pose_s: float
    time_total_s: float
    error: str = ''
    re_before_deg: float = math.inf  # the pose before ICP refinement (or the final pose)
    te_before_m: float = math.inf
    success_before: bool = False
    confidence: float = 0.0  # the method's calibrated probability that the pose is right
    built: bool = True  # False: the pair itself could not be made (no method ran on it)


def _record(method_name: str, pair, result, T_gt: np.ndarray, elapsed: float) -> PairRecord:
    T = result.transformation
    T_before = getattr(result, 'transformation_before_refine', None)
    T_before = T if T_before is None else np.asarray(T_before)
    corr = result.correspondences
    src = result.source_keypoints[corr[:, 0]] if len(corr) else np.zeros((0, 3))
    tgt = result.target_keypoints[corr[:, 1]] if len(corr) else np.zeros((0, 3))
    kept = result.kept_mask if result.kept_mask is not None else np.ones(len(corr), bool)
    return PairRecord(
        method=method_name, pair=pair.name, category=pair.category,
        re_deg=float(rotation_error_deg(T[:3, :3], T_gt[:3, :3])),
        te_m=float(translation_error_m(T[:3, 3], T_gt[:3, 3])),
        success=bool(registration_success(T, T_gt)),
        inlier_ratio=float(inlier_ratio(src[kept], tgt[kept], T_gt, threshold_m=IR_THRESHOLD_M)),
        match_inlier_ratio=float(inlier_ratio(src, tgt, T_gt, threshold_m=IR_THRESHOLD_M)),
        converged=bool(result.converged), num_correspondences=int(result.num_correspondences),
        time_feature_s=float(result.timings.get('feature_total', 0.0)),
        time_pose_s=float(result.timings.get('pose_total', 0.0)),
        time_total_s=float(result.timings.get('total', elapsed)),
        re_before_deg=float(rotation_error_deg(T_before[:3, :3], T_gt[:3, :3])),
        te_before_m=float(translation_error_m(T_before[:3, 3], T_gt[:3, 3])),
        success_before=bool(registration_success(T_before, T_gt)),
        confidence=float(getattr(result, 'confidence', 0.0)))


def evaluate_method(method, pairs: Sequence, *, method_name: str,
                    progress: bool = True) -> list[PairRecord]:
    """Run `method.register` on every pair; a pair that fails to register is a failure record
    (with its error), never an abort of the whole evaluation. A pair that cannot be made or
    loaded (a scan pair generator that reaches no pair in its overlap range, a broken file) is
    recorded with ``built=False``: no method ran on it, so `summarize_records` leaves it out of
    every figure and counts it as not built."""
    from tqdm import tqdm

    records = []
    for pair in tqdm(pairs, desc=method_name, disable=not progress, file=sys.stderr,
                     leave=False):
        start = time.perf_counter()
        try:
            source, target = pair.load()
        except (ValueError, RuntimeError) as exc:  # the dataset's failure, not the method's
            LOGGER.warning("pair %s not built, left out of %s's figures: %s", pair.name,
                           method_name, exc)
            records.append(PairRecord(method_name, pair.name, pair.category, math.inf, math.inf,
                                      False, 0.0, 0.0, False, 0, 0.0, 0.0,
                                      time.perf_counter() - start, error=str(exc), built=False))
            continue
        try:
            result = method.register(source, target)
        except (ValueError, RuntimeError) as exc:
            LOGGER.warning('%s on %s failed: %s', method_name, pair.name, exc)
            records.append(PairRecord(method_name, pair.name, pair.category, math.inf, math.inf,
                                      False, 0.0, 0.0, False, 0, 0.0, 0.0,
                                      time.perf_counter() - start, error=str(exc)))
            continue
        records.append(_record(method_name, pair, result, pair.T_target_source,
                               time.perf_counter() - start))
    return records


def _stats(records: Sequence[PairRecord]) -> dict:
    not_built = [r for r in records if not r.built]
    records = [r for r in records if r.built]
    n = len(records)
    ok = [r for r in records if r.success]
    ok_before = [r for r in records if r.success_before]
    def mean(values):
        return float(np.mean(values)) if len(values) else float('nan')

    return {
        'pairs': n,
        'RR': len(ok) / n if n else float('nan'),
        'RE_deg': mean([r.re_deg for r in ok]),  # over successful pairs, as the paper
        'TE_m': mean([r.te_m for r in ok]),
        'RR_before': len(ok_before) / n if n else float('nan'),  # the pose before ICP
        'RE_before_deg': mean([r.re_before_deg for r in ok_before]),
        'TE_before_m': mean([r.te_before_m for r in ok_before]),
        'IR': mean([r.inlier_ratio for r in records]),
        'FMR': mean([float(r.match_inlier_ratio > FMR_TAU) for r in records]),
        'time_feature_s': mean([r.time_feature_s for r in records]),
        'time_pose_s': mean([r.time_pose_s for r in records]),
        'time_total_s': mean([r.time_total_s for r in records]),
        'time_total_median_s': float(np.median([r.time_total_s for r in records])) if n
        else float('nan'),
        'errors': sum(1 for r in records if r.error),
        'not_built': len(not_built),  # pairs that could not be made: in no figure above
        # the verdict: accepted results that are right, as a share of the right ones (the
        # issue's '>= 0.9 x RR'), and wrong results accepted, as a share of all pairs
        'accepted': mean([float(r.converged) for r in records]),
        'accepted_correct_share': (sum(r.converged and r.success for r in records) / len(ok)
                                   if ok else float('nan')),
        'wrong_accepted': (sum(r.converged and not r.success for r in records) / n if n
                           else float('nan')),
        'brier': mean([(r.confidence - float(r.success)) ** 2 for r in records]),
    }


def summarize_records(records: Iterable[PairRecord]) -> dict:
    """{method: {category: stats, ..., 'overall': stats}}."""
    records = list(records)
    summary: dict = {}
    for method in dict.fromkeys(r.method for r in records):
        mine = [r for r in records if r.method == method]
        per = {cat: _stats([r for r in mine if r.category == cat])
               for cat in sorted({r.category for r in mine})}
        per['overall'] = _stats(mine)
        summary[method] = per
    return summary


def _fmt(value: float, pct: bool = False, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return '-'
    return f'{100 * value:.1f}' if pct else f'{value:.{digits}f}'


def markdown_table(summary: dict, *, title: str = '') -> str:
    """Tables shaped like the paper's: per category RR / IR / FMR / RE / TE, then runtime."""
    categories = sorted({c for per in summary.values() for c in per if c != 'overall'})
    lines = [f'### {title}' if title else '', '']
    header = '| method | ' + ' | '.join(f'{c} RR %' for c in categories) + \
        ' | overall RR % | IR % | FMR % | RE deg | TE m |'
    lines += [header, '|' + '---|' * (header.count('|') - 1)]
    for method, per in summary.items():
        cells = [_fmt(per.get(c, {}).get('RR', float('nan')), pct=True) for c in categories]
        o = per['overall']
        lines.append(f'| {method} | ' + ' | '.join(cells) +
                     f' | {_fmt(o["RR"], True)} | {_fmt(o["IR"], True)} | '
                     f'{_fmt(o["FMR"], True)} | {_fmt(o["RE_deg"])} | '
                     f'{_fmt(o["TE_m"], digits=3)} |')
    lines += ['', '| method | RR % | accepted % | accepted & right / right % | wrong accepted % '
              '(of all) | Brier |', '|---|---|---|---|---|---|']
    for method, per in summary.items():
        o = per['overall']
        lines.append(f'| {method} | {_fmt(o["RR"], True)} | {_fmt(o["accepted"], True)} | '
                     f'{_fmt(o["accepted_correct_share"], True)} | '
                     f'{_fmt(o["wrong_accepted"], True)} | {_fmt(o["brier"], digits=3)} |')
    lines += ['', '| method | feature s | pose s | total s (mean) | total s (median) |',
              '|---|---|---|---|---|']
    for method, per in summary.items():
        o = per['overall']
        lines.append(f'| {method} | {_fmt(o["time_feature_s"], digits=3)} | '
                     f'{_fmt(o["time_pose_s"], digits=3)} | {_fmt(o["time_total_s"], digits=3)} '
                     f'| {_fmt(o["time_total_median_s"], digits=3)} |')
    unbuilt = {method: per['overall'].get('not_built', 0) for method, per in summary.items()}
    if any(unbuilt.values()):
        lines += ['', 'Pairs not built (the generator reached no pair in its overlap range, or '
                  'a file did not load), left out of every figure above: ' +
                  ', '.join(f'{method} {count}' for method, count in unbuilt.items()) + '.']
    return '\n'.join(lines).strip() + '\n'


def plot_records(records: Sequence[PairRecord], directory) -> list[Path]:
    """RE and TE CDFs per method, runtime bars (feature / pose) and the confidence reliability
    diagram (predicted vs observed success), as PNG files."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    records = [r for r in records if r.built]  # as every figure: pairs that were made
    methods = list(dict.fromkeys(r.method for r in records))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, key, limit, unit, threshold in ((axes[0], 're_deg', 30.0, 'deg', 15.0),
                                            (axes[1], 'te_m', 1.0, 'm', 0.3)):
        for method in methods:
            values = np.sort([min(getattr(r, key), limit * 10) for r in records
                              if r.method == method])
            if len(values):
                ax.step(values, np.arange(1, len(values) + 1) / len(values), where='post',
                        label=method)
        ax.axvline(threshold, color='k', ls='--', lw=0.8)
        ax.set_xlim(0, limit)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel(f'{key.split("_")[0].upper()} ({unit})')
        ax.set_ylabel('share of pairs')
        ax.grid(alpha=0.3)
        ax.set_title(f'{key.split("_")[0].upper()} CDF (dashed: RR threshold)')
    axes[1].legend(fontsize=8, loc='lower right')
    fig.tight_layout()
    cdf = directory / 'error_cdf.png'
    fig.savefig(cdf, dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(methods)), 4.5))
    feature = [np.mean([r.time_feature_s for r in records if r.method == m]) for m in methods]
    pose = [np.mean([r.time_pose_s for r in records if r.method == m]) for m in methods]
    total = [np.mean([r.time_total_s for r in records if r.method == m]) for m in methods]
    x = np.arange(len(methods))
    ax.bar(x, feature, label='feature')
    ax.bar(x, pose, bottom=feature, label='pose')
    ax.scatter(x, total, color='k', marker='_', s=400, label='total', zorder=3)
    ax.set_xticks(x, methods, rotation=30, ha='right')
    ax.set_ylabel('seconds per pair (mean)')
    ax.set_title('runtime per pair on this machine')
    ax.legend()
    ax.grid(axis='y', alpha=0.3)
    fig.tight_layout()
    bars = directory / 'runtime.png'
    fig.savefig(bars, dpi=110)
    plt.close(fig)
    groups = {m: (np.array([r.confidence for r in records if r.method == m]),
                  np.array([r.success for r in records if r.method == m])) for m in methods}
    reliability = plot_reliability(groups, directory / 'reliability.png')
    return [cdf, bars, reliability]


def provenance(command: str = '') -> tuple[str, dict]:
    """What an archived report says of how it was made: the markdown footer (the command, the
    source commit, the machine) and the command and commit as JSON fields."""
    commit = source_commit()
    footer = ((f'\nCommand: `{command}`\n' if command else '') + f'\nCommit: {commit}\n'
              + f'\nMachine: {machine_summary()}\n')
    return footer, {'command': command, 'commit': commit}


def save_report(report: dict, table: str, *, output: str | None, markdown: str | None,
                compact: bool = False) -> None:
    """Write `report` as JSON to `output` (compact: no indentation) and `table` to `markdown`
    (either may be None; folders are made), then print the table."""
    json_text = (json.dumps(report, separators=(',', ':'), default=float) if compact
                 else json.dumps(report, indent=2, default=float)) + '\n'
    for path, text in ((output, json_text), (markdown, table)):
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            Path(path).write_text(text, encoding='utf-8')
    print(table)


def write_report(records: Sequence[PairRecord], *, output: str | None = None,
                 markdown: str | None = None, plots: str | None = None,
                 title: str = '', extra: dict | None = None) -> dict:
    summary = summarize_records(records)
    report = {'summary': summary, 'records': [asdict(r) for r in records],
              'machine': machine_record(), **(extra or {})}
    # times mean little without the CPU they ran on: every table names it
    table = markdown_table(summary, title=title) + f'\nMachine: {machine_summary()}\n'
    if plots and records:
        plot_records(records, plots)
    save_report(report, table, output=output, markdown=markdown)
    return report
