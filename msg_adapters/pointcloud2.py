"""sensor_msgs/PointCloud2 <-> numpy.

Reading is duck-typed on the message attributes (`height`, `width`, `fields`, `is_bigendian`,
`point_step`, `row_step`, `data`), so it works on rclpy messages and on messages deserialized by
the `rosbags` library alike, and needs no ROS package at all. The layout is validated first;
every malformed message raises PointCloud2Error naming the field and what is wrong, never an
IndexError deep in numpy and never a silent misread. The data are then viewed in place with a
structured numpy dtype (zero copy; rows padded by `row_step` are handled with strides) and
copied once into the result, so the input message is never modified - big-endian data are
converted during that copy rather than byte-swapped in place as sensor_msgs_py does.

Writing (`xyz_to_pointcloud2`) builds a dense little-endian cloud with FLOAT32 x, y, z and
optional extra fields; it needs sensor_msgs.
"""
from __future__ import annotations

import array
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from numbers import Integral
from typing import Any

import numpy as np

from .transforms import to_time_msg

# sensor_msgs/PointField datatype constants (fixed by the message definition).
INT8 = 1
UINT8 = 2
INT16 = 3
UINT16 = 4
INT32 = 5
UINT32 = 6
FLOAT32 = 7
FLOAT64 = 8

DATATYPE_NAMES = {INT8: 'INT8', UINT8: 'UINT8', INT16: 'INT16', UINT16: 'UINT16',
                  INT32: 'INT32', UINT32: 'UINT32', FLOAT32: 'FLOAT32', FLOAT64: 'FLOAT64'}
_DATATYPE_CODES = {INT8: 'i1', UINT8: 'u1', INT16: 'i2', UINT16: 'u2',
                   INT32: 'i4', UINT32: 'u4', FLOAT32: 'f4', FLOAT64: 'f8'}
_DTYPE_TO_DATATYPE = {np.dtype(code).newbyteorder('<'): datatype
                      for datatype, code in _DATATYPE_CODES.items()}
_UINT32_MAX = 2**32 - 1
_XYZ = ('x', 'y', 'z')


class PointCloud2Error(ValueError):
    """A PointCloud2 message, or the data given to build one, is malformed.

    The message names the offending field (message attribute or PointField) and what is wrong.
    """


@dataclass(frozen=True)
class PointFieldLayout:
    """One PointField as read from a message: its name, byte offset, numpy dtype and count."""

    name: str
    offset: int
    datatype: int
    dtype: np.dtype  # byte order of the message applied
    count: int  # as given in the message

    @property
    def elements(self) -> int:
        """Elements stored: `count`, except that count 0 is read as one element."""
        return max(self.count, 1)

    @property
    def end(self) -> int:
        """Byte just past the field inside one point."""
        return self.offset + self.dtype.itemsize * self.elements

    def describe(self) -> str:
        """Short human-readable form, e.g. "'x' (offset 0, FLOAT32 x 1)"."""
        return (f'{self.name!r} (offset {self.offset}, {DATATYPE_NAMES[self.datatype]} '
                f'x {self.count})')


@dataclass(frozen=True)
class CloudLayout:
    """A validated PointCloud2 layout plus its data as a flat uint8 array (a view, not a copy)."""

    height: int
    width: int
    point_step: int
    row_step: int
    is_bigendian: bool
    fields: tuple[PointFieldLayout, ...]
    data: np.ndarray  # (height * row_step,) uint8

    @property
    def num_points(self) -> int:
        """height * width: the number of points, finite or not."""
        return self.height * self.width

    def field(self, name: str) -> PointFieldLayout:
        """Return the named field or raise PointCloud2Error listing the fields present."""
        for f in self.fields:
            if f.name == name:
                return f
        present = ', '.join(repr(f.name) for f in self.fields) or 'none'
        raise PointCloud2Error(f'field {name!r} is missing (fields present: {present})')


def _uint_attr(msg: Any, name: str) -> int:
    try:
        value = getattr(msg, name)
    except AttributeError:
        raise PointCloud2Error(f'{name}: the message has no such attribute') from None
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise PointCloud2Error(f'{name}: expected an unsigned integer, got {value!r}')
    value = int(value)
    if not 0 <= value <= _UINT32_MAX:
        raise PointCloud2Error(f'{name} = {value} is outside the uint32 range')
    return value


def _data_as_uint8(data: Any) -> np.ndarray:
    """Return `data` as a flat uint8 array, without copying when the buffer allows it."""
    if isinstance(data, np.ndarray):
        if data.dtype not in (np.uint8, np.int8):
            raise PointCloud2Error(f'data: expected a uint8 array, got dtype {data.dtype}')
        return np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    if isinstance(data, array.array):
        if data.typecode not in 'Bb':
            raise PointCloud2Error(
                f"data: expected array.array of typecode 'B', got {data.typecode!r}")
        return np.frombuffer(data, dtype=np.uint8)
    if isinstance(data, (bytes, bytearray, memoryview)):
        view = memoryview(data)
        if not view.contiguous:
            return np.frombuffer(view.tobytes(), dtype=np.uint8)
        return np.frombuffer(view, dtype=np.uint8)
    if isinstance(data, (str, Mapping)) or not isinstance(data, (Sequence, np.ndarray)):
        raise PointCloud2Error(f'data: expected a byte buffer or uint8 sequence, got '
                               f'{type(data).__name__}')
    values = np.asarray(data)
    if values.size == 0:
        return np.zeros(0, dtype=np.uint8)
    if values.ndim != 1 or values.dtype.kind not in 'iu':
        raise PointCloud2Error('data: expected a flat sequence of integers in [0, 255]')
    if values.min() < 0 or values.max() > 255:
        raise PointCloud2Error('data: values must be bytes in [0, 255]')
    return values.astype(np.uint8)


def _parse_fields(fields: Any, big_endian: bool) -> tuple[PointFieldLayout, ...]:
    byte_order = '>' if big_endian else '<'
    parsed: list[PointFieldLayout] = []
    seen: dict[str, int] = {}
    try:
        items = list(fields)
    except TypeError:
        raise PointCloud2Error(f'fields: expected a sequence of PointField, got '
                               f'{type(fields).__name__}') from None
    for index, field in enumerate(items):
        try:
            name, offset, datatype, count = (field.name, field.offset, field.datatype,
                                             field.count)
        except AttributeError as exc:
            raise PointCloud2Error(f'fields[{index}]: not a PointField ({exc})') from None
        if not isinstance(name, str):
            raise PointCloud2Error(f'fields[{index}].name: expected a string, got {name!r}')
        if name == '':
            name = f'unnamed_field_{index}'  # as sensor_msgs_py names them
        if name in seen:
            raise PointCloud2Error(
                f'field {name!r}: duplicate field name (fields[{seen[name]}] and '
                f'fields[{index}])')
        seen[name] = index
        for label, value in (('offset', offset), ('datatype', datatype), ('count', count)):
            if isinstance(value, bool) or not isinstance(value, Integral) or value < 0:
                raise PointCloud2Error(
                    f'field {name!r}: {label} must be a non-negative integer, got {value!r}')
        if int(datatype) not in _DATATYPE_CODES:
            raise PointCloud2Error(
                f'field {name!r}: unknown datatype {datatype} (valid: 1 INT8 ... 8 FLOAT64)')
        # sensor_msgs_py ignores count and reads one element; we read count 0 the same way.
        parsed.append(PointFieldLayout(
            name=name, offset=int(offset), datatype=int(datatype),
            dtype=np.dtype(byte_order + _DATATYPE_CODES[int(datatype)]),
            count=int(count)))
    return tuple(parsed)


def read_layout(msg: Any) -> CloudLayout:
    """Validate a PointCloud2-like message and return its layout (no point data is copied).

    Raises PointCloud2Error for every inconsistency between the header fields, the PointFields
    and the size of `data`.
    """
    height = _uint_attr(msg, 'height')
    width = _uint_attr(msg, 'width')
    point_step = _uint_attr(msg, 'point_step')
    row_step = _uint_attr(msg, 'row_step')
    try:
        big_endian = bool(msg.is_bigendian)
        raw_fields, raw_data = msg.fields, msg.data
    except AttributeError as exc:
        raise PointCloud2Error(f'not a PointCloud2 message ({exc})') from None
    fields = _parse_fields(raw_fields, big_endian)
    data = _data_as_uint8(raw_data)

    if point_step == 0:
        raise PointCloud2Error('point_step is 0; it must be at least the end of the last field')
    for f in fields:
        if f.offset >= point_step:
            raise PointCloud2Error(
                f'field {f.describe()} starts at or past point_step {point_step}')
        if f.end > point_step:
            raise PointCloud2Error(
                f'field {f.describe()} ends at byte {f.end}, past point_step {point_step}')
    num_points = width * height
    if num_points > _UINT32_MAX:
        raise PointCloud2Error(
            f'width * height = {width} * {height} = {num_points} overflows uint32')
    if row_step < width * point_step:
        raise PointCloud2Error(
            f'row_step {row_step} < width * point_step = {width} * {point_step} = '
            f'{width * point_step}')
    expected = height * row_step
    if data.size != expected:
        relation = 'shorter' if data.size < expected else 'longer'
        detail = ''
        if num_points * point_step > data.size:  # e.g. a corrupt width or height
            detail = (f'; width * height = {num_points} points of point_step {point_step} '
                      f'need {num_points * point_step} bytes, data has only {data.size}')
        raise PointCloud2Error(
            f'data is {relation} than height * row_step: {data.size} bytes, expected '
            f'{height} * {row_step} = {expected}{detail}')
    return CloudLayout(height=height, width=width, point_step=point_step, row_step=row_step,
                       is_bigendian=big_endian, fields=fields, data=data)


def _grid_view(layout: CloudLayout, dtype: np.dtype) -> np.ndarray:
    """Zero-copy (height, width) view of the data; `dtype` holds fields at message offsets."""
    shape = (layout.height, layout.width)
    if layout.num_points == 0:
        return np.zeros(shape, dtype=dtype)
    view = np.ndarray(shape, dtype=dtype, buffer=layout.data,
                      strides=(layout.row_step, layout.point_step))
    view.flags.writeable = False  # we never write, and the caller's message must not change
    return view


def _xyz_fields(layout: CloudLayout) -> tuple[PointFieldLayout, ...]:
    xyz = tuple(layout.field(name) for name in _XYZ)
    for f in xyz:
        if f.count != 1:
            raise PointCloud2Error(f'field {f.describe()}: x, y and z need count 1')
        if f.datatype not in (FLOAT32, FLOAT64):
            raise PointCloud2Error(
                f'field {f.describe()}: x, y and z must be FLOAT32 or FLOAT64')
    return xyz


def _read_xyz(layout: CloudLayout) -> np.ndarray:
    """All points as (height * width, 3) float32, non-finite rows kept."""
    fx, fy, fz = _xyz_fields(layout)
    out = np.empty((layout.num_points, 3), dtype=np.float32)  # (N, 3)
    item = fx.dtype.itemsize
    if (fx.dtype == fy.dtype == fz.dtype and fy.offset == fx.offset + item
            and fz.offset == fx.offset + 2 * item):
        # The usual layout: x, y, z adjacent; read them as one (3,) subarray field.
        dtype = np.dtype({'names': ['xyz'], 'formats': [(fx.dtype, (3,))],
                          'offsets': [fx.offset], 'itemsize': fx.offset + 3 * item})
        out.reshape(layout.height, layout.width, 3)[...] = _grid_view(layout, dtype)['xyz']
        return out
    dtype = np.dtype({'names': list(_XYZ), 'formats': [fx.dtype, fy.dtype, fz.dtype],
                      'offsets': [fx.offset, fy.offset, fz.offset],
                      'itemsize': max(fx.end, fy.end, fz.end)})
    grid = _grid_view(layout, dtype)  # (H, W)
    grid_out = out.reshape(layout.height, layout.width, 3)  # a view of out
    for column, name in enumerate(_XYZ):
        grid_out[..., column] = grid[name]
    return out


def _finite_rows(xyz: np.ndarray) -> np.ndarray:
    """(N,) bool: rows of xyz (N, 3) with all three coordinates finite."""
    # Per column is ~10x faster than np.isfinite(xyz).all(axis=1) (a short-axis reduction).
    return np.isfinite(xyz[:, 0]) & np.isfinite(xyz[:, 1]) & np.isfinite(xyz[:, 2])


def xyz_layout(msg: Any) -> CloudLayout:
    """Validate a PointCloud2 for reading x, y and z without decoding a point.

    Checks exactly what `pointcloud2_to_xyz` checks (the layout, and x, y, z FLOAT32 or FLOAT64
    with count 1) and raises the same PointCloud2Error; `layout_to_xyz` decodes the result
    later, so a receiver can validate every message at once and pay for decoding only the ones
    it uses. The layout holds a view of the message's data, not a copy.
    """
    layout = read_layout(msg)
    _xyz_fields(layout)
    return layout


def layout_to_xyz(layout: CloudLayout, *, skip_nans: bool = True) -> np.ndarray:
    """The points of a layout from `xyz_layout` as `pointcloud2_to_xyz` returns them."""
    xyz = _read_xyz(layout)  # (H * W, 3)
    if not skip_nans:
        return xyz
    finite = _finite_rows(xyz)  # (H * W,)
    return xyz if finite.all() else np.compress(finite, xyz, axis=0)


def pointcloud2_to_xyz(msg: Any, *, skip_nans: bool = True) -> np.ndarray:
    """Return the points of a PointCloud2 as an (N, 3) float32 array.

    With `skip_nans` (the default) only points whose x, y and z are all finite are kept (NaN
    and +-Inf are dropped whatever `is_dense` claims), in row-major order; this equals
    sensor_msgs_py's `read_points(cloud, ('x', 'y', 'z'), skip_nans=True)` on clouds it reads
    correctly, plus Inf filtering. With `skip_nans=False` all height * width points are
    returned in row-major order (reshape to (height, width, 3) for organized clouds).

    x, y and z must be FLOAT32 or FLOAT64 with count 1; any other layout problem raises
    PointCloud2Error. The message is never modified.
    """
    return layout_to_xyz(xyz_layout(msg), skip_nans=skip_nans)


def pointcloud2_to_array(msg: Any, fields: Sequence[str] | str | None = None, *,
                         skip_nans: bool = False) -> np.ndarray:
    """Return the named fields of a PointCloud2 as a flat (height * width,) structured array.

    `fields`: names to read, in the order wanted (None: every field, in message order). The
    result is a new array in native byte order with no padding between fields; fields with
    count > 1 become subarray fields of shape (count,). Organized clouds are flattened in
    row-major order: reshape to (height, width) to get the grid back. With `skip_nans`, points
    whose x, y or z is NaN or +-Inf are dropped (x, y and z must then exist, even if not
    requested). The message is never modified.
    """
    layout = read_layout(msg)
    if fields is None:
        selected = list(layout.fields)
    else:
        names = [fields] if isinstance(fields, str) else list(fields)
        if len(set(names)) != len(names):
            raise PointCloud2Error(f'fields: requested names repeat: {names}')
        selected = [layout.field(name) for name in names]
    view_dtype = np.dtype({
        'names': [f.name for f in selected],
        'formats': [f.dtype if f.elements == 1 else (f.dtype, (f.elements,)) for f in selected],
        'offsets': [f.offset for f in selected],
        'itemsize': max((f.end for f in selected), default=1)})
    out_dtype = np.dtype([(f.name, f.dtype.newbyteorder('='), (f.elements,)) if f.elements > 1
                          else (f.name, f.dtype.newbyteorder('=')) for f in selected])
    out = np.empty(layout.num_points, dtype=out_dtype)  # (H * W,)
    if selected:
        grid = _grid_view(layout, view_dtype)  # (H, W)
        grid_out = out.reshape(layout.height, layout.width)
        for f in selected:
            grid_out[f.name] = grid[f.name]
    if skip_nans:
        finite = _finite_rows(_read_xyz(layout))  # (H * W,)
        if not finite.all():
            out = np.compress(finite, out)
    return out


def pack_rgb(colors: Any) -> np.ndarray:
    """Pack (N, 3) uint8 RGB colours into (N,) float32 'rgb' values (the PCL / RViz encoding)."""
    rgb = np.asarray(colors)
    if rgb.ndim != 2 or rgb.shape[1] != 3:
        raise PointCloud2Error(f'colors: expected shape (N, 3), got {rgb.shape}')
    rgb = rgb.astype(np.uint32)
    packed = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]  # (N,) 0x00RRGGBB
    return packed.astype('<u4').view('<f4')


def unpack_rgb(values: Any) -> np.ndarray:
    """Unpack (N,) packed 'rgb'/'rgba' values (float32 or uint32) into (N, 3) uint8 RGB."""
    packed = np.ascontiguousarray(values)
    if packed.dtype.itemsize != 4:
        raise PointCloud2Error(f'rgb: expected 4-byte packed colours, got {packed.dtype}')
    bits = packed.view(packed.dtype.str[0] + 'u4').astype(np.uint32)  # same byte order
    return np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF],
                    axis=-1).astype(np.uint8)


def _extra_columns(extra_fields: Mapping[str, Any] | None,
                   num_points: int) -> list[tuple[str, np.ndarray, int]]:
    """Validate extra fields -> [(name, (N, count) little-endian array, datatype)]."""
    if extra_fields is None:
        return []
    if not isinstance(extra_fields, Mapping):
        raise PointCloud2Error('extra_fields: expected a dict of name -> (N,) or (N, k) array')
    columns = []
    for name, values in extra_fields.items():
        if not isinstance(name, str) or not name:
            raise PointCloud2Error(f'extra_fields: field names must be non-empty strings, '
                                   f'got {name!r}')
        if name in _XYZ:
            raise PointCloud2Error(f'extra_fields: {name!r} is written from points already')
        column = np.asarray(values)
        if column.dtype == np.bool_:
            column = column.astype(np.uint8)
        datatype = _DTYPE_TO_DATATYPE.get(column.dtype.newbyteorder('<'))
        if datatype is None:
            raise PointCloud2Error(
                f'field {name!r}: dtype {column.dtype} has no PointField datatype; cast it to '
                f'one of int8, uint8, int16, uint16, int32, uint32, float32, float64')
        if column.ndim not in (1, 2) or column.shape[0] != num_points or (
                column.ndim == 2 and column.shape[1] < 1):
            raise PointCloud2Error(f'field {name!r}: expected shape ({num_points},) or '
                                   f'({num_points}, k), got {column.shape}')
        if name in ('rgb', 'rgba') and (column.ndim != 1 or datatype not in (FLOAT32, UINT32)):
            raise PointCloud2Error(
                f'field {name!r}: expected (N,) packed float32 or uint32 colours; pack (N, 3) '
                f'uint8 colours with pack_rgb()')
        count = 1 if column.ndim == 1 else column.shape[1]
        column = column.reshape(num_points, count).astype(column.dtype.newbyteorder('<'),
                                                          copy=False)  # (N, count)
        columns.append((name, column, datatype))
    return columns


def xyz_to_pointcloud2(points: Any, frame_id: str, stamp: Any,
                       extra_fields: Mapping[str, Any] | None = None):
    """Return an unorganized (height 1) sensor_msgs.msg.PointCloud2 of `points` (N, 3).

    Layout: little-endian; FLOAT32 x, y, z at offsets 0, 4, 8; then each extra field in dict
    order at its natural alignment (e.g. 'intensity' float32, 'rgb' packed float32 or uint32,
    'ring' uint16; (N, k) arrays give count k); point_step rounded up to a multiple of 4 (8 with
    FLOAT64 fields); padding bytes are zero; row_step = width * point_step. `is_dense` is True
    when every point is finite. `stamp`: builtin_interfaces Time, rclpy Time or float seconds.
    """
    from sensor_msgs.msg import PointCloud2, PointField

    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise PointCloud2Error(f'points: expected shape (N, 3), got {pts.shape}')
    if pts.dtype.kind not in 'fiu':
        raise PointCloud2Error(f'points: expected a numeric array, got dtype {pts.dtype}')
    if pts.shape[0] > _UINT32_MAX:
        raise PointCloud2Error(f'points: {pts.shape[0]} points do not fit in uint32 width')
    if not isinstance(frame_id, str):
        raise PointCloud2Error(f'frame_id: expected a string, got {frame_id!r}')
    num_points = pts.shape[0]
    with np.errstate(over='ignore', invalid='ignore'):
        xyz = pts.astype('<f4', copy=False)  # (N, 3)
    columns = _extra_columns(extra_fields, num_points)

    names, formats, offsets = ['xyz'], [('<f4', (3,))], [0]
    point_fields = [PointField(name=n, offset=4 * i, datatype=FLOAT32, count=1)
                    for i, n in enumerate(_XYZ)]
    end, alignment = 12, 4
    for name, column, datatype in columns:
        size = column.dtype.itemsize
        offset = -(-end // size) * size  # natural alignment
        names.append(name)
        formats.append((column.dtype, (column.shape[1],)))
        offsets.append(offset)
        point_fields.append(PointField(name=name, offset=offset, datatype=datatype,
                                       count=column.shape[1]))
        end = offset + size * column.shape[1]
        alignment = max(alignment, size)
    point_step = -(-end // alignment) * alignment

    if not columns:
        packed = np.ascontiguousarray(xyz).reshape(-1).view(np.uint8)
    else:
        record = np.zeros(num_points, dtype=np.dtype({
            'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': point_step}))
        record['xyz'] = xyz
        for name, column, _ in columns:
            record[name] = column
        packed = record.view(np.uint8)
    data = array.array('B')
    data.frombytes(memoryview(packed))

    msg = PointCloud2()
    msg.header.stamp = to_time_msg(stamp)
    msg.header.frame_id = frame_id
    msg.height = 1
    msg.width = num_points
    msg.fields = point_fields
    msg.is_bigendian = False
    msg.point_step = point_step
    msg.row_step = point_step * num_points
    msg.data = data  # array.array('B') is stored as is; bytes would be checked per element
    msg.is_dense = bool(np.isfinite(xyz).all())
    return msg
