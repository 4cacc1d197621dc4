"""`vrhcf bench`: the fixed seeded suite, presets, baselines and ablations side by side."""
from __future__ import annotations

from vrhcf_core.eval.bench import run_bench

__all__ = ['add_arguments', 'run']


def add_arguments(parser) -> None:
    parser.add_argument('--quick', action='store_true', help='CI smoke size (<= 2 min)')
    parser.add_argument('--pairs', type=int, default=None,
                        help='pairs per category (default 12, --quick 1)')
    parser.add_argument('--device', default='auto')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--paper', action='store_true', help='include the paper preset (GPU)')
    parser.add_argument('--output', default='bench/bench.json')
    parser.add_argument('--markdown', default='bench/bench.md')
    parser.add_argument('--plots', default='bench')


def run(args) -> int:
    pairs = args.pairs if args.pairs is not None else (1 if args.quick else 12)
    run_bench(pairs_per_category=pairs, quick=args.quick, device=args.device, seed=args.seed,
              output=args.output, markdown=args.markdown, plots=args.plots,
              include_paper=args.paper)
    return 0

