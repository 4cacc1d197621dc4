"""`vrhcf info`: this machine, the kernels chosen on it, and a short self-benchmark.

    vrhcf info                 # about 10 s; paste the output into a bug report
    vrhcf info --seconds 3 --json info.json

Prints the CPU (model, ISA features that decide the fast paths), the torch build, the kernel
choices (`vrhcf_core/kernels.py`: each fast path measured against float32 on this CPU), then
times the pieces that differ most between CPUs: SC2's product at 1000 correspondences on both
paths, the network per patch on the chosen path and on float32, and whole registrations of a
synthetic room-sized pair with the default preset (median total and stages).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import statistics
import sys
import time

__all__ = ['add_arguments', 'run']


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--seconds', type=float, default=10.0,
                        help='time budget of the self-benchmark (0 = none; default 10)')
    parser.add_argument('--preset', default=None, help='preset to benchmark (default: fast)')
    parser.add_argument('--threads', type=int, default=0,
                        help="torch CPU threads (0 = torch's default)")
    parser.add_argument('--json', default=None, help='write the report here as well')


def _ms_per_call(function, budget_s: float, *, min_calls: int = 2) -> float:
    function()
    times = []
    start = time.perf_counter()
    while len(times) < min_calls or time.perf_counter() - start < budget_s:
        began = time.perf_counter()
        function()
        times.append(time.perf_counter() - began)
        if len(times) >= 50:
            break
    return 1e3 * statistics.median(times)


def _sc2_figures(budget_s: float) -> dict:
    import torch

    generator = torch.Generator().manual_seed(0)
    hard = (torch.rand(1000, 1000, generator=generator) < 0.3).to(torch.int8)
    hard32 = hard.float()
    figures = {'n': 1000, 'fp32_ms': _ms_per_call(lambda: hard32 @ hard32, budget_s / 2)}
    if hasattr(torch, '_int_mm'):
        # one call first: on a CPU without int8 kernels a single product can take seconds
        began = time.perf_counter()
        torch._int_mm(hard, hard)
        first = time.perf_counter() - began
        figures['int8_ms'] = (1e3 * first if first > budget_s / 2 else
                              _ms_per_call(lambda: torch._int_mm(hard, hard), budget_s / 2))
    return figures


def _network_figures(registrar, budget_s: float) -> dict:
    import torch

    from vrhcf_core.inference import _probe_grids, fuse_for_inference

    model = registrar.extractor.model
    if model is None:
        return {}
    grids = _probe_grids(model.grid, 256)
    figures = {}
    twins = {'chosen': registrar.extractor.runner, 'fp32': fuse_for_inference(model, 'fp32')}
    for name, twin in twins.items():
        with torch.inference_mode():
            ms = _ms_per_call(lambda twin=twin: twin(grids), budget_s / 2)
        figures[f'{name}_ms_per_patch'] = ms / len(grids)
    figures['chosen_precision'] = twins['chosen'].precision
    return figures


def _registration_figures(registrar, budget_s: float) -> dict:
    from vrhcf_core.registrar import synthetic_room_pair

    source, target, _ = synthetic_room_pair()
    totals, stages = [], {}
    start = time.perf_counter()
    while not totals or (time.perf_counter() - start < budget_s and len(totals) < 20):
        result = registrar.register(source, target)
        totals.append(result.timings['total'])
        for key, value in result.timings.items():
            stages.setdefault(key, []).append(value)
    return {'pairs': len(totals), 'points': [len(source), len(target)],
            'median_total_s': statistics.median(totals),
            'median_stage_s': {k: statistics.median(v) for k, v in stages.items()
                               if k != 'total'}}


def run(args: argparse.Namespace) -> int:
    import torch

    from vrhcf_core import kernels
    from vrhcf_core.config import RegistrationConfig
    from vrhcf_core.filtering import _sc2_path
    from vrhcf_core.registrar import Registrar, default_preset

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    info = kernels.cpu_info()
    print(f"CPU        {info['model']} ({info['machine']}, {info['usable_cpus']} usable of "
          f"{info['logical_cpus']} logical CPUs)")
    print(f"ISA        {' '.join(info['isa']) or 'none of the listed'}")
    print(f"torch      {info['torch']}, CPU capability {info['torch_cpu_capability']}, "
          f"{torch.get_num_threads()} threads, oneDNN {'yes' if info['mkldnn'] else 'no'} "
          f"(bf16 {'yes' if info['mkldnn_bf16'] else 'no'}), MKL "
          f"{'yes' if info['mkl'] else 'no'}")
    if info['env']:
        print('env        ' + ', '.join(f'{k}={v}' for k, v in info['env'].items()))
    preset = args.preset or default_preset()
    registrar = Registrar(RegistrationConfig.preset(preset))
    _ = registrar.extractor.runner  # the network's kernel choices
    _sc2_path()
    print('kernels    ' + '\n           '.join(c.describe() for c in kernels.choices()))
    print(f'preset     {preset} ' + ('(given)' if args.preset else
                                    "(this machine's default: fast where its network's bf16 "
                                    'twin is taken or on a GPU, else lite)'))
    report = {'cpu': info, 'preset': preset,
              'kernels': [c.__dict__ for c in kernels.choices()]}
    if args.seconds > 0:
        budget = args.seconds
        report['sc2'] = _sc2_figures(0.15 * budget)
        sc2 = report['sc2']
        print(f"SC2 n=1000 fp32 {sc2['fp32_ms']:.1f} ms"
              + (f", int8 {sc2['int8_ms']:.1f} ms" if 'int8_ms' in sc2 else '')
              + f' (one product, {torch.get_num_threads()} threads)')
        report['network'] = _network_figures(registrar, 0.25 * budget)
        net = report['network']
        if net:
            print(f"network    {net['chosen_precision']} {net['chosen_ms_per_patch']:.3f} ms "
                  f"per patch, fp32 {net['fp32_ms_per_patch']:.3f} ms (batches of 256)")
        report['registration'] = _registration_figures(registrar, 0.6 * budget)
        reg = report['registration']
        stages = ', '.join(f'{k} {v * 1e3:.0f}' for k, v in sorted(
            reg['median_stage_s'].items(), key=lambda kv: -kv[1])
            if k not in ('feature_total', 'pose_total'))
        print(f"register   preset {preset!r}, synthetic room {reg['points'][0]} -> "
              f"{reg['points'][1]} points, {reg['pairs']} runs: median "
              f"{reg['median_total_s']:.3f} s ({stages} ms)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=1, default=str) + '\n')
        print(f'wrote {args.json}', file=sys.stderr)
    return 0
