"""Indoor rooms of real proportions, furnished by type (world frame, z up, metres).

A room is a bedroom, living room, kitchen, office or meeting room, sized like real ones (e.g. a
bedroom 2.8-4.5 x 3-4.5 m, 2.4-2.8 m high). Its shell has walls with real openings: a door (frame,
leaf ajar, a corridor behind it) and 1-2 windows (frame, mullion, sill, radiator, curtains; no glass,
which a depth camera does not see), skirting, sockets, switches, pictures and a ceiling lamp.
Furniture (:mod:`furniture`) stands against the walls or in the room without overlapping (oriented
rectangles), clutter stands on its tops and on the floor, and a disk of 0.7 m somewhere on the floor
(its edge 1 m or more from the walls where the room allows) stays empty for the camera path; the
camera looks toward the furniture (``Room.targets``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dbenet_core.synthetic import furniture as items
from dbenet_core.synthetic.furniture import Furniture
from dbenet_core.synthetic.meshes import MeshBuilder, SceneMesh, box, cylinder, height_field, pose
from dbenet_core.synthetic.props import add_parts

_WALL = 0.1
ROOM_SIZES = {  # (size_x, size_y, height) ranges in metres
    "bedroom": ((2.8, 4.5), (3.0, 4.5), (2.4, 2.8)),
    "living": ((3.5, 6.5), (3.5, 6.0), (2.5, 3.0)),
    "kitchen": ((2.6, 4.5), (3.0, 5.0), (2.4, 2.8)),
    "office": ((4.0, 9.0), (3.5, 8.0), (2.6, 3.2)),
    "meeting": ((4.0, 8.0), (3.5, 6.0), (2.6, 3.1)),
}


@dataclass
class Footprint:
    """An oriented rectangle on the floor: centre (x, y), half extents along its own axes, yaw (rad)."""

    centre: np.ndarray
    half_extents: np.ndarray
    yaw: float

    def radius(self) -> float:
        """Radius (metres) of the circle through the corners."""
        return float(np.linalg.norm(self.half_extents))

    def axes(self) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, s], [-s, c]])

    def corners(self) -> np.ndarray:
        hx, hy = self.half_extents
        return self.centre + np.array([[hx, hy], [hx, -hy], [-hx, hy], [-hx, -hy]]) @ self.axes()

    def distance_to(self, point: np.ndarray) -> float:
        """Distance (metres) from ``point`` (x, y) to the rectangle (0 inside)."""
        local = np.abs(self.axes() @ (np.asarray(point) - self.centre))
        return float(np.linalg.norm(np.maximum(local - self.half_extents, 0.0)))

    def intersects(self, other: "Footprint") -> bool:
        """Whether the two rectangles overlap (separating-axis test)."""
        for axis in np.concatenate([self.axes(), other.axes()]):
            a, b = self.corners() @ axis, other.corners() @ axis
            if a.max() <= b.min() or b.max() <= a.min():
                return False
        return True


@dataclass
class Room:
    """Inner room extents (metres): the floor spans [0, size_x] x [0, size_y], the ceiling is at ``height``."""

    size_x: float
    size_y: float
    height: float
    free_centre: np.ndarray
    free_radius: float
    kind: str = "living"
    occupied: list[Footprint] = field(default_factory=list)
    targets: list[tuple[float, float]] = field(default_factory=list)  # furniture centres (x, y) the camera looks at

    def fits(self, footprint: Footprint) -> bool:
        """Whether ``footprint`` stays inside the walls, off the camera disk and off other furniture."""
        corners = footprint.corners()
        if corners.min() < -1e-6 or np.any(corners.max(0) > (self.size_x + 1e-6, self.size_y + 1e-6)):
            return False
        if footprint.distance_to(self.free_centre) < self.free_radius:
            return False
        return not any(footprint.intersects(other) for other in self.occupied)


class RoomBuilder:
    """Places the shell, furniture and clutter of one room into a :class:`MeshBuilder`."""

    def __init__(self, room: Room, rng: np.random.Generator) -> None:
        self.room, self.rng = room, rng
        self.mesh = MeshBuilder()
        self.openings: dict[int, list[tuple[float, float, float, float]]] = {wall: [] for wall in range(4)}

    def put(self, mesh, T_world_object: np.ndarray, color) -> None:
        """Place ``mesh`` at ``T_world_object`` (indoor materials: a colour, a uniform reflectivity of 0.5)."""
        self.mesh.add(mesh, T_world_object, 0.5, color)

    def wall_frame(self, wall: int) -> tuple[np.ndarray, float]:
        """T_world_wall of wall 0..3 (x along the wall, y into the room, origin at the wall's middle) and its length."""
        sx, sy = self.room.size_x, self.room.size_y
        yaw, (x, y), length = [(0.0, (sx / 2, 0.0), sx), (np.pi, (sx / 2, sy), sx),
                               (np.pi / 2, (sx, sy / 2), sy), (-np.pi / 2, (0.0, sy / 2), sy)][wall]
        return pose(yaw, (x, y, 0.0)), length

    def reserve(self, wall: int, x: float, half_width: float, depth: float) -> None:
        """Keep a rectangle of the floor in front of wall ``wall`` free (door swing, radiator)."""
        frame, _ = self.wall_frame(wall)
        centre = (frame @ np.array([x, depth / 2, 0.0, 1.0]))[:2]
        self.room.occupied.append(Footprint(centre, np.array([half_width, depth / 2]), float(np.arctan2(frame[1, 0], frame[0, 0]))))

    def add_shell(self) -> None:
        """Floor, ceiling, a door and windows cut into the walls, skirting, wall fittings, a lamp."""
        rng, room = self.rng, self.room
        sx, sy, h = room.size_x, room.size_y, room.height
        self.floor_color, self.wall_color = rng.uniform(0.2, 0.7, 3), np.full(3, rng.uniform(0.6, 0.95)) * rng.uniform(0.9, 1.0, 3)
        self.put(box(sx + 2 * _WALL, sy + 2 * _WALL, _WALL), pose(0.0, (sx / 2, sy / 2, -_WALL / 2)), self.floor_color)
        self.put(box(sx + 2 * _WALL, sy + 2 * _WALL, _WALL), pose(0.0, (sx / 2, sy / 2, h + _WALL / 2)), self.wall_color)
        walls = [int(w) for w in rng.permutation(4)]
        self.add_door(walls[0])
        for wall in walls[1:1 + int(rng.integers(1, 3))]:
            self.add_window(wall)
        for wall in range(4):
            self.add_wall(wall)
        for wall in walls[2:]:
            self.add_pictures(wall)
        lamp = np.array([sx / 2, sy / 2]) + rng.uniform(-0.3, 0.3, 2)
        if rng.random() < 0.5:
            self.put(cylinder(0.01, 0.5, resolution=6), pose(0.0, (*lamp, h - 0.25)), np.full(3, 0.2))
            self.put(cylinder(rng.uniform(0.15, 0.3), 0.2, resolution=16), pose(0.0, (*lamp, h - 0.6)), rng.uniform(0.3, 1.0, 3))
        else:
            self.put(box(rng.uniform(0.3, 1.2), 0.3, 0.06), pose(rng.uniform(0, np.pi), (*lamp, h - 0.03)), np.full(3, 0.95))

    def add_wall(self, wall: int) -> None:
        """The wall ``wall`` in pieces around its openings, with skirting between the door openings."""
        frame, length = self.wall_frame(wall)
        h = self.room.height
        cuts = sorted(self.openings[wall])
        x = -length / 2 - _WALL
        for x0, x1, z0, z1 in cuts:
            self.put(box(x0 - x, _WALL, h), frame @ pose(0.0, ((x + x0) / 2, -_WALL / 2, h / 2)), self.wall_color)
            if z0 > 0.0:
                self.put(box(x1 - x0, _WALL, z0), frame @ pose(0.0, ((x0 + x1) / 2, -_WALL / 2, z0 / 2)), self.wall_color)
            self.put(box(x1 - x0, _WALL, h - z1), frame @ pose(0.0, ((x0 + x1) / 2, -_WALL / 2, (h + z1) / 2)), self.wall_color)
            x = x1
        self.put(box(length / 2 + _WALL - x, _WALL, h), frame @ pose(0.0, ((x + length / 2 + _WALL) / 2, -_WALL / 2, h / 2)),
                 self.wall_color)
        skirting, start = self.rng.uniform(0.06, 0.12), -length / 2
        for x0, x1, z0, _ in cuts + [(length / 2, length / 2, 0.0, 0.0)]:
            if z0 == 0.0 and x0 - start > 0.02:
                self.put(box(x0 - start, 0.015, skirting), frame @ pose(0.0, ((start + x0) / 2, 0.0075, skirting / 2)),
                         self.wall_color * 0.75)
                start = x1
        for x0, x1, z0, _ in cuts[:1]:
            for offset, z in ((x1 + 0.2, 1.05), (x0 - 0.3, 0.3)):  # a light switch by the opening, a socket
                if abs(offset) < length / 2 - 0.1:
                    self.put(box(0.08, 0.012, 0.08), frame @ pose(0.0, (offset, 0.006, z)), np.full(3, 0.95))

    def add_door(self, wall: int) -> None:
        """A 0.9 x 2.05 m door opening with an architrave, a leaf ajar into the room (or closed), a
        handle, and a corridor behind it (floor, back wall, ceiling)."""
        rng = self.rng
        frame, length = self.wall_frame(wall)
        x = rng.uniform(-length / 2 + 0.7, length / 2 - 0.7)
        self.openings[wall].append((x - 0.45, x + 0.45, 0.0, 2.05))
        trim = rng.uniform(0.5, 1.0, 3)
        for side in (-0.48, 0.48):
            self.put(box(0.07, 0.02, 2.09), frame @ pose(0.0, (x + side, 0.01, 1.045)), trim)
        self.put(box(1.03, 0.02, 0.07), frame @ pose(0.0, (x, 0.01, 2.085)), trim)
        angle = 0.0 if rng.random() < 0.3 else rng.uniform(0.3, 1.7)
        leaf_footprint = Footprint((frame @ pose(angle, (x - 0.44, -0.02, 0.0)) @ np.array([0.43, 0.0, 0.0, 1.0]))[:2],
                                   np.array([0.43, 0.02]), float(np.arctan2(frame[1, 0], frame[0, 0])) + angle)
        if leaf_footprint.distance_to(self.room.free_centre) < self.room.free_radius:
            angle = 0.0  # the open leaf would stand in the camera's way: the door is closed
        hinge = frame @ pose(angle, (x - 0.44, -0.02, 0.0))
        leaf = rng.uniform(0.4, 0.95, 3)
        self.put(box(0.86, 0.04, 2.02), hinge @ pose(0.0, (0.43, 0.0, 1.01)), leaf)
        self.put(box(0.12, 0.05, 0.02), hinge @ pose(0.0, (0.76, 0.05, 1.0)), np.full(3, 0.8))
        behind = rng.uniform(1.2, 2.5)
        self.put(box(3.0, _WALL, 2.6), frame @ pose(0.0, (x, -_WALL - behind - _WALL / 2, 1.3)), self.wall_color * 0.9)
        self.put(box(3.0, behind + _WALL, _WALL), frame @ pose(0.0, (x, -_WALL - behind / 2, -_WALL / 2)), self.floor_color)
        self.put(box(3.0, behind + _WALL, _WALL), frame @ pose(0.0, (x, -_WALL - behind / 2, 2.6)), self.wall_color)
        self.reserve(wall, x, 0.5, min(0.95, self.free_distance(wall) - 0.01))

    def free_distance(self, wall: int) -> float:
        """Distance (metres) from wall ``wall`` to the edge of the camera's free disk."""
        frame, _ = self.wall_frame(wall)
        inward = frame[:2, 1]
        return float(inward @ (self.room.free_centre - frame[:2, 3])) - self.room.free_radius

    def add_window(self, wall: int) -> None:
        """A window opening (no glass) with a frame and mullion in the wall, an inner sill, a radiator
        under it and curtains to both sides."""
        rng, h = self.rng, self.room.height
        frame, length = self.wall_frame(wall)
        width = rng.uniform(0.8, min(2.4, length - 1.0))
        sill = rng.uniform(0.75, 1.0)
        top = min(h - 0.2, sill + rng.uniform(1.0, 1.7))
        free = [(a, b) for a, b, _, _ in self.openings[wall]]
        for _ in range(10):
            x = rng.uniform(-length / 2 + width / 2 + 0.3, length / 2 - width / 2 - 0.3)
            if all(x + width / 2 + 0.2 < a or x - width / 2 - 0.2 > b for a, b in free):
                break
        else:
            return
        self.openings[wall].append((x - width / 2, x + width / 2, sill, top))
        white = np.full(3, rng.uniform(0.8, 1.0))
        for dx in (-width / 2 + 0.03, width / 2 - 0.03):
            self.put(box(0.06, 0.06, top - sill), frame @ pose(0.0, (x + dx, -_WALL / 2, (sill + top) / 2)), white)
        for z in (sill + 0.03, top - 0.03):
            self.put(box(width, 0.06, 0.06), frame @ pose(0.0, (x, -_WALL / 2, z)), white)
        if width > 1.2:
            self.put(box(0.05, 0.05, top - sill), frame @ pose(0.0, (x, -_WALL / 2, (sill + top) / 2)), white)
        self.put(box(width + 0.1, 0.18, 0.03), frame @ pose(0.0, (x, 0.04, sill - 0.015)), white * 0.95)
        radiator = min(width, rng.uniform(0.6, 1.6))
        self.put(box(radiator, 0.04, 0.5), frame @ pose(0.0, (x, 0.06, 0.4)), white)
        for fin in np.linspace(-radiator / 2 + 0.03, radiator / 2 - 0.03, int(radiator / 0.08)):
            self.put(box(0.012, 0.05, 0.52), frame @ pose(0.0, (x + fin, 0.1, 0.4)), white * 0.97)
        self.reserve(wall, x, radiator / 2, 0.15)
        if rng.random() < 0.7:
            fabric = rng.uniform(0.2, 0.9, 3)
            folds = np.linspace(0.0, rng.uniform(0.3, 0.6), 12)
            z = np.array([0.0, top + 0.15])
            for side in (-1, 1):
                wave = 0.03 * np.sin(folds * 40.0)[None, :].repeat(2, 0)
                vertices, triangles = height_field(folds, z, wave)
                curtain = vertices[:, [0, 2, 1]] * np.array([side, 1.0, 1.0])
                self.put((curtain, triangles), frame @ pose(0.0, (x + side * (width / 2 + 0.05), 0.1, 0.02)), fabric)

    def add_pictures(self, wall: int) -> None:
        """0-2 framed pictures and sometimes a clock, between the openings of wall ``wall``."""
        rng = self.rng
        frame, length = self.wall_frame(wall)
        for _ in range(int(rng.integers(0, 3))):
            size = rng.uniform([0.3, 0.25], [1.2, 0.9])
            x = rng.uniform(-length / 2 + 0.6, length / 2 - 0.6)
            if any(a - size[0] / 2 < x < b + size[0] / 2 for a, b, _, _ in self.openings[wall]):
                continue
            z = rng.uniform(1.3, min(1.9, self.room.height - 0.5))
            self.put(box(size[0], 0.03, size[1]), frame @ pose(0.0, (x, 0.015, z)), rng.uniform(0.1, 0.6, 3))
            self.put(box(size[0] - 0.08, 0.01, size[1] - 0.08), frame @ pose(0.0, (x, 0.035, z)), rng.uniform(0.0, 1.0, 3))

    def place(self, item: Furniture, against_wall: bool, tries: int = 40) -> np.ndarray | None:
        """Find a free spot for ``item``; returns T_world_item (its front +y into the room) or None."""
        rng, room = self.rng, self.room
        half = np.asarray(item.half_extents)
        for _ in range(tries):
            if against_wall:
                frame, length = self.wall_frame(int(rng.integers(4)))
                if length < 2 * half[0]:
                    continue
                T = frame @ pose(0.0, (rng.uniform(-length / 2 + half[0], length / 2 - half[0]), half[1] + 0.01, 0.0))
            else:
                margin = min(half.max(), room.size_x / 2, room.size_y / 2)
                xy = rng.uniform([margin, margin], [room.size_x - margin, room.size_y - margin])
                T = pose(rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2]) + rng.uniform(-0.3, 0.3), (xy[0], xy[1], 0.0))
            footprint = Footprint(T[:2, 3].copy(), half, float(np.arctan2(T[1, 0], T[0, 0])))
            if room.fits(footprint):
                room.occupied.append(footprint)
                room.targets.append((float(T[0, 3]), float(T[1, 3])))
                self.add(item, T)
                return T
        return None

    def add(self, item: Furniture, T: np.ndarray, clutter: bool = True) -> None:
        """Put ``item``'s parts at T_world_item and clutter on its surfaces."""
        add_parts(self.mesh, item.parts, T)
        for T_item_surface, width, depth in item.surfaces if clutter else []:
            for _ in range(int(self.rng.poisson(max(1.0, 8.0 * width * depth)))):
                x, y = self.rng.uniform(-0.4, 0.4, 2) * (width, depth)
                add_parts(self.mesh, items.clutter_item(self.rng),
                          T @ T_item_surface @ pose(self.rng.uniform(-np.pi, np.pi), (x, y, 0.0)))

    def add_table_with_chairs(self, kind: str = "table") -> None:
        """A table (or a long meeting table) with chairs around it, free-standing or, where it does not
        fit, smaller or near a wall; the chairs stand inside the table's padded footprint."""
        rng = self.rng
        for size, against_wall in ((1.0, False), (0.7, False), (0.7, True)):  # where a table fits
            width = rng.uniform(2.0, 3.6) * size if kind == "meeting" else rng.uniform(0.8, 1.6) * max(size, 0.6)
            table = items.table(rng, width=width, depth=rng.uniform(0.7, 1.1))
            hx, hy = table.half_extents
            T = self.place(Furniture(table.parts, (hx + 0.45, hy + 0.45), table.surfaces), against_wall=against_wall)
            if T is not None:
                break
        else:
            return
        seats = [(x, side * (hy + 0.22), 0.0 if side < 0 else np.pi) for side in (-1, 1)
                 for x in np.linspace(-hx + 0.35, hx - 0.35, max(1, int(2 * hx / 0.65)))]
        seats += [(side * (hx + 0.22), 0.0, side * np.pi / 2) for side in (-1, 1)]
        for x, y, yaw in seats:
            if rng.random() < 0.75:
                self.add(items.chair(rng), T @ pose(yaw + rng.uniform(-0.3, 0.3), (x, y, 0.0)), clutter=False)


FURNISHING = {  # room kind: (the items every room of the kind gets, the items that fill the rest)
    "bedroom": (["bed", "cabinet", "cabinet"], ["bookshelf", "cabinet", "desk", "plant", "chair"]),
    "living": (["sofa", "sofa", "screen_unit", "coffee_table"], ["bookshelf", "cabinet", "plant", "chair", "sofa"]),
    "kitchen": (["kitchen", "small_table", "chair", "chair"], ["cabinet", "plant", "table_with_chairs", "chair"]),
    "office": (["desk", "desk", "desk"], ["desk", "bookshelf", "cabinet", "plant", "chair"]),
    "meeting": (["meeting_table", "screen_unit"], ["cabinet", "plant", "bookshelf"]),
}


def _furnish(builder: RoomBuilder, name: str) -> None:
    rng = builder.rng
    wall_items = {"bed": items.bed, "cabinet": items.cabinet, "bookshelf": items.bookshelf, "desk": items.desk_with_screen}
    if name in wall_items:
        builder.place(wall_items[name](rng), against_wall=True)
    elif name == "sofa":
        builder.place(items.sofa(rng), against_wall=rng.random() < 0.7)
    elif name in ("plant", "chair"):
        builder.place(getattr(items, name)(rng), against_wall=rng.random() < 0.6)
    elif name == "small_table":
        builder.place(items.table(rng, width=rng.uniform(0.7, 1.1), depth=rng.uniform(0.6, 0.8)), against_wall=True)
    elif name == "coffee_table":
        builder.place(items.table(rng, width=rng.uniform(0.8, 1.3), depth=rng.uniform(0.5, 0.7), height=rng.uniform(0.38, 0.48)),
                      against_wall=False)
    elif name == "screen_unit":
        unit = items.cabinet(rng, width=rng.uniform(1.2, 2.0), depth=0.4, height=rng.uniform(0.4, 0.6))
        unit.parts += items.screen(rng, pose(0.0, (0.0, -0.05, unit.surfaces[0][0][2, 3])))
        builder.place(unit, against_wall=True)
    elif name == "kitchen":
        length = min(max(builder.room.size_x, builder.room.size_y) - 0.2, rng.uniform(2.0, 4.0))
        for scale in (1.0, 0.75, 0.5):  # shorter runs where the door or a radiator is in the way
            if builder.place(items.kitchen_run(rng, max(1.2, length * scale)), against_wall=True) is not None:
                break
    else:
        builder.add_table_with_chairs("meeting" if name == "meeting_table" else "table")


def room_scene(rng: np.random.Generator, kind: str | None = None) -> tuple[SceneMesh, Room]:
    """A random furnished room of ``kind`` (a key of :data:`ROOM_SIZES`; random when None): the mesh
    (world frame) and its layout (the camera's free disk)."""
    kind = kind or str(rng.choice(list(ROOM_SIZES)))
    (x_range, y_range, h_range) = ROOM_SIZES[kind]
    size_x, size_y = rng.uniform(*x_range), rng.uniform(*y_range)
    free_radius = 0.7
    margin = free_radius + 1.0  # the camera stands 1 m or more from the walls and sees across the room
    half = np.array([size_x, size_y]) / 2
    centre = rng.uniform(np.minimum(margin, half), np.maximum(np.array([size_x, size_y]) - margin, half))
    room = Room(size_x, size_y, rng.uniform(*h_range), free_centre=centre, free_radius=free_radius, kind=kind)
    builder = RoomBuilder(room, rng)
    builder.add_shell()
    required, filler = FURNISHING[kind]
    for name in required + [str(rng.choice(filler)) for _ in range(int(size_x * size_y / 1.5))]:
        _furnish(builder, name)
    for _ in range(int(size_x * size_y * rng.uniform(0.5, 1.2))):
        spot = Footprint(rng.uniform([0.3, 0.3], [size_x - 0.3, size_y - 0.3]), np.array([0.2, 0.2]), 0.0)
        if room.fits(spot):
            room.occupied.append(spot)
            add_parts(builder.mesh, items.clutter_item(rng), pose(rng.uniform(-np.pi, np.pi), (*spot.centre, 0.0)))
    if rng.random() < 0.5:
        rug = rng.uniform([1.2, 0.8], [2.5, 1.8])
        builder.put(box(rug[0], rug[1], 0.012), pose(rng.uniform(0, np.pi), (*centre, 0.006)), rng.uniform(0.1, 0.9, 3))
    return builder.mesh.build(), room
