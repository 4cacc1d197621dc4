"""Time the 3DCCN descriptor network for candidate CPU configurations and the paper preset.

    .venv/bin/python benchmarks/bench_network.py                  # all candidates, 2 threads
    .venv/bin/python benchmarks/bench_network.py --only config-fast fast-p --paper-patches 0
    .venv/bin/python benchmarks/bench_network.py --threads 1     # robust on a busy machine
    .venv/bin/python benchmarks/bench_network.py --threads 1 --inference  # shipped net vs twins

Prints one row per configuration: grid (R, Lat, Lon), channels, parameters, multiply-adds per
patch and milliseconds per patch of an eager forward pass in eval mode under
`torch.inference_mode()`, batched like the pipeline does (wall-clock minimum and median, and
process CPU time). The paper net is timed on a few small batches only (~30-50 ms per patch on a
2-core CPU).

On a machine busy with other processes two OpenMP threads can be several times slower than one
(a descheduled thread stalls every barrier); one thread's CPU time is then the stable number.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch
from torch import nn

from vrhcf_core.network import CylindricalConvNet

# name -> (grid (R, Lat, Lon), channels_3d, channels_2d, descriptor_dim)
CANDIDATES: dict[str, tuple[tuple[int, int, int], tuple[int, ...], tuple[int, ...], int]] = {
    'design-tiny': ((7, 12, 24), (8, 16, 32), (64, 64), 32),  # DESIGN.md's measured tiny net
    'config-fast': ((8, 8, 24), (8, 16, 32), (32, 32), 32),  # config.py's fast preset (d6a0b9a)
    'fast-p': ((8, 8, 24), (8, 16, 32), (32, 64, 64), 32),
    'fast-a': ((7, 12, 24), (8, 16, 32), (32, 32), 32),
    'fast-l': ((7, 12, 24), (8, 16, 32), (32, 32, 32), 32),
    'fast-o': ((7, 12, 24), (8, 16, 32), (32, 64, 64), 32),
    'fast-n': ((7, 8, 24), (8, 16, 32), (32, 64, 64), 32),
    'fast-e': ((7, 10, 20), (8, 16, 32), (32, 32, 32), 32),
    'fast-c': ((7, 8, 16), (8, 16, 32), (64, 64), 32),
    'fast-d': ((5, 10, 20), (8, 16), (32, 64), 32),
    'fast-j': ((7, 12, 24), (4, 8, 16), (32, 32), 32),
    'fast-f': ((9, 12, 24), (8, 16, 32, 32), (32, 32), 32),
}
PAPER = ((15, 20, 40), (8, 16, 32, 64, 64, 128, 128), (256, 256, 128, 128, 64, 64), 32)


def build(spec) -> CylindricalConvNet:
    grid, channels_3d, channels_2d, descriptor_dim = spec
    return CylindricalConvNet(grid=grid, channels_3d=channels_3d, channels_2d=channels_2d,
                              descriptor_dim=descriptor_dim).eval()


def multiply_adds_per_patch(model: CylindricalConvNet) -> int:
    """Sum over convolutions of output elements times the kernel's input fan-in."""
    total = 0

    def hook(module: nn.Module, _inputs, output: torch.Tensor) -> None:
        nonlocal total
        fan_in = module.in_channels // module.groups
        for k in module.kernel_size:
            fan_in *= k
        total += output[0].numel() * fan_in

    handles = [m.register_forward_hook(hook) for m in model.modules()
               if isinstance(m, (nn.Conv2d, nn.Conv3d))]
    with torch.inference_mode():
        model(torch.rand(1, *model.grid))
    for handle in handles:
        handle.remove()
    return total


def time_models(models: list[CylindricalConvNet], *, num_patches: int, batch_size: int,
                repeats: int) -> list[dict[str, float]]:
    """Milliseconds per patch of each model: wall min / median and process CPU time min.

    Models take turns within every repeat, so a burst of load from other processes on a shared
    machine hits all of them alike; the minimum is the best estimate of the unloaded time. CPU
    time counts all threads (about `threads` x wall when the machine is otherwise idle).
    """
    inputs = [torch.rand(num_patches, *model.grid) for model in models]  # (N, R, Lat, Lon)
    wall: list[list[float]] = [[] for _ in models]
    cpu: list[list[float]] = [[] for _ in models]
    with torch.inference_mode():
        # Pass 0 is warm-up: oneDNN creates a primitive per input shape (also for the last,
        # partial batch).
        for repeat in range(repeats + 1):
            for i, (model, grids) in enumerate(zip(models, inputs)):
                wall_start, cpu_start = time.perf_counter(), time.process_time()
                for first in range(0, num_patches, batch_size):
                    model(grids[first:first + batch_size])
                if repeat:
                    wall[i].append((time.perf_counter() - wall_start) / num_patches * 1e3)
                    cpu[i].append((time.process_time() - cpu_start) / num_patches * 1e3)
    return [{'wall_min': min(w), 'wall_median': statistics.median(w), 'cpu_min': min(c)}
            for w, c in zip(wall, cpu)]


def describe(name: str, model: CylindricalConvNet, timing: dict[str, float]) -> str:
    channels = (f'{"-".join(map(str, model.channels_3d))} | '
                f'{"-".join(map(str, model.channels_2d))} -> {model.descriptor_dim}')
    return (f'{name:12s} {",".join(map(str, model.grid)):10s} {channels:40s} '
            f'{model.num_parameters():9d} {multiply_adds_per_patch(model) / 1e6:7.1f} '
            f'{timing["wall_min"]:9.3f} {timing["wall_median"]:7.3f} {timing["cpu_min"]:7.3f}')


def time_inference(args) -> int:
    """ms per patch of the shipped fast network and its inference twins, and how far the twins'
    descriptors are from the training network's (minimum cosine) on random sparse grids."""
    import torch.nn.functional as F

    from vrhcf_core import RegistrationConfig
    from vrhcf_core.inference import bf16_supported, fuse_for_inference
    from vrhcf_core.network import network_for
    from vrhcf_core.weights import load_weights, shipped_weights_path

    config = RegistrationConfig.preset('fast')
    net = network_for(config)
    load_weights(net, shipped_weights_path('fast'))
    net.eval()
    models = {'training net (fp32)': net, 'twin fp32': fuse_for_inference(net, 'fp32')}
    if bf16_supported():
        models['twin bf16'] = fuse_for_inference(net, 'bf16')
    timings = time_models(list(models.values()), num_patches=args.patches,
                          batch_size=args.batch, repeats=args.repeats)
    grids = torch.rand(512, *net.grid) ** 3
    with torch.inference_mode():
        reference = net(grids)
        print(f'torch {torch.__version__}, {torch.get_num_threads()} threads, batch {args.batch},'
              f' {args.patches} patches x {args.repeats} repeats; ms per patch')
        for (name, model), timing in zip(models.items(), timings):
            cosine = F.cosine_similarity(model(grids), reference).min().item()
            print(f'{name:22s} wall min {timing["wall_min"]:.3f}  median '
                  f'{timing["wall_median"]:.3f}  cpu min {timing["cpu_min"]:.3f}  '
                  f'min cosine to the training net {cosine:.6f}')
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--threads', type=int, default=2, help='torch intra-op threads')
    parser.add_argument('--patches', type=int, default=1000, help='patches per timed pass')
    parser.add_argument('--batch', type=int, default=256, help='patches per forward call')
    parser.add_argument('--repeats', type=int, default=5, help='timed passes after one warm-up')
    parser.add_argument('--only', nargs='*', default=None, help='candidate names to run')
    parser.add_argument('--inference', action='store_true',
                        help="the fast preset's shipped network against its inference twins "
                             '(vrhcf_core/inference.py: fp32 and bf16), then exit')
    parser.add_argument('--paper-patches', type=int, default=16,
                        help='patches for the slow paper-size net in batches of 8 (0: skip it)')
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    names = args.only if args.only else list(CANDIDATES)
    unknown = [name for name in names if name not in CANDIDATES]
    if unknown:
        parser.error(f'unknown candidates {unknown}; known: {sorted(CANDIDATES)}')

    if args.inference:
        return time_inference(args)
    print(f'torch {torch.__version__}, {torch.get_num_threads()} threads, '
          f'batch {args.batch}, {args.patches} patches x {args.repeats} repeats; ms per patch')
    print(f'{"name":12s} {"R,Lat,Lon":10s} {"channels 3d | 2d -> D":40s} '
          f'{"params":>9s} {"MMAC":>7s} {"wall min":>9s} {"median":>7s} {"cpu min":>7s}')
    models = [build(CANDIDATES[name]) for name in names]
    timings = time_models(models, num_patches=args.patches, batch_size=args.batch,
                          repeats=args.repeats)
    for name, model, timing in zip(names, models, timings):
        print(describe(name, model, timing), flush=True)
    if not args.paper_patches:
        return 0
    paper = build(PAPER)
    (timing,) = time_models([paper], num_patches=args.paper_patches, batch_size=8, repeats=2)
    print(describe('paper', paper, timing), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
