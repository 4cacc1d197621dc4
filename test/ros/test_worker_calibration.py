"""Latest-wins worker thread and robust extrinsic averaging."""
import math
import threading
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from waiting import wait_for
import yaml

from vrhcf_core.calibration import (
    ExtrinsicCalibrator,
    chordal_mean,
    geometric_median,
    load_calibration,
    mad_threshold,
    rotation_median,
    save_calibration,
    urdf_joint_snippet,
)
from vrhcf_ros.worker import LatestWinsWorker

# ---------------------------------------------------------------- worker


class Gate:
    """A handler that blocks until released, recording what it saw."""

    def __init__(self):
        self.started = threading.Event()
        self.release = threading.Event()
        self.seen = []

    def __call__(self, item):
        self.seen.append(item)
        self.started.set()
        assert self.release.wait(10.0)


def test_worker_runs_items():
    seen = []
    worker = LatestWinsWorker(seen.append)
    try:
        worker.submit(1)
        assert worker.wait_idle(5.0)
        worker.submit(2)
        assert worker.wait_idle(5.0)
        assert seen == [1, 2]
        assert worker.stats.processed == 2 and worker.stats.dropped_stale == 0
    finally:
        assert worker.stop(timeout_s=2.0)


def test_worker_latest_wins_and_counts_stale_drops():
    gate = Gate()
    dropped = []
    worker = LatestWinsWorker(gate, on_drop=dropped.append)
    try:
        worker.submit('first')
        assert gate.started.wait(5.0)
        assert worker.busy
        for item in ('a', 'b', 'c'):
            worker.submit(item)
        assert worker.has_pending
        gate.release.set()
        assert worker.wait_idle(5.0)
        assert gate.seen == ['first', 'c']
        assert dropped == ['a', 'b']
        stats = worker.stats
        assert stats.dropped_stale == 2
        assert stats.submitted == stats.processed + stats.dropped_stale
    finally:
        worker.stop(timeout_s=2.0)


def test_worker_survives_handler_errors():
    errors = []

    def handler(item):
        if item == 'bad':
            raise RuntimeError('boom')

    worker = LatestWinsWorker(handler, on_error=errors.append)
    try:
        worker.submit('bad')
        assert worker.wait_idle(5.0)
        worker.submit('good')
        assert worker.wait_idle(5.0)
        assert worker.stats.errors == 1 and worker.stats.processed == 2
        assert isinstance(errors[0], RuntimeError)
    finally:
        worker.stop(timeout_s=2.0)


def test_worker_stop_is_bounded_while_busy():
    gate = Gate()
    worker = LatestWinsWorker(gate)
    worker.submit('long')
    assert gate.started.wait(5.0)
    worker.submit('pending')
    started = time.monotonic()
    assert worker.stop(timeout_s=0.2) is False  # still inside the handler
    assert time.monotonic() - started < 2.0
    assert worker.submit('late') is False
    gate.release.set()
    assert wait_for(lambda: not worker.alive, 5.0)
    assert gate.seen == ['long']  # the pending item was dropped on stop


def test_worker_stop_idle_is_quick():
    worker = LatestWinsWorker(lambda item: None)
    assert worker.stop(timeout_s=2.0)
    assert worker.stopping


def test_worker_threads_run_items_at_once_and_the_newest_waits():
    """With two threads two items are handled at once; while both run, newer items replace the
    one pending (stale drops); stop() ends both threads."""
    started = threading.Semaphore(0)
    release = threading.Event()
    seen, dropped = [], []
    lock = threading.Lock()

    def handler(item):
        with lock:
            seen.append(item)
        started.release()
        assert release.wait(10.0)

    worker = LatestWinsWorker(handler, on_drop=dropped.append, threads=2)
    try:
        assert worker.threads == 2
        worker.submit('first')
        assert started.acquire(timeout=5.0)
        worker.submit('second')  # the other thread takes it while 'first' still runs
        assert started.acquire(timeout=5.0)
        assert sorted(seen) == ['first', 'second'] and worker.busy
        for item in ('a', 'b', 'c'):
            worker.submit(item)
        assert worker.has_pending and dropped == ['a', 'b']
        release.set()
        assert worker.wait_idle(5.0)
        assert sorted(seen) == ['c', 'first', 'second']
        stats = worker.stats
        assert stats.processed == 3 and stats.dropped_stale == 2
        assert stats.submitted == stats.processed + stats.dropped_stale
    finally:
        release.set()
        assert worker.stop(timeout_s=2.0)
    assert not worker.alive


def test_worker_threads_must_be_positive():
    with pytest.raises(ValueError, match='threads must be >= 1'):
        LatestWinsWorker(lambda item: None, threads=0)


# ---------------------------------------------------------------- calibration


def make_T(rotvec, translation):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = translation
    return T


def angle_deg(R_a, R_b):
    return math.degrees(np.linalg.norm(Rotation.from_matrix(R_a.T @ R_b).as_rotvec()))


def noisy_samples(rng, T_true, count, *, rotation_sigma_deg, translation_sigma_m):
    samples = []
    for _ in range(count):
        noise = make_T(rng.normal(0.0, math.radians(rotation_sigma_deg), 3),
                       rng.normal(0.0, translation_sigma_m, 3))
        samples.append(T_true @ noise)
    return samples


T_TRUE = make_T([0.3, -1.2, 0.5], [0.12, -0.05, 0.31])


def test_rotation_means_agree_on_clean_data(rng):
    rotations = np.stack([T[:3, :3] for T in noisy_samples(
        rng, T_TRUE, 50, rotation_sigma_deg=1.0, translation_sigma_m=0.0)])
    for mean in (chordal_mean(rotations), rotation_median(rotations)):
        assert np.allclose(mean.T @ mean, np.eye(3), atol=1e-9)
        assert np.linalg.det(mean) == pytest.approx(1.0)
        assert angle_deg(mean, T_TRUE[:3, :3]) < 0.5


def test_rotation_median_resists_outliers(rng):
    rotations = [T[:3, :3] for T in noisy_samples(
        rng, T_TRUE, 30, rotation_sigma_deg=0.5, translation_sigma_m=0.0)]
    rotations += [Rotation.random(random_state=i).as_matrix() for i in range(10)]
    rotations = np.stack(rotations)
    assert angle_deg(rotation_median(rotations), T_TRUE[:3, :3]) < 1.0
    assert angle_deg(chordal_mean(rotations), T_TRUE[:3, :3]) > 1.0  # why the median is needed


def test_geometric_median_resists_outliers(rng):
    points = np.vstack([rng.normal([1.0, 2.0, 3.0], 0.01, (30, 3)),
                        rng.normal([10.0, -5.0, 0.0], 1.0, (10, 3))])
    assert np.linalg.norm(geometric_median(points) - [1.0, 2.0, 3.0]) < 0.02


def test_mad_threshold_floor():
    assert mad_threshold(np.zeros(10), scale=3.0, floor=0.5) == 0.5
    assert mad_threshold(np.array([1.0, 2.0, 3.0]), scale=1.0, floor=0.0) > 2.0


def test_calibrator_converges_with_outliers(rng):
    calibrator = ExtrinsicCalibrator(min_samples=10, rotation_tolerance_deg=0.5,
                                     translation_tolerance_m=0.01)
    samples = noisy_samples(rng, T_TRUE, 40, rotation_sigma_deg=1.0, translation_sigma_m=0.01)
    outliers = [make_T(rng.normal(0.0, 1.0, 3), rng.normal(0.0, 0.5, 3)) for _ in range(8)]
    sequence = samples[:5] + outliers[:4] + samples[5:] + outliers[4:]
    estimates = [calibrator.add(T) for T in sequence]
    final = estimates[-1]
    assert final.num_samples == 48
    assert final.num_outliers >= 8
    assert final.converged
    assert angle_deg(final.transformation[:3, :3], T_TRUE[:3, :3]) < 0.5
    assert np.linalg.norm(final.transformation[:3, 3] - T_TRUE[:3, 3]) < 0.01
    assert 0.5 < final.rotation_spread_deg < 3.0
    assert final.rotation_stderr_deg == pytest.approx(
        final.rotation_spread_deg / math.sqrt(final.num_inliers))
    assert final.covariance.shape == (6, 6)
    assert np.all(np.linalg.eigvalsh(final.covariance) >= -1e-15)
    assert not estimates[3].converged  # too few samples early on
    mask = calibrator.inlier_mask()
    assert mask.shape == (48,) and not mask[5:9].any()


def test_calibrator_not_converged_when_noisy(rng):
    calibrator = ExtrinsicCalibrator(min_samples=5, rotation_tolerance_deg=0.1,
                                     translation_tolerance_m=0.001)
    for T in noisy_samples(rng, T_TRUE, 10, rotation_sigma_deg=5.0, translation_sigma_m=0.1):
        estimate = calibrator.add(T)
    assert not estimate.converged


def test_calibrator_window_and_reset(rng):
    calibrator = ExtrinsicCalibrator(min_samples=2, max_samples=5)
    for T in noisy_samples(rng, T_TRUE, 8, rotation_sigma_deg=0.1, translation_sigma_m=0.001):
        calibrator.add(T)
    assert calibrator.num_samples == 5
    calibrator.reset()
    assert calibrator.num_samples == 0 and calibrator.estimate is None


def test_calibrator_rejects_bad_samples():
    calibrator = ExtrinsicCalibrator()
    with pytest.raises(ValueError, match='4x4'):
        calibrator.add(np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match='rotation'):
        calibrator.add(bad)
    nan = np.eye(4)
    nan[0, 3] = np.nan
    with pytest.raises(ValueError):
        calibrator.add(nan)
    with pytest.raises(ValueError, match='weight'):
        calibrator.add(np.eye(4), weight=0.0)
    with pytest.raises(ValueError, match='min_samples'):
        ExtrinsicCalibrator(min_samples=10, max_samples=5)


def test_save_and_load_calibration(tmp_path, rng):
    calibrator = ExtrinsicCalibrator(min_samples=3)
    for T in noisy_samples(rng, T_TRUE, 10, rotation_sigma_deg=0.2, translation_sigma_m=0.002):
        estimate = calibrator.add(T)
    yaml_path, urdf_path = save_calibration(
        tmp_path / 'sub' / 'rig.yaml', estimate, parent_frame='lidar', child_frame='camera',
        stamp_s=12.5)
    assert urdf_path == tmp_path / 'sub' / 'rig.urdf'
    T_loaded, fields = load_calibration(yaml_path)
    assert np.allclose(T_loaded, estimate.transformation)
    assert fields['parent_frame'] == 'lidar' and fields['child_frame'] == 'camera'
    assert fields['stamp'] == 12.5
    q = fields['rotation']
    R_q = Rotation.from_quat([q['x'], q['y'], q['z'], q['w']]).as_matrix()
    assert np.allclose(R_q, estimate.transformation[:3, :3], atol=1e-9)
    rpy = fields['rpy']
    # URDF rpy: fixed axes, R = Rz(yaw) Ry(pitch) Rx(roll).
    c, s = np.cos, np.sin
    r, p, y = rpy['roll'], rpy['pitch'], rpy['yaw']
    Rx = np.array([[1, 0, 0], [0, c(r), -s(r)], [0, s(r), c(r)]])
    Ry = np.array([[c(p), 0, s(p)], [0, 1, 0], [-s(p), 0, c(p)]])
    Rz = np.array([[c(y), -s(y), 0], [s(y), c(y), 0], [0, 0, 1]])
    assert np.allclose(Rz @ Ry @ Rx, estimate.transformation[:3, :3], atol=1e-9)
    urdf = urdf_path.read_text()
    assert '<parent link="lidar"/>' in urdf and '<child link="camera"/>' in urdf
    assert 'type="fixed"' in urdf
    assert yaml.safe_load(yaml_path.read_text())['vrhcf_calibration']['num_samples'] == 10
    assert not list((tmp_path / 'sub').glob('.*'))  # no temporary files left behind
    assert urdf_joint_snippet(estimate, parent_frame='a', child_frame='b',
                              joint_name='j').count('name="j"') == 1


def test_load_calibration_rejects_other_yaml(tmp_path):
    path = tmp_path / 'x.yaml'
    path.write_text('foo: 1\n')
    with pytest.raises(ValueError, match='not a vrhcf calibration'):
        load_calibration(path)
