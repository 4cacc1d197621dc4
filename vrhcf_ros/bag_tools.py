"""Bag tools: `make_bag` records the simulated rig, `play_bag` replays any rosbag2 bag.

make_bag (no ROS needed: rosbags + numpy + the simulator) writes what a real robot recording
of the two sensors holds:

- the depth camera on ``/camera/depth/points``: an organized PointCloud2 (height x width, NaN
  where there is no depth, x y z + packed rgb float32, frame ``camera_depth_optical_frame``);
- kinect-lidar: the LiDAR on ``/velodyne_points`` (x y z intensity float32, ring uint16, time
  float32 at the velodyne driver's packed offsets, frame ``velodyne``); the ground-truth
  extrinsic T_lidar_camera on ``/ground_truth/extrinsic`` (TransformStamped velodyne <-
  camera_depth_optical_frame: exactly what the registration node should publish for source =
  camera, target = LiDAR);
- kinect-sfm: an SfM-like reconstruction of the room on ``/sfm/points`` (frame ``map``,
  republished at 2 Hz so it pairs with camera frames) and the camera's ground-truth pose
  T_map_camera per camera frame on ``/ground_truth/camera_pose``;
- ``/tf_static`` (tf2_msgs/TFMessage, transient local) with base_link -> sensor transforms.

Header stamps come from the simulation clock, starting at a realistic epoch; the log (receive)
time is the stamp plus the driver's delay (a LiDAR scan is stamped at the start of its
revolution and arrives after it). QoS offers are recorded per topic like `ros2 bag record`
does, and custom_data names the source, target and ground-truth topics. Same arguments, same
bag.

play_bag publishes the serialized messages of a bag (folder or .mcap / .db3 file, any
compression rosbags reads) with their recorded timing scaled by ``--rate``, through publishers
of the recorded message types (no re-encoding), with the QoS recorded in the metadata; see
`BagPlayer`.
"""
from __future__ import annotations

import argparse
from collections import Counter
from dataclasses import asdict, dataclass, field
import heapq
import importlib
import json
import logging
import math
from pathlib import Path
import shutil
import sys
import threading
import time
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from msg_adapters.pointcloud2 import FLOAT32, UINT16, pack_rgb
from msg_adapters.transforms import matrix_to_quaternion
from vrhcf_core.eval.bag_dataset import (
    CUSTOM_GT_TOPIC,
    CUSTOM_SCENARIO,
    CUSTOM_SOURCE_TOPIC,
    CUSTOM_TARGET_TOPIC,
    BagError,
    custom_data,
    header_from_cdr,
    open_bag,
    typestore,
)

LOGGER = logging.getLogger('vrhcf_ros.bag_tools')

SCENARIOS = ('kinect-lidar', 'kinect-sfm')
STORAGES = ('mcap', 'sqlite3')
COMPRESSIONS = ('none', 'message', 'file', 'storage')
CAMERA_TOPIC = '/camera/depth/points'
LIDAR_TOPIC = '/velodyne_points'
SFM_TOPIC = '/sfm/points'
EXTRINSIC_TOPIC = '/ground_truth/extrinsic'
CAMERA_POSE_TOPIC = '/ground_truth/camera_pose'
TF_STATIC_TOPIC = '/tf_static'
FRAMES = {'base': 'base_link', 'camera': 'camera_depth_optical_frame', 'lidar': 'velodyne',
          'map': 'map'}
DEFAULT_START_TIME_S = 1_714_000_000.0  # 2024-04-24 23:06:40 UTC
# Delay from the stamp to the recorder receiving the message: the camera driver's pipeline;
# the LiDAR revolution (stamped at its start, 10 Hz) plus its driver.
CAMERA_DELAY_S = 0.025
LIDAR_DELAY_S = 0.105
SFM_DELAY_S = 0.01
GT_PERIOD_S = 1.0
_NS_PER_S = 1_000_000_000
# rmw's "infinite" duration, as `ros2 bag record` writes it into offered_qos_profiles.
_INFINITE = (9223372036, 854775807)


# ------------------------------------------------------------------ make_bag


@dataclass(frozen=True)
class SimBagSpec:
    """What `write_sim_bag` simulates; equal specs give equal bags.

    frames: target-sensor frames (LiDAR scans, or SfM map messages); the bag lasts
    frames / target_rate_hz seconds and the camera records at camera_rate_hz throughout.
    """

    scenario: str = 'kinect-lidar'
    frames: int = 20
    seed: int = 0
    width: int = 320
    height: int = 240
    lidar: str = 'hdl32'
    camera_rate_hz: float = 15.0
    target_rate_hz: float = 0.0  # 0: 10 Hz LiDAR, 2 Hz SfM map
    start_time_s: float = DEFAULT_START_TIME_S
    sensor_qos: str = 'reliable'  # offered QoS of the cloud topics: reliable | best_effort
    sfm_voxel_m: float = 0.03

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ValueError(f'scenario must be one of {SCENARIOS}, got {self.scenario!r}')
        if self.frames < 1:
            raise ValueError(f'frames must be >= 1, got {self.frames}')
        if self.width < 2 or self.height < 2:
            raise ValueError(f'width x height must be at least 2 x 2, got {self.width} x '
                             f'{self.height}')
        if not self.camera_rate_hz > 0.0 or self.target_rate_hz < 0.0:
            raise ValueError('camera_rate_hz must be > 0 and target_rate_hz >= 0')
        if self.sensor_qos not in ('reliable', 'best_effort'):
            raise ValueError(f"sensor_qos must be 'reliable' or 'best_effort', got "
                             f'{self.sensor_qos!r}')
        if not 0.0 < self.start_time_s < 2**31 - 3600:
            raise ValueError(f'start_time_s must be a positive epoch in seconds, got '
                             f'{self.start_time_s}')

    @property
    def effective_target_rate_hz(self) -> float:
        if self.target_rate_hz > 0.0:
            return self.target_rate_hz
        return 10.0 if self.scenario == 'kinect-lidar' else 2.0

    @property
    def duration_s(self) -> float:
        return self.frames / self.effective_target_rate_hz

    @property
    def topics(self) -> Dict[str, str]:
        """{'source', 'target', 'gt'} -> topic."""
        if self.scenario == 'kinect-lidar':
            return {'source': CAMERA_TOPIC, 'target': LIDAR_TOPIC, 'gt': EXTRINSIC_TOPIC}
        return {'source': CAMERA_TOPIC, 'target': SFM_TOPIC, 'gt': CAMERA_POSE_TOPIC}


@dataclass
class SimBagSummary:
    """What a written bag holds: path, spec, message counts per topic, the ground truth."""

    path: Path
    spec: SimBagSpec
    counts: Dict[str, int]
    T_lidar_camera: Optional[np.ndarray]  # kinect-lidar: the constant extrinsic
    topics: Dict[str, str]


def _qos(*, reliable: bool = True, transient_local: bool = False, depth: int = 10):
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    infinite = QosTime(*_INFINITE)
    return Qos(QosHistory.KEEP_LAST, depth,
               QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
               infinite, infinite, QosLiveliness.AUTOMATIC, infinite, False)


class _Messages:
    """Builds rosbags messages and serializes them to CDR (the bytes `ros2 bag` stores)."""

    def __init__(self) -> None:
        self.store = typestore()
        self.types = self.store.types

    def serialize(self, msg: Any) -> bytes:
        return bytes(self.store.serialize_cdr(msg, msg.__msgtype__))

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        time_msg = self.types['builtin_interfaces/msg/Time'](sec=int(stamp_ns // _NS_PER_S),
                                                             nanosec=int(stamp_ns % _NS_PER_S))
        return self.types['std_msgs/msg/Header'](stamp=time_msg, frame_id=frame_id)

    def pointcloud2(self, stamp_ns: int, frame_id: str, height: int, width: int,
                    columns: Sequence[Tuple[str, np.ndarray, int, int]], point_step: int,
                    is_dense: bool) -> Any:
        """columns: (name, (N,) values, PointField datatype, byte offset)."""
        PointField = self.types['sensor_msgs/msg/PointField']
        dtype = np.dtype({'names': [c[0] for c in columns],
                          'formats': [c[1].dtype.newbyteorder('<') for c in columns],
                          'offsets': [c[3] for c in columns], 'itemsize': point_step})
        record = np.zeros(height * width, dtype=dtype)  # (N,) padding bytes stay zero
        for name, values, _, _ in columns:
            record[name] = values
        fields = [PointField(name=name, offset=offset, datatype=datatype, count=1)
                  for name, _, datatype, offset in columns]
        return self.types['sensor_msgs/msg/PointCloud2'](
            header=self.header(stamp_ns, frame_id), height=height, width=width, fields=fields,
            is_bigendian=False, point_step=point_step, row_step=point_step * width,
            data=record.view(np.uint8), is_dense=is_dense)

    def transform_stamped(self, T: np.ndarray, parent: str, child: str, stamp_ns: int) -> Any:
        types = self.types
        qx, qy, qz, qw = (float(v) for v in matrix_to_quaternion(np.asarray(T)[:3, :3]))
        tx, ty, tz = (float(v) for v in np.asarray(T)[:3, 3])
        return types['geometry_msgs/msg/TransformStamped'](
            header=self.header(stamp_ns, parent), child_frame_id=child,
            transform=types['geometry_msgs/msg/Transform'](
                translation=types['geometry_msgs/msg/Vector3'](x=tx, y=ty, z=tz),
                rotation=types['geometry_msgs/msg/Quaternion'](x=qx, y=qy, z=qz, w=qw)))

    def tf_message(self, transforms: List[Any]) -> Any:
        return self.types['tf2_msgs/msg/TFMessage'](transforms=transforms)


def _xyz_columns(points: np.ndarray) -> List[Tuple[str, np.ndarray, int, int]]:
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)  # (N, 3)
    return [(axis, points[:, k], FLOAT32, 4 * k) for k, axis in enumerate('xyz')]


def camera_cloud(messages: _Messages, frame: Any, stamp_ns: int, frame_id: str) -> Any:
    """Organized (H, W) x y z rgb cloud of a DepthFrame, NaN where there is no depth."""
    H, W = frame.points.shape[:2]
    rgb = pack_rgb(frame.rgb.reshape(-1, 3))  # (H * W,) float32
    columns = _xyz_columns(frame.points) + [('rgb', rgb, FLOAT32, 12)]
    return messages.pointcloud2(stamp_ns, frame_id, H, W, columns, 16, is_dense=False)


def lidar_cloud(messages: _Messages, scan: Any, stamp_ns: int, frame_id: str) -> Any:
    """Unorganized x y z intensity ring time cloud at the velodyne driver's offsets."""
    columns = _xyz_columns(scan.points) + [
        ('intensity', scan.intensity.astype(np.float32), FLOAT32, 12),
        ('ring', scan.ring.astype(np.uint16), UINT16, 16),
        ('time', scan.time_offset_s.astype(np.float32), FLOAT32, 18)]
    return messages.pointcloud2(stamp_ns, frame_id, 1, len(scan.points), columns, 22,
                                is_dense=True)


def colored_cloud(messages: _Messages, points: np.ndarray, colors: np.ndarray, stamp_ns: int,
                  frame_id: str) -> Any:
    """Unorganized x y z rgb cloud."""
    columns = _xyz_columns(points) + [('rgb', pack_rgb(colors), FLOAT32, 12)]
    return messages.pointcloud2(stamp_ns, frame_id, 1, len(points), columns, 16, is_dense=True)


def _sfm_map(scene: Any, trajectory: Any, spec: SimBagSpec) -> Tuple[np.ndarray, np.ndarray]:
    """(points (N, 3), colors (N, 3) uint8) of an SfM reconstruction of the whole room, from
    24 views along the robot loop looking out at random headings."""
    from vrhcf_core.sim.pairs import voxel_downsample
    from vrhcf_core.sim.rig import look_at
    from vrhcf_core.sim.sensors import SfmReconstruction

    rng = np.random.default_rng(np.random.SeedSequence([int(spec.seed), 0x5F3]))
    views = []
    for k in range(24):
        base = trajectory.pose_at_distance(trajectory.length_m * k / 24)
        eye = base[:3, 3] + np.array([0.0, 0.0, rng.uniform(1.1, 1.7)])
        yaw = rng.uniform(-math.pi, math.pi)
        views.append(look_at(eye, eye + np.array([math.cos(yaw), math.sin(yaw), -0.35])))
    cloud = SfmReconstruction().capture(scene, views, rng)
    points, colors = voxel_downsample(cloud.points, spec.sfm_voxel_m, cloud.colors)
    return points, colors


class _OrderedWriter:
    """Writes messages in log-time order although they are produced in stamp order.

    A message is produced at its stamp and logged at most `max_delay` later, so everything
    logged before the current stamp can be written safely.
    """

    def __init__(self, writer: Any) -> None:
        self._writer = writer
        self._heap: List[Tuple[int, int, Any, bytes]] = []
        self._sequence = 0
        self.counts: Counter = Counter()

    def add(self, connection: Any, log_ns: int, data: bytes) -> None:
        heapq.heappush(self._heap, (int(log_ns), self._sequence, connection, data))
        self._sequence += 1

    def flush(self, until_ns: Optional[int] = None) -> None:
        while self._heap and (until_ns is None or self._heap[0][0] <= until_ns):
            log_ns, _, connection, data = heapq.heappop(self._heap)
            self._writer.write(connection, log_ns, data)
            self.counts[connection.topic] += 1


def write_sim_bag(output: str | Path, spec: SimBagSpec, *, storage: str = 'mcap',
                  compression: str = 'none', progress: Optional[Callable[[str], None]] = None
                  ) -> SimBagSummary:
    """Simulate `spec` and write it as a rosbag2 bag at `output` (must not exist yet).

    storage: 'mcap' | 'sqlite3'; compression: 'none' | 'message' | 'file' (zstd, as
    `ros2 bag record --compression-mode`) | 'storage' (MCAP chunk compression, mcap only).
    """
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    from vrhcf_core.sim.rig import Rig, Trajectory, rig_sequence
    from vrhcf_core.sim.scene import make_scene
    from vrhcf_core.sim.sensors import DepthCamera, SpinningLidar

    if storage not in STORAGES:
        raise ValueError(f'storage must be one of {STORAGES}, got {storage!r}')
    if compression not in COMPRESSIONS:
        raise ValueError(f'compression must be one of {COMPRESSIONS}, got {compression!r}')
    if compression == 'storage' and storage != 'mcap':
        raise ValueError("compression 'storage' (chunk compression) needs storage 'mcap'")
    output = Path(output)
    if output.exists():
        raise FileExistsError(f'{output} exists already; choose a new path or remove it')

    scene = make_scene(spec.seed)
    trajectory = Trajectory.from_scene(scene)
    rig = Rig(camera=DepthCamera(width=spec.width, height=spec.height),
              lidar=SpinningLidar.preset(spec.lidar))
    messages = _Messages()
    start_ns = int(round(spec.start_time_s * _NS_PER_S))
    sensor_qos = _qos(reliable=spec.sensor_qos == 'reliable', depth=10)
    latched = _qos(reliable=True, transient_local=True, depth=1)
    topics = spec.topics
    T_lidar_camera = rig.T_lidar_camera if spec.scenario == 'kinect-lidar' else None

    writer = Writer(output, version=9, storage_plugin=(
        StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3))
    if compression != 'none':
        writer.set_compression(getattr(CompressionMode, compression.upper()),
                               CompressionFormat.ZSTD)
    writer.set_custom_data(CUSTOM_SCENARIO, spec.scenario)
    writer.set_custom_data(CUSTOM_SOURCE_TOPIC, topics['source'])
    writer.set_custom_data(CUSTOM_TARGET_TOPIC, topics['target'])
    writer.set_custom_data(CUSTOM_GT_TOPIC, topics['gt'])
    writer.set_custom_data('vrhcf.make_bag', json.dumps(asdict(spec), sort_keys=True))
    store = messages.store

    def connection(topic: str, msgtype: str, qos: Any) -> Any:
        return writer.add_connection(topic, msgtype, typestore=store,
                                     offered_qos_profiles=[qos])

    with writer:
        camera_conn = connection(CAMERA_TOPIC, 'sensor_msgs/msg/PointCloud2', sensor_qos)
        tf_conn = connection(TF_STATIC_TOPIC, 'tf2_msgs/msg/TFMessage',
                             _qos(reliable=True, transient_local=True, depth=1))
        ordered = _OrderedWriter(writer)
        statics = [messages.transform_stamped(rig.T_base_camera, FRAMES['base'],
                                              FRAMES['camera'], start_ns)]
        if spec.scenario == 'kinect-lidar':
            lidar_conn = connection(LIDAR_TOPIC, 'sensor_msgs/msg/PointCloud2', sensor_qos)
            gt_conn = connection(EXTRINSIC_TOPIC, 'geometry_msgs/msg/TransformStamped', latched)
            statics.append(messages.transform_stamped(rig.T_base_lidar, FRAMES['base'],
                                                      FRAMES['lidar'], start_ns))
        else:
            sfm_conn = connection(SFM_TOPIC, 'sensor_msgs/msg/PointCloud2', sensor_qos)
            gt_conn = connection(CAMERA_POSE_TOPIC, 'geometry_msgs/msg/TransformStamped',
                                 _qos(reliable=True, depth=100))
        ordered.add(tf_conn, start_ns, messages.serialize(messages.tf_message(statics)))

        duration_s = spec.duration_s
        if spec.scenario == 'kinect-lidar':
            for k in range(int(math.ceil(duration_s / GT_PERIOD_S))):
                stamp_ns = start_ns + k * int(GT_PERIOD_S * _NS_PER_S)
                ordered.add(gt_conn, stamp_ns, messages.serialize(messages.transform_stamped(
                    T_lidar_camera, FRAMES['lidar'], FRAMES['camera'], stamp_ns)))
            frames = rig_sequence(scene, duration_s=duration_s, rig=rig, trajectory=trajectory,
                                  camera_rate_hz=spec.camera_rate_hz,
                                  lidar_rate_hz=spec.effective_target_rate_hz, seed=spec.seed)
        else:
            sfm_points, sfm_colors = _sfm_map(scene, trajectory, spec)
            frames = _camera_frames(scene, trajectory, rig, spec)
            rate = spec.effective_target_rate_hz
            for k in range(spec.frames):
                stamp_ns = start_ns + int(round(k / rate * _NS_PER_S))
                ordered.add(sfm_conn, stamp_ns + int(SFM_DELAY_S * _NS_PER_S),
                            messages.serialize(colored_cloud(messages, sfm_points, sfm_colors,
                                                             stamp_ns, FRAMES['map'])))
        produced = 0
        for frame in frames:
            stamp_ns = start_ns + int(round(frame.stamp_s * _NS_PER_S))
            ordered.flush(stamp_ns)
            if frame.sensor == 'camera':
                msg = camera_cloud(messages, frame.data, stamp_ns, FRAMES['camera'])
                ordered.add(camera_conn, stamp_ns + int(CAMERA_DELAY_S * _NS_PER_S),
                            messages.serialize(msg))
                if spec.scenario == 'kinect-sfm':
                    ordered.add(gt_conn, stamp_ns, messages.serialize(
                        messages.transform_stamped(frame.T_world_sensor, FRAMES['map'],
                                                   FRAMES['camera'], stamp_ns)))
            else:
                msg = lidar_cloud(messages, frame.data, stamp_ns, FRAMES['lidar'])
                ordered.add(lidar_conn, stamp_ns + int(LIDAR_DELAY_S * _NS_PER_S),
                            messages.serialize(msg))
            produced += 1
            if progress is not None and produced % 25 == 0:
                progress(f'{produced} sensor frames, t = {frame.stamp_s:.2f} / {duration_s:.2f} s')
        ordered.flush()
    return SimBagSummary(path=output, spec=spec, counts=dict(ordered.counts),
                         T_lidar_camera=T_lidar_camera, topics=topics)


@dataclass(eq=False)
class _CameraFrame:
    sensor: str
    stamp_s: float
    T_world_sensor: np.ndarray
    data: Any


def _camera_frames(scene: Any, trajectory: Any, rig: Any, spec: SimBagSpec):
    """The camera frames of the rig over the bag (same per-frame seeding as rig_sequence)."""
    count = int(math.ceil(spec.duration_s * spec.camera_rate_hz))
    for k in range(count):
        t = k / spec.camera_rate_hz
        if t >= spec.duration_s:
            break
        rng = np.random.default_rng(np.random.SeedSequence([int(spec.seed), 0, k]))
        T_world_camera = trajectory.pose_at(t) @ rig.T_base_camera
        yield _CameraFrame('camera', t, T_world_camera,
                           rig.camera.capture(scene, T_world_camera, rng))


def make_bag_main(argv: Optional[List[str]] = None) -> int:
    """`make_bag`: write a simulated two-sensor recording (see the module docstring)."""
    parser = argparse.ArgumentParser(
        prog='make_bag', description='Record the simulated depth camera + LiDAR (or SfM) rig '
        'into a rosbag2 bag with ground truth.')
    parser.add_argument('--scenario', choices=SCENARIOS, default='kinect-lidar')
    parser.add_argument('--frames', type=int, default=20,
                        help='target-sensor frames (LiDAR scans at 10 Hz / SfM maps at 2 Hz); '
                        'the camera records at 15 Hz meanwhile')
    parser.add_argument('--seed', type=int, default=0, help='room and noise seed')
    parser.add_argument('--output', required=True, help='bag folder to create')
    parser.add_argument('--storage', choices=STORAGES, default='mcap')
    parser.add_argument('--compression', choices=COMPRESSIONS, default='none',
                        help='zstd compression: per message, whole file, or MCAP chunks')
    parser.add_argument('--width', type=int, default=320, help='depth image width (px)')
    parser.add_argument('--height', type=int, default=240, help='depth image height (px)')
    parser.add_argument('--lidar', default='hdl32', choices=('vlp16', 'hdl32', 'os64', 'os128'))
    parser.add_argument('--camera-rate', type=float, default=15.0, help='Hz')
    parser.add_argument('--target-rate', type=float, default=0.0,
                        help='Hz of the LiDAR / SfM map; 0 = 10 / 2')
    parser.add_argument('--start-time', type=float, default=DEFAULT_START_TIME_S,
                        help='epoch (s) of the first stamp')
    parser.add_argument('--sensor-qos', choices=('reliable', 'best_effort'), default='reliable',
                        help='QoS the cloud publishers offered (recorded in the metadata)')
    parser.add_argument('--overwrite', action='store_true', help='replace an existing bag')
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format='make_bag: %(message)s')
    try:
        spec = SimBagSpec(scenario=args.scenario, frames=args.frames, seed=args.seed,
                          width=args.width, height=args.height, lidar=args.lidar,
                          camera_rate_hz=args.camera_rate, target_rate_hz=args.target_rate,
                          start_time_s=args.start_time, sensor_qos=args.sensor_qos)
        output = Path(args.output)
        if args.overwrite and output.exists():
            shutil.rmtree(output) if output.is_dir() else output.unlink()
        started = time.monotonic()
        summary = write_sim_bag(output, spec, storage=args.storage,
                                compression=args.compression, progress=LOGGER.info)
    except (ValueError, FileExistsError, OSError) as error:
        print(f'make_bag: error: {error}', file=sys.stderr)
        return 2
    counts = ', '.join(f'{topic} {count}' for topic, count in sorted(summary.counts.items()))
    LOGGER.info('wrote %s (%s, %.1f s of data) in %.1f s: %s', summary.path, args.storage,
                spec.duration_s, time.monotonic() - started, counts)
    return 0


# ------------------------------------------------------------------ play_bag


def import_message_type(msgtype: str) -> Any:
    """The Python class of a ROS 2 message type name such as 'sensor_msgs/msg/PointCloud2'."""
    parts = msgtype.split('/')
    if len(parts) != 3 or parts[1] != 'msg':
        raise BagError(f'{msgtype!r} is not a ROS 2 message type name (package/msg/Name)')
    try:
        module = importlib.import_module(f'{parts[0]}.msg')
        return getattr(module, parts[2])
    except (ImportError, AttributeError) as error:
        raise BagError(f'message type {msgtype} is not importable here ({error})') from None


def qos_from_offers(offers: Sequence[Any], *, message_count: int = 0) -> Any:
    """rclpy QoSProfile for replaying a topic recorded with these offered QoS profiles.

    Like rosbag2's player: reliability and durability as recorded when every offer agrees
    (reliable and volatile otherwise, which every subscriber can match); history KEEP_LAST
    with a depth of at least 10 - for a transient-local topic deep enough to hold every
    recorded message (capped at 1000), so a late subscriber gets all of /tf_static. No
    recorded offer (old bags) gives reliable, volatile, depth 10.
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    reliabilities = {getattr(q.reliability, 'name', str(q.reliability)) for q in offers}
    durabilities = {getattr(q.durability, 'name', str(q.durability)) for q in offers}
    reliability = (ReliabilityPolicy.BEST_EFFORT if reliabilities == {'BEST_EFFORT'}
                   else ReliabilityPolicy.RELIABLE)
    transient = durabilities == {'TRANSIENT_LOCAL'}
    depth = max([10] + [int(q.depth) for q in offers if int(q.depth) > 0])
    if transient:
        depth = max(depth, min(int(message_count), 1000))
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=reliability,
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if transient
                                  else DurabilityPolicy.VOLATILE))


def parse_remaps(items: Iterable[str]) -> Dict[str, str]:
    """{'FROM': 'TO'} from 'FROM:=TO' strings; ValueError on any other form."""
    remaps = {}
    for item in items:
        source, sep, target = item.partition(':=')
        if not sep or not source or not target:
            raise ValueError(f'remap {item!r}: expected FROM:=TO')
        remaps[source] = target
    return remaps


@dataclass
class PlaybackStats:
    """What a playback did."""

    published: Counter = field(default_factory=Counter)  # per output topic
    skipped_topics: Dict[str, str] = field(default_factory=dict)  # bag topic -> reason
    incompatible_qos: Counter = field(default_factory=Counter)  # per output topic
    loops: int = 0  # completed passes through the bag
    max_lag_s: float = 0.0  # how far behind its schedule a message was published, at worst
    wall_s: float = 0.0


@dataclass(frozen=True)
class _Topic:
    bag_topic: str
    topic: str
    msgtype: str
    qos: Any
    publisher: Any
    latched: bool


PublishHook = Callable[[str, int, bytes, float], None]


class BagPlayer:
    """Replays a bag's serialized messages through publishers of `node`.

    Timing: a message logged at t is published at start + (t - first) / rate (wall clock), so
    rate 0.5 plays at half speed. Topics: all playable topics, or `topics` (bag names);
    `remaps` renames them ({'/bag/topic': '/new/topic'}). A topic whose message type is not
    importable here (e.g. tf2_msgs with the PyPI wheels) is skipped and reported in
    `stats.skipped_topics`. `start_offset_s` skips the first seconds; messages of
    transient-local topics before the offset are still published first, so /tf_static and
    latched ground truth survive a late start. `loop` starts over at the end (stamps jump back,
    as with `ros2 bag play --loop`). `clock_hz` > 0 publishes /clock (rosgraph_msgs/Clock) with
    the bag time at that rate, for nodes with use_sim_time. `on_publish(topic, log_ns, data,
    wall_time_s)` is called after every publish. An incompatible QoS of a subscriber is logged
    and counted per topic.
    """

    def __init__(self, node: Any, bag: str | Path, *, rate: float = 1.0, loop: bool = False,
                 start_offset_s: float = 0.0, topics: Optional[Sequence[str]] = None,
                 remaps: Optional[Dict[str, str]] = None, clock_hz: float = 0.0,
                 on_publish: Optional[PublishHook] = None) -> None:
        if not rate > 0.0 or not math.isfinite(rate):
            raise ValueError(f'rate must be a positive number, got {rate}')
        if start_offset_s < 0.0:
            raise ValueError(f'start_offset_s must be >= 0, got {start_offset_s}')
        if clock_hz < 0.0:
            raise ValueError(f'clock_hz must be >= 0, got {clock_hz}')
        self.node = node
        self.bag = Path(bag)
        self.rate = float(rate)
        self.loop = loop
        self.start_offset_ns = int(round(start_offset_s * _NS_PER_S))
        self.clock_hz = float(clock_hz)
        self.on_publish = on_publish
        self.stats = PlaybackStats()
        self._lock = threading.Lock()
        self._reader = open_bag(self.bag)
        self.custom_data = custom_data(self._reader)
        remaps = dict(remaps or {})
        bag_topics = sorted({c.topic for c in self._reader.connections})
        for name in list(topics or []) + list(remaps):
            if name not in bag_topics:
                self._reader.close()
                raise BagError(f'topic {name!r} is not in {self.bag}; it has {bag_topics}')
        self._topics: Dict[str, _Topic] = {}
        self._connections = []
        try:
            self._create_publishers(topics, remaps)
        except BaseException:
            self.close()
            raise
        self._clock_publisher = None
        if self.clock_hz > 0.0:
            from rclpy.qos import QoSProfile, ReliabilityPolicy
            from rosgraph_msgs.msg import Clock

            self._clock_publisher = node.create_publisher(
                Clock, '/clock', QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))

    def _create_publishers(self, wanted: Optional[Sequence[str]],
                           remaps: Dict[str, str]) -> None:
        from rclpy.event_handler import PublisherEventCallbacks
        from rclpy.qos import DurabilityPolicy

        by_topic: Dict[str, list] = {}
        for connection in self._reader.connections:
            if wanted is None or connection.topic in wanted:
                by_topic.setdefault(connection.topic, []).append(connection)
        for bag_topic, connections in sorted(by_topic.items()):
            msgtypes = {c.msgtype for c in connections}
            if len(msgtypes) != 1:
                self.stats.skipped_topics[bag_topic] = f'several message types {msgtypes}'
                continue
            msgtype = msgtypes.pop()
            try:
                msg_class = import_message_type(msgtype)
            except BagError as error:
                self.stats.skipped_topics[bag_topic] = str(error)
                LOGGER.warning('skipping %s: %s', bag_topic, error)
                continue
            offers = [q for c in connections
                      for q in getattr(c.ext, 'offered_qos_profiles', []) or []]
            qos = qos_from_offers(offers, message_count=sum(c.msgcount for c in connections))
            topic = remaps.get(bag_topic, bag_topic)
            events = PublisherEventCallbacks(
                incompatible_qos=lambda info, topic=topic: self._on_incompatible_qos(topic, info))
            publisher = self.node.create_publisher(msg_class, topic, qos, event_callbacks=events)
            self._topics[bag_topic] = _Topic(
                bag_topic, topic, msgtype, qos, publisher,
                qos.durability == DurabilityPolicy.TRANSIENT_LOCAL)
            self._connections.extend(connections)
        if not self._topics:
            raise BagError(f'{self.bag}: no playable topic (skipped: {self.stats.skipped_topics})')

    def _on_incompatible_qos(self, topic: str, info: Any) -> None:
        with self._lock:
            self.stats.incompatible_qos[topic] += 1
        policy = getattr(info, 'last_policy_kind', '?')
        LOGGER.warning('a subscriber of %s requests QoS incompatible with the recorded offer '
                       '(%s): it receives nothing', topic, getattr(policy, 'name', policy))

    @property
    def topics(self) -> Dict[str, Tuple[str, str, Any]]:
        """{bag topic: (published topic, message type, QoSProfile)} of the played topics."""
        return {t.bag_topic: (t.topic, t.msgtype, t.qos) for t in self._topics.values()}

    @property
    def start_ns(self) -> int:
        """Log time (ns) where playback starts (the bag's first message + start offset)."""
        return int(self._reader.start_time) + self.start_offset_ns

    @property
    def duration_s(self) -> float:
        """Wall time of one pass at this rate (s)."""
        span = max(int(self._reader.end_time) - self.start_ns, 0)
        return span / _NS_PER_S / self.rate

    def wait_for_subscribers(self, topics: Optional[Sequence[str]] = None, *, count: int = 1,
                             timeout_s: float = 10.0) -> bool:
        """Wait until each of `topics` (published names; default all) has `count`
        subscribers; False on timeout."""
        wanted = [t for t in self._topics.values() if topics is None or t.topic in topics]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(t.publisher.get_subscription_count() >= count for t in wanted):
                return True
            time.sleep(0.05)
        return all(t.publisher.get_subscription_count() >= count for t in wanted)

    def play(self, stop: Optional[threading.Event] = None) -> PlaybackStats:
        """Play (and loop) until the end or until `stop` is set; returns the stats."""
        stop = stop or threading.Event()
        started = time.monotonic()
        clock_stop = threading.Event()
        clock_state = {'t0': time.monotonic(), 'bag_ns': self.start_ns}
        clock_thread = None
        if self._clock_publisher is not None:
            self._publish_clock(self.start_ns)
            clock_thread = threading.Thread(target=self._clock_loop,
                                            args=(clock_state, clock_stop, stop), daemon=True)
            clock_thread.start()
        try:
            if self.start_offset_ns > 0:
                self._publish_latched_before(self.start_ns)
            while not stop.is_set():
                t0 = time.monotonic()
                with self._lock:
                    clock_state.update(t0=t0, bag_ns=self.start_ns)
                for connection, log_ns, data in self._reader.messages(
                        connections=self._connections, start=self.start_ns):
                    if not self.node.context.ok():  # SIGINT / SIGTERM shut ROS down
                        stop.set()
                        break
                    due = t0 + (log_ns - self.start_ns) / _NS_PER_S / self.rate
                    delay = due - time.monotonic()
                    if delay > 0.0 and stop.wait(delay):
                        break
                    self._publish(self._topics[connection.topic], log_ns, data,
                                  max(-delay, 0.0))
                if stop.is_set():
                    break
                self.stats.loops += 1
                if not self.loop:
                    break
        finally:
            clock_stop.set()
            if clock_thread is not None:
                clock_thread.join(1.0)
            self.stats.wall_s = time.monotonic() - started
        return self.stats

    def wait_for_acked(self, timeout_s: float = 5.0) -> bool:
        """Wait until reliable subscribers acknowledged everything published (so exiting
        right after playback loses nothing in flight); False on timeout."""
        from rclpy.duration import Duration

        deadline = time.monotonic() + timeout_s
        acked = True
        for topic in self._topics.values():
            left = max(deadline - time.monotonic(), 0.0)
            acked &= bool(topic.publisher.wait_for_all_acked(Duration(seconds=left)))
        return acked

    def _publish(self, topic: _Topic, log_ns: int, data: Any, lag_s: float) -> None:
        payload = data if isinstance(data, bytes) else bytes(data)
        topic.publisher.publish(payload)
        with self._lock:
            self.stats.published[topic.topic] += 1
            self.stats.max_lag_s = max(self.stats.max_lag_s, lag_s)
        if self.on_publish is not None:
            self.on_publish(topic.topic, int(log_ns), payload, time.time())

    def _publish_latched_before(self, start_ns: int) -> None:
        latched = [c for c in self._connections if self._topics[c.topic].latched]
        if not latched:
            return
        kept: Dict[str, list] = {}
        for connection, log_ns, data in self._reader.messages(connections=latched,
                                                              stop=start_ns):
            topic = self._topics[connection.topic]
            bucket = kept.setdefault(topic.bag_topic, [])
            bucket.append((log_ns, data))
            del bucket[:-topic.qos.depth]
        for bag_topic, bucket in kept.items():
            for log_ns, data in bucket:
                self._publish(self._topics[bag_topic], log_ns, data, 0.0)

    def _publish_clock(self, bag_ns: int) -> None:
        from builtin_interfaces.msg import Time
        from rosgraph_msgs.msg import Clock

        msg = Clock(clock=Time(sec=int(bag_ns // _NS_PER_S), nanosec=int(bag_ns % _NS_PER_S)))
        try:
            self._clock_publisher.publish(msg)
        except Exception as error:  # the context may go down under a signal
            LOGGER.debug('cannot publish /clock: %r', error)

    def _clock_loop(self, state: Dict[str, Any], clock_stop: threading.Event,
                    stop: threading.Event) -> None:
        period = 1.0 / self.clock_hz
        end_ns = int(self._reader.end_time)
        while not clock_stop.wait(period) and not stop.is_set():
            with self._lock:
                t0, base_ns = state['t0'], state['bag_ns']
            bag_ns = base_ns + int((time.monotonic() - t0) * self.rate * _NS_PER_S)
            self._publish_clock(min(bag_ns, end_ns))

    def close(self) -> None:
        """Close the bag and destroy the publishers."""
        for topic in self._topics.values():
            self.node.destroy_publisher(topic.publisher)
        self._topics = {}
        if self._clock_publisher is not None:
            self.node.destroy_publisher(self._clock_publisher)
            self._clock_publisher = None
        self._reader.close()


def source_stamp_of(data: bytes) -> Optional[int]:
    """Header stamp (ns) of a serialized Header-first message, None for other messages."""
    try:
        return header_from_cdr(data)[0]
    except BagError:
        return None


def split_ros_args(argv: Sequence[str]) -> Tuple[List[str], List[str]]:
    """(our arguments, ROS arguments): the ROS ones run from --ros-args to a lone '--'.

    Done by hand because rclpy's remove_ros_args also strips bare FROM:=TO words, which are
    our --remap values.
    """
    own, ros, inside = [], [], False
    for arg in argv:
        if arg == '--ros-args':
            inside = True
            ros.append(arg)
        elif inside and arg == '--':
            inside = False
        else:
            (ros if inside else own).append(arg)
    return own, ros


def play_bag_main(argv: Optional[List[str]] = None) -> int:
    """`play_bag`: replay a rosbag2 bag (see BagPlayer); ROS arguments go after --ros-args."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.node import Node

    own_args, ros_args = split_ros_args(sys.argv[1:] if argv is None else list(argv))
    parser = argparse.ArgumentParser(
        prog='play_bag', description='Replay a rosbag2 bag (sqlite3 or MCAP, compressed or '
        'not) with its recorded timing and QoS, without re-encoding the messages.')
    parser.add_argument('bag', help='bag folder, or a .mcap / .db3 file')
    parser.add_argument('--rate', type=float, default=1.0, help='playback speed factor')
    parser.add_argument('--loop', action='store_true', help='start over at the end')
    parser.add_argument('--start-offset', type=float, default=0.0,
                        help='skip the first S seconds of the bag')
    parser.add_argument('--topics', nargs='+', default=None, help='play only these topics')
    parser.add_argument('--remap', nargs='+', default=[], metavar='FROM:=TO',
                        help='publish bag topic FROM as TO')
    parser.add_argument('--clock', nargs='?', type=float, const=40.0, default=0.0,
                        metavar='HZ', help='publish /clock at HZ (default 40) for use_sim_time')
    parser.add_argument('--delay', type=float, default=0.0,
                        help='seconds to wait after creating the publishers (discovery)')
    parser.add_argument('--wait-for-subscribers', nargs='?', type=float, const=30.0,
                        default=0.0, metavar='TIMEOUT',
                        help='before playing, wait (up to TIMEOUT s, default 30) until every '
                        'played topic has a subscriber')
    parser.add_argument('--wait-acked', type=float, default=5.0, metavar='S',
                        help='at the end, wait up to S seconds for reliable subscribers to '
                        'acknowledge everything (0 = exit at once)')
    args = parser.parse_args(own_args)
    logging.basicConfig(level=logging.INFO, format='play_bag: %(message)s')
    try:
        remaps = parse_remaps(args.remap)
    except ValueError as error:
        print(f'play_bag: error: {error}', file=sys.stderr)
        return 2

    rclpy.init(args=['play_bag', *ros_args])
    node = None
    player = None
    executor = None
    spinner = None
    status = 0
    try:
        node = Node('vrhcf_bag_player')
        try:
            player = BagPlayer(node, args.bag, rate=args.rate, loop=args.loop,
                               start_offset_s=args.start_offset, topics=args.topics,
                               remaps=remaps, clock_hz=args.clock)
        except (BagError, ValueError) as error:
            print(f'play_bag: error: {error}', file=sys.stderr)
            return 2
        # The executor serves the publishers' QoS events while the main thread plays.
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        spinner = threading.Thread(target=_spin_quietly, args=(executor,), daemon=True)
        spinner.start()
        for bag_topic, (topic, msgtype, qos) in sorted(player.topics.items()):
            LOGGER.info('%s -> %s [%s] %s %s depth %d', bag_topic, topic, msgtype,
                        qos.reliability.name.lower(), qos.durability.name.lower(), qos.depth)
        for bag_topic, reason in sorted(player.stats.skipped_topics.items()):
            LOGGER.warning('not playing %s: %s', bag_topic, reason)
        if args.delay > 0.0:
            time.sleep(args.delay)
        if args.wait_for_subscribers > 0.0 and not player.wait_for_subscribers(
                timeout_s=args.wait_for_subscribers):
            LOGGER.warning('not every topic has a subscriber after %.0f s; playing anyway',
                           args.wait_for_subscribers)
        stats = player.play()
        if args.wait_acked > 0.0 and not player.wait_for_acked(args.wait_acked):
            LOGGER.warning('some reliable subscribers did not acknowledge every message '
                           'within %.1f s', args.wait_acked)
        LOGGER.info('published %s in %.1f s (%d passes, max lag %.3f s)',
                    dict(stats.published), stats.wall_s, stats.loops, stats.max_lag_s)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if spinner is not None:
            spinner.join(2.0)  # a thread still inside rclpy at exit aborts the process
        if player is not None:
            player.close()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status


def _spin_quietly(executor: Any) -> None:
    try:
        executor.spin()
    except Exception:  # the context went down at shutdown
        pass


if __name__ == '__main__':
    raise SystemExit(play_bag_main())
