"""`vrhcf bench`: the fixed seeded suite, presets, baselines and ablations side by side.

`vrhcf bench --ablations [--seeds 0 1 2]` runs an ablation shaped like the paper's Table 5
instead (this project's rows, not the paper's figures): the full method and one row per component
taken out, over several suite seeds, with mean ± spread.

`vrhcf bench --layer-sweep` measures the paper's HCF output G^L into SVD and into RANSAC for
L = 1 .. 15 (`vrhcf_core/eval/layer_sweep.py`).
"""
from __future__ import annotations

import shlex

from vrhcf_core.eval.bench import ABLATION_SEEDS, run_ablations, run_bench

__all__ = ['add_arguments', 'run']


def add_arguments(parser) -> None:
    parser.add_argument('--quick', action='store_true', help='CI smoke size (<= 2 min)')
    parser.add_argument('--pairs', type=int, default=None,
                        help='pairs per category (default 12, --quick 1)')
    parser.add_argument('--device', default='auto')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--paper', action='store_true', help='include the paper preset (GPU)')
    parser.add_argument('--ablations', action='store_true',
                        help="an ablation shaped like the paper's Table 5 (full method, w/o MSN, "
                             "SV, SCG, HCF, HCF's G^L->SVD output) over --seeds, mean ± spread")
    parser.add_argument('--layer-sweep', action='store_true',
                        help="the paper's G^L -> SVD / RANSAC for L = 1..15 on synthetic "
                             'correspondences, --pairs simulated pairs per category (default 3) '
                             'and, with --scans, the training split of real scans')
    parser.add_argument('--scans', default=None, metavar='ROOT',
                        help='--layer-sweep: real scans (their training split) to add')
    parser.add_argument('--pairs-per-scan', type=int, default=2,
                        help='--layer-sweep: pairs per scan and variant of --scans')
    parser.add_argument('--seeds', type=int, nargs='+', default=list(ABLATION_SEEDS),
                        help='suite seeds of --ablations (seed 0 is the standard suite); '
                             '--layer-sweep: seeds of the synthetic correspondences')
    parser.add_argument('--output', default=None,
                        help='JSON report (default bench/bench.json, --ablations '
                             'bench/ablations.json, --layer-sweep bench/layer_sweep.json)')
    parser.add_argument('--markdown', default=None,
                        help='markdown table (default bench/bench.md, --ablations '
                             'bench/ablations.md, --layer-sweep bench/layer_sweep.md)')
    parser.add_argument('--plots', default='bench')


def _sweep_command(args) -> list[str]:
    """The `vrhcf bench --layer-sweep` command line that reproduces this run."""
    command = ['vrhcf', 'bench', '--layer-sweep', '--seeds', *map(str, args.seeds)]
    if args.pairs is not None:
        command += ['--pairs', str(args.pairs)]
    if args.scans:
        command += ['--scans', args.scans, '--pairs-per-scan', str(args.pairs_per_scan)]
    return command


def run(args) -> int:
    if args.layer_sweep:
        from vrhcf_core.eval.layer_sweep import run_layer_sweep

        run_layer_sweep(synthetic_seeds=args.seeds,
                        pairs_per_category=3 if args.pairs is None else args.pairs,
                        scans_root=args.scans, scan_pairs=args.pairs_per_scan,
                        device=args.device,
                        output=args.output or 'bench/layer_sweep.json',
                        markdown=args.markdown or 'bench/layer_sweep.md',
                        command=shlex.join(_sweep_command(args)))
        return 0
    pairs = args.pairs if args.pairs is not None else (1 if args.quick else 12)
    if args.ablations:
        run_ablations(pairs_per_category=pairs, seeds=args.seeds, device=args.device,
                      output=args.output or 'bench/ablations.json',
                      markdown=args.markdown or 'bench/ablations.md',
                      command=shlex.join(['vrhcf', 'bench', '--ablations', '--seeds',
                                          *map(str, args.seeds), '--pairs', str(pairs)]))
        return 0
    run_bench(pairs_per_category=pairs, quick=args.quick, device=args.device, seed=args.seed,
              output=args.output or 'bench/bench.json',
              markdown=args.markdown or 'bench/bench.md', plots=args.plots,
              include_paper=args.paper)
    return 0
