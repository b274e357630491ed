"""Indoor / industrial sites like the Hilti SLAM data's (world frame, z up, metres).

A site is a chain of axis-aligned cells, starting with a hall: corridors (2-4 m wide, 2.6-3.5 m
high) and halls (7-20 m wide, 4.5-10 m high), each joined to the next through an opening in their shared wall; the
chain runs in +x and +y only and cells never overlap. A walking path runs through the openings.
Halls hold column grids, roof beams, machines, tanks, pallet racks, pallets, stairs up to a
mezzanine and pipe runs; corridors hold ceiling pipes, ducts, cable trays, doors and cabinets;
people stand or walk everywhere. Nothing is placed within ``clearance`` metres of the path.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dbenet_core.synthetic.meshes import MeshBuilder, SceneMesh, box, cylinder, pose
from dbenet_core.synthetic.props import add_parts, pallet_with_load, person

_WALL = 0.2


@dataclass
class Cell:
    """A corridor or hall: floor rectangle ``low`` .. ``high`` (x, y metres), ceiling ``height``,
    and its wall openings as (side, start, stop, top) with side 0..3 = x low, x high, y low, y high."""

    low: np.ndarray
    high: np.ndarray
    height: float
    kind: str
    openings: list[tuple[int, float, float, float]] = field(default_factory=list)

    def overlaps(self, other: "Cell", margin: float = 0.5) -> bool:
        """Whether the rectangles (grown by ``margin`` metres) intersect."""
        return bool(np.all(self.low - margin < other.high) and np.all(other.low - margin < self.high))


def _random_cell(rng: np.random.Generator, kind: str) -> tuple[float, float, float]:
    """Length along the path, width across it and height (metres) of a new cell."""
    if kind == "corridor":
        return rng.uniform(8.0, 25.0), rng.uniform(2.0, 4.0), rng.uniform(2.6, 3.5)
    return rng.uniform(10.0, 30.0), rng.uniform(7.0, 20.0), rng.uniform(4.5, 10.0)


def site_cells(rng: np.random.Generator, path_length: float) -> tuple[list[Cell], np.ndarray]:
    """Cells whose chain is at least ``path_length`` metres long, and the path's waypoints [K, 2]."""
    kind = "hall"
    length, width, height = _random_cell(rng, kind)
    cells = [Cell(np.array([0.0, -width / 2]), np.array([length, width / 2]), height, kind)]
    waypoints = [np.array([1.0, 0.0])]
    walked, last_axis = 0.0, 0
    while walked < path_length:
        current = cells[-1]
        kind = "hall" if current.kind == "corridor" and rng.random() < 0.6 else "corridor"
        for _ in range(20):
            axis = int(rng.integers(2)) if len(cells) > 1 else 0
            other = 1 - axis
            length, width, height = _random_cell(rng, kind)
            centre = rng.uniform(current.low[other] + 0.7, current.high[other] - 0.7)
            low, high = np.empty(2), np.empty(2)
            low[axis], high[axis] = current.high[axis], current.high[axis] + length
            low[other] = max(centre - width * rng.uniform(0.2, 0.8), current.low[other])
            high[other] = low[other] + width
            shared = (max(low[other], current.low[other]), min(high[other], current.high[other]))
            cell = Cell(low, high, height, kind)
            if shared[1] - shared[0] > 1.4 and not any(cell.overlaps(c) for c in cells[:-1]):
                break
        else:
            break
        door = min(shared[1] - shared[0] - 0.3, rng.uniform(1.2, 4.0))
        start = rng.uniform(shared[0] + 0.1, shared[1] - 0.1 - door)
        top = min(current.height, height) - rng.uniform(0.0, 0.5)
        current.openings.append((2 * axis + 1, start, start + door, top))
        cell.openings.append((2 * axis, start, start + door, top))
        through = np.empty(2)
        through[axis], through[other] = current.high[axis], start + door / 2
        before, after = through.copy(), through.copy()
        before[axis] -= 1.5
        after[axis] += 1.5
        walked += float(np.linalg.norm(before - waypoints[-1])) + 3.0
        waypoints += [before, through, after]
        cells.append(cell)
        last_axis = axis
    last = cells[-1]
    direction = np.eye(2)[last_axis]
    waypoints.append(np.clip(waypoints[-1] + direction * 0.7 * (last.high - last.low), last.low + 1.0, last.high - 1.0))
    return cells, np.array(waypoints)


def resample_path(waypoints: np.ndarray, spacing: float, smoothing: float = 1.0) -> np.ndarray:
    """Points [M, 2] every ``spacing`` metres along the polyline ``waypoints`` [K, 2], its corners
    rounded by a moving average over ``smoothing`` metres."""
    steps = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(steps)])
    fine = np.arange(0.0, s[-1], 0.05)
    xy = np.stack([np.interp(fine, s, waypoints[:, i]) for i in range(2)], axis=1)
    window = max(1, int(smoothing / 0.05))
    kernel = np.ones(window) / window
    padded = np.concatenate([np.repeat(xy[:1], window, 0), xy, np.repeat(xy[-1:], window, 0)])
    smooth = np.stack([np.convolve(padded[:, i], kernel, mode="same")[window:-window] for i in range(2)], axis=1)
    step = np.linalg.norm(np.diff(smooth, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(step)])
    target = np.arange(0.0, arc[-1], spacing)
    return np.stack([np.interp(target, arc, smooth[:, i]) for i in range(2)], axis=1)


class SiteBuilder:
    """Places structure and equipment of the cells into a :class:`MeshBuilder`, away from the path."""

    def __init__(self, cells: list[Cell], path: np.ndarray, rng: np.random.Generator, clearance: float = 0.9):
        self.cells, self.path, self.rng, self.clearance = cells, path, rng, clearance
        self.mesh = MeshBuilder()

    def put(self, mesh, T: np.ndarray, color, reflectivity: float = 0.5) -> None:
        """Place ``mesh`` at T_world_object with an RGB ``color`` and a LiDAR ``reflectivity``."""
        self.mesh.add(mesh, T, reflectivity, color)

    def free(self, xy: np.ndarray, radius: float) -> bool:
        """Whether a footprint of ``radius`` metres at ``xy`` keeps the clearance from the path."""
        return bool(np.min(np.linalg.norm(self.path - xy, axis=1)) > radius + self.clearance)

    def spot(self, cell: Cell, radius: float, margin: float = 0.0, tries: int = 30) -> np.ndarray | None:
        """A random free floor position of ``cell`` for a footprint of ``radius`` (or None)."""
        if not np.all(cell.high - cell.low > 2 * (radius + margin)):
            return None
        for _ in range(tries):
            xy = self.rng.uniform(cell.low + radius + margin, cell.high - radius - margin)
            if self.free(xy, radius):
                return xy
        return None

    def add_shell(self, cell: Cell) -> None:
        """Floor and ceiling slabs and four walls with the cell's openings (lintels above them)."""
        rng = self.rng
        size, mid = cell.high - cell.low, (cell.high + cell.low) / 2
        concrete = np.full(3, rng.uniform(0.45, 0.75))
        self.put(box(size[0] + 2 * _WALL, size[1] + 2 * _WALL, _WALL), pose(0.0, (*mid, -_WALL / 2)), concrete * 0.8, 0.3)
        self.put(box(size[0] + 2 * _WALL, size[1] + 2 * _WALL, _WALL), pose(0.0, (*mid, cell.height + _WALL / 2)), concrete, 0.4)
        for side in range(4):
            axis = 1 - side // 2  # the axis the wall runs along
            fixed = (cell.low, cell.high)[side % 2][side // 2] + (_WALL / 2 if side % 2 else -_WALL / 2)
            lo, hi = cell.low[axis] - _WALL, cell.high[axis] + _WALL
            cuts = sorted((o[1], o[2], o[3]) for o in cell.openings if o[0] == side)
            pieces, start = [], lo
            for begin, stop, top in cuts:
                pieces.append((start, begin, 0.0, cell.height))
                pieces.append((begin, stop, top, cell.height))
                start = stop
            pieces.append((start, hi, 0.0, cell.height))
            for a, b, z0, z1 in pieces:
                if b - a > 1e-3 and z1 - z0 > 1e-3:
                    centre, extent = np.empty(3), np.empty(3)
                    centre[axis], centre[1 - axis], centre[2] = (a + b) / 2, fixed, (z0 + z1) / 2
                    extent[axis], extent[1 - axis], extent[2] = b - a, _WALL, z1 - z0
                    self.put(box(*extent), pose(0.0, centre), concrete, 0.45)

    def add_pipes(self, cell: Cell, count: int) -> None:
        """Runs of parallel pipes (and sometimes a duct or cable tray) under the ceiling along the cell's long axis."""
        rng = self.rng
        size = cell.high - cell.low
        axis = int(np.argmax(size))
        offset = rng.uniform(0.2, 0.6)
        for k in range(count):
            radius = rng.uniform(0.025, 0.2)
            across = cell.low[1 - axis] + offset + 0.5 * k * rng.uniform(0.5, 1.0)
            if across > cell.high[1 - axis] - 0.2:
                break
            z = cell.height - rng.uniform(0.25, 0.8)
            centre = np.empty(3)
            centre[axis], centre[1 - axis], centre[2] = (cell.low[axis] + cell.high[axis]) / 2, across, z
            T = pose(0.0 if axis == 0 else np.pi / 2, centre, pitch=np.pi / 2)
            self.put(cylinder(radius, size[axis], resolution=12), T, rng.uniform(0.2, 0.9, 3), rng.uniform(0.3, 0.9))
        if rng.random() < 0.5:
            duct = rng.uniform([0.4, 0.25], [1.0, 0.6])
            centre = np.empty(3)
            centre[axis], centre[1 - axis], centre[2] = ((cell.low[axis] + cell.high[axis]) / 2,
                                                         cell.high[1 - axis] - duct[0] / 2 - 0.1, cell.height - duct[1] / 2 - 0.1)
            extent = np.empty(3)
            extent[axis], extent[1 - axis], extent[2] = size[axis], duct[0], duct[1]
            self.put(box(*extent), pose(0.0, centre), np.full(3, 0.75), 0.8)

    def add_columns_and_beams(self, cell: Cell) -> None:
        """A grid of square columns (every 5-8 m, skipping the path) and roof beams across the hall."""
        rng = self.rng
        spacing, width = rng.uniform(5.0, 8.0), rng.uniform(0.3, 0.6)
        for x in np.arange(cell.low[0] + spacing / 2, cell.high[0], spacing):
            for y in np.arange(cell.low[1] + spacing / 2, cell.high[1], spacing):
                if self.free(np.array([x, y]), width):
                    self.put(box(width, width, cell.height), pose(0.0, (x, y, cell.height / 2)), np.full(3, 0.6), 0.5)
        axis = int(np.argmin(cell.high - cell.low))
        for along in np.arange(cell.low[1 - axis] + 2.0, cell.high[1 - axis], rng.uniform(4.0, 7.0)):
            centre, extent = np.empty(3), np.empty(3)
            centre[axis], centre[1 - axis], centre[2] = (cell.low[axis] + cell.high[axis]) / 2, along, cell.height - 0.35
            extent[axis], extent[1 - axis], extent[2] = cell.high[axis] - cell.low[axis], 0.25, 0.7
            self.put(box(*extent), pose(0.0, centre), np.full(3, 0.5), 0.6)

    def add_machine(self, cell: Cell) -> None:
        """A machine: a base block, a housing, a motor cylinder, a control cabinet, sometimes a tank."""
        rng = self.rng
        size = rng.uniform([1.0, 0.8, 0.8], [4.0, 2.5, 2.5])
        xy = self.spot(cell, float(np.linalg.norm(size[:2])) / 2 + 0.5)
        if xy is None:
            return
        T = pose(rng.choice([0.0, np.pi / 2]) + rng.uniform(-0.05, 0.05), (*xy, 0.0))
        color = rng.uniform(0.1, 0.9, 3)
        self.put(box(size[0], size[1], 0.3), T @ pose(0.0, (0.0, 0.0, 0.15)), np.full(3, 0.3))
        self.put(box(size[0] * 0.8, size[1] * 0.8, size[2]), T @ pose(0.0, (0.0, 0.0, 0.3 + size[2] / 2)), color, 0.7)
        motor = rng.uniform(0.2, 0.45)
        self.put(cylinder(motor, size[0] * 0.4, resolution=16),
                 T @ pose(0.0, (size[0] * 0.2, size[1] * 0.4 + motor, 0.3 + motor), pitch=np.pi / 2), color * 0.7, 0.6)
        self.put(box(0.6, 0.4, 1.8), T @ pose(0.0, (-size[0] / 2 - 0.4, 0.0, 0.9)), np.array([0.8, 0.8, 0.75]), 0.8)
        if rng.random() < 0.5:
            tank = rng.uniform(0.4, 1.0)
            self.put(cylinder(tank, size[2] * 1.2, resolution=20),
                     T @ pose(0.0, (0.0, 0.0, 0.3 + size[2] + size[2] * 0.6)), np.full(3, 0.8), 0.9)

    def add_rack(self, cell: Cell) -> None:
        """A pallet rack along the cell's long axis: uprights, beams at 2-4 levels, loaded pallets."""
        rng = self.rng
        bays, levels = int(rng.integers(2, 6)), int(rng.integers(2, 5))
        bay, depth, level_height = 2.7, 1.1, min(1.8, (cell.height - 0.5) / levels)
        xy = self.spot(cell, bays * bay / 2 + 0.3)
        if xy is None:
            return
        T = pose(rng.choice([0.0, np.pi / 2]), (*xy, 0.0))
        blue, orange = np.array([0.1, 0.2, 0.7]), np.array([0.9, 0.45, 0.1])
        for x in np.linspace(-bays * bay / 2, bays * bay / 2, bays + 1):
            for y in (-depth / 2, depth / 2):
                self.put(box(0.08, 0.08, levels * level_height), T @ pose(0.0, (x, y, levels * level_height / 2)), blue, 0.7)
        for level in range(levels):
            z = 0.15 + level * level_height
            for y in (-depth / 2, depth / 2):
                self.put(box(bays * bay, 0.05, 0.12), T @ pose(0.0, (0.0, y, z)), orange, 0.8)
            for x in np.linspace(-bays * bay / 2 + bay / 2, bays * bay / 2 - bay / 2, bays):
                if rng.random() < 0.75:
                    add_parts(self.mesh, pallet_with_load(rng), T @ pose(np.pi / 2, (x + rng.uniform(-0.3, 0.3), 0.0, z + 0.06)))

    def add_stairs(self, cell: Cell) -> None:
        """A straight flight of 0.18 m steps up to a mezzanine on columns, with handrails."""
        rng = self.rng
        rise = min(cell.height - 2.2, rng.uniform(2.5, 4.0))
        if rise < 1.5:
            return
        steps = int(rise / 0.18)
        run, width, deck = steps * 0.28, rng.uniform(0.9, 1.4), rng.uniform(2.5, 4.0)
        xy = self.spot(cell, (run + deck) / 2 + 0.5)
        if xy is None:
            return
        T = pose(rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2]), (*xy, 0.0))
        steel, yellow = np.full(3, 0.4), np.array([0.9, 0.8, 0.1])
        x0 = -(run + deck) / 2
        for k in range(steps):
            self.put(box(0.3, width, 0.04), T @ pose(0.0, (x0 + k * 0.28 + 0.15, 0.0, (k + 1) * 0.18)), steel, 0.6)
        slope = np.arctan2(rise, run)
        for y in (-width / 2, width / 2):
            self.put(box(np.hypot(run, rise), 0.04, 0.04),
                     T @ pose(0.0, (x0 + run / 2, y, rise / 2 + 1.0), pitch=-slope), yellow, 0.9)
        self.put(box(deck, width * 2.0, 0.15), T @ pose(0.0, (x0 + run + deck / 2, width / 2, rise)), steel, 0.5)
        for x in (x0 + run + 0.1, x0 + run + deck - 0.1):
            for y in (-width / 2, width * 1.5):
                self.put(box(0.12, 0.12, rise), T @ pose(0.0, (x, y, rise / 2)), steel, 0.5)
        self.put(box(deck, 0.04, 0.04), T @ pose(0.0, (x0 + run + deck / 2, width * 1.5, rise + 1.0)), yellow, 0.9)

    def add_corridor_details(self, cell: Cell) -> None:
        """Door leaves in recesses, wall cabinets and extinguishers along the corridor's long walls."""
        rng = self.rng
        axis = int(np.argmax(cell.high - cell.low))
        for side_value in (cell.low[1 - axis], cell.high[1 - axis]):
            inward = 1.0 if side_value == cell.low[1 - axis] else -1.0
            for along in np.arange(cell.low[axis] + rng.uniform(1.0, 4.0), cell.high[axis] - 1.0, rng.uniform(3.0, 8.0)):
                centre, extent = np.empty(3), np.empty(3)
                if rng.random() < 0.6:  # a door, 5 cm proud of the wall
                    centre[axis], centre[1 - axis], centre[2] = along, side_value + inward * 0.025, 1.05
                    extent[axis], extent[1 - axis], extent[2] = 1.0, 0.05, 2.1
                    self.put(box(*extent), pose(0.0, centre), rng.uniform(0.3, 0.8, 3), 0.6)
                else:  # a cabinet or an extinguisher box
                    depth = rng.uniform(0.15, 0.45)
                    centre[axis], centre[1 - axis], centre[2] = along, side_value + inward * depth / 2, rng.uniform(0.6, 1.4)
                    extent[axis], extent[1 - axis], extent[2] = rng.uniform(0.4, 1.2), depth, rng.uniform(0.4, 1.2)
                    if self.free(centre[:2], 0.3):
                        self.put(box(*extent), pose(0.0, centre), rng.uniform(0.2, 0.9, 3), 0.7)

    def add_people(self, cell: Cell, count: int) -> None:
        """``count`` people standing or walking off the path."""
        for _ in range(count):
            xy = self.spot(cell, 0.3)
            if xy is not None:
                add_parts(self.mesh, person(self.rng), pose(self.rng.uniform(-np.pi, np.pi), (*xy, 0.0)))


def site_scene(rng: np.random.Generator, path_length: float) -> tuple[SceneMesh, np.ndarray]:
    """A random industrial site with a walking path of at least ``path_length`` metres:
    the mesh (world frame) and the path's waypoints [K, 2] (metres)."""
    cells, waypoints = site_cells(rng, path_length)
    builder = SiteBuilder(cells, resample_path(waypoints, 0.25), rng)
    for cell in cells:
        builder.add_shell(cell)
        area = float(np.prod(cell.high - cell.low))
        builder.add_pipes(cell, int(rng.integers(1, 6)))
        if cell.kind == "hall":
            builder.add_columns_and_beams(cell)
            for _ in range(int(rng.integers(2, 4 + area // 25))):
                (builder.add_machine, builder.add_rack)[int(rng.integers(2))](cell)
            if rng.random() < 0.5:
                builder.add_stairs(cell)
            for _ in range(int(area // 20)):
                xy = builder.spot(cell, 0.8)
                if xy is not None:
                    add_parts(builder.mesh, pallet_with_load(rng), pose(rng.uniform(-np.pi, np.pi), (*xy, 0.0)))
        else:
            builder.add_corridor_details(cell)
        builder.add_people(cell, int(rng.poisson(area / 60.0)))
    return builder.mesh.build(), waypoints
