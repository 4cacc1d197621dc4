"""Calibrate mode with calibrate_sweeps: pairs of a static scene accumulated per sensor."""
import numpy as np
import pytest
from ros_support import (
    SOURCE_FRAME,
    T_TARGET_SOURCE,
    TARGET_FRAME,
    GroundTruthRegistrar,
    factory_for,
    publish_pair,
    running,
    setup_io,
)

from vrhcf_ros.inputs import Cloud
from vrhcf_ros.pairing import Pair
from vrhcf_ros.sweeps import SweepPairs

pytestmark = pytest.mark.ros

VOXEL_M = 0.2
NOISE_M = 0.02


class RecordingRegistrar(GroundTruthRegistrar):
    """GroundTruthRegistrar that keeps the clouds it was given."""

    def __init__(self, T):
        super().__init__(T)
        self.clouds = []

    def register(self, source, target):
        self.clouds.append((np.array(source), np.array(target)))
        return super().register(source, target)


def static_scene(rng, count=400):
    """(count, 3) points at the centres of distinct VOXEL_M voxels: noise of a few cm keeps
    each return in its voxel (the registrar double ignores the geometry)."""
    cells = rng.choice(30 ** 3, count, replace=False)
    index = np.stack(np.unravel_index(cells, (30, 30, 30)), axis=1) - 15
    return (index + 0.5) * VOXEL_M


def rms_to_voxel_centres(cloud):
    centre = (np.floor(cloud / VOXEL_M) + 0.5) * VOXEL_M
    return float(np.sqrt(np.mean((cloud - centre) ** 2)))


def test_calibrate_mode_registers_each_accumulation_of_sweeps(rng):
    source, target = static_scene(rng), static_scene(rng, 300)
    registrar = RecordingRegistrar(T_TARGET_SOURCE)
    parameters = {'mode': 'calibrate', 'warmup': False, 'calibrate_sweeps': 4,
                  'calibrate_sweep_voxel_m': VOXEL_M, 'calibration.min_samples': 2,
                  'prior.max_deviation_deg': 0.0, 'prior.max_deviation_m': 0.0}
    with running(registrar_factory=factory_for(registrar),
                 parameters=parameters) as (under_test, peer):
        source_pub, target_pub, transforms = setup_io(peer, under_test)
        for index in range(8):  # two accumulations of 4 sweeps, fresh range noise each sweep
            publish_pair(peer, source_pub, target_pub,
                         (source + rng.normal(0.0, NOISE_M, source.shape)).astype(np.float32),
                         (target + rng.normal(0.0, NOISE_M, target.shape)).astype(np.float32))
            assert peer.wait_for(
                lambda n=index + 1: under_test.node.diagnostics_values()[2]['pairs'] == n, 15.0)
        assert peer.wait_for(lambda: len(transforms) == 2, 15.0)
        # the last pair is counted just after its outputs went out
        assert peer.wait_for(
            lambda: under_test.node.diagnostics_values()[2]['pairs_registered'] == 2, 5.0)
        values = under_test.node.diagnostics_values()[2]
        assert values['pairs'] == 8
        assert values['calibration_samples'] == 2
    assert registrar.calls == 2
    for accumulated_source, accumulated_target in registrar.clouds:
        # one point per voxel of the scene, the mean of its 4 returns: noise halved
        assert len(accumulated_source) == len(source)
        assert len(accumulated_target) == len(target)
        assert rms_to_voxel_centres(accumulated_source) < 0.65 * NOISE_M
        assert rms_to_voxel_centres(accumulated_target) < 0.65 * NOISE_M
    assert transforms[-1].header.frame_id == TARGET_FRAME
    assert transforms[-1].child_frame_id == SOURCE_FRAME


def test_structure_refine_parameter_reaches_the_registrar(rng):
    """`structure_refine: true` adds the stage to a preset without it; `outdoor` has it on by
    its preset (the parameter left at false does not take it away)."""
    captured = {}
    registrar = GroundTruthRegistrar(T_TARGET_SOURCE)
    for parameters, expected in (
            ({'mode': 'calibrate', 'structure_refine': True, 'preset': 'fast'}, True),
            ({'mode': 'calibrate', 'preset': 'outdoor'}, True),
            ({'preset': 'fast'}, False)):
        with running(registrar_factory=factory_for(registrar, captured),
                     parameters={'warmup': False, **parameters}):
            pass
        pose = captured['config'].pose
        assert pose.structure_refine is expected and not pose.ground_plane, parameters


def _pair(points, frames=('s', 't'), stamp_ns=0):
    clouds = [Cloud(points.astype(np.float32), frame_id=frame, stamp=None, stamp_ns=stamp_ns,
                    received_s=0.0) for frame in frames]
    return Pair(clouds[0], clouds[1], stamp_ns / 1e9, stamp_ns / 1e9)


def test_sweep_pairs_restart_on_new_frames_and_reset(rng):
    points = static_scene(rng, 50)
    sweeps = SweepPairs(sweeps=3, voxel_size_m=VOXEL_M)
    single = _pair(points)
    assert SweepPairs(sweeps=1, voxel_size_m=VOXEL_M).add(single) is single  # as before
    assert sweeps.add(_pair(points)) is None and sweeps.add(_pair(points)) is None
    assert sweeps.pending == 2
    assert sweeps.add(_pair(points, frames=('s2', 't'))) is None  # other sensors: restart
    assert sweeps.pending == 1
    sweeps.reset()
    assert sweeps.pending == 0
    for stamp_ns in (1, 2):
        assert sweeps.add(_pair(points, stamp_ns=stamp_ns)) is None
    accumulated = sweeps.add(_pair(points, stamp_ns=3))
    assert accumulated.source.stamp_ns == 3 and accumulated.source.frame_id == 's'
    assert accumulated.target.frame_id == 't' and len(accumulated.source.xyz) == len(points)
    assert sweeps.pending == 0
    sweeps.configure(sweeps=3, voxel_size_m=VOXEL_M)  # unchanged settings keep what is pending
    sweeps.add(_pair(points))
    sweeps.configure(sweeps=3, voxel_size_m=VOXEL_M)
    assert sweeps.pending == 1
    sweeps.configure(sweeps=2, voxel_size_m=VOXEL_M)
    assert sweeps.pending == 0
    with pytest.raises(ValueError, match='calibrate_sweeps'):
        SweepPairs(sweeps=0, voxel_size_m=VOXEL_M)
    with pytest.raises(ValueError, match='calibrate_sweep_voxel_m'):
        SweepPairs(sweeps=2, voxel_size_m=0.0)
