"""The register node's parameters: one table of specs, declared with descriptors, validated on set.

Every parameter has a description and, where numeric, a range that rclpy enforces; the ones the
node only reads at start (the preset, device, QoS of the inputs, ...) are read-only. Checks rclpy
cannot express (choices, cross-field constraints such as min < max) live in `validate`, which the
node runs at start and on every set, so a rejected change comes back with a reason.

Per-sensor preprocessing parameters (`source.*`, `target.*`) take their defaults from the
selected preset, so an unset parameter means "what the preset says".
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
import math
from numbers import Real
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from vrhcf_core.config import AcceptanceConfig, ConfigError, RegistrationConfig

MODES = ('continuous', 'on_demand', 'calibrate')
PRESET_CHOICES = ('auto', 'fast', 'lite', 'outdoor', 'paper', 'handcrafted')
DEVICES = ('auto', 'cpu', 'cuda')
SIDES = ('source', 'target')
ACCEPTANCE_FIELDS = ('min_inliers', 'min_inlier_ratio', 'min_confidence')
# what the prior from initial_guess / tf is computed from (vrhcf_ros.lifecycle.ensure_prior)
GUESS_FIELDS = ('initial_guess.xyz', 'initial_guess.rpy', 'initial_guess.from_tf',
                'calibration.parent_frame', 'calibration.child_frame')
_ACCEPTANCE = AcceptanceConfig()  # the node's defaults are the library's
PREPROCESS_FIELDS = ('voxel_size_m', 'min_range_m', 'max_range_m', 'crop_min', 'crop_max',
                     'max_points')


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, default, description and the constraints rclpy can enforce."""

    name: str
    default: Any
    description: str
    read_only: bool = False
    min_value: Real | None = None
    max_value: Real | None = None
    choices: tuple[str, ...] | None = None
    dynamic_typing: bool = False

    def descriptor(self) -> ParameterDescriptor:
        description = self.description
        if self.choices:
            description += f' One of: {", ".join(self.choices)}.'
        descriptor = ParameterDescriptor(description=description, read_only=self.read_only,
                                         dynamic_typing=self.dynamic_typing)
        if self.choices:
            descriptor.additional_constraints = f'one of {list(self.choices)}'
        if self.min_value is not None or self.max_value is not None:
            if isinstance(self.default, bool):
                raise TypeError(f'{self.name}: a bool parameter cannot have a range')
            if isinstance(self.default, int):
                descriptor.integer_range = [IntegerRange(
                    from_value=int(self.min_value if self.min_value is not None else -2**63),
                    to_value=int(self.max_value if self.max_value is not None else 2**63 - 1),
                    step=1)]
            else:
                descriptor.floating_point_range = [FloatingPointRange(
                    from_value=float(self.min_value if self.min_value is not None else -math.inf),
                    to_value=float(self.max_value if self.max_value is not None else math.inf),
                    step=0.0)]
        return descriptor


GENERAL_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec('mode', 'continuous',
              'continuous: register every pair; on_demand: register the latest pair when '
              '~/register is called; calibrate: accumulate a robust average extrinsic.',
              choices=MODES),
    ParamSpec('preset', 'auto',
              "Registration preset; 'auto' takes 'fast' where its network runs in bf16 on this "
              "CPU (measured) or on a GPU, 'lite' (its distilled network, a third of the cost) "
              "where float32 is all the CPU runs fast, 'handcrafted' when no weights are "
              "shipped.", read_only=True, choices=PRESET_CHOICES),
    ParamSpec('device', 'auto', 'Compute device for the descriptor network.', read_only=True,
              choices=DEVICES),
    ParamSpec('weights', '', 'Path to 3DCCN weights; empty = the weights shipped for the preset.',
              read_only=True),
    ParamSpec('torch_threads', 1,
              "CPU threads for torch (descriptor network, matching, filtering); 0 = torch's "
              'default (one per core). 1: on a CPU shared with other processes a multi-threaded '
              "torch waits for its descheduled threads at every operation (benchmarks/"
              'bench_node.py on 2 shared cores: median latency 9.8 s with 2 threads, 2.8 s with '
              '1).', read_only=True, min_value=0, max_value=256),
    ParamSpec('max_keypoints', 1000,
              "Keypoint budget per cloud (the cap of the larger cloud; a depth camera's view "
              "reaches the keypoint spacing first); 0 = the preset's (fast: 3000). 1000 is the "
              'knee of RR against time (benchmarks/bench_register.py keypoints; '
              'vrhcf_core/weights/MODEL_CARD.md, on the AMX development CPU): held-out real pairs '
              'RR 75.9 % at 0.54 s against 77.8 % at 0.68 s with 3000; a LiDAR cloud is '
              'described in about a third of the time.', read_only=True, min_value=0,
              max_value=100_000),
    ParamSpec('warmup', True,
              'Run one small registration at start so the first real pair is not slowed by '
              'lazy library initialisation.', read_only=True),
    ParamSpec('seed', 0, 'Random seed of the pipeline (keypoint sampling, patch subsampling).',
              read_only=True, min_value=0, max_value=2**31 - 1),
    ParamSpec('reliable_input', False,
              'Subscribe to the clouds with reliable QoS; false = sensor-data QoS (best effort), '
              'which also accepts reliable publishers.', read_only=True),
    ParamSpec('input_queue_depth', 5, 'History depth of the cloud subscriptions.',
              read_only=True, min_value=1, max_value=100),
    ParamSpec('sync_slop', 0.05,
              'Maximum stamp difference (s) between a source and a target cloud to pair them.',
              min_value=1e-4, max_value=10.0),
    ParamSpec('pair_queue_size', 10,
              'Clouds buffered per stream while waiting for a partner.', read_only=True,
              min_value=1, max_value=1000),
    ParamSpec('pair_reuse', False,
              'Let a paired cloud pair again with later clouds of the other stream (each new '
              'cloud pairs with its closest partner within sync_slop, used before or not): the '
              "slower sensor's cloud is registered with every cloud of the faster one it is "
              'closest to, and described once (the feature cache). false: each cloud is in at '
              'most one pair.', read_only=True),
    ParamSpec('feature_cache.max_clouds', 3,
              'Described clouds kept per input (keyed by topic, stamp and frame), so a cloud '
              'met again costs only the pair half of a registration.', read_only=True,
              min_value=1, max_value=100),
    ParamSpec('feature_cache.max_mb', 128.0,
              'Memory the described clouds may hold in all (least recently used out first).',
              read_only=True, min_value=1.0, max_value=100_000.0),
    ParamSpec('pipeline', False,
              "true: describe the newest pair's clouds while the previous pair is matched and "
              'published (two worker threads; more throughput with free cores, more peak '
              'memory); false: one worker thread, one pair at a time.', read_only=True),
    ParamSpec('registration_threads', 1,
              'Registrations in flight at once, each whole (both clouds, then the pair) in its '
              'own worker thread; whichever is free takes the newest pair. 1: one at a time, '
              'its two clouds described at once (feature_threads). More throughput for more '
              'latency: benchmarks/bench_node.py on 2 cores with 2: 168 pairs registered in 60 '
              's against 125, latency p95 1.02 s against 0.84. With more than 1, results can be '
              'published out of stamp order (by less than one registration); not with '
              'pipeline.', read_only=True, min_value=1, max_value=8),
    ParamSpec('feature_threads', 2,
              "Threads describing a pair's two clouds: 2 = source and target at once, 1 = one "
              'after the other (less peak memory). When this default was chosen, '
              'benchmarks/bench_node.py on 2 cores with max_keypoints 1000 gave a 30 % lower '
              'latency p95 with 2 than with 1.', read_only=True,
              min_value=1, max_value=2),
    # The acceptance: these configure the library's AcceptanceConfig (Registrar.set_acceptance),
    # the one gate (vrhcf_core.scoring.judge); the node does not judge quality again.
    ParamSpec('min_inliers', _ACCEPTANCE.min_inliers,
              'Acceptance: minimum number of correspondences consistent with the pose.',
              min_value=3, max_value=1_000_000),
    ParamSpec('min_inlier_ratio', _ACCEPTANCE.min_inlier_ratio,
              'Acceptance: minimum share of correspondences consistent with the pose.',
              min_value=0.0, max_value=1.0),
    ParamSpec('min_confidence', _ACCEPTANCE.min_confidence,
              'Acceptance: minimum calibrated probability that the pose is right (signals that '
              'hold on partial overlap; lower it to accept more, raise it to be stricter).',
              min_value=0.0, max_value=1.0),
    ParamSpec('min_input_points', 100,
              'Reject clouds with fewer finite points than this.', min_value=1,
              max_value=100_000_000),
    ParamSpec('max_input_points', 2_000_000,
              'Reject clouds with more points (width x height) than this, before decoding.',
              min_value=1, max_value=1_000_000_000),
    ParamSpec('max_future_stamp_s', 5.0,
              'Reject clouds stamped further than this ahead of the node clock.',
              min_value=0.0, max_value=1e6),
    ParamSpec('publish_tf', True,
              'Broadcast on tf (needs tf2_ros and tf2_msgs): a committed calibration '
              'parent_frame -> child_frame (or tf_child_frame) on /tf_static, once per commit '
              '(and a restored one in calibrate mode); in the other modes each accepted result '
              'on /tf, only to tf_child_frame and only when it is set. An edge whose child '
              'already has another parent in tf is never broadcast.'),
    ParamSpec('tf_child_frame', '',
              "Child frame of what goes on tf; '' = calibration.child_frame (calibrate mode "
              "only). A new frame such as '<child_frame>_vrhcf' shows the estimate next to "
              'the robot description without touching its tree.'),
    ParamSpec('calibration.parent_frame', '',
              "Frame the result is stated in (saved file, URDF joint, ~/pose, tf); '' = the "
              "target cloud's frame. The chain to the target frame is looked up in tf."),
    ParamSpec('calibration.child_frame', '',
              "Frame placed by the result (e.g. the camera's root link); '' = the source "
              "cloud's frame. The chain from the source frame is looked up in tf."),
    ParamSpec('publish_aligned_points', False,
              'Publish the source cloud moved into the target frame on ~/aligned_points.'),
    ParamSpec('max_marker_lines', 200, 'Correspondence lines drawn at most on ~/correspondences.',
              min_value=0, max_value=100_000),
    ParamSpec('register_timeout_s', 120.0,
              'How long a ~/register call waits for its registration.', min_value=0.1,
              max_value=3600.0),
    ParamSpec('diagnostics_period_s', 1.0, 'Period of /diagnostics.', read_only=True,
              min_value=0.05, max_value=60.0),
    ParamSpec('warn_period_s', 5.0,
              'Minimum time between two warnings of the same kind (rate limit).', min_value=0.0,
              max_value=3600.0),
    ParamSpec('calibration_file', '',
              "The rig's calibration file: a commit writes it (YAML) and the robot description "
              'snippets beside it, the node restores it at start. A relative path lies below '
              "$ROS_HOME (default ~/.ros), not the working directory; '' = one file per rig: "
              '$ROS_HOME/vrhcf/[<namespace>/]<parent_frame>__<child_frame>.yaml when '
              'calibration.parent_frame and child_frame are set, else '
              '$ROS_HOME/vrhcf/[<namespace>/]<node name>.yaml.'),
    ParamSpec('calibration.restore', True,
              "At start, load the rig's calibration file when it exists: it is the committed "
              'calibration and the prior, republished (~/transform, ~/pose; /tf_static in '
              'calibrate mode).', read_only=True),
    ParamSpec('calibration.auto_commit', False,
              'Commit the first converged calibration of a run by itself (as '
              '~/commit_calibration does: /tf_static once, the files written); false: calibrate '
              'mode only proposes until ~/commit_calibration is called.'),
    ParamSpec('initial_guess.xyz', [],
              'Initial guess of the extrinsic, translation [x, y, z] (m) from '
              'calibration.parent_frame to calibration.child_frame, like a URDF joint origin; '
              '[] = none (with .rpy [] too).', dynamic_typing=True),
    ParamSpec('initial_guess.rpy', [],
              'Initial guess, fixed-axis roll, pitch, yaw (rad) like a URDF joint origin.',
              dynamic_typing=True),
    ParamSpec('initial_guess.from_tf', False,
              'Take the initial guess from tf (the nominal pose in the robot description) when '
              "tf connects the two clouds' frames."),
    ParamSpec('prior.max_deviation_deg', 10.0,
              'Reject results rotated further than this from the prior (the running '
              'calibration once converged, the restored file, the initial guess); 0 = off.',
              min_value=0.0, max_value=180.0),
    ParamSpec('prior.max_deviation_m', 0.25,
              'Reject results translated further than this from the prior; 0 = off.',
              min_value=0.0, max_value=1000.0),
    ParamSpec('prior.refine_icp', True,
              'When the global registration fails, try ICP from the prior (judged by the same '
              'acceptance).'),
    ParamSpec('drift.warn_mahalanobis', 4.1,
              'Continuous mode with a committed (or restored) calibration: warn when a result '
              'lies further than this Mahalanobis distance from it (chi with 6 degrees of '
              'freedom: 4.1 is exceeded by 1 % of results while nothing moved); 0 = no drift '
              'check.', min_value=0.0, max_value=1e6),
    ParamSpec('drift.error_mahalanobis', 5.3,
              'Drift is an error (the sensors moved) after drift.error_count results in a row '
              'further than this (5.3: 1e-4 of results while nothing moved).', min_value=0.0,
              max_value=1e6),
    ParamSpec('drift.error_count', 3,
              'Results in a row beyond drift.error_mahalanobis before drift is an error.',
              min_value=1, max_value=10_000),
    ParamSpec('drift.rotation_tolerance_deg', 0.5,
              'Mounting tolerance added to the covariances of the drift check (rotation).',
              min_value=0.0, max_value=180.0),
    ParamSpec('drift.translation_tolerance_m', 0.01,
              'Mounting tolerance added to the covariances of the drift check (translation).',
              min_value=0.0, max_value=100.0),
    ParamSpec('max_time_without_accept_s', 30.0,
              'Diagnostics warn when no transform was accepted for this long while pairs '
              'arrive (continuous and calibrate modes); 0 = off.', min_value=0.0,
              max_value=1e6),
    ParamSpec('input_timeout_s', 1.0,
              'Diagnostics warn when an input stream sends nothing for this long.',
              min_value=0.01, max_value=3600.0),
    ParamSpec('input_error_timeout_s', 5.0,
              'Diagnostics report an error when an input stream sends nothing for this long.',
              min_value=0.01, max_value=3600.0),
    ParamSpec('input_max_delay_s', 5.0,
              'Diagnostics warn when header stamps lag the node clock by more than this.',
              min_value=0.0, max_value=1e6),
    ParamSpec('source.min_rate_hz', 0.0,
              'Diagnostics warn when the source stream is slower than this; 0 = not checked.',
              min_value=0.0, max_value=10000.0),
    ParamSpec('target.min_rate_hz', 0.0,
              'Diagnostics warn when the target stream is slower than this; 0 = not checked.',
              min_value=0.0, max_value=10000.0),
    ParamSpec('calibrate_sweeps', 1,
              'Calibrate mode: pairs of the static scene accumulated per sensor (voxel means, '
              'vrhcf_ros.sweeps) before each registration; each accumulated registration is one '
              'sample of the average. 1 = every pair on its own.', min_value=1, max_value=1000),
    ParamSpec('calibrate_sweep_voxel_m', 0.05,
              'Calibrate mode: the accumulation grid of calibrate_sweeps (m): returns within one '
              'voxel are averaged.', min_value=1e-4, max_value=10.0),
    ParamSpec('structure_refine', False,
              'Refine each pose by point-to-plane ICP on the scene surfaces at full resolution '
              '(pose.structure_refine, vrhcf_core/structure.py): two LiDARs of one rig. The '
              'outdoor preset has it on; true adds it to any other preset.',
              read_only=True),
    ParamSpec('calibration.min_samples', 10,
              'Accepted estimates needed before the calibration can converge.', min_value=1,
              max_value=100_000),
    ParamSpec('calibration.max_samples', 500,
              'Most recent accepted estimates kept for the average.', min_value=1,
              max_value=100_000),
    ParamSpec('calibration.outlier_mad_scale', 3.0,
              'Reject estimates further than median + k * sigma_MAD from the robust centre.',
              min_value=0.5, max_value=100.0),
    ParamSpec('calibration.rotation_floor_deg', 1.0,
              'Estimates within this angle of the centre are never outliers.', min_value=0.0,
              max_value=180.0),
    ParamSpec('calibration.translation_floor_m', 0.02,
              'Estimates within this distance of the centre are never outliers.', min_value=0.0,
              max_value=100.0),
    ParamSpec('calibration.rotation_tolerance_deg', 0.5,
              'Converged when the rotation standard error and last change are below this.',
              min_value=0.0, max_value=180.0),
    ParamSpec('calibration.translation_tolerance_m', 0.01,
              'Converged when the translation standard error and last change are below this.',
              min_value=0.0, max_value=100.0),
)


def preprocess_specs(side: str, base: Any) -> list[ParamSpec]:
    """Specs for `<side>.*` with defaults from the preset's PreprocessConfig ``base``."""
    sensor = 'source (e.g. the depth camera)' if side == 'source' else 'target (e.g. the LiDAR)'
    return [
        ParamSpec(f'{side}.voxel_size_m', float(base.voxel_size_m),
                  f'Voxel downsampling of the {sensor} cloud (m); 0 = off.', read_only=True,
                  min_value=0.0, max_value=100.0),
        ParamSpec(f'{side}.min_range_m', float(base.min_range_m),
                  f'Drop {sensor} points closer than this to the sensor origin (m).',
                  read_only=True, min_value=0.0, max_value=1e6),
        ParamSpec(f'{side}.max_range_m', float(base.max_range_m),
                  f'Drop {sensor} points further than this from the sensor origin (m); '
                  '.inf = no limit.', read_only=True, min_value=0.0, max_value=math.inf),
        ParamSpec(f'{side}.crop_min', list(base.crop_min or []),
                  f'Crop box lower corner [x, y, z] in the {sensor} frame; [] = no crop.',
                  read_only=True, dynamic_typing=True),
        ParamSpec(f'{side}.crop_max', list(base.crop_max or []),
                  f'Crop box upper corner [x, y, z] in the {sensor} frame; [] = no crop.',
                  read_only=True, dynamic_typing=True),
        ParamSpec(f'{side}.max_points', int(base.max_points),
                  f'Cap on {sensor} points after downsampling (random choice); 0 = no cap.',
                  read_only=True, min_value=0, max_value=100_000_000),
    ]


def declare(node: Any, specs: Iterable[ParamSpec]) -> dict[str, Any]:
    """Declare ``specs`` on ``node``; return the effective values (overrides applied)."""
    values = {}
    for spec in specs:
        if node.has_parameter(spec.name):  # a managed node configured again after cleanup
            values[spec.name] = node.get_parameter(spec.name).value
            continue
        parameter = node.declare_parameter(spec.name, spec.default, spec.descriptor())
        values[spec.name] = parameter.value
    return values


def initial_guess(values: Mapping[str, Any]) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    """(xyz, rpy) of the initial_guess parameters, a missing half as zeros; None when unset."""
    xyz, _ = _crop(values['initial_guess.xyz'], 'initial_guess.xyz')
    rpy, _ = _crop(values['initial_guess.rpy'], 'initial_guess.rpy')
    if xyz is None and rpy is None:
        return None
    return xyz or (0.0, 0.0, 0.0), rpy or (0.0, 0.0, 0.0)


def _crop(value: Any, name: str) -> tuple[tuple[float, float, float] | None, str | None]:
    if value is None or (hasattr(value, '__len__') and len(value) == 0):
        return None, None
    if isinstance(value, (str, bytes)) or not hasattr(value, '__len__') or len(value) != 3:
        return None, f'{name} must be [] or three numbers [x, y, z], got {value!r}'
    if not all(isinstance(v, Real) and not isinstance(v, bool) and math.isfinite(v)
               for v in value):
        return None, f'{name} must hold three finite numbers, got {list(value)!r}'
    return tuple(float(v) for v in value), None


def validate(values: Mapping[str, Any]) -> str | None:
    """Reason why ``values`` (all parameters, changes applied) are inconsistent, or None."""
    for spec in GENERAL_SPECS:
        if spec.choices and spec.name in values and values[spec.name] not in spec.choices:
            return f'{spec.name} must be one of {list(spec.choices)}, got {values[spec.name]!r}'
    for side in SIDES:
        low, high = values.get(f'{side}.min_range_m'), values.get(f'{side}.max_range_m')
        if low is not None and high is not None and not high > low:
            return f'{side}.max_range_m ({high}) must be > {side}.min_range_m ({low})'
        crop_min, reason = _crop(values.get(f'{side}.crop_min'), f'{side}.crop_min')
        if reason:
            return reason
        crop_max, reason = _crop(values.get(f'{side}.crop_max'), f'{side}.crop_max')
        if reason:
            return reason
        if crop_min is not None and crop_max is not None and not all(
                a < b for a, b in zip(crop_min, crop_max)):
            return (f'{side}.crop_max {list(crop_max)} must be > {side}.crop_min '
                    f'{list(crop_min)} on every axis')
    for name in ('initial_guess.xyz', 'initial_guess.rpy'):
        _, reason = _crop(values.get(name), name)
        if reason:
            return reason
    if values.get('input_timeout_s', 0) > values.get('input_error_timeout_s', math.inf):
        return (f'input_timeout_s ({values["input_timeout_s"]}) must be <= '
                f'input_error_timeout_s ({values["input_error_timeout_s"]})')
    child = values.get('calibration.child_frame', '')
    if values.get('tf_child_frame') and values.get('tf_child_frame') == child:
        return (f'tf_child_frame must differ from calibration.child_frame ({child!r}); leave '
                'it empty to broadcast calibration.child_frame itself')
    if 'min_inliers' in values:
        try:
            acceptance_config(values, AcceptanceConfig())
        except ConfigError as error:
            return str(error)
    if values.get('min_input_points', 0) > values.get('max_input_points', math.inf):
        return (f'min_input_points ({values["min_input_points"]}) must be <= max_input_points '
                f'({values["max_input_points"]})')
    if values.get('pipeline') and values.get('registration_threads', 1) > 1:
        return (f'pipeline and registration_threads > 1 ({values["registration_threads"]}) '
                'cannot be combined: set one of them')
    if values.get('drift.warn_mahalanobis', 0) > values.get('drift.error_mahalanobis', math.inf):
        return (f'drift.warn_mahalanobis ({values["drift.warn_mahalanobis"]}) must be <= '
                f'drift.error_mahalanobis ({values["drift.error_mahalanobis"]})')
    if values.get('calibration.min_samples', 0) > values.get('calibration.max_samples', math.inf):
        return (f'calibration.min_samples ({values["calibration.min_samples"]}) must be <= '
                f'calibration.max_samples ({values["calibration.max_samples"]})')
    return None


CALIBRATOR_FIELDS = ('min_samples', 'max_samples', 'outlier_mad_scale', 'rotation_floor_deg',
                     'translation_floor_m', 'rotation_tolerance_deg', 'translation_tolerance_m')


def calibrator_kwargs(values: Mapping[str, Any]) -> dict[str, Any]:
    """Keyword arguments of ExtrinsicCalibrator from the ``calibration.*`` parameters."""
    return {name: values[f'calibration.{name}'] for name in CALIBRATOR_FIELDS}


def base_config(preset: str, device: str = 'auto') -> tuple[str, Any]:
    """(resolved preset name, its RegistrationConfig); 'auto' picks the shipped default."""
    from vrhcf_core.registrar import default_preset  # imports torch: only when the node starts

    name = default_preset(device) if preset == 'auto' else preset
    return name, RegistrationConfig.preset(name)


def preprocess_config(values: Mapping[str, Any], side: str, base: Any) -> Any:
    """``base`` (a PreprocessConfig) with the ``<side>.*`` parameter values applied."""
    crop_min, _ = _crop(values[f'{side}.crop_min'], f'{side}.crop_min')
    crop_max, _ = _crop(values[f'{side}.crop_max'], f'{side}.crop_max')
    return replace(base, voxel_size_m=float(values[f'{side}.voxel_size_m']),
                   min_range_m=float(values[f'{side}.min_range_m']),
                   max_range_m=float(values[f'{side}.max_range_m']),
                   crop_min=crop_min, crop_max=crop_max,
                   max_points=int(values[f'{side}.max_points']))


def acceptance_config(values: Mapping[str, Any], base: AcceptanceConfig) -> AcceptanceConfig:
    """``base`` with the node's acceptance parameters applied (raises ConfigError)."""
    return replace(base, **{name: values[name] for name in ACCEPTANCE_FIELDS})


NODE_DESCRIPTOR_BATCH = 128  # patches per network call in the node (the preset: 256)


def registration_config(values: Mapping[str, Any], base: Any) -> Any:
    """The RegistrationConfig ``base`` with seed, keypoint budget, acceptance and per-sensor
    preprocessing from ``values``."""
    keypoints = base.keypoints
    if int(values.get('max_keypoints', 0)) > 0:
        keypoints = replace(keypoints, num_keypoints=int(values['max_keypoints']))
    # The node describes two clouds at once: half the network batch halves the activations
    # each holds (peak RSS of 10 registrations 403 -> 380 MB in one process, same speed).
    descriptor = replace(base.descriptor,
                         batch_size=min(base.descriptor.batch_size, NODE_DESCRIPTOR_BATCH))
    pose = replace(base.pose, structure_refine=(base.pose.structure_refine
                                                or bool(values.get('structure_refine', False))))
    return replace(base, seed=int(values['seed']), keypoints=keypoints, descriptor=descriptor,
                   pose=pose, acceptance=acceptance_config(values, base.acceptance),
                   source_preprocess=preprocess_config(values, 'source', base.source_preprocess),
                   target_preprocess=preprocess_config(values, 'target', base.target_preprocess))


def declare_all(node: Any) -> tuple[dict[str, Any], str, RegistrationConfig]:
    """Declare every parameter on ``node``: (values, resolved preset, RegistrationConfig).

    The per-sensor specs take their defaults from the preset, so they are declared once the
    preset is known. Raises ValueError naming the inconsistent parameter.
    """
    values = declare(node, GENERAL_SPECS)
    reason = validate(values)
    if reason:
        raise ValueError(reason)
    preset, base = base_config(values['preset'], values['device'])
    values.update(declare(node, preprocess_specs('source', base.source_preprocess)
                          + preprocess_specs('target', base.target_preprocess)))
    reason = validate(values)
    if reason:
        raise ValueError(reason)
    return values, preset, registration_config(values, base)


def describe(values: Mapping[str, Any], config: Any) -> list[str]:
    """Log lines of the effective parameters and per-sensor preprocessing at start."""
    lines = ['parameters: ' + ', '.join(f'{spec.name}={values[spec.name]!r}'
                                        for spec in GENERAL_SPECS)]
    for side in SIDES:
        pre = getattr(config, f'{side}_preprocess')
        lines.append(f'{side} preprocessing: voxel_size_m={pre.voxel_size_m}, '
                     f'range_m=[{pre.min_range_m}, {pre.max_range_m}], crop=[{pre.crop_min}, '
                     f'{pre.crop_max}], max_points={pre.max_points}')
    return lines
