"""Stage 4: local reference frame (LRF) per patch, for rotation-invariant descriptors.

z axis (SpinNet / VRHCF authors): the eigenvector of the smallest eigenvalue of the covariance
of the patch points about the keypoint, i.e. a normal-like axis. The authors' `Construct_LRF`
uses the plain, unweighted scatter matrix sum_i p_i p_i^T; here each point is weighted by
(radius_m - |p_i|) as in SHOT and TOLDI, which makes the axis less sensitive to what enters or
leaves the rim of the sphere (the part that differs most between two sensors' views).

z sign: the authors orient z towards the sensor origin (flip when -z . keypoint < 0), which needs
the keypoint's absolute position. Pass `view_vectors` (keypoint -> sensor, e.g. -centers for a
cloud in its sensor frame) to get exactly that convention. Without it, the sign is intrinsic
(TOLDI-like): z is chosen so that sum_i w_i (p_i . z) <= 0, i.e. the neighbours lie mostly
"below" the tangent plane (z points out of the convex side). Only the intrinsic rule is invariant
to an arbitrary rotation of the patch.

x axis (TOLDI): the weighted sum of the projections of the points onto the tangent plane,
weights (radius_m - |p_i|)^2 * (p_i . z)^2, so it points towards the largest out-of-plane
structure. The handcrafted descriptor has no max-pool over longitude and needs this repeatable
x; the network's longitude max-pool would tolerate an arbitrary one (the authors take the
minimal rotation that maps z onto +z, which leaves x to the global frame). When that sum
cancels (flat or symmetric patch), x falls back to the direction of largest spread (the
principal eigenvector, signed towards the weighted majority of points).

Degenerate patches (counts < 3, fewer than two weighted points off the center, e.g. all points
at the center or outside the sphere) get the identity frame; rank-deficient (collinear) ones
get some orthonormal frame. The result is never NaN.
"""
from __future__ import annotations

import numpy as np

from vrhcf_core.patches import PatchSet
from vrhcf_core.preprocess import InputError

__all__ = ['align_patch_set', 'align_patches', 'compute_lrf', 'compute_lrf_set']

# Tangent-plane sums shorter than this fraction of their summed lengths are treated as cancelled.
_X_CANCEL_RATIO = 1e-3
# Upper-triangle entries (i, j) of a 3 x 3 symmetric matrix, and the full matrix from them.
_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
_SYMMETRIC = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])


def _check_patches(patches: np.ndarray) -> np.ndarray:
    patches = np.asarray(patches)
    if patches.ndim != 3 or patches.shape[2] != 3:
        raise InputError(f'patches must have shape (K, P, 3), got {patches.shape}')
    return np.ascontiguousarray(patches, dtype=np.float32)


def _check_frame_options(radius_m, view_vectors,
                         num_patches: int) -> tuple[float, np.ndarray | None]:
    radius_m = float(radius_m)
    if not np.isfinite(radius_m) or radius_m <= 0.0:
        raise InputError(f'radius_m must be finite and > 0, got {radius_m}')
    if view_vectors is not None:
        view_vectors = np.asarray(view_vectors, dtype=np.float64)
        if view_vectors.shape != (num_patches, 3):
            raise InputError(
                f'view_vectors must have shape ({num_patches}, 3), got {view_vectors.shape}'
            )
    return radius_m, view_vectors


def compute_lrf(
    patches: np.ndarray,
    counts: np.ndarray | None,
    *,
    radius_m: float,
    view_vectors: np.ndarray | None = None,
) -> np.ndarray:
    """Compute a right-handed orthonormal LRF for every patch.

    Args:
        patches: (K, P, 3) coordinates relative to the keypoint (from `extract_patches`).
        counts: (K,) distinct real neighbours per patch; patches with counts < 3 get the
            identity frame. None treats every patch as non-degenerate by count.
        radius_m: patch radius (> 0); points farther away get zero weight.
        view_vectors: optional (K, 3) vectors from each keypoint towards the sensor; when given,
            z is oriented so that z . view_vector >= 0 (the authors' convention) instead of the
            intrinsic rule.

    Returns:
        (K, 3, 3) float32; rows are the x, y, z axes (det = +1). `align_patches` maps a patch
        into this frame; for a rotated patch R p the frame is lrf @ R.T.
    """
    patches = _check_patches(patches)
    num_patches = patches.shape[0]
    radius_m, view_vectors = _check_frame_options(radius_m, view_vectors, num_patches)
    if counts is not None:
        counts = np.asarray(counts).reshape(-1)
        if counts.shape[0] != num_patches:
            raise InputError(f'counts must have shape ({num_patches},), got {counts.shape}')
    if num_patches == 0:
        return np.zeros((0, 3, 3), np.float32)

    num_slots = patches.shape[1]
    if num_slots == 0:  # no points at all: no geometry
        return np.tile(np.eye(3, dtype=np.float32), (num_patches, 1, 1))
    dense = PatchSet.from_dense(patches)
    return _frames(dense.points, None, dense.patch, dense.offsets, counts, radius_m,
                   view_vectors)


def compute_lrf_set(patch_set: PatchSet, *, radius_m: float,
                    view_vectors: np.ndarray | None = None) -> np.ndarray:
    """`compute_lrf` of the dense patches a `PatchSet` stands for (the same frames, to float
    rounding), from its distinct points and their multiplicities. Returns (K, 3, 3) float32."""
    num_patches = patch_set.num_patches
    radius_m, view_vectors = _check_frame_options(radius_m, view_vectors, num_patches)
    if num_patches == 0:
        return np.zeros((0, 3, 3), np.float32)
    return _frames(patch_set.points, patch_set.weights, patch_set.patch, patch_set.offsets,
                   patch_set.counts, radius_m, view_vectors)


def _frames(points: np.ndarray, multiplicity: np.ndarray | None, patch: np.ndarray,
            offsets: np.ndarray, counts: np.ndarray | None, radius_m: float,
            view_vectors: np.ndarray | None) -> np.ndarray:
    """The LRF of every patch from its entries: points (T, 3) float32, each counted
    `multiplicity` (T,) times (None: once), entries offsets[k]:offsets[k + 1] (all non-empty)
    belonging to patch k = patch[t]."""
    starts = offsets[:-1]

    def total(values: np.ndarray, dtype=None) -> np.ndarray:  # per-patch sums of entry values
        summed = np.add.reduceat(values, starts, axis=0)
        return summed if dtype is None else summed.astype(dtype)

    lengths = np.diff(offsets)

    def each(values: np.ndarray) -> np.ndarray:  # a per-patch value for every entry
        return np.repeat(values, lengths, axis=0)

    distance = np.sqrt(np.einsum('ti,ti->t', points, points))  # (T,)
    weight = np.maximum(np.float32(radius_m) - distance, 0.0)  # (T,)
    mass = weight if multiplicity is None else weight * multiplicity  # (T,) weight x copies
    # The six distinct products of the weighted scatter matrix, summed per patch.
    weighted = points * mass[:, None]  # (T, 3)
    products = np.empty((points.shape[0], 6), np.float32)
    for column, (i, j) in enumerate(_UPPER):
        np.multiply(weighted[:, i], points[:, j], out=products[:, column])
    upper = total(products, np.float64)  # (K, 6)
    scatter = upper[:, _SYMMETRIC]  # (K, 3, 3)
    weight_sum = total(mass.astype(np.float64))  # (K,)
    covariance = scatter / np.maximum(weight_sum, 1e-30)[:, None, None]
    covariance = 0.5 * (covariance + covariance.transpose(0, 2, 1))
    finite = np.isfinite(covariance).all(axis=(1, 2))  # (K,) False for NaN/Inf input
    covariance[~finite] = 0.0  # eigh does not converge on NaN
    _, eigenvectors = np.linalg.eigh(covariance)  # ascending eigenvalues, (K, 3, 3)
    z_axis = eigenvectors[:, :, 0]  # (K, 3)
    major = eigenvectors[:, :, 2]  # (K, 3)

    height = np.einsum('ti,ti->t', points, each(z_axis.astype(np.float32)))  # (T,)
    if view_vectors is None:
        flip = total((mass * height).astype(np.float64)) > 0.0  # (K,)
    else:
        flip = np.einsum('ki,ki->k', z_axis, view_vectors) < 0.0
    sign = np.where(flip, -1.0, 1.0)  # (K,)
    z_axis = z_axis * sign[:, None]
    height *= each(sign.astype(np.float32))

    # TOLDI x axis: sum_i w1 * w2 * (p_i - (p_i . z) z), with w1 * w2 = (w_i * h_i)^2. The
    # projection is applied to the summed vector, which is the same by linearity.
    x_weight = np.square(weight * height)  # (T,)
    if multiplicity is not None:
        x_weight *= multiplicity
    x_raw = total(points * x_weight[:, None], np.float64)  # (K, 3)
    x_sum = x_raw - np.einsum('ki,ki->k', x_raw, z_axis)[:, None] * z_axis
    tangent_length = np.sqrt(np.maximum(np.square(distance) - np.square(height), 0.0))
    x_scale = total((x_weight * tangent_length).astype(np.float64))  # (K,)
    x_length = np.linalg.norm(x_sum, axis=1)
    x_ok = (x_length > _X_CANCEL_RATIO * x_scale) & (x_scale > 0.0)
    major_height = np.einsum('ti,ti->t', points, each(major.astype(np.float32)))  # (T,)
    major_side = total((mass * major_height).astype(np.float64))
    major = major * np.where(major_side < 0.0, -1.0, 1.0)[:, None]
    x_unit = x_sum / np.maximum(x_length, 1e-300)[:, None]
    x_axis = np.where(x_ok[:, None], x_unit, major)  # unit length, orthogonal to z
    x_axis = x_axis - np.einsum('ki,ki->k', x_axis, z_axis)[:, None] * z_axis
    x_norm = np.linalg.norm(x_axis, axis=1)
    x_axis = x_axis / np.maximum(x_norm, 1e-300)[:, None]
    y_axis = np.cross(z_axis, x_axis)
    lrf = np.stack([x_axis, y_axis, z_axis], axis=1)  # (K, 3, 3)

    # Fewer than two weighted points off the center (copies count): no geometry for a frame.
    off_center = ((weight > 0.0) & (distance > 1e-6 * radius_m)).astype(np.float32)
    if multiplicity is not None:
        off_center *= multiplicity
    support = total(off_center)  # (K,)
    degenerate = (support < 2) | ~finite | ~(weight_sum > 0.0) | ~(x_norm > 0.5)
    degenerate |= ~np.isfinite(lrf).all(axis=(1, 2))
    if counts is not None:
        degenerate |= counts < 3
    lrf[degenerate] = np.eye(3)
    return lrf.astype(np.float32)


def align_patches(patches: np.ndarray, lrf: np.ndarray) -> np.ndarray:
    """Express every patch in its local frame.

    Args:
        patches: (K, P, 3) centred patch coordinates.
        lrf: (K, 3, 3) frames from `compute_lrf` (rows x, y, z).

    Returns:
        (K, P, 3) float32, p_local = lrf @ p for every point (p @ lrf.T per patch).
    """
    patches = _check_patches(patches)
    lrf = np.asarray(lrf)
    if lrf.shape != (patches.shape[0], 3, 3):
        raise InputError(f'lrf must have shape ({patches.shape[0]}, 3, 3), got {lrf.shape}')
    frames = np.asarray(lrf, dtype=np.float32)
    return np.matmul(patches, frames.transpose(0, 2, 1))  # (K, P, 3)


def align_patch_set(patch_set: PatchSet, lrf: np.ndarray) -> np.ndarray:
    """`align_patches` for a `PatchSet`: (T, 3) float32, every entry in its patch's frame."""
    lrf = np.asarray(lrf, dtype=np.float32)
    if lrf.shape != (patch_set.num_patches, 3, 3):
        raise InputError(f'lrf must have shape ({patch_set.num_patches}, 3, 3), got {lrf.shape}')
    return np.einsum('tij,tj->ti', lrf[patch_set.patch], patch_set.points)
