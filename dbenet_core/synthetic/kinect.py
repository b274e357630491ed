"""A Kinect-like structured-light depth image model: what the sensor gets wrong, pixel by pixel.

Steps, for a depth image ray-cast at the camera's pixels (sources: ../shared/SENSORS_AND_TRAINING.md
section 1, Nguyen, Izadi and Lovell 2012, and ankurhanda/simkinect):
1. lateral jitter: each pixel reads the depth of a neighbour offset by N(0, ``lateral_px``) pixels;
2. axial noise: sigma_z = 0.0012 + 0.0019 (z - 0.4)^2 + 0.0001 / sqrt(z) * theta^2 / (pi/2 - theta)^2
   metres at depth z and incidence theta (rad);
3. disparity quantisation: disparity f b / z rounded to ``disparity_step`` pixels (1/8 px at
   f = 525 px, b = 7.5 cm: a 1.3 cm depth step at 2 m, 5 cm at 4 m);
4. holes: the projector's shadow (background pixels that the baseline hides behind a nearer edge),
   a one-pixel band around depth edges, incidence beyond ``grazing_deg`` (ramped from 15 deg
   before), dark surfaces (low albedo, which return no pattern), irregular blobs (``blob_fraction`` of
   the image) and single pixels (``pixel_dropout``), and depths outside the camera's
   ``min_depth`` .. ``max_depth``.
Depth images are [H, W] float32 metres along the optical axis, 0 where missing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbenet_core.synthetic.sensors import DepthCamera, Raycaster, rotate


@dataclass
class KinectNoise:
    """Parameters of :func:`kinect_depth` (metres, pixels of the full-resolution image, degrees)."""

    baseline: float = 0.075
    disparity_step: float = 1.0 / 8.0
    lateral_px: float = 0.5
    grazing_deg: float = 80.0
    edge_jump: float = 0.05  # a depth edge: neighbours differ by more than edge_jump x z metres
    dark_albedo: float = 0.12
    blob_fraction: float = 0.015
    pixel_dropout: float = 0.002

    def axial_sigma(self, z: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Standard deviation (metres) of the depth noise at depth ``z`` (m) and incidence ``theta`` (rad)."""
        theta = np.minimum(theta, np.radians(88.0))
        return 0.0012 + 0.0019 * (z - 0.4) ** 2 + 0.0001 / np.sqrt(z) * theta**2 / (np.pi / 2 - theta) ** 2


@dataclass
class DepthRender:
    """A ray-cast depth image: ``depth`` [H, W] (m, inf where no hit), |cos incidence| and the RGB
    colour [H, W, 3] of the surface hit (0 where no hit)."""

    depth: np.ndarray
    cos_incidence: np.ndarray
    color: np.ndarray


def image_shape(camera: DepthCamera) -> tuple[int, int]:
    """(rows, columns) of ``camera``'s images at its stride."""
    return len(range(0, camera.height, camera.stride)), len(range(0, camera.width, camera.stride))


def render_depth(camera: DepthCamera, raycaster: Raycaster, T_world_camera: np.ndarray) -> DepthRender:
    """The exact depth image of the scene seen from ``T_world_camera`` (OpenCV camera frame)."""
    rows, columns = image_shape(camera)
    rays = camera.pixel_rays()
    hits = raycaster.cast(T_world_camera[:3, 3], rotate(rays, T_world_camera[:3, :3]))
    color = np.zeros((len(rays), 3), dtype=np.float32)
    hit = hits.triangle >= 0
    color[hit] = raycaster.mesh.colors[hits.triangle[hit]]
    return DepthRender(hits.t.reshape(rows, columns), hits.cos_incidence.reshape(rows, columns), color.reshape(rows, columns, 3))


def _blobs(shape: tuple[int, int], fraction: float, rng: np.random.Generator) -> np.ndarray:
    """A boolean mask of irregular blobs covering about ``fraction`` of an image of ``shape``."""
    coarse = rng.random((max(2, shape[0] // 24), max(2, shape[1] // 24)))
    rows = np.linspace(0, coarse.shape[0] - 1, shape[0])
    cols = np.linspace(0, coarse.shape[1] - 1, shape[1])
    r0, c0 = np.floor(rows).astype(int), np.floor(cols).astype(int)
    r1, c1 = np.minimum(r0 + 1, coarse.shape[0] - 1), np.minimum(c0 + 1, coarse.shape[1] - 1)
    fr, fc = (rows - r0)[:, None], (cols - c0)[None, :]
    smooth = ((1 - fr) * ((1 - fc) * coarse[np.ix_(r0, c0)] + fc * coarse[np.ix_(r0, c1)])
              + fr * ((1 - fc) * coarse[np.ix_(r1, c0)] + fc * coarse[np.ix_(r1, c1)]))
    smooth += 0.01 * rng.standard_normal(shape)
    return smooth > np.quantile(smooth, 1.0 - fraction)


def kinect_depth(render: DepthRender, camera: DepthCamera, noise: KinectNoise, rng: np.random.Generator) -> np.ndarray:
    """The depth image [H, W] float32 (metres, 0 = missing) that a Kinect would return for ``render``."""
    rows, columns = render.depth.shape
    stride = camera.stride
    scale = noise.lateral_px / stride
    dv = np.clip(np.rint(rng.normal(0.0, scale, (rows, columns))).astype(int) + np.arange(rows)[:, None], 0, rows - 1)
    du = np.clip(np.rint(rng.normal(0.0, scale, (rows, columns))).astype(int) + np.arange(columns)[None, :], 0, columns - 1)
    z = render.depth[dv, du].astype(np.float64)
    cos_incidence = render.cos_incidence[dv, du]
    albedo = render.color[dv, du].mean(axis=2)
    finite = np.isfinite(z)
    fb = camera.fx * noise.baseline  # focal length (full-resolution pixels) x baseline (m)
    disparity = np.where(finite, fb / np.where(finite, z, 1.0), 0.0)
    # A background pixel u is hidden from the projector (to the camera's +x side) by a nearer surface
    # at u + k when their disparities differ by more than k full-resolution pixels: with
    # A = disparity - column x stride, when some A to the right of u exceeds A at u.
    relative = disparity - stride * np.arange(columns)[None, :]
    to_the_right = np.maximum.accumulate(relative[:, ::-1], axis=1)[:, ::-1]
    shadow = np.zeros_like(finite)
    shadow[:, :-1] = to_the_right[:, 1:] > relative[:, :-1] + 0.5 * stride
    near = np.where(finite, z, 1e3)
    edge = np.zeros_like(finite)
    for a, b, before, after in ((near[1:], near[:-1], ((1, 0), (0, 0)), ((0, 1), (0, 0))),
                                (near[:, 1:], near[:, :-1], ((0, 0), (1, 0)), ((0, 0), (0, 1)))):
        jumped = np.abs(a - b) > noise.edge_jump * np.minimum(a, b)
        edge |= np.pad(jumped, before) | np.pad(jumped, after)
    theta = np.arccos(np.clip(cos_incidence, 0.0, 1.0))
    grazing = np.clip((np.degrees(theta) - noise.grazing_deg + 15.0) / 15.0, 0.0, 1.0)
    dark = np.clip((noise.dark_albedo - albedo) / noise.dark_albedo, 0.0, 1.0)
    lost = (rng.random(z.shape) < np.maximum(grazing**2, dark)) | (rng.random(z.shape) < noise.pixel_dropout)
    lost |= _blobs(z.shape, noise.blob_fraction, rng) | shadow | edge
    z_noisy = z + rng.standard_normal(z.shape) * noise.axial_sigma(np.where(finite, z, 1.0), theta)
    quantised = noise.disparity_step * np.rint(fb / np.maximum(z_noisy, 1e-3) / noise.disparity_step)
    depth = fb / np.maximum(quantised, 1e-6)
    valid = finite & ~lost & (depth >= camera.min_depth) & (depth <= camera.max_depth)
    return np.where(valid, depth, 0.0).astype(np.float32)
