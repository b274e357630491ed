"""Indoor rooms with furniture and clutter at real scales (world frame, z up, metres).

A room is a box of walls, floor and ceiling with wall details (baseboards, a door frame, a window
frame, pictures, sometimes a pillar), furniture placed against the walls or in the room (tables with
chairs, shelves with books, sofas, cabinets, stacks of boxes) and small clutter (boxes, cylinders,
spheres, tori) on furniture tops and on the floor. A disk around the room's free centre is kept
empty for the camera path.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from dbenet_core.synthetic.meshes import MeshBuilder, SceneMesh, box, cylinder, ellipsoid, pose, torus

_WALL = 0.1


@dataclass
class Footprint:
    """An oriented rectangle on the floor: centre (x, y), half extents along its own axes, yaw (rad)."""

    centre: np.ndarray
    half_extents: np.ndarray
    yaw: float

    def radius(self) -> float:
        """Radius (metres) of the circle through the corners."""
        return float(np.linalg.norm(self.half_extents))


@dataclass
class Room:
    """Inner room extents (metres): the floor spans [0, size_x] x [0, size_y], the ceiling is at ``height``."""

    size_x: float
    size_y: float
    height: float
    free_centre: np.ndarray
    free_radius: float
    occupied: list[Footprint] = field(default_factory=list)

    def fits(self, footprint: Footprint) -> bool:
        """Whether ``footprint`` stays inside the walls, off the camera disk and off other furniture."""
        corners = _corners(footprint)
        if corners.min() < 0.0 or np.any(corners.max(0) > (self.size_x, self.size_y)):
            return False
        if np.linalg.norm(footprint.centre - self.free_centre) < self.free_radius + footprint.radius():
            return False
        return all(
            np.linalg.norm(footprint.centre - other.centre) > 0.85 * (footprint.radius() + other.radius())
            for other in self.occupied
        )


def _corners(footprint: Footprint) -> np.ndarray:
    c, s = np.cos(footprint.yaw), np.sin(footprint.yaw)
    hx, hy = footprint.half_extents
    local = np.array([[hx, hy], [hx, -hy], [-hx, hy], [-hx, -hy]])
    return footprint.centre + local @ np.array([[c, s], [-s, c]])


class RoomBuilder:
    """Places the structure, furniture and clutter of one room into a :class:`MeshBuilder`."""

    def __init__(self, room: Room, rng: np.random.Generator) -> None:
        self.room = room
        self.rng = rng
        self.mesh = MeshBuilder()

    def put(self, mesh: tuple[np.ndarray, np.ndarray], T_world_object: np.ndarray, color: np.ndarray) -> None:
        """Place ``mesh`` at ``T_world_object`` (indoor materials: a colour, a uniform reflectivity of 0.5)."""
        self.mesh.add(mesh, T_world_object, 0.5, color)

    def put_in(self, frame: np.ndarray, mesh: tuple[np.ndarray, np.ndarray], offset: tuple[float, float, float],
               color: np.ndarray) -> None:
        """Place ``mesh`` at ``offset`` (metres) in a furniture item's own frame ``frame`` (T_world_item)."""
        self.put(mesh, frame @ pose(0.0, offset), color)

    def add_structure(self) -> None:
        """Floor, ceiling, four walls, baseboards, a door frame, a window frame, pictures, maybe a pillar."""
        rng, room = self.rng, self.room
        sx, sy, h = room.size_x, room.size_y, room.height
        floor_color, wall_color = rng.uniform(0.2, 0.7, 3), np.full(3, rng.uniform(0.6, 0.95))
        self.put(box(sx + 2 * _WALL, sy + 2 * _WALL, _WALL), pose(0.0, (sx / 2, sy / 2, -_WALL / 2)), floor_color)
        self.put(box(sx + 2 * _WALL, sy + 2 * _WALL, _WALL), pose(0.0, (sx / 2, sy / 2, h + _WALL / 2)), wall_color)
        for wall in range(4):
            frame, length = self.wall_frame(wall)
            self.put_in(frame, box(length, _WALL, h), (0.0, -_WALL / 2, h / 2), wall_color)
            self.put_in(frame, box(length, 0.02, 0.1), (0.0, 0.01, 0.05), wall_color * 0.7)
        self.add_wall_details()
        if rng.random() < 0.5:
            corner = rng.uniform([0.8, 0.8], [sx - 0.8, sy - 0.8])
            pillar = Footprint(corner, np.array([0.2, 0.2]), 0.0)
            if room.fits(pillar):
                room.occupied.append(pillar)
                self.put(box(0.4, 0.4, h), pose(0.0, (corner[0], corner[1], h / 2)), wall_color)

    def wall_frame(self, wall: int) -> tuple[np.ndarray, float]:
        """T_world_wall of wall 0..3 (x along the wall, y into the room, origin at the wall's middle) and its length."""
        room = self.room
        sx, sy = room.size_x, room.size_y
        placements = [
            (0.0, (sx / 2, 0.0), sx), (np.pi, (sx / 2, sy), sx),
            (np.pi / 2, (sx, sy / 2), sy), (-np.pi / 2, (0.0, sy / 2), sy),
        ]
        yaw, (x, y), length = placements[wall]
        return pose(yaw, (x, y, 0.0)), length

    def add_wall_details(self) -> None:
        """A door frame and door on one wall, a window with its sill on another, pictures on the rest."""
        rng = self.rng
        walls = rng.permutation(4)
        frame, length = self.wall_frame(int(walls[0]))
        door_x = rng.uniform(-length / 2 + 0.8, length / 2 - 0.8)
        frame_color = rng.uniform(0.3, 0.9, 3)
        for side in (-0.47, 0.47):
            self.put_in(frame, box(0.06, 0.04, 2.1), (door_x + side, 0.02, 1.05), frame_color)
        self.put_in(frame, box(1.0, 0.04, 0.06), (door_x, 0.02, 2.13), frame_color)
        self.put_in(frame, box(0.88, 0.03, 2.05), (door_x, 0.015, 1.025), frame_color * 0.8)
        frame, length = self.wall_frame(int(walls[1]))
        window = rng.uniform(0.8, min(2.0, length - 0.6))
        window_x = rng.uniform(-length / 2 + window / 2 + 0.2, length / 2 - window / 2 - 0.2)
        self.put_in(frame, box(window + 0.1, 0.2, 0.05), (window_x, 0.1, 0.9), frame_color)
        self.put_in(frame, box(window, 0.03, 1.2), (window_x, 0.015, 1.55), np.array([0.5, 0.6, 0.7]))
        for wall in walls[1:]:
            frame, length = self.wall_frame(int(wall))
            for _ in range(rng.integers(0, 3)):
                size = rng.uniform([0.3, 0.25], [1.2, 0.9])
                self.put_in(frame, box(size[0], 0.025, size[1]),
                            (rng.uniform(-length / 2 + 0.6, length / 2 - 0.6), 0.0125, rng.uniform(1.3, 1.9)),
                            rng.uniform(0.0, 1.0, 3))

    def place_item(self, half_extents: tuple[float, float], against_wall: bool, tries: int = 40) -> np.ndarray | None:
        """Find a free spot for a footprint; returns T_world_item (item x along its width, y its depth
        pointing into the room) or None when the room is full."""
        rng, room = self.rng, self.room
        half = np.asarray(half_extents)
        for _ in range(tries):
            if against_wall:
                frame, length = self.wall_frame(int(rng.integers(4)))
                along = rng.uniform(-length / 2 + half[0], length / 2 - half[0]) if length > 2 * half[0] else 0.0
                T = frame @ pose(rng.uniform(-0.03, 0.03), (along, half[1] + 0.02, 0.0))
            else:
                xy = rng.uniform([half.max(), half.max()], [room.size_x - half.max(), room.size_y - half.max()])
                T = pose(rng.uniform(-np.pi, np.pi), (xy[0], xy[1], 0.0))
            footprint = Footprint(T[:2, 3].copy(), half, float(np.arctan2(T[1, 0], T[0, 0])))
            if room.fits(footprint):
                room.occupied.append(footprint)
                return T
        return None

    def add_table(self, with_chairs: bool) -> None:
        """A table with clutter on it: free-standing with 1-4 chairs around it, or against a wall without."""
        rng = self.rng
        width, depth, height = rng.uniform(0.8, 1.6), rng.uniform(0.6, 0.9), rng.uniform(0.7, 0.78)
        T = self.place_item((width / 2 + (0.5 if with_chairs else 0.0), depth / 2 + (0.5 if with_chairs else 0.0)),
                            against_wall=not with_chairs)
        if T is None:
            return
        color = rng.uniform(0.2, 0.8, 3)
        top = rng.uniform(0.025, 0.05)
        self.put_in(T, box(width, depth, top), (0.0, 0.0, height - top / 2), color)
        self.add_legs(T, width, depth, height - top, 0.05, color * 0.8)
        self.add_clutter_on(T, width, depth, height, count=int(rng.integers(2, 7)))
        if with_chairs:
            for side in rng.permutation([(0.0, -1), (0.0, 1), (-1, 0.0), (1, 0.0)])[: rng.integers(1, 5)]:
                offset = (side[0] * (width / 2 + 0.25), side[1] * (depth / 2 + 0.25))
                facing = np.arctan2(-side[1], -side[0]) - np.pi / 2 + rng.uniform(-0.4, 0.4)
                self.add_chair(T @ pose(facing, (offset[0], offset[1], 0.0)))

    def add_chair(self, T: np.ndarray) -> None:
        """A chair whose back is at -y of its frame ``T`` (facing +y)."""
        rng = self.rng
        color = rng.uniform(0.1, 0.9, 3)
        seat, seat_height = rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.48)
        self.put_in(T, box(seat, seat, 0.04), (0.0, 0.0, seat_height), color)
        self.add_legs(T, seat, seat, seat_height - 0.02, 0.035, color * 0.7)
        back = rng.uniform(0.35, 0.5)
        self.put_in(T, box(seat, 0.03, back), (0.0, -seat / 2, seat_height + back / 2), color)

    def add_legs(self, T: np.ndarray, width: float, depth: float, height: float, thickness: float,
                 color: np.ndarray) -> None:
        """Four square legs of ``height`` under the corners of a ``width`` x ``depth`` top (item frame ``T``)."""
        for sx in (-1, 1):
            for sy in (-1, 1):
                corner = (sx * (width / 2 - thickness), sy * (depth / 2 - thickness), height / 2)
                self.put_in(T, box(thickness, thickness, height), corner, color)

    def add_wall_unit(self, widths: tuple[float, float], depths: tuple[float, float], heights: tuple[float, float],
                      build: Callable[[np.ndarray, float, float, float, np.ndarray], None]) -> None:
        """Draw a size within the ranges (metres), find a free spot against a wall and ``build`` the
        unit there as build(T_world_item, width, depth, height, colour); nothing when the room is full."""
        rng = self.rng
        width, depth, height = rng.uniform(*widths), rng.uniform(*depths), rng.uniform(*heights)
        T = self.place_item((width / 2, depth / 2), against_wall=True)
        if T is not None:
            build(T, width, depth, height, rng.uniform(0.2, 0.9, 3))

    def add_shelf(self) -> None:
        """A bookshelf against a wall."""
        self.add_wall_unit((0.6, 1.4), (0.28, 0.42), (0.9, 2.1), self.build_shelf)

    def build_shelf(self, T: np.ndarray, width: float, depth: float, height: float, color: np.ndarray) -> None:
        """A bookshelf: back panel, two sides, 3-5 boards, books on all but the top board."""
        rng, board = self.rng, 0.02
        self.put_in(T, box(width, board, height), (0.0, -depth / 2 + board / 2, height / 2), color * 0.8)
        for sx in (-1, 1):
            self.put_in(T, box(board, depth, height), (sx * (width / 2 - board / 2), 0.0, height / 2), color)
        levels = np.linspace(0.05, height - board / 2, int(rng.integers(3, 6)))
        for level in levels:
            self.put_in(T, box(width, depth, board), (0.0, 0.0, level), color)
        for level in levels[:-1]:
            self.add_books(T, width - 2 * board, depth, level + board / 2, min(0.3, np.diff(levels)[0] - 0.03))

    def add_books(self, T: np.ndarray, width: float, depth: float, base: float, max_height: float) -> None:
        """Runs of books (thin boxes of varied sizes) standing on a shelf board, with gaps."""
        rng = self.rng
        x = -width / 2
        while x < width / 2 - 0.05:
            if rng.random() < 0.25:
                x += rng.uniform(0.05, 0.3)
                continue
            thickness = rng.uniform(0.015, 0.06)
            height = rng.uniform(0.5, 1.0) * max_height
            book_depth = rng.uniform(0.6, 0.95) * depth
            self.put_in(T, box(thickness, book_depth, height), (x + thickness / 2, -depth / 2 + book_depth / 2 + 0.02,
                                                                base + height / 2), rng.uniform(0.0, 1.0, 3))
            x += thickness + 0.002

    def add_sofa(self) -> None:
        """A sofa (seat, back, arms, cushions), mostly against a wall."""
        rng = self.rng
        width, depth = rng.uniform(1.4, 2.3), rng.uniform(0.8, 0.98)
        T = self.place_item((width / 2, depth / 2), against_wall=rng.random() < 0.7)
        if T is None:
            return
        color = rng.uniform(0.1, 0.8, 3)
        seat, back, arm = rng.uniform(0.38, 0.46), rng.uniform(0.75, 0.95), rng.uniform(0.15, 0.25)
        self.put_in(T, box(width, depth, seat), (0.0, 0.0, seat / 2), color)
        self.put_in(T, box(width, 0.2, back), (0.0, -depth / 2 + 0.1, back / 2), color)
        for sx in (-1, 1):
            self.put_in(T, box(arm, depth, seat + 0.2), (sx * (width / 2 - arm / 2), 0.0, (seat + 0.2) / 2), color * 0.9)
        for cx in np.linspace(-width / 2 + arm + 0.25, width / 2 - arm - 0.25, int(rng.integers(1, 4))):
            self.put_in(T, ellipsoid(0.22, 0.08, 0.2, resolution=6), (cx, -depth / 2 + 0.3, seat + 0.2),
                        rng.uniform(0.0, 1.0, 3))

    def add_cabinet(self) -> None:
        """A cabinet against a wall."""
        self.add_wall_unit((0.4, 1.2), (0.35, 0.6), (0.5, 1.1), self.build_cabinet)

    def build_cabinet(self, T: np.ndarray, width: float, depth: float, height: float, color: np.ndarray) -> None:
        """A closed cabinet with 1-3 handles on its front and clutter on its top."""
        rng = self.rng
        self.put_in(T, box(width, depth, height), (0.0, 0.0, height / 2), color)
        for level in np.linspace(height * 0.2, height * 0.85, int(rng.integers(1, 4))):
            self.put_in(T, box(0.12, 0.025, 0.025), (0.0, depth / 2 + 0.0125, level), np.full(3, 0.7))
        self.add_clutter_on(T, width, depth, height, count=int(rng.integers(0, 4)))

    def add_box_stack(self) -> None:
        """One to three cardboard boxes stacked with random twists."""
        rng = self.rng
        size = rng.uniform(0.3, 0.6)
        T = self.place_item((size / 2 + 0.05, size / 2 + 0.05), against_wall=rng.random() < 0.5)
        if T is None:
            return
        z = 0.0
        for _ in range(rng.integers(1, 4)):
            edge = size * rng.uniform(0.7, 1.0, 3)
            self.put_in(T @ pose(rng.uniform(-0.3, 0.3)), box(*edge), (0.0, 0.0, z + edge[2] / 2),
                        np.array([0.6, 0.45, 0.3]) * rng.uniform(0.8, 1.2))
            z += edge[2]

    def add_clutter_on(self, T: np.ndarray, width: float, depth: float, height: float, count: int) -> None:
        """``count`` small objects standing on a rectangular surface ``width`` x ``depth`` at ``height``."""
        rng = self.rng
        for _ in range(count):
            x, y = rng.uniform(-0.4, 0.4) * width, rng.uniform(-0.4, 0.4) * depth
            self.add_small_object(T @ pose(rng.uniform(-np.pi, np.pi), (x, y, height)))

    def add_small_object(self, T_surface: np.ndarray) -> None:
        """A small box, cylinder, sphere or torus resting on the surface frame ``T_surface``."""
        rng = self.rng
        color = rng.uniform(0.0, 1.0, 3)
        kind = rng.integers(4)
        if kind == 0:
            size = rng.uniform(0.05, 0.3, 3)
            self.put(box(*size), T_surface @ pose(0.0, (0.0, 0.0, size[2] / 2)), color)
        elif kind == 1:
            radius, height = rng.uniform(0.03, 0.09), rng.uniform(0.08, 0.32)
            self.put(cylinder(radius, height), T_surface @ pose(0.0, (0.0, 0.0, height / 2)), color)
        elif kind == 2:
            radius = rng.uniform(0.04, 0.14)
            self.put(ellipsoid(radius, radius, radius, resolution=10), T_surface @ pose(0.0, (0.0, 0.0, radius)), color)
        else:
            ring, tube = rng.uniform(0.06, 0.16), rng.uniform(0.015, 0.045)
            upright = rng.random() < 0.5
            T = pose(0.0, (0.0, 0.0, ring + tube), roll=np.pi / 2) if upright else pose(0.0, (0.0, 0.0, tube))
            self.put(torus(ring, tube), T_surface @ T, color)

    def add_floor_clutter(self, count: int) -> None:
        """Up to ``count`` small objects on free spots of the floor."""
        for _ in range(count):
            T = self.place_item((0.2, 0.2), against_wall=False, tries=10)
            if T is not None:
                self.add_small_object(T)


def room_scene(rng: np.random.Generator) -> tuple[SceneMesh, Room]:
    """A random furnished room (mesh in the world frame) and its layout (the camera's free disk)."""
    size_x, size_y = rng.uniform(4.0, 7.5), rng.uniform(4.0, 7.0)
    centre = np.array([size_x, size_y]) / 2 + rng.uniform(-0.3, 0.3, 2)
    room = Room(size_x, size_y, rng.uniform(2.5, 3.2), free_centre=centre, free_radius=0.9)
    builder = RoomBuilder(room, rng)
    builder.add_structure()
    furniture = [
        lambda: builder.add_table(with_chairs=True), lambda: builder.add_table(with_chairs=False),
        builder.add_shelf, builder.add_sofa, builder.add_cabinet, builder.add_box_stack,
    ]
    area = size_x * size_y
    for index in rng.integers(len(furniture), size=int(area / 2.5)):
        furniture[index]()
    builder.add_floor_clutter(int(area * rng.uniform(0.5, 1.0)))
    return builder.mesh.build(), room
