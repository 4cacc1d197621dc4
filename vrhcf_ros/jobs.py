"""What the register node's pipeline does with one job: describe, register, judge, publish.

A `Job` is one pair (or the warm-up). `PairJobs.prepare` is the pipeline's first stage (the clouds'
points decoded, their features through the cache, vrhcf_ros.features); `PairJobs.process` the
second (the pair half of the registration, the estimator's decision, the outputs). Every pair
handed to the pipeline ends in exactly one counter: registered, dropped as stale (`dropped`), an
error (`failed`), ``rejected.<side>.too_few_points`` (a cloud decoded with too few finite points)
or ``rejected.pair.registration_input``.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
import threading
import time
import traceback
from typing import Any

from msg_adapters import ERROR, NS_PER_S, OK
from vrhcf_core.preprocess import InputError, street_scale_note
from vrhcf_ros.inputs import InputRejected
from vrhcf_ros.memory import trim_heap
from vrhcf_ros.pairing import Pair
from vrhcf_ros.status import RegistrationStats
from vrhcf_ros.worker import Reply


@dataclass
class Job:
    pair: Pair | None  # None: warm the registrar up
    reply: Reply | None = None
    features: tuple[Any, Any] | None = None  # (source, target) once described
    describe_s: float = 0.0  # spent describing them for this job
    wait_s: float = float('nan')  # from the later cloud's arrival to the job's start


@dataclass
class PairJobs:
    """The node's collaborators one job needs (the node builds one of these)."""

    registrar: Any
    estimator: Any  # vrhcf_ros.estimator.Estimator
    describer: Callable[[Pair], tuple[Any, Any]] | None  # vrhcf_ros.features.PairDescriber
    lifecycle: Any  # vrhcf_ros.lifecycle.CalibrationLifecycle
    publication: Any  # vrhcf_ros.publication.Publication
    outputs: Any  # vrhcf_ros.outputs.Outputs
    throttle: Any  # vrhcf_ros.throttle.Throttle
    logger: Any
    stats: RegistrationStats
    stats_lock: threading.Lock
    values: Callable[[], Mapping[str, Any]]  # the parameters in force
    now_ns: Callable[[], int]  # the node clock
    reject: Callable[[str, str, str], None] = lambda side, reason, detail: None
    """Counts an input cloud found unusable when decoded: (side, reason key, detail)."""
    # one accepted result's outputs go out together when several registrations are in flight
    publish_lock: threading.Lock = field(default_factory=threading.Lock)
    # (source frame, target frame) whose clouds' scale was checked against the preset
    scale_checked: set = field(default_factory=set)

    def dropped(self, job: Job) -> None:
        """A newer job replaced ``job`` in a pipeline slot."""
        if job.pair is None:  # a superseded warm-up is no dropped pair
            return
        with self.stats_lock:
            self.stats.dropped_stale += 1
        if job.reply is not None:
            job.reply.set(False, 'superseded by a newer registration request')

    def failed(self, error: Exception) -> None:
        with self.stats_lock:
            self.stats.errors += 1
            self.stats.last_error = f'{type(error).__name__}: {error}'
        self.throttle.warn('registration_error', 'registration failed: '
                           + ''.join(traceback.format_exception(error)).rstrip(), error=True)

    def prepare(self, job: Job) -> Job | None:
        """First stage: describe the pair's clouds (cached per message); None when done."""
        if job.pair is None or self.outputs.closed:
            return job
        started = time.monotonic()
        arrived = [getattr(cloud, 'received_s', None) for cloud in (job.pair.source,
                                                                     job.pair.target)]
        if all(isinstance(value, float) for value in arrived):
            job.wait_s = started - max(arrived)
        rejected = self._undecodable(job)
        if rejected is not None:
            if job.reply is not None:
                job.reply.set(False, rejected)
            return None
        try:
            job.features = self.describer(job.pair)
        except InputError as error:
            message = self._input_rejected(error)
            if job.reply is not None:
                job.reply.set(False, message)
            return None
        except Exception as error:
            if job.reply is not None:
                job.reply.set(False, f'registration failed: {type(error).__name__}: {error}')
            raise
        job.describe_s = time.monotonic() - started
        return job

    def run(self, job: Job) -> None:
        """Both stages in the calling thread (the pipeline with one stage)."""
        prepared = self.prepare(job)
        if prepared is not None:
            self.process(prepared)

    def process(self, job: Job) -> None:
        """Second (or only) stage: warm up, or register the pair and publish."""
        if job.pair is None:
            started = time.monotonic()
            self.registrar.warmup()
            trim_heap()
            self.logger.info(f'registrar warmed up in {time.monotonic() - started:.2f} s')
            return
        try:
            success, message = self._register(job)
            if job.reply is not None:
                job.reply.set(success, message)
        except Exception as error:
            if job.reply is not None:
                job.reply.set(False, f'registration failed: {type(error).__name__}: {error}')
            raise
        finally:
            if job.reply is not None:
                job.reply.set(False, 'registration did not finish')
            trim_heap()  # the RSS back to the working set (vrhcf_ros.memory)

    def _undecodable(self, job: Job) -> str | None:
        """Decode the pair's clouds (vrhcf_ros.inputs.Cloud); why not, when one or both are
        unusable (each counted), else None."""
        reasons = []
        for side, cloud in (('source', job.pair.source), ('target', job.pair.target)):
            try:
                _ = cloud.xyz
            except InputRejected as rejected:
                self.reject(side, rejected.reason, rejected.detail)
                reasons.append(f'{side} cloud rejected ({rejected.reason}): {rejected.detail}')
        return '; '.join(reasons) or None

    def _input_rejected(self, error: InputError) -> str:
        with self.stats_lock:
            self.stats.rejected['pair.registration_input'] += 1
        self.throttle.warn('registration_input', f'pair rejected by the registrar: {error}')
        return f'input rejected by the registrar: {error}'

    def _check_scale(self, source, target) -> None:
        """Once per pair of frames: warn (log and diagnostics) when the preset's patches are
        room-sized and both clouds street-scale; the registration goes on as configured."""
        key = (source.frame_id, target.frame_id)
        config = getattr(self.registrar, 'config', None)
        if key in self.scale_checked or config is None:
            return
        self.scale_checked.add(key)
        note = street_scale_note(source.xyz, target.xyz, config)
        if note:
            with self.stats_lock:
                self.stats.scale_note = f'{source.frame_id} -> {target.frame_id}: {note}'
            self.throttle.warn('scale', f'{source.frame_id} -> {target.frame_id}: {note}; '
                               f'set the parameter preset: outdoor')

    def _register(self, job: Job) -> tuple[bool, str]:
        """Register one pair and publish what passes the gate; returns (success, summary)."""
        if self.outputs.closed:
            return False, 'node is shutting down'
        rejected = None if job.features is not None else self._undecodable(job)
        if rejected is not None:  # no describe stage: the clouds are decoded here
            return False, rejected
        values = self.values()
        source, target = job.pair.source, job.pair.target
        self._check_scale(source, target)
        self.lifecycle.ensure_prior(target.frame_id, source.frame_id, values)
        try:
            outcome = self.estimator.register(source, target, values, features=job.features)
        except InputError as error:
            return False, self._input_rejected(error)
        if self.outputs.closed:
            return False, 'node is shutting down'
        report = self.lifecycle.test_drift(outcome, target.frame_id, source.frame_id,
                                           source.stamp_ns, values)
        if report is not None:
            self.outputs.drift(report, hardware_id=f'{source.frame_id}+{target.frame_id}')
            if report.level != OK:
                self.throttle.warn('drift', report.message, error=report.level == ERROR)
        if not outcome.accepted:
            with self.stats_lock:
                self.stats.record(outcome, describe_s=job.describe_s, wait_s=job.wait_s)
            self.throttle.warn(f'quality.{outcome.reason}', f'result rejected by the quality '
                               f'gate ({outcome.text}); keeping the last good transform')
            return False, f'rejected by the quality gate: {outcome.text} ({outcome.summary})'
        # Counted once sent, so a registered count never runs ahead of the outputs.
        with self.publish_lock:
            if not self.publication.accepted(outcome, source, target, values):
                return False, ('node is shutting down' if self.outputs.closed else
                               'results are held back (the node is disabled or inactive)')
            latency_s = (self.now_ns() - source.stamp_ns) / NS_PER_S
            with self.stats_lock:
                self.stats.record(outcome, describe_s=job.describe_s, wait_s=job.wait_s)
                self.stats.record_published(latency_s, self.now_ns() / NS_PER_S)
        estimate, text = outcome.estimate, ''
        self.lifecycle.accepted(estimate, values)  # calibration.auto_commit
        if estimate is not None:
            text = (f'; calibration {estimate.num_inliers}/{estimate.num_samples} samples, '
                    f'spread {estimate.rotation_spread_deg:.2f} deg / '
                    f'{estimate.translation_spread_m:.3f} m, converged={estimate.converged}')
        return True, (f'published {target.frame_id} <- {source.frame_id}: {outcome.summary}, '
                      f'latency {latency_s:.2f} s{text}')
