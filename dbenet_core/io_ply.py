"""PLY vertices for :func:`dbenet_core.io.read_points`, the header parsed element by element.

``comment`` / ``obj_info`` lines may stand anywhere in the header (between properties too), and
other elements may come before ``vertex`` (a mesh's faces, a camera): their records are skipped by
size (binary; list properties are walked, in one step when every record has the first one's list
lengths) or by line (ascii), each count checked against the data, so a file cut short is refused
wherever it ends. A vertex element with list properties is left to Open3D with its count checked.
Coordinates are returned as float64 ``[N, 3]`` metres, non-finite values as they are.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from dbenet_core.io_records import PointCloudIOError, ascii_points, binary_records, header_lines

PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2",
             "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4",
             "double": "f8", "float64": "f8"}
PLY_ENDIAN = {"binary_little_endian": "<", "binary_big_endian": ">"}
PLY_FORMATS = ("ascii", *PLY_ENDIAN)
NOTE_WORDS = ("comment", "obj_info")


@dataclass
class PlyElement:
    """One ``element`` of a PLY header: its name, record count and the words of its ``property``
    lines (``[type, name]`` or ``["list", count type, item type, name]``)."""

    name: str
    count: int
    properties: list[list[str]] = field(default_factory=list)

    @property
    def has_lists(self) -> bool:
        return any(words[0] == "list" for words in self.properties)

    def dtype(self, endian: str, lengths: Sequence[int] = ()) -> np.dtype:
        """The numpy dtype of one binary record (property ``i`` is field ``f{i}``, a list's length
        ``n{i}``), the lists holding ``lengths`` items in order."""
        fields, list_lengths = [], iter(lengths)
        for index, words in enumerate(self.properties):
            if words[0] == "list":
                fields += [(f"n{index}", endian + PLY_TYPES[words[1]]),
                           (f"f{index}", endian + PLY_TYPES[words[2]], (next(list_lengths),))]
            else:
                fields.append((f"f{index}", endian + PLY_TYPES[words[0]]))
        return np.dtype(fields)


def read_ply(path: Path) -> np.ndarray:
    """x, y, z of a PLY's vertex element as float64 ``[N, 3]``; PointCloudIOError naming the file
    for a malformed header, a vertex element without x, y, z, or data shorter than the header says."""
    lines, header_size = header_lines(path, b"end_header")
    fmt, elements = parse_header(path, lines)
    index = next((index for index, element in enumerate(elements) if element.name == "vertex"), None)
    if index is None:
        raise PointCloudIOError(f"{path}: no 'element vertex' in its PLY header")
    vertex, before = elements[index], elements[:index]
    if vertex.count == 0:
        raise PointCloudIOError(f"{path}: no points (its header gives 0 vertices)")
    names = [words[-1] for words in vertex.properties]
    if not {"x", "y", "z"} <= set(names):
        raise PointCloudIOError(f"{path}: its vertex element has no x, y and z properties (it has {names})")
    if vertex.has_lists:
        return _read_open3d(path, vertex.count)
    columns = [names.index(axis) for axis in "xyz"]
    if fmt == "ascii":
        skip = sum(element.count for element in before)  # one line per record
        return ascii_points(path, header_size, vertex.count, len(names), columns, skip)
    endian, offset = PLY_ENDIAN[fmt], header_size
    data = path.read_bytes() if any(element.has_lists for element in before) else b""
    for element in before:
        offset = _element_end(path, data, offset, element, endian)
    records = binary_records(path, offset, vertex.count, vertex.dtype(endian))
    return np.stack([records[f"f{column}"] for column in columns], axis=1).astype(np.float64)


def parse_header(path: Path, lines: list[str]) -> tuple[str, list[PlyElement]]:
    """The format and the elements of a PLY header's ``lines`` (``ply`` to ``end_header``)."""
    if not lines or lines[0] != "ply":
        raise PointCloudIOError(f"{path}: not a PLY file (no 'ply' first line)")
    fmt, elements = "", []
    for line in lines[1:-1]:
        words = line.split()
        if not words or words[0] in NOTE_WORDS:
            continue
        if words[0] == "format" and len(words) == 3 and not fmt:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append(PlyElement(words[1], int(words[2])))
        elif words[0] == "property" and elements and _valid_property(words[1:]):
            elements[-1].properties.append(words[1:])
        else:
            raise PointCloudIOError(f"{path}: malformed PLY header line {line!r}")
    if fmt not in PLY_FORMATS:
        raise PointCloudIOError(f"{path}: unknown PLY format {fmt!r}")
    return fmt, elements


def _valid_property(words: list[str]) -> bool:
    if len(words) == 2:
        return words[0] in PLY_TYPES
    return (len(words) == 4 and words[0] == "list" and PLY_TYPES.get(words[1], "f")[0] in "iu"
            and words[2] in PLY_TYPES)


def _element_end(path: Path, data: bytes, offset: int, element: PlyElement, endian: str) -> int:
    """The byte offset just after the binary records of ``element``, which start at ``offset``."""
    if element.has_lists:
        return _list_records_end(path, data, offset, element, endian)
    end = offset + element.count * element.dtype(endian).itemsize
    size = path.stat().st_size
    if end > size:
        raise PointCloudIOError(f"{path}: cut short in its {element.count} {element.name!r} records before the "
                                f"vertices ({end - offset} bytes, the file holds {max(size - offset, 0)})")
    return end


def _list_records_end(path: Path, data: bytes, offset: int, element: PlyElement, endian: str) -> int:
    """:func:`_element_end` of an element with list properties: in one step when every record has
    the first record's list lengths (a triangle mesh), else record by record."""
    if element.count == 0:
        return offset
    _, lengths = _walk_record(path, data, offset, element, endian, 0)
    dtype = element.dtype(endian, lengths)
    end = offset + element.count * dtype.itemsize
    if end <= len(data):
        records = np.frombuffer(data, dtype, element.count, offset)
        counted = [f"n{index}" for index, words in enumerate(element.properties) if words[0] == "list"]
        if all(np.all(records[name] == length) for name, length in zip(counted, lengths)):
            return end
    for index in range(element.count):
        offset, _ = _walk_record(path, data, offset, element, endian, index)
    return offset


def _walk_record(path: Path, data: bytes, offset: int, element: PlyElement, endian: str,
                 index: int) -> tuple[int, list[int]]:
    """The end of record ``index`` of ``element`` at ``offset`` in ``data`` and its list lengths."""
    lengths = []
    for words in element.properties:
        if words[0] != "list":
            offset += np.dtype(PLY_TYPES[words[0]]).itemsize
            continue
        counter = struct.Struct(endian + np.dtype(PLY_TYPES[words[1]]).char)
        if offset + counter.size > len(data):
            raise _cut_in_record(path, element, index)
        (length,) = counter.unpack_from(data, offset)
        if length < 0:
            raise PointCloudIOError(f"{path}: {element.name!r} record {index} has a list of {length} items")
        lengths.append(length)
        offset += counter.size + length * np.dtype(PLY_TYPES[words[2]]).itemsize
    if offset > len(data):
        raise _cut_in_record(path, element, index)
    return offset, lengths


def _cut_in_record(path: Path, element: PlyElement, index: int) -> PointCloudIOError:
    return PointCloudIOError(f"{path}: cut short in {element.name!r} record {index} of {element.count}, before the vertices")


def _read_open3d(path: Path, expected: int) -> np.ndarray:
    """Points read by Open3D, refused unless they are the ``expected`` count of the file's header
    (Open3D reports a failed or short read only on its log)."""
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
    points = np.asarray(cloud.points, dtype=np.float64)
    if len(points) == 0:
        raise PointCloudIOError(f"{path}: no points could be read (empty or malformed {path.suffix} file)")
    if len(points) != expected:
        raise PointCloudIOError(f"{path}: its header gives {expected} points, {len(points)} could be read")
    return points
