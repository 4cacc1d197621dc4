"""The 3D cylindrical convolution network (3DCCN): spherical voxel grid -> descriptor.

Input is a normalized spherical voxel grid `(B, R, Lat, Lon)`: radial shells first, longitude last
(the circular axis). The network follows the authors' `SCNN` (GuiyuZhao/VRHCF, itself SpinNet's
`Cylindrical_Net`):

1. 3D stage: one `Conv3d` + BatchNorm + ReLU per entry of `channels_3d`, kernel 3 along latitude
   and longitude. Longitude is padded circularly (wrap-around), latitude with zeros and the radial
   axis not at all, so each layer shrinks the radial axis until it is exactly 1 after the last
   layer. With the paper grid (R = 15, 7 layers) every radial kernel is 3, as in the authors' code.
2. 2D stage over `(Lat, Lon)`, still circular in longitude and shape preserving: a body of
   kernel-3 conv + BatchNorm + ReLU layers, then a linear head of kernel-2 convs (BatchNorm, no
   ReLU) and a final kernel-2 projection to `descriptor_dim` (no BatchNorm, no ReLU). The authors
   widen the receptive field with dilation instead of stride: dilation doubles after every other
   body layer and after every head layer (1, 2, 2, 4 | 4, 8, 16 for the paper preset), capped so
   that no kernel reaches further than the grid is wide.
3. Max-pool over `(Lat, Lon)` and L2-normalize -> `(B, D)` (`pooling='lat_lon'`, the paper);
   or, with `pooling='longitude'` (the `fast` preset), max-pool over longitude only and a
   linear layer over the `D x Lat` map, so latitude (measured from the LRF's normal) is kept.

How `channels_2d` is split: at least two body layers are kept where there are that many, and up
to two of the trailing layers form the linear head (`min(2, len - 2)`). For the paper preset
(`channels_2d=(256, 256, 128, 128, 64, 64)`, `descriptor_dim=64`) this reproduces the layer list,
kernel sizes and dilations of the authors' `SCNN(inchan=1, dim=64)`: 3D channels
1-8-16-32-64-64-128-128 (kernel 3 everywhere, radial axis unpadded), 2D 256-256-128-128 (body,
kernel 3) 64-64 (head, kernel 2) and the projection to 64, dilations 1, 2, 2, 4 | 4, 8, 16;
BatchNorm not affine; ~2.24 M parameters (test_network_weights checks the layer list, not a
total). It is not the authors' model bit for bit, and their checkpoints do not load into it:

- their grid is laid out (rad, azi, ele) and `pad_image_3d` / `pad_image` pad the last axis
  (elevation) circularly and azimuth with zeros, while the paper describes convolution circular
  along longitude; we follow the paper (longitude last and circular, latitude zero-padded);
- their even (kernel-2) layers pad on one side only; here padding keeps the size symmetrically
  where the reach is even;
- radial kernels are derived from `num_radial` and the number of 3D layers (all 3 for the paper
  grid, as theirs); their `SphereNet` also holds a `xyz_raising` Conv2d + BatchNorm that its
  forward never uses (not built here);
- the input is this project's MSN grid (voxelization.py), which their released code does not
  compute, and the output is L2-normalized here.
"""
from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn
import torch.nn.functional as F

from vrhcf_core.config import INPUT_TRANSFORMS, POOLINGS, NetworkConfig, RegistrationConfig

__all__ = ['CylindricalConvNet', 'INPUT_TRANSFORMS', 'POOLINGS', 'build_network',
           'circular_pad_longitude', 'network_for']

# INPUT_TRANSFORMS: 'none' | 'sqrt' (evens out dense and sparse voxels before the first layer).
# POOLINGS: 'lat_lon' (the paper, SpinNet): max over the whole (Lat, Lon) map. 'longitude': max
# over longitude only (the LRF's ambiguous axis), then a linear layer over (D x Lat): the
# latitude, measured from the LRF's stable normal axis, stays in the descriptor.

# Authors' layout of the 2D stage: kernel 3 in the body, kernel 2 in the head and projection.
_BODY_KERNEL = 3
_HEAD_KERNEL = 2
_MAX_HEAD_LAYERS = 2
_MIN_BODY_LAYERS = 2


def circular_pad_longitude(x: torch.Tensor, left: int, right: int) -> torch.Tensor:
    """Wrap `left` cells from the end and `right` cells from the start around the last axis.

    Written as a concatenation of the wrapped slices: on this project's CPU that is about twice
    as fast as `F.pad(..., mode='circular')`. Requires `left, right <= x.shape[-1]`.
    """
    if left == 0 and right == 0:
        return x
    parts = []
    if left:
        parts.append(x[..., -left:])
    parts.append(x)
    if right:
        parts.append(x[..., :right])
    return torch.cat(parts, dim=-1)


def _same_padding(kernel: int, dilation: int) -> tuple[int, int]:
    """(before, after) padding that keeps the size for a stride-1 dilated kernel."""
    reach = (kernel - 1) * dilation
    return reach // 2, reach - reach // 2


def _capped_dilation(dilation: int, kernel: int, extent: int) -> int:
    """Largest dilation <= `dilation` whose kernel still fits inside `extent` cells."""
    if kernel <= 1:
        return 1
    return max(1, min(dilation, (extent - 1) // (kernel - 1)))


def _radial_kernels(num_radial: int, num_layers: int) -> list[int]:
    """Radial kernel sizes whose shrinkage sums to `num_radial - 1` (collapse to one shell)."""
    shrink = num_radial - 1
    base, extra = divmod(shrink, num_layers)
    return [1 + base + (1 if i < extra else 0) for i in range(num_layers)]


class _CircularConv3d(nn.Module):
    """Conv3d over (R, Lat, Lon): no radial padding, zero latitude padding, circular longitude."""

    def __init__(self, in_channels: int, out_channels: int, *, radial_kernel: int) -> None:
        super().__init__()
        self.conv = nn.Conv3d(in_channels, out_channels, kernel_size=(radial_kernel, 3, 3),
                              padding=(0, 1, 0))
        self.norm = nn.BatchNorm3d(out_channels, affine=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # (B, C, R, Lat, Lon) -> (B, C', R - radial_kernel + 1, Lat, Lon)
        x = circular_pad_longitude(x, 1, 1)
        return F.relu(self.norm(self.conv(x)), inplace=True)


class _CircularConv2d(nn.Module):
    """Shape-preserving dilated Conv2d over (Lat, Lon): zero latitude, circular longitude."""

    def __init__(self, in_channels: int, out_channels: int, *, kernel: int, dilation: int,
                 norm: bool, relu: bool) -> None:
        super().__init__()
        self.pad = _same_padding(kernel, dilation)
        symmetric = self.pad[0] == self.pad[1]
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size=kernel, dilation=dilation,
                              padding=(self.pad[0] if symmetric else 0, 0))
        self.symmetric = symmetric
        self.norm = nn.BatchNorm2d(out_channels, affine=False) if norm else None
        self.relu = relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # (B, C, Lat, Lon) -> (B, C', Lat, Lon)
        x = circular_pad_longitude(x, *self.pad)
        if not self.symmetric:
            x = F.pad(x, (0, 0, *self.pad))
        x = self.conv(x)
        if self.norm is not None:
            x = self.norm(x)
        if self.relu:
            x = F.relu(x, inplace=True)
        return x


def _check_positive_ints(name: str, values: Any, *, length: int | None = None,
                         min_length: int = 0) -> tuple[int, ...]:
    try:
        result = tuple(int(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a sequence of positive ints, got {values!r}') from None
    if any(v != orig for v, orig in zip(result, values)) or any(v < 1 for v in result):
        raise ValueError(f'{name} must be a sequence of positive ints, got {values!r}')
    if length is not None and len(result) != length:
        raise ValueError(f'{name} must have {length} entries, got {len(result)}: {values!r}')
    if len(result) < min_length:
        raise ValueError(f'{name} needs at least {min_length} entries, got {values!r}')
    return result


class CylindricalConvNet(nn.Module):
    """3DCCN descriptor network: `(B, R, Lat, Lon)` spherical grid -> `(B, D)` unit descriptor.

    Keyword arguments are the fields of `NetworkConfig`, so
    `CylindricalConvNet(**dataclasses.asdict(network_config))` builds it.

    Args:
        grid: `(num_radial, num_latitude, num_longitude)` of the input grid.
        channels_3d: output channels of each 3D layer (the input has one channel), e.g.
            `(8, 16, 32, 64, 64, 128, 128)`; at least one layer, and at most 4 radial cells of
            shrinkage per layer (`num_radial <= 4 * len(channels_3d) + 1`).
        channels_2d: output channels of each 2D layer before the projection, e.g.
            `(256, 256, 128, 128, 64, 64)`; may be empty.
        descriptor_dim: length D of the output descriptor.
    """

    def __init__(self, *, grid: tuple[int, int, int], channels_3d: tuple[int, ...],
                 channels_2d: tuple[int, ...], descriptor_dim: int,
                 input_transform: str = 'none', pooling: str = 'lat_lon') -> None:
        super().__init__()
        if input_transform not in INPUT_TRANSFORMS:
            raise ValueError(f'input_transform must be one of {INPUT_TRANSFORMS}, got '
                             f'{input_transform!r}')
        if pooling not in POOLINGS:
            raise ValueError(f'pooling must be one of {POOLINGS}, got {pooling!r}')
        self.input_transform = input_transform
        self.pooling = pooling
        self.grid = _check_positive_ints('grid', grid, length=3)
        self.channels_3d = _check_positive_ints('channels_3d', channels_3d, min_length=1)
        self.channels_2d = _check_positive_ints('channels_2d', channels_2d)
        (self.descriptor_dim,) = _check_positive_ints('descriptor_dim', (descriptor_dim,))
        num_radial, num_latitude, num_longitude = self.grid
        if num_radial - 1 > 4 * len(self.channels_3d):
            raise ValueError(
                f'grid num_radial={num_radial} needs radial kernels wider than 5 to collapse in '
                f'{len(self.channels_3d)} 3D layers; use num_radial <= '
                f'{4 * len(self.channels_3d) + 1} or more layers in channels_3d')

        layers_3d = []
        in_channels = 1
        for out_channels, radial_kernel in zip(
                self.channels_3d, _radial_kernels(num_radial, len(self.channels_3d))):
            layers_3d.append(_CircularConv3d(in_channels, out_channels,
                                             radial_kernel=radial_kernel))
            in_channels = out_channels
        self.blocks_3d = nn.ModuleList(layers_3d)

        extent = min(num_latitude, num_longitude)
        num_head = max(0, min(_MAX_HEAD_LAYERS, len(self.channels_2d) - _MIN_BODY_LAYERS))
        num_body = len(self.channels_2d) - num_head
        layers_2d = []
        for i, out_channels in enumerate(self.channels_2d):
            if i < num_body:
                kernel, dilation, head = _BODY_KERNEL, 2 ** math.ceil(i / 2), False
            else:
                kernel, head = _HEAD_KERNEL, True
                dilation = 2 ** (math.ceil(num_body / 2) + i - num_body)
            layers_2d.append(_CircularConv2d(
                in_channels, out_channels, kernel=kernel,
                dilation=_capped_dilation(dilation, kernel, extent), norm=True, relu=not head))
            in_channels = out_channels
        dilation = 2 ** (math.ceil(num_body / 2) + num_head)
        layers_2d.append(_CircularConv2d(
            in_channels, self.descriptor_dim, kernel=_HEAD_KERNEL,
            dilation=_capped_dilation(dilation, _HEAD_KERNEL, extent), norm=False, relu=False))
        self.blocks_2d = nn.ModuleList(layers_2d)
        self.latitude_head = (nn.Linear(self.descriptor_dim * num_latitude, self.descriptor_dim)
                              if pooling == 'longitude' else None)

    @classmethod
    def from_config(cls, config: Any = None, **kwargs: Any) -> CylindricalConvNet:
        """Build from a `NetworkConfig`-like dataclass and/or its fields as keywords."""
        fields = {}
        if config is not None:
            fields = {name: getattr(config, name)
                      for name in ('grid', 'channels_3d', 'channels_2d', 'descriptor_dim',
                                   'input_transform', 'pooling') if hasattr(config, name)}
        fields.update(kwargs)
        return cls(**fields)

    def architecture_signature(self) -> dict[str, Any]:
        """JSON-ready description of everything that fixes the tensor layout (weights check)."""
        return {
            'type': type(self).__name__,
            'grid': list(self.grid),
            'channels_3d': list(self.channels_3d),
            'channels_2d': list(self.channels_2d),
            'descriptor_dim': self.descriptor_dim,
            # only when set, so files written before the option existed still match
            **({'input_transform': self.input_transform}
               if self.input_transform != 'none' else {}),
            **({'pooling': self.pooling} if self.pooling != 'lat_lon' else {}),
        }

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def _check_input(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or tuple(x.shape[1:]) != self.grid:
            raise ValueError(
                f'x must have shape (B, {", ".join(map(str, self.grid))}) = (B, R, Lat, Lon), '
                f'got {tuple(x.shape)}')
        if not x.is_floating_point():
            raise ValueError(f'x must be a floating point grid, got dtype {x.dtype}')
        return x.to(self.blocks_3d[0].conv.weight.dtype)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Pre-pool feature map: `(B, R, Lat, Lon)` -> `(B, D, Lat, Lon)` (not normalized)."""
        x = self._check_input(x)
        if self.input_transform == 'sqrt':  # evens out dense and sparse voxels
            x = x.clamp_min(0.0).sqrt()
        x = x.unsqueeze(1)  # (B, 1, R, Lat, Lon)
        for block in self.blocks_3d:
            x = block(x)
        x = x.squeeze(2)  # radial axis collapsed: (B, C, Lat, Lon)
        for block in self.blocks_2d:
            x = block(x)
        return x  # (B, D, Lat, Lon)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, R, Lat, Lon)` float grid -> `(B, D)` L2-normalized descriptors."""
        x = self.features(x)  # (B, D, Lat, Lon)
        if self.latitude_head is None:
            x = x.amax(dim=(2, 3))  # (B, D)
        else:
            x = self.latitude_head(x.amax(dim=3).flatten(1))  # (B, D * Lat) -> (B, D)
        return F.normalize(x, dim=1)


def build_network(network: NetworkConfig, *, grid: tuple[int, int, int]) -> CylindricalConvNet:
    """The 3DCCN that `network` describes, over a `grid` (R, Lat, Lon) input.

    Random initial weights; `vrhcf_core.weights.load_weights` loads trained ones.
    """
    return CylindricalConvNet(grid=grid, channels_3d=network.channels_3d,
                              channels_2d=network.channels_2d,
                              descriptor_dim=network.descriptor_dim,
                              input_transform=network.input_transform, pooling=network.pooling)


def network_for(config: RegistrationConfig) -> CylindricalConvNet:
    """The pipeline's 3DCCN: `build_network(config.network, grid=config.voxel_grid.grid)`."""
    return build_network(config.network, grid=config.voxel_grid.grid)
