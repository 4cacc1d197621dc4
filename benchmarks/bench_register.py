"""The registration method offline: speed against FPFH + RANSAC, per stage, by budget, diagnosed.

    .venv/bin/python benchmarks/bench_register.py [compare] --root SCANS [--pairs-per-scan 3]
    .venv/bin/python benchmarks/bench_register.py stages --preset fast [--repeats 5]
    .venv/bin/python benchmarks/bench_register.py keypoints --scans SCANS --sim SIM_DIR \\
        --budgets 750 1000 1500 2000 3000 --output budget.json --plot budget.png
    .venv/bin/python benchmarks/bench_register.py correspondences --root SCANS [--budget 1000]
    .venv/bin/python benchmarks/bench_register.py street SCAN.npy [SCAN.npy ...] [--copies 3]
    .venv/bin/python benchmarks/bench_register.py diagnose --preset fast --pairs 8
    .venv/bin/python benchmarks/bench_register.py matches --root SCANS --split validation \
        --variants lidar --scales 1 2 1,3 --both-signs [--lrf-scales 1 2] [--linearity 0.9]
    .venv/bin/python benchmarks/bench_register.py scale --root STREET --factors 5 3 2

SCANS is a directory of real scans (`vrhcf eval --dataset scans` reads the same: the held-out
split of `vrhcf_core/eval/scans.py` by default). A pair succeeds when RE <= 15 deg and
TE <= 0.3 m (`vrhcf_core.eval.metrics.registration_success`, as `vrhcf eval`). Every command
prints the machine line (CPU, ISA, torch, kernels chosen) after its figures.

`compare` (the default command): every pair is built once, then both methods register it one
after the other, the order alternating from pair to pair, so that a machine whose load drifts
(a shared 2-core CPU does) slows both alike; `vrhcf eval` runs one method over all pairs and
then the next, which a drift in between skews. Time per pair is each method's own
`timings['total']`, as in `vrhcf eval`'s runtime table: for vrhcf everything from the raw
clouds to the verdict (input checks, preprocessing, description, matching, filtering, pose,
ICP, scoring); for FPFH + RANSAC Open3D's downsampling, normals, FPFH and RANSAC (not the input
checks, nor the verdict the evaluation adds to it afterwards). Prints the median of each, their
ratio, the registration recall of each and vrhcf's median per stage; `--json` writes all of it
with the per-pair rows.

`stages`: the pipeline per stage, per cloud side, cold vs warm, and peak memory. `cold` is the
first registration of a fresh process (lazy library initialisation included), `warm` the median
of `--repeats` later ones. `per_side` splits the per-cloud half (`Registrar.describe`:
preprocess, keypoints, patches, LRF, voxels, descriptors) by side, and `pair` is what remains
for a pair whose two clouds were described before (`register_features`: matching, filtering,
pose, ICP, scoring) — the cost of a pair when a node caches each cloud's features on arrival.
The pair is a simulated kinect-kinect pair (two depth-camera views of one room), voxelized so
that each cloud has about `--points` points, as the `fast` preset's goal states (median total
<= 1.0 s, peak memory <= 2 GB on the 2-core development machine). Run each preset in its own
process for an honest peak-RSS figure. A network preset without shipped weights runs with
random weights when `--random-weights` is given (timing only: the accuracy is meaningless).
Prints the table on stderr and the JSON report on stdout.

`keypoints`: RR against time for keypoint budgets, the curve the node's `keypoints` budget is
chosen from. For every budget N the `--preset` runs with `keypoints.num_keypoints=N` (the cap
of the larger cloud: a depth camera's view reaches its keypoint spacing first, about 900
keypoints, so the budget mostly bounds the LiDAR / SfM side) on the held-out real-scan pairs
(`vrhcf eval --dataset scans --split heldout`, `--pairs-per-scan` per scan and variant) and on
simulated pairs in a 3DCSR-style folder written by `vrhcf simulate` (e.g. `vrhcf simulate
--scenario kinect-lidar --pairs 16 --seed 4242 --difficulty mixed --overlap 0.1 0.6 --output
SIM_DIR`), never used for training or the confidence fit, and prints, per dataset and budget,
RR, the verdict figures and the median time per pair (one process, torch on one thread, as the
node runs it). Same pairs, same seed for every budget.

`correspondences`: the held-out pairs of the real scans under SCANS, each registered once with
`fast`; of each pair's SCG correspondences, the ground-truth inliers (within the inlier
threshold under the true transform) kept among the `--budget` the filter sees
(`filtering._candidates`: most length-consistent partners) and among the `--budget` best by
matching score, and, on the pairs with more correspondences than the budget, the filter's time
(one torch thread, best of 3) without the budget and with it, and whether both keep the same
set.

`street`: each scan (a real street-scale LiDAR scan, N x 3 `.npy` in metres) registered with
`--preset` (default `outdoor`) against a copy of itself: a random 60 % of its points with 2 cm
noise, moved by a random rigid transform (any rotation, up to 2 m), `--copies` per scan. Prints
the points, the total time, RE and TE of each pair and the median time.

`diagnose`: where registrations fail. For each simulated pair (the `vrhcf bench` suite
generator; `--seed` other than the bench's SUITE_SEED gives a tuning suite disjoint from the
benchmark) it prints what each stage leaves under the ground truth:

- cov: share of source keypoints with a target keypoint within 0.1 m (the best any descriptor
  can do with these keypoints),
- IR / gt: share and number of matched correspondences within 0.1 m of the truth,
- kept / kgt: correspondences surviving the filter, and how many of them are true,
- kin / inl: kept correspondences consistent with the final transform / all consistent ones,
- ok: the pair succeeds; acc: the registrar's own acceptance (converged);
- fit: the registrar's fitness of its final transform.

Its summary gives the fitness range of correct and of wrong results (the evidence for
`AcceptanceConfig.min_fitness`) and how many wrong results would still be accepted.

`matches`: how well the descriptors find true partners, before any matching or filtering. On
the real-scan pairs of `--split` / `--variants`, for each `--scales` option (comma-separated
factors, `patches.scales` of `--preset`), the share of source keypoints with a target keypoint
within `--radius` of their true position whose nearest target descriptor is such a keypoint
(top-1), averaged over pairs. `--both-signs` adds, for one radius, the top-1 when each source
descriptor is compared with both z signs of every target frame (the target's grids reversed in
latitude and longitude, a 180 deg turn of the frame about its x axis) and the nearer one counts:
what a perfect z-sign disambiguation could gain at most. `--lrf-scales F ...` runs every
`--scales` option with its frames from F x wider patches (`patches.lrf_scale`);
`--linearity L ...` adds, for the first option, the top-1 with the keypoints of both clouds
whose neighbourhood (within the patch radius) is linear by more than L, (l1 - l2) / l1 of its
covariance's eigenvalues, left out (a patch of one LiDAR ring), and the mean linearity of the
target keypoints chosen as nearest against that of all of them (are line-like patches hubs?).

`scale`: `outdoor` (`fast` with every length x5, `vrhcf_core.config.scaled`) against the same
preset with every length x F instead, for each `--factors` F, on the street-scale real-scan
pairs of `--split` (all variants), RR per scan.
"""
from __future__ import annotations

import argparse
from dataclasses import replace
import json
import resource
import statistics
import sys
import time

import numpy as np

from vrhcf_core.eval.scans import SPLITS
from vrhcf_core.kernels import machine_record, machine_summary


def compare(args) -> int:
    """`vrhcf register` against FPFH + RANSAC on the same real-scan pairs, timed in turn."""
    import torch

    from vrhcf_core import Registrar, RegistrationConfig
    from vrhcf_core.eval.baselines import FpfhRansac
    from vrhcf_core.eval.metrics import registration_success
    from vrhcf_core.eval.scans import ScanDataset

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    dataset = ScanDataset(args.root, split=args.split, pairs_per_scan=args.pairs_per_scan,
                          seed=args.seed)
    overrides = RegistrationConfig.parse_overrides(args.overrides)
    if args.preset == 'auto':  # what `vrhcf register` takes without --preset on this machine
        from vrhcf_core.registrar import default_preset

        args.preset = default_preset()
    config = RegistrationConfig.preset(args.preset).with_overrides(overrides)
    methods = {'vrhcf': Registrar(config),
               'fpfh-ransac': FpfhRansac()}
    methods['vrhcf'].warmup()
    rows = []
    started = time.perf_counter()
    for index, lazy in enumerate(dataset):
        pair = lazy.build()
        order = list(methods) if index % 2 == 0 else list(methods)[::-1]
        row = {'pair': pair.name}
        for name in order:
            result = methods[name].register(pair.source, pair.target)
            right = registration_success(result.transformation, pair.T_target_source)
            row[name] = {'total_s': float(result.timings['total']), 'right': right}
            if name == 'vrhcf':
                row[name]['stages_s'] = {k: float(v) for k, v in result.timings.items()}
        rows.append(row)
        print(f"{index + 1}/{len(dataset)} {pair.name}: vrhcf {row['vrhcf']['total_s']:.3f} s, "
              f"fpfh-ransac {row['fpfh-ransac']['total_s']:.3f} s", file=sys.stderr)

    summary = {'pairs': len(rows), 'wall_s': time.perf_counter() - started,
               'threads': torch.get_num_threads()}
    for name in methods:
        summary[name] = {
            'median_s': statistics.median(r[name]['total_s'] for r in rows),
            'mean_s': statistics.fmean(r[name]['total_s'] for r in rows),
            'rr': sum(r[name]['right'] for r in rows) / len(rows)}
    summary['ratio_of_medians'] = summary['vrhcf']['median_s'] / summary['fpfh-ransac']['median_s']
    summary['machine'] = machine_record()
    summary['overrides'] = overrides
    stage_keys = sorted({k for r in rows for k in r['vrhcf']['stages_s']})
    summary['vrhcf_stage_median_s'] = {
        k: statistics.median(r['vrhcf']['stages_s'].get(k, 0.0) for r in rows)
        for k in stage_keys}
    print(f"{len(rows)} pairs ({args.split} scans under {args.root}), torch threads "
          f"{summary['threads']}: median vrhcf:{args.preset} {summary['vrhcf']['median_s']:.3f} s"
          f" (RR {100 * summary['vrhcf']['rr']:.1f} %), fpfh-ransac "
          f"{summary['fpfh-ransac']['median_s']:.3f} s (RR "
          f"{100 * summary['fpfh-ransac']['rr']:.1f} %), ratio "
          f"{summary['ratio_of_medians']:.2f}")
    print('vrhcf median per stage (s): ' + ', '.join(
        f'{k} {v:.3f}' for k, v in sorted(summary['vrhcf_stage_median_s'].items(),
                                          key=lambda kv: -kv[1])))
    if args.json:
        with open(args.json, 'w') as stream:
            json.dump({'summary': summary, 'rows': rows}, stream, indent=1)
    return 0


def _cloud_pair(points: int, seed: int):
    """A simulated kinect-kinect pair, each cloud capped at ``points``: (source, target, T)."""
    from vrhcf_core.preprocess import preprocess_cloud
    from vrhcf_core.sim import make_pair

    pair = make_pair(seed, scenario='kinect-kinect', difficulty='easy')
    rng = np.random.default_rng(seed)
    source = preprocess_cloud(pair.source, max_points=points, rng=rng)
    target = preprocess_cloud(pair.target, max_points=points, rng=rng)
    return source, target, pair.T_target_source


def stages(args) -> int:
    """The pipeline per stage, per side, cold vs warm, a described pair, peak memory."""
    import torch

    from vrhcf_core import Registrar, RegistrationConfig
    from vrhcf_core.eval.metrics import registration_errors

    torch.set_num_threads(args.threads)
    config = RegistrationConfig.preset(args.preset)
    weights = args.weights
    if args.random_weights and config.descriptor.kind == 'network' and weights is None:
        import tempfile

        from vrhcf_core.network import network_for
        from vrhcf_core.weights import save_weights

        weights = tempfile.mktemp(suffix='.safetensors')
        save_weights(network_for(config), weights, metadata={'note': 'random, timing only'})
    source, target, T_gt = _cloud_pair(args.points, args.seed)
    start = time.perf_counter()
    registrar = Registrar(config, device=args.device, weights=weights)
    ready_s = time.perf_counter() - start
    cold = registrar.register(source, target).timings
    runs, sides, pair_s = [], {'source': [], 'target': []}, []
    for _ in range(args.repeats):
        result = registrar.register(source, target)
        runs.append(result.timings)
        described = {}
        for side, cloud in (('source', source), ('target', target)):
            start = time.perf_counter()
            described[side] = registrar.describe(cloud, side=side)
            sides[side].append(time.perf_counter() - start)
        start = time.perf_counter()
        registrar.register_features(described['source'], described['target'],
                                    start_time=start)
        pair_s.append(time.perf_counter() - start)
    re_deg, te_m = registration_errors(result.transformation, T_gt)
    keys = sorted({k for run in runs for k in run})
    median = {k: statistics.median(run.get(k, 0.0) for run in runs) for k in keys}
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    report = {
        'preset': args.preset, 'points': [len(source), len(target)], 'repeats': args.repeats,
        'threads': args.threads, 'ready_s': ready_s, 'cold_s': cold, 'median_s': median,
        'per_side_s': {side: statistics.median(v) for side, v in sides.items()},
        'pair_s': statistics.median(pair_s), 'peak_rss_mb': peak_mb,
        'keypoints': [len(result.source_keypoints), len(result.target_keypoints)],
        're_deg': re_deg, 'te_m': te_m,
        'random_weights': bool(args.random_weights and weights != args.weights),
    }
    print(f'{args.preset}: {len(source)}/{len(target)} points, keypoints '
          f'{report["keypoints"]}, peak RSS {peak_mb:.0f} MB', file=sys.stderr)
    print(f'  {"stage":14s} {"cold ms":>9s} {"warm ms":>9s}', file=sys.stderr)
    for key in keys:
        print(f'  {key:14s} {1000 * cold.get(key, 0.0):9.1f} {1000 * median[key]:9.1f}',
              file=sys.stderr)
    for side, value in report['per_side_s'].items():
        print(f'  describe {side:6s}       {1000 * value:9.1f}', file=sys.stderr)
    print(f'  pair (cached clouds)  {1000 * report["pair_s"]:9.1f}', file=sys.stderr)
    report['machine'] = machine_record()
    print(json.dumps(report, indent=2))
    return 0


def keypoints(args) -> int:
    """RR against time for keypoint budgets (`vrhcf eval` per budget)."""
    import torch

    from vrhcf_core.eval import datasets
    from vrhcf_core.eval.baselines import make_method
    from vrhcf_core.eval.evaluation import evaluate_method, summarize_records
    from vrhcf_core.eval.scans import ScanDataset

    torch.set_num_threads(args.threads)
    suites = {}
    if args.scans:
        suites[f'real {args.split}'] = list(ScanDataset(args.scans, split=args.split,
                                                        pairs_per_scan=args.pairs_per_scan,
                                                        seed=args.seed))
    if args.sim:
        suites['sim'] = list(datasets.ThreeDCSRDataset(args.sim))
    rows = []
    for budget in args.budgets:
        spec = f'vrhcf:{args.preset},keypoints.num_keypoints={budget}'
        method = make_method(spec, device='cpu', seed=args.seed)
        for suite, pairs in suites.items():
            records = evaluate_method(method, pairs, method_name=spec)
            stats = summarize_records(records)[spec]
            row = {'suite': suite, 'budget': budget, 'pairs': len(pairs),
                   'RR': stats['overall']['RR'],
                   'per_category_RR': {c: s['RR'] for c, s in stats.items() if c != 'overall'},
                   'accepted_correct_share': stats['overall']['accepted_correct_share'],
                   'wrong_accepted': stats['overall']['wrong_accepted'],
                   'time_median_s': stats['overall']['time_total_median_s'],
                   'time_feature_s': stats['overall']['time_feature_s']}
            rows.append(row)
            print(f"{suite:14s} N={budget:5d}  RR {100 * row['RR']:5.1f} %  "
                  + ' '.join(f'{c} {100 * v:5.1f}' for c, v in row['per_category_RR'].items())
                  + f"  accepted&right/right {100 * row['accepted_correct_share']:5.1f} %"
                  f"  wrong accepted {100 * row['wrong_accepted']:4.1f} %"
                  f"  median {row['time_median_s']:.2f} s/pair", flush=True)
    if args.output:
        with open(args.output, 'w', encoding='utf-8') as stream:
            json.dump(rows, stream, indent=2)
    if args.plot:
        _plot_budgets(rows, suites, args.preset, args.plot)
    return 0


def _plot_budgets(rows: list[dict], suites: dict, preset: str, path: str) -> None:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 4))
    for suite in suites:
        mine = [r for r in rows if r['suite'] == suite]
        axis.plot([r['time_median_s'] for r in mine], [100 * r['RR'] for r in mine], 'o-',
                  label=f'{suite} ({mine[0]["pairs"]} pairs)')
        for r in mine:
            axis.annotate(str(r['budget']), (r['time_median_s'], 100 * r['RR']),
                          textcoords='offset points', xytext=(4, -10), fontsize=8)
    axis.set_xlabel('median time per pair (s, one thread)')
    axis.set_ylabel('RR (%)')
    axis.set_title(f'{preset}: RR against time by keypoint budget')
    axis.grid(alpha=0.3)
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def correspondences(args) -> int:
    """Inliers the correspondence budget keeps, and the filter's time with and without it."""
    import torch

    from vrhcf_core import Registrar, RegistrationConfig, filtering
    from vrhcf_core.eval.scans import ScanDataset
    from vrhcf_core.transforms import apply_transform

    registrar = Registrar(RegistrationConfig.preset('fast'))
    config = registrar.config.filtering
    threshold = registrar.config.pose.inlier_threshold_m
    rows = []
    for lazy in ScanDataset(args.root, split='heldout', pairs_per_scan=args.pairs_per_scan,
                            seed=args.seed):
        pair = lazy.build()
        result = registrar.register(pair.source, pair.target)
        c = result.correspondences
        if len(c) == 0:
            continue
        source = result.source_keypoints[c[:, 0]].astype(np.float64)  # (C, 3)
        target = result.target_keypoints[c[:, 1]].astype(np.float64)
        inlier = np.linalg.norm(apply_transform(source, pair.T_target_source) - target,
                                axis=1) < threshold
        s, t = filtering._to_tensors(source, target, torch.device('cpu'))
        picked = filtering._candidates(s, t, sigma_d_m=config.sigma_d_m, budget=args.budget)
        by_degree = np.arange(len(c)) if picked is None else picked.numpy()
        by_score = np.argsort(-result.scores, kind='stable')[:args.budget]
        row = {'pair': pair.name, 'C': len(c), 'inliers': int(inlier.sum()),
               'kept_degree': int(inlier[by_degree].sum()),
               'kept_score': int(inlier[by_score].sum())}
        if len(c) > args.budget:
            torch.set_num_threads(1)
            times, keeps = {}, {}
            for budget in (0, args.budget):
                f = replace(config, max_candidates=budget)
                best = float('inf')
                for _ in range(3):
                    start = time.perf_counter()
                    keeps[budget], _ = filtering.filter_from_config(source, target, f)
                    best = min(best, time.perf_counter() - start)
                times[budget] = best
            torch.set_num_threads(args.threads)
            row.update(unbudgeted_s=times[0], budgeted_s=times[args.budget],
                       same_kept=bool(np.array_equal(keeps[0], keeps[args.budget])))
        rows.append(row)
        print(row, file=sys.stderr, flush=True)
    with_inliers = [r for r in rows if r['inliers']]
    print(f"{len(rows)} held-out pairs, C up to {max(r['C'] for r in rows)}: budget "
          f"{args.budget} by consistency kept every inlier on "
          f"{sum(r['kept_degree'] == r['inliers'] for r in with_inliers)} of "
          f"{len(with_inliers)} pairs with inliers; by matching score on "
          f"{sum(r['kept_score'] == r['inliers'] for r in with_inliers)} (least share kept "
          f"{min(r['kept_score'] / r['inliers'] for r in with_inliers):.2f})")
    timed = [r for r in rows if 'budgeted_s' in r]
    for r in timed:
        print(f"  {r['pair']}: C {r['C']}, filtering {r['unbudgeted_s']:.3f} s without the "
              f"budget, {r['budgeted_s']:.3f} s with it (one thread), same kept set: "
              f"{r['same_kept']}")
    return 0


def street(args) -> int:
    """Street-scale scans registered against moved, thinned, noisy copies of themselves."""
    from vrhcf_core import Registrar, RegistrationConfig
    from vrhcf_core.eval.metrics import registration_errors
    from vrhcf_core.transforms import apply_transform, random_transform

    config = RegistrationConfig.preset(args.preset).with_overrides(
        RegistrationConfig.parse_overrides(args.overrides))
    registrar = Registrar(config)
    registrar.warmup()
    totals = []
    for path in args.scans:
        scan = np.load(path).astype(np.float32)[:, :3]
        rng = np.random.default_rng(args.seed)
        for _ in range(args.copies):
            T = random_transform(rng, max_translation_m=2.0)  # T_target_source
            source = scan[rng.random(len(scan)) < 0.6]
            source = apply_transform(source + rng.normal(0.0, 0.02, source.shape),
                                     np.linalg.inv(T)).astype(np.float32)
            result = registrar.register(source, scan)
            re_deg, te_m = registration_errors(result.transformation, T)
            totals.append(result.timings['total'])
            print(f'{path}: {len(source)} -> {len(scan)} points, {totals[-1]:.2f} s, '
                  f'converged {result.converged}, RE {re_deg:.3f} deg, TE {te_m:.3f} m')
    settings = f' ({", ".join(args.overrides)})' if args.overrides else ''
    print(f'{len(totals)} pairs with preset {args.preset!r}{settings}: median '
          f'{statistics.median(totals):.2f} s, max {max(totals):.2f} s')
    return 0


def diagnose(args) -> int:
    """Per-pair stage diagnostics on a simulated suite, and the fitness of right vs wrong."""
    from scipy.spatial import cKDTree
    import torch

    from vrhcf_core.config import RegistrationConfig
    from vrhcf_core.eval.bench import make_suite
    from vrhcf_core.eval.metrics import registration_errors, registration_success
    from vrhcf_core.registrar import Registrar
    from vrhcf_core.transforms import apply_transform

    torch.set_num_threads(args.threads)
    suite = make_suite(args.pairs, seed=args.seed, scenarios=tuple(args.scenarios.split(',')),
                       progress=False)
    config = RegistrationConfig.preset(args.preset).with_stage(**json.loads(args.change))
    registrar = Registrar(config, device='cpu', weights=args.weights)
    rows = []
    for pair in suite:
        start = time.perf_counter()
        result = registrar.register(pair.source, pair.target)
        elapsed = time.perf_counter() - start
        T = pair.T_target_source
        moved = apply_transform(result.source_keypoints, T)
        coverage = (float(np.mean(cKDTree(result.target_keypoints).query(moved)[0] < 0.1))
                    if len(moved) else 0.0)
        c = result.correspondences
        true = (np.linalg.norm(moved[c[:, 0]] - result.target_keypoints[c[:, 1]], axis=1) < 0.1
                if len(c) else np.zeros(0, bool))
        re, te = registration_errors(result.transformation, T)
        row = dict(name=pair.name, category=pair.category, coverage=coverage,
                   ir=float(true.mean()) if len(true) else 0.0, gt=int(true.sum()),
                   kept=int(result.kept_mask.sum()), kept_gt=int(true[result.kept_mask].sum()),
                   kept_inliers=int((result.kept_mask & result.inlier_mask).sum()),
                   inliers=int(result.num_inliers),
                   ok=registration_success(result.transformation, T),
                   accepted=bool(result.converged),
                   fitness=float(result.fitness), re=re, te=te, seconds=elapsed,
                   message=result.message)
        rows.append(row)
        if not args.quiet:
            print(f"{row['name']:24s} cov {coverage:.2f} IR {row['ir']:.3f} gt {row['gt']:3d} "
                  f"kept {row['kept']:3d} kgt {row['kept_gt']:3d} kin {row['kept_inliers']:3d} "
                  f"inl {row['inliers']:3d} ok {int(row['ok'])} "
                  f"acc {int(row['accepted'])} fit {row['fitness']:.2f} RE {re:5.1f} "
                  f"{elapsed:.2f}s {result.message[:50]}", flush=True)
    print(f'\npreset {args.preset} change {args.change} suite seed {args.seed}')
    for category in sorted({r['category'] for r in rows}):
        sub = [r for r in rows if r['category'] == category]
        print(f'  {category:18s} RR {100 * np.mean([r["ok"] for r in sub]):5.1f} %  '
              f'mean cov {np.mean([r["coverage"] for r in sub]):.2f}  '
              f'mean true matches {np.mean([r["gt"] for r in sub]):.1f}')
    good = [r['fitness'] for r in rows if r['ok']]
    bad = [r['fitness'] for r in rows if not r['ok']]
    print(f'  overall RR {100 * np.mean([r["ok"] for r in rows]):.1f} % of {len(rows)}, '
          f'median {np.median([r["seconds"] for r in rows]):.2f} s/pair')
    if good:
        print(f'  fitness of correct results: min {min(good):.2f} median {np.median(good):.2f}')
    if bad:
        print(f'  fitness of wrong results:   max {max(bad):.2f} median {np.median(bad):.2f}')
    wrong_accepted = sum(r['accepted'] and not r['ok'] for r in rows)
    right_rejected = sum(r['ok'] and not r['accepted'] for r in rows)
    print(f'  wrong but accepted: {wrong_accepted}; correct but rejected: {right_rejected}')
    return 0


def _scan_pairs(args):
    """The real-scan pairs of `args` (root, split, variants, pairs_per_scan, seed), each built;
    one that cannot be (no pair in the overlap range) is left out, as by `vrhcf eval`."""
    from vrhcf_core.eval.scans import ScanDataset

    dataset = ScanDataset(args.root, split=args.split, variants=args.variants.split(','),
                          pairs_per_scan=args.pairs_per_scan, seed=args.seed)
    for lazy in dataset:
        try:
            yield lazy.build()
        except RuntimeError as exc:
            print(f'{lazy.name}: not built ({exc})', file=sys.stderr)


def _top1(distance: np.ndarray, partners: list, has: np.ndarray) -> float:
    """Share of the rows with a partner whose least `distance` column is one of them."""
    nearest = np.argmin(distance, axis=1)
    return float(np.mean([nearest[i] in partners[i] for i in np.flatnonzero(has)]))


def matches(args) -> int:
    """Top-1 true-partner rate of the descriptors per patch-scale option (and both z signs)."""
    from scipy.spatial import cKDTree

    from vrhcf_core import Registrar, RegistrationConfig
    from vrhcf_core.transforms import apply_transform

    base = RegistrationConfig.preset(args.preset, seed=args.seed)
    options = [(tuple(float(v) for v in text.split(',')), float(lrf))
               for text in args.scales for lrf in args.lrf_scales]
    registrars = {o: Registrar(base.with_stage(patches={'scales': o[0], 'lrf_scale': o[1]}))
                  for o in options}
    first = options[0]
    hubs = []
    rates: dict[str, list[float]] = {}
    for pair in _scan_pairs(args):
        row = {}
        for option, registrar in registrars.items():
            source = registrar.describe(pair.source, side='source')
            target = registrar.describe(pair.target, side='target')
            moved = apply_transform(source.keypoints.astype(np.float64), pair.T_target_source)
            tree = cKDTree(target.keypoints)
            partners = tree.query_ball_point(moved, args.radius)
            has = np.array([len(p) > 0 for p in partners])
            if has.sum() < args.min_partners:
                break

            distance = -source.descriptors @ target.descriptors.T  # unit rows: same order
            scales, lrf_scale = option
            key = ','.join(f'{v:g}' for v in scales)
            row[key if lrf_scale == 1.0 else f'{key}; frames x{lrf_scale:g}'] = _top1(
                distance, partners, has)
            if option == first and args.linearity:
                radius = registrar.config.patches.radius_m
                source_line = _linearity(source.points, source.keypoints, radius)
                target_line = _linearity(target.points, target.keypoints, radius)
                nearest = np.argmin(distance, axis=1)
                hubs.append((float(np.mean(target_line[nearest])), float(np.mean(target_line))))
                for limit in args.linearity:
                    keep = target_line <= limit
                    kept = np.flatnonzero(keep)
                    near = [set(np.flatnonzero(np.isin(kept, p))) for p in partners]
                    rows = np.array([len(n) > 0 for n in near]) & (source_line <= limit)
                    row[f'{key}; linearity <= {limit:g}'] = (
                        _top1(distance[:, keep], near, rows) if rows.sum() else float('nan'))
            if args.both_signs and len(scales) == 1 and lrf_scale == 1.0:
                grids = registrar.grids(pair.target, side='target')  # the same keypoints
                flipped = registrar.extractor(np.ascontiguousarray(grids[:, :, ::-1, ::-1]))
                row['both signs'] = _top1(np.minimum(distance, -source.descriptors @ flipped.T),
                                          partners, has)
        if len(row) < len(registrars):
            print(f'{pair.name}: fewer than {args.min_partners} keypoints with a partner, '
                  f'left out', file=sys.stderr)
            continue
        for key, value in row.items():
            rates.setdefault(key, []).append(value)
        print(pair.name, ' '.join(f'{k}: {v:.3f}' for k, v in row.items()), file=sys.stderr,
              flush=True)
    pairs = len(next(iter(rates.values()), []))
    print(f'{args.preset}, {args.split} {args.variants}, {pairs} pairs: mean top-1 '
          + ', '.join(f'{k if k == "both signs" else f"scales ({k})"} '
                      f'{100 * np.nanmean(v):.1f} %' for k, v in rates.items()))
    if hubs:
        chosen, every = np.mean(hubs, axis=0)
        print(f'mean linearity of the target keypoints chosen as nearest {chosen:.2f}, of all '
              f'target keypoints {every:.2f}')
    return 0


def _linearity(points: np.ndarray, centers: np.ndarray, radius: float) -> np.ndarray:
    """(l1 - l2) / l1 of the covariance of each centre's neighbours within `radius` (1 with
    fewer than 5 of them): 1 for points on a line, 0 for a plane or a ball."""
    from scipy.spatial import cKDTree

    out = np.ones(len(centers))
    for i, near in enumerate(cKDTree(points).query_ball_point(centers, radius)):
        if len(near) >= 5:
            offsets = points[near] - centers[i]
            values = np.linalg.eigvalsh(offsets.T @ offsets / len(near))[::-1]
            out[i] = (values[0] - values[1]) / max(values[0], 1e-12)
    return out


def scale(args) -> int:
    """RR of `outdoor` with every length x F (F = 5: the preset itself), per scan, and of a
    cascade over the factors in the order given: the first result the verdict accepts, else
    the most confident one."""
    from vrhcf_core import Registrar, RegistrationConfig
    from vrhcf_core.config import scaled
    from vrhcf_core.eval.metrics import registration_success

    outdoor = RegistrationConfig.preset('outdoor', seed=args.seed)
    factor0 = outdoor.patches.radius_m / RegistrationConfig.preset('fast').patches.radius_m  # 5
    registrars = {factor: Registrar(scaled(outdoor, factor / factor0, name='outdoor'))
                  for factor in args.factors}  # outdoor's own settings, its lengths x F / 5
    right: dict[float, dict[str, list[bool]]] = {f: {} for f in args.factors}
    wrong_accepted = dict.fromkeys(args.factors, 0)
    cascade = {'right': 0, 'wrong accepted': 0}
    pairs = 0
    for pair in _scan_pairs(args):
        scan = pair.name.split('/')[0]
        cells, results = [], []
        for factor, registrar in registrars.items():
            result = registrar.register(pair.source, pair.target)
            ok = registration_success(result.transformation, pair.T_target_source)
            right[factor].setdefault(scan, []).append(ok)
            wrong_accepted[factor] += int(result.converged and not ok)
            results.append((ok, result))
            cells.append(f'x{factor:g} {"right" if ok else "wrong"}, '
                         f'{"accepted" if result.converged else "rejected"} '
                         f'{result.confidence:.2f}')
        accepted = [r for r in results if r[1].converged]
        ok, chosen = accepted[0] if accepted else max(results, key=lambda r: r[1].confidence)
        cascade['right'] += int(ok)
        cascade['wrong accepted'] += int(chosen.converged and not ok)
        pairs += 1
        print(pair.name, '; '.join(cells), file=sys.stderr, flush=True)
    for factor, scans in right.items():
        every = [ok for oks in scans.values() for ok in oks]
        print(f'x{factor:g}: RR {100 * np.mean(every):.1f} % of {len(every)} pairs, wrong '
              f'accepted {wrong_accepted[factor]} ('
              + ', '.join(f'{name} {sum(v)}/{len(v)}' for name, v in scans.items()) + ')')
    if len(args.factors) > 1 and pairs:
        order = ' -> '.join(f'x{f:g}' for f in args.factors)
        print(f'cascade {order}: RR {100 * cascade["right"] / pairs:.1f} % of {pairs} pairs, '
              f'wrong accepted {cascade["wrong accepted"]}')
    return 0


def parser() -> argparse.ArgumentParser:
    main_parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog="Without a command, the arguments are compare's (`--root SCANS ...`).")
    sub = main_parser.add_subparsers(dest='command', required=True, metavar='COMMAND')

    p = sub.add_parser('compare', help='vrhcf against FPFH + RANSAC on real-scan pairs')
    p.add_argument('--root', required=True, help='directory of real scans')
    p.add_argument('--split', default='heldout', choices=SPLITS)
    p.add_argument('--pairs-per-scan', type=int, default=3)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--preset', default='auto',
                   help="a preset, or 'auto': the one `vrhcf register` takes on this machine")
    p.add_argument('--threads', type=int, default=0,
                   help="torch threads (0 = torch's default, as `vrhcf register`)")
    p.add_argument('--set', action='append', default=[], metavar='STAGE.FIELD=VALUE',
                   dest='overrides', help='override a field of the preset, as `vrhcf register '
                   '--set` (repeatable)')
    p.add_argument('--json', default=None, help='write the results here')

    p = sub.add_parser('stages', help='per stage, per side, cold vs warm, peak memory')
    p.add_argument('--preset', default='fast')
    p.add_argument('--repeats', type=int, default=5)
    p.add_argument('--points', type=int, default=20000)
    p.add_argument('--seed', type=int, default=4)
    p.add_argument('--threads', type=int, default=1, help='torch threads')
    p.add_argument('--weights', default=None)
    p.add_argument('--random-weights', action='store_true')
    p.add_argument('--device', default='cpu')

    p = sub.add_parser('keypoints', help='RR against time per keypoint budget')
    p.add_argument('--scans', default=None, help='folder of real scans')
    p.add_argument('--split', default='validation', choices=('validation', 'heldout'),
                   help='which of their pairs: validation (for choosing a budget; the '
                        'default) or the held-out scans (for reporting one)')
    p.add_argument('--pairs-per-scan', type=int, default=3)
    p.add_argument('--sim', default=None, help='3DCSR-style folder of simulated pairs')
    p.add_argument('--budgets', type=int, nargs='+', default=[750, 1000, 1500, 2000, 3000])
    p.add_argument('--preset', default='fast')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--threads', type=int, default=1)
    p.add_argument('--output', default=None, help='JSON with every row')
    p.add_argument('--plot', default=None, help='PNG of RR against median time')

    p = sub.add_parser('correspondences', help='inliers kept by the correspondence budget')
    p.add_argument('--root', required=True, help='directory of real scans')
    p.add_argument('--budget', type=int, default=1000)
    p.add_argument('--pairs-per-scan', type=int, default=3)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--threads', type=int, default=2)

    p = sub.add_parser('street', help='street-scale scans against copies of themselves')
    p.add_argument('scans', nargs='+', help='N x 3 .npy scans in metres')
    p.add_argument('--preset', default='outdoor')
    p.add_argument('--copies', type=int, default=3)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--set', action='append', default=[], metavar='STAGE.FIELD=VALUE',
                   dest='overrides', help="a setting over the preset's (repeatable), as "
                                          "`vrhcf register --set`")

    p = sub.add_parser('diagnose', help='per-pair stage diagnostics on a simulated suite')
    p.add_argument('--preset', default='fast')
    p.add_argument('--pairs', type=int, default=6, help='pairs per category')
    p.add_argument('--scenarios', default='kinect-sfm,kinect-lidar')
    p.add_argument('--seed', type=int, default=777,
                   help='suite seed (the bench uses vrhcf_core.eval.bench.SUITE_SEED)')
    p.add_argument('--change', default='{}',
                   help='JSON stage overrides, e.g. \'{"keypoints": {"spacing_m": 0.1}}\'')
    p.add_argument('--weights', default=None)
    p.add_argument('--threads', type=int, default=1)
    p.add_argument('--quiet', action='store_true', help='summary only')

    p = sub.add_parser('matches', help="descriptors' true-partner top-1 per patch scale")
    p.add_argument('--root', required=True, help='directory of real scans')
    p.add_argument('--split', default='validation', choices=SPLITS)
    p.add_argument('--variants', default='lidar')
    p.add_argument('--pairs-per-scan', type=int, default=3)
    p.add_argument('--preset', default='fast')
    p.add_argument('--scales', nargs='+', default=['1', '2', '1,3'],
                   help='patches.scales options, each comma-separated factors')
    p.add_argument('--lrf-scales', nargs='+', default=['1'],
                   help='patches.lrf_scale options (frames from wider patches), each with '
                        'every --scales option')
    p.add_argument('--linearity', nargs='*', type=float, default=[],
                   help='also the top-1 without the keypoints more linear than each of these')
    p.add_argument('--both-signs', action='store_true',
                   help='also one radius matched against both z signs of the target frames')
    p.add_argument('--radius', type=float, default=0.1,
                   help='a target keypoint this close to the true position is a partner (m)')
    p.add_argument('--min-partners', type=int, default=5)
    p.add_argument('--seed', type=int, default=0)

    p = sub.add_parser('scale', help="outdoor's RR with every length x F instead of x5")
    p.add_argument('--root', required=True, help='directory of street-scale real scans')
    p.add_argument('--split', default='validation', choices=SPLITS)
    p.add_argument('--variants', default='density,sfm,lidar,lidar_unseen,rig')
    p.add_argument('--pairs-per-scan', type=int, default=2)
    p.add_argument('--factors', nargs='+', type=float, default=[5.0, 3.0, 2.0])
    p.add_argument('--seed', type=int, default=0)
    return main_parser


COMMANDS = {'compare': compare, 'stages': stages, 'keypoints': keypoints,
            'correspondences': correspondences, 'street': street, 'diagnose': diagnose,
            'matches': matches, 'scale': scale}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] not in COMMANDS and argv[0] not in ('-h', '--help'):
        argv = ['compare', *argv]  # `bench_register.py --root SCANS` is compare
    args = parser().parse_args(argv)
    if args.command == 'keypoints' and not args.scans and not args.sim:
        parser().error('keypoints: give --scans and/or --sim')
    return COMMANDS[args.command](args)


if __name__ == '__main__':
    status = main()
    # every figure above is this machine's: name it (CPU, ISA, torch, kernels chosen)
    print(machine_summary(), file=sys.stderr)
    sys.exit(status)
