"""The trained 3DCCN as an inference-only network: BatchNorm folded, padding hoisted, bf16 on CPU.

`CylindricalConvNet` is the training network. At inference these cost more than they need to
on a CPU (measured by `benchmarks/bench_network.py inference`, one thread, 3000 patches of
the `fast` grid):

- every layer wraps longitude by concatenation (a copy of the whole activation per layer, a
  quarter of the time) — here each stage wraps once by the stage's total reach and the layers
  then run unpadded along longitude; a convolution of a periodic signal is periodic, so the
  result is the same;
- BatchNorm in eval mode is an affine map per channel, folded here into the preceding
  convolution's weight and bias;
- every ReLU is a pass of its own over the activations (a quarter of the bf16 time) — on CPU the
  twin runs each convolution and its ReLU as one oneDNN op, once a probe batch shows it agrees
  with the separate ops (`FusedInferenceNet.fuse_relu`);
- the 3D stage convolves (R, Lat, Lon) with radial kernels and no radial padding, so each output
  shell sees a fixed window of input shells. The twin runs each 3D layer as a 2D convolution over
  (Lat, Lon) whose channels are (shell, channel) pairs (`_radial_folded`): exactly the same sums,
  the zeros of the block-banded weight included. oneDNN's 3D kernels were slow on these shapes
  (one input channel in the first layer, five or three shells) and each layout change between
  them was a copy; as 2D convolutions the input grid (B, R, Lat, Lon) is already the first
  layer's input and the last layer's output (one shell) the 2D stage's. The whole bf16 twin went
  from 0.058 to 0.043 ms per patch (one thread);
- activations are channels-last (oneDNN's native layout: 0.17 against 0.24 ms per patch in
  float32 for the folded network); on CPUs with bf16 units (oneDNN, AVX512-BF16 / AMX) the
  convolutions run in bfloat16, 7x faster than the training network in float32, with
  descriptors within a cosine of 0.9999 of the float32 ones (`test/core/test_inference.py`);
- torch's float32 square root (the 'sqrt' input transform) took 20x longer on exact zeros than
  on other values on this project's development CPU, and most voxels are empty; the twin clamps
  to the smallest normal float instead of 0 (sqrt 1e-19, far below any activation's resolution);
- the final max over longitude (and latitude) was a reduction over a channels-last tensor, 7x
  slower than the same max as a max-pool; it runs as one, in the twin's dtype (the max of
  bf16 values converted to float32 equals the float32 max of the converted values).

`fuse_for_inference(net, precision)` builds it; the weights are copied, so the training network
is untouched. Precision 'auto' is measured, never assumed (`vrhcf_core/kernels.py`): bf16 where
oneDNN runs it on this CPU and a probe batch shows it agreeing with float32 and faster, float32
otherwise (and on CUDA, where the float32 path keeps results identical to the training network).
On an AVX2-only CPU oneDNN has no bf16 convolutions and the float32 twin runs, unless its int8
twin (`QuantizedInferenceNet`) is measured faster there.

int8 (`QuantizedInferenceNet`, precision 'int8'): every convolution and its ReLU as one quantized
op of torch's x86 / oneDNN engine (int8 weights per output channel, uint8 activations with one
scale per layer, measured on calibration grids: a registrar's own pipeline on its synthetic room,
`Registrar.calibration_grids`), the max-pool in uint8, the latitude head in float32. oneDNN has
int8 convolutions for AVX2 (where it has no bf16 ones): on this project's CPU limited to AVX2
(`scripts/avx2_only.sh`) the `lite` network's convolutions took 2.5 / 5.0 ms against 4.6 /
8.9 ms in float32 (512 patches, one thread). 'auto' takes it only where bf16 is not taken, a
probe shows it 1.2x faster than float32 on this CPU and its descriptors agree with float32's
on calibration grids it was not scaled on (min cosine `INT8_MIN_COSINE`, 0.998: `lite`'s
passes, 0.9986, and is within 0.995 on 10 k real held-out patches; `fast`'s, 0.9949, does not).
"""
from __future__ import annotations

import functools
import time
import warnings

import torch
from torch import nn
import torch.nn.functional as F

from vrhcf_core import kernels
from vrhcf_core.config import NETWORK_PRECISIONS
from vrhcf_core.kernels import bf16_supported
from vrhcf_core.network import CylindricalConvNet, circular_pad_longitude

_TINY = torch.finfo(torch.float32).tiny  # the 'sqrt' transform's floor (module doc)
# The precision / fusion probes time batches of up to PROBE_BATCH patches, fewer for a network
# whose patches are expensive (the paper's: ~40 ms each), so that a probe pass takes about
# PROBE_PASS_MS and the whole probe well under a second (a quarter of a batch for the fast net).
PROBE_BATCH = 64
PROBE_PASS_MS = 20.0
PROBE_MIN_COSINE = 0.999  # bf16 descriptors within this cosine of float32 (measured 0.9999)
# int8 descriptors within this cosine of float32 on the probe's grids, chosen on validation
# pairs: `lite`'s int8 twin (min 0.9986 on them) kept RR and the verdict on 107 validation pairs,
# `outdoor`'s (fast's network; 0.9978) lost 3 of 45 street validation pairs and accepted a wrong
# one, `fast`'s reached 0.9949
INT8_MIN_COSINE = 0.998
INT8_CALIBRATION_GRIDS = 1024  # at most this many grids set the scales, as many check them
_INT8_ENGINES = ('x86', 'onednn')  # torch's quantized engines with oneDNN's int8 convolutions

__all__ = ['FusedInferenceNet', 'INT8_MIN_COSINE', 'NETWORK_PRECISIONS', 'QuantizedInferenceNet',
           'bf16_supported', 'fuse_for_inference', 'int8_engine', 'network_precision',
           'resolve_precision']


def resolve_precision(precision: str, device: str = 'cpu') -> str:
    """Explicit values checked and returned; 'auto' -> 'bf16' where this CPU could run it
    (oneDNN bf16), else 'fp32'. `fuse_for_inference` then keeps bf16 only if a probe on this
    CPU shows it faster than float32 (`_choose_precision`)."""
    if precision not in NETWORK_PRECISIONS:
        raise ValueError(f'precision must be one of {NETWORK_PRECISIONS}, got {precision!r}')
    if precision == 'auto':
        return 'bf16' if str(device) == 'cpu' and bf16_supported() else 'fp32'
    return precision


def _probe_grids(grid: tuple[int, int, int], batch: int) -> torch.Tensor:
    """A reproducible batch of sparse grids (B, R, Lat, Lon): most voxels of a real patch are
    empty, and empty voxels cost differently (the module doc's square root)."""
    generator = torch.Generator().manual_seed(0)
    values = torch.rand(batch, *grid, generator=generator)
    return values * (torch.rand(batch, *grid, generator=generator) < 0.3)


def _network_key(net: CylindricalConvNet) -> str:
    shapes = 'x'.join(str(n) for n in net.grid)
    widths = '-'.join(str(p.shape[0]) for name, p in net.named_parameters()
                      if name.endswith('weight') and p.dim() > 1)
    return f'{shapes}/{widths}'


def _probe_batch_grids(twin: FusedInferenceNet) -> torch.Tensor:
    """Probe grids for `twin`: PROBE_BATCH of them, or as many as take ~PROBE_PASS_MS (>= 4)."""
    few = _probe_grids(twin.grid, 4)
    with torch.inference_mode():
        twin(few)  # first call: oneDNN's primitive creation
        start = time.perf_counter()
        twin(few)
    pass_ms = (time.perf_counter() - start) * 1e3
    count = int(min(PROBE_BATCH, max(4, 4 * PROBE_PASS_MS / max(pass_ms, 1e-3))))
    return _probe_grids(twin.grid, count)


def _twin_ms(twin: FusedInferenceNet, grids: torch.Tensor, budget_ms: float | None = None
             ) -> float:
    with torch.inference_mode():
        return kernels.time_ms(lambda: twin(grids), budget_ms=budget_ms)


def _choose_precision(net: CylindricalConvNet, calibration=None) -> str:
    """bf16 when oneDNN runs it on this CPU, it agrees with float32 (min cosine
    `PROBE_MIN_COSINE`) and is `kernels.MIN_SPEEDUP` times faster; else, given `calibration`
    (a callable returning grids (N, R, Lat, Lon)), int8 when it agrees (`INT8_MIN_COSINE`) and
    is that much faster; else fp32 (each measured once per process)."""
    precision = _choose_bf16(net)
    if precision == 'fp32' and calibration is not None:
        precision = _choose_int8(net, calibration)
    return precision


def _split_calibration(grids) -> tuple[torch.Tensor, torch.Tensor]:
    """(scales, check): every other grid, at most INT8_CALIBRATION_GRIDS each."""
    grids = torch.as_tensor(grids, dtype=torch.float32)
    if grids.dim() != 4 or len(grids) < 2:
        raise ValueError(f'calibration grids must be (N >= 2, R, Lat, Lon), got '
                         f'{tuple(grids.shape)}')
    return grids[0::2][:INT8_CALIBRATION_GRIDS], grids[1::2][:INT8_CALIBRATION_GRIDS]


def _choose_int8(net: CylindricalConvNet, calibration) -> str:
    def probe() -> tuple[float | None, float | None, str]:
        if int8_engine() is None:
            return None, None, 'unsupported (no x86 / oneDNN quantized engine in this torch)'
        scales, check = _split_calibration(calibration())
        fp32 = FusedInferenceNet(net, precision='fp32')
        int8 = QuantizedInferenceNet(fp32, scales)
        with torch.inference_mode():
            cosine = F.cosine_similarity(int8(check), fp32(check), dim=1).min().item()
        if not cosine >= INT8_MIN_COSINE:
            return None, None, f'disagrees with float32 (min cosine {cosine:.4f})'
        grids = check[:PROBE_BATCH]
        fp32_ms = _twin_ms(fp32, grids)
        return _twin_ms(int8, grids, budget_ms=2 * fp32_ms), fp32_ms, ''

    return kernels.choose('network_int8', f'network_int8/{_network_key(net)}', 'int8',
                          probe).path


def _choose_bf16(net: CylindricalConvNet) -> str:
    def probe() -> tuple[float | None, float | None, str]:
        if not bf16_supported():
            return None, None, 'unsupported (no oneDNN bf16 on this CPU)'
        fp32 = FusedInferenceNet(net, precision='fp32')
        bf16 = FusedInferenceNet(net, precision='bf16')
        grids = _probe_batch_grids(fp32)
        with torch.inference_mode():
            cosine = F.cosine_similarity(bf16(grids), fp32(grids), dim=1).min().item()
        if not cosine >= PROBE_MIN_COSINE:
            return None, None, f'disagrees with float32 (min cosine {cosine:.4f})'
        fp32_ms = _twin_ms(fp32, grids)
        return _twin_ms(bf16, grids, budget_ms=2 * fp32_ms), fp32_ms, ''

    return kernels.choose('network', f'network/{_network_key(net)}', 'bf16', probe).path


def network_precision(net: CylindricalConvNet, precision: str = 'auto',
                      calibration=None) -> str:
    """The precision `fuse_for_inference(net, precision, calibration)` runs `net` (in eval
    mode) in on the CPU: explicit values as given, 'auto' as measured (bf16, or int8 where
    `calibration` is given, only where its probe took it)."""
    if net.training:  # the probe's twin folds BatchNorm's running statistics
        raise ValueError('network_precision: the network must be in eval mode (net.eval())')
    resolved = resolve_precision(precision)
    return _choose_precision(net, calibration) if precision == 'auto' else resolved


def int8_engine() -> str | None:
    """The quantized engine the int8 twin runs on ('x86' or 'onednn', made torch's current
    engine), or None where this torch has neither."""
    engines = torch.backends.quantized.supported_engines
    # torch warns that it will drop its quantized tensors in a later release; until then they
    # are its only int8 convolutions here, and once gone the int8 probe fails and float32 runs
    warnings.filterwarnings('ignore', message='torch.quantize_per_tensor, '
                            'torch.quantize_per_channel', category=UserWarning)
    for engine in _INT8_ENGINES:
        if engine in engines:
            if torch.backends.quantized.engine != engine:
                torch.backends.quantized.engine = engine
            return engine
    return None


def _pointwise_conv():
    """oneDNN's convolution with the ReLU fused in (the op PyTorch's own CPU compiler emits for
    conv + relu), or None where this build has no such op."""
    try:
        return torch.ops.mkldnn._convolution_pointwise
    except (AttributeError, RuntimeError):
        return None


def _fold(conv: nn.Module, norm: nn.Module | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias of `norm(conv(x))` as one convolution (eval-mode BatchNorm)."""
    weight = conv.weight.detach().clone()
    bias = (conv.bias.detach().clone() if conv.bias is not None
            else torch.zeros(weight.shape[0], dtype=weight.dtype, device=weight.device))
    if norm is not None:
        scale = torch.rsqrt(norm.running_var + norm.eps)
        if norm.weight is not None:
            scale = scale * norm.weight.detach()
        bias = (bias - norm.running_mean) * scale
        if norm.bias is not None:
            bias = bias + norm.bias.detach()
        weight = weight * scale.view(-1, *([1] * (weight.dim() - 1)))
    return weight, bias


class FusedInferenceNet(nn.Module):
    """Inference twin of a `CylindricalConvNet`: same input `(B, R, Lat, Lon)`, output `(B, D)`."""

    def __init__(self, net: CylindricalConvNet, *, precision: str = 'fp32') -> None:
        super().__init__()
        if precision not in ('fp32', 'bf16'):
            raise ValueError(f"precision must be 'fp32' or 'bf16' here, got {precision!r}")
        if net.training:
            raise ValueError('fuse_for_inference needs the network in eval mode (BatchNorm '
                             'running statistics); call net.eval() first')
        self.precision = precision
        self.dtype = torch.bfloat16 if precision == 'bf16' else torch.float32
        self.grid = net.grid
        self.key = _network_key(net)
        self.descriptor_dim = net.descriptor_dim
        self.input_transform = net.input_transform
        self.weights_3d, self.biases_3d = self._radial_folded(net.blocks_3d, net.grid[0])
        self.pad_3d = len(net.blocks_3d)  # each 3D layer reaches one cell either way
        self.weights_2d, self.biases_2d = self._folded(net.blocks_2d)
        # per 2D layer: (dilation, latitude padding (before, after), ReLU after)
        self.layout_2d = [(tuple(block.conv.dilation), tuple(block.pad), block.relu)
                          for block in net.blocks_2d]
        self.pad_2d = (sum(pad[0] for _, pad, _ in self.layout_2d),
                       sum(pad[1] for _, pad, _ in self.layout_2d))
        self.fused_relu = False  # fuse_relu() turns it on
        self._pointwise = None
        self.latitude_head = None
        if net.latitude_head is not None:  # float32 (tiny): (B, D * Lat) -> (B, D)
            head = nn.Linear(net.latitude_head.in_features, net.latitude_head.out_features)
            head.load_state_dict(net.latitude_head.state_dict())
            self.latitude_head = head.to(net.latitude_head.weight.device).eval()
            for parameter in self.latitude_head.parameters():
                parameter.requires_grad_(False)

    def _folded(self, blocks: nn.ModuleList) -> tuple[nn.ParameterList, nn.ParameterList]:
        """Frozen (weights, biases) of 2D conv + BatchNorm blocks folded into single
        convolutions, in this twin's dtype and channels-last layout."""
        weights, biases = [], []
        for block in blocks:
            weight, bias = _fold(block.conv, block.norm)
            weight = weight.contiguous(memory_format=torch.channels_last)
            weights.append(nn.Parameter(weight.to(self.dtype), requires_grad=False))
            biases.append(nn.Parameter(bias.to(self.dtype), requires_grad=False))
        return nn.ParameterList(weights), nn.ParameterList(biases)

    def _radial_folded(self, blocks: nn.ModuleList,
                       num_radial: int) -> tuple[nn.ParameterList, nn.ParameterList]:
        """The 3D blocks as 2D convolutions over (Lat, Lon) on (shell, channel) channels.

        A 3D layer's weight (O, I, K, 3, 3) over R_in shells (no radial padding, stride 1) gives
        R_out = R_in - K + 1 output shells; as a 2D weight (R_out * O, R_in * I, 3, 3) entry
        [r * O + o, (r + k) * I + i] is [o, i, k] and every other entry 0. Input channel r * I + i
        is shell r of channel i, so the grid (B, R, Lat, Lon) is the first layer's input as it is.
        """
        weights, biases = [], []
        for block in blocks:
            weight, bias = _fold(block.conv, block.norm)  # (O, I, K, 3, 3), (O,)
            out_channels, in_channels, kernel = weight.shape[:3]
            radial_out = num_radial - kernel + 1
            banded = weight.new_zeros(radial_out, out_channels, num_radial, in_channels,
                                      *weight.shape[3:])
            for shell in range(radial_out):
                banded[shell, :, shell:shell + kernel] = weight.transpose(1, 2)
            banded = banded.reshape(radial_out * out_channels, num_radial * in_channels,
                                    *weight.shape[3:])
            banded = banded.contiguous(memory_format=torch.channels_last)
            weights.append(nn.Parameter(banded.to(self.dtype), requires_grad=False))
            biases.append(nn.Parameter(bias.repeat(radial_out).to(self.dtype),
                                       requires_grad=False))
            num_radial = radial_out
        return nn.ParameterList(weights), nn.ParameterList(biases)

    def _conv(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
              padding: tuple[int, ...], dilation: tuple[int, ...], relu: bool) -> torch.Tensor:
        """One folded layer: convolution, then ReLU when ``relu`` (fused on CPU when enabled)."""
        if self.fused_relu and x.device.type == 'cpu':
            return self._pointwise(x, weight, bias, list(padding), [1] * len(padding),
                                   list(dilation), 1, 'relu' if relu else 'none', [None], '')
        x = F.conv2d(x, weight, bias, padding=padding, dilation=dilation)  # every layer is 2D
        return F.relu_(x) if relu else x

    def fuse_relu(self, *, probe_batch: int = 8, min_cosine: float = 0.99999,
                  measure: bool = True) -> bool:
        """Run conv + ReLU as one oneDNN op on CPU, if this build has the op, it agrees with
        the separate ops on a probe batch and (with `measure`) a probe on this CPU shows it no
        slower (measured once per process and network shape; the ReLU pass was a quarter of the
        bf16 time on a CPU with AMX); returns whether it is on."""
        self.fused_relu = False
        self._pointwise = _pointwise_conv()
        if self._pointwise is None or next(self.parameters()).device.type != 'cpu':
            return False
        probe = _probe_grids(self.grid, probe_batch)
        with torch.inference_mode():
            reference = self(probe)
            self.fused_relu = True
            try:
                fused = self(probe)
            except RuntimeError:
                self.fused_relu = False
                return False
        cosine = F.cosine_similarity(fused, reference, dim=1).min().item()
        self.fused_relu = bool(cosine >= min_cosine)
        if self.fused_relu and measure:
            self.fused_relu = kernels.choose(
                'network_fused_relu', f'network_fused_relu/{self.key}/{self.precision}', 'fused',
                self._probe_fused, safe_path='separate', min_speedup=1.0).path == 'fused'
        return self.fused_relu

    def _probe_fused(self) -> tuple[float | None, float | None, str]:
        self.fused_relu = False
        grids = _probe_batch_grids(self)
        separate_ms = _twin_ms(self, grids)
        self.fused_relu = True
        return _twin_ms(self, grids, budget_ms=2 * separate_ms), separate_ms, ''

    def _input(self, x: torch.Tensor) -> torch.Tensor:
        """The first layer's input (float32, channels-last): the input transform, then the 3D
        stage's circular padding (Lon + 2 x layers). (B, R, Lat, Lon) is the folded 3D stage's
        input as it is: its channels are the shells (`_radial_folded`)."""
        x = x.float()
        if self.input_transform == 'sqrt':  # not clamped to 0: see the module doc
            x = x.clamp_min(_TINY).sqrt_()
        x = circular_pad_longitude(x, self.pad_3d, self.pad_3d)
        return x.contiguous(memory_format=torch.channels_last)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or tuple(x.shape[1:]) != self.grid:
            raise ValueError(
                f'x must have shape (B, {", ".join(map(str, self.grid))}) = (B, R, Lat, Lon), '
                f'got {tuple(x.shape)}')
        x = self._input(x).to(self.dtype)
        for weight, bias in zip(self.weights_3d, self.biases_3d):
            x = self._conv(x, weight, bias, (1, 0), (1, 1), True)  # Lon shrinks by 2
        # one shell left: (B, C, Lat, Lon)
        x = circular_pad_longitude(x, *self.pad_2d)
        x = x.contiguous(memory_format=torch.channels_last)
        for (dilation, pad, relu), weight, bias in zip(self.layout_2d, self.weights_2d,
                                                       self.biases_2d):
            if pad[0] != pad[1]:  # even kernel: zero latitude padding on one side more
                x, pad = F.pad(x, (0, 0, *pad)), (0, 0)
            x = self._conv(x, weight, bias, (pad[0], 0), dilation, relu)
        # (B, D, Lat, Lon): max over longitude (and latitude) as a max-pool in the twin's dtype,
        # then float32 (identical to amax in float32; amax took 7x longer on channels-last bf16)
        if self.latitude_head is None:
            x = F.max_pool2d(x, kernel_size=tuple(x.shape[2:])).float().flatten(1)  # (B, D)
        else:
            x = F.max_pool2d(x, kernel_size=(1, x.shape[3])).float()[..., 0]  # (B, D, Lat)
            x = self.latitude_head(x.flatten(1))
        return F.normalize(x, dim=1)


def fuse_for_inference(net: CylindricalConvNet, precision: str = 'auto',
                       calibration=None) -> FusedInferenceNet | QuantizedInferenceNet:
    """The inference twin of `net` (in eval mode) at `precision` ('auto' | 'fp32' | 'bf16' |
    'int8'): a `FusedInferenceNet`, or for int8 a `QuantizedInferenceNet` whose scales come
    from `calibration` (a callable returning grids (N, R, Lat, Lon); required for int8).

    'auto' is measured: bf16 only where it runs on this CPU, agrees with float32 and is faster,
    int8 likewise where bf16 is not taken and `calibration` is given (`_choose_precision`);
    the fused conv + ReLU likewise (`FusedInferenceNet.fuse_relu`)."""
    device = next(net.parameters()).device
    if calibration is not None:  # the probe and the twin below measure the same grids, once
        calibration = functools.cache(calibration)
    resolved = (network_precision(net, precision, calibration) if device.type == 'cpu'
                else resolve_precision(precision, device.type))
    if resolved == 'int8':
        if device.type != 'cpu':
            raise ValueError('int8: the quantized twin runs on the CPU only')
        if calibration is None:
            raise ValueError('int8 needs calibration grids (fuse_for_inference(..., '
                             'calibration=callable))')
        scales, _ = _split_calibration(calibration())
        return QuantizedInferenceNet(FusedInferenceNet(net, precision='fp32'), scales)
    twin = FusedInferenceNet(net, precision=resolved).to(device)
    twin.fuse_relu()
    return twin


class QuantizedInferenceNet(nn.Module):
    """int8 twin of a float32 `FusedInferenceNet` (CPU): the same input `(B, R, Lat, Lon)` and
    output `(B, D)`, the same folded layers and hoisted circular padding, every convolution and
    its ReLU one quantized op (torch's x86 / oneDNN engine, `int8_engine`).

    Weights int8, symmetric per output channel (scale = max |w| / 127); activations uint8 with
    one scale per layer from `calibration` grids (N, R, Lat, Lon) run through the float32
    twin: after a ReLU the largest value / 255 (zero point 0), without one (the projection)
    the min-max range. Zero padding of latitude pads with the zero point, i.e. with 0.0.
    A network whose 2D layers pad latitude unevenly (an undilated kernel-2 layer) raises
    ValueError (float32 or bf16 run it).
    """

    precision = 'int8'
    fused_relu = True  # the ReLU is part of each quantized convolution

    def __init__(self, twin: FusedInferenceNet, calibration: torch.Tensor) -> None:
        super().__init__()
        from torch.ao.nn.intrinsic.quantized import ConvReLU2d
        from torch.ao.nn.quantized import Conv2d

        if twin.precision != 'fp32':
            raise ValueError(f'QuantizedInferenceNet: needs the float32 twin, got '
                             f'{twin.precision}')
        if any(pad[0] != pad[1] for _, pad, _ in twin.layout_2d):
            raise ValueError('QuantizedInferenceNet: a 2D layer pads latitude unevenly')
        if int8_engine() is None:
            raise ValueError('QuantizedInferenceNet: no x86 / oneDNN quantized engine')
        self.grid, self.key = twin.grid, twin.key
        self.descriptor_dim, self.input_transform = twin.descriptor_dim, twin.input_transform
        self.pad_3d, self.pad_2d = twin.pad_3d, twin.pad_2d
        self.num_3d = len(twin.weights_3d)
        self.latitude_head = twin.latitude_head
        layers = [(w, b, (1, 0), (1, 1), True) for w, b in zip(twin.weights_3d, twin.biases_3d)]
        layers += [(w, b, (pad[0], 0), dilation, relu) for (dilation, pad, relu), w, b in
                   zip(twin.layout_2d, twin.weights_2d, twin.biases_2d)]
        with torch.inference_mode():
            x = twin._input(calibration)
            self.input_scale = _uint8_params(x, relu=True)[0]
            convs = []
            for index, (weight, bias, padding, dilation, relu) in enumerate(layers):
                if index == self.num_3d:
                    x = circular_pad_longitude(x, *self.pad_2d).contiguous(
                        memory_format=torch.channels_last)
                x = F.conv2d(x, weight, bias, padding=padding, dilation=dilation)
                if relu:
                    x = F.relu(x)
                weight = weight.detach().float().contiguous()
                conv = (ConvReLU2d if relu else Conv2d)(
                    weight.shape[1], weight.shape[0], tuple(weight.shape[2:]), padding=padding,
                    dilation=tuple(dilation))
                scale = weight.abs().amax(dim=(1, 2, 3)).clamp_min(1e-12) / 127.0
                conv.set_weight_bias(torch.quantize_per_channel(
                    weight, scale.double(), torch.zeros(len(scale), dtype=torch.long), 0,
                    torch.qint8), bias.detach().float())
                conv.scale, conv.zero_point = _uint8_params(x, relu=relu)
                convs.append(conv)
        self.convs = nn.ModuleList(convs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or tuple(x.shape[1:]) != self.grid:
            raise ValueError(
                f'x must have shape (B, {", ".join(map(str, self.grid))}) = (B, R, Lat, Lon), '
                f'got {tuple(x.shape)}')
        q = torch.quantize_per_tensor(FusedInferenceNet._input(self, x), self.input_scale, 0,
                                      torch.quint8)
        for index, conv in enumerate(self.convs):
            if index == self.num_3d:  # one shell left: the 2D stage's circular padding
                q = circular_pad_longitude(q, *self.pad_2d).contiguous(
                    memory_format=torch.channels_last)
            q = conv(q)
        if self.latitude_head is None:
            x = F.max_pool2d(q, kernel_size=tuple(q.shape[2:])).dequantize().flatten(1)
        else:
            x = F.max_pool2d(q, kernel_size=(1, q.shape[3])).dequantize()[..., 0]
            x = self.latitude_head(x.flatten(1))
        return F.normalize(x, dim=1)


def _uint8_params(values: torch.Tensor, *, relu: bool) -> tuple[float, int]:
    """(scale, zero point) of uint8 for `values`: [0, max] after a ReLU, [min, max] else."""
    high = max(float(values.max()), 0.0)
    if relu:
        return max(high, 1e-8) / 255.0, 0
    low = min(float(values.min()), 0.0)
    scale = max(high - low, 1e-8) / 255.0
    return scale, int(min(255, max(0, round(-low / scale))))
