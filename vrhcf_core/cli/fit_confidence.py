"""`vrhcf fit-confidence`: fit the confidence model of a preset and report its calibration.

Registers calibration pairs with the preset (simulated pairs of every scenario and overlap level,
plus real-scan-derived pairs of the training split when `--real` is given; all disjoint from the
bench suite, the training rooms and the held-out scans), fits the logistic model on the
registrations' evidence and writes it as JSON with its provenance, the reliability plot and the
operating table (RR share kept and false accepts per min_confidence).

The shipped model is reproduced by the one command its provenance records, e.g.

    vrhcf fit-confidence --preset fast --simulate 7000 --sim-pairs 120 --real SCANS \
        --real-seeds 4 --overlap 0.1 0.6 --heldout-simulate 8000 --heldout-pairs 40

`--simulate SEED` writes the calibration pairs as `vrhcf simulate --seed SEED --difficulty
mixed` would (a quarter of `--sim-pairs` per scenario, full and partial overlap) under
`REPORT/calib/` and reads them back; `--heldout-simulate` does the same for pairs that no fit
and no choice of any setting has seen, and the provenance then carries their calibration
(Brier, ECE) beside the in-sample one. Registrations depend on the kernels this CPU chose
(bf16 or float32 network, fused or separate ReLU): the recorded command forces the ones this fit
ran on (`--kernels`), so on a CPU that runs those paths it reproduces the file bit for bit.
"""
from __future__ import annotations

from dataclasses import replace
import json
import os
from pathlib import Path
import shutil
import sys
import time

import numpy as np

from vrhcf_core import kernels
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
from vrhcf_core.eval.datasets import ThreeDCSRDataset
from vrhcf_core.eval.scans import ALL_VARIANTS, STREET_SCALE, VARIANTS
from vrhcf_core.kernels import cpu_info
from vrhcf_core.registrar import Registrar
from vrhcf_core.scoring import confidence_model_path

__all__ = ['add_arguments', 'run']

CALIBRATION_SEED = 700_000  # rooms 700000+: disjoint from training (1000+), val (900000+), bench
SCENARIOS = ('kinect-lidar', 'kinect-sfm')
REAL_SCALES = ('all', 'room', 'street')


def add_arguments(parser) -> None:
    parser.add_argument('--preset', default='fast')
    parser.add_argument('--set', action='append', default=[], metavar='STAGE.FIELD=VALUE',
                        dest='overrides',
                        help="a field over the preset's (repeatable), as `vrhcf register "
                             "--set`; `outdoor`'s model is fitted with "
                             'pose.structure_refine=false: its verdict judges the pose before '
                             'that polish')
    parser.add_argument('--weights', default=None, help='3DCCN weights (default: shipped)')
    parser.add_argument('--device', default='auto')
    parser.add_argument('--sim-pairs', type=int, default=120,
                        help='simulated calibration pairs (half of them partial overlap)')
    parser.add_argument('--sim-root', action='append', default=None,
                        help='read simulated pairs written by `vrhcf simulate` here instead of '
                             'simulating --sim-pairs now (repeatable)')
    parser.add_argument('--simulate', type=int, default=None, metavar='SEED',
                        help='write --sim-pairs pairs as `vrhcf simulate --seed SEED '
                             '--difficulty mixed` (per scenario, full and --overlap partial) '
                             'under REPORT/calib/ and calibrate on them')
    parser.add_argument('--heldout-simulate', type=int, default=None, metavar='SEED',
                        help='also write --heldout-pairs such pairs (another seed) and report '
                             "the fitted model's calibration on them")
    parser.add_argument('--heldout-pairs', type=int, default=40)
    parser.add_argument('--kernels', default=None, metavar='KERNEL=PATH,...',
                        help='force kernel paths as VRHCF_KERNELS does (the recorded command '
                             'carries the ones this fit ran on, so it reproduces the file)')
    parser.add_argument('--overlap', type=float, nargs=2, default=(0.1, 0.6),
                        metavar=('MIN', 'MAX'), help='overlap range of the partial pairs')
    parser.add_argument('--real', default=None,
                        help='folder of real scans: adds their training-split derived pairs')
    parser.add_argument('--real-seeds', type=int, default=3,
                        help='derived pairs per training scan and variant')
    parser.add_argument('--real-variants', default=','.join(VARIANTS),
                        help='comma-separated scan-pair variants of the real pairs (of '
                             f'{",".join(ALL_VARIANTS)}; rig: a side LiDAR against the roof scan)')
    parser.add_argument('--real-scale', choices=REAL_SCALES, default='all',
                        help='which real scans: all, room-sized ones only, or street-scale ones '
                             'only (the `outdoor` preset; vrhcf_core/eval/scans.py length_scale)')
    parser.add_argument('--heldout-real', type=int, default=0, metavar='PAIRS',
                        help='also register PAIRS pairs per held-out scan and variant of --real '
                             "(same variants and scale) and report the fitted model's "
                             'calibration on them')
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


def _simulated_roots(folder: Path, *, seed: int, pairs: int,
                     overlap: tuple[float, float]) -> list[Path]:
    """`vrhcf simulate --seed SEED --difficulty mixed [--overlap MIN MAX]` for both scenarios,
    full and partial overlap, ``pairs`` in all (a quarter each): the roots it wrote."""
    from vrhcf_core.sim.pairs import write_pairs

    roots = []
    for kind in ('full', 'partial'):
        for scenario in SCENARIOS:
            root = folder / f'{kind}_{scenario}'
            if root.exists():
                shutil.rmtree(root)  # never mix with an older run's pairs
            for index in range(max(1, pairs // 4)):
                write_pairs(root, scenario=scenario, num_pairs=1, seed=seed,
                            difficulty='mixed', start_index=index,
                            overlap=tuple(overlap) if kind == 'partial' else None)
            roots.append(root)
    return roots


def _command(args) -> str:
    """The command line that reproduces this fit (paths outside the repository as names)."""
    parts = [f'vrhcf fit-confidence --preset {args.preset}']
    parts += [f'--set {item}' for item in args.overrides]
    if args.weights:
        parts.append(f'--weights {Path(args.weights).name}')
    if args.simulate is not None:
        parts.append(f'--simulate {args.simulate} --sim-pairs {args.sim_pairs}')
    elif args.sim_root:
        parts += [f'--sim-root {Path(r).name}' for r in args.sim_root]
    else:
        parts.append(f'--sim-pairs {args.sim_pairs} --seed {args.seed}')
    if args.real:
        parts.append(f'--real SCANS --real-seeds {args.real_seeds}')
        if args.real_variants != ','.join(VARIANTS):
            parts.append(f'--real-variants {args.real_variants}')
        if args.real_scale != 'all':
            parts.append(f'--real-scale {args.real_scale}')
        if args.heldout_real:
            parts.append(f'--heldout-real {args.heldout_real}')
    parts.append(f'--overlap {args.overlap[0]:g} {args.overlap[1]:g} --l2 {args.l2:g}')
    if args.heldout_simulate is not None:
        parts.append(f'--heldout-simulate {args.heldout_simulate} '
                     f'--heldout-pairs {args.heldout_pairs}')
    return ' '.join(parts)


def _real_pairs(root: str, *, split: str, pairs_per_scan: int, seed: int,
                overlap: tuple[float, float], variants: str, scale: str) -> list:
    """Pairs derived from the `split` scans ('train' for the fit: never the held-out scans;
    'heldout' for the held-out report), of `variants`, of the scans at `scale` only."""
    from vrhcf_core.eval.scans import ScanDataset, length_scale, load_scan

    dataset = ScanDataset(root, split=split, variants=variants.split(','),
                          pairs_per_scan=pairs_per_scan, seed=CALIBRATION_SEED + seed,
                          overlap=overlap)
    if scale == 'all':
        return list(dataset)
    street = {path: length_scale(load_scan(path)) == STREET_SCALE for path in dataset.scans}
    return [pair for pair in dataset if street[pair.path] == (scale == 'street')]


def _write_samples(path: Path, samples: list, predicted: np.ndarray) -> None:
    """Every registration's pair, category, outcome, predicted confidence and features."""
    path.write_text(json.dumps(
        [{'pair': s.pair, 'category': s.category, 'success': s.success,
          'confidence': float(p), 'features': s.features}
         for s, p in zip(samples, predicted)], indent=1), encoding='utf-8')


def _heldout_figures(registrar, model, pairs: list, samples_path: Path) -> dict:
    """The fitted `model`'s calibration and operating table on `pairs`, which no fit or choice
    read (their samples written to `samples_path`)."""
    held = collect_samples(registrar, pairs)
    predicted = predict(model, held)
    success = np.array([s.success for s in held])
    _write_samples(samples_path, held, predicted)
    return {**summarize_calibration(predicted, success),
            'operating': operating_table(predicted, success)}


def run(args) -> int:
    start = time.perf_counter()
    if args.kernels:
        os.environ['VRHCF_KERNELS'] = args.kernels
    kernels.reset()  # the provenance lists the kernels this fit chose, no earlier ones
    config = RegistrationConfig.preset(args.preset).with_overrides(
        RegistrationConfig.parse_overrides(args.overrides))
    # the fit reads evidence, not the verdict: accept everything so no result is cut short
    config = replace(config, acceptance=replace(config.acceptance, min_confidence=0.0))
    registrar = Registrar(config, device=args.device, weights=args.weights)
    report = Path(args.report)
    report.mkdir(parents=True, exist_ok=True)
    sim_roots = args.sim_root or []
    if args.simulate is not None:
        sim_roots = _simulated_roots(report / 'calib', seed=args.simulate,
                                     pairs=args.sim_pairs, overlap=tuple(args.overlap))
    if sim_roots:
        pairs = [pair for root in sim_roots for pair in ThreeDCSRDataset(root)]
    else:
        pairs = _sim_pairs(args.sim_pairs, seed=args.seed, overlap=tuple(args.overlap))
    real = (_real_pairs(args.real, split='train', pairs_per_scan=args.real_seeds,
                        seed=args.seed, overlap=tuple(args.overlap),
                        variants=args.real_variants, scale=args.real_scale)
            if args.real else [])
    pairs += real
    print(f'fit-confidence: registering {len(pairs)} pairs with {args.preset!r}',
          file=sys.stderr)
    samples = collect_samples(registrar, pairs)
    if sim_roots:
        data = {'simulated': [Path(root).name for root in sim_roots],
                'simulated_seed': args.simulate}
    elif args.sim_pairs > 0:
        data = {'calibration_rooms': f'{CALIBRATION_SEED + 1000 * args.seed}+'}
    else:  # real pairs only (the street-scale presets: no simulated street)
        data = {}
    provenance = {
        'command': _command(args),
        'weights': args.weights or f'shipped {config.weights_preset or config.name}',
        'pairs': len(samples),
        'success_rate': float(np.mean([s.success for s in samples])) if samples else 0.0,
        'categories': sorted({s.category for s in samples}),
        **data,
        'real_scans': sorted({pair.name.split('/')[0] for pair in real}),
        'cpu': cpu_info()['model'],
        'torch': cpu_info()['torch'],
        'kernels': {c.key: c.path for c in kernels.choices()},
    }
    provenance['command'] += ' --kernels ' + ','.join(
        sorted({f'{c.kernel}={c.path}' for c in kernels.choices()}))
    model = fit_confidence(samples, l2=args.l2, provenance=provenance)
    predicted = predict(model, samples)
    success = np.array([s.success for s in samples])
    calibration = summarize_calibration(predicted, success)
    table = operating_table(predicted, success)
    heldout = {}
    if args.heldout_real and args.real:
        held_pairs = _real_pairs(args.real, split='heldout', pairs_per_scan=args.heldout_real,
                                 seed=args.seed, overlap=tuple(args.overlap),
                                 variants=args.real_variants, scale=args.real_scale)
        heldout['heldout_real'] = {
            'scans': sorted({pair.name.split('/')[0] for pair in held_pairs}),
            **_heldout_figures(registrar, model, held_pairs,
                               report / 'heldout_real_samples.json')}
    if args.heldout_simulate is not None:
        roots = _simulated_roots(report / 'heldout', seed=args.heldout_simulate,
                                 pairs=args.heldout_pairs, overlap=tuple(args.overlap))
        heldout['heldout'] = {
            'simulated_seed': args.heldout_simulate,
            **_heldout_figures(registrar, model,
                               [p for root in roots for p in ThreeDCSRDataset(root)],
                               report / 'heldout_samples.json')}
    # no wall time in the model: the file is reproduced bit for bit by its command
    model = replace(model, provenance={**provenance, 'fit': calibration, **heldout})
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
    _write_samples(report / 'samples.json', samples, predicted)
    summary = {'model': str(output), 'wall_time_s': round(time.perf_counter() - start, 1),
               'calibration': calibration,
               'reliability': reliability_table(predicted, success), 'operating': table}
    (report / 'fit.json').write_text(json.dumps(summary, indent=2), encoding='utf-8')
    print(json.dumps(summary, indent=2))
    return 0
