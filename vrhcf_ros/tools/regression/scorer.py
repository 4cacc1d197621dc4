"""Score what the node published against the ground truth: plain records in, a report out.

Nothing here touches ROS or the node process, so the scoring is tested on hand-made records.
Per output (a ~/transform the harness received): RE / TE / success against the ground truth at
its stamp, and two latencies - from the source cloud's publication by the player, and from the
cloud's stamp on the playback clock (what `now - stamp` reads on a live robot at rate 1).
`RegressionReport` adds RR, the node's drop counters and the messages lost in transport.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
import math
from typing import Any, Protocol

import numpy as np

from msg_adapters import NS_PER_S
from vrhcf_core.eval.bag_dataset import BagError
from vrhcf_core.eval.metrics import registration_success, rotation_error_deg, translation_error_m


class GroundTruthLookup(Protocol):
    """What the scorer needs of the ground truth (vrhcf_core.eval.bag_dataset.GroundTruth)."""

    def lookup(self, parent: str, child: str, stamp_ns: int) -> np.ndarray:
        """T_parent_child (4, 4) at `stamp_ns`; BagError when the truth does not hold it."""


@dataclass(frozen=True)
class ReceivedTransform:
    """One ~/transform as the harness received it."""

    wall_s: float  # arrival, wall clock
    stamp_ns: int
    frame_id: str  # target frame
    child_frame_id: str  # source frame
    T_target_source: np.ndarray  # (4, 4)


@dataclass(frozen=True)
class SourcePublication:
    """When the player published a source cloud, and the log time it had in the bag."""

    wall_s: float
    log_ns: int


@dataclass
class OutputRecord:
    """One ~/transform the node published, scored against the ground truth."""

    stamp_ns: int
    frame_id: str
    child_frame_id: str
    received_wall_s: float
    latency_s: float  # from the source cloud's stamp on the playback clock
    since_publish_s: float  # from the source cloud's publication by the player
    re_deg: float
    te_m: float
    success: bool
    stamp_is_source: bool  # the stamp is the stamp of a played source cloud
    T_target_source: list[list[float]]


def score_output(received: ReceivedTransform, truth: GroundTruthLookup,
                 publication: SourcePublication | None, *,
                 rate: float) -> tuple[OutputRecord, str]:
    """(record, error): error is '' unless the ground truth has no answer at the stamp (then
    RE = TE = inf and the output counts as a failure)."""
    T = np.asarray(received.T_target_source, dtype=np.float64)
    error = ''
    try:
        T_gt = truth.lookup(received.frame_id, received.child_frame_id, received.stamp_ns)
        re_deg = float(rotation_error_deg(T[:3, :3], T_gt[:3, :3]))
        te_m = float(translation_error_m(T[:3, 3], T_gt[:3, 3]))
        success = bool(registration_success(T, T_gt))
    except BagError as exc:
        error = f'output at {received.stamp_ns}: {exc}'
        re_deg = te_m = math.inf
        success = False
    if publication is not None:
        since_publish = received.wall_s - publication.wall_s
        # The cloud reached the recorder (log time) after its stamp; at `rate` that delay
        # lasts (log - stamp) / rate of wall time before the player published it.
        latency = since_publish + (publication.log_ns - received.stamp_ns) / NS_PER_S / rate
    else:
        since_publish = latency = math.nan
    record = OutputRecord(
        stamp_ns=received.stamp_ns, frame_id=received.frame_id,
        child_frame_id=received.child_frame_id, received_wall_s=received.wall_s,
        latency_s=latency, since_publish_s=since_publish, re_deg=re_deg, te_m=te_m,
        success=success, stamp_is_source=publication is not None, T_target_source=T.tolist())
    return record, error


def score_outputs(transforms: Iterable[ReceivedTransform], truth: GroundTruthLookup,
                  publications: Mapping[int, SourcePublication], *,
                  rate: float) -> tuple[list[OutputRecord], list[str]]:
    """Score every received transform; publications: {source stamp (ns): its publication}.

    Returns (records in arrival order, errors).
    """
    if not rate > 0.0 or not math.isfinite(rate):
        raise ValueError(f'rate must be a positive number, got {rate}')
    outputs, errors = [], []
    for received in transforms:
        record, error = score_output(received, truth, publications.get(received.stamp_ns),
                                     rate=rate)
        outputs.append(record)
        if error:
            errors.append(error)
    return outputs, errors


def pairs_accounted(values: Mapping[str, Any]) -> bool:
    """Every pair the node formed has been registered or counted as dropped, none running
    (one diagnostics report's values)."""
    handled = (int(values.get('pairs_registered', 0)) + int(values.get('pairs_dropped_stale', 0))
               + int(values.get('registration_errors', 0))
               + int(values.get('rejected.pair.registration_input', 0)))
    return not values.get('busy', True) and int(values.get('pairs', -1)) <= handled


def drained(reports: Sequence[Mapping[str, Any]]) -> bool:
    """The node is done: its last two diagnostics reports account for every pair and formed
    no new pair between them."""
    return (len(reports) >= 2 and pairs_accounted(reports[-1]) and pairs_accounted(reports[-2])
            and reports[-1].get('pairs') == reports[-2].get('pairs'))


def node_received(values: Mapping[str, Any]) -> dict[str, int]:
    """{'source', 'target'}: clouds the node received, from its diagnostics values."""
    return {'source': int(values.get('source_received', 0)),
            'target': int(values.get('target_received', 0))}


@dataclass
class RegressionReport:
    """Everything a regression run measured (see the module docstring)."""

    bag: str
    source_topic: str
    target_topic: str
    gt_topic: str
    rate: float
    parameters: dict[str, Any]
    outputs: list[OutputRecord]
    published: dict[str, int]  # by the player, per topic
    node_received: dict[str, int]  # per side, from diagnostics
    diagnostics: dict[str, Any]  # the node's last diagnostics values
    node_returncode: int | None
    node_alive_at_end: bool
    drained: bool  # every pair the node formed was registered or counted as dropped
    playback_wall_s: float
    play_started_wall_s: float
    source_frame: str = ''
    target_frame: str = ''
    node_log_tail: str = ''
    errors: list[str] = field(default_factory=list)

    @property
    def rr(self) -> float:
        """Share of published transforms within RE < 15 deg and TE < 0.3 m (nan if none)."""
        if not self.outputs:
            return math.nan
        return sum(o.success for o in self.outputs) / len(self.outputs)

    @property
    def drops(self) -> dict[str, int]:
        """Where inputs went other than into a published transform (node counters plus
        messages lost between player and node)."""
        d = self.diagnostics
        drops = {key: int(d.get(key, 0)) for key in (
            'pairs_dropped_stale', 'unpaired_dropped', 'rejected_total',
            'quality_rejected_total', 'registration_errors', 'time_jumps')}
        drops['transport_lost_source'] = max(
            self.published.get(self.source_topic, 0) - self.node_received.get('source', 0), 0)
        drops['transport_lost_target'] = max(
            self.published.get(self.target_topic, 0) - self.node_received.get('target', 0), 0)
        return drops

    def latency_summary(self) -> dict[str, float]:
        values = np.array([o.latency_s for o in self.outputs if math.isfinite(o.latency_s)])
        if not len(values):
            return {'count': 0}
        return {'count': int(len(values)), 'mean_s': float(values.mean()),
                'median_s': float(np.median(values)), 'max_s': float(values.max()),
                'min_s': float(values.min())}

    @property
    def ok(self) -> bool:
        """The node ran and exited cleanly and published at least one transform."""
        return (not self.errors and self.node_returncode == 0 and bool(self.outputs))

    def summary_lines(self) -> list[str]:
        lat = self.latency_summary()
        d = self.diagnostics
        lines = [
            f'bag {self.bag}: {self.source_topic} -> {self.target_topic}, ground truth '
            f'{self.gt_topic}, rate {self.rate:g}',
            f'published {dict(self.published)}; node received {dict(self.node_received)}',
            f'pairs formed {d.get("pairs", "?")}, registered {d.get("pairs_registered", "?")}, '
            f'accepted {d.get("pairs_accepted", "?")}, transforms received {len(self.outputs)}',
            f'RR {100.0 * self.rr:.1f} % ({sum(o.success for o in self.outputs)}/'
            f'{len(self.outputs)} within 15 deg / 0.3 m)' if self.outputs else 'RR: no output',
            'drops ' + ', '.join(f'{k} {v}' for k, v in self.drops.items()),
        ]
        if lat.get('count'):
            lines.append(f'latency from the source stamp (playback clock): median '
                         f'{lat["median_s"]:.3f} s, mean {lat["mean_s"]:.3f} s, max '
                         f'{lat["max_s"]:.3f} s over {lat["count"]} outputs')
        lines.append(f'node exit status {self.node_returncode}'
                     + ('' if self.drained else '; NOT drained (pairs still unaccounted)'))
        lines += [f'error: {e}' for e in self.errors]
        return lines

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data.update(rr=self.rr, drops=self.drops, latency=self.latency_summary(), ok=self.ok)
        return data
