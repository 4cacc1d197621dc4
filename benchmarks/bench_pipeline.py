"""Per-stage timings and peak memory of the pipeline on a ~20k/20k-point indoor pair.

    .venv/bin/python benchmarks/bench_pipeline.py --preset fast --repeats 5
    .venv/bin/python benchmarks/bench_pipeline.py --preset paper --repeats 1 --weights W

The pair is a simulated kinect-kinect pair (two depth-camera views of one room), voxelized so
that each cloud has about `--points` points, as the `fast` preset's goal states (median total
<= 1.0 s, peak memory <= 2 GB on the 2-core development machine). Each preset runs in its own
process for an honest peak-RSS figure. A network preset without shipped weights runs with random
weights when `--random-weights` is given (timing only: the accuracy is meaningless).
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time

import numpy as np


def make_cloud_pair(points: int, seed: int):
    from vrhcf_core.preprocess import preprocess_cloud
    from vrhcf_core.sim import make_pair

    pair = make_pair(seed, scenario='kinect-kinect', difficulty='easy')
    rng = np.random.default_rng(seed)
    source = preprocess_cloud(pair.source, max_points=points, rng=rng)
    target = preprocess_cloud(pair.target, max_points=points, rng=rng)
    return source, target, pair.T_target_source


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--preset', default='fast')
    parser.add_argument('--repeats', type=int, default=5)
    parser.add_argument('--points', type=int, default=20000)
    parser.add_argument('--seed', type=int, default=4)
    parser.add_argument('--threads', type=int, default=1, help='torch threads')
    parser.add_argument('--weights', default=None)
    parser.add_argument('--random-weights', action='store_true')
    parser.add_argument('--device', default='cpu')
    args = parser.parse_args()

    import torch

    from vrhcf_core import Registrar, RegistrationConfig
    from vrhcf_core.eval.metrics import rotation_error_deg, translation_error_m

    torch.set_num_threads(args.threads)
    config = RegistrationConfig.preset(args.preset)
    weights = args.weights
    if args.random_weights and config.descriptor.kind == 'network' and weights is None:
        import tempfile

        from vrhcf_core.registrar import build_network
        from vrhcf_core.weights import save_weights

        weights = tempfile.mktemp(suffix='.safetensors')
        save_weights(build_network(config), weights, metadata={'note': 'random, timing only'})
    source, target, T_gt = make_cloud_pair(args.points, args.seed)
    start = time.perf_counter()
    registrar = Registrar(config, device=args.device, weights=weights)
    registrar.warmup()
    ready_s = time.perf_counter() - start
    runs = []
    for _ in range(args.repeats):
        result = registrar.register(source, target)
        runs.append(result.timings)
    T = result.transformation
    stages = sorted({k for run in runs for k in run})
    median = {k: statistics.median(run.get(k, 0.0) for run in runs) for k in stages}
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    report = {
        'preset': args.preset, 'points': [len(source), len(target)], 'repeats': args.repeats,
        'threads': args.threads, 'ready_s': ready_s, 'median_s': median, 'peak_rss_mb': peak_mb,
        'keypoints': [len(result.source_keypoints), len(result.target_keypoints)],
        'rre_deg': rotation_error_deg(T[:3, :3], T_gt[:3, :3]),
        'rte_m': translation_error_m(T[:3, 3], T_gt[:3, 3]),
        'random_weights': bool(args.random_weights and weights != args.weights),
    }
    print(f'{args.preset}: {len(source)}/{len(target)} points, keypoints '
          f'{report["keypoints"]}, peak RSS {peak_mb:.0f} MB', file=sys.stderr)
    for key in stages:
        print(f'  {key:14s} {1000 * median[key]:8.1f} ms', file=sys.stderr)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
