"""Furniture built from detailed parts, at real sizes (metres), for the indoor rooms.

Every builder returns a :class:`Furniture` in the item's own frame: origin on the floor under the
item's centre, x along its width, +y toward its front (a wall unit's back is at -y), z up. Its
``surfaces`` are the tops (T_item_surface, width, depth) where clutter may stand.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dbenet_core.synthetic.meshes import box, cylinder, ellipsoid, pose, torus
from dbenet_core.synthetic.props import Part

Rng = np.random.Generator


@dataclass
class Furniture:
    """Parts of one item, its footprint half extents (x, y) and its clutter surfaces."""

    parts: list[Part]
    half_extents: tuple[float, float]
    surfaces: list[tuple[np.ndarray, float, float]] = field(default_factory=list)


def _at(x: float, y: float, z: float, yaw: float = 0.0, **angles) -> np.ndarray:
    return pose(yaw, (x, y, z), **angles)


def _wood(rng: Rng) -> np.ndarray:
    return np.array([0.55, 0.38, 0.22]) * rng.uniform(0.6, 1.4) if rng.random() < 0.6 else np.full(3, rng.uniform(0.2, 0.95))


def legs(width: float, depth: float, height: float, thickness: float, color: np.ndarray, inset: float = 0.0,
         round_legs: bool = False) -> list[Part]:
    """Four legs of ``height`` under the corners of a ``width`` x ``depth`` top."""
    shape = cylinder(thickness / 2, height, resolution=8) if round_legs else box(thickness, thickness, height)
    return [Part(shape, _at(sx * (width / 2 - thickness / 2 - inset), sy * (depth / 2 - thickness / 2 - inset), height / 2), color)
            for sx in (-1, 1) for sy in (-1, 1)]


def chair(rng: Rng) -> Furniture:
    """A chair facing +y: seat, four legs with stretchers, a back of two posts and slats or a panel;
    sometimes an office chair (five-star base, gas column, padded seat and back)."""
    color, seat, height = _wood(rng), rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.48)
    if rng.random() < 0.35:
        fabric = rng.uniform(0.05, 0.6, 3)
        parts = [Part(box(seat, seat, 0.08), _at(0, 0, height), fabric),
                 Part(box(seat * 0.95, 0.06, 0.5), _at(0, -seat / 2, height + 0.35, roll=-0.15), fabric),
                 Part(cylinder(0.03, height - 0.1, resolution=8), _at(0, 0, (height - 0.1) / 2 + 0.05), np.full(3, 0.3))]
        for k in range(5):
            angle = 2 * np.pi * k / 5
            parts.append(Part(box(0.3, 0.04, 0.03), _at(0.15 * np.cos(angle), 0.15 * np.sin(angle), 0.05, angle), np.full(3, 0.15)))
        return Furniture(parts, (seat / 2 + 0.1, seat / 2 + 0.1))
    parts = [Part(box(seat, seat, 0.035), _at(0, 0, height), color)]
    parts += legs(seat, seat, height - 0.02, 0.035, color * 0.85, round_legs=rng.random() < 0.4)
    for y in (-1, 1):
        parts.append(Part(box(seat - 0.05, 0.02, 0.02), _at(0, y * (seat / 2 - 0.02), 0.15), color * 0.85))
    back = rng.uniform(0.38, 0.5)
    for x in (-1, 1):
        parts.append(Part(box(0.035, 0.035, back), _at(x * (seat / 2 - 0.02), -seat / 2 + 0.02, height + back / 2), color))
    if rng.random() < 0.5:
        for z in np.linspace(height + 0.12, height + back - 0.05, int(rng.integers(2, 4))):
            parts.append(Part(box(seat - 0.04, 0.02, 0.06), _at(0, -seat / 2 + 0.02, z), color))
    else:
        parts.append(Part(box(seat - 0.04, 0.02, back * 0.55), _at(0, -seat / 2 + 0.02, height + back * 0.65), color))
    return Furniture(parts, (seat / 2, seat / 2))


def table(rng: Rng, width: float | None = None, depth: float | None = None, height: float | None = None) -> Furniture:
    """A table: top with an apron, four legs (or a pedestal for round tops)."""
    width = width or rng.uniform(0.8, 1.8)
    depth = depth or rng.uniform(0.6, 1.0)
    height = height or rng.uniform(0.72, 0.77)
    color, top = _wood(rng), rng.uniform(0.025, 0.045)
    parts = [Part(box(width, depth, top), _at(0, 0, height - top / 2), color)]
    for y in (-1, 1):
        parts.append(Part(box(width - 0.12, 0.02, 0.08), _at(0, y * (depth / 2 - 0.06), height - top - 0.04), color * 0.85))
    for x in (-1, 1):
        parts.append(Part(box(0.02, depth - 0.12, 0.08), _at(x * (width / 2 - 0.06), 0, height - top - 0.04), color * 0.85))
    parts += legs(width, depth, height - top, rng.uniform(0.04, 0.07), color * 0.85, inset=0.03, round_legs=rng.random() < 0.3)
    return Furniture(parts, (width / 2, depth / 2), [(_at(0, 0, height), width, depth)])


def sofa(rng: Rng, seats: int | None = None) -> Furniture:
    """A sofa: plinth on short legs, seat cushions, back cushions, arms, a few scatter cushions."""
    seats = seats or int(rng.integers(1, 4))
    cushion = rng.uniform(0.55, 0.7)
    arm, depth = rng.uniform(0.12, 0.25), rng.uniform(0.8, 0.98)
    width = seats * cushion + 2 * arm
    fabric = rng.uniform(0.1, 0.8, 3)
    seat, back = rng.uniform(0.4, 0.46), rng.uniform(0.75, 0.92)
    parts = [Part(box(width, depth, 0.2), _at(0, 0, 0.16), fabric * 0.8),
             Part(box(width, 0.18, back - 0.06), _at(0, -depth / 2 + 0.09, 0.06 + (back - 0.06) / 2), fabric * 0.9)]
    parts += legs(width, depth, 0.06, 0.05, np.full(3, 0.15), inset=0.05)
    for x in (-1, 1):
        parts.append(Part(box(arm, depth, seat + 0.18), _at(x * (width / 2 - arm / 2), 0, 0.06 + (seat + 0.18) / 2), fabric * 0.9))
    for k in range(seats):
        x = -width / 2 + arm + (k + 0.5) * cushion
        parts.append(Part(box(cushion - 0.01, depth - 0.22, seat - 0.26), _at(x, 0.09, 0.26 + (seat - 0.26) / 2), fabric))
        parts.append(Part(box(cushion - 0.02, 0.14, back - seat), _at(x, -depth / 2 + 0.25, seat + (back - seat) / 2, roll=-0.12), fabric))
    for _ in range(rng.integers(0, 3)):
        parts.append(Part(ellipsoid(0.2, 0.07, 0.18, resolution=6),
                          _at(rng.uniform(-width / 2 + arm + 0.2, width / 2 - arm - 0.2), -depth / 2 + 0.38, seat + 0.17, roll=-0.3),
                          rng.uniform(0.0, 1.0, 3)))
    return Furniture(parts, (width / 2, depth / 2))


def bed(rng: Rng) -> Furniture:
    """A bed against a wall (headboard at -y): frame, mattress, duvet, pillows, legs."""
    width, length = float(rng.choice([0.9, 1.4, 1.6, 1.8])), rng.uniform(2.0, 2.15)
    frame, linen = _wood(rng), rng.uniform(0.5, 1.0, 3)
    parts = [Part(box(width + 0.06, length + 0.06, 0.2), _at(0, 0, 0.25), frame),
             Part(box(width, length, 0.2), _at(0, 0, 0.45), np.full(3, 0.9)),
             Part(box(width + 0.04, length * 0.7, 0.07), _at(0, length * 0.15 + 0.01, 0.585), linen),
             Part(box(width + 0.06, 0.06, rng.uniform(0.9, 1.2)), _at(0, -length / 2 - 0.03, 0.5), frame)]
    parts += legs(width + 0.06, length + 0.06, 0.15, 0.06, frame * 0.8)
    for k in range(1 if width < 1.2 else 2):
        x = 0.0 if width < 1.2 else (k - 0.5) * width / 2
        parts.append(Part(ellipsoid(min(0.33, width / 4), 0.2, 0.07, resolution=8), _at(x, -length / 2 + 0.3, 0.6), linen * 0.95))
    return Furniture(parts, (width / 2 + 0.03, length / 2 + 0.06))


def cabinet(rng: Rng, width: float | None = None, depth: float | None = None, height: float | None = None) -> Furniture:
    """A cabinet, sideboard, nightstand or wardrobe: carcass on a plinth, doors or drawers with gaps and handles."""
    width = width or rng.uniform(0.45, 1.6)
    depth = depth or rng.uniform(0.35, 0.6)
    height = height or float(rng.choice([rng.uniform(0.45, 0.9), rng.uniform(1.6, 2.2)]))
    color, metal = _wood(rng), np.full(3, 0.75)
    parts = [Part(box(width, depth - 0.02, height - 0.08), _at(0, -0.01, 0.08 + (height - 0.08) / 2), color),
             Part(box(width - 0.04, depth - 0.06, 0.08), _at(0, -0.03, 0.04), color * 0.6)]
    fronts = int(max(1, round(width / 0.5)))
    drawers = height < 1.0 and rng.random() < 0.5
    rows = int(rng.integers(2, 5)) if drawers else 1
    front_w, front_h = (width - 0.01) / fronts - 0.005, (height - 0.1) / rows - 0.005
    for i in range(fronts):
        for j in range(rows):
            x, z = -width / 2 + (i + 0.5) * width / fronts, 0.09 + (j + 0.5) * (height - 0.1) / rows
            parts.append(Part(box(front_w, 0.02, front_h), _at(x, depth / 2 - 0.01, z), color * 1.05))
            hx = x if drawers else x + (0.4 if i % 2 else -0.4) * front_w
            hz = z + (0.3 * front_h if drawers else 0.0)
            parts.append(Part(box(0.12 if drawers else 0.02, 0.025, 0.02 if drawers else 0.12), _at(hx, depth / 2 + 0.0125, hz), metal))
    return Furniture(parts, (width / 2, depth / 2), [(_at(0, 0, height), width, depth)])


def bookshelf(rng: Rng) -> Furniture:
    """A bookshelf: back, sides, 3-6 boards; runs of books (standing and leaning) and objects on them."""
    width, depth, height = rng.uniform(0.6, 1.6), rng.uniform(0.26, 0.4), rng.uniform(0.8, 2.2)
    color, board = _wood(rng), 0.02
    parts = [Part(box(width, board, height), _at(0, -depth / 2 + board / 2, height / 2), color * 0.8)]
    parts += [Part(box(board, depth, height), _at(x * (width / 2 - board / 2), 0, height / 2), color) for x in (-1, 1)]
    levels = np.linspace(0.06, height - board / 2, max(3, int(height / 0.35)))
    parts += [Part(box(width, depth, board), _at(0, 0, z), color) for z in levels]
    gap = float(np.diff(levels)[0])
    surfaces = []
    for z in levels[:-1]:
        x = -width / 2 + board
        while x < width / 2 - board - 0.05:
            if rng.random() < 0.15:
                surfaces.append((_at(x + 0.12, 0.0, z + board / 2), 0.2, depth * 0.6))
                x += rng.uniform(0.15, 0.3)
                continue
            t, h = rng.uniform(0.015, 0.06), rng.uniform(0.55, 0.95) * min(0.32, gap - 0.03)
            d = rng.uniform(0.6, 0.95) * depth
            lean = rng.uniform(0.1, 0.3) if rng.random() < 0.05 else 0.0
            parts.append(Part(box(t, d, h), _at(x + t / 2, -depth / 2 + d / 2 + 0.02, z + board / 2 + h / 2, pitch=lean),
                              rng.uniform(0.0, 1.0, 3)))
            x += t + 0.002 + (0.03 if lean else 0.0)
    return Furniture(parts, (width / 2, depth / 2), surfaces + [(_at(0, 0, height), width, depth)])


def kitchen_run(rng: Rng, length: float) -> Furniture:
    """A run of kitchen units along a wall: base cabinets with a 4 cm worktop and splash-back, a sink
    and a hob in it, upper wall cabinets, and a tall fridge unit at one end."""
    depth, counter = 0.6, rng.uniform(0.88, 0.92)
    carcass, worktop = np.full(3, rng.uniform(0.5, 0.95)), rng.uniform(0.1, 0.8, 3)
    fridge = 0.6 if length > 2.0 else 0.0
    run = length - fridge
    base = cabinet(rng, width=run, depth=depth - 0.02, height=counter - 0.04)
    parts = [Part(p.mesh, _at(-length / 2 + run / 2, 0, 0) @ p.T_prop_part, carcass if i == 0 else p.color)
             for i, p in enumerate(base.parts)]
    x0 = -length / 2 + run / 2
    parts.append(Part(box(run, depth, 0.04), _at(x0, 0, counter - 0.02), worktop))
    sink = rng.uniform(-run / 2 + 0.4, run / 2 - 0.4)
    parts.append(Part(box(0.5, 0.4, 0.005), _at(x0 + sink, 0, counter + 0.003), np.full(3, 0.8)))
    parts.append(Part(cylinder(0.015, 0.3, resolution=8), _at(x0 + sink, -depth / 2 + 0.08, counter + 0.15), np.full(3, 0.85)))
    parts.append(Part(box(0.25, 0.03, 0.03), _at(x0 + sink, -depth / 2 + 0.2, counter + 0.29, np.pi / 2), np.full(3, 0.85)))
    hob = sink + (0.8 if sink < 0 else -0.8)
    parts += [Part(cylinder(0.09, 0.01, resolution=16), _at(x0 + hob + dx, dy, counter + 0.005), np.full(3, 0.1))
              for dx in (-0.15, 0.15) for dy in (-0.12, 0.12)]
    wall_height = rng.uniform(0.6, 0.8)
    upper = cabinet(rng, width=run, depth=0.33, height=wall_height)
    lift = _at(x0, -depth / 2 + 0.165, counter + 0.55)
    parts += [Part(p.mesh, lift @ p.T_prop_part, carcass if i == 0 else p.color) for i, p in enumerate(upper.parts[2:])]
    parts.append(Part(box(run, 0.33, wall_height), lift @ _at(0, 0, 0.08 + wall_height / 2), carcass))
    if fridge:
        tall = rng.uniform(1.8, 2.1)
        parts.append(Part(box(0.6, depth, tall), _at(length / 2 - 0.3, 0, tall / 2), np.full(3, 0.9)))
        parts.append(Part(box(0.02, 0.03, 0.5), _at(length / 2 - 0.55, depth / 2 + 0.015, tall * 0.6), np.full(3, 0.6)))
    return Furniture(parts, (length / 2, depth / 2), [(_at(x0, 0.05, counter), run * 0.9, depth * 0.6)])


def desk_with_screen(rng: Rng) -> Furniture:
    """A desk with one or two screens on stands, a keyboard, a mouse and sometimes a desktop tower."""
    item = table(rng, width=rng.uniform(1.2, 1.8), depth=rng.uniform(0.7, 0.85), height=rng.uniform(0.72, 0.76))
    width, depth = 2 * item.half_extents[0], 2 * item.half_extents[1]
    top = item.surfaces[0][0][2, 3]
    for k in range(int(rng.integers(1, 3))):
        x = (k - 0.5) * 0.6 if k or rng.random() < 0.5 else 0.0
        item.parts += screen(rng, _at(x, -depth / 2 + 0.2, top, rng.uniform(-0.2, 0.2)))
    item.parts.append(Part(box(0.44, 0.14, 0.025), _at(0, 0.05, top + 0.0125), np.full(3, 0.15)))
    item.parts.append(Part(ellipsoid(0.035, 0.06, 0.02, resolution=6), _at(0.35, 0.05, top + 0.01), np.full(3, 0.2)))
    if rng.random() < 0.4:
        item.parts.append(Part(box(0.2, 0.45, 0.42), _at(width / 2 - 0.2, 0, 0.21), np.full(3, 0.1)))
    return item


def screen(rng: Rng, T_item_base: np.ndarray) -> list[Part]:
    """A flat screen (monitor or TV) on a foot and a neck; its face looks to +y of ``T_item_base``."""
    width = rng.uniform(0.5, 0.75) if rng.random() < 0.7 else rng.uniform(0.9, 1.45)
    height = width * 9 / 16 + 0.02
    black = np.full(3, 0.08)
    return [Part(box(0.25, 0.2, 0.015), T_item_base @ _at(0, 0, 0.0075), black),
            Part(box(0.05, 0.03, 0.12), T_item_base @ _at(0, -0.03, 0.07), black),
            Part(box(width, 0.03, height), T_item_base @ _at(0, 0, 0.11 + height / 2), black)]


def plant(rng: Rng) -> Furniture:
    """A potted plant: a tapered pot, soil, stems and 6-20 leaves (flattened ellipsoids), or a bushy crown."""
    pot_radius, pot_height = rng.uniform(0.1, 0.25), rng.uniform(0.15, 0.45)
    stem = rng.uniform(0.2, 1.2)
    parts = [Part(cylinder(pot_radius, pot_height, resolution=14), _at(0, 0, pot_height / 2), rng.uniform(0.2, 0.9, 3)),
             Part(cylinder(pot_radius * 0.92, 0.01, resolution=14), _at(0, 0, pot_height - 0.02), np.array([0.25, 0.17, 0.1]))]
    green = np.array([0.15, rng.uniform(0.35, 0.6), 0.12])
    for _ in range(int(rng.integers(1, 4))):
        tilt = rng.uniform(-0.3, 0.3, 2)
        parts.append(Part(cylinder(0.01, stem, resolution=6), _at(0, 0, pot_height + stem / 2, roll=tilt[0], pitch=tilt[1]),
                          green * 0.7))
    for _ in range(int(rng.integers(6, 21))):
        z = pot_height + rng.uniform(0.2, 1.05) * stem
        yaw, along = rng.uniform(-np.pi, np.pi), rng.uniform(0.0, 0.3) * (1 + stem)
        parts.append(Part(ellipsoid(rng.uniform(0.06, 0.18) * (0.5 + stem / 2), 0.03 + 0.02 * rng.random(), 0.008, resolution=6),
                          _at(along * np.cos(yaw), along * np.sin(yaw), z, yaw, pitch=rng.uniform(-0.6, 0.6)),
                          green * rng.uniform(0.8, 1.2)))
    reach = max(pot_radius, 0.3 * (1 + stem))
    return Furniture(parts, (reach, reach))


def clutter_item(rng: Rng) -> list[Part]:
    """A small object standing on z = 0: a box, a cup or bottle, a ball, a ring, a pile of books, a laptop, a bowl."""
    color = rng.uniform(0.0, 1.0, 3)
    kind = int(rng.integers(7))
    if kind == 0:
        size = rng.uniform(0.05, 0.3, 3)
        return [Part(box(*size), _at(0, 0, size[2] / 2), color)]
    if kind == 1:
        radius, height = rng.uniform(0.03, 0.09), rng.uniform(0.08, 0.32)
        parts = [Part(cylinder(radius, height, resolution=12), _at(0, 0, height / 2), color)]
        if height > 0.2:  # a bottle's neck
            parts.append(Part(cylinder(radius * 0.35, 0.08, resolution=8), _at(0, 0, height + 0.04), color))
        return parts
    if kind == 2:
        radius = rng.uniform(0.04, 0.14)
        return [Part(ellipsoid(radius, radius, radius, resolution=10), _at(0, 0, radius), color)]
    if kind == 3:
        ring, tube = rng.uniform(0.06, 0.16), rng.uniform(0.015, 0.045)
        return [Part(torus(ring, tube), _at(0, 0, tube), color)]
    if kind == 4:
        parts, z = [], 0.0
        for _ in range(rng.integers(2, 6)):
            size = rng.uniform([0.15, 0.2, 0.015], [0.25, 0.32, 0.05])
            parts.append(Part(box(*size), _at(0, 0, z + size[2] / 2, rng.uniform(-0.3, 0.3)), rng.uniform(0.0, 1.0, 3)))
            z += size[2]
        return parts
    if kind == 5:
        grey = np.full(3, rng.uniform(0.1, 0.7))
        return [Part(box(0.33, 0.23, 0.02), _at(0, 0, 0.01), grey),
                Part(box(0.33, 0.01, 0.22), _at(0, -0.115, 0.02, roll=-0.25) @ _at(0, 0, 0.11), grey)]
    radius = rng.uniform(0.08, 0.16)
    return [Part(ellipsoid(radius, radius, radius * 0.45, resolution=10), _at(0, 0, radius * 0.3), color)]
