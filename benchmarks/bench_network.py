"""Time the 3DCCN descriptor network: candidate CPU sizes, the inference twins, an int8 copy.

    .venv/bin/python benchmarks/bench_network.py candidates          # all candidates, 2 threads
    .venv/bin/python benchmarks/bench_network.py candidates --only config-fast fast-p \\
        --paper-patches 0
    .venv/bin/python benchmarks/bench_network.py candidates --threads 1  # robust on a busy CPU
    .venv/bin/python benchmarks/bench_network.py inference --threads 1  # shipped net vs twins
    .venv/bin/python benchmarks/bench_network.py int8 --threads 1 --root SCANS  # int8 copy
    .venv/bin/python benchmarks/bench_network.py int8 --threads 1 --onnx --root SCANS

`candidates` prints one row per configuration: grid (R, Lat, Lon), channels, parameters,
multiply-adds per patch and milliseconds per patch of an eager forward pass in eval mode under
`torch.inference_mode()`, batched like the pipeline does (wall-clock minimum and median, and
process CPU time). The paper net is timed on a few small batches only (~30-50 ms per patch on a
2-core CPU).

`inference`: the fast preset's shipped network against its inference twins
(vrhcf_core/inference.py: fp32 and bf16), ms per patch and the twins' least cosine to the
training network's descriptors.

`int8` measures an int8 copy of the fast preset's shipped network (post-training static
quantization with torch.ao FX, calibrated on the grids of training-split scans under `--root`)
against the shipped inference twins (bf16 and fp32), on the grids of held-out scans: ms per
patch, cosine to the fp32 twin's descriptors and the share of grids whose nearest fp32
descriptor is their own. A measurement only: the product never runs the int8 copy. With
`--onnx` the fp32 twin is also exported to ONNX and run in ONNX Runtime's CPU provider, as it is
and quantized to int8 (static QDQ, per-channel weights, the same calibration grids); that needs
`.venv/bin/pip install onnx onnxruntime onnxscript` (not dependencies of the package).

On a machine busy with other processes two OpenMP threads can be several times slower than one
(a descheduled thread stalls every barrier); one thread's CPU time is then the stable number.
"""
from __future__ import annotations

import argparse
from pathlib import Path
import statistics
import sys
import time
import warnings

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

from vrhcf_core.kernels import machine_summary
from vrhcf_core.network import CylindricalConvNet, circular_pad_longitude

# name -> (grid (R, Lat, Lon), channels_3d, channels_2d, descriptor_dim)
CANDIDATES: dict[str, tuple[tuple[int, int, int], tuple[int, ...], tuple[int, ...], int]] = {
    'design-tiny': ((7, 12, 24), (8, 16, 32), (64, 64), 32),  # the first CPU-sized candidate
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


def time_models(models: list[nn.Module], *, num_patches: int, batch_size: int,
                repeats: int, grids: torch.Tensor | None = None) -> list[dict[str, float]]:
    """Milliseconds per patch of each model: wall min / median and process CPU time min.

    Models take turns within every repeat, so a burst of load from other processes on a shared
    machine hits all of them alike; the minimum is the best estimate of the unloaded time. CPU
    time counts all threads (about `threads` x wall when the machine is otherwise idle). Each
    model runs on random grids of its own `grid` shape, or on the first `num_patches` of
    `grids` (N, R, Lat, Lon) when given (all models alike).
    """
    if grids is None:
        inputs = [torch.rand(num_patches, *model.grid) for model in models]  # (N, R, Lat, Lon)
    else:
        num_patches = min(num_patches, len(grids))
        inputs = [grids[:num_patches]] * len(models)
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
    """ms per patch of a preset's shipped network and its inference twins, and how far the
    twins' descriptors are from the training network's (minimum cosine) on random sparse
    grids."""
    from vrhcf_core import RegistrationConfig
    from vrhcf_core.inference import bf16_supported, fuse_for_inference
    from vrhcf_core.network import network_for
    from vrhcf_core.weights import load_weights, shipped_weights_path

    config = RegistrationConfig.preset(args.preset)
    net = network_for(config)
    load_weights(net, shipped_weights_path(args.preset))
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


class _PlainFloatNet(nn.Module):
    """The fp32 inference twin's folded layers as plain `nn.Conv2d` modules (what torch.ao FX
    quantizes): input transform already applied, (B, R, Lat, Lon) -> (B, D, Lat, 1), the max
    over longitude taken; the latitude head stays outside (`_Int8Net`)."""

    def __init__(self, twin) -> None:
        super().__init__()
        self.pad_3d, self.pad_2d = twin.pad_3d, twin.pad_2d
        self.layers_3d = nn.ModuleList(
            nn.Sequential(self._conv(weight, bias, padding=(1, 0), dilation=(1, 1)), nn.ReLU())
            for weight, bias in zip(twin.weights_3d, twin.biases_3d))
        self.layers_2d = nn.ModuleList()
        for (dilation, pad, relu), weight, bias in zip(twin.layout_2d, twin.weights_2d,
                                                       twin.biases_2d):
            if pad[0] != pad[1]:
                raise NotImplementedError(f'uneven latitude padding {pad} (an even kernel)')
            conv = self._conv(weight, bias, padding=(pad[0], 0), dilation=dilation)
            self.layers_2d.append(nn.Sequential(conv, nn.ReLU()) if relu else conv)

    @staticmethod
    def _conv(weight: torch.Tensor, bias: torch.Tensor, *, padding: tuple[int, int],
              dilation: tuple[int, int]) -> nn.Conv2d:
        conv = nn.Conv2d(weight.shape[1], weight.shape[0], tuple(weight.shape[2:]),
                         padding=padding, dilation=dilation)
        conv.weight.data = weight.detach().float().contiguous().clone()
        conv.bias.data = bias.detach().float().clone()
        return conv

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = circular_pad_longitude(x, self.pad_3d, self.pad_3d)
        for layer in self.layers_3d:
            x = layer(x)
        x = circular_pad_longitude(x, *self.pad_2d)
        for layer in self.layers_2d:
            x = layer(x)
        return F.max_pool2d(x, kernel_size=(1, x.shape[3]))


class _Int8Net(nn.Module):
    """Grids (B, R, Lat, Lon) -> L2-normalized descriptors (B, D), as the twins: the twin's input
    transform, then `body` (a `_PlainFloatNet`, quantized or not), then the twin's float32
    latitude head (or the max over latitude without one)."""

    def __init__(self, twin, body: nn.Module) -> None:
        super().__init__()
        self.grid, self.input_transform = twin.grid, twin.input_transform
        self.body, self.latitude_head = body, twin.latitude_head

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.float()
        if self.input_transform == 'sqrt':  # as the twin: not clamped to 0
            x = x.clamp_min(torch.finfo(torch.float32).tiny).sqrt()
        x = self.body(x.contiguous(memory_format=torch.channels_last)).float()  # (B, D, Lat, 1)
        if self.latitude_head is None:
            x = x.amax(dim=(2, 3))
        else:
            x = self.latitude_head(x[..., 0].flatten(1))
        return F.normalize(x, dim=1)


def scan_grids(registrar, paths, side: str = 'target') -> torch.Tensor:
    """(K, R, Lat, Lon) float32 spherical grids the registrar's network gets for each scan in
    `paths` described as `side` (loaded as `ScanDataset` loads them), concatenated."""
    from vrhcf_core.eval.scans import load_scan

    return torch.from_numpy(np.concatenate([registrar.grids(load_scan(path), side=side)
                                            for path in paths]))


def batched(model: nn.Module, grids: torch.Tensor, batch_size: int) -> torch.Tensor:
    """`model` over `grids` in batches of `batch_size`, the outputs concatenated."""
    return torch.cat([model(grids[first:first + batch_size])
                      for first in range(0, len(grids), batch_size)])


class _OrtNet(nn.Module):
    """An ONNX Runtime CPU session as a module: grids (B, R, Lat, Lon) -> descriptors (B, D)."""

    def __init__(self, path, threads: int) -> None:
        super().__init__()
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
        self.session = onnxruntime.InferenceSession(str(path), options,
                                                    providers=['CPUExecutionProvider'])
        self.input_name = self.session.get_inputs()[0].name

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(self.session.run(None, {self.input_name: x.float().numpy()})[0])


def onnx_models(net, calibration: torch.Tensor, *, batch_size: int,
                threads: int) -> dict[str, nn.Module]:
    """The fp32 twin of ``net`` exported to ONNX (torch.onnx, dynamo) and run by ONNX Runtime,
    as it is and quantized to int8 (onnxruntime.quantization.quantize_static: QDQ, per-channel
    int8 weights, uint8 activations calibrated on ``calibration``)."""
    import contextlib
    import io
    import logging
    import shutil
    import tempfile

    try:
        from onnxruntime.quantization import (
            CalibrationDataReader,
            QuantFormat,
            QuantType,
            quantize_static,
        )
    except ImportError as error:
        raise SystemExit(f'--onnx needs ONNX Runtime and the exporter ({error}): '
                         '.venv/bin/pip install onnx onnxruntime onnxscript') from None
    from vrhcf_core.inference import fuse_for_inference

    twin = fuse_for_inference(net, 'fp32')
    twin.fused_relu = False  # oneDNN's fused convolution + ReLU has no ONNX form

    class Batches(CalibrationDataReader):
        def __init__(self) -> None:
            self.first = 0

        def get_next(self):
            if self.first >= len(calibration):
                return None
            batch = calibration[self.first:self.first + batch_size].numpy()
            self.first += batch_size
            return {'grids': batch}

    directory = Path(tempfile.mkdtemp(prefix='vrhcf-onnx-'))
    fp32_path, int8_path = directory / 'twin_fp32.onnx', directory / 'twin_int8.onnx'
    with contextlib.redirect_stdout(io.StringIO()):  # the exporter's progress lines
        torch.onnx.export(twin, (calibration[:batch_size],), str(fp32_path), dynamo=True,
                          input_names=['grids'], output_names=['descriptors'],
                          dynamic_shapes={'x': {0: torch.export.Dim('batch')}})
    root_logger = logging.getLogger()
    # quantize_static logs advice to run quant_pre_process first, whose symbolic shape inference
    # fails on this graph (an Expand node); it is optional
    level, root_logger.level = root_logger.level, logging.ERROR
    try:
        quantize_static(str(fp32_path), str(int8_path), Batches(), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8)
    finally:
        root_logger.setLevel(level)
    try:  # the sessions hold the models once built
        return {'onnxrt fp32': _OrtNet(fp32_path, threads),
                'onnxrt int8': _OrtNet(int8_path, threads)}
    finally:
        shutil.rmtree(directory, ignore_errors=True)


def time_int8(args) -> int:
    """ms per patch of an int8 copy of the shipped fast network (post-training static
    quantization, torch.ao FX, calibrated on training-split scans) against the shipped bf16 and
    fp32 inference twins, and how far each is from the fp32 twin on held-out scans' grids."""
    from torch.ao.quantization import get_default_qconfig_mapping
    from torch.ao.quantization.quantize_fx import convert_fx, prepare_fx

    from vrhcf_core import Registrar, RegistrationConfig
    from vrhcf_core.eval.scans import HELDOUT_SCANS, TRAIN_SCANS, find_scans
    from vrhcf_core.inference import bf16_supported, fuse_for_inference

    by_name = {path.stem: path for path in find_scans(args.root)}
    # in the split lists' order (varied sensors first), those under --root
    train = [by_name[name] for name in TRAIN_SCANS if name in by_name][:args.int8_scans]
    heldout = [by_name[name] for name in HELDOUT_SCANS if name in by_name][:args.int8_scans]
    if not train or not heldout:
        print(f'{args.root}: needs training and held-out scans (vrhcf_core.eval.scans); found '
              f'{len(train)} and {len(heldout)}', file=sys.stderr)
        return 2
    registrar = Registrar(RegistrationConfig.preset('fast'), device='cpu')
    calibration = scan_grids(registrar, train)
    test = scan_grids(registrar, heldout)
    net = registrar.extractor.model
    twin_fp32 = fuse_for_inference(net, 'fp32')
    models: dict[str, nn.Module] = {}
    if bf16_supported():
        models['twin bf16'] = fuse_for_inference(net, 'bf16')
    plain = _Int8Net(twin_fp32, _PlainFloatNet(twin_fp32).eval()).eval()

    torch.backends.quantized.engine = args.int8_engine
    prepared = prepare_fx(_PlainFloatNet(twin_fp32).eval(),
                          get_default_qconfig_mapping(args.int8_engine),
                          (torch.rand(8, *twin_fp32.grid),))
    with torch.inference_mode():
        observe = _Int8Net(twin_fp32, prepared).eval()
        batched(observe, calibration, args.batch)  # the observers record activation ranges
    models[f'int8 ({args.int8_engine})'] = _Int8Net(twin_fp32, convert_fx(prepared)).eval()
    models['twin fp32'] = twin_fp32
    if args.onnx:
        models.update(onnx_models(net, calibration, batch_size=args.batch,
                                  threads=torch.get_num_threads()))

    timings = time_models(list(models.values()), num_patches=args.patches,
                          batch_size=args.batch, repeats=args.repeats, grids=test)
    with torch.inference_mode():
        reference = batched(twin_fp32, test, args.batch)  # (N, D)
        check = F.cosine_similarity(batched(plain, test, args.batch), reference).min().item()
        print(f'torch {torch.__version__}, {torch.get_num_threads()} threads, batch {args.batch},'
              f' {min(args.patches, len(test))} patches x {args.repeats} repeats; ms per patch')
        print(f'calibration: {len(calibration)} grids of {", ".join(p.stem for p in train)}; '
              f'test: {len(test)} grids of {", ".join(p.stem for p in heldout)} (target side, '
              f'{(test == 0).float().mean().item():.0%} of the voxels empty); the float32 '
              f'copy that was quantized vs the fp32 twin: min cosine {check:.6f}')
        own = torch.arange(len(test))
        for (name, model), timing in zip(models.items(), timings):
            descriptors = batched(model, test, args.batch)
            cosine = F.cosine_similarity(descriptors, reference)
            self_nn = ((descriptors @ reference.T).argmax(dim=1) == own).float().mean().item()
            print(f'{name:12s} wall min {timing["wall_min"]:.4f}  median '
                  f'{timing["wall_median"]:.4f}  cpu min {timing["cpu_min"]:.4f}  cosine to '
                  f'twin fp32 min {cosine.min().item():.5f}  p1 '
                  f'{cosine.quantile(0.01).item():.5f}  mean {cosine.mean().item():.5f}  '
                  f'self-NN {self_nn:.1%}')
    return 0


def time_candidates(args) -> int:
    """ms per patch of every candidate size (``--only`` some), then of the paper-size net."""
    names = args.only if args.only else list(CANDIDATES)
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


def parser() -> argparse.ArgumentParser:
    main_parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = main_parser.add_subparsers(dest='command', required=True, metavar='COMMAND')
    timing = argparse.ArgumentParser(add_help=False)
    timing.add_argument('--threads', type=int, default=2, help='torch intra-op threads')
    timing.add_argument('--patches', type=int, default=1000, help='patches per timed pass')
    timing.add_argument('--batch', type=int, default=256, help='patches per forward call')
    timing.add_argument('--repeats', type=int, default=5,
                        help='timed passes after one warm-up')

    p = sub.add_parser('candidates', parents=[timing], help='the candidate CPU network sizes')
    p.add_argument('--only', nargs='*', default=None, choices=sorted(CANDIDATES),
                   metavar='NAME', help=f'candidate names to run, of {", ".join(CANDIDATES)}')
    p.add_argument('--paper-patches', type=int, default=16,
                   help='patches for the slow paper-size net in batches of 8 (0: skip it)')

    p = sub.add_parser('inference', parents=[timing],
                       help="a preset's shipped network against its inference twins")
    p.add_argument('--preset', default='fast', choices=('fast', 'lite'),
                   help='whose shipped network (default fast)')

    p = sub.add_parser('int8', parents=[timing],
                       help='an int8 copy of the shipped fast network (post-training static '
                            'quantization) against the bf16 and fp32 twins on real scans')
    p.add_argument('--root', metavar='SCANS', required=True,
                   help='directory of real scans (.npy/.pcd/.ply): training-split scans '
                        'calibrate, held-out ones test')
    p.add_argument('--int8-scans', type=int, default=3, help='scans per split, at most')
    p.add_argument('--onnx', action='store_true',
                   help='also the fp32 twin in ONNX Runtime, as it is and quantized to int8 '
                        '(needs onnx, onnxruntime and onnxscript)')
    p.add_argument('--int8-engine', default='x86',
                   choices=[e for e in torch.backends.quantized.supported_engines
                            if e != 'none'],
                   help='torch.backends.quantized engine (default x86)')
    return main_parser


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.command == 'inference':
        return time_inference(args)
    if args.command == 'int8':
        with warnings.catch_warnings():  # torch.ao.quantization's deprecation notices
            warnings.filterwarnings('ignore', module=r'torch\.ao')
            warnings.filterwarnings('ignore', message=r'.*torch\.ao\.quantization.*')
            return time_int8(args)
    return time_candidates(args)


if __name__ == '__main__':
    status = main()
    # every figure above is this machine's: name it (CPU, ISA, torch, kernels chosen)
    print(machine_summary(), file=sys.stderr)
    sys.exit(status)
