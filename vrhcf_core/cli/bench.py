"""`vrhcf bench`: the fixed seeded suite, presets, baselines and ablations side by side.

`vrhcf bench --ablations [--seeds 0 1 2]` runs the paper's Table 5 instead: the full method and
one row per component taken out, over several suite seeds, with mean ± spread.
"""
from __future__ import annotations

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
                        help="the paper's Table 5 (full method, w/o MSN, SV, SCG, HCF, HCF's "
                             'G^L->SVD output) over --seeds, mean ± spread')
    parser.add_argument('--seeds', type=int, nargs='+', default=list(ABLATION_SEEDS),
                        help='suite seeds of --ablations (seed 0 is the standard suite)')
    parser.add_argument('--output', default=None,
                        help='JSON report (default bench/bench.json, --ablations '
                             'bench/ablations.json)')
    parser.add_argument('--markdown', default=None,
                        help='markdown table (default bench/bench.md, --ablations '
                             'bench/ablations.md)')
    parser.add_argument('--plots', default='bench')


def run(args) -> int:
    pairs = args.pairs if args.pairs is not None else (1 if args.quick else 12)
    if args.ablations:
        run_ablations(pairs_per_category=pairs, seeds=args.seeds, device=args.device,
                      output=args.output or 'bench/ablations.json',
                      markdown=args.markdown or 'bench/ablations.md')
        return 0
    run_bench(pairs_per_category=pairs, quick=args.quick, device=args.device, seed=args.seed,
              output=args.output or 'bench/bench.json',
              markdown=args.markdown or 'bench/bench.md', plots=args.plots,
              include_paper=args.paper)
    return 0
