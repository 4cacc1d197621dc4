"""Calibrate mode on rig pairs: what the node's calibrate mode reaches on a rig made of a real
roof scan (`make_rig_pair`), without the middleware.

For each rig pair, `samples` registrations, each of the roof scan against another set of
`sweeps` side sweeps from the same mount (`make_rig_pair(sweep_set=k)`; set 0 is the pair
`vrhcf eval --variants rig` scores; more than one sweep accumulated as the node's
`calibrate_sweeps` does), the accepted ones averaged by `ExtrinsicCalibrator`, the robust mean
behind calibrate mode (rotation median on SO(3), geometric median of the translations, MAD
outliers). The estimate is scored against the rig's extrinsic:

    python -m vrhcf_core.eval.rig_calibration --root REAL_LIDAR --samples 5 --sweeps 1 \\
        --method vrhcf:outdoor

(`outdoor` ends with the structure refinement, `pose.structure_refine`.)
"""
from __future__ import annotations

import argparse
from collections.abc import Sequence
import json
import sys

import numpy as np

from vrhcf_core.calibration import ExtrinsicCalibrator
from vrhcf_core.eval.metrics import rotation_error_deg, translation_error_m
from vrhcf_core.eval.scans import (
    RIG_OVERLAP,
    RIG_SWEEP_VOXEL_M,
    SPLITS,
    find_scans,
    load_scan,
    make_rig_pair,
)

__all__ = ['calibrate_rig_pair', 'main']


def calibrate_rig_pair(method, scan: np.ndarray, *, name: str, index: int, samples: int,
                       sweeps: int = 1, sweep_voxel_m: float = RIG_SWEEP_VOXEL_M,
                       min_samples: int | None = None,
                       overlap: tuple[float, float] = RIG_OVERLAP,
                       surfels: str = 'tangent') -> dict:
    """Calibrate one rig (`make_rig_pair(scan, name=name, index=index)`) from `samples`
    registrations by `method` (anything with `register(source, target)`, as `make_method`
    builds); returns a record: the averaged estimate's errors, the accepted samples and each
    sample's own errors (deg, m)."""
    if samples < 1:
        raise ValueError(f'samples must be >= 1, got {samples}')
    calibrator = ExtrinsicCalibrator(min_samples=min_samples or samples)
    per_sample, T_true = [], None
    for sweep_set in range(samples):
        pair = make_rig_pair(scan, name=name, index=index, sweeps=sweeps,
                             sweep_voxel_m=sweep_voxel_m, sweep_set=sweep_set,
                             overlap=overlap, surfels=surfels)
        T_true = pair.T_target_source
        result = method.register(pair.source, pair.target)
        T = np.asarray(result.transformation, dtype=np.float64)
        per_sample.append({'accepted': bool(result.converged),
                           're_deg': rotation_error_deg(T[:3, :3], T_true[:3, :3]),
                           'te_m': translation_error_m(T[:3, 3], T_true[:3, 3])})
        if result.converged:
            calibrator.add(T)
    record = {'pair': f'{name}/rig/{index}', 'samples': samples, 'sweeps': sweeps,
              'accepted': calibrator.num_samples, 'per_sample': per_sample,
              'converged': False, 're_deg': float('inf'), 'te_m': float('inf')}
    estimate = calibrator.estimate
    if estimate is not None:
        T = estimate.transformation
        record.update(converged=bool(estimate.converged), inliers=estimate.num_inliers,
                      re_deg=rotation_error_deg(T[:3, :3], T_true[:3, :3]),
                      te_m=translation_error_m(T[:3, 3], T_true[:3, 3]))
    return record


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='python -m vrhcf_core.eval.rig_calibration',
                                     description=__doc__.split('\n\n')[0])
    parser.add_argument('--root', required=True, help='folder of real roof LiDAR scans')
    parser.add_argument('--split', default='all', choices=SPLITS)
    parser.add_argument('--pairs-per-scan', type=int, default=2)
    parser.add_argument('--samples', type=int, default=5,
                        help='registrations per rig (calibrate mode samples)')
    parser.add_argument('--sweeps', type=int, default=1,
                        help='side sweeps accumulated per registration (calibrate_sweeps)')
    parser.add_argument('--sweep-voxel', type=float, default=RIG_SWEEP_VOXEL_M)
    parser.add_argument('--surfels', default='tangent', choices=('tangent', 'facing'),
                        help="the side sensor's virtual returns: on the roof scan's tangent "
                             "planes, or on discs facing it (the generator before)")
    parser.add_argument('--method', default='vrhcf:outdoor')
    parser.add_argument('--device', default='auto')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--output', default=None, help='records as JSON')
    args = parser.parse_args(argv)

    from vrhcf_core.eval.baselines import make_method
    from vrhcf_core.kernels import machine_summary

    method = make_method(args.method, device=args.device, weights=None, voxel_size_m=0.25,
                         seed=args.seed)
    records = []
    for path in find_scans(args.root, split=args.split):
        scan = load_scan(path)
        for index in range(args.pairs_per_scan):
            record = calibrate_rig_pair(method, scan, name=path.stem, index=index,
                                        samples=args.samples, sweeps=args.sweeps,
                                        sweep_voxel_m=args.sweep_voxel,
                                        surfels=args.surfels)
            records.append(record)
            samples = ' '.join(f"{s['re_deg']:.2f}/{100 * s['te_m']:.1f}"
                               + ('' if s['accepted'] else '(r)') for s in record['per_sample'])
            print(f"{record['pair']}: calibrated {record['re_deg']:.2f} deg / "
                  f"{100 * record['te_m']:.1f} cm from {record['accepted']} accepted "
                  f"(converged {record['converged']}); samples deg/cm {samples}", flush=True)
    within = sum(r['re_deg'] <= 1.0 and r['te_m'] <= 0.05 for r in records)
    print(f'{args.method}, {args.samples} samples of {args.sweeps} sweep(s), {args.surfels} '
          f'surfels: {within} / {len(records)} rigs within 1 deg and 5 cm')
    print(f'Machine: {machine_summary()}')
    if args.output:
        with open(args.output, 'w') as handle:
            json.dump({'method': args.method, 'samples': args.samples, 'sweeps': args.sweeps,
                       'surfels': args.surfels,
                       'records': records, 'machine': machine_summary()}, handle, indent=1)
    return 0


if __name__ == '__main__':
    sys.exit(main())
