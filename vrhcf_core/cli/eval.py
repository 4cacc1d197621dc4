"""`vrhcf eval`: score methods on a dataset (3DCSR, 3DMatch, pair list, bag)."""
from __future__ import annotations

import sys

from vrhcf_core.eval.evaluation import evaluate_method, write_report

__all__ = ['add_arguments', 'load_dataset', 'run']


def add_arguments(parser) -> None:
    """`vrhcf eval` options."""
    parser.add_argument('--dataset', required=True, choices=('3dcsr', '3dmatch', '3dlomatch',
                                                             'pairs', 'bag'))
    parser.add_argument('--root', required=True,
                        help='dataset folder, pair-list CSV or bag (folder or file)')
    parser.add_argument('--method', action='append', default=None,
                        help='vrhcf[:preset] | fpfh-ransac | fpfh-fgr | icp (repeatable; '
                             'default vrhcf)')
    parser.add_argument('--device', default='auto')
    parser.add_argument('--weights', default=None)
    parser.add_argument('--voxel-size', type=float, default=0.05,
                        help='voxel size of the FPFH / ICP baselines (m)')
    parser.add_argument('--limit', type=int, default=0, help='first N pairs only')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--output', default=None, help='report JSON')
    parser.add_argument('--markdown', default=None, help='report table (markdown)')
    parser.add_argument('--plots', default=None, help='folder for CDF and runtime PNGs')
    parser.add_argument('--source-topic', default=None, help='bag: source PointCloud2 topic')
    parser.add_argument('--target-topic', default=None, help='bag: target PointCloud2 topic')
    parser.add_argument('--gt-topic', default=None, help='bag: ground-truth TransformStamped')


def load_dataset(args) -> list:
    from vrhcf_core.eval import datasets

    if args.dataset == '3dcsr':
        pairs = list(datasets.ThreeDCSRDataset(args.root))
    elif args.dataset in ('3dmatch', '3dlomatch'):
        benchmark = '3DMatch' if args.dataset == '3dmatch' else '3DLoMatch'
        pairs = list(datasets.ThreeDMatchDataset(args.root, benchmark=benchmark))
    elif args.dataset == 'pairs':
        pairs = list(datasets.PairListDataset(args.root))
    else:
        from vrhcf_core.eval.bag_dataset import BagPairDataset

        pairs = list(BagPairDataset(args.root, source_topic=args.source_topic,
                                    target_topic=args.target_topic, gt_topic=args.gt_topic))
    if not pairs:
        raise ValueError(f'{args.root}: no pairs found for dataset {args.dataset!r}')
    return pairs[:args.limit] if args.limit > 0 else pairs


def run(args) -> int:
    from vrhcf_core.eval.baselines import make_method

    pairs = load_dataset(args)
    records = []
    for spec in args.method or ['vrhcf']:
        method = make_method(spec, device=args.device, weights=args.weights,
                             voxel_size_m=args.voxel_size, seed=args.seed)
        name = spec if ':' in spec or not spec.startswith('vrhcf') else \
            f'vrhcf:{method.config.name}'
        print(f'evaluating {name} on {len(pairs)} pairs', file=sys.stderr)
        records += evaluate_method(method, pairs, method_name=name)
    write_report(records, output=args.output, markdown=args.markdown, plots=args.plots,
                 title=f'{args.dataset}: {args.root}')
    return 0
