"""KPConv for the KPFCN branch: kernel points, grid subsampling, radius neighbours, pyramids, blocks."""

from dbenet_core.kpconv.errors import KPConvError
from dbenet_core.kpconv.kernel_points import KERNEL_POINTS_15_CENTER, kernel_points, optimize_kernel_points
from dbenet_core.kpconv.neighbors import calibrate_neighbor_limits, radius_neighbors
from dbenet_core.kpconv.pyramid import KPConvPyramid, build_pyramid
from dbenet_core.kpconv.subsampling import grid_subsample

__all__ = [
    "KERNEL_POINTS_15_CENTER",
    "KPConvError",
    "KPConvPyramid",
    "build_pyramid",
    "calibrate_neighbor_limits",
    "grid_subsample",
    "kernel_points",
    "optimize_kernel_points",
    "radius_neighbors",
]
