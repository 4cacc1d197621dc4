"""`vrhcf fit-confidence`: fit the confidence model of a preset and report its calibration.

Registers calibration pairs with the preset (simulated pairs of every scenario and overlap level,
plus real-scan-derived pairs of the training split when `--real` is given; all disjoint from the
bench suite, the training rooms and the held-out scans), fits the logistic model on the
registrations' evidence and writes it as JSON with its provenance, the reliability plot and the
operating table (RR share kept and false accepts per min_confidence).
"""
from __future__ import annotations

from dataclasses import replace
import json
from pathlib import Path
import sys
import time

import numpy as np

from vrhcf_core.config import RegistrationConfig
from vrhcf_core.eval.bench import SimulatedPair
from vrhcf_core.eval.confidence_fit import (
    collect_samples,
    fit_confidence,
    operating_table,
    plot_reliability,
    predict,
    reliability_table,
    summarize_calibration,
)
from vrhcf_core.registrar import Registrar
from vrhcf_core.scoring import confidence_model_path

__all__ = ['add_arguments', 'run']

CALIBRATION_SEED = 700_000  # rooms 700000+: disjoint from training (1000+), val (900000+), bench
SCENARIOS = ('kinect-lidar', 'kinect-sfm')


def add_arguments(parser) -> None:
    parser.add_argument('--preset', default='fast')
    parser.add_argument('--weights', default=None, help='3DCCN weights (default: shipped)')
    parser.add_argument('--device', default='auto')
    parser.add_argument('--sim-pairs', type=int, default=120,
                        help='simulated calibration pairs (half of them partial overlap)')
    parser.add_argument('--sim-root', action='append', default=None,
                        help='read simulated pairs written by `vrhcf simulate` here instead of '
                             'simulating --sim-pairs now (repeatable)')
    parser.add_argument('--overlap', type=float, nargs=2, default=(0.1, 0.6),
                        metavar=('MIN', 'MAX'), help='overlap range of the partial pairs')
    parser.add_argument('--real', default=None,
                        help='folder of real scans: adds their training-split derived pairs')
    parser.add_argument('--real-seeds', type=int, default=3,
                        help='derived pairs per training scan and variant')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--l2', type=float, default=1.0, help='L2 penalty of the logistic fit')
    parser.add_argument('--output', default=None,
                        help='model JSON (default: the shipped vrhcf_core/weights/'
                             '<preset>_confidence.json)')
    parser.add_argument('--report', default='confidence_report',
                        help='folder for samples, reliability plot and tables')


def _sim_pairs(count: int, *, seed: int, overlap: tuple[float, float]) -> list:
    from vrhcf_core.sim import make_pair

    pairs = []
    for i in range(count):
        scenario = SCENARIOS[i % 2]
        difficulty = ('easy', 'hard')[(i // 2) % 2]
        partial = i % 4 >= 2  # every other scenario/difficulty block is a partial-overlap pair
        kwargs = {'overlap': tuple(overlap)} if partial else {}
        room = CALIBRATION_SEED + 1000 * seed + i
        for retry in range(10):
            try:
                pair = make_pair(room + 100_003 * retry, scenario=scenario,
                                 difficulty=difficulty, **kwargs)
                break
            except RuntimeError:
                pair = None
        if pair is None:
            continue
        tag = 'partial' if partial else 'full'
        category = f'sim/{scenario}/{tag}'
        pairs.append(SimulatedPair(f'{category}/{room}', category, pair.source, pair.target,
                                   np.asarray(pair.T_target_source, dtype=np.float64)))
    return pairs


def _real_pairs(root: str, *, pairs_per_scan: int, seed: int,
                overlap: tuple[float, float]) -> list:
    """Pairs derived from the training split of the scans (never the held-out scans)."""
    from vrhcf_core.eval.scans import ScanDataset

    return list(ScanDataset(root, split='train', pairs_per_scan=pairs_per_scan,
                            seed=CALIBRATION_SEED + seed, overlap=overlap))


def run(args) -> int:
    start = time.perf_counter()
    config = RegistrationConfig.preset(args.preset)
    # the fit reads evidence, not the verdict: accept everything so no result is cut short
    config = replace(config, acceptance=replace(config.acceptance, min_confidence=0.0))
    registrar = Registrar(config, device=args.device, weights=args.weights)
    if args.sim_root:
        from vrhcf_core.eval.datasets import ThreeDCSRDataset

        pairs = [pair for root in args.sim_root for pair in ThreeDCSRDataset(root)]
    else:
        pairs = _sim_pairs(args.sim_pairs, seed=args.seed, overlap=tuple(args.overlap))
    if args.real:
        pairs += _real_pairs(args.real, pairs_per_scan=args.real_seeds, seed=args.seed,
                             overlap=tuple(args.overlap))
    print(f'fit-confidence: registering {len(pairs)} pairs with {args.preset!r}',
          file=sys.stderr)
    samples = collect_samples(registrar, pairs)
    report = Path(args.report)
    report.mkdir(parents=True, exist_ok=True)
    provenance = {
        'command': (f'vrhcf fit-confidence --preset {args.preset} --sim-pairs {args.sim_pairs} '
                    f'--overlap {args.overlap[0]} {args.overlap[1]} --seed {args.seed} '
                    f'--l2 {args.l2}'
                    + (f' --real SCANS_DIR --real-seeds {args.real_seeds}' if args.real else '')
                    + ''.join(f' --sim-root {Path(r).name}' for r in args.sim_root or [])),
        'weights': args.weights or f'shipped {config.weights_preset or config.name}',
        'pairs': len(samples),
        'success_rate': float(np.mean([s.success for s in samples])) if samples else 0.0,
        'categories': sorted({s.category for s in samples}),
        'calibration_rooms': f'{CALIBRATION_SEED + 1000 * args.seed}+',
    }
    model = fit_confidence(samples, l2=args.l2, provenance=provenance)
    predicted = predict(model, samples)
    success = np.array([s.success for s in samples])
    calibration = summarize_calibration(predicted, success)
    table = operating_table(predicted, success)
    model = replace(model, provenance={**provenance, 'fit': calibration,
                                       'wall_time_s': round(time.perf_counter() - start, 1)})
    output = Path(args.output) if args.output else confidence_model_path(args.preset)
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(model.to_json(), encoding='utf-8')
    groups = {'all': (predicted, success)}
    for prefix in sorted({s.category.split('/')[0] + '/' + s.category.split('/')[-1]
                          for s in samples}):
        sel = np.array([s.category.startswith(prefix.split('/')[0])
                        and s.category.endswith(prefix.split('/')[-1]) for s in samples])
        if sel.sum() >= 5:
            groups[prefix] = (predicted[sel], success[sel])
    plot_reliability(groups, report / 'reliability.png')
    (report / 'samples.json').write_text(json.dumps(
        [{'pair': s.pair, 'category': s.category, 'success': s.success,
          'confidence': float(p), 'features': s.features}
         for s, p in zip(samples, predicted)], indent=1), encoding='utf-8')
    summary = {'model': str(output), 'calibration': calibration,
               'reliability': reliability_table(predicted, success), 'operating': table}
    (report / 'fit.json').write_text(json.dumps(summary, indent=2), encoding='utf-8')
    print(json.dumps(summary, indent=2))
    return 0
