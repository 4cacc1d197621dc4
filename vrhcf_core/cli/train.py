"""`vrhcf train`: train the 3DCCN descriptor and write safetensors weights."""
from __future__ import annotations

import json
import math
from pathlib import Path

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


def run(args) -> int:
    import torch

    # One thread: on a shared 2-core machine torch's default 2 threads run many times slower.
    torch.set_num_threads(max(1, args.threads))
    opts = TrainOptions(preset=args.preset, epochs=args.epochs, batch_size=args.batch_size,
                        lr=args.lr, train_pairs=args.train_pairs, val_pairs=args.val_pairs,
                        keypoints_per_pair=args.keypoints, seed=args.seed, device=args.device,
                        output=Path(args.output), data_dir=Path(args.data) if args.data else None,
                        resume=Path(args.resume) if args.resume else None,
                        max_steps_per_epoch=args.max_steps_per_epoch,
                        input_transform=args.input_transform, workers=max(1, args.workers),
                        normalization=args.normalization, pooling=args.pooling)
    summary = train(opts)
    print(json.dumps({k: v for k, v in summary.items() if k != 'history'}, indent=2))
    return 0 if math.isfinite(summary['best_val_IR']) else 1
