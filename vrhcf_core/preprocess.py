"""Stage 1: input sanitation and per-cloud preprocessing.

`sanitize_points` is the boundary check every public entry point runs on user input: it takes
xyz from an (N, >=3) array-like (or a structured array with x, y, z fields), drops rows with a
non-finite coordinate and raises `InputError` naming the argument for anything else.
`preprocess_cloud` then applies the per-cloud options in a fixed order: range limits (distance
from the sensor origin), axis-aligned crop box, voxel downsampling (voxel centroids) and a hard
cap on the number of points by random choice.

Voxel downsampling is plain numpy (integer voxel keys, `np.unique`, `np.bincount`). Measured on
this 2-core machine it runs at the speed of Open3D's `voxel_down_sample` (300k points at 0.05 m:
~34 ms numpy vs ~30 ms Open3D including the float64 copy) and keeps voxels anchored at the
origin, so every output point lies in its own voxel of the fixed grid floor(p / voxel_size_m).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from vrhcf_core.errors import VrhcfError

__all__ = ['STREET_EXTENT_M', 'InputError', 'as_generator', 'both_street_scale', 'is_street_scale',
           'sanitize_points', 'preprocess_cloud', 'street_scale_note', 'voxel_downsample',
           'voxel_downsample_attributes']

# A cloud is street-scale when the 90th percentile of its points' distances from its median
# point is above this, i.e. more than a tenth of it lies farther away (car LiDARs, a factory
# hall; a room scan or a depth camera's view lies well within it): the clouds the `outdoor`
# preset is made for (vrhcf_core/eval/scans.py makes its pairs so).
STREET_EXTENT_M = 8.0
STREET_SCALE_RULE = f'over a tenth of their points beyond {STREET_EXTENT_M:g} m of their median'


class InputError(VrhcfError):
    """Input points or options that cannot be used (wrong shape, empty, non-numeric, ...)."""


RngLike = np.random.Generator | int | None


def as_generator(rng: RngLike) -> np.random.Generator:
    """Return a numpy Generator for `rng`.

    A Generator is used as is (and advanced by the caller's draws); an int is a seed; None means
    seed 0, so that every stage is reproducible by default.
    """
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None:
        return np.random.default_rng(0)
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        return np.random.default_rng(int(rng))
    raise InputError(
        f'rng must be a numpy Generator, an int seed or None, got {type(rng).__name__}'
    )


def _structured_xyz(array: np.ndarray, name: str) -> np.ndarray:
    fields = array.dtype.names or ()
    if not all(axis in fields for axis in ('x', 'y', 'z')):
        raise InputError(f'{name}: structured array needs fields x, y, z, has {list(fields)}')
    flat = array.reshape(-1)
    return np.stack([np.asarray(flat[axis], dtype=np.float64) for axis in ('x', 'y', 'z')], axis=1)


def sanitize_points(points: Any, *, name: str = 'points') -> np.ndarray:
    """Validate a point cloud and return its finite xyz rows.

    Args:
        points: (N, >=3) numeric array-like; only the first three columns (x, y, z) are used.
            A structured array with fields x, y, z (e.g. a decoded PointCloud2) is accepted too.
        name: argument name used in error messages.

    Returns:
        (M, 3) float32, C-contiguous: the rows whose x, y and z are all finite (M >= 1). Values
        that overflow float32 count as non-finite.

    Raises:
        InputError: not numeric, not two-dimensional, fewer than 3 columns, zero points, or no
            point with finite coordinates.
    """
    if isinstance(points, np.ndarray) and points.dtype.names is not None:
        array = _structured_xyz(points, name)
    else:
        try:
            array = np.asarray(points)
        except (TypeError, ValueError) as error:
            raise InputError(f'{name}: cannot be read as a numeric array ({error})') from None
        if array.dtype == np.bool_ or not (
            np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)
        ):
            raise InputError(f'{name}: must be a numeric (N, >=3) array, got dtype {array.dtype}')
    if array.ndim != 2 or array.shape[1] < 3:
        raise InputError(f'{name}: must have shape (N, >=3), got {tuple(array.shape)}')
    if array.shape[0] == 0:
        raise InputError(f'{name}: has zero points')
    with np.errstate(over='ignore', invalid='ignore'):
        xyz = array[:, :3].astype(np.float32)  # (N, 3)
    if np.isfinite(xyz.sum(dtype=np.float64)):  # every coordinate finite (the usual case)
        return np.ascontiguousarray(xyz)
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.any():
        raise InputError(f'{name}: none of its {array.shape[0]} points has finite x, y, z')
    if not finite.all():
        xyz = xyz[finite]
    return np.ascontiguousarray(xyz)


def is_street_scale(points: np.ndarray) -> bool:
    """Whether the 90th percentile of the distances of `points` (N, 3, metres) from their
    median point is above STREET_EXTENT_M (False for an empty cloud)."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return False
    spread = np.linalg.norm(points - np.median(points, axis=0), axis=1)
    return float(np.percentile(spread, 90.0)) > STREET_EXTENT_M


def both_street_scale(source: np.ndarray, target: np.ndarray) -> bool:
    """Whether both clouds are street-scale (`is_street_scale`; the target is not looked at
    when the source is not)."""
    return is_street_scale(source) and is_street_scale(target)


def street_scale_note(source: np.ndarray, target: np.ndarray, config: Any) -> str:
    """Why `config` does not suit these clouds, or '': both clouds (N, 3) are street-scale
    (`preprocess.is_street_scale`) and its patches are smaller than `outdoor`'s. Room-sized
    patches on street scans see too little of them: `fast` on street pairs was wrong (RE 158
    deg) and rejected (docs/performance.md, street scale). `config`: a RegistrationConfig."""
    from vrhcf_core.config import RegistrationConfig  # torch-free, as this module

    outdoor = RegistrationConfig.preset('outdoor').patches.radius_m
    if config.patches.radius_m >= outdoor or not both_street_scale(source, target):
        return ''
    return (f'both clouds are street-scale ({STREET_SCALE_RULE}) and preset {config.name!r} '
            f'describes {config.patches.radius_m:g} m patches; preset outdoor is made for them')


def voxel_downsample(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """Replace the points of each occupied voxel by their centroid.

    Voxels are the cells floor(p / voxel_size_m) of a grid anchored at the origin.

    Args:
        points: (N, 3) float array, finite.
        voxel_size_m: edge length of a voxel, > 0.

    Returns:
        (M, 3) float32 centroids, one per occupied voxel, in ascending voxel-key order.
    """
    inverse, num_voxels = _voxel_inverse(points, voxel_size_m)
    count = np.bincount(inverse, minlength=num_voxels).astype(np.float64)  # (M,)
    centroids = np.empty((num_voxels, 3), dtype=np.float64)
    for axis in range(3):
        centroids[:, axis] = np.bincount(inverse, weights=points[:, axis], minlength=num_voxels)
    centroids /= count[:, None]
    return centroids.astype(np.float32)


def _voxel_keys(points: np.ndarray, voxel_size_m: float) -> tuple[np.ndarray, int]:
    """Voxel key of each point and the keys' bound: (N,) int64 in the voxels' lexicographic
    order, all below the bound (the box's cell count), or (N, 3) int64 rows and bound 0 for a
    huge extent (astronomic coordinates, tiny voxels) whose flat keys would overflow. A 1-D
    unique is 5x faster than a row-wise one."""
    # Column by column: numpy's axis-0 reductions over an (N, 3) array took 5x longer.
    columns = []
    for axis in range(3):
        column = np.floor(points[:, axis] / voxel_size_m).astype(np.int64)  # (N,)
        column -= column.min()
        columns.append(column)
    dims = [int(column.max()) + 1 for column in columns]
    if float(dims[0]) * float(dims[1]) * float(dims[2]) < 2.0**62:
        flat = columns[0] * dims[1]
        flat += columns[1]
        flat *= dims[2]
        flat += columns[2]
        return flat, dims[0] * dims[1] * dims[2]  # (N,)
    return np.stack(columns, axis=1), 0


def occupied_voxels(points: np.ndarray, voxel_size_m: float) -> int:
    """Number of occupied voxels of edge `voxel_size_m` among `points` (N, 3)."""
    if len(points) == 0:
        return 0
    keys, _ = _voxel_keys(points, voxel_size_m)
    return int(len(np.unique(keys, axis=0 if keys.ndim == 2 else None)))


def _voxel_inverse(points: np.ndarray, voxel_size_m: float) -> tuple[np.ndarray, int]:
    """(N,) voxel index of each point, voxels numbered in ascending key order, and M."""
    keys, bound = _voxel_keys(points, voxel_size_m)
    if 0 < bound <= 4 * len(keys):
        # A compact grid (a room, a camera view): rank the occupied cells by a count over the
        # grid instead of a sort, 4x faster; the same numbering.
        occupied = np.zeros(bound, dtype=bool)
        occupied[keys] = True
        rank = np.cumsum(occupied, dtype=np.int64 if len(keys) >= 2**31 else np.int32)
        rank -= 1
        return rank[keys].astype(np.intp), int(rank[-1]) + 1
    _, inverse = np.unique(keys, axis=0 if keys.ndim == 2 else None, return_inverse=True)
    inverse = inverse.reshape(-1)
    return inverse, int(inverse.max()) + 1


def voxel_downsample_attributes(points: np.ndarray, voxel_size_m: float,
                                *attributes: np.ndarray) -> tuple[np.ndarray, ...]:
    """`voxel_downsample` that also averages per-point attributes (colours, intensity, ...).

    Args:
        points: (N, 3) float array, finite.
        voxel_size_m: edge length of a voxel, > 0.
        attributes: arrays of N rows each, (N,) or (N, ...).

    Returns:
        (centroids (M, 3) float32, *each attribute averaged per voxel, (M, ...)), voxels in
        `voxel_downsample`'s order; integer attributes are rounded back to their dtype.
    """
    if voxel_size_m <= 0.0:
        raise InputError(f'voxel_size_m must be > 0, got {voxel_size_m}')
    for index, values in enumerate(attributes):
        if len(values) != len(points):
            raise InputError(f'attributes[{index}] has {len(values)} rows, points have '
                             f'{len(points)}')
    if len(points) == 0:
        return (np.zeros((0, 3), dtype=np.float32), *attributes)
    inverse, num_voxels = _voxel_inverse(points, voxel_size_m)
    count = np.bincount(inverse, minlength=num_voxels).astype(np.float64)  # (M,)
    out = []
    for values in (points, *attributes):
        flat = values.reshape(len(values), -1).astype(np.float64)  # (N, C)
        mean = np.empty((num_voxels, flat.shape[1]), dtype=np.float64)
        for column in range(flat.shape[1]):
            mean[:, column] = np.bincount(inverse, weights=flat[:, column],
                                          minlength=num_voxels)
        mean /= count[:, None]
        if np.issubdtype(values.dtype, np.integer):
            mean = np.round(mean)
        dtype = np.float32 if values is points else values.dtype
        out.append(mean.astype(dtype).reshape((num_voxels,) + values.shape[1:]))
    return tuple(out)


def _check_float(value: Any, name: str, *, allow_inf: bool = False) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InputError(f'{name} must be a number, got {value!r}') from None
    if math.isnan(number) or (math.isinf(number) and not allow_inf):
        raise InputError(f'{name} must be finite, got {value!r}')
    return number


def _check_corner(value: Any, name: str) -> np.ndarray | None:
    if value is None:
        return None
    try:
        corner = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f'{name} must be three numbers (x, y, z), got {value!r}') from None
    if corner.shape != (3,) or np.isnan(corner).any():
        raise InputError(f'{name} must be three numbers (x, y, z), got {value!r}')
    return corner


def preprocess_cloud(
    points: Any,
    *,
    voxel_size_m: float = 0.0,
    min_range_m: float = 0.0,
    max_range_m: float = float('inf'),
    crop_min: Any = None,
    crop_max: Any = None,
    max_points: int = 0,
    rng: RngLike = None,
    name: str = 'points',
) -> np.ndarray:
    """Sanitize a cloud and apply range limits, crop box, voxel downsampling and a point cap.

    Args:
        points: (N, >=3) array-like in the sensor frame (see `sanitize_points`).
        voxel_size_m: voxel edge for centroid downsampling; 0 disables it.
        min_range_m, max_range_m: keep points whose distance from the sensor origin r satisfies
            min_range_m <= r <= max_range_m (0 and inf disable the limits).
        crop_min, crop_max: optional (3,) corners of an axis-aligned box (inclusive); either may
            be given alone, entries may be +-inf.
        max_points: hard cap on the output size by uniform random choice without replacement
            (input order kept); 0 disables it.
        rng: numpy Generator, int seed or None (seed 0): used only by the cap.
        name: what the errors about `points` call the cloud (a registrar passes its side).

    Returns:
        (M, 3) float32, 1 <= M.

    Raises:
        InputError: bad points (see `sanitize_points`), an invalid option (names the option and
            the valid range), or no point left after the range and crop limits.
    """
    voxel_size_m = _check_float(voxel_size_m, 'voxel_size_m')
    if voxel_size_m < 0.0:
        raise InputError(f'voxel_size_m must be >= 0 (0 disables it), got {voxel_size_m}')
    min_range_m = _check_float(min_range_m, 'min_range_m')
    max_range_m = _check_float(max_range_m, 'max_range_m', allow_inf=True)
    if min_range_m < 0.0:
        raise InputError(f'min_range_m must be >= 0, got {min_range_m}')
    if max_range_m <= min_range_m:
        raise InputError(
            f'max_range_m must be > min_range_m ({min_range_m}), got {max_range_m}'
        )
    box_min = _check_corner(crop_min, 'crop_min')
    box_max = _check_corner(crop_max, 'crop_max')
    if box_min is not None and box_max is not None and (box_min > box_max).any():
        raise InputError(f'crop_min {box_min.tolist()} must be <= crop_max {box_max.tolist()}')
    if isinstance(max_points, bool) or not isinstance(max_points, (int, np.integer)):
        raise InputError(f'max_points must be an int >= 0 (0 disables it), got {max_points!r}')
    if max_points < 0:
        raise InputError(f'max_points must be >= 0 (0 disables it), got {max_points}')

    xyz = sanitize_points(points, name=name)  # (N, 3); errors name the cloud `name`
    num_finite = xyz.shape[0]
    keep = None
    if min_range_m > 0.0 or math.isfinite(max_range_m):
        range_sq = np.einsum('ij,ij->i', xyz, xyz, dtype=np.float64)  # (N,)
        keep = (range_sq >= min_range_m * min_range_m) & (range_sq <= max_range_m * max_range_m)
    if box_min is not None:
        inside = (xyz >= box_min).all(axis=1)
        keep = inside if keep is None else keep & inside
    if box_max is not None:
        inside = (xyz <= box_max).all(axis=1)
        keep = inside if keep is None else keep & inside
    if keep is not None:
        xyz = xyz[keep]
        if xyz.shape[0] == 0:
            raise InputError(
                f'points: none of the {num_finite} finite points is inside the range limits '
                f'[{min_range_m}, {max_range_m}] m and the crop box '
                f'{None if box_min is None else box_min.tolist()} .. '
                f'{None if box_max is None else box_max.tolist()}'
            )
    if voxel_size_m > 0.0:
        xyz = voxel_downsample(xyz, voxel_size_m)
    if 0 < max_points < xyz.shape[0]:
        chosen = as_generator(rng).choice(xyz.shape[0], size=int(max_points), replace=False)
        xyz = xyz[np.sort(chosen)]
    return np.ascontiguousarray(xyz, dtype=np.float32)
