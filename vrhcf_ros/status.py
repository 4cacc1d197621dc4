"""The register node's /diagnostics, built from plain snapshots (no rclpy; unit-tested alone).

diagnostic_updater's conventions: one DiagnosticStatus per task, named ``<node>: <task>``, all
with the same hardware_id (the sensor pair), published together at the update period; OK /
WARN / ERROR with a one-line message, key values for the details. The tasks:

- ``registration``: pairs, gate outcomes, latency, calibration progress, "no transform accepted
  for N s";
- one ``<topic> topic status`` per input stream, like diagnostic_updater's TopicDiagnostic:
  a frequency check (rate over a sliding window against ``min_rate_hz``) and a timestamp check
  (header stamp delay behind the node clock against ``max_delay_s``), plus staleness: WARN when
  nothing arrived for ``timeout_s``, ERROR after ``error_timeout_s`` or when nothing ever came;
- ``drift``: the last result against the committed calibration (vrhcf_ros.drift).

Ages are in the node clock (ROS time), so sim time under bag replay.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field, replace
import math
from typing import Any

from msg_adapters import ERROR, OK, WARN
from vrhcf_core.calibration import CalibrationEstimate
from vrhcf_ros.inputs import StreamSnapshot


@dataclass(frozen=True)
class StatusFields:
    """The fields of one diagnostic_msgs/DiagnosticStatus."""

    name: str
    level: int
    message: str
    values: dict[str, Any]
    hardware_id: str


@dataclass(frozen=True)
class StreamLimits:
    """When an input stream is late or stopped (seconds; min_rate_hz 0 = rate not checked)."""

    timeout_s: float = 1.0
    error_timeout_s: float = 5.0
    min_rate_hz: float = 0.0
    max_delay_s: float = 5.0


@dataclass
class RegistrationStats:
    """What the registration task reports. The node keeps one, updates it under its statistics
    lock and hands `registration_status` a copy (`snapshot`)."""

    mode: str = ''
    preset: str = ''
    device: str = ''
    source_topic: str = ''
    target_topic: str = ''
    sync_slop_s: float = math.nan
    source_received: int = 0
    target_received: int = 0
    source_rate_hz: float = 0.0
    target_rate_hz: float = 0.0
    source_lost_in_transport: int = 0
    target_lost_in_transport: int = 0
    pairs: int = 0
    registered: int = 0
    accepted: int = 0
    dropped_stale: int = 0
    unpaired_dropped: int = 0
    time_jumps: int = 0
    errors: int = 0
    busy: bool = False
    rejected: Counter = field(default_factory=Counter)  # '<side>.<reason>' -> count
    quality_rejects: Counter = field(default_factory=Counter)  # reason -> count
    incompatible_qos: Counter = field(default_factory=Counter)  # side -> count
    consecutive_rejects: int = 0
    last_reject_text: str = ''
    last_error: str = ''
    last_latency_s: float = math.nan
    last_registration_s: float = math.nan
    last_fitness: float = math.nan
    last_confidence: float = math.nan
    last_inliers: int = 0
    last_correspondences: int = 0
    last_inlier_ratio: float = math.nan
    last_accepted_s: float = math.nan  # ROS time; nan before the first accepted transform
    since_accepted_s: float = math.nan
    uptime_s: float = 0.0
    max_time_without_accept_s: float = 0.0  # 0 = no "no transform accepted for N s" warning
    prior: str = 'none'  # where the prior comes from
    calibration: CalibrationEstimate | None = None
    # the per-message feature cache (vrhcf_ros.features); hits + misses = clouds pairs needed
    feature_cache_hits: int = 0
    feature_cache_misses: int = 0
    feature_cache_entries: int = 0
    feature_cache_mb: float = 0.0
    last_describe_s: float = math.nan  # the last cloud described
    last_pair_s: float = math.nan  # the pair half of the last registration
    # from the arrival of the pair's later cloud to the start of its registration (the worker
    # was busy with an earlier pair meanwhile)
    last_wait_s: float = math.nan
    # why the preset does not suit the clouds ('' when it does; vrhcf_core.preprocess.
    # street_scale_note), found on the first pair of each pair of frames
    scale_note: str = ''

    def record(self, outcome: Any, *, describe_s: float = 0.0, wait_s: float = math.nan) -> None:
        """Count one registration (an estimator Outcome); ``describe_s``: the time its clouds'
        features took before it (0 when they came from the cache or were not split off);
        ``wait_s``: how long the pair waited for the worker."""
        result = outcome.result
        self.registered += 1
        self.last_wait_s = wait_s
        self.last_registration_s = describe_s + outcome.duration_s
        self.last_pair_s = outcome.duration_s
        self.last_fitness = float(result.fitness)
        self.last_confidence = float(getattr(result, 'confidence', math.nan))
        self.last_inliers = int(result.num_inliers)
        self.last_correspondences = int(result.num_correspondences)
        self.last_inlier_ratio = (self.last_inliers / self.last_correspondences
                                  if self.last_correspondences else 0.0)
        if not outcome.accepted:
            self.quality_rejects[outcome.reason] += 1
            self.consecutive_rejects += 1
            self.last_reject_text = outcome.text

    def record_published(self, latency_s: float, now_s: float) -> None:
        """The accepted result went out at ``now_s`` (the node clock, ROS time in seconds)."""
        self.accepted += 1
        self.consecutive_rejects = 0
        self.last_latency_s = latency_s
        self.last_accepted_s = now_s

    def snapshot(self, now_s: float, **fields: Any) -> RegistrationStats:
        """A copy with its own counters, ``since_accepted_s`` at ``now_s`` (ROS time; never
        negative, e.g. after a bag loop set the clock back) and ``fields`` set."""
        return replace(self, rejected=Counter(self.rejected),
                       quality_rejects=Counter(self.quality_rejects),
                       incompatible_qos=Counter(self.incompatible_qos),
                       since_accepted_s=max(now_s - self.last_accepted_s, 0.0), **fields)


def registration_status(name: str, snapshot: RegistrationStats, *,
                        hardware_id: str) -> StatusFields:
    """Level, message and key values of the registration task."""
    s = snapshot
    values: dict[str, Any] = {
        'mode': s.mode, 'preset': s.preset, 'device': s.device,
        'source_rate_hz': s.source_rate_hz, 'target_rate_hz': s.target_rate_hz,
        'source_received': s.source_received, 'target_received': s.target_received,
        'source_lost_in_transport': s.source_lost_in_transport,
        'target_lost_in_transport': s.target_lost_in_transport,
        'pairs': s.pairs, 'pairs_registered': s.registered, 'pairs_accepted': s.accepted,
        'pairs_dropped_stale': s.dropped_stale, 'unpaired_dropped': s.unpaired_dropped,
        'time_jumps': s.time_jumps, 'registration_errors': s.errors,
        'rejected_total': sum(s.rejected.values()),
        'quality_rejected_total': sum(s.quality_rejects.values()),
        'last_latency_s': s.last_latency_s, 'last_registration_s': s.last_registration_s,
        'last_fitness': s.last_fitness, 'last_confidence': s.last_confidence,
        'last_inliers': s.last_inliers,
        'last_correspondences': s.last_correspondences,
        'last_inlier_ratio': s.last_inlier_ratio, 'busy': s.busy,
        'feature_cache_hits': s.feature_cache_hits,
        'feature_cache_misses': s.feature_cache_misses,
        'feature_cache_entries': s.feature_cache_entries,
        'feature_cache_mb': s.feature_cache_mb, 'last_describe_s': s.last_describe_s,
        'last_pair_s': s.last_pair_s, 'last_wait_s': s.last_wait_s,
    }
    for prefix, counts in (('rejected', s.rejected), ('quality_rejected', s.quality_rejects),
                           ('incompatible_qos', s.incompatible_qos)):
        for key in sorted(counts):
            values[f'{prefix}.{key}'] = counts[key]
    values['last_error'] = s.last_error
    values['prior'] = s.prior
    values['scale_note'] = s.scale_note
    estimate = s.calibration
    if s.mode == 'calibrate' or estimate is not None:
        values.update(calibration_values(estimate))

    level, parts = OK, []
    if s.incompatible_qos:
        level = ERROR
        topics = {'source': s.source_topic, 'target': s.target_topic}
        parts.append('incompatible QoS on ' + ', '.join(
            topics.get(side, side) for side in sorted(s.incompatible_qos)))
    if s.last_error and s.consecutive_rejects == 0 and s.accepted == 0:
        level = ERROR
        parts.append(f'registration failing: {s.last_error}')
    if s.source_received + s.target_received == 0:
        level = max(level, WARN)
        parts.append(f'waiting for clouds on {s.source_topic} and {s.target_topic}')
    elif s.pairs == 0:
        level = max(level, WARN)
        parts.append(f'no pair within sync_slop {s.sync_slop_s} s yet')
    if s.consecutive_rejects:
        # Many rejects in a row with nothing ever published means the setup is wrong.
        level = max(level, ERROR if not s.accepted and s.consecutive_rejects >= 10 else WARN)
        keep = 'keeping the last good transform' if s.accepted else 'no transform published'
        parts.append(f'last {s.consecutive_rejects} result(s) rejected ({s.last_reject_text}); '
                     f'{keep}')
    elif s.accepted:
        parts.append(f'last transform accepted {s.since_accepted_s:.1f} s ago (confidence '
                     f'{s.last_confidence:.2f}, fitness {s.last_fitness:.3f}, {s.last_inliers} '
                     'inliers, '
                     f'{s.last_registration_s:.2f} s)')
    elif s.mode == 'on_demand' and s.pairs:
        parts.append('on_demand: call ~/register to register the latest pair')
    if s.scale_note:
        level = max(level, WARN)
        parts.append(f'{s.scale_note} (parameter preset: outdoor)')
    silent_s = s.since_accepted_s if s.accepted else s.uptime_s
    if (s.mode != 'on_demand' and s.pairs and s.max_time_without_accept_s > 0.0
            and silent_s > s.max_time_without_accept_s):
        level = max(level, WARN)
        parts.append(f'no transform accepted for {silent_s:.0f} s')
    if estimate is not None:
        parts.append('calibration converged' if estimate.converged
                     else f'calibrating ({estimate.num_inliers} samples)')
    return StatusFields(name, level, '; '.join(parts) or 'ok', values, hardware_id)


def calibration_values(estimate: CalibrationEstimate | None) -> dict[str, Any]:
    """The calibration_* key values (only the sample count before the first sample)."""
    if estimate is None:
        return {'calibration_samples': 0}
    return {
        'calibration_samples': estimate.num_samples,
        'calibration_inliers': estimate.num_inliers,
        'calibration_rotation_spread_deg': estimate.rotation_spread_deg,
        'calibration_translation_spread_m': estimate.translation_spread_m,
        'calibration_rotation_stderr_deg': estimate.rotation_stderr_deg,
        'calibration_translation_stderr_m': estimate.translation_stderr_m,
        'calibration_last_change_rotation_deg': estimate.change_rotation_deg,
        'calibration_last_change_translation_m': estimate.change_translation_m,
        'calibration_converged': estimate.converged,
    }


def stream_status(name: str, snapshot: StreamSnapshot, limits: StreamLimits, *,
                  uptime_s: float, hardware_id: str) -> StatusFields:
    """diagnostic_updater-style frequency + timestamp + staleness check of one input stream."""
    s = snapshot
    values: dict[str, Any] = {
        'Events in window': s.events_in_window,
        'Events since startup': s.received,
        'Duration of window (s)': s.window_s,
        'Actual frequency (Hz)': s.rate_hz,
        'Minimum acceptable frequency (Hz)': limits.min_rate_hz,
        'Seconds since last message': math.nan if s.age_s is None else s.age_s,
        'Latest timestamp delay': math.nan if s.last_delay_s is None else s.last_delay_s,
        'Largest timestamp delay in window': (math.nan if s.max_delay_s is None
                                              else s.max_delay_s),
        'Latest acceptable timestamp delay': limits.max_delay_s,
        'Lost in transport': s.lost_in_transport,
    }
    level, parts = OK, []
    if s.age_s is None:
        # Nothing yet: a warning while the node starts, an error once it should have come.
        level = ERROR if uptime_s > limits.error_timeout_s else WARN
        parts.append('No events recorded.')
    elif s.age_s > limits.error_timeout_s:
        level = ERROR
        parts.append(f'No data for {s.age_s:.1f} s (stream stopped).')
    elif s.age_s > limits.timeout_s:
        level = WARN
        parts.append(f'No data for {s.age_s:.1f} s.')
    if s.age_s is not None and limits.min_rate_hz > 0.0 and s.rate_hz < limits.min_rate_hz:
        level = max(level, WARN)
        parts.append('Frequency too low.')
    if s.last_delay_s is not None and s.last_delay_s > limits.max_delay_s:
        level = max(level, WARN)
        parts.append(f'Timestamps too late ({s.last_delay_s:.2f} s behind the clock).')
    if not parts:
        parts.append('Desired frequency met' if limits.min_rate_hz > 0.0 else 'Receiving data')
    return StatusFields(name, level, ' '.join(parts), values, hardware_id)


@dataclass(frozen=True)
class TfSnapshot:
    """The tf output as diagnostics sees it."""

    enabled: bool  # publish_tf
    unavailable: str  # '' or why nothing can go on tf here
    edges: list[str]  # 'parent -> child' of this node's broadcast edges
    sent: int
    error: str  # the last refusal ('' after a successful broadcast)
    conflicts: list[str]  # our edges whose child tf now gives another parent


def tf_status(name: str, snapshot: TfSnapshot, *, hardware_id: str) -> StatusFields:
    s = snapshot
    values: dict[str, Any] = {'publish_tf': s.enabled, 'edges': ', '.join(s.edges),
                              'transforms_sent': s.sent, 'last_error': s.error}
    if not s.enabled:
        return StatusFields(name, OK, 'off (publish_tf is false)', values, hardware_id)
    if s.unavailable:
        return StatusFields(name, WARN, f'unavailable: {s.unavailable}', values, hardware_id)
    if s.conflicts:
        return StatusFields(name, ERROR, 'second parent: ' + '; '.join(s.conflicts), values,
                            hardware_id)
    if s.error:
        return StatusFields(name, ERROR, f'refused: {s.error}', values, hardware_id)
    if s.edges:
        return StatusFields(name, OK, f'broadcasting {", ".join(s.edges)}', values, hardware_id)
    return StatusFields(name, OK, 'nothing to broadcast yet', values, hardware_id)


def drift_status(name: str, report: Any, *, mode: str, committed: str,
                 hardware_id: str) -> StatusFields:
    """The drift task: the last result against the committed calibration (vrhcf_ros.drift).

    ``committed``: '' when nothing is committed, else where it came from."""
    if report is None:
        if not committed:
            text = 'no committed calibration to test against'
        elif mode != 'continuous':
            text = f'checked in continuous mode only (mode {mode})'
        else:
            text = f'no result tested against the committed calibration ({committed}) yet'
        return StatusFields(name, OK, text, {'committed': committed or 'none'}, hardware_id)
    return StatusFields(name, report.level, report.message, report.values(), hardware_id)
