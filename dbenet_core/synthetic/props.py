"""Movable props shared by streets and industrial sites: people, vehicles, pallets (metres, z up).

Each prop is a list of :class:`Part` in the prop's own frame (origin on the floor under its centre,
x forward); :func:`add_parts` places them into a :class:`MeshBuilder` with one T_world_prop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbenet_core.synthetic.meshes import MeshBuilder, box, cylinder, ellipsoid, pose


@dataclass
class Part:
    """One primitive of a prop: (vertices, triangles), T_prop_part, RGB colour, LiDAR reflectivity."""

    mesh: tuple[np.ndarray, np.ndarray]
    T_prop_part: np.ndarray
    color: np.ndarray
    reflectivity: float = 0.5


def add_parts(builder: MeshBuilder, parts: list[Part], T_world_prop: np.ndarray) -> None:
    """Place every part of a prop at ``T_world_prop``."""
    for part in parts:
        builder.add(part.mesh, T_world_prop @ part.T_prop_part, part.reflectivity, part.color)


def person(rng: np.random.Generator) -> list[Part]:
    """A standing or walking adult, 1.55-1.95 m tall: legs, torso, arms, head (facing +x)."""
    height = rng.uniform(1.55, 1.95)
    clothes, trousers = rng.uniform(0.05, 0.9, 3), rng.uniform(0.05, 0.5, 3)
    skin = np.array([0.8, 0.6, 0.5]) * rng.uniform(0.5, 1.1)
    leg, torso = 0.47 * height, 0.3 * height
    stride = rng.uniform(-0.35, 0.35)  # leg swing (rad): 0 is standing
    parts = []
    for side, swing in ((-1.0, stride), (1.0, -stride)):
        hip = np.array([0.0, side * 0.1, leg])
        T = pose(0.0, hip, pitch=swing) @ pose(0.0, (0.0, 0.0, -leg / 2))
        parts.append(Part(cylinder(0.07, leg, resolution=8), T, trousers, 0.3))
        arm = pose(0.0, (0.0, side * 0.24, leg + torso * 0.95), pitch=-swing * 0.8) @ pose(0.0, (0.0, 0.0, -0.3 * height / 2))
        parts.append(Part(cylinder(0.045, 0.3 * height, resolution=8), arm, clothes, 0.4))
    parts.append(Part(ellipsoid(0.13, 0.2, torso / 2, resolution=8), pose(0.0, (0.0, 0.0, leg + torso / 2)), clothes, 0.4))
    head = 0.12 * height / 2
    parts.append(Part(ellipsoid(head * 0.9, head * 0.8, head, resolution=8),
                      pose(0.0, (0.0, 0.0, leg + torso + 0.05 + head)), skin, 0.5))
    if rng.random() < 0.3:  # a backpack or a bag
        parts.append(Part(box(0.18, 0.32, 0.4), pose(0.0, (-0.2, 0.0, leg + torso * 0.6)), rng.uniform(0, 0.6, 3), 0.4))
    return parts


def car(rng: np.random.Generator, kind: str | None = None) -> list[Part]:
    """A car, van or small truck (x forward): body, cabin or cargo box, windows, four wheels, mirrors."""
    kind = kind or str(rng.choice(["car", "car", "car", "van", "truck"]))
    length = {"car": rng.uniform(3.8, 4.9), "van": rng.uniform(4.8, 5.9), "truck": rng.uniform(6.0, 8.5)}[kind]
    width = rng.uniform(1.7, 2.0) if kind == "car" else rng.uniform(1.95, 2.45)
    clearance, wheel = (0.18, 0.32) if kind == "car" else (0.25, 0.4)
    paint = rng.uniform(0.05, 0.95, 3)
    glass = np.array([0.1, 0.12, 0.15])
    shine = rng.uniform(0.4, 0.9)
    parts = []
    body = rng.uniform(0.55, 0.75) if kind == "car" else rng.uniform(1.6, 2.2)
    parts.append(Part(box(length, width, body), pose(0.0, (0.0, 0.0, clearance + body / 2)), paint, shine))
    if kind == "car":
        cabin_length, cabin_height = length * rng.uniform(0.45, 0.6), rng.uniform(0.45, 0.6)
        cabin_x = -length * rng.uniform(0.02, 0.1)
        parts.append(Part(box(cabin_length, width * 0.86, cabin_height),
                          pose(0.0, (cabin_x, 0.0, clearance + body + cabin_height / 2)), glass, 0.15))
        parts.append(Part(box(cabin_length * 0.8, width * 0.8, 0.04),
                          pose(0.0, (cabin_x, 0.0, clearance + body + cabin_height)), paint, shine))
    elif kind == "truck":
        cab = 1.9
        parts[0] = Part(box(cab, width, body), pose(0.0, (length / 2 - cab / 2, 0.0, clearance + body / 2)), paint, shine)
        cargo = length - cab - 0.2
        parts.append(Part(box(cargo, width, body + 0.6), pose(0.0, (-length / 2 + cargo / 2, 0.0, clearance + (body + 0.6) / 2 + 0.3)),
                          rng.uniform(0.5, 1.0, 3), 0.7))
    for side in (-1.0, 1.0):
        parts.append(Part(box(0.1, 0.18, 0.1), pose(0.0, (length * 0.2, side * (width / 2 + 0.08), clearance + body + 0.05)),
                          paint, shine))
        for along in (-0.33 * length, 0.33 * length):
            parts.append(Part(cylinder(wheel, 0.22, resolution=14), pose(0.0, (along, side * (width / 2 - 0.08), wheel),
                                                                        roll=np.pi / 2), np.full(3, 0.05), 0.1))
    for end, color in ((1.0, np.array([0.9, 0.9, 0.8])), (-1.0, np.array([0.8, 0.1, 0.1]))):
        for side in (-1.0, 1.0):
            parts.append(Part(box(0.04, 0.25, 0.12), pose(0.0, (end * length / 2, side * width * 0.35, clearance + body * 0.7)),
                              color, 0.95))
    return parts


def pallet_with_load(rng: np.random.Generator) -> list[Part]:
    """A 1.2 x 0.8 m wooden pallet (deck boards on three runners) with a stack of boxes or a wrapped load."""
    wood = np.array([0.7, 0.55, 0.35]) * rng.uniform(0.8, 1.1)
    parts = [Part(box(1.2, 0.1, 0.1), pose(0.0, (0.0, y, 0.05)), wood, 0.4) for y in (-0.35, 0.0, 0.35)]
    parts += [Part(box(0.1, 0.8, 0.025), pose(0.0, (x, 0.0, 0.1125)), wood, 0.4) for x in np.linspace(-0.55, 0.55, 7)]
    z = 0.125
    for _ in range(rng.integers(0, 4)):
        size = rng.uniform([0.5, 0.4, 0.25], [1.2, 0.8, 0.6])
        parts.append(Part(box(*size), pose(rng.uniform(-0.1, 0.1), (0.0, 0.0, z + size[2] / 2)),
                          np.array([0.6, 0.45, 0.3]) * rng.uniform(0.8, 1.2), 0.5))
        z += size[2]
    return parts
