"""sensor_msgs/PointCloud2 <-> numpy, for rclpy and rosbags messages alike.

Decoding builds one structured dtype from the PointFields (itemsize = point_step, so padding is
respected; byte order from ``is_bigendian``; ``count > 1`` becomes a sub-array) and views the
message buffer through it without copying. Organised clouds (height > 1, row_step with padding)
are viewed with row strides. Rows whose x, y or z is NaN or infinite are dropped and counted.
Every malformed message raises :class:`PointCloud2Error`.
"""

from __future__ import annotations

import array
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from msg_tools.messages import Flavour, MessageError, is_rclpy, make_header, make_message

INTENSITY_NAMES = ("intensity", "i", "reflectivity")
TIME_NAMES = ("t", "time", "timestamp")
POSITION_NAMES = ("x", "y", "z")

DATATYPE_TO_NUMPY = {
    1: np.dtype(np.int8),
    2: np.dtype(np.uint8),
    3: np.dtype(np.int16),
    4: np.dtype(np.uint16),
    5: np.dtype(np.int32),
    6: np.dtype(np.uint32),
    7: np.dtype(np.float32),
    8: np.dtype(np.float64),
}
NUMPY_TO_DATATYPE = {dtype: datatype for datatype, dtype in DATATYPE_TO_NUMPY.items()}


class PointCloud2Error(MessageError):
    """A PointCloud2 message (or encoder input) that cannot be converted; the message names the problem."""


@dataclass
class DecodedCloud:
    """Points of one PointCloud2 message, in the message's frame (metres).

    ``xyz`` [N,3] float32; ``intensity`` [N] float32 or None; ``time`` [N] float64 seconds, relative
    as in the message (integer time fields are taken as nanoseconds) or None; ``fields`` the
    structured array of all fields of the kept rows (a view of the message buffer when no row was
    dropped and the layout has no row padding); ``num_dropped`` rows dropped for non-finite x/y/z
    (a cloud of only such rows decodes to zero points, all of them counted here).
    """

    xyz: np.ndarray
    intensity: np.ndarray | None
    time: np.ndarray | None
    fields: np.ndarray
    num_dropped: int


def _as_count(value: Any, what: str) -> int:
    try:
        number = int(value)
    except (TypeError, ValueError, OverflowError) as err:
        raise PointCloud2Error(f"{what} is not an integer: {value!r}") from err
    if number < 0:
        raise PointCloud2Error(f"{what} is negative: {number}")
    return number


def point_dtype(fields: Any, point_step: int, is_bigendian: bool) -> np.dtype:
    """The structured numpy dtype of one point described by PointFields (itemsize = point_step)."""
    names, formats, offsets = [], [], []
    byte_order = ">" if is_bigendian else "<"
    for field in fields:
        name = getattr(field, "name", None)
        if not isinstance(name, str) or not name:
            raise PointCloud2Error(f"PointField with an empty or invalid name: {name!r}")
        datatype = _as_count(getattr(field, "datatype", None), f"datatype of field {name!r}")
        if datatype not in DATATYPE_TO_NUMPY:
            raise PointCloud2Error(f"field {name!r} has unknown datatype {datatype} (valid: 1..8, INT8..FLOAT64)")
        count = _as_count(getattr(field, "count", None), f"count of field {name!r}")
        if count == 0:
            raise PointCloud2Error(f"field {name!r} has count 0")
        offset = _as_count(getattr(field, "offset", None), f"offset of field {name!r}")
        base = DATATYPE_TO_NUMPY[datatype].newbyteorder(byte_order)
        if offset + base.itemsize * count > point_step:
            raise PointCloud2Error(
                f"point_step {point_step} is smaller than field {name!r} (offset {offset}, "
                f"{count} x {base.itemsize} bytes)"
            )
        if name in names:
            raise PointCloud2Error(f"duplicate field name {name!r}")
        names.append(name)
        formats.append(base if count == 1 else np.dtype((base, (count,))))
        offsets.append(offset)
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    except (ValueError, TypeError) as err:
        raise PointCloud2Error(f"fields {names} do not form a point layout of point_step {point_step}: {err}") from err


def _byte_buffer(data: Any) -> np.ndarray:
    """The message data as a flat uint8 array, without copying when it supports the buffer protocol."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8) if data.dtype.itemsize == 1 else np.frombuffer(data.tobytes(), np.uint8)
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except (TypeError, ValueError, BufferError):
        try:
            return np.asarray(data, dtype=np.uint8).reshape(-1)
        except (TypeError, ValueError, OverflowError) as err:
            raise PointCloud2Error(f"data is not a byte sequence: {type(data).__name__}") from err


def _single_field(points: np.ndarray, name: str) -> np.ndarray:
    column = points[name]
    if column.ndim != 1:
        raise PointCloud2Error(f"field {name!r} must have count 1, has {column.shape[1:]}")
    return column


def _first_present(names: tuple[str, ...], available: tuple[str, ...]) -> str | None:
    return next((name for name in names if name in available), None)


def _time_seconds(points: np.ndarray, name: str) -> np.ndarray:
    column = _single_field(points, name)
    if np.issubdtype(column.dtype, np.integer):
        return column.astype(np.float64) * 1e-9
    return column.astype(np.float64)


def decode_pointcloud2(msg: Any) -> DecodedCloud:
    """Decode a sensor_msgs/PointCloud2 (rclpy or rosbags) into points in the message frame (metres)."""
    try:
        height = _as_count(msg.height, "height")
        width = _as_count(msg.width, "width")
        point_step = _as_count(msg.point_step, "point_step")
        row_step = _as_count(msg.row_step, "row_step")
        is_bigendian = bool(msg.is_bigendian)
        fields, data = list(msg.fields), msg.data
    except (AttributeError, TypeError) as err:
        raise PointCloud2Error(f"not a PointCloud2 message: {err}") from err
    dtype = point_dtype(fields, point_step, is_bigendian)
    missing = [name for name in POSITION_NAMES if name not in dtype.names]
    if missing:
        raise PointCloud2Error(f"missing field(s) {', '.join(missing)}; fields are {list(dtype.names)}")
    if height * width == 0:
        raise PointCloud2Error(f"cloud has zero points (height {height}, width {width})")
    if row_step < width * point_step:
        raise PointCloud2Error(f"row_step {row_step} is smaller than width {width} x point_step {point_step}")
    raw = _byte_buffer(data)
    if raw.size != row_step * height:
        raise PointCloud2Error(
            f"data length {raw.size} is not row_step {row_step} x height {height} = {row_step * height}"
        )
    rows = raw.reshape(height, row_step)[:, : width * point_step]
    points = np.ascontiguousarray(rows).view(dtype).reshape(-1)  # a view unless rows are padded
    xyz = np.empty((points.size, 3), dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # float64 beyond float32 becomes inf: dropped below
        for axis, name in enumerate(POSITION_NAMES):
            xyz[:, axis] = _single_field(points, name)
    num_dropped = 0
    finite_values = np.isfinite(xyz)
    if not finite_values.all():
        finite = finite_values[:, 0] & finite_values[:, 1] & finite_values[:, 2]
        num_dropped = int(points.size - np.count_nonzero(finite))
        points, xyz = np.compress(finite, points), np.compress(finite, xyz, axis=0)  # 5x faster than masks
    intensity_name = _first_present(INTENSITY_NAMES, dtype.names)
    time_name = _first_present(TIME_NAMES, dtype.names)
    return DecodedCloud(
        xyz=xyz,
        intensity=None if intensity_name is None else _single_field(points, intensity_name).astype(np.float32),
        time=None if time_name is None else _time_seconds(points, time_name),
        fields=points,
        num_dropped=num_dropped,
    )


def _column(name: str, values: Any, num_points: int) -> tuple[np.ndarray, np.dtype]:
    column = np.asarray(values)
    if column.dtype == np.bool_:
        column = column.astype(np.uint8)
    if column.ndim not in (1, 2) or column.shape[0] != num_points:
        raise PointCloud2Error(
            f"field {name!r} must have shape [{num_points}] or [{num_points}, k], has {column.shape}"
        )
    if column.ndim == 2 and column.shape[1] == 0:
        raise PointCloud2Error(f"field {name!r} has zero components")
    return column, np.dtype((column.dtype.newbyteorder("<"), column.shape[1:]))


def _field_byte_order(dtype: np.dtype) -> str:
    """"<" or ">" shared by every field of a structured dtype (single-byte fields fit either)."""
    native = "<" if sys.byteorder == "little" else ">"
    orders = {dtype.fields[name][0].base.byteorder for name in dtype.names}
    orders = {native if order == "=" else order for order in orders} - {"|"}
    if len(orders) > 1:
        raise PointCloud2Error(f"fields mix byte orders: {dtype}")
    return orders.pop() if orders else "<"


def _point_field(name: str, field_dtype: np.dtype, offset: int, flavour: Flavour) -> Any:
    base = field_dtype.base.newbyteorder("=")
    if base not in NUMPY_TO_DATATYPE:
        raise PointCloud2Error(f"field {name!r} has dtype {field_dtype}, which no PointField datatype represents")
    return make_message(
        flavour,
        "sensor_msgs/msg/PointField",
        name=name,
        offset=offset,
        datatype=NUMPY_TO_DATATYPE[base],
        count=int(np.prod(field_dtype.shape)) if field_dtype.shape else 1,
    )


def structured_to_pointcloud2(
    points: np.ndarray, *, stamp_ns: int, frame_id: str, row_padding: int = 0, flavour: Flavour = "rclpy"
) -> Any:
    """A PointCloud2 carrying a structured point array as laid out in memory (metres, in ``frame_id``).

    ``points`` [N] gives an unorganised cloud, [H,W] an organised one; offsets, padding
    (itemsize = point_step), sub-arrays (count) and byte order (one for all fields) come from its
    dtype; ``row_padding`` bytes are appended to each row (row_step = W * point_step + padding).
    Fields x, y, z are required; ``is_dense`` is true when all of them are finite.
    """
    if points.dtype.names is None or points.ndim not in (1, 2):
        raise PointCloud2Error(f"points must be a 1-D or 2-D structured array, got {points.dtype} {points.shape}")
    missing = [name for name in POSITION_NAMES if name not in points.dtype.names]
    if missing:
        raise PointCloud2Error(f"missing field(s) {', '.join(missing)}; fields are {list(points.dtype.names)}")
    if row_padding < 0:
        raise PointCloud2Error(f"row_padding must be non-negative, got {row_padding}")
    grid = points.reshape(1, -1) if points.ndim == 1 else points
    height, width = grid.shape
    fields = [_point_field(name, *points.dtype.fields[name][:2], flavour) for name in points.dtype.names]
    rows = np.ascontiguousarray(grid).view(np.uint8).reshape(height, -1)
    if row_padding:
        rows = np.hstack([rows, np.zeros((height, row_padding), dtype=np.uint8)])
    data = rows.reshape(-1)
    msg = make_message(
        flavour,
        "sensor_msgs/msg/PointCloud2",
        header=make_header(stamp_ns, frame_id, flavour),
        height=height,
        width=width,
        fields=fields,
        is_bigendian=_field_byte_order(points.dtype) == ">",
        point_step=points.dtype.itemsize,
        row_step=width * points.dtype.itemsize + row_padding,
        is_dense=all(bool(np.isfinite(grid[name]).all()) for name in POSITION_NAMES),
    )
    if is_rclpy(flavour):
        buffer = array.array("B")
        buffer.frombytes(data)
        msg.data = buffer
    else:
        msg.data = data
    return msg


def encode_pointcloud2(
    xyz: np.ndarray,
    *,
    stamp_ns: int,
    frame_id: str,
    intensity: np.ndarray | None = None,
    extra_fields: Mapping[str, np.ndarray] | None = None,
    flavour: Flavour = "rclpy",
) -> Any:
    """An unorganised, packed, little-endian PointCloud2 of points ``xyz`` [N,3] (metres, in ``frame_id``).

    Fields: x, y, z float32, then ``intensity`` float32 when given, then ``extra_fields`` in
    order, each [N] or [N,k] (count k) keeping its dtype (int8..float64; bool becomes uint8).
    ``is_dense`` is true when every x, y, z is finite. Zero points are allowed when encoding.
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise PointCloud2Error(f"xyz must have shape [N, 3], has {xyz.shape}")
    num_points = xyz.shape[0]
    columns = {name: (xyz[:, axis], np.dtype("<f4")) for axis, name in enumerate(POSITION_NAMES)}
    named_inputs = dict(extra_fields or {})
    if intensity is not None:
        if "intensity" in named_inputs:
            raise PointCloud2Error("intensity given both as argument and in extra_fields")
        named_inputs = {"intensity": np.asarray(intensity, dtype=np.float32), **named_inputs}
    for name, values in named_inputs.items():
        if name in columns:
            raise PointCloud2Error(f"extra field {name!r} clashes with x, y, z")
        columns[name] = _column(name, values, num_points)
    points = np.empty(num_points, dtype=[(name, field_dtype) for name, (_, field_dtype) in columns.items()])
    for name, (values, _) in columns.items():
        points[name] = values
    return structured_to_pointcloud2(points, stamp_ns=stamp_ns, frame_id=frame_id, flavour=flavour)
