"""PointCloud2 <-> numpy: round trips, real Kinect frames, rejection cases, no mutation."""
import array
from dataclasses import dataclass
from fractions import Fraction
import json
import math
from pathlib import Path
import struct
import subprocess
import sys
from types import SimpleNamespace

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
import numpy as np
import pytest

from msg_adapters import (
    PointCloud2Error,
    pack_rgb,
    pointcloud2_to_array,
    pointcloud2_to_xyz,
    read_layout,
    unpack_rgb,
    xyz_to_pointcloud2,
)

sensor_msgs = pytest.importorskip('sensor_msgs.msg')
PointCloud2, PointField = sensor_msgs.PointCloud2, sensor_msgs.PointField

FIXTURES = Path(__file__).resolve().parents[1] / 'fixtures'
REPO_ROOT = Path(__file__).resolve().parents[2]
STRUCT_CODES = {1: 'b', 2: 'B', 3: 'h', 4: 'H', 5: 'i', 6: 'I', 7: 'f', 8: 'd'}
SIZES = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8}
NUMPY_CODES = {1: 'i1', 2: 'u1', 3: 'i2', 4: 'u2', 5: 'i4', 6: 'u4', 7: 'f4', 8: 'f8'}
SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


# --- an independent writer and reader, one struct call per value ---------------------------

@dataclass
class Spec:
    name: str
    offset: int
    datatype: int
    count: int = 1


def pack_cloud(specs, values, height, width, point_step, row_step, big_endian, fill=0xA5):
    """Bytes of a cloud; `values[name]` is (height, width, count). Padding holds `fill`."""
    buf = bytearray([fill]) * (height * row_step)
    order = '>' if big_endian else '<'
    for r in range(height):
        for c in range(width):
            base = r * row_step + c * point_step
            for f in specs:
                code = order + STRUCT_CODES[f.datatype]
                for k in range(f.count):
                    value = values[f.name][r, c, k]
                    value = float(value) if f.datatype >= 7 else int(value)
                    struct.pack_into(code, buf, base + f.offset + k * SIZES[f.datatype], value)
    return bytes(buf)


def reference_read_xyz(msg):
    """Reference reader modelled on sensor_msgs_py.point_cloud2.read_points(skip_nans=True).

    One struct.unpack per value, row by row using row_step. Deliberate differences, as the
    contract asks: it drops points with NaN or +-Inf in x, y or z whatever is_dense says
    (sensor_msgs_py drops NaN only and only when is_dense is False), and it reads big-endian
    data without touching the message.
    """
    data = bytes(msg.data)
    order = '>' if msg.is_bigendian else '<'
    by_name = {f.name: f for f in msg.fields}
    out = []
    for r in range(msg.height):
        for c in range(msg.width):
            base = r * msg.row_step + c * msg.point_step
            point = []
            for name in 'xyz':
                f = by_name[name]
                (value,) = struct.unpack_from(order + STRUCT_CODES[f.datatype], data,
                                              base + f.offset)
                point.append(value)
            if all(math.isfinite(v) for v in point):
                out.append(point)
    return np.array(out, dtype=np.float32).reshape(-1, 3)


def as_container(raw: bytes, kind: str):
    """The same bytes as each `data` type a message may carry."""
    if kind == 'bytes':
        return raw
    if kind == 'bytearray':
        return bytearray(raw)
    if kind == 'array':
        return array.array('B', raw)
    if kind == 'memoryview':
        return memoryview(raw)
    if kind == 'list':
        return list(raw)
    if kind == 'numpy':
        return np.frombuffer(raw, dtype=np.uint8).copy()
    raise AssertionError(kind)


def duck_message(specs, raw, height, width, point_step, row_step, big_endian, kind='bytes'):
    """A PointCloud2-like object (as rosbags produces: plain attributes, any data buffer)."""
    return SimpleNamespace(
        height=height, width=width, point_step=point_step, row_step=row_step,
        is_bigendian=big_endian, is_dense=False, data=as_container(raw, kind),
        fields=[SimpleNamespace(name=f.name, offset=f.offset, datatype=f.datatype,
                                count=f.count) for f in specs])


def rclpy_message(specs, raw, height, width, point_step, row_step, big_endian):
    msg = PointCloud2(height=height, width=width, point_step=point_step, row_step=row_step,
                      is_bigendian=big_endian, is_dense=False)
    msg.fields = [PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                  for f in specs]
    msg.data = array.array('B', raw)
    return msg


def xyz_message(points, *, row_padding=0, big_endian=False, point_step=12, datatype=7):
    """An organized (H, W) cloud from points (H, W, 3) with float32 or float64 x, y, z."""
    height, width, _ = points.shape
    size = SIZES[datatype]
    specs = [Spec(n, i * size, datatype) for i, n in enumerate('xyz')]
    point_step = max(point_step, 3 * size)
    row_step = width * point_step + row_padding
    values = {n: points[..., i:i + 1] for i, n in enumerate('xyz')}
    raw = pack_cloud(specs, values, height, width, point_step, row_step, big_endian)
    return rclpy_message(specs, raw, height, width, point_step, row_step, big_endian)


def data_bytes(msg) -> bytes:
    return bytes(msg.data)


# --- hypothesis: random layouts, paddings, endianness and data containers -----------------

@st.composite
def clouds(draw):
    specs_unplaced = [(n, draw(st.sampled_from([7, 8])), 1) for n in 'xyz']
    for i in range(draw(st.integers(0, 3))):
        specs_unplaced.append((f'f{i}', draw(st.integers(1, 8)), draw(st.integers(1, 3))))
    specs, offset = [], 0
    for name, datatype, count in draw(st.permutations(specs_unplaced)):
        offset += draw(st.integers(0, 5))  # gaps, unaligned on purpose
        specs.append(Spec(name, offset, datatype, count))
        offset += SIZES[datatype] * count
    point_step = offset + draw(st.integers(0, 7))
    height, width = draw(st.integers(1, 4)), draw(st.integers(0, 6))
    row_step = width * point_step + draw(st.integers(0, 9))
    big_endian = draw(st.booleans())
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    values = {}
    for f in specs:
        shape = (height, width, f.count)
        dtype = np.dtype(NUMPY_CODES[f.datatype])
        if dtype.kind == 'f':
            v = rng.uniform(-50.0, 50.0, shape).astype(dtype)
            special = rng.random(shape)
            v[special < 0.1] = np.nan
            v[(special >= 0.1) & (special < 0.15)] = np.inf
            v[(special >= 0.15) & (special < 0.2)] = -np.inf
        else:
            info = np.iinfo(dtype)
            v = rng.integers(info.min, info.max, shape, endpoint=True, dtype=dtype)
        values[f.name] = v
    raw = pack_cloud(specs, values, height, width, point_step, row_step, big_endian)
    kind = draw(st.sampled_from(['bytes', 'bytearray', 'array', 'memoryview', 'list', 'numpy']))
    msg = duck_message(specs, raw, height, width, point_step, row_step, big_endian, kind)
    return msg, specs, values


@SETTINGS
@given(clouds())
def test_random_layouts_match_reference_and_written_values(cloud):
    msg, specs, values = cloud
    before = data_bytes(msg)
    xyz = pointcloud2_to_xyz(msg)
    np.testing.assert_array_equal(xyz, reference_read_xyz(msg))
    assert xyz.dtype == np.float32 and xyz.shape[1] == 3
    table = pointcloud2_to_array(msg)
    assert table.shape == (msg.height * msg.width,)
    assert list(table.dtype.names) == [f.name for f in specs]
    for f in specs:
        expected = values[f.name].reshape(-1, f.count)
        got = table[f.name].reshape(-1, f.count)
        assert got.dtype.isnative
        np.testing.assert_array_equal(got, expected)
    assert data_bytes(msg) == before


@SETTINGS
@given(clouds())
def test_skip_nans_array_matches_xyz(cloud):
    msg, _, _ = cloud
    table = pointcloud2_to_array(msg, ['z', 'x', 'y'], skip_nans=True)
    assert table.dtype.names == ('z', 'x', 'y')
    xyz = np.stack([table['x'], table['y'], table['z']], axis=1).astype(np.float32)
    np.testing.assert_array_equal(xyz, pointcloud2_to_xyz(msg))


extra_dtypes = st.sampled_from(['i1', 'u1', 'i2', 'u2', 'i4', 'u4', 'f4', 'f8'])


@SETTINGS
@given(num_points=st.integers(0, 40), extras=st.lists(st.tuples(extra_dtypes, st.integers(1, 2)),
                                                      max_size=4),
       seed=st.integers(0, 2**32 - 1), stamp=st.floats(0.0, 2.0e9))
def test_write_read_round_trip(num_points, extras, seed, stamp):
    rng = np.random.default_rng(seed)
    points = rng.normal(0.0, 10.0, (num_points, 3))
    extra = {}
    for i, (code, count) in enumerate(extras):
        dtype = np.dtype(code)
        shape = (num_points,) if count == 1 else (num_points, count)
        if dtype.kind == 'f':
            extra[f'e{i}'] = rng.normal(size=shape).astype(dtype)
        else:
            info = np.iinfo(dtype)
            extra[f'e{i}'] = rng.integers(info.min, info.max, shape, endpoint=True, dtype=dtype)
    msg = xyz_to_pointcloud2(points, 'lidar', stamp, extra)
    assert (msg.height, msg.width, msg.is_bigendian) == (1, num_points, False)
    assert msg.is_dense
    assert msg.point_step % 4 == 0 and msg.row_step == msg.point_step * num_points
    assert len(msg.data) == msg.row_step
    assert [(f.name, f.offset, f.datatype) for f in msg.fields[:3]] == [
        ('x', 0, 7), ('y', 4, 7), ('z', 8, 7)]
    for f in msg.fields:
        assert f.offset % SIZES[f.datatype] == 0
        assert f.offset + SIZES[f.datatype] * f.count <= msg.point_step
    expected = points.astype(np.float32)
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg), expected)
    np.testing.assert_array_equal(reference_read_xyz(msg), expected)
    table = pointcloud2_to_array(msg)
    for name, column in extra.items():
        np.testing.assert_array_equal(table[name], column)
    total_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
    assert abs(total_ns - Fraction(stamp) * 10**9) <= Fraction(1, 2)


# --- specific layouts ----------------------------------------------------------------------

def test_organized_cloud_with_nan_keeps_row_major_order():
    points = np.arange(3 * 4 * 3, dtype=np.float32).reshape(3, 4, 3)
    points[0, 1] = np.nan
    points[2, 3, 2] = np.inf
    points[1, 0, 0] = -np.inf
    msg = xyz_message(points, row_padding=6, point_step=16)
    flat = points.reshape(-1, 3)
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg), flat[np.isfinite(flat).all(1)])
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg, skip_nans=False), flat)
    assert pointcloud2_to_array(msg).shape == (12,)


def test_is_dense_true_is_not_trusted():
    points = np.array([[[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0]]], dtype=np.float32)
    msg = xyz_message(points)
    msg.is_dense = True
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg), [[1.0, 2.0, 3.0]])


def test_float64_xyz_is_read_as_float32():
    points = np.array([[[0.1, 1e-3, 123456.789]]])
    msg = xyz_message(points, datatype=8)
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg), points.reshape(1, 3).astype('f4'))


def test_count_greater_than_one_is_ignored_for_xyz_and_read_on_request():
    specs = [Spec('x', 0, 7), Spec('y', 4, 7), Spec('z', 8, 7), Spec('normal', 12, 7, 3),
             Spec('tag', 24, 2, 4)]
    values = {'x': np.full((1, 2, 1), 1.0), 'y': np.full((1, 2, 1), 2.0),
              'z': np.full((1, 2, 1), 3.0),
              'normal': np.array([[[0.0, 0.0, 1.0], [np.nan, 0.0, 1.0]]]),
              'tag': np.array([[[1, 2, 3, 4], [5, 6, 7, 8]]])}
    raw = pack_cloud(specs, values, 1, 2, 28, 56, False)
    msg = rclpy_message(specs, raw, 1, 2, 28, 56, False)
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg), [[1, 2, 3], [1, 2, 3]])
    table = pointcloud2_to_array(msg, ['tag', 'normal'])
    assert table['tag'].shape == (2, 4) and table['normal'].shape == (2, 3)
    np.testing.assert_array_equal(table['tag'], [[1, 2, 3, 4], [5, 6, 7, 8]])
    np.testing.assert_array_equal(table['normal'][1], [np.nan, 0.0, 1.0])


def test_empty_cloud_reads_as_zero_points():
    msg = xyz_to_pointcloud2(np.zeros((0, 3)), 'map', 0.0)
    assert pointcloud2_to_xyz(msg).shape == (0, 3)
    assert pointcloud2_to_array(msg).shape == (0,)


def test_result_does_not_alias_the_message():
    msg = xyz_message(np.ones((2, 2, 3), dtype=np.float32))
    before = data_bytes(msg)
    pointcloud2_to_xyz(msg)[:] = 7.0
    pointcloud2_to_array(msg)['x'][:] = 7.0
    assert data_bytes(msg) == before


@pytest.mark.parametrize('kind', ['bytes', 'bytearray', 'array', 'memoryview', 'list', 'numpy'])
def test_big_endian_input_is_not_mutated(kind):
    points = np.array([[[1.5, -2.25, 3.0], [np.nan, 1.0, 2.0], [4.0, 5.0, 6.0]]], 'f4')
    specs = [Spec(n, 4 * i, 7) for i, n in enumerate('xyz')] + [Spec('intensity', 12, 4)]
    values = {n: points[..., i:i + 1] for i, n in enumerate('xyz')}
    values['intensity'] = np.array([[[1], [258], [65535]]])
    raw = pack_cloud(specs, values, 1, 3, 16, 50, True)
    msg = duck_message(specs, raw, 1, 3, 16, 50, True, kind)
    container = msg.data
    writeable = container.flags.writeable if kind == 'numpy' else None
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg), [[1.5, -2.25, 3.0], [4, 5, 6]])
    np.testing.assert_array_equal(pointcloud2_to_array(msg)['intensity'], [1, 258, 65535])
    assert msg.data is container and bytes(msg.data) == raw and msg.is_bigendian is True
    if kind == 'numpy':
        assert container.flags.writeable == writeable


def test_writer_extra_fields_and_packed_rgb():
    rng = np.random.default_rng(1)
    points = rng.normal(size=(5, 3))
    colors = rng.integers(0, 256, (5, 3), dtype=np.uint8)
    msg = xyz_to_pointcloud2(points, 'kinect', 3, {
        'intensity': np.arange(5, dtype=np.float32), 'rgb': pack_rgb(colors),
        'ring': np.arange(5, dtype=np.uint16)})
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ('x', 0, 7, 1), ('y', 4, 7, 1), ('z', 8, 7, 1), ('intensity', 12, 7, 1),
        ('rgb', 16, 7, 1), ('ring', 20, 4, 1)]
    assert msg.point_step == 24
    assert (msg.header.frame_id, msg.header.stamp.sec, msg.header.stamp.nanosec) == (
        'kinect', 3, 0)
    table = pointcloud2_to_array(msg)
    np.testing.assert_array_equal(unpack_rgb(table['rgb']), colors)
    np.testing.assert_array_equal(table['ring'], np.arange(5))


def test_writer_marks_non_finite_points_not_dense():
    msg = xyz_to_pointcloud2([[0.0, 0.0, np.nan], [1.0, 2.0, 3.0]], 'map', 0.0)
    assert not msg.is_dense
    assert pointcloud2_to_xyz(msg).shape == (1, 3)


@pytest.mark.parametrize('bad, match', [
    (dict(points=np.zeros((4, 2))), 'points'),
    (dict(points=np.zeros(3)), 'points'),
    (dict(extra_fields={'i': np.zeros(3, np.int64)}), "'i'.*int64"),
    (dict(extra_fields={'i': np.zeros(5, np.float32)}), "'i'.*shape"),
    (dict(extra_fields={'x': np.zeros(4, np.float32)}), "'x'"),
    (dict(extra_fields={'rgb': np.zeros((4, 3), np.uint8)}), 'pack_rgb'),
    (dict(frame_id=5), 'frame_id'),
])
def test_writer_rejects_bad_input(bad, match):
    args = dict(points=np.zeros((4, 3)), frame_id='map', stamp=0.0, extra_fields=None)
    args.update(bad)
    with pytest.raises(PointCloud2Error, match=match):
        xyz_to_pointcloud2(**args)


def test_rosbags_and_rclpy_messages_read_alike():
    serialization = pytest.importorskip('rclpy.serialization')
    typesys = pytest.importorskip('rosbags.typesys')
    store = typesys.get_typestore(typesys.Stores.ROS2_JAZZY)
    points = np.random.default_rng(2).normal(size=(2, 5, 3)).astype(np.float32)
    points[1, 2] = np.nan
    msg = xyz_message(points, row_padding=3, big_endian=True, point_step=20)
    decoded = store.deserialize_cdr(serialization.serialize_message(msg),
                                    'sensor_msgs/msg/PointCloud2')
    assert isinstance(decoded.data, np.ndarray)
    before = decoded.data.copy()
    np.testing.assert_array_equal(pointcloud2_to_xyz(decoded), pointcloud2_to_xyz(msg))
    np.testing.assert_array_equal(pointcloud2_to_xyz(decoded), reference_read_xyz(msg))
    np.testing.assert_array_equal(decoded.data, before)


# --- the real Kinect frames (fixture derived from PCL test data) ---------------------------

MANIFEST = json.loads((FIXTURES / 'kinect_frames.json').read_text())


@pytest.fixture(scope='module')
def kinect():
    with np.load(FIXTURES / 'kinect_frames.npz') as archive:
        return {name: archive[name] for name in archive.files}


def kinect_message(xyz, color, color_datatype, *, big_endian=False, row_padding=0):
    """The layout pcl_conversions gives PointXYZRGB(A): x y z at 0, 4, 8; colour at 16; 32 B."""
    height, width, _ = xyz.shape
    order = '>' if big_endian else '<'
    record = np.zeros((height, width), dtype=np.dtype({
        'names': ['x', 'y', 'z', 'c'], 'formats': [order + 'f4'] * 3 + [order + 'u4'],
        'offsets': [0, 4, 8, 16], 'itemsize': 32}))
    record['x'], record['y'], record['z'] = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    record['c'] = color
    rows = np.full((height, width * 32 + row_padding), 0xEE, dtype=np.uint8)
    rows[:, :width * 32] = record.view(np.uint8).reshape(height, -1)
    name = 'rgba' if color_datatype == 6 else 'rgb'
    specs = [Spec('x', 0, 7), Spec('y', 4, 7), Spec('z', 8, 7), Spec(name, 16, color_datatype)]
    return rclpy_message(specs, rows.tobytes(), height, width, 32, rows.shape[1], big_endian)


@pytest.mark.parametrize('frame', MANIFEST['frames'], ids=lambda f: f['key'])
@pytest.mark.parametrize('variant', ['native', 'big_endian_padded', 'rosbags'])
def test_kinect_frames_read_into_expected_counts(kinect, frame, variant):
    xyz = kinect[frame['key'] + '_xyz']  # (96, 128, 3)
    color = kinect[frame['key'] + '_color']  # (96, 128)
    assert xyz.shape == (frame['height'], frame['width'], 3)
    datatype = 6 if frame['color_type'] == 'U' else 7
    msg = kinect_message(xyz, color, datatype, big_endian=variant == 'big_endian_padded',
                         row_padding=12 if variant == 'big_endian_padded' else 0)
    before = data_bytes(msg)
    if variant == 'rosbags':
        serialization = pytest.importorskip('rclpy.serialization')
        typesys = pytest.importorskip('rosbags.typesys')
        store = typesys.get_typestore(typesys.Stores.ROS2_JAZZY)
        msg = store.deserialize_cdr(serialization.serialize_message(msg),
                                    'sensor_msgs/msg/PointCloud2')
    points = pointcloud2_to_xyz(msg)
    assert points.shape == (frame['finite_points'], 3)
    finite = np.isfinite(xyz).all(axis=-1)
    np.testing.assert_array_equal(points, xyz[finite])
    table = pointcloud2_to_array(msg, [frame['color_field']], skip_nans=True)
    np.testing.assert_array_equal(table[frame['color_field']].view('u4'), color[finite])
    assert bytes(msg.data) == before


def test_kinect_matches_reference_reader(kinect):
    frame = MANIFEST['frames'][3]
    xyz = kinect[frame['key'] + '_xyz']
    msg = kinect_message(xyz, kinect[frame['key'] + '_color'], 7)
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg), reference_read_xyz(msg))


def test_fixture_manifest_agrees_with_data(kinect):
    counts = [f['finite_points'] for f in MANIFEST['frames']]
    np.testing.assert_array_equal(kinect['finite_points'], counts)
    for f in MANIFEST['frames']:
        assert 0 < f['finite_points'] < f['height'] * f['width']
        assert f['full_finite_points'] > 0.8 * f['full_height'] * f['full_width']


# --- rejection: one test per malformed-message case ----------------------------------------

def good_message(**overrides):
    """A valid 2 x 3 cloud (x, y, z float32 + intensity) as a duck-typed message."""
    specs = [Spec('x', 0, 7), Spec('y', 4, 7), Spec('z', 8, 7), Spec('intensity', 12, 7)]
    fields = [SimpleNamespace(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
              for f in specs]
    msg = SimpleNamespace(height=2, width=3, point_step=16, row_step=48, is_bigendian=False,
                          is_dense=True, fields=fields, data=bytes(96))
    for key, value in overrides.items():
        setattr(msg, key, value)
    return msg


def field(name, offset, datatype=7, count=1):
    return SimpleNamespace(name=name, offset=offset, datatype=datatype, count=count)


def xyz_fields(**replace):
    fields = {'x': field('x', 0), 'y': field('y', 4), 'z': field('z', 8)}
    fields.update(replace)
    return [f for f in fields.values() if f is not None]


def assert_rejected(msg, match):
    before = bytes(msg.data) if isinstance(msg.data, (bytes, bytearray)) else None
    for reader in (pointcloud2_to_xyz, pointcloud2_to_array):
        with pytest.raises(PointCloud2Error, match=match):
            reader(msg)
    if before is not None:
        assert bytes(msg.data) == before


def test_good_message_is_accepted():
    assert pointcloud2_to_xyz(good_message()).shape == (6, 3)


def test_rejects_data_shorter_than_height_times_row_step():
    assert_rejected(good_message(data=bytes(95)), r'data is shorter.*95.*96')


def test_rejects_data_longer_than_height_times_row_step():
    assert_rejected(good_message(data=bytes(97)), r'data is longer.*97.*96')


def test_rejects_row_step_smaller_than_width_times_point_step():
    assert_rejected(good_message(row_step=47, data=bytes(94)), r'row_step 47 < width')


def test_rejects_point_step_zero():
    assert_rejected(good_message(point_step=0, row_step=0, data=b''), 'point_step is 0')


def test_rejects_point_step_smaller_than_field_end():
    assert_rejected(good_message(point_step=14, row_step=42, data=bytes(84)),
                    r"'intensity'.*ends at byte 16, past point_step 14")


def test_rejects_field_starting_past_point_step():
    fields = xyz_fields(i=field('intensity', 16))
    assert_rejected(good_message(fields=fields), r"'intensity'.*starts at or past point_step 16")


@pytest.mark.parametrize('missing', ['x', 'y', 'z'])
def test_rejects_missing_coordinate(missing):
    msg = good_message(fields=xyz_fields(**{missing: None}))
    with pytest.raises(PointCloud2Error, match=f"field '{missing}' is missing"):
        pointcloud2_to_xyz(msg)
    with pytest.raises(PointCloud2Error, match=f"field '{missing}' is missing"):
        pointcloud2_to_array(msg, skip_nans=True)
    assert pointcloud2_to_array(msg).shape == (6,)  # a cloud without xyz is still readable


@pytest.mark.parametrize('count', [0, 2, 3])
def test_rejects_coordinate_count_not_one(count):
    msg = good_message(fields=xyz_fields(y=field('y', 4, 7, count)), point_step=16)
    with pytest.raises(PointCloud2Error, match="'y'.*count 1"):
        pointcloud2_to_xyz(msg)


@pytest.mark.parametrize('datatype', [1, 2, 3, 4, 5, 6])
def test_rejects_non_float_coordinate(datatype):
    msg = good_message(fields=xyz_fields(z=field('z', 8, datatype)))
    with pytest.raises(PointCloud2Error, match="'z'.*FLOAT32 or FLOAT64"):
        pointcloud2_to_xyz(msg)


@pytest.mark.parametrize('datatype', [0, 9, 255])
def test_rejects_unknown_datatype(datatype):
    msg = good_message(fields=xyz_fields(i=field('intensity', 12, datatype)))
    assert_rejected(msg, f"'intensity': unknown datatype {datatype}")


def test_rejects_duplicate_field_names():
    msg = good_message(fields=xyz_fields(i=field('x', 12)))
    assert_rejected(msg, r"'x': duplicate field name \(fields\[0\] and fields\[3\]\)")


def test_rejects_width_times_height_overflowing_uint32():
    assert_rejected(good_message(width=2**20, height=2**13, row_step=2**24), 'overflows uint32')


def test_rejects_width_times_height_absurd_for_the_data():
    msg = good_message(width=10**6, height=1, row_step=16 * 10**6, data=bytes(96))
    assert_rejected(msg, r'1000000 points of point_step 16 need 16000000 bytes, data has only 96')


@pytest.mark.parametrize('name, value', [('width', -1), ('height', 2**32), ('point_step', 1.5),
                                         ('row_step', None), ('height', True)])
def test_rejects_bad_header_integers(name, value):
    assert_rejected(good_message(**{name: value}), name)


@pytest.mark.parametrize('data', ['abc', 3, [0, 256] * 48, np.zeros(24, np.float32),
                                  array.array('i', [0] * 24)])
def test_rejects_bad_data_types(data):
    assert_rejected(good_message(data=data), 'data')


def test_rejects_unknown_requested_field():
    with pytest.raises(PointCloud2Error, match="'rgb' is missing.*'intensity'"):
        pointcloud2_to_array(good_message(), ['x', 'rgb'])


def test_read_layout_reports_layout():
    layout = read_layout(good_message(is_bigendian=True))
    assert (layout.height, layout.width, layout.num_points) == (2, 3, 6)
    assert [f.dtype.str for f in layout.fields] == ['>f4'] * 4


# --- import boundaries -----------------------------------------------------------------------

def run_python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-c', code], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=120)


def test_vrhcf_core_does_not_import_rclpy_or_messages():
    code = '\n'.join([
        'import importlib, pkgutil, sys',
        'import vrhcf_core',
        'failed = []',
        'for info in pkgutil.walk_packages(vrhcf_core.__path__, "vrhcf_core."):',
        '    if info.name.endswith(".__main__"):',
        '        continue',
        '    try:',
        '        importlib.import_module(info.name)',
        '    except Exception as exc:',  # broken modules are other tests' business
        '        failed.append(f"{info.name}: {exc!r}")',
        'bad = sorted(m for m in sys.modules if m.split(".")[0] == "rclpy" or',
        '             m.split(".")[0].endswith("_msgs") or m.startswith("builtin_interfaces"))',
        'assert not bad, (bad, failed)',
    ])
    result = run_python(code)
    assert result.returncode == 0, result.stderr


def test_msg_adapters_does_not_import_rclpy_node():
    result = run_python('import sys, msg_adapters\n'
                        'assert "rclpy.node" not in sys.modules\n'
                        'assert "rclpy" not in sys.modules')
    assert result.returncode == 0, result.stderr
