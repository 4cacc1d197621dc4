"""`vrhcf simulate`: write simulated cross-source pairs in the 3DCSR directory layout."""
from __future__ import annotations

import sys

from vrhcf_core.sim.overlap import check_overlap_range
from vrhcf_core.sim.pairs import DIFFICULTIES, SCENARIOS, write_pairs

__all__ = ['add_arguments', 'run']


def add_arguments(parser) -> None:
    parser.add_argument('--scenario', default='kinect-lidar', choices=SCENARIOS)
    parser.add_argument('--pairs', type=int, default=10, help='number of pairs to write')
    parser.add_argument('--seed', type=int, default=0, help='suite seed (rooms differ per seed)')
    parser.add_argument('--output', required=True, help='output folder (3DCSR layout)')
    parser.add_argument('--difficulty', default='easy', choices=(*DIFFICULTIES, 'mixed'))
    parser.add_argument('--voxel-size', type=float, default=0.01,
                        help='voxel filter of the written clouds (m)')
    parser.add_argument('--overlap', type=float, nargs=2, default=None, metavar=('MIN', 'MAX'),
                        help='draw partial-overlap pairs whose overlap (min of the source- and '
                             'target-side shares within 0.1 m under the ground truth) lies in '
                             '[MIN, MAX]; recorded in each meta.json (default: the bench pairs)')


def run(args) -> int:
    if args.pairs < 1:
        raise ValueError(f'--pairs: must be >= 1, got {args.pairs}')
    if args.overlap is not None:
        check_overlap_range(args.overlap, '--overlap')
    from tqdm import tqdm

    paths = []
    for index in tqdm(range(args.pairs), desc=f'simulating {args.scenario}', file=sys.stderr):
        paths += write_pairs(args.output, scenario=args.scenario, num_pairs=1, seed=args.seed,
                             difficulty=args.difficulty, voxel_size_m=args.voxel_size,
                             start_index=index, overlap=args.overlap)
    for path in paths:
        print(path)
    return 0
