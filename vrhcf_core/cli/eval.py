"""`vrhcf eval`: score methods on a dataset (3DCSR, 3DMatch, pair list, bag, real scans)."""
from __future__ import annotations

import sys

from vrhcf_core.eval.engine import ENGINES, evaluate
from vrhcf_core.eval.evaluation import write_report
from vrhcf_core.eval.scans import (
    ALL_VARIANTS,
    DEFAULT_OVERLAP,
    RIG_SWEEP_VOXEL_M,
    SPLITS,
    VARIANTS,
    ScanDataset,
)
from vrhcf_core.sim.overlap import check_overlap_range

__all__ = ['add_arguments', 'load_dataset', 'run']


def add_arguments(parser) -> None:
    """`vrhcf eval` options."""
    parser.add_argument('--dataset', required=True, choices=('3dcsr', '3dmatch', '3dlomatch',
                                                             'pairs', 'bag', 'scans'))
    parser.add_argument('--root', required=True,
                        help='dataset folder, pair-list CSV or bag (folder or file); scans: '
                             'a folder of real scans (.npy/.pcd/.ply, two levels down)')
    parser.add_argument('--split', default='heldout', choices=SPLITS,
                        help='scans: which scans (held-out ones by default; see '
                             'vrhcf_core/eval/scans.py)')
    parser.add_argument('--variants', default=','.join(VARIANTS),
                        help=f'scans: comma-separated subset of {",".join(ALL_VARIANTS)} '
                        f'(lidar_unseen: a LiDAR family no training reads; rig: a sparse tilted '
                        f'side LiDAR against the roof scan, see vrhcf_core/eval/scans.py)')
    parser.add_argument('--pairs-per-scan', type=int, default=2,
                        help='scans: pairs per (scan, variant)')
    parser.add_argument('--sweeps', type=int, default=1,
                        help='scans, rig variant: sweeps of the side LiDAR accumulated per pair '
                             "(a parked car's static scene; see make_rig_pair)")
    parser.add_argument('--sweep-voxel', type=float, default=RIG_SWEEP_VOXEL_M,
                        help='scans, rig variant: the grid (m) the sweeps are accumulated on')
    parser.add_argument('--scan-overlap', type=float, nargs=2, default=DEFAULT_OVERLAP,
                        metavar=('MIN', 'MAX'), help='scans: overlap range of the crops')
    parser.add_argument('--method', action='append', default=None,
                        help='vrhcf[:preset][,stage.field=value ...] | fpfh-ransac | fpfh-fgr | '
                             'icp (repeatable; default vrhcf), e.g. '
                             'vrhcf:fast,keypoints.num_keypoints=1500')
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
    parser.add_argument('--engine', default='local', choices=ENGINES,
                        help='local (this process) or ray (same records, pairs in parallel)')
    parser.add_argument('--address', default=None,
                        help="ray: cluster to join ('auto', 'ray://host:10001'); default starts "
                             'a local one')
    parser.add_argument('--workers', type=int, default=2, help='ray: CPUs of a local cluster')


def load_dataset(args) -> list:
    from vrhcf_core.eval import datasets

    if args.dataset == '3dcsr':
        pairs = list(datasets.ThreeDCSRDataset(args.root))
    elif args.dataset in ('3dmatch', '3dlomatch'):
        benchmark = '3DMatch' if args.dataset == '3dmatch' else '3DLoMatch'
        pairs = list(datasets.ThreeDMatchDataset(args.root, benchmark=benchmark))
    elif args.dataset == 'pairs':
        pairs = list(datasets.PairListDataset(args.root))
    elif args.dataset == 'scans':
        variants = [v.strip() for v in args.variants.split(',') if v.strip()]
        check_overlap_range(args.scan_overlap, '--scan-overlap')
        try:
            pairs = list(ScanDataset(args.root, split=args.split, variants=variants,
                                     pairs_per_scan=args.pairs_per_scan, seed=args.seed,
                                     overlap=tuple(args.scan_overlap), sweeps=args.sweeps,
                                     sweep_voxel_m=args.sweep_voxel))
        except datasets.DatasetError as exc:
            raise ValueError(f'--root/--variants: {exc}') from exc
    else:
        from vrhcf_core.eval.bag_dataset import BagPairDataset

        pairs = list(BagPairDataset(args.root, source_topic=args.source_topic,
                                    target_topic=args.target_topic, gt_topic=args.gt_topic))
    if not pairs:
        raise ValueError(f'{args.root}: no pairs found for dataset {args.dataset!r}')
    return pairs[:args.limit] if args.limit > 0 else pairs


def run(args) -> int:
    from vrhcf_core.eval.baselines import make_method
    from vrhcf_core.registrar import default_preset

    pairs = load_dataset(args)
    records = []
    for spec in args.method or ['vrhcf']:
        if spec == 'vrhcf':
            spec = f'vrhcf:{default_preset()}'
        kwargs = {'device': args.device, 'weights': args.weights,
                  'voxel_size_m': args.voxel_size, 'seed': args.seed}
        method = make_method(spec, **kwargs)  # a bad spec or missing weights fails here
        print(f'evaluating {spec} on {len(pairs)} pairs ({args.engine})', file=sys.stderr)
        records += evaluate(spec, pairs, method_name=spec, method_kwargs=kwargs,
                            engine=args.engine, address=args.address, workers=args.workers,
                            method=method if args.engine == 'local' else None)
    write_report(records, output=args.output, markdown=args.markdown, plots=args.plots,
                 title=f'{args.dataset}: {args.root}')
    return 0
