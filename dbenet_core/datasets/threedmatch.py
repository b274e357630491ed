"""The 3DMatch / 3DLoMatch test layout: fragments, gt.log and gt.info.

Layout of a data set root (the benchmark files are those of ../shared/data/3dmatch/benchmarks)::

    <root>/fragments/<scene>/cloud_bin_<i>.ply | .npy       fragment i, in its own frame (metres)
    <root>/benchmarks/<3DMatch|3DLoMatch>/<scene>/gt.log    "i j N" + 4x4 T_i_j (maps fragment j into i)
    <root>/benchmarks/<3DMatch|3DLoMatch>/<scene>/gt.info   "i j N" + 6x6 information matrix

Fragments directly under ``<root>/<scene>/`` (the FCGF ``threedmatch_test`` layout) are found too.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dbenet_core.errors import InputError
from dbenet_core.io import read_points

BENCHMARKS = ("3DMatch", "3DLoMatch")
FRAGMENT_SUFFIXES = (".ply", ".npy")


class ThreeDMatchError(InputError):
    """A missing or malformed 3DMatch file or folder; the message names it."""


@dataclass
class GroundTruthPair:
    """One benchmark pair: fragment ``i`` (target) and ``j`` (source) of a scene with ``num_fragments``
    fragments, ``T_i_j`` (4x4, maps fragment j into fragment i) and its 6x6 information matrix (or None)."""

    scene: str
    i: int
    j: int
    num_fragments: int
    transformation: np.ndarray
    information: np.ndarray | None = None


def _read_blocks(path: Path, rows: int) -> list[tuple[tuple[int, int, int], np.ndarray]]:
    """Blocks of a gt.log / gt.info file: a header line "i j N" followed by ``rows`` rows of numbers."""
    try:
        lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    except OSError as error:
        raise ThreeDMatchError(f"cannot read {path}: {error}") from None
    if len(lines) % (rows + 1):
        raise ThreeDMatchError(f"{path}: {len(lines)} lines is not a whole number of {rows + 1}-line blocks")
    blocks = []
    for start in range(0, len(lines), rows + 1):
        try:
            header = tuple(int(value) for value in lines[start])
            matrix = np.array([[float(value) for value in row] for row in lines[start + 1 : start + rows + 1]])
        except ValueError:
            raise ThreeDMatchError(f"{path}: block at line {start + 1} is not numeric") from None
        if len(header) != 3 or matrix.shape != (rows, rows):
            raise ThreeDMatchError(f"{path}: block at line {start + 1} is not 'i j N' followed by a {rows}x{rows} matrix")
        blocks.append((header, matrix))
    return blocks


def read_gt_log(path: str | Path, scene: str = "") -> list[GroundTruthPair]:
    """Pairs of a gt.log file (information matrices left None)."""
    return [GroundTruthPair(scene, i, j, n, matrix) for (i, j, n), matrix in _read_blocks(Path(path), 4)]


def read_gt_info(path: str | Path) -> dict[tuple[int, int], np.ndarray]:
    """6x6 information matrices of a gt.info file by ``(i, j)``."""
    return {(i, j): matrix for (i, j, _), matrix in _read_blocks(Path(path), 6)}


def _write_blocks(path: Path, entries: list[tuple[tuple[int, int, int], np.ndarray]]) -> None:
    text = []
    for (i, j, n), matrix in entries:
        text.append(f"{i}\t {j}\t {n}\t\n")
        text.extend("\t ".join(f"{value:.8e}" for value in row) + "\t\n" for row in matrix)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(text))


def write_ground_truth(folder: str | Path, pairs: list[GroundTruthPair]) -> None:
    """Write ``gt.log`` (and ``gt.info`` when every pair has an information matrix) into ``folder``."""
    folder = Path(folder)
    _write_blocks(folder / "gt.log", [((p.i, p.j, p.num_fragments), p.transformation) for p in pairs])
    if pairs and all(pair.information is not None for pair in pairs):
        _write_blocks(folder / "gt.info", [((p.i, p.j, p.num_fragments), p.information) for p in pairs])


class ThreeDMatchTest:
    """The test set of one benchmark (``3DMatch`` or ``3DLoMatch``) under ``root``."""

    def __init__(self, root: str | Path, benchmark: str = "3DMatch") -> None:
        if benchmark not in BENCHMARKS:
            raise ThreeDMatchError(f"unknown benchmark {benchmark!r}; expected one of {BENCHMARKS}")
        self.root = Path(root)
        self.benchmark = benchmark
        self.benchmark_dir = self.root / "benchmarks" / benchmark
        if not self.benchmark_dir.is_dir():
            raise ThreeDMatchError(f"{self.benchmark_dir}: no such benchmark folder")
        self.scenes = sorted(path.parent.name for path in self.benchmark_dir.glob("*/gt.log"))
        if not self.scenes:
            raise ThreeDMatchError(f"{self.benchmark_dir}: no <scene>/gt.log files")

    def pairs(self, scene: str) -> list[GroundTruthPair]:
        """The benchmark pairs of ``scene`` with their information matrices (None without gt.info)."""
        folder = self.benchmark_dir / scene
        pairs = read_gt_log(folder / "gt.log", scene)
        info_path = folder / "gt.info"
        information = read_gt_info(info_path) if info_path.is_file() else {}
        for pair in pairs:
            pair.information = information.get((pair.i, pair.j))
        return pairs

    def fragment_path(self, scene: str, index: int) -> Path:
        """The file of fragment ``index`` of ``scene`` (``.ply`` preferred over ``.npy``)."""
        for folder in (self.root / "fragments" / scene, self.root / scene):
            for suffix in FRAGMENT_SUFFIXES:
                path = folder / f"cloud_bin_{index}{suffix}"
                if path.is_file():
                    return path
        raise ThreeDMatchError(f"fragment cloud_bin_{index} of scene {scene} not found under {self.root}")

    def fragment(self, scene: str, index: int) -> np.ndarray:
        """``[N, 3]`` float64 points of fragment ``index`` of ``scene`` (metres, fragment frame)."""
        return read_points(self.fragment_path(scene, index))
