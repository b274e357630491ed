"""Outdoor street scenes along a gently curving road (world frame, z up, metres).

The road follows a :class:`Centreline`. Around it: slightly uneven ground, raised sidewalks whose
road-side faces are kerbs, buildings with facade relief (pilasters, balconies, setbacks, awnings),
poles and street lamps, parked cars, trees and bushes made of blobs, street furniture and, at the
layout's densities, people and stopped vehicles (:mod:`props`). Every
size, gap and offset is drawn at random so that no stretch of the street repeats another.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from dbenet_core.synthetic.meshes import MeshBuilder, SceneMesh, box, cylinder, ellipsoid, height_field, pose
from dbenet_core.synthetic.props import Part, add_parts, car, person


@dataclass
class Centreline:
    """Road centreline sampled at ``spacing`` metres of arc length: positions [S, 2] (xy) and headings [S] (rad)."""

    arc_length: np.ndarray
    xy: np.ndarray
    heading: np.ndarray

    @classmethod
    def random(cls, start: float, stop: float, rng: np.random.Generator, max_curvature: float = 1.0 / 80.0,
               spacing: float = 0.25) -> "Centreline":
        """A smooth curve over arc lengths ``start`` .. ``stop`` (metres), |curvature| <= ``max_curvature`` (1/m)."""
        s = np.arange(start, stop + spacing, spacing)
        wavelengths = rng.uniform(120.0, 400.0, size=2)
        phases = rng.uniform(0.0, 2.0 * np.pi, size=2)
        # Each component's curvature amplitude is half of the bound, so their sum stays within it.
        amplitudes = 0.5 * max_curvature * wavelengths / (2.0 * np.pi) * rng.uniform(0.3, 1.0, size=2)
        heading = rng.uniform(-np.pi, np.pi) + (amplitudes * np.sin(2.0 * np.pi * s[:, None] / wavelengths + phases)).sum(1)
        step = np.stack([np.cos(heading), np.sin(heading)], axis=1) * spacing
        xy = np.cumsum(step, axis=0)
        xy -= xy[np.searchsorted(s, 0.0)]
        return cls(arc_length=s, xy=xy, heading=heading)

    def at(self, s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position(s) [..., 2] and heading(s) [...] at arc length(s) ``s`` (linear interpolation)."""
        s = np.asarray(s, dtype=np.float64)
        x = np.interp(s, self.arc_length, self.xy[:, 0])
        y = np.interp(s, self.arc_length, self.xy[:, 1])
        heading = np.interp(s, self.arc_length, self.heading)
        return np.stack([x, y], axis=-1), heading

    def frame(self, s: float, lateral: float) -> tuple[np.ndarray, float]:
        """World xy of the point ``lateral`` metres left of the centreline at ``s``, and the heading there."""
        xy, heading = self.at(s)
        left = np.array([-np.sin(heading), np.cos(heading)])
        return xy + lateral * left, float(heading)


@dataclass
class Ground:
    """Slightly uneven terrain: z = sum of a few long-wavelength sinusoids (metres)."""

    amplitudes: np.ndarray
    wave_vectors: np.ndarray
    phases: np.ndarray

    @classmethod
    def random(cls, rng: np.random.Generator, relief: float = 0.25) -> "Ground":
        """Terrain with a total peak amplitude of ``relief`` metres and wavelengths of 25 .. 120 m."""
        count = 4
        directions = rng.uniform(0.0, 2.0 * np.pi, size=count)
        wavelengths = rng.uniform(25.0, 120.0, size=count)
        wave_vectors = np.stack([np.cos(directions), np.sin(directions)], axis=1) * (2.0 * np.pi / wavelengths)[:, None]
        amplitudes = relief * rng.dirichlet(np.ones(count))
        return cls(amplitudes=amplitudes, wave_vectors=wave_vectors, phases=rng.uniform(0.0, 2.0 * np.pi, size=count))

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Ground height (metres) at world positions ``xy`` [..., 2]."""
        xy = np.asarray(xy, dtype=np.float64)
        return (self.amplitudes * np.sin(xy @ self.wave_vectors.T + self.phases)).sum(-1)

    def gradient(self, xy: np.ndarray) -> np.ndarray:
        """Slope (dz/dx, dz/dy) at world positions ``xy`` [..., 2] (dimensionless)."""
        xy = np.asarray(xy, dtype=np.float64)
        return (self.amplitudes * np.cos(xy @ self.wave_vectors.T + self.phases)) @ self.wave_vectors


@dataclass
class StreetLayout:
    """Cross-section of the street (metres, measured from the centreline)."""

    road_half_width: float
    sidewalk_width: float
    sidewalk_height: float = 0.15
    people_per_100m: float = 0.0
    vehicles_per_100m: float = 0.0
    crossing_spacing: float = 0.0  # mean distance between side-street crossings (m); 0: none
    crossings: tuple[tuple[float, float], ...] = ()  # arc-length intervals of the crossings (m)


def _grey(rng: np.random.Generator, low: float, high: float) -> np.ndarray:
    return np.full(3, rng.uniform(low, high)) + rng.normal(scale=0.03, size=3)


class StreetBuilder:
    """Places the objects of one street into a :class:`MeshBuilder`."""

    def __init__(self, centreline: Centreline, ground: Ground, layout: StreetLayout, rng: np.random.Generator) -> None:
        self.centreline = centreline
        self.ground = ground
        self.layout = layout
        self.rng = rng
        self.mesh = MeshBuilder()

    def place(self, mesh: tuple[np.ndarray, np.ndarray], s: float, lateral: float, z_above_ground: float,
              reflectivity: float, color: np.ndarray, yaw_offset: float = 0.0, roll: float = 0.0) -> None:
        """Put ``mesh`` with its centre ``z_above_ground`` over the terrain at (``s``, ``lateral``) of the centreline."""
        xy, heading = self.centreline.frame(s, lateral)
        z = float(self.ground.height(xy)) + z_above_ground
        self.mesh.add(mesh, pose(heading + yaw_offset, (xy[0], xy[1], z), roll=roll), reflectivity, color)

    def add_ground(self, margin: float = 40.0, spacing: float = 1.0) -> None:
        """Terrain grid covering the centreline's bounding box plus ``margin`` metres, asphalt-like."""
        low = self.centreline.xy.min(0) - margin
        high = self.centreline.xy.max(0) + margin
        x = np.arange(low[0], high[0] + spacing, spacing)
        y = np.arange(low[1], high[1] + spacing, spacing)
        xx, yy = np.meshgrid(x, y)
        z = self.ground.height(np.stack([xx, yy], axis=-1))
        vertices, triangles = height_field(x, y, z)
        texture = 0.15 + 0.05 * self.rng.standard_normal(len(triangles))  # the road's intensity is not uniform
        self.mesh.add((vertices, triangles), np.eye(4), texture, (0.3, 0.3, 0.32))

    def crosses(self, s0: float, s1: float) -> bool:
        """Whether the stretch ``s0`` .. ``s1`` (arc length, metres) meets a side-street crossing."""
        return any(s0 < b and a < s1 for a, b in self.layout.crossings)

    def add_sidewalks(self, s_start: float, s_stop: float, segment: float = 2.0) -> None:
        """Raised sidewalk slabs on both sides; their road-side faces are the kerbs."""
        lay = self.layout
        depth = 0.6
        lateral = lay.road_half_width + lay.sidewalk_width / 2.0
        for side in (1.0, -1.0):
            for s in np.arange(s_start, s_stop, segment):
                if self.crosses(s, s + segment):
                    continue
                slab = box(segment + 0.05, lay.sidewalk_width, lay.sidewalk_height + depth)
                self.place(slab, s + segment / 2.0, side * lateral, (lay.sidewalk_height - depth) / 2.0,
                           0.35, (0.55, 0.55, 0.52))

    def add_buildings(self, s_start: float, s_stop: float) -> None:
        """Rows of buildings on both sides with random widths, gaps, heights and facade relief."""
        for side in (1.0, -1.0):
            s = s_start
            while s < s_stop:
                if self.rng.random() < 0.2:
                    gap = self.rng.uniform(6.0, 20.0)
                    self.add_vegetation(s, s + gap, side)
                    s += gap
                    continue
                width = self.rng.uniform(8.0, 28.0)
                if not self.crosses(s, s + width):
                    self.add_building(s + width / 2.0, width, side)
                s += width + self.rng.uniform(0.0, 3.0)

    def add_building(self, s_mid: float, width: float, side: float) -> None:
        """One building of ``width`` metres along the road, its facade facing the road."""
        rng, lay = self.rng, self.layout
        depth = rng.uniform(8.0, 16.0)
        height = rng.uniform(5.0, 26.0)
        front = lay.road_half_width + lay.sidewalk_width + rng.uniform(0.0, 2.0)
        color = _grey(rng, 0.3, 0.8)
        reflectivity = rng.uniform(0.2, 0.6)
        buried = 1.0
        self.place(box(width, depth, height + buried), s_mid, side * (front + depth / 2.0), (height - buried) / 2.0,
                   reflectivity, color)
        if height > 10.0 and rng.random() < 0.5:
            top = rng.uniform(2.5, 6.0)
            inset = rng.uniform(1.0, 3.0)
            self.place(box(width * rng.uniform(0.5, 0.9), depth - inset, top), s_mid,
                       side * (front + inset + (depth - inset) / 2.0), height + top / 2.0, reflectivity, color)
        self.add_facade_relief(s_mid, width, front, height, side, reflectivity, color)

    def add_facade_relief(self, s_mid: float, width: float, front: float, height: float, side: float,
                          reflectivity: float, color: np.ndarray) -> None:
        """Pilasters, balconies and a shop awning protruding from the facade toward the road."""
        rng = self.rng
        if rng.random() < 0.6:
            spacing = rng.uniform(2.5, 6.0)
            pilaster_width, protrusion = rng.uniform(0.3, 0.7), rng.uniform(0.15, 0.45)
            for offset in np.arange(-width / 2.0 + pilaster_width / 2.0, width / 2.0, spacing):
                self.place(box(pilaster_width, protrusion, height), s_mid + offset,
                           side * (front - protrusion / 2.0), height / 2.0, reflectivity, color)
        floor_height = rng.uniform(2.8, 3.5)
        if rng.random() < 0.5 and height > 2.0 * floor_height:
            balcony_width, protrusion = rng.uniform(1.5, 4.0), rng.uniform(0.8, 1.4)
            columns = rng.uniform(-width / 2.0 + balcony_width / 2.0, width / 2.0 - balcony_width / 2.0,
                                  size=rng.integers(1, 4))
            for level in np.arange(floor_height, height - 1.0, floor_height):
                for offset in columns:
                    self.place(box(balcony_width, protrusion, 0.15), s_mid + offset, side * (front - protrusion / 2.0),
                               level, reflectivity, color)
                    self.place(box(balcony_width, 0.08, 1.0), s_mid + offset, side * (front - protrusion + 0.04),
                               level + 0.5, 0.5, (0.2, 0.2, 0.2))
        if rng.random() < 0.4:
            protrusion = rng.uniform(1.0, 2.0)
            self.place(box(width * rng.uniform(0.3, 0.9), protrusion, 0.3), s_mid + rng.uniform(-1.0, 1.0),
                       side * (front - protrusion / 2.0), rng.uniform(2.6, 3.4), 0.6, rng.uniform(0.2, 0.9, 3))

    def add_vegetation(self, s_start: float, s_stop: float, side: float) -> None:
        """Trees and bushes (clusters of ellipsoid blobs) filling a gap between buildings."""
        rng, lay = self.rng, self.layout
        near = lay.road_half_width + lay.sidewalk_width
        for _ in range(rng.integers(1, 4)):
            s = rng.uniform(s_start, s_stop)
            lateral = side * (near + rng.uniform(0.5, 8.0))
            if rng.random() < 0.6:
                self.add_tree(s, lateral)
            else:
                self.add_blobs(s, lateral, count=int(rng.integers(3, 9)), radius=(0.3, 0.8), spread=1.2, z_centre=0.5)

    def add_tree(self, s: float, lateral: float) -> None:
        """A trunk with a crown of 5 .. 12 blobs."""
        rng = self.rng
        trunk = rng.uniform(2.0, 4.5)
        self.place(cylinder(rng.uniform(0.12, 0.3), trunk, resolution=10), s, lateral, trunk / 2.0, 0.3, (0.35, 0.25, 0.15))
        self.add_blobs(s, lateral, count=int(rng.integers(5, 13)), radius=(0.6, 1.6), spread=1.8,
                       z_centre=trunk + rng.uniform(0.8, 1.8))

    def add_blobs(self, s: float, lateral: float, count: int, radius: tuple[float, float], spread: float,
                  z_centre: float) -> None:
        """``count`` random ellipsoids scattered around a centre: foliage-like clutter."""
        rng = self.rng
        green = np.array([0.15, rng.uniform(0.35, 0.6), 0.15])
        for _ in range(count):
            dx, dy, dz = rng.normal(scale=spread, size=3)
            r = rng.uniform(*radius, size=3)
            self.place(ellipsoid(*r, resolution=5), s + dx, lateral + dy, max(z_centre + 0.5 * dz, r[2] * 0.5),
                       rng.uniform(0.3, 0.55), green, yaw_offset=rng.uniform(0.0, np.pi))

    def add_poles(self, s_start: float, s_stop: float) -> None:
        """Poles near the kerb, some with a lamp arm or a sign plate, at random spacings."""
        rng, lay = self.rng, self.layout
        for side in (1.0, -1.0):
            s = s_start + rng.uniform(0.0, 15.0)
            while s < s_stop:
                lateral = side * (lay.road_half_width + rng.uniform(0.4, 0.9))
                height = rng.uniform(3.0, 9.0)
                base = lay.sidewalk_height
                self.place(cylinder(rng.uniform(0.06, 0.15), height, resolution=10), s, lateral, base + height / 2.0,
                           0.5, (0.4, 0.4, 0.45))
                kind = rng.random()
                if kind < 0.4 and height > 5.0:
                    arm = rng.uniform(1.0, 2.5)
                    self.place(box(0.12, arm, 0.12), s, lateral - side * arm / 2.0, base + height - 0.1, 0.5,
                               (0.4, 0.4, 0.45))
                    self.place(box(0.5, 0.3, 0.15), s, lateral - side * arm, base + height - 0.25, 0.8, (0.9, 0.9, 0.8))
                elif kind < 0.7:
                    plate = rng.uniform(0.5, 1.0)
                    self.place(box(0.05, plate, plate), s, lateral, base + min(height, 3.0) - plate / 2.0, 0.9,
                               rng.uniform(0.2, 1.0, 3), yaw_offset=rng.uniform(-0.3, 0.3))
                s += rng.uniform(10.0, 35.0)

    def add_parked_cars(self, s_start: float, s_stop: float) -> None:
        """Boxy cars (body, cabin, wheels) along both road edges, in random runs with gaps."""
        rng, lay = self.rng, self.layout
        for side in (1.0, -1.0):
            s = s_start
            while s < s_stop:
                if rng.random() < 0.35:
                    s += rng.uniform(5.0, 25.0)
                    continue
                length = rng.uniform(3.6, 5.2)
                if not self.crosses(s, s + length):
                    self.add_car(s + length / 2.0, side * (lay.road_half_width - 1.1), length)
                s += length + rng.uniform(0.6, 3.0)

    def add_car(self, s: float, lateral: float, length: float) -> None:
        """One parked car: body box, cabin box and four wheels (cylinders on their side)."""
        rng = self.rng
        width = rng.uniform(1.65, 1.95)
        body_height = rng.uniform(0.6, 0.9)
        yaw = rng.uniform(-0.06, 0.06)
        color = rng.uniform(0.05, 0.95, 3)
        reflectivity = rng.uniform(0.3, 0.9)
        clearance = 0.3
        self.place(box(length, width, body_height), s, lateral, clearance + body_height / 2.0, reflectivity, color,
                   yaw_offset=yaw)
        cabin_length = length * rng.uniform(0.4, 0.65)
        cabin_height = rng.uniform(0.45, 0.7)
        self.place(box(cabin_length, width * 0.88, cabin_height), s - length * rng.uniform(0.0, 0.12), lateral,
                   clearance + body_height + cabin_height / 2.0, 0.2, (0.15, 0.15, 0.2), yaw_offset=yaw)
        for along in (-0.32 * length, 0.32 * length):
            for across in (-width / 2.0, width / 2.0):
                self.place(cylinder(0.32, 0.22, resolution=12), s + along, lateral + across, 0.32, 0.1,
                           (0.05, 0.05, 0.05), yaw_offset=yaw, roll=np.pi / 2.0)

    def add_street_furniture(self, s_start: float, s_stop: float) -> None:
        """Bins, benches and bollards on the sidewalks."""
        rng, lay = self.rng, self.layout
        for side in (1.0, -1.0):
            for s in rng.uniform(s_start, s_stop, size=int((s_stop - s_start) / 15.0)):
                lateral = side * (lay.road_half_width + rng.uniform(0.5, lay.sidewalk_width - 0.3))
                size = rng.uniform([0.3, 0.3, 0.4], [1.8, 0.7, 1.1])
                self.place(box(*size), s, lateral, lay.sidewalk_height + size[2] / 2.0, rng.uniform(0.2, 0.8),
                           rng.uniform(0.1, 0.9, 3), yaw_offset=rng.uniform(-0.2, 0.2))


    def add_people_and_traffic(self, s_start: float, s_stop: float) -> None:
        """People on the sidewalks and stopped cars, vans and trucks in both lanes, at the layout's
        densities (per 100 m of road)."""
        rng, lay = self.rng, self.layout
        length = (s_stop - s_start) / 100.0
        for _ in range(rng.poisson(lay.people_per_100m * length)):
            side = rng.choice([-1.0, 1.0])
            lateral = side * (lay.road_half_width + rng.uniform(0.3, lay.sidewalk_width - 0.3))
            self.place_parts(person(rng), rng.uniform(s_start, s_stop), lateral, lay.sidewalk_height,
                             rng.uniform(-np.pi, np.pi))
        for _ in range(rng.poisson(lay.vehicles_per_100m * length)):
            lane = rng.choice([-0.5, 0.5]) * lay.road_half_width
            self.place_parts(car(rng), rng.uniform(s_start, s_stop), lane + rng.uniform(-0.5, 0.5), 0.0,
                             (0.0 if lane < 0 else np.pi) + rng.uniform(-0.05, 0.05))

    def place_parts(self, parts: list[Part], s: float, lateral: float, z_above_ground: float, yaw_offset: float) -> None:
        """Put a prop (:mod:`props`) standing ``z_above_ground`` over the terrain at (``s``, ``lateral``)."""
        xy, heading = self.centreline.frame(s, lateral)
        z = float(self.ground.height(xy)) + z_above_ground
        add_parts(self.mesh, parts, pose(heading + yaw_offset, (xy[0], xy[1], z)))


def street_scene(centreline: Centreline, ground: Ground, layout: StreetLayout, rng: np.random.Generator) -> SceneMesh:
    """The full street mesh along ``centreline`` (world frame, metres); with a ``crossing_spacing``,
    side streets 8-14 m wide cross it (no buildings, sidewalks or parked cars there)."""
    s_start, s_stop = float(centreline.arc_length[0]), float(centreline.arc_length[-1])
    if layout.crossing_spacing > 0.0:
        starts = s_start + np.cumsum(rng.uniform(0.5, 1.5, int((s_stop - s_start) / layout.crossing_spacing) + 1)
                                     * layout.crossing_spacing)
        layout = dataclasses.replace(layout, crossings=tuple((a, a + rng.uniform(8.0, 14.0)) for a in starts if a < s_stop))
    builder = StreetBuilder(centreline, ground, layout, rng)
    builder.add_ground()
    builder.add_sidewalks(s_start, s_stop)
    builder.add_buildings(s_start, s_stop)
    builder.add_poles(s_start, s_stop)
    builder.add_parked_cars(s_start, s_stop)
    builder.add_street_furniture(s_start, s_stop)
    builder.add_people_and_traffic(s_start, s_stop)
    return builder.mesh.build()
