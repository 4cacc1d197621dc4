"""make_bag, BagPlayer / play_bag and the offline bag pairs (vrhcf eval --dataset bag).

The player tests use real rclpy publishers and subscriptions in their own contexts (domain id
from conftest); nothing here depends on how fast this machine is: timing is checked only as
"never earlier than scheduled".
"""
from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
import subprocess
import sys
import threading

import bag_support as bs
import numpy as np
import pytest

from msg_adapters import stamp_to_nanoseconds
from vrhcf_core.eval.bag_dataset import (
    BagError,
    BagPairDataset,
    GroundTruth,
    custom_data,
    header_from_cdr,
    open_bag,
    pair_by_stamp,
    typestore,
)
from vrhcf_ros.tools.bag_player import parse_remaps, qos_from_offers, split_ros_args
from vrhcf_ros.tools.bag_writer import (
    CAMERA_POSE_TOPIC,
    CAMERA_TOPIC,
    EXTRINSIC_TOPIC,
    LIDAR_TOPIC,
    SFM_TOPIC,
    TF_STATIC_TOPIC,
    SimBagSpec,
    write_sim_bag,
)

REPO = Path(__file__).resolve().parents[2]
TINY = SimBagSpec(scenario='kinect-lidar', frames=3, seed=4, width=64, height=48, lidar='vlp16')


def _env() -> dict:
    env = dict(os.environ)
    env['PYTHONUNBUFFERED'] = '1'
    return env


@pytest.fixture(scope='module')
def lidar_bag(tmp_path_factory) -> Path:
    return write_sim_bag(tmp_path_factory.mktemp('bags') / 'tiny', TINY).path


@pytest.fixture(scope='module')
def synthetic_bag(tmp_path_factory) -> Path:
    return bs.write_synthetic_bag(tmp_path_factory.mktemp('synthetic') / 'syn', frames=12)


# ---------------------------------------------------------------- make_bag


def test_make_bag_metadata_topics_and_qos(lidar_bag):
    with contextlib.closing(open_bag(lidar_bag)) as reader:
        topics = {c.topic: c for c in reader.connections}
        custom = custom_data(reader)
        assert reader.start_time == int(TINY.start_time_s * 1e9)
    assert topics[CAMERA_TOPIC].msgtype == 'sensor_msgs/msg/PointCloud2'
    assert topics[LIDAR_TOPIC].msgtype == 'sensor_msgs/msg/PointCloud2'
    assert topics[EXTRINSIC_TOPIC].msgtype == 'geometry_msgs/msg/TransformStamped'
    assert topics[TF_STATIC_TOPIC].msgtype == 'tf2_msgs/msg/TFMessage'
    assert topics[LIDAR_TOPIC].msgcount == 3  # frames = LiDAR scans
    assert topics[CAMERA_TOPIC].msgcount == 5  # 15 Hz over 0.3 s
    tf_qos = topics[TF_STATIC_TOPIC].ext.offered_qos_profiles[0]
    assert tf_qos.durability.name == 'TRANSIENT_LOCAL' and tf_qos.reliability.name == 'RELIABLE'
    assert topics[EXTRINSIC_TOPIC].ext.offered_qos_profiles[0].durability.name == \
        'TRANSIENT_LOCAL'
    assert topics[CAMERA_TOPIC].ext.offered_qos_profiles[0].durability.name == 'VOLATILE'
    assert custom['vrhcf.source_topic'] == CAMERA_TOPIC
    assert custom['vrhcf.target_topic'] == LIDAR_TOPIC
    assert custom['vrhcf.gt_topic'] == EXTRINSIC_TOPIC
    assert json.loads(custom['vrhcf.make_bag'])['seed'] == TINY.seed


def test_make_bag_clouds_decode_with_rclpy(lidar_bag):
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2

    from msg_adapters import pointcloud2_to_array, pointcloud2_to_xyz

    payloads = bs.bag_payloads(lidar_bag)
    camera = deserialize_message(payloads[CAMERA_TOPIC][0], PointCloud2)
    assert (camera.height, camera.width) == (48, 64)
    assert camera.header.frame_id == 'camera_depth_optical_frame'
    assert not camera.is_dense
    assert [f.name for f in camera.fields] == ['x', 'y', 'z', 'rgb']
    grid = pointcloud2_to_xyz(camera, skip_nans=False).reshape(48, 64, 3)
    assert np.isnan(grid).any() and np.isfinite(grid).any()
    lidar = deserialize_message(payloads[LIDAR_TOPIC][0], PointCloud2)
    assert lidar.header.frame_id == 'velodyne' and lidar.height == 1 and lidar.point_step == 22
    fields = pointcloud2_to_array(lidar, ['intensity', 'ring', 'time'])
    assert fields['ring'].dtype == np.uint16 and set(np.unique(fields['ring'])) <= set(range(16))
    assert fields['intensity'].max() > 0.0
    # Stamps on the sim clock; the LiDAR is stamped at the start of its revolution.
    stamps = sorted(header_from_cdr(p)[0] for p in payloads[LIDAR_TOPIC])
    assert stamps[0] == int(TINY.start_time_s * 1e9)
    assert np.allclose(np.diff(stamps), 1e8)


def test_make_bag_ground_truth_is_the_rig_extrinsic(lidar_bag):
    from vrhcf_core.sim.rig import Rig

    with contextlib.closing(open_bag(lidar_bag)) as reader:
        direct = GroundTruth.from_bag(reader, EXTRINSIC_TOPIC)
        chain = GroundTruth.from_bag(reader, TF_STATIC_TOPIC)
    stamp = int(TINY.start_time_s * 1e9)
    T_direct = direct.lookup('velodyne', 'camera_depth_optical_frame', stamp)
    T_chain = chain.lookup('velodyne', 'camera_depth_optical_frame', stamp)
    assert np.allclose(T_direct, Rig().T_lidar_camera, atol=1e-6)
    assert np.allclose(T_chain, T_direct, atol=1e-6)
    assert np.allclose(direct.lookup('camera_depth_optical_frame', 'velodyne', stamp),
                       np.linalg.inv(T_direct), atol=1e-6)


def test_make_bag_is_deterministic_across_storages(tmp_path, lidar_bag):
    again = write_sim_bag(tmp_path / 'again', TINY, storage='sqlite3', compression='file').path
    assert bs.bag_payloads(again) == bs.bag_payloads(lidar_bag)


def test_make_bag_kinect_sfm(tmp_path):
    spec = SimBagSpec(scenario='kinect-sfm', frames=2, seed=2, width=48, height=36)
    summary = write_sim_bag(tmp_path / 'sfm', spec)
    assert summary.counts[SFM_TOPIC] == 2
    assert summary.counts[CAMERA_POSE_TOPIC] == summary.counts[CAMERA_TOPIC] == 15
    with BagPairDataset(summary.path) as dataset:
        assert dataset.gt_topic == CAMERA_POSE_TOPIC and dataset.category == 'kinect-sfm'
        assert len(dataset) == 2
        pair = dataset[0]
        assert pair.target_frame == 'map'
        source, target = pair.load()
        assert len(target) > 10_000 and len(source) > 100
        # The SfM map is the room in world coordinates: the ground truth is the camera pose.
        from vrhcf_core.sim import make_scene
        from vrhcf_core.sim.rig import Rig, Trajectory

        expected = Trajectory.from_scene(make_scene(2)).pose_at(0.0) @ Rig().T_base_camera
        assert np.allclose(pair.T_target_source, expected, atol=1e-5)


def test_make_bag_cli(tmp_path):
    out = tmp_path / 'cli'
    for module in ('vrhcf_ros.tools.bag_writer', 'vrhcf_ros.tools.bag_player'):
        args = [sys.executable, '-m', module, '--help']
        assert subprocess.run(args, capture_output=True, env=_env(), timeout=60).returncode == 0
    command = [sys.executable, '-c', 'import sys; from vrhcf_ros.tools.bag_writer import '
               'make_bag_main; sys.exit(make_bag_main())', '--frames', '1', '--seed', '1',
               '--width', '32', '--height', '24', '--lidar', 'vlp16', '--storage', 'sqlite3',
               '--output', str(out)]
    result = subprocess.run(command, capture_output=True, text=True, env=_env(), timeout=120)
    assert result.returncode == 0, result.stderr
    assert (out / 'metadata.yaml').exists() and 'wrote' in result.stderr
    again = subprocess.run(command, capture_output=True, text=True, env=_env(), timeout=120)
    assert again.returncode == 2 and 'exists already' in again.stderr


# ---------------------------------------------------------------- offline pairs


def test_pair_by_stamp_nearest_and_single_use():
    pairs = pair_by_stamp([0, 100, 200, 300], [5, 95, 290, 1000], slop_ns=20)
    assert pairs == [(0, 0), (1, 1), (3, 2)]
    # Both sources near one target: only the closer one gets it.
    assert pair_by_stamp([90, 100], [98], slop_ns=20) == [(1, 0)]
    assert pair_by_stamp([0], [21], slop_ns=20) == []


def test_header_from_cdr_both_byte_orders():
    store = typestore()
    types = store.types
    header = types['std_msgs/msg/Header'](
        stamp=types['builtin_interfaces/msg/Time'](sec=1714000000, nanosec=5), frame_id='abc')
    msg = types['geometry_msgs/msg/TransformStamped'](
        header=header, child_frame_id='x', transform=types['geometry_msgs/msg/Transform'](
            translation=types['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0),
            rotation=types['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0)))
    for little in (True, False):
        raw = store.serialize_cdr(msg, msg.__msgtype__, little_endian=little)
        assert header_from_cdr(raw) == (1714000000 * 10**9 + 5, 'abc')
    with pytest.raises(BagError):
        header_from_cdr(b'\x00\x01\x00\x00')


def test_ground_truth_chain_and_missing_frames():
    truth = GroundTruth()
    T_base_a = bs.frame_transform(3)
    T_base_b = bs.frame_transform(9)
    truth.add('base', 'a', 0, T_base_a)
    truth.add('base', 'b', 0, T_base_b)
    assert np.allclose(truth.lookup('a', 'b', 0), np.linalg.inv(T_base_a) @ T_base_b)
    assert np.allclose(truth.lookup('a', 'a', 0), np.eye(4))
    with pytest.raises(BagError, match='no transform chain'):
        truth.lookup('a', 'elsewhere', 0)


def test_bag_pair_dataset_on_sim_bag(lidar_bag):
    from vrhcf_core.sim.rig import Rig

    with BagPairDataset(lidar_bag) as dataset:
        assert dataset.source_topic == CAMERA_TOPIC and dataset.target_topic == LIDAR_TOPIC
        assert len(dataset) == 3  # one pair per LiDAR scan
        for pair in dataset:
            assert pair.skew_s <= 0.05 + 1e-9
            assert pair.category == 'kinect-lidar'
            assert np.allclose(pair.T_target_source, Rig().T_lidar_camera, atol=1e-6)
        source, target = dataset[1].load()
        assert source.dtype == np.float32 and np.isfinite(source).all() and len(source) > 100
        assert target.shape[1] == 3 and len(target) > 1000


def test_bag_pair_dataset_exact_pairs_and_single_file(synthetic_bag):
    mcap = next(synthetic_bag.glob('*.mcap'))
    for root in (synthetic_bag, mcap):
        with BagPairDataset(root, source_topic=bs.SOURCE_TOPIC, target_topic=bs.TARGET_TOPIC,
                            gt_topic=bs.GT_TOPIC) as dataset:
            assert len(dataset) == 12
            source, target = dataset[5].load()
            assert bs.exact(bs.KabschRegistrar(0.0).register(source, target).transformation,
                            dataset[5].T_target_source)
            assert np.allclose(dataset[5].T_target_source, bs.frame_transform(5))


def test_bag_pair_dataset_errors(tmp_path, synthetic_bag):
    with pytest.raises(BagError, match='no such bag'):
        BagPairDataset(tmp_path / 'missing')
    with pytest.raises(BagError, match='not in the bag'):
        BagPairDataset(synthetic_bag, source_topic='/nope')
    with pytest.raises(BagError, match='expected sensor_msgs/msg/PointCloud2'):
        BagPairDataset(synthetic_bag, source_topic=bs.GT_TOPIC)
    with pytest.raises(BagError, match='ground-truth topic'):
        BagPairDataset(synthetic_bag, gt_topic=bs.SOURCE_TOPIC)


def test_vrhcf_core_bag_pairs_imports_no_ros():
    code = ('import sys, vrhcf_core.eval.bag_dataset; '
            'bad = [m for m in sys.modules if m == "rclpy" or m.startswith("rclpy.") or '
            'm.split(".")[0].endswith("_msgs")]; assert not bad, bad')
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            env=_env(), timeout=60)
    assert result.returncode == 0, result.stderr


@pytest.mark.slow
def test_vrhcf_eval_dataset_bag(synthetic_bag, tmp_path):
    report = tmp_path / 'report.json'
    result = subprocess.run(
        [sys.executable, '-m', 'vrhcf_core.cli', 'eval', '--dataset', 'bag', '--root',
         str(synthetic_bag), '--limit', '2', '--method', 'icp', '--output', str(report)],
        capture_output=True, text=True, env=_env(), timeout=300, cwd=REPO)
    assert result.returncode == 0, result.stderr[-2000:]
    data = json.loads(report.read_text())
    assert len(data['records']) == 2
    assert {r['category'] for r in data['records']} == {'bag'}


# ---------------------------------------------------------------- player


def test_qos_from_offers_and_arguments():
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from msg_adapters import offered_qos as _qos

    latched = qos_from_offers([_qos(transient_local=True, depth=1)], message_count=3)
    assert latched.durability == DurabilityPolicy.TRANSIENT_LOCAL and latched.depth == 10
    best = qos_from_offers([_qos(reliable=False), _qos(reliable=False)])
    assert best.reliability == ReliabilityPolicy.BEST_EFFORT
    mixed = qos_from_offers([_qos(reliable=False), _qos(reliable=True)])
    assert mixed.reliability == ReliabilityPolicy.RELIABLE
    assert qos_from_offers([]).reliability == ReliabilityPolicy.RELIABLE
    assert parse_remaps(['/a:=/b', 'c:=d']) == {'/a': '/b', 'c': 'd'}
    with pytest.raises(ValueError):
        parse_remaps(['/a=/b'])
    assert split_ros_args(['bag', '--remap', '/a:=/b', '--ros-args', '-r', '__ns:=/x', '--',
                           '--loop']) == (['bag', '--remap', '/a:=/b', '--loop'],
                                          ['--ros-args', '-r', '__ns:=/x'])


@pytest.fixture
def ros():
    side = bs.RosSide()
    yield side
    side.close()


def _play(ros, bag, **kwargs):
    from vrhcf_ros.tools.bag_player import BagPlayer

    publications = []
    player = BagPlayer(ros.node, bag, on_publish=lambda *a: publications.append(a), **kwargs)
    return player, publications


STORAGE_CASES = [('mcap', 'none', 9), ('mcap', 'storage', 9), ('mcap', 'message', 9),
                 ('sqlite3', 'none', 9), ('sqlite3', 'file', 9), ('sqlite3', 'message', 8),
                 ('mcap', 'file', 8)]


@pytest.mark.parametrize('storage,compression,version', STORAGE_CASES)
def test_player_replays_payloads_from_every_storage(ros, tmp_path, storage, compression,
                                                    version):
    from geometry_msgs.msg import TransformStamped
    from sensor_msgs.msg import PointCloud2

    bag = bs.write_synthetic_bag(tmp_path / 'bag', frames=6, storage=storage,
                                 compression=compression, version=version)
    recorder = bs.RawRecorder(ros.node, {bs.SOURCE_TOPIC: PointCloud2,
                                         bs.TARGET_TOPIC: PointCloud2,
                                         bs.GT_TOPIC: TransformStamped})
    player, _ = _play(ros, bag, rate=5.0)
    try:
        assert player.wait_for_subscribers(timeout_s=10.0)
        stats = player.play()
        expected = bs.bag_payloads(bag)
        assert bs.wait_for(lambda: all(recorder.count(t) == len(expected[t]) for t in expected),
                           10.0)
    finally:
        player.close()
    assert stats.published[bs.SOURCE_TOPIC] == 6 and stats.loops == 1
    for topic, payloads in expected.items():
        assert recorder.payloads(topic) == payloads  # same bytes, same order


def test_player_timing_offset_topics_remap_and_latched(ros, tmp_path):
    from geometry_msgs.msg import TransformStamped
    from sensor_msgs.msg import PointCloud2

    bag = bs.write_synthetic_bag(tmp_path / 'bag', frames=10)
    player, publications = _play(ros, bag, rate=2.0, start_offset_s=0.45,
                                 topics=[bs.SOURCE_TOPIC, bs.GT_TOPIC],
                                 remaps={bs.SOURCE_TOPIC: '/renamed'})
    recorder = bs.RawRecorder(ros.node, {'/renamed': PointCloud2,
                                         bs.GT_TOPIC: TransformStamped})
    try:
        assert set(player.topics) == {bs.SOURCE_TOPIC, bs.GT_TOPIC}
        assert player.topics[bs.SOURCE_TOPIC][0] == '/renamed'
        assert player.wait_for_subscribers(timeout_s=10.0)
        stats = player.play()
    finally:
        player.close()
    sources = [p for p in publications if p[0] == '/renamed']
    stamps = [header_from_cdr(p[2])[0] for p in sources]
    # Frames at 0.0 .. 0.9 s: the offset skips the first five.
    assert stamps == [bs.START_NS + k * 100_000_000 for k in range(5, 10)]
    assert stats.published['/renamed'] == 5
    log = np.array([p[1] for p in sources], dtype=np.int64)
    wall = np.array([p[3] for p in sources])
    # Never earlier than the schedule at rate 2 (a slow machine may only be later).
    assert np.all(np.diff(wall) >= np.diff(log) / 1e9 / 2.0 - 0.01)
    assert bs.wait_for(lambda: recorder.count('/renamed') == 5, 10.0)


def test_player_latched_topics_before_the_offset(ros, lidar_bag):
    from geometry_msgs.msg import TransformStamped
    from rclpy.qos import DurabilityPolicy, QoSProfile

    from msg_adapters import transform_to_matrix
    from vrhcf_core.sim.rig import Rig

    player, publications = _play(ros, lidar_bag, rate=4.0, start_offset_s=0.15)
    try:
        player.play()
        # A subscriber that comes after playback still gets the latched extrinsic.
        received = []
        ros.node.create_subscription(TransformStamped, EXTRINSIC_TOPIC, received.append,
                                     QoSProfile(depth=5,
                                                durability=DurabilityPolicy.TRANSIENT_LOCAL))
        assert bs.wait_for(lambda: len(received) >= 1, 10.0)
        assert np.allclose(transform_to_matrix(received[0]), Rig().T_lidar_camera, atol=1e-6)
    finally:
        player.close()
    # Published first, although logged before the offset.
    assert EXTRINSIC_TOPIC in [p[0] for p in publications[:2]]
    try:
        import tf2_msgs.msg  # noqa: F401
    except ImportError:  # the PyPI wheels: /tf_static is reported, not silently dropped
        assert 'not importable' in player.stats.skipped_topics[TF_STATIC_TOPIC]
    else:
        assert TF_STATIC_TOPIC in [p[0] for p in publications[:2]]


def test_player_loop_and_clock(ros, tmp_path):
    from rosgraph_msgs.msg import Clock

    bag = bs.write_synthetic_bag(tmp_path / 'bag', frames=4)
    clocks = []
    ros.node.create_subscription(Clock, '/clock', clocks.append, 10)
    player, publications = _play(ros, bag, rate=4.0, loop=True, clock_hz=50.0,
                                 topics=[bs.SOURCE_TOPIC])
    stop = threading.Event()

    def watch():
        bs.wait_for(lambda: stop.is_set()
                    or sum(1 for p in publications if p[0] == bs.SOURCE_TOPIC) >= 10, 60.0)
        stop.set()

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        stats = player.play(stop)
    finally:
        stop.set()
        watcher.join()
        player.close()
    stamps = [header_from_cdr(p[2])[0] for p in publications]
    assert stats.loops >= 2
    assert stamps[:8] == stamps[:4] * 2  # the bag starts over: stamps jump back
    assert bs.wait_for(lambda: len(clocks) > 5, 5.0)
    times = [stamp_to_nanoseconds(c.clock) for c in clocks]
    assert min(times) >= bs.START_NS - 1000 and max(times) <= bs.START_NS + 400_000_000
    assert any(b < a for a, b in zip(times, times[1:]))  # /clock jumps back on the loop too


def test_player_reports_incompatible_qos(ros, tmp_path):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    bag = bs.write_synthetic_bag(tmp_path / 'bag', frames=2, reliable=False)
    player, _ = _play(ros, bag, rate=4.0, topics=[bs.SOURCE_TOPIC])
    try:
        assert player.topics[bs.SOURCE_TOPIC][2].reliability == ReliabilityPolicy.BEST_EFFORT
        ros.node.create_subscription(PointCloud2, bs.SOURCE_TOPIC, lambda msg: None,
                                     QoSProfile(depth=5,
                                                reliability=ReliabilityPolicy.RELIABLE))
        assert bs.wait_for(lambda: player.stats.incompatible_qos[bs.SOURCE_TOPIC] > 0, 10.0)
    finally:
        player.close()


def test_player_rejects_unknown_topics(ros, synthetic_bag):
    from vrhcf_ros.tools.bag_player import BagPlayer

    with pytest.raises(BagError, match='not in'):
        BagPlayer(ros.node, synthetic_bag, topics=['/nope'])
    with pytest.raises(ValueError, match='rate'):
        BagPlayer(ros.node, synthetic_bag, rate=0.0)


@pytest.mark.slow
def test_round_trip_make_bag_play_bag_record(ros, tmp_path):
    """make_bag -> play_bag (the console tool, a separate process) -> raw recording written
    with rosbags: the recorded bag holds the same payloads."""
    from geometry_msgs.msg import TransformStamped
    from sensor_msgs.msg import PointCloud2

    spec = SimBagSpec(frames=6, seed=9, width=96, height=72, lidar='vlp16')
    original = write_sim_bag(tmp_path / 'made', spec).path
    types = {CAMERA_TOPIC: 'sensor_msgs/msg/PointCloud2',
             LIDAR_TOPIC: 'sensor_msgs/msg/PointCloud2',
             EXTRINSIC_TOPIC: 'geometry_msgs/msg/TransformStamped'}
    recorder = bs.RawRecorder(ros.node, {CAMERA_TOPIC: PointCloud2, LIDAR_TOPIC: PointCloud2,
                                         EXTRINSIC_TOPIC: TransformStamped})
    command = [sys.executable, '-c', 'import sys; from vrhcf_ros.tools.bag_player import '
               'play_bag_main; sys.exit(play_bag_main())', str(original), '--rate', '2',
               '--topics', *types, '--wait-for-subscribers', '60', '--delay', '0.5']
    result = subprocess.run(command, capture_output=True, text=True, env=_env(), timeout=120)
    assert result.returncode == 0, result.stderr
    expected = bs.bag_payloads(original, list(types))
    assert bs.wait_for(lambda: all(recorder.count(t) == len(expected[t]) for t in types),
                       10.0), ({t: recorder.count(t) for t in types}, result.stderr)
    recorded = tmp_path / 'recorded'
    recorder.write_bag(recorded, types)
    assert bs.bag_payloads(recorded) == expected


def test_play_bag_cli_errors(tmp_path):
    base = [sys.executable, '-c', 'import sys; from vrhcf_ros.tools.bag_player import '
            'play_bag_main; sys.exit(play_bag_main())']
    missing = subprocess.run(base + [str(tmp_path / 'missing')], capture_output=True,
                             text=True, env=_env(), timeout=60)
    assert missing.returncode == 2 and 'no such bag' in missing.stderr
    bad = subprocess.run(base + [str(tmp_path), '--remap', 'nonsense'], capture_output=True,
                         text=True, env=_env(), timeout=60)
    assert bad.returncode == 2 and 'FROM:=TO' in bad.stderr
