"""`vrhcf bench`: one fixed, seeded suite; presets, baselines and ablations side by side.

The suite is simulated cross-source pairs (kinect-sfm and kinect-lidar, easy and hard) with
fixed seeds, so every number in one run compares methods on identical pairs. Ablations follow the
paper's Table 5 on the best available network preset (`fast` when its weights are shipped, else
`handcrafted`): MSN vs whole-sphere normalization, SCG vs MNN, HCF vs no filtering (and a
single-stage SC2).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
import logging
import sys
import time
from typing import Optional

import numpy as np

from vrhcf_core.config import RegistrationConfig
from vrhcf_core.eval.evaluation import evaluate_method, write_report

__all__ = ['SimulatedPair', 'bench_methods', 'make_suite', 'run_bench']

LOGGER = logging.getLogger(__name__)
SCENARIOS = ('kinect-sfm', 'kinect-lidar')
DIFFICULTIES = ('easy', 'hard')
SUITE_SEED = 20240710  # fixed: the standard suite never changes between runs
FPFH_VOXELS_M = (0.03, 0.05, 0.08)
SPHERE_ABLATION_WEIGHTS = 'fast_sphere'  # shipped weights of the retrained sphere ablation


@dataclass
class SimulatedPair:
    name: str
    category: str
    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray

    def load(self):
        return self.source, self.target


def make_suite(pairs_per_category: int, *, seed: int = SUITE_SEED,
               scenarios=SCENARIOS, difficulties=DIFFICULTIES, progress: bool = True):
    from tqdm import tqdm

    from vrhcf_core.sim import make_pair

    jobs = [(s, d, i) for s in scenarios for d in difficulties for i in range(pairs_per_category)]
    suite = []
    for k, (scenario, difficulty, i) in enumerate(tqdm(jobs, desc='simulating suite',
                                                       disable=not progress, file=sys.stderr)):
        pair = None
        for retry in range(10):  # a room with no usable view is replaced by the next seed
            try:
                pair = make_pair(seed + 7919 * k + 104729 * retry, scenario=scenario,
                                 difficulty=difficulty)
                break
            except RuntimeError as exc:
                LOGGER.warning('suite pair %d: %s; using the next seed', k, exc)
        if pair is None:
            raise RuntimeError(f'suite pair {k}: no usable {scenario} room in 10 seeds')
        category = f'{scenario.replace("-", "_")}/{difficulty}'
        suite.append(SimulatedPair(f'{category}/{i:03d}', category, pair.source, pair.target,
                                   np.asarray(pair.T_target_source, dtype=np.float64)))
    return suite


def _network_preset() -> str:
    from vrhcf_core.weights import has_shipped_weights

    return 'fast' if has_shipped_weights('fast') else 'handcrafted'


def bench_methods(*, quick: bool, include_paper: bool = False) -> list[tuple[str, object]]:
    """(name, config-or-baseline-spec) in table order."""
    base = _network_preset()
    cfg = RegistrationConfig.preset(base)
    methods: list[tuple[str, object]] = []
    if base == 'fast':
        methods.append(('vrhcf:fast', cfg))
    methods.append(('vrhcf:handcrafted', RegistrationConfig.preset('handcrafted')))
    if include_paper:
        methods.append(('vrhcf:paper', RegistrationConfig.preset('paper')))
    methods += [('fpfh-ransac', 'fpfh-ransac'), ('fpfh-fgr', 'fpfh-fgr'), ('icp', 'icp')]
    from vrhcf_core.weights import has_shipped_weights

    sphere = cfg.with_stage(voxel_grid={'normalization': 'sphere'})
    if base == 'fast' and has_shipped_weights(SPHERE_ABLATION_WEIGHTS):
        # the paper's ablation: a network trained on sphere-normalized grids (same data, same
        # schedule as the shipped MSN network), not the MSN network fed sphere grids
        methods.append((f'ablation {base} sphere-norm (retrained)',
                        replace(sphere, weights_preset=SPHERE_ABLATION_WEIGHTS)))
    else:
        methods.append((f'ablation {base} sphere-norm', sphere))
    ablations = [
        ('mnn', {'matching': {'method': 'mnn'}}),
        ('no-filter', {'filtering': {'method': 'none'}}),
    ]
    if not quick:
        ablations.append(('sc2', {'filtering': {'method': 'sc2'}}))
    for label, change in ablations:
        methods.append((f'ablation {base} {label}', cfg.with_stage(**change)))
    if base != 'handcrafted':
        # The same swap on the descriptor that needs no training.
        methods.append(('ablation handcrafted sphere-norm', RegistrationConfig.preset(
            'handcrafted').with_stage(voxel_grid={'normalization': 'sphere'})))
    return methods


def _pick_voxel(spec: str, calibration, *, seed: int) -> float:
    from vrhcf_core.eval.baselines import make_method

    best, best_key = FPFH_VOXELS_M[0], None
    for voxel in FPFH_VOXELS_M:
        records = evaluate_method(make_method(spec, voxel_size_m=voxel, seed=seed), calibration,
                                  method_name=f'{spec}@{voxel}', progress=False)
        rr = np.mean([r.success for r in records])
        re = np.mean([min(r.re_deg, 180.0) for r in records])
        key = (rr, -re)
        if best_key is None or key > best_key:
            best, best_key = voxel, key
    return best


def run_bench(*, pairs_per_category: int, quick: bool, device: str = 'auto', seed: int = 0,
              output: Optional[str] = None, markdown: Optional[str] = None,
              plots: Optional[str] = None, include_paper: bool = False) -> dict:
    from vrhcf_core.eval.baselines import make_method
    from vrhcf_core.registrar import Registrar

    start = time.perf_counter()
    suite = make_suite(pairs_per_category)
    records, voxels = [], {}
    for name, spec in bench_methods(quick=quick, include_paper=include_paper):
        if isinstance(spec, str):
            if quick:
                voxel = 0.05
            else:  # each baseline at its best voxel size on a calibration subset of the suite
                calibration = suite[::max(1, pairs_per_category // 2)]
                voxel = _pick_voxel(spec, calibration, seed=seed)
            voxels[name] = voxel
            method = make_method(spec, voxel_size_m=voxel, seed=seed)
            name = f'{name} ({voxel:.2f} m)'
        else:
            method = Registrar(spec, device=device)
        print(f'bench: {name}', file=sys.stderr)
        records += evaluate_method(method, suite, method_name=name)
    wall = time.perf_counter() - start
    report = write_report(records, output=output, markdown=markdown, plots=plots,
                          title=f'vrhcf bench ({len(suite)} pairs, wall {wall:.0f} s)',
                          extra={'wall_time_s': wall, 'baseline_voxels_m': voxels,
                                 'pairs_per_category': pairs_per_category, 'quick': quick})
    print(f'bench wall time {wall:.0f} s', file=sys.stderr)
    return report
