"""`vrhcf train`: train the 3DCCN descriptor and write safetensors weights."""
from __future__ import annotations

import json
import math
from pathlib import Path

from vrhcf_core.eval.scans import VARIANTS
from vrhcf_core.sim.overlap import check_overlap_range
from vrhcf_core.training.loop import TrainOptions, train

__all__ = ['add_arguments', 'run']


def add_arguments(parser) -> None:
    """`vrhcf train` options."""
    parser.add_argument('--preset', default='fast', help='fast | paper')
    parser.add_argument('--epochs', type=int, default=20)
    parser.add_argument('--batch-size', type=int, default=64)
    parser.add_argument('--lr', type=float, default=1e-3)
    parser.add_argument('--train-pairs', type=int, default=120, help='simulated training pairs')
    parser.add_argument('--val-pairs', type=int, default=24, help='held-out simulated pairs')
    parser.add_argument('--keypoints', type=int, default=256, help='patches mined per pair')
    parser.add_argument('--data', default=None, help='cache folder for mined patches')
    parser.add_argument('--output', default='weights.safetensors')
    parser.add_argument('--device', default='auto')
    parser.add_argument('--resume', default=None, help='weights file to continue from')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--max-steps-per-epoch', type=int, default=0)
    parser.add_argument('--threads', type=int, default=1, help='torch CPU threads')
    parser.add_argument('--pooling', default=None, choices=('lat_lon', 'longitude'),
                        help="override the preset's network pooling")
    parser.add_argument('--normalization', default=None, choices=('msn', 'sphere'),
                        help="override the preset's grid normalization (ablation training)")
    parser.add_argument('--workers', type=int, default=1,
                        help='processes that simulate and mine the training pairs')
    parser.add_argument('--input-transform', default=None, choices=('none', 'sqrt'),
                        help="override the preset's network input transform")
    parser.add_argument('--sim-partial-share', type=float, default=0.5,
                        help='share of the simulated pairs drawn with partial overlap (0-1)')
    parser.add_argument('--sim-partial-overlap', type=float, nargs=2, default=(0.1, 0.6),
                        metavar=('MIN', 'MAX'), help='overlap range of those pairs')
    parser.add_argument('--real', default=None, metavar='DIR',
                        help='also mine pairs derived from the real scans under DIR (training '
                             'split only; see vrhcf_core/eval/scans.py); with --resume, the '
                             'adaptation path for your own scans')
    parser.add_argument('--real-variants', default='density,sfm,lidar',
                        help='comma-separated scan-pair variants to mine')
    parser.add_argument('--real-pairs-per-scan', type=int, default=8,
                        help='training pairs per (scan, variant)')
    parser.add_argument('--real-val-pairs-per-scan', type=int, default=1,
                        help='validation pairs per (scan, variant), other pair indices')
    parser.add_argument('--distill-from', default=None, metavar='WEIGHTS',
                        help="a trained teacher's weights (of --teacher-preset, on the same "
                             'grids): the student also regresses its descriptors and their '
                             "in-batch similarities (how the 'lite' weights are made)")
    parser.add_argument('--teacher-preset', default='fast',
                        help='preset of the --distill-from weights')
    parser.add_argument('--distill-weight', type=float, default=1.0,
                        help='weight of the distillation term beside the contrastive loss')
    parser.add_argument('--real-overlap', type=float, nargs=2, default=(0.1, 0.7),
                        metavar=('MIN', 'MAX'), help='overlap range of the scan pairs')


def run(args) -> int:
    import torch

    check_overlap_range(args.sim_partial_overlap, '--sim-partial-overlap')
    check_overlap_range(args.real_overlap, '--real-overlap')
    if not 0.0 <= args.sim_partial_share <= 1.0:
        raise ValueError(f'--sim-partial-share: must be in [0, 1], got {args.sim_partial_share}')
    variants = tuple(v.strip() for v in args.real_variants.split(',') if v.strip())
    if not variants or any(v not in VARIANTS for v in variants):
        raise ValueError(f'--real-variants: must be a subset of {",".join(VARIANTS)}, got '
                         f'{args.real_variants!r}')
    for flag in ('real_pairs_per_scan', 'real_val_pairs_per_scan'):
        if getattr(args, flag) < 1:
            raise ValueError(f'--{flag.replace("_", "-")}: must be >= 1')
    if args.distill_from and not Path(args.distill_from).is_file():
        raise ValueError(f'--distill-from: {args.distill_from}: no such file')
    if not (math.isfinite(args.distill_weight) and args.distill_weight >= 0.0):
        raise ValueError(f'--distill-weight: must be >= 0, got {args.distill_weight}')
    if args.real and not Path(args.real).exists():
        raise ValueError(f'--real: {args.real}: no such file or directory')
    # One thread: on a shared 2-core machine torch's default 2 threads run many times slower.
    torch.set_num_threads(max(1, args.threads))
    opts = TrainOptions(preset=args.preset, epochs=args.epochs, batch_size=args.batch_size,
                        lr=args.lr, train_pairs=args.train_pairs, val_pairs=args.val_pairs,
                        keypoints_per_pair=args.keypoints, seed=args.seed, device=args.device,
                        output=Path(args.output), data_dir=Path(args.data) if args.data else None,
                        resume=Path(args.resume) if args.resume else None,
                        max_steps_per_epoch=args.max_steps_per_epoch,
                        input_transform=args.input_transform, workers=max(1, args.workers),
                        normalization=args.normalization, pooling=args.pooling,
                        sim_partial_share=args.sim_partial_share,
                        sim_partial_overlap=tuple(args.sim_partial_overlap),
                        real_root=Path(args.real) if args.real else None,
                        real_variants=variants, real_pairs_per_scan=args.real_pairs_per_scan,
                        real_val_pairs_per_scan=args.real_val_pairs_per_scan,
                        real_overlap=tuple(args.real_overlap),
                        distill_from=Path(args.distill_from) if args.distill_from else None,
                        teacher_preset=args.teacher_preset,
                        distill_weight=args.distill_weight)
    summary = train(opts)
    print(json.dumps({k: v for k, v in summary.items() if k != 'history'}, indent=2))
    return 0 if math.isfinite(summary['best_val_IR']) else 1
