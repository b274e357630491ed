"""PCD x, y, z for :func:`dbenet_core.io.read_points`, read here whatever the ``DATA`` kind, and
written (:func:`write_pcd`: binary, x y z float64, so map or UTM coordinates keep sub-mm precision).

The header is checked whole (Open3D can crash on a malformed one; WIDTH x HEIGHT must be POINTS),
then the data is read with its size checked against the header: ``ascii`` lines, ``binary``
records, and ``binary_compressed`` (PCL's LZF stream of the fields one after the other, decompressed
here) whose declared and decompressed sizes must both be POINTS x the bytes of a point. Returns
float64 ``[N, 3]`` metres with the non-finite points of an organised cloud still in
(:func:`dbenet_core.io.read_cloud` drops and counts them).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from dbenet_core.io_records import PointCloudIOError, ascii_points, binary_records, header_lines

PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
             ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
PCD_DATA = ("ascii", "binary", "binary_compressed")


def read_pcd(path: Path) -> np.ndarray:
    """x, y, z of a PCD file as float64 ``[N, 3]`` (non-finite points kept); PointCloudIOError
    naming the file for a malformed header or data that is not the header's count of points."""
    lines, header_size = header_lines(path, b"DATA")
    fields = {line.split()[0]: line.split()[1:] for line in lines if line.split() and not line.startswith("#")}
    try:
        names, types = fields["FIELDS"], fields["TYPE"]
        sizes = [int(size) for size in fields["SIZE"]]
        counts = [int(count) for count in fields.get("COUNT", ["1"] * len(names))]
        count, data = int(fields["POINTS"][0]), fields["DATA"][0]
        width, height = int(fields.get("WIDTH", [count])[0]), int(fields.get("HEIGHT", [1])[0])
    except (KeyError, IndexError, ValueError) as error:
        raise PointCloudIOError(f"{path}: malformed PCD header ({type(error).__name__}: {error})") from None
    codes = [PCD_TYPES.get((kind, size)) for kind, size in zip(types, sizes)]
    if (not len(names) == len(types) == len(sizes) == len(counts) or None in codes or min(counts, default=0) < 1
            or not {"x", "y", "z"} <= set(names) or data not in PCD_DATA):
        raise PointCloudIOError(f"{path}: malformed PCD header (FIELDS {names}, SIZE {sizes}, TYPE {types}, "
                                f"COUNT {counts}, DATA {data!r})")
    if count <= 0:
        raise PointCloudIOError(f"{path}: no points (its header gives {count})")
    if width * height != count:
        raise PointCloudIOError(f"{path}: malformed PCD header (WIDTH {width} x HEIGHT {height} is not POINTS {count})")
    axes = [names.index(axis) for axis in "xyz"]
    if data == "ascii":
        return ascii_points(path, header_size, count, sum(counts), [sum(counts[:field]) for field in axes])
    if data == "binary":
        dtype = np.dtype([(f"f{index}", "<" + code, (n,)) for index, (code, n) in enumerate(zip(codes, counts))])
        records = binary_records(path, header_size, count, dtype)
        return np.stack([records[f"f{field}"][:, 0] for field in axes], axis=1).astype(np.float64)
    field_bytes = [size * n for size, n in zip(sizes, counts)]
    raw = _decompressed_data(path, header_size, count, sum(field_bytes))
    starts = np.cumsum([0] + field_bytes) * count  # field i: its count x COUNT values, one after the other
    return np.stack([np.frombuffer(raw, "<" + codes[field], count * counts[field], int(starts[field]))[:: counts[field]]
                     for field in axes], axis=1).astype(np.float64)


def write_pcd(path: Path, points: np.ndarray) -> None:
    """Write ``[N, 3]`` points (metres) as a binary PCD v0.7 of fields x y z, ``TYPE F`` ``SIZE 8``
    (float64: read back bit for bit by :func:`read_pcd` and by Open3D's tensor reader
    ``open3d.t.io.read_point_cloud``; Open3D's legacy ``open3d.io`` reader (0.20) reads such
    fields as zeros, and PCL's ``PointXYZ`` expects float32)."""
    xyz = np.ascontiguousarray(np.asarray(points, dtype="<f8").reshape(-1, 3))
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 8 8 8\nTYPE F F F\n"
              f"COUNT 1 1 1\nWIDTH {len(xyz)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(xyz)}\nDATA binary\n")
    with Path(path).open("wb") as handle:
        handle.write(header.encode("ascii"))
        handle.write(xyz.tobytes())


def _decompressed_data(path: Path, header_size: int, count: int, point_size: int) -> bytes:
    """The data of a ``binary_compressed`` PCD (uint32 compressed size, uint32 decompressed size,
    LZF stream), refused unless both the declared and the decompressed size are ``count`` points of
    ``point_size`` bytes and the stream lies whole in the file."""
    expected = count * point_size
    with path.open("rb") as handle:
        handle.seek(header_size)
        sizes, stream = handle.read(8), handle.read()
    if len(sizes) < 8:
        raise PointCloudIOError(f"{path}: cut short: no compressed data after its header")
    compressed, declared = struct.unpack("<II", sizes)
    if declared != expected:
        raise PointCloudIOError(f"{path}: its header gives {count} points of {point_size} bytes ({expected} bytes), "
                                f"its compressed data holds {declared} bytes")
    if len(stream) < compressed:
        raise PointCloudIOError(f"{path}: cut short: its compressed data is {compressed} bytes, "
                                f"the file holds {len(stream)} of them")
    try:
        raw = lzf_decompress(stream[:compressed], expected)
    except ValueError as error:
        raise PointCloudIOError(f"{path}: corrupt compressed data ({error})") from None
    if len(raw) != expected:
        raise PointCloudIOError(f"{path}: its header gives {count} points of {point_size} bytes ({expected} bytes), "
                                f"its compressed data decompresses to {len(raw)} bytes")
    return raw


def lzf_decompress(data: bytes, limit: int) -> bytes:
    """The LZF stream ``data`` (liblzf's format, which PCL writes) decompressed; ValueError when it
    is malformed or would exceed ``limit`` bytes. Each control byte ``c`` starts a run of ``c + 1``
    literal bytes (``c < 32``) or a copy of ``(c >> 5) + 2`` bytes (7: plus the next byte) from
    ``((c & 31) << 8) + next byte + 1`` bytes back."""
    out, at, end = bytearray(), 0, len(data)
    while at < end:
        control, at = data[at], at + 1
        if control < 32:
            if at + control + 1 > end:
                raise ValueError(f"a literal run at byte {at - 1} passes the end of the stream")
            out += data[at:at + control + 1]
            at += control + 1
        else:
            length = control >> 5
            if length == 7 and at < end:
                length, at = length + data[at], at + 1
            if at >= end:
                raise ValueError(f"a back-reference at byte {at - 1} passes the end of the stream")
            start, at = len(out) - ((control & 31) << 8) - data[at] - 1, at + 1
            if start < 0:
                raise ValueError(f"a back-reference at byte {at - 2} points before the start of the data")
            length += 2
            chunk = out[start:start + length]
            out += chunk if len(chunk) == length else (chunk * -(-length // len(chunk)))[:length]  # overlapping: repeats
        if len(out) > limit:
            raise ValueError(f"it decompresses to more than {limit} bytes")
    return bytes(out)
