"""The bytes of a PLY / PCD file, shared by :mod:`dbenet_core.io_ply` and :mod:`dbenet_core.io_pcd`:
the header's lines, binary records and ASCII rows, each count checked against what the file
holds; and :class:`PointCloudIOError`, the error of every cloud and transform file
(:mod:`dbenet_core.io`), naming the file and the problem.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dbenet_core.errors import InputError

HEADER_LIMIT = 65536  # bytes searched for the end of a PLY / PCD header


class PointCloudIOError(InputError):
    """A point-cloud or transform file is missing, malformed or of an unsupported type."""


def header_lines(path: Path, end: bytes) -> tuple[list[str], int]:
    """The text lines of a PLY / PCD header up to the line starting with ``end`` and the header's size in bytes."""
    with path.open("rb") as handle:
        head = handle.read(HEADER_LIMIT)
    lines, offset = [], 0
    for raw in head.splitlines(keepends=True):
        offset += len(raw)
        line = raw.decode("ascii", errors="replace").strip()
        lines.append(line)
        if line.startswith(end.decode()):
            return lines, offset
    raise PointCloudIOError(f"{path}: no {end.decode()!r} line in the first {HEADER_LIMIT} bytes: not a valid header")


def binary_records(path: Path, offset: int, count: int, dtype: np.dtype) -> np.ndarray:
    """``count`` records of ``dtype`` from byte ``offset``; PointCloudIOError when the file holds fewer."""
    available = max(path.stat().st_size - offset, 0)
    if available < count * dtype.itemsize:
        raise PointCloudIOError(
            f"{path}: cut short: its header gives {count} points ({count * dtype.itemsize} bytes), "
            f"the file holds {available} bytes of them ({available // dtype.itemsize} whole points)")
    return np.fromfile(path, dtype=dtype, count=count, offset=offset)


def ascii_points(path: Path, header_size: int, count: int, width: int, columns: list[int], skip: int = 0) -> np.ndarray:
    """x, y, z (at ``columns``) as float64 of the ``count`` text lines that follow the header and
    ``skip`` lines of other records, each line of at least ``width`` numbers."""
    with path.open("rb") as handle:
        handle.seek(header_size)
        rows = [line.split() for line in handle.read().decode("ascii", errors="replace").splitlines() if line.strip()]
    if len(rows) < skip + count:
        after = f" after {skip} lines of other elements" if skip else ""
        raise PointCloudIOError(f"{path}: cut short: its header gives {count} points{after}, "
                                f"the file holds {max(len(rows) - skip, 0)} lines")
    points = np.empty((count, 3), dtype=np.float64)
    for index, row in enumerate(rows[skip:skip + count]):
        try:
            if len(row) < width:
                raise ValueError(f"{len(row)} values, {width} properties")
            points[index] = [float(row[column]) for column in columns]
        except ValueError as error:
            raise PointCloudIOError(f"{path}: point {index} is not {width} numbers ({error})") from None
    return points
