"""Typed configuration: one frozen dataclass per stage, combined into `RegistrationConfig`.

Named presets live in `PRESETS` (one place): `paper` is the authors' sizes (the fidelity
reference, slow on a CPU), `fast` is sized for a robot's CPU, `handcrafted` uses the normalized
spherical voxel grid itself as the descriptor (no network, no weights).

Every config validates its own fields on construction, so a bad value fails where it is set,
with a message naming the field and the valid range.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
import math
from typing import Any

from vrhcf_core.errors import VrhcfError

__all__ = [
    'AcceptanceConfig', 'ConfigError', 'DESCRIPTOR_KINDS', 'DescriptorConfig', 'FILTER_METHODS',
    'FilterConfig', 'INPUT_TRANSFORMS', 'KEYPOINT_METHODS', 'KeypointConfig', 'MATCHING_METHODS',
    'MatchingConfig', 'NETWORK_PRECISIONS', 'NORMALIZATION_METHODS', 'NetworkConfig', 'POOLINGS',
    'POSE_METHODS', 'PatchConfig', 'PoseConfig', 'PreprocessConfig', 'PRESETS',
    'RegistrationConfig', 'VoxelGridConfig', 'scaled',
]

# The method names of the stages, defined here once: the configs validate against them and the
# stage modules (which import them from here, as this module imports no torch) check their own
# arguments against the same tuples. What each name means is documented in its stage module.
KEYPOINT_METHODS = ('fps', 'random')  # keypoints.py
NORMALIZATION_METHODS = ('msn', 'sphere', 'none')  # voxelization.py
INPUT_TRANSFORMS = ('none', 'sqrt')  # network.py
POOLINGS = ('lat_lon', 'longitude')  # network.py
DESCRIPTOR_KINDS = ('network', 'handcrafted', 'fpfh')  # descriptors.py
NETWORK_PRECISIONS = ('auto', 'fp32', 'bf16', 'int8')  # inference.py
MATCHING_METHODS = ('scg', 'mnn', 'nn')  # matching.py
FILTER_METHODS = ('hcf', 'hcf_layers', 'seeded', 'sc2', 'none')  # filtering.py
POSE_METHODS = ('svd', 'ransac')  # pose.py


class ConfigError(VrhcfError):
    """A configuration value is out of its valid range."""


def _check(condition: bool, name: str, message: str) -> None:
    if not condition:
        raise ConfigError(f'{name}: {message}')


def _choice(value: str, name: str, allowed: tuple[str, ...]) -> None:
    _check(value in allowed, name, f'must be one of {allowed}, got {value!r}')


@dataclass(frozen=True)
class PreprocessConfig:
    """Per-cloud preprocessing (a Kinect and a LiDAR need different values)."""

    voxel_size_m: float = 0.025
    min_range_m: float = 0.0
    max_range_m: float = math.inf
    crop_min: tuple[float, float, float] | None = None
    crop_max: tuple[float, float, float] | None = None
    max_points: int = 200_000  # hard cap after downsampling; 0 = no cap

    def __post_init__(self) -> None:
        _check(self.voxel_size_m >= 0.0, 'voxel_size_m', f'must be >= 0, got {self.voxel_size_m}')
        _check(self.min_range_m >= 0.0, 'min_range_m', f'must be >= 0, got {self.min_range_m}')
        _check(self.max_range_m > self.min_range_m, 'max_range_m',
               f'must be > min_range_m ({self.min_range_m}), got {self.max_range_m}')
        _check(self.max_points >= 0, 'max_points', f'must be >= 0, got {self.max_points}')
        for name in ('crop_min', 'crop_max'):
            value = getattr(self, name)
            if value is not None:
                _check(len(value) == 3, name, f'must have 3 values, got {value!r}')
                object.__setattr__(self, name, tuple(float(v) for v in value))
        if self.crop_min is not None and self.crop_max is not None:
            _check(all(a < b for a, b in zip(self.crop_min, self.crop_max)), 'crop_max',
                   f'must be > crop_min on every axis, got {self.crop_min} .. {self.crop_max}')


@dataclass(frozen=True)
class KeypointConfig:
    """Keypoints per cloud: `num_keypoints`, or with `spacing_m` > 0 as many as the cloud has
    voxels of that size, between `min_keypoints` and `num_keypoints`.

    The spacing rule matters across sensors: a LiDAR sees a whole room, a depth camera a few
    square metres, and a fixed count would leave the LiDAR's keypoints too far apart (~0.45 m
    for 500 over a room) for any of them to lie within the 0.1 m of a true correspondence.
    """

    num_keypoints: int = 500
    method: str = 'fps'  # 'fps' | 'random'
    spacing_m: float = 0.0
    min_keypoints: int = 64
    # > 0: points within this distance of the cloud's largest plane (a street's road) are no
    # keypoint candidates (`keypoints.keypoints_from_config`); 0: every point is one
    ground_band_m: float = 0.0

    def __post_init__(self) -> None:
        _check(self.num_keypoints >= 3, 'num_keypoints', f'must be >= 3, got {self.num_keypoints}')
        _choice(self.method, 'keypoints.method', KEYPOINT_METHODS)
        _check(self.spacing_m >= 0.0, 'spacing_m', f'must be >= 0, got {self.spacing_m}')
        _check(math.isfinite(self.ground_band_m) and self.ground_band_m >= 0.0, 'ground_band_m',
               f'must be finite and >= 0, got {self.ground_band_m}')
        _check(3 <= self.min_keypoints <= self.num_keypoints, 'min_keypoints',
               f'must be in [3, num_keypoints={self.num_keypoints}], got {self.min_keypoints}')


@dataclass(frozen=True)
class PatchConfig:
    radius_m: float = 0.3
    num_points: int = 512  # fixed points per patch (keypoint kept)
    # Multi-scale descriptors: one patch per factor (radius_m x factor, num_points each) around
    # every keypoint, each described by the same network, the unit descriptors concatenated and
    # divided by sqrt(len(scales)) (a unit vector whose squared distance is the mean of the
    # scales'). (1.0,): the single-scale descriptor the weights were trained on.
    scales: tuple[float, ...] = (1.0,)
    # The local reference frames from patches lrf_scale x radius_m (each on the cloud coarsened
    # to lrf_scale x the side's voxel, as many points), the grids still from the radius_m
    # patches; 1.0: one patch for both, as the weights were trained. Measured on LiDAR-like
    # validation pairs and not taken (no gain: MODEL_CARD.md, "Measured and not taken").
    lrf_scale: float = 1.0

    def __post_init__(self) -> None:
        _check(math.isfinite(self.lrf_scale) and self.lrf_scale >= 1.0, 'patches.lrf_scale',
               f'must be finite and >= 1, got {self.lrf_scale}')
        _check(self.radius_m > 0.0, 'radius_m', f'must be > 0, got {self.radius_m}')
        _check(self.num_points >= 8, 'patches.num_points', f'must be >= 8, got {self.num_points}')
        try:
            scales = tuple(float(v) for v in (self.scales if isinstance(self.scales, (list, tuple))
                                              else (self.scales,)))
        except (TypeError, ValueError):
            scales = ()
        _check(len(scales) >= 1 and all(math.isfinite(v) and v > 0.0 for v in scales),
               'patches.scales', f'must be one or more factors > 0, got {self.scales!r}')
        _check(len(set(scales)) == len(scales), 'patches.scales',
               f'must not repeat a factor, got {self.scales!r}')
        object.__setattr__(self, 'scales', scales)


@dataclass(frozen=True)
class VoxelGridConfig:
    """Spherical voxel grid N x M x K (longitude x latitude x radius) and its normalization."""

    num_longitude: int = 24
    num_latitude: int = 12
    num_radial: int = 8
    soft: bool = True  # trilinear soft assignment (authors) vs hard counts
    normalization: str = 'msn'  # 'msn' (paper eq. 3) | 'sphere' (ablation) | 'none'

    def __post_init__(self) -> None:
        for name in ('num_longitude', 'num_latitude', 'num_radial'):
            _check(getattr(self, name) >= 2, name, f'must be >= 2, got {getattr(self, name)}')
        _choice(self.normalization, 'voxel_grid.normalization', NORMALIZATION_METHODS)

    @property
    def grid(self) -> tuple[int, int, int]:
        """Tensor layout (R, Lat, Lon): radial first, longitude (the circular axis) last."""
        return (self.num_radial, self.num_latitude, self.num_longitude)


@dataclass(frozen=True)
class NetworkConfig:
    """3DCCN widths; the input grid comes from `VoxelGridConfig`."""

    channels_3d: tuple[int, ...] = (8, 16, 32)
    channels_2d: tuple[int, ...] = (32, 64, 64)
    descriptor_dim: int = 32
    input_transform: str = 'none'  # 'none' | 'sqrt' (applied to the grid inside the network)
    pooling: str = 'lat_lon'  # 'lat_lon' (paper) | 'longitude' (keeps latitude; network.py)

    def __post_init__(self) -> None:
        _choice(self.input_transform, 'network.input_transform', INPUT_TRANSFORMS)
        _choice(self.pooling, 'network.pooling', POOLINGS)
        object.__setattr__(self, 'channels_3d', tuple(int(c) for c in self.channels_3d))
        object.__setattr__(self, 'channels_2d', tuple(int(c) for c in self.channels_2d))
        _check(len(self.channels_3d) >= 1 and min(self.channels_3d) > 0, 'channels_3d',
               f'must be positive widths, got {self.channels_3d}')
        _check(min(self.channels_2d, default=1) > 0, 'channels_2d',
               f'must be positive widths, got {self.channels_2d}')
        _check(self.descriptor_dim >= 4, 'descriptor_dim',
               f'must be >= 4, got {self.descriptor_dim}')


@dataclass(frozen=True)
class DescriptorConfig:
    # 'network' (3DCCN) | 'handcrafted' (normalized voxel grid) | 'fpfh' (Open3D FPFH at the
    # keypoints, radius patches.radius_m: the point-based 'without SV' ablation)
    kind: str = 'network'
    batch_size: int = 256
    # the network at inference (inference.py): 'auto' = bfloat16 on a CPU with bf16 units
    # (about 3x faster, descriptors within cosine 0.9999), else int8 where a registrar measures
    # it faster and agreeing (AVX2 CPUs: oneDNN's int8 convolutions, descriptors within cosine
    # 0.998 on its probe grids: `lite`'s network), float32 elsewhere; 'fp32' gives the training
    # network's results to float rounding
    precision: str = 'auto'

    def __post_init__(self) -> None:
        _choice(self.kind, 'descriptor.kind', DESCRIPTOR_KINDS)
        _choice(self.precision, 'descriptor.precision', NETWORK_PRECISIONS)
        _check(self.batch_size >= 1, 'batch_size', f'must be >= 1, got {self.batch_size}')


@dataclass(frozen=True)
class MatchingConfig:
    method: str = 'scg'  # 'scg' (paper) | 'mnn' (ablation) | 'nn' (authors' code)
    top_k: int = 0  # SCG correspondences kept; 0 = as many as source keypoints
    temperature: float = 0.1

    def __post_init__(self) -> None:
        _choice(self.method, 'matching.method', MATCHING_METHODS)
        _check(self.top_k >= 0, 'top_k', f'must be >= 0, got {self.top_k}')
        _check(self.temperature > 0.0, 'temperature', f'must be > 0, got {self.temperature}')


@dataclass(frozen=True)
class FilterConfig:
    """Correspondence filtering; filtering.py's module docstring describes each method and
    option. The defaults are the values the filter has always run with (the authors' where their
    code has one: consensus sets of 200 filtered by 0.5 down to 15, 8000 correspondences, NMS at
    0.1 m, 20 refinement iterations)."""

    # 'hcf_layers' (the paper's HCF: G^L into SVD or RANSAC) | 'hcf' (the paper's layers + this
    # project's consensus extension) | 'seeded' (authors' code) | 'sc2' | 'none' (filtering.py)
    method: str = 'hcf'
    num_layers: int = 3
    keep_ratio: float = 0.8
    sigma_d_m: float = 0.1  # length-consistency threshold of the compatibility matrices
    min_keep: int = 10  # a layer never prunes below this many correspondences
    inlier_threshold_m: float = 0.1  # a hypothesis' inlier radius (choice, refinement, labels)
    refine_iterations: int = 20  # reweighted SVD rounds on the best hypothesis (0 = none)
    nms_radius_m: float = 0.1  # seeds suppress each other within this (source positions)
    num_seeds: int = 100  # hcf / sc2: seeds of the consensus step
    consensus_size: int = 30  # hcf / sc2: second-order partners per seed
    seed_ratio: float = 0.2  # seeded: at most this share of the correspondences seeds
    seed_consensus_size: int = 200  # seeded: consensus set per seed
    seed_filter_ratio: float = 0.5  # seeded: each round keeps this share of the set
    seed_final_size: int = 15  # seeded: rounds stop at this set size
    max_correspondences: int = 8000  # seeded: only the first ones seed (all are labelled)
    power_iterations: int = 10  # seeded: power iterations of the leading eigenvector
    # hcf / sc2: the hierarchy and the seeds see at most this many correspondences, those with
    # the most length-consistent partners (its cost grows as C^3); all are labelled. 0 = all.
    max_candidates: int = 1000

    def __post_init__(self) -> None:
        _choice(self.method, 'filtering.method', FILTER_METHODS)
        _check(self.num_layers >= 1, 'num_layers', f'must be >= 1, got {self.num_layers}')
        _check(0.0 < self.keep_ratio <= 1.0, 'keep_ratio',
               f'must be in (0, 1], got {self.keep_ratio}')
        _check(self.sigma_d_m > 0.0, 'sigma_d_m', f'must be > 0, got {self.sigma_d_m}')
        for name in ('inlier_threshold_m', 'nms_radius_m'):
            value = getattr(self, name)
            _check(math.isfinite(value) and value > 0.0, f'filtering.{name}',
                   f'must be finite and > 0, got {value}')
        for name in ('min_keep', 'num_seeds', 'consensus_size', 'seed_consensus_size',
                     'seed_final_size', 'max_correspondences', 'power_iterations'):
            value = getattr(self, name)
            _check(value >= 1, f'filtering.{name}', f'must be >= 1, got {value}')
        _check(self.refine_iterations >= 0, 'filtering.refine_iterations',
               f'must be >= 0, got {self.refine_iterations}')
        _check(self.max_candidates >= 0, 'filtering.max_candidates',
               f'must be >= 0 (0 = all), got {self.max_candidates}')
        _check(0.0 < self.seed_ratio <= 1.0, 'filtering.seed_ratio',
               f'must be in (0, 1], got {self.seed_ratio}')
        _check(0.0 < self.seed_filter_ratio < 1.0, 'filtering.seed_filter_ratio',
               f'must be in (0, 1), got {self.seed_filter_ratio}')


@dataclass(frozen=True)
class PoseConfig:
    method: str = 'svd'  # 'svd' (weighted Kabsch on the filtered set) | 'ransac'
    inlier_threshold_m: float = 0.1
    ransac_max_iterations: int = 50_000
    ransac_confidence: float = 0.999
    icp_refine: bool = False
    icp_max_correspondence_distance_m: float = 0.05
    icp_max_iterations: int = 30
    # after ICP, for two LiDARs of one rig: point-to-plane ICP on the scene's surfaces at
    # structure_voxel_m (0: the clouds as given, before the preprocessing's voxels and point cap;
    # its ranges and crops apply), the planes from the cloud covering more of the scene
    # (vrhcf_core/structure.py)
    structure_refine: bool = False
    structure_voxel_m: float = 0.0
    # with structure_refine, in place of its six-degree ICP: level the source's ground onto the
    # target's (tilt, height), then yaw and the shift along it off the ground (ground.py)
    ground_plane: bool = False
    ground_plane_distance_m: float = 0.04  # the ground fit's inlier distance (its returns' noise)

    def __post_init__(self) -> None:
        _choice(self.method, 'pose.method', POSE_METHODS)
        _check(self.inlier_threshold_m > 0.0, 'inlier_threshold_m',
               f'must be > 0, got {self.inlier_threshold_m}')
        _check(self.ransac_max_iterations >= 1, 'ransac_max_iterations',
               f'must be >= 1, got {self.ransac_max_iterations}')
        _check(0.0 < self.ransac_confidence < 1.0, 'ransac_confidence',
               f'must be in (0, 1), got {self.ransac_confidence}')
        _check(self.icp_max_correspondence_distance_m > 0.0, 'icp_max_correspondence_distance_m',
               f'must be > 0, got {self.icp_max_correspondence_distance_m}')
        _check(self.ground_plane_distance_m > 0.0, 'pose.ground_plane_distance_m',
               f'must be > 0, got {self.ground_plane_distance_m}')
        _check(self.structure_voxel_m >= 0.0, 'pose.structure_voxel_m',
               f'must be >= 0 (0 = the clouds as given), got {self.structure_voxel_m}')
        _check(self.structure_refine or not self.ground_plane, 'pose.ground_plane',
               'is a step of the structure refinement: set pose.structure_refine too')


@dataclass(frozen=True)
class AcceptanceConfig:
    """When a result counts as converged (anything less is `converged=False`, not an error).

    The verdict is `vrhcf_core.scoring.judge`: enough consistent correspondences, and the
    calibrated `confidence` (the probability that the pose is right, from signals that hold on
    partial overlap) at least `min_confidence`. The confidence model is fitted by
    `vrhcf fit-confidence` and shipped as `vrhcf_core/weights/<preset>_confidence.json`.
    """

    min_inliers: int = 10
    min_inlier_ratio: float = 0.0
    # vrhcf fit-confidence operating table (MODEL_CARD.md): 0.8 accepted 83 % of the right
    # results and 0.4 % of all results wrong; 0.7 accepted 90 % but 3.1 % wrong
    min_confidence: float = 0.8
    overlap_threshold_m: float = 0.1  # fitness: share of points within this of the other cloud
    confidence_model: str = ''  # JSON path; '' = the preset's shipped model (else fast's)

    def __post_init__(self) -> None:
        _check(self.min_inliers >= 3, 'min_inliers', f'must be >= 3, got {self.min_inliers}')
        _check(0.0 <= self.min_inlier_ratio <= 1.0, 'min_inlier_ratio',
               f'must be in [0, 1], got {self.min_inlier_ratio}')
        _check(0.0 <= self.min_confidence <= 1.0, 'min_confidence',
               f'must be in [0, 1], got {self.min_confidence}')
        _check(self.overlap_threshold_m > 0.0, 'overlap_threshold_m',
               f'must be > 0, got {self.overlap_threshold_m}')


@dataclass(frozen=True)
class RegistrationConfig:
    """The whole pipeline's configuration; build one with `RegistrationConfig.preset(name)`."""

    name: str = 'custom'
    source_preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    target_preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    keypoints: KeypointConfig = field(default_factory=KeypointConfig)
    patches: PatchConfig = field(default_factory=PatchConfig)
    voxel_grid: VoxelGridConfig = field(default_factory=VoxelGridConfig)
    descriptor: DescriptorConfig = field(default_factory=DescriptorConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    filtering: FilterConfig = field(default_factory=FilterConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    acceptance: AcceptanceConfig = field(default_factory=AcceptanceConfig)
    seed: int = 0
    weights_preset: str | None = None  # shipped weights to load; None = the preset's name

    @staticmethod
    def preset(name: str, **overrides: Any) -> RegistrationConfig:
        """Named preset, with optional top-level field overrides (`seed=3`, `matching=...`)."""
        if name not in PRESETS:
            raise ConfigError(f'preset: unknown {name!r}; choose one of {sorted(PRESETS)}')
        return replace(PRESETS[name], **overrides)

    @staticmethod
    def preset_names() -> list[str]:
        return sorted(PRESETS)

    def with_stage(self, **stage_overrides: dict) -> RegistrationConfig:
        """Copy with stage fields changed: `cfg.with_stage(matching={'method': 'mnn'})`."""
        changes = {}
        for stage, values in stage_overrides.items():
            current = getattr(self, stage)
            changes[stage] = replace(current, **values) if isinstance(values, dict) else values
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)

    def with_overrides(self, overrides: dict) -> RegistrationConfig:
        """Copy with values changed by ``{'stage.field': value}`` keys (``'pose.icp_refine'``,
        ``'keypoints.num_keypoints'``), nested ``{stage: {field: value}}`` sections (a config
        file) or top-level fields (``'seed'``). Unknown names raise ConfigError naming them."""
        flat: dict[str, Any] = {}
        for key, value in overrides.items():
            if isinstance(value, dict):
                flat.update({f'{key}.{name}': item for name, item in value.items()})
            else:
                flat[str(key)] = value
        sections = {f.name for f in fields(RegistrationConfig)}
        changes: dict[str, dict] = {}
        top: dict[str, Any] = {}
        for key, value in flat.items():
            stage, _, name = key.partition('.')
            _check(stage in sections, key,
                   f'unknown section {stage!r}; choose one of {sorted(sections)}')
            current = getattr(self, stage)
            if not name:
                _check(not hasattr(current, '__dataclass_fields__'), key,
                       'is a section: give stage.field=value')
                top[stage] = value
                continue
            _check(hasattr(current, '__dataclass_fields__'), key, f'{stage!r} has no fields')
            known = {f.name for f in fields(current)}
            _check(name in known, key, f'unknown field of {stage}; choose one of {sorted(known)}')
            changes.setdefault(stage, {})[name] = value
        try:
            return replace(self, **top, **{stage: replace(getattr(self, stage), **values)
                                           for stage, values in changes.items()})
        except TypeError as error:  # a value of the wrong kind for a field's checks
            raise ConfigError(f'overrides: {error}') from error

    @staticmethod
    def parse_overrides(items: list[str]) -> dict:
        """``['stage.field=value', ...]`` (the CLI's ``--set``) as a `with_overrides` mapping;
        each value is read as YAML (``false``, ``0.3``, ``[1, 2, 3]``)."""
        import yaml

        overrides = {}
        for item in items:
            key, sep, text = item.partition('=')
            _check(bool(sep and key.strip()), '--set', f'{item!r}: expected STAGE.FIELD=VALUE')
            try:
                overrides[key.strip()] = yaml.safe_load(text)
            except yaml.YAMLError as error:
                raise ConfigError(f'--set {item!r}: cannot read the value ({error})') from error
        return overrides

    @staticmethod
    def from_dict(data: dict) -> RegistrationConfig:
        kwargs = {}
        types = {f.name: f for f in fields(RegistrationConfig)}
        for key, value in data.items():
            if key not in types:
                raise ConfigError(f'{key}: unknown configuration section')
            default = getattr(RegistrationConfig(), key)
            if isinstance(value, dict) and hasattr(default, '__dataclass_fields__'):
                kwargs[key] = replace(default, **value)
            else:
                kwargs[key] = value
        return RegistrationConfig(**kwargs)


_KINECT_FAST = PreprocessConfig(voxel_size_m=0.05, max_points=60_000)
_FAST = RegistrationConfig(
    name='fast',
    source_preprocess=_KINECT_FAST,
    target_preprocess=_KINECT_FAST,
    # <= 3000: an SfM reconstruction or a LiDAR scan covers several times the Kinect's view and
    # 1500 left their keypoints too sparse (vrhcf_core/weights/MODEL_CARD.md, 'keypoints')
    keypoints=KeypointConfig(num_keypoints=3000, method='fps', spacing_m=0.12),
    patches=PatchConfig(radius_m=0.35, num_points=384),
    voxel_grid=VoxelGridConfig(num_longitude=24, num_latitude=8, num_radial=8),
    descriptor=DescriptorConfig(kind='network', batch_size=256),
    # ~40 k parameters, ~0.3 ms per patch on one core of this machine (benchmarks/bench_network)
    network=NetworkConfig(channels_3d=(8, 16, 32), channels_2d=(32, 32), descriptor_dim=32,
                          input_transform='sqrt', pooling='longitude'),
    matching=MatchingConfig(method='scg'),
    # Not the paper's HCF: its 3 layers, then this project's consensus extension (filtering.py),
    # ahead of the paper's G^L -> SVD at every L of the layer sweep on simulated pairs, tied at
    # L = 15 on the real training pairs, 4 points ahead in Table 5 (docs/results/, MODEL_CARD.md)
    filtering=FilterConfig(method='hcf', num_layers=3, keep_ratio=0.8, sigma_d_m=0.1),
    pose=PoseConfig(method='svd', icp_refine=True),
)

# Two patch radii per keypoint, r and 3 r (`PatchConfig.scales`), for `outdoor`: on the
# street-scale validation pairs (30) RR 60.0 -> 70.0 %, held out (21) 42.9 -> 52.4 %
# (MODEL_CARD.md, 'Multi-scale descriptors'). Measured for `fast` and not taken: the validation
# split's indoor pairs gained (107: 47.7 -> 63.6 %), but the held-out scans did not (72: 62.5 %
# both), `vrhcf bench` lost 2 of 48 pairs (85.4 -> 81.2 %) and the median time was 1.75x;
# `lite` likewise (validation 53.5 -> 64.8 %), the AVX2 CPUs' speed preset. The network is the
# single-scale one, applied to both patches.
MULTI_SCALE = (1.0, 3.0)


def scaled(config: RegistrationConfig, factor: float, *, name: str) -> RegistrationConfig:
    """`config` with every length multiplied by `factor`: voxels, keypoint spacing and ground
    band, patch radius, the consistency / inlier / NMS / ICP / overlap thresholds.

    The descriptor sees a patch as counts on a spherical grid scaled to its radius, normalized
    by the mass of each ball (MSN), so a scene `factor` times larger sampled `factor` times
    coarser gives the network the same grids: the same weights serve it. The confidence
    model's signals are relative to the thresholds, so the weights' model serves it until the
    scaled preset has one of its own (`outdoor` has: its scenes differ from rooms).
    """
    _check(math.isfinite(factor) and factor > 0.0, 'factor', f'must be > 0, got {factor}')

    def preprocess(p: PreprocessConfig) -> PreprocessConfig:
        return replace(p, voxel_size_m=p.voxel_size_m * factor)

    f, pose = config.filtering, config.pose
    return replace(
        config, name=name, weights_preset=config.weights_preset or config.name,
        source_preprocess=preprocess(config.source_preprocess),
        target_preprocess=preprocess(config.target_preprocess),
        keypoints=replace(config.keypoints, spacing_m=config.keypoints.spacing_m * factor,
                          ground_band_m=config.keypoints.ground_band_m * factor),
        patches=replace(config.patches, radius_m=config.patches.radius_m * factor),
        filtering=replace(f, sigma_d_m=f.sigma_d_m * factor,
                          inlier_threshold_m=f.inlier_threshold_m * factor,
                          nms_radius_m=f.nms_radius_m * factor),
        pose=replace(pose, inlier_threshold_m=pose.inlier_threshold_m * factor,
                     icp_max_correspondence_distance_m=(
                         pose.icp_max_correspondence_distance_m * factor),
                     structure_voxel_m=pose.structure_voxel_m * factor,
                     ground_plane_distance_m=pose.ground_plane_distance_m * factor),
        acceptance=replace(config.acceptance,
                           overlap_threshold_m=config.acceptance.overlap_threshold_m * factor),
    )


PRESETS: dict[str, RegistrationConfig] = {
    # The paper's sizes and the authors' 3DMatch model where the paper is silent. Follows them:
    # 0.025 m voxels, 5000 keypoints by FPS (the paper; the authors' code samples at random:
    # keypoints.method='random'), r = 0.3 m with 2048 points per patch, a 40 x 20 x 15 grid,
    # SCNN's layer list and dilations with descriptor_dim=64 (`SCNN(inchan=1, dim=64)`), SCG,
    # the paper's HCF (layers keeping 80 %, G^L into plain SVD; RANSAC on G^L, the paper's
    # alternative, is pose.method='ransac'). Not the authors' network bit for bit: network.py lists
    # the differences (padding axis, radial kernels derived from the grid), MSN is this
    # project's reading of eq. 3 (voxelization.py), and no authors' weights load into it.
    # Needs trained weights (`vrhcf train --preset paper --device cuda`, or --weights PATH).
    'paper': RegistrationConfig(
        name='paper',
        source_preprocess=PreprocessConfig(voxel_size_m=0.025),
        target_preprocess=PreprocessConfig(voxel_size_m=0.025),
        keypoints=KeypointConfig(num_keypoints=5000, method='fps'),
        patches=PatchConfig(radius_m=0.3, num_points=2048),
        voxel_grid=VoxelGridConfig(num_longitude=40, num_latitude=20, num_radial=15),
        descriptor=DescriptorConfig(kind='network', batch_size=64),
        network=NetworkConfig(channels_3d=(8, 16, 32, 64, 64, 128, 128),
                              channels_2d=(256, 256, 128, 128, 64, 64), descriptor_dim=64),
        matching=MatchingConfig(method='scg'),
        # The paper's G^L -> SVD, on every correspondence (no budget). L = 15: in the layer
        # sweep (`vrhcf bench --layer-sweep`, MODEL_CARD.md) plain SVD on G^L got better with
        # depth up to 15 (real pairs) or stayed best (sim); at 95 % outliers G^L of 5000 (176)
        # is all inliers
        filtering=FilterConfig(method='hcf_layers', num_layers=15, keep_ratio=0.8,
                               sigma_d_m=0.1, max_candidates=0),
        pose=PoseConfig(method='svd'),
    ),
    'fast': _FAST,
    # The grid itself as descriptor needs no weights. Whole-sphere normalization: MSN counted
    # from the centre divides the sparse inner shells by their own small mass, and their
    # sampling noise then weighs as much as the whole sphere in a flat descriptor (held-out
    # patch IR 0.136 vs 0.216 sphere); a trained network learns to weigh the shells instead.
    'handcrafted': replace(
        _FAST, name='handcrafted',
        voxel_grid=replace(_FAST.voxel_grid, normalization='sphere'),
        descriptor=DescriptorConfig(kind='handcrafted'),
    ),
    # Street scale (LiDAR-LiDAR, camera-LiDAR at 1-100 m): `fast` with every length x5 and the
    # same weights (`scaled`), its own confidence model fitted on street-scale real pairs
    # (vrhcf_core/weights/outdoor_confidence.json): 0.25 m voxels, 1.75 m patches, keypoints
    # 0.6 m apart, 0.5 m inlier threshold; at most 2000 keypoints: on the real_lidar scans made
    # pairs of themselves (30) RR and accepted results were those of 3000 in 0.6x the time.
    # Keypoints off the road (`keypoints.ground_band_m` 0.3 m): on the street-scale validation
    # pairs (45) RR 68.9 % against 66.7 % with the road in (0.6 m: 66.7 %, 1.0 m: 51.1 %).
    # SCG temperature 0.02 (fast: 0.1): a street's patches look more alike than a room's, and
    # at 0.1 the dual softmax was nearly flat over them; on the same validation pairs RR 71.1 %
    # at 0.1, 77.8 / 84.4 / 88.9 / 88.9 / 84.4 % at 0.07 / 0.05 / 0.03 / 0.02 / 0.01
    # (MODEL_CARD.md, outdoor section).
    # The structure refinement (point-to-plane ICP on the clouds as given, the moving one capped
    # at 20 k points) as its last pose stage: on the same validation pairs RR 91.1 % against
    # 88.9 %, no wrong result accepted (1 without), RE / TE 0.18 deg / 2.8 cm against 0.32 deg /
    # 4.9 cm; about 0.2 s more per street pair (MODEL_CARD.md, "Structure refinement").
    'outdoor': scaled(_FAST, 5.0, name='outdoor').with_stage(
        keypoints={'num_keypoints': 2000, 'ground_band_m': 0.3},
        patches={'scales': MULTI_SCALE}, matching={'temperature': 0.02},
        pose={'structure_refine': True}),
    # `fast` with a network a third of the cost on a CPU without bf16 / AMX units: 3D channels
    # 1-4-8-16, 2D 16-16, trained by distillation from `fast`'s weights on `fast`'s data
    # (`vrhcf train --preset lite --distill-from vrhcf_core/weights/fast.safetensors`,
    # MODEL_CARD.md); its own weights and confidence model. Keypoints 0.14 m apart (fast:
    # 0.12), about 0.7x as many: on the validation split (107 pairs) RR 49.5 % at 0.12 and at
    # 0.14 (47.7 / 48.6 / 47.7 % at 0.13 / 0.15 / 0.16); on AVX2 (limited) the median
    # registration took 0.16-0.19 s against 0.20 s at 0.12 (docs/performance.md)
    'lite': replace(_FAST, name='lite',
                    keypoints=replace(_FAST.keypoints, spacing_m=0.14),
                    network=replace(_FAST.network, channels_3d=(4, 8, 16), channels_2d=(16, 16))),
}
