"""PointCloud2 <-> numpy: round trips over random layouts, malformed messages, both flavours."""

from __future__ import annotations

import array
import struct
from dataclasses import dataclass, replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2

from msg_tools.messages import jazzy_typestore, make_header, make_message, stamp_ns_of
from msg_tools.pointcloud2 import (
    INTENSITY_NAMES,
    TIME_NAMES,
    PointCloud2Error,
    decode_pointcloud2,
    encode_pointcloud2,
    structured_to_pointcloud2,
)

FLAVOURS = ("rclpy", "rosbags")
STRUCT_CODE = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}
NUMPY_OF = {1: np.int8, 2: np.uint8, 3: np.int16, 4: np.uint16, 5: np.int32, 6: np.uint32, 7: np.float32, 8: np.float64}
SINGLE_VALUED = ("x", "y", "z", *INTENSITY_NAMES, *TIME_NAMES)
PROPERTY_SETTINGS = settings(
    max_examples=60, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)


@dataclass(frozen=True)
class Field:
    name: str
    offset: int
    datatype: int
    count: int


@dataclass(frozen=True)
class Layout:
    """A point layout plus its values: what the test encoder writes and the decoder must read."""

    fields: tuple[Field, ...]
    point_step: int
    height: int
    width: int
    row_step: int
    is_bigendian: bool
    values: dict[str, np.ndarray]  # name -> [height * width, count] in the field's numpy type


def raw_bytes(layout: Layout) -> bytes:
    """The message data of ``layout``, written value by value with struct (independent of the decoder)."""
    order = ">" if layout.is_bigendian else "<"
    data = bytearray(layout.row_step * layout.height)
    for index in range(layout.height * layout.width):
        row, column = divmod(index, layout.width)
        base = row * layout.row_step + column * layout.point_step
        for field in layout.fields:
            code = order + STRUCT_CODE[field.datatype] * field.count
            struct.pack_into(code, data, base + field.offset, *layout.values[field.name][index].tolist())
    return bytes(data)


def message_of(layout: Layout, flavour: str, data: bytes | None = None, stamp_ns: int = 5):
    """A PointCloud2 of ``flavour`` carrying ``layout`` (or other raw ``data``)."""
    data = raw_bytes(layout) if data is None else data
    fields = [
        make_message(
            flavour, "sensor_msgs/msg/PointField", name=f.name, offset=f.offset, datatype=f.datatype, count=f.count
        )
        for f in layout.fields
    ]
    return make_message(
        flavour,
        "sensor_msgs/msg/PointCloud2",
        header=make_header(stamp_ns, "lidar", flavour),
        height=layout.height,
        width=layout.width,
        fields=fields,
        is_bigendian=layout.is_bigendian,
        point_step=layout.point_step,
        row_step=layout.row_step,
        data=array.array("B", data) if flavour == "rclpy" else np.frombuffer(data, dtype=np.uint8),
        is_dense=False,
    )


def random_values(rng: np.random.Generator, datatype: int, shape: tuple[int, int]) -> np.ndarray:
    numpy_type = NUMPY_OF[datatype]
    if np.issubdtype(numpy_type, np.integer):
        info = np.iinfo(numpy_type)
        return rng.integers(info.min, info.max, size=shape, endpoint=True, dtype=np.int64).astype(numpy_type)
    return (rng.normal(size=shape) * 100).astype(numpy_type)


@st.composite
def layouts(draw, with_non_finite: bool = True) -> Layout:
    extra = draw(
        st.lists(st.sampled_from([*INTENSITY_NAMES, *TIME_NAMES, "ring", "normal", "rgb"]), unique=True, max_size=3)
    )
    names = draw(st.permutations(["x", "y", "z", *extra]))
    fields, offset = [], 0
    for name in names:
        datatype = draw(st.integers(1, 8))
        count = 1 if name in SINGLE_VALUED else draw(st.integers(1, 3))
        offset += draw(st.integers(0, 3))
        fields.append(Field(name, offset, datatype, count))
        offset += np.dtype(NUMPY_OF[datatype]).itemsize * count
    point_step = offset + draw(st.integers(0, 5))
    height, width = draw(st.integers(1, 3)), draw(st.integers(1, 4))
    row_step = width * point_step + draw(st.sampled_from([0, 0, 1, 3, 8]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    values = {f.name: random_values(rng, f.datatype, (height * width, f.count)) for f in fields}
    if with_non_finite:
        for name in ("x", "y"):
            if np.issubdtype(values[name].dtype, np.floating) and draw(st.booleans()):
                values[name][rng.integers(0, height * width)] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    return Layout(tuple(fields), point_step, height, width, row_step, draw(st.booleans()), values)


def expected_xyz(layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    xyz = np.concatenate([layout.values[name].astype(np.float32) for name in "xyz"], axis=1)
    finite = np.isfinite(xyz).all(axis=1)
    return xyz[finite], finite


def first_present(names: tuple[str, ...], layout: Layout) -> str | None:
    return next((name for name in names if name in layout.values), None)


@PROPERTY_SETTINGS
@given(layout=layouts(), flavour=st.sampled_from(FLAVOURS))
def test_decode_reads_every_random_layout(layout: Layout, flavour: str) -> None:
    decoded = decode_pointcloud2(message_of(layout, flavour))
    xyz, finite = expected_xyz(layout)
    np.testing.assert_array_equal(decoded.xyz, xyz)
    assert decoded.xyz.dtype == np.float32 and decoded.xyz.shape == (finite.sum(), 3)
    assert decoded.num_dropped == int((~finite).sum())
    for field in layout.fields:
        stored = decoded.fields[field.name].reshape(len(xyz), field.count)
        np.testing.assert_array_equal(stored, layout.values[field.name][finite])
    intensity_name = first_present(INTENSITY_NAMES, layout)
    if intensity_name is None:
        assert decoded.intensity is None
    else:
        np.testing.assert_array_equal(decoded.intensity, layout.values[intensity_name][finite, 0].astype(np.float32))
    time_name = first_present(TIME_NAMES, layout)
    if time_name is None:
        assert decoded.time is None
    else:
        raw_time = layout.values[time_name][finite, 0]
        scale = 1e-9 if np.issubdtype(raw_time.dtype, np.integer) else 1.0
        np.testing.assert_array_equal(decoded.time, raw_time.astype(np.float64) * scale)


@PROPERTY_SETTINGS
@given(layout=layouts(with_non_finite=False), flavour=st.sampled_from(FLAVOURS))
def test_encode_then_decode_round_trips(layout: Layout, flavour: str) -> None:
    xyz = np.concatenate([layout.values[name].astype(np.float32) for name in "xyz"], axis=1)
    extra = {name: values[:, 0] if values.shape[1] == 1 else values for name, values in layout.values.items()}
    extra = {name: values for name, values in extra.items() if name not in "xyz"}
    stamp_ns = 1_700_000_000_123_456_789
    msg = encode_pointcloud2(xyz, stamp_ns=stamp_ns, frame_id="base", extra_fields=extra, flavour=flavour)
    assert stamp_ns_of(msg.header) == stamp_ns and msg.header.frame_id == "base"
    assert msg.is_dense and msg.height == 1 and msg.row_step == msg.point_step * len(xyz)
    decoded = decode_pointcloud2(msg)
    np.testing.assert_array_equal(decoded.xyz, xyz)
    for name, values in extra.items():
        np.testing.assert_array_equal(decoded.fields[name], values)


def structured_points(layout: Layout) -> np.ndarray:
    """``layout`` as a [height, width] numpy structured array with the same offsets and byte order."""
    order = ">" if layout.is_bigendian else "<"
    dtype = np.dtype(
        {
            "names": [f.name for f in layout.fields],
            "formats": [(np.dtype(NUMPY_OF[f.datatype]).newbyteorder(order), (f.count,)) for f in layout.fields],
            "offsets": [f.offset for f in layout.fields],
            "itemsize": layout.point_step,
        }
    )
    points = np.zeros(layout.height * layout.width, dtype=dtype)
    for name, values in layout.values.items():
        points[name] = values
    return points.reshape(layout.height, layout.width)


@PROPERTY_SETTINGS
@given(layout=layouts(with_non_finite=False), flavour=st.sampled_from(FLAVOURS))
def test_structured_encoder_writes_the_reference_bytes(layout: Layout, flavour: str) -> None:
    """Any layout (padding, count, byte order, organised rows) is encoded byte for byte like the reference."""
    msg = structured_to_pointcloud2(
        structured_points(layout),
        stamp_ns=7,
        frame_id="lidar",
        row_padding=layout.row_step - layout.width * layout.point_step,
        flavour=flavour,
    )
    assert bytes(msg.data) == raw_bytes(layout)
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (
        layout.height, layout.width, layout.point_step, layout.row_step
    )
    assert bool(msg.is_bigendian) == layout.is_bigendian and msg.is_dense
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        (f.name, f.offset, f.datatype, f.count) for f in layout.fields
    ]


def mutate(layout: Layout, data: bytes, draw) -> tuple[Layout, bytes]:
    """One random corruption of a layout's header numbers, fields or bytes."""
    uint32 = st.integers(0, 2**32 - 1)
    kind = draw(st.sampled_from(["header", "field", "drop_field", "truncate", "extend", "bytes"]))
    if kind == "header":
        attribute = draw(st.sampled_from(["height", "width", "point_step", "row_step"]))
        return replace(layout, **{attribute: draw(st.one_of(st.integers(0, 64), uint32))}), data
    if kind in ("field", "drop_field"):
        index = draw(st.integers(0, len(layout.fields) - 1))
        fields = list(layout.fields)
        if kind == "drop_field":
            del fields[index]
        else:
            attribute = draw(st.sampled_from(["name", "offset", "datatype", "count"]))
            value = {
                "name": st.text(max_size=3),
                "offset": st.one_of(st.integers(0, 64), uint32),
                "datatype": st.integers(0, 255),
                "count": st.one_of(st.integers(0, 8), uint32),
            }[attribute]
            fields[index] = replace(fields[index], **{attribute: draw(value)})
        return replace(layout, fields=tuple(fields)), data
    if kind == "truncate":
        return layout, data[: draw(st.integers(0, max(len(data) - 1, 0)))]
    if kind == "extend":
        return layout, data + bytes(draw(st.integers(1, 9)))
    corrupted = bytearray(data)
    for position in draw(st.lists(st.integers(0, len(data) - 1), min_size=1, max_size=8)):
        corrupted[position] = draw(st.integers(0, 255))
    return layout, bytes(corrupted)


@PROPERTY_SETTINGS
@given(layout=layouts(), flavour=st.sampled_from(FLAVOURS), data=st.data())
def test_corrupted_messages_raise_only_pointcloud2_error(layout: Layout, flavour: str, data) -> None:
    corrupted, raw = layout, raw_bytes(layout)
    for _ in range(data.draw(st.integers(1, 3))):
        corrupted, raw = mutate(corrupted, raw, data.draw)
    msg = message_of(corrupted, flavour, data=raw)
    try:
        decoded = decode_pointcloud2(msg)
    except PointCloud2Error as err:
        assert str(err)
        return
    assert decoded.xyz.shape[1] == 3 and len(decoded.fields) == len(decoded.xyz)


def simple_layout(**changes) -> Layout:
    """Two points of x, y, z, intensity float32 (point_step 16), with changes applied."""
    fields = tuple(Field(name, 4 * k, 7, 1) for k, name in enumerate(("x", "y", "z", "intensity")))
    values = {f.name: np.arange(2, dtype=np.float32).reshape(2, 1) + k for k, f in enumerate(fields)}
    return replace(Layout(fields, 16, 1, 2, 32, False, values), **changes)


@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize(
    ("changes", "raw", "problem"),
    [
        ({"fields": simple_layout().fields[1:]}, None, "missing field(s) x"),
        ({}, bytes(31), "data length 31"),
        ({"point_step": 12, "row_step": 24}, bytes(24), "point_step 12 is smaller than field 'intensity'"),
        ({"fields": (*simple_layout().fields[:3], Field("intensity", 12, 9, 1))}, bytes(32), "unknown datatype 9"),
        ({"width": 0, "row_step": 0}, b"", "zero points"),
        ({"row_step": 20}, bytes(20), "row_step 20 is smaller"),
    ],
)
def test_malformed_messages_name_the_problem(flavour: str, changes: dict, raw: bytes | None, problem: str) -> None:
    layout = simple_layout(**changes)
    with pytest.raises(PointCloud2Error, match=problem.replace("(", r"\(").replace(")", r"\)")):
        decode_pointcloud2(message_of(layout, flavour, data=raw))


def test_decode_rejects_a_non_cloud() -> None:
    with pytest.raises(PointCloud2Error, match="not a PointCloud2"):
        decode_pointcloud2(object())


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_decode_is_zero_copy_for_a_dense_unpadded_cloud(flavour: str) -> None:
    msg = message_of(simple_layout(), flavour)
    decoded = decode_pointcloud2(msg)
    assert np.shares_memory(decoded.fields, np.frombuffer(msg.data, dtype=np.uint8))


def test_encode_rclpy_serialises_like_rosbags() -> None:
    """The rclpy message, serialised by rclpy, deserialises in rosbags to the rosbags message."""
    store = jazzy_typestore()
    xyz = np.random.default_rng(1).normal(size=(50, 3)).astype(np.float32)
    arguments = dict(stamp_ns=42_000_000_001, frame_id="velo", intensity=np.linspace(0, 1, 50))
    rclpy_msg = encode_pointcloud2(xyz, flavour="rclpy", **arguments)
    rosbags_msg = encode_pointcloud2(xyz, flavour=store, **arguments)
    rclpy_bytes = bytes(serialize_message(rclpy_msg))
    from_rclpy = store.deserialize_cdr(rclpy_bytes, "sensor_msgs/msg/PointCloud2")
    assert bytes(store.serialize_cdr(from_rclpy, "sensor_msgs/msg/PointCloud2")) == bytes(
        store.serialize_cdr(rosbags_msg, "sensor_msgs/msg/PointCloud2")
    )
    back = decode_pointcloud2(deserialize_message(rclpy_bytes, PointCloud2))
    np.testing.assert_array_equal(back.xyz, xyz)
    np.testing.assert_array_equal(back.intensity, arguments["intensity"].astype(np.float32))


@pytest.mark.parametrize(
    ("xyz", "extra", "problem"),
    [
        (np.zeros((3, 2)), {}, "xyz must have shape"),
        (np.zeros((3, 3)), {"x": np.zeros(3)}, "clashes with x, y, z"),
        (np.zeros((3, 3)), {"ring": np.zeros(2)}, "must have shape \\[3\\]"),
        (np.zeros((3, 3)), {"id": np.zeros(3, dtype=np.int64)}, "no PointField datatype"),
    ],
)
def test_encode_rejects_bad_input(xyz: np.ndarray, extra: dict, problem: str) -> None:
    with pytest.raises(PointCloud2Error, match=problem):
        encode_pointcloud2(xyz, stamp_ns=0, frame_id="f", extra_fields=extra)


def test_structured_encoder_rejects_what_no_pointcloud2_can_hold() -> None:
    with pytest.raises(PointCloud2Error, match="missing field\\(s\\) z"):
        structured_to_pointcloud2(np.zeros(2, dtype=[("x", "f4"), ("y", "f4")]), stamp_ns=0, frame_id="f")
    with pytest.raises(PointCloud2Error, match="mix byte orders"):
        mixed = np.zeros(2, dtype=[("x", "<f4"), ("y", "<f4"), ("z", ">f4")])
        structured_to_pointcloud2(mixed, stamp_ns=0, frame_id="f")
    with pytest.raises(PointCloud2Error, match="structured array"):
        structured_to_pointcloud2(np.zeros((2, 3)), stamp_ns=0, frame_id="f")


def test_encode_marks_non_finite_clouds_not_dense_and_decode_reports_them() -> None:
    xyz = np.ones((4, 3), dtype=np.float32)
    xyz[1, 2] = np.nan
    msg = encode_pointcloud2(xyz, stamp_ns=0, frame_id="f", flavour="rosbags")
    assert not msg.is_dense
    decoded = decode_pointcloud2(msg)
    assert decoded.num_dropped == 1 and len(decoded.xyz) == 3


def test_encode_writes_float32_positions_and_intensity_and_bools_as_uint8() -> None:
    """float64 input still gives FLOAT32 x, y, z and intensity (what every consumer expects)."""
    xyz = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    msg = encode_pointcloud2(xyz, stamp_ns=1, frame_id="f", intensity=np.array([0.5, 0.25]),
                             extra_fields={"valid": np.array([True, False])}, flavour="rosbags")
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1), ("valid", 16, 2, 1)]
    assert msg.point_step == 17 and not msg.is_bigendian
    decoded = decode_pointcloud2(msg)
    np.testing.assert_array_equal(decoded.xyz, xyz.astype(np.float32))
    np.testing.assert_array_equal(decoded.intensity, [0.5, 0.25])
    np.testing.assert_array_equal(decoded.fields["valid"], [1, 0])


@pytest.mark.parametrize(("intensity", "extra", "message"), [
    (np.zeros(2), {"intensity": np.zeros(2)}, "intensity given both as argument and in extra_fields"),
    (None, {"rgb": np.zeros((2, 0))}, "field 'rgb' has zero components"),
    (None, {"ring": np.zeros(3)}, r"field 'ring' must have shape \[2\] or \[2, k\]"),
])
def test_encode_refuses_ambiguous_or_misshapen_fields_naming_them(intensity, extra, message) -> None:
    with pytest.raises(PointCloud2Error, match=message):
        encode_pointcloud2(np.zeros((2, 3)), stamp_ns=1, frame_id="f", intensity=intensity, extra_fields=extra,
                           flavour="rosbags")
