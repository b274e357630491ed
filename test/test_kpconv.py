"""KPConv geometry and layers: kernel points, grid subsampling, neighbours, pyramids, KPConv."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dbenet_core.kpconv import (
    KERNEL_POINTS_15_CENTER,
    KPConvError,
    build_pyramid,
    calibrate_neighbor_limits,
    grid_subsample,
    kernel_points,
    optimize_kernel_points,
    radius_neighbors,
)
from dbenet_core.kpconv import blocks
from dbenet_core.kpconv.blocks import KPConv, Neighborhood, ResnetBottleneckBlock, max_pool
from dbenet_core.kpconv.neighbors import SupportTree
from dbenet_core.kpconv.subsampling import cell_ranks
from dbenet_core.model.config import INDOOR_NEIGHBOR_LIMITS, OUTDOOR_NEIGHBOR_LIMITS


def test_stored_kernel_points_are_reproduced_by_the_optimisation():
    recomputed = optimize_kernel_points(15, seed=0)
    np.testing.assert_allclose(recomputed, KERNEL_POINTS_15_CENTER, atol=1e-9)


def test_kernel_disposition_is_centred_and_spread():
    points = kernel_points(radius=0.0625)
    assert points.shape == (15, 3) and points.dtype == np.float32
    np.testing.assert_array_equal(points[0], 0.0)
    radii = np.linalg.norm(KERNEL_POINTS_15_CENTER[1:], axis=1)
    assert radii.mean() == pytest.approx(0.66, abs=1e-9)
    distances = np.linalg.norm(KERNEL_POINTS_15_CENTER[:, None] - KERNEL_POINTS_15_CENTER[None], axis=-1)
    np.fill_diagonal(distances, np.inf)
    assert distances.min() > 0.5, "the repulsion must keep every pair of kernel points apart"


def test_grid_subsample_returns_one_barycentre_per_cell():
    rng = np.random.default_rng(1)
    points = rng.uniform(-1.0, 1.0, size=(500, 3))
    cell = 0.25
    result = grid_subsample(points, cell)
    cells = np.floor(points / cell).astype(int)
    expected = {tuple(c): points[(cells == c).all(axis=1)].mean(axis=0) for c in np.unique(cells, axis=0)}
    assert len(result) == len(expected)
    for barycentre in result:
        key = tuple(np.floor(barycentre / cell).astype(int))
        np.testing.assert_allclose(barycentre, expected[key], atol=1e-12)


@pytest.mark.parametrize("span", [50, 2**40, 2**62])
def test_cell_ranks_match_the_lexicographic_row_sort(span):
    rng = np.random.default_rng(8)
    cells = rng.integers(-span, span, size=(2000, 3))
    cells[1000:] = cells[:1000]
    expected = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse, counts = cell_ranks(cells)
    np.testing.assert_array_equal(inverse, expected[1].reshape(-1))
    np.testing.assert_array_equal(counts, expected[2])


def test_grid_subsample_is_anchored_at_the_origin():
    rng = np.random.default_rng(2)
    points = rng.uniform(0.0, 2.0, size=(300, 3))
    shift = np.array([3 * 0.25, -5 * 0.25, 7 * 0.25])
    np.testing.assert_allclose(grid_subsample(points + shift, 0.25), grid_subsample(points, 0.25) + shift, atol=1e-9)


@pytest.mark.parametrize(
    "points, cell, message",
    [
        (np.zeros((5, 2)), 0.1, "shape"),
        (np.array([[0.0, np.nan, 0.0]]), 0.1, "NaN"),
        (np.zeros((5, 3)), 0.0, "positive"),
        (np.array([["a", "b", "c"]]), 0.1, "numeric"),
    ],
)
def test_grid_subsample_rejects_bad_input(points, cell, message):
    with pytest.raises(KPConvError, match=message):
        grid_subsample(points, cell)


def test_radius_neighbors_are_the_nearest_within_radius_padded_with_shadows():
    rng = np.random.default_rng(3)
    supports = rng.uniform(0.0, 1.0, size=(200, 3))
    queries = rng.uniform(0.0, 1.0, size=(40, 3))
    radius, limit = 0.2, 6
    result = radius_neighbors(queries, supports, radius, limit)
    assert result.shape == (40, limit)
    for query, row in zip(queries, result):
        distances = np.linalg.norm(supports - query, axis=1)
        inside = np.argsort(distances)[: limit]
        inside = inside[distances[inside] <= radius]
        np.testing.assert_array_equal(row[: len(inside)], inside)
        np.testing.assert_array_equal(row[len(inside) :], len(supports))


def test_one_support_tree_answers_several_query_sets():
    rng = np.random.default_rng(9)
    supports = rng.uniform(0.0, 1.0, size=(300, 3))
    tree = SupportTree(supports)
    for queries in (supports, rng.uniform(0.0, 1.0, size=(50, 3))):
        np.testing.assert_array_equal(tree.radius_neighbors(queries, 0.15, 7), radius_neighbors(queries, supports, 0.15, 7))


def test_calibrated_limits_are_the_80th_percentile_of_neighbourhood_sizes():
    rng = np.random.default_rng(4)
    cloud = rng.uniform(0.0, 1.0, size=(800, 3))
    limits = calibrate_neighbor_limits([cloud], first_subsampling_dl=0.05, num_layers=2)
    layer0 = grid_subsample(cloud, 0.05)
    sizes = (np.linalg.norm(layer0[:, None] - layer0[None], axis=-1) <= 0.125).sum(axis=1)
    assert limits[0] == int(np.ceil(np.percentile(sizes, 80)))
    assert len(limits) == 2


def test_stored_indoor_limits_match_calibration_on_3dmatch(shared_data):
    folder = shared_data / "3dmatch"
    clouds = [np.load(folder / "redkitchen_0_5" / f"cloud_bin_{i}.npy") for i in (0, 5)]
    clouds += [np.load(folder / "geotransformer_demo" / f"{name}.npy") for name in ("src", "ref")]
    assert calibrate_neighbor_limits(clouds, 0.025) == INDOOR_NEIGHBOR_LIMITS


def test_stored_outdoor_limits_match_calibration_on_kitti(shared_data):
    folder = shared_data / "kitti" / "seq00_000000_000001"
    scans = [np.fromfile(folder / f"00000{i}.bin", dtype=np.float32).reshape(-1, 4)[:, :3] for i in (0, 1)]
    assert calibrate_neighbor_limits(scans, 0.3) == OUTDOOR_NEIGHBOR_LIMITS


def test_pyramid_of_a_batch_keeps_clouds_apart():
    rng = np.random.default_rng(5)
    clouds = [rng.uniform(0.0, 1.0, size=(600, 3)), rng.uniform(0.0, 1.0, size=(400, 3))]
    pyramid = build_pyramid(clouds, 0.05, [10, 10, 10, 10])
    assert pyramid.num_layers == 4
    for layer in range(4):
        lengths = pyramid.lengths[layer]
        assert lengths.sum() == len(pyramid.points[layer])
        owner = np.repeat([0, 1], lengths)
        shadow = len(pyramid.points[layer])
        rows = pyramid.neighbors[layer]
        real = rows < shadow
        assert (rows <= shadow).all()
        np.testing.assert_array_equal(owner[rows[real]], np.broadcast_to(owner[:, None], rows.shape)[real])
        assert (rows[:, 0] == np.arange(shadow)).all(), "each point is its own nearest neighbour"
    for layer in range(3):
        pools = pyramid.pools[layer]
        assert len(pools) == len(pyramid.points[layer + 1])
        assert (pools <= len(pyramid.points[layer])).all()


def test_pyramid_rejects_an_empty_cloud():
    with pytest.raises(KPConvError, match="empty"):
        build_pyramid([np.zeros((0, 3))], 0.05, [10, 10, 10, 10])


def test_kpconv_matches_its_definition():
    rng = np.random.default_rng(6)
    supports = torch.tensor(rng.uniform(0.0, 0.3, size=(30, 3)), dtype=torch.float32)
    queries = supports[:5]
    radius = 0.125
    neighbors = torch.from_numpy(radius_neighbors(queries.numpy(), supports.numpy(), radius, 8))
    features = torch.randn(30, 4)
    conv = KPConv(4, 3, radius=radius, kp_extent=0.1)
    out = conv(Neighborhood(queries, supports, neighbors), features)
    kernel = torch.from_numpy(kernel_points(radius))
    for q in range(5):
        real = [int(j) for j in neighbors[q] if j < 30]
        expected = torch.zeros(3)
        for j in real:
            for i in range(15):
                influence = max(0.0, 1.0 - float(torch.linalg.norm(supports[j] - queries[q] - kernel[i])) / 0.1)
                expected += influence * (conv.weight[i].T @ features[j])
        torch.testing.assert_close(out[q], expected / len(real), atol=1e-5, rtol=1e-4)


def test_strided_bottleneck_block_outputs_on_the_coarser_layer():
    rng = np.random.default_rng(7)
    pyramid = build_pyramid([rng.uniform(0.0, 1.0, size=(500, 3))], 0.05, [12, 12, 12, 12])
    fine, coarse = (torch.tensor(p, dtype=torch.float32) for p in pyramid.points[:2])
    block = ResnetBottleneckBlock(8, 16, radius=0.125, kp_extent=0.1, bn_momentum=0.02, strided=True).eval()
    out = block(Neighborhood(coarse, fine, torch.from_numpy(pyramid.pools[0])), torch.randn(len(fine), 8))
    assert out.shape == (len(coarse), 16)
    assert torch.isfinite(out).all()


def small_hood(rng, num_supports=60, num_queries=20, radius=0.125, limit=10):
    supports = torch.tensor(rng.uniform(0.0, 0.3, size=(num_supports, 3)))
    queries = torch.tensor(rng.uniform(0.0, 0.3, size=(num_queries, 3)))
    neighbors = torch.from_numpy(radius_neighbors(queries.numpy(), supports.numpy(), radius, limit))
    return Neighborhood(queries, supports, neighbors)


def test_influence_matches_its_definition_in_chunks(monkeypatch):
    monkeypatch.setattr(blocks, "CHUNK_BYTES", 1)
    hood = small_hood(np.random.default_rng(10))
    kernel = torch.from_numpy(kernel_points(0.125)).double()
    influence = hood.influence(kernel, 0.125, 0.1)
    padded = torch.cat([hood.supports, torch.full((1, 3), blocks.SHADOW_COORDINATE, dtype=torch.float64)])
    offsets = padded[hood.neighbors] - hood.queries[:, None, :]
    expected = (1.0 - torch.linalg.norm(offsets[:, None, :, :] - kernel[None, :, None, :], dim=-1) / 0.1).clamp(min=0.0)
    assert influence.shape == (20, 15, 10)
    torch.testing.assert_close(influence, expected, atol=1e-12, rtol=0.0)
    shadows = hood.neighbors == 60
    assert shadows.any() and (influence.transpose(1, 2)[shadows] == 0).all()


def test_kpconv_does_not_depend_on_the_chunk_size(monkeypatch):
    rng = np.random.default_rng(11)
    conv = KPConv(4, 3, radius=0.125, kp_extent=0.1).double()
    features = torch.tensor(rng.normal(size=(60, 4)))
    whole = conv(small_hood(np.random.default_rng(12)), features)
    monkeypatch.setattr(blocks, "CHUNK_BYTES", 1)
    torch.testing.assert_close(conv(small_hood(np.random.default_rng(12)), features), whole, atol=1e-12, rtol=0.0)


def test_chunked_kpconv_gradients_are_correct(monkeypatch):
    monkeypatch.setattr(blocks, "CHUNK_BYTES", 1)
    hood = small_hood(np.random.default_rng(13), num_supports=30, num_queries=6, limit=6)
    conv = KPConv(3, 2, radius=0.125, kp_extent=0.1).double()
    features = torch.randn(30, 3, dtype=torch.float64, requires_grad=True)
    weight = conv.weight.detach().clone().requires_grad_(True)

    def run(features, weight):
        return torch.func.functional_call(conv, {"weight": weight}, (hood, features))

    assert torch.autograd.gradcheck(run, (features, weight))


def test_max_pool_is_the_max_over_neighbours_with_zero_shadows(monkeypatch):
    monkeypatch.setattr(blocks, "CHUNK_BYTES", 1)
    features = torch.randn(40, 5) - 1.0
    neighbors = torch.tensor([[0, 1, 2], [3, 40, 40], [40, 40, 40], [39, 38, 37]])
    expected = torch.stack(
        [features[[0, 1, 2]].amax(0), features[3].clamp(min=0.0), torch.zeros(5), features[[37, 38, 39]].amax(0)]
    )
    torch.testing.assert_close(max_pool(features, neighbors), expected, atol=0.0, rtol=0.0)
    assert max_pool(features, neighbors[:0]).shape == (0, 5)
