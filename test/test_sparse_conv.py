"""Sparse convolution vs dense torch conv3d / conv_transpose3d, plus sites, cache, quantize and errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dbenet_core.sparse import (
    SparseBatchNorm,
    SparseConv3d,
    SparseReLU,
    SparseTensor,
    SparseTensorError,
    cat,
    quantize,
)
from dbenet_core.sparse import conv as conv_module
from dbenet_core.sparse import kernel_map as kernel_map_module

# The CUDA parity cases: the sparse convolution on CUDA against the dense reference computed on the CPU.
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="no CUDA device here: the CUDA sparse convolution is checked against the "
    "CPU dense reference where torch.cuda.is_available()"))]
GRID = 8  # dense reference grid edge, in cells of the input tensor stride
BATCH = 2
TOLERANCE = {"rtol": 1e-4, "atol": 1e-5}


def random_sites(spacing: int, device: str, occupancy: float = 0.3) -> torch.Tensor:
    """Random unique coordinates [N, 4] of BATCH clouds on a GRID^3 lattice with the given spacing."""
    generator = torch.Generator().manual_seed(1234 + spacing)
    cells = torch.cartesian_prod(*(torch.arange(n) for n in (BATCH, GRID, GRID, GRID)))
    keep = torch.rand(len(cells), generator=generator) < occupancy
    coords = cells[keep]
    coords[:, 1:] *= spacing
    return coords.to(device)


def dense_weight(weight: torch.Tensor, kernel_size: int) -> torch.Tensor:
    """ME weight [k^3, in, out] (x fastest) -> conv3d layout [out, in, kx, ky, kz]."""
    cin, cout = weight.shape[1:]
    return weight.reshape(kernel_size, kernel_size, kernel_size, cin, cout).permute(4, 3, 2, 1, 0)


def scatter_dense(coords: torch.Tensor, feats: torch.Tensor, spacing: int, edge: int) -> torch.Tensor:
    """Dense grid [BATCH, C, edge, edge, edge] with ``feats`` at ``coords / spacing`` (differentiable)."""
    grid = feats.new_zeros(BATCH, edge, edge, edge, feats.shape[1])
    cells = coords[:, 1:] // spacing
    grid = grid.index_put((coords[:, 0], cells[:, 0], cells[:, 1], cells[:, 2]), feats)
    return grid.permute(0, 4, 1, 2, 3)


def gather_dense(grid: torch.Tensor, coords: torch.Tensor, spacing: int) -> torch.Tensor:
    """Rows [N, C] of a dense grid [B, C, X, Y, Z] at ``coords / spacing``."""
    cells = coords[:, 1:] // spacing
    return grid.permute(0, 2, 3, 4, 1)[coords[:, 0], cells[:, 0], cells[:, 1], cells[:, 2]]


@pytest.fixture(params=["per_offset", "implicit"])
def gemm_path(request, monkeypatch):
    """Force one evaluation of the convolution sum (implicit GEMM in blocks of 37 output rows)."""
    if request.param == "per_offset":
        monkeypatch.setattr(conv_module, "IMPLICIT_GEMM_CHANNELS", 0)
    else:
        monkeypatch.setattr(conv_module, "IMPLICIT_GEMM_CHANNELS", 1 << 40)
        monkeypatch.setattr(conv_module, "IMPLICIT_GEMM_ROWS", 37)
    return request.param


def assert_matches_dense(sparse_out, dense_fn, x_feats, conv, out_spacing):
    """Forward values at the output sites and gradients of feats and weight (on any device) equal
    the dense reference, which ``dense_fn`` computes on the CPU."""
    probe = torch.randn(sparse_out.feats.shape)
    (sparse_out.feats * probe.to(sparse_out.feats.device)).sum().backward()
    feats_ref = x_feats.detach().cpu().clone().requires_grad_(True)
    weight_ref = conv.weight.detach().cpu().clone().requires_grad_(True)
    dense_out = gather_dense(dense_fn(feats_ref, weight_ref), sparse_out.coords.cpu(), out_spacing)
    (dense_out * probe).sum().backward()
    torch.testing.assert_close(sparse_out.feats.detach().cpu(), dense_out.detach(), **TOLERANCE)
    torch.testing.assert_close(x_feats.grad.cpu(), feats_ref.grad, **TOLERANCE)
    torch.testing.assert_close(conv.weight.grad.cpu(), weight_ref.grad, **TOLERANCE)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize(
    ("kernel_size", "stride", "tensor_stride"),
    [(1, 1, 1), (3, 1, 1), (5, 1, 1), (7, 1, 1), (3, 1, 2), (3, 2, 1), (5, 2, 1), (2, 2, 1), (3, 2, 2), (1, 2, 1)],
)
def test_convolution_matches_dense_conv3d(device, kernel_size, stride, tensor_stride, gemm_path):
    coords = random_sites(tensor_stride, device)
    feats = torch.randn(len(coords), 3, device=device, requires_grad=True)
    conv = SparseConv3d(3, 4, kernel_size, stride=stride).to(device)
    out = conv(SparseTensor(coords, feats, stride=tensor_stride))
    assert out.stride == tensor_stride * stride
    if stride == 1:
        assert torch.equal(out.coords, coords)
    else:
        sites = torch.cat([coords[:, :1], coords[:, 1:].div(out.stride, rounding_mode="floor") * out.stride], 1)
        assert torch.equal(out.coords, torch.unique(sites, dim=0))
    padding = (kernel_size - 1) // 2 if kernel_size % 2 else 0

    def dense(f, w):
        grid = scatter_dense(coords.cpu(), f, tensor_stride, GRID)
        return F.conv3d(grid, dense_weight(w, kernel_size), stride=stride, padding=padding)

    assert_matches_dense(out, dense, feats, conv, tensor_stride * stride)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize(
    ("kernel_size", "stride", "tensor_stride"),
    [(1, 1, 1), (1, 2, 1), (3, 2, 1), (5, 2, 1), (3, 2, 2), (3, 1, 1), (7, 1, 1)],
)
def test_transposed_convolution_matches_dense_conv_transpose3d(device, kernel_size, stride, tensor_stride, gemm_path):
    fine = random_sites(tensor_stride, device)
    target = SparseTensor(fine, torch.zeros(len(fine), 1, device=device), stride=tensor_stride)
    coarse_stride = tensor_stride * stride
    coarse = torch.cat([fine[:, :1], fine[:, 1:].div(coarse_stride, rounding_mode="floor") * coarse_stride], 1)
    coarse = coarse.unique(dim=0)
    feats = torch.randn(len(coarse), 3, device=device, requires_grad=True)
    x = SparseTensor(coarse, feats, stride=coarse_stride, cache=target.cache)
    conv = SparseConv3d(3, 4, kernel_size, stride=stride, transposed=True).to(device)
    out = conv(x, target=target) if stride > 1 else conv(x)
    assert out.stride == tensor_stride
    assert torch.equal(out.coords, fine if stride > 1 else coarse)
    padding = (kernel_size - 1) // 2

    def dense(f, w):
        grid = scatter_dense(coarse.cpu(), f, coarse_stride, GRID // stride)
        weight = dense_weight(w, kernel_size).transpose(0, 1)
        return F.conv_transpose3d(grid, weight, stride=stride, padding=padding, output_padding=stride - 1)

    assert_matches_dense(out, dense, feats, conv, tensor_stride)


def unet_chain(coords: torch.Tensor, feats: torch.Tensor) -> tuple[SparseTensor, SparseTensor]:
    """conv k3 s1 -> conv k3 s2 -> transposed k3 s2 back onto the stride-1 sites, with fixed weights."""
    torch.manual_seed(7)
    layers = [SparseConv3d(2, 4, 3), SparseConv3d(4, 6, 3, stride=2), SparseConv3d(6, 4, 3, stride=2, transposed=True)]
    skip = layers[0](SparseTensor(coords, feats))
    down = layers[1](skip)
    return down, layers[2](down, target=skip)


def test_shift_by_stride_multiple_shifts_sites_and_keeps_features():
    coords = random_sites(1, "cpu")
    feats = torch.randn(len(coords), 2)
    shift = torch.tensor([0, -14, 6, -2])  # multiple of the deepest stride (2), crossing zero
    down, up = unet_chain(coords, feats)
    down_shifted, up_shifted = unet_chain(coords + shift, feats)
    assert torch.equal(down_shifted.coords, down.coords + shift)
    assert torch.equal(up_shifted.coords, up.coords + shift)
    torch.testing.assert_close(down_shifted.feats, down.feats)
    torch.testing.assert_close(up_shifted.feats, up.feats)


def test_transposed_convolution_reuses_the_encoder_kernel_map():
    coords = random_sites(1, "cpu")
    skip = SparseTensor(coords, torch.randn(len(coords), 2))
    down = SparseConv3d(2, 4, 3, stride=2)(skip)
    maps_after_encoder = len(skip.cache)
    SparseConv3d(4, 2, 3, stride=2, transposed=True)(down, target=skip)
    assert len(skip.cache) == maps_after_encoder


@pytest.mark.parametrize("onto_itself", [True, False])
def test_neighbour_table_lists_every_pair_once(onto_itself):
    coords = random_sites(1, "cpu")
    out = coords if onto_itself else torch.cat([coords[:, :1], coords[:, 1:] // 2 * 2], 1).unique(dim=0)
    built = kernel_map_module.build_kernel_map(coords, out, 3, 1)
    for kernel_map in (built, built.transposed()):
        table = kernel_map.neighbour_table
        assert table.shape == (kernel_map.num_out, 27)
        assert int((table < kernel_map.num_in).sum()) == kernel_map.num_pairs
        for k, (rows_in, rows_out) in enumerate(zip(kernel_map.in_rows, kernel_map.out_rows)):
            assert torch.equal(table[rows_out, k].long(), rows_in)
    assert built.transposed() is built.transposed() and built.transposed().transposed() is built


@pytest.mark.parametrize("onto_itself", [True, False])
def test_table_and_sorted_lookups_build_the_same_kernel_map(monkeypatch, onto_itself):
    coords = random_sites(1, "cpu")
    out = coords if onto_itself else torch.cat([coords[:, :1], coords[:, 1:] // 2 * 2], 1).unique(dim=0)
    maps = []
    for factor in (0, 1 << 40):  # 0: always binary search; huge: always the direct-address table
        monkeypatch.setattr(kernel_map_module, "DENSE_TABLE_FACTOR", factor)
        maps.append(kernel_map_module.build_kernel_map(coords, out, 3, 1))
    by_sort, by_table = maps
    assert by_sort.num_pairs == by_table.num_pairs > len(coords)
    for rows_sort, rows_table in zip(by_sort.in_rows + by_sort.out_rows, by_table.in_rows + by_table.out_rows):
        assert torch.equal(rows_sort, rows_table)


def test_kernel_size_one_loads_minkowski_2d_weight_and_bias():
    conv = SparseConv3d(5, 3, 1, bias=True)
    weight, bias = torch.randn(5, 3), torch.randn(3)
    conv.load_state_dict({"kernel": weight, "bias": bias})  # ME's names and shapes
    coords = random_sites(1, "cpu")
    feats = torch.randn(len(coords), 5)
    out = conv(SparseTensor(coords, feats))
    torch.testing.assert_close(out.feats, feats @ weight + bias, **TOLERANCE)
    with pytest.raises(RuntimeError, match="size mismatch"):
        SparseConv3d(5, 3, 3).load_state_dict({"weight": weight})


def test_quantize_merges_duplicates_and_inverse_maps_points_back():
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.5, 0.5, size=(2000, 3)).astype(np.float32)
    batch = rng.integers(0, 3, size=2000)
    coords, inverse, first = quantize(points, 0.1, batch=batch)
    expected = np.concatenate([batch[:, None], np.floor(points / np.float32(0.1))], axis=1).astype(np.int64)
    assert len(coords) == len(np.unique(expected, axis=0)) < len(points)
    assert np.array_equal(coords[inverse].numpy(), expected)
    assert np.array_equal(coords.numpy(), expected[first.numpy()])
    smallest = [np.flatnonzero(inverse.numpy() == row)[0] for row in range(len(coords))]
    assert np.array_equal(first.numpy(), smallest)


def test_batch_norm_relu_and_cat_keep_sites():
    coords = random_sites(1, "cpu")
    x = SparseTensor(coords, torch.randn(len(coords), 4) * 3 + 1)
    normed = SparseBatchNorm(4, momentum=0.05)(x)
    torch.testing.assert_close(normed.feats.mean(0), torch.zeros(4), atol=1e-5, rtol=0)
    relu = SparseReLU()(normed)
    assert bool((relu.feats >= 0).all()) and relu.coords is coords
    joined = cat(relu, x)
    assert joined.feats.shape == (len(coords), 8) and torch.equal(joined.feats[:, 4:], x.feats)
    assert list(SparseBatchNorm(4).state_dict())[:2] == ["bn.weight", "bn.bias"]


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: SparseTensor(torch.zeros(0, 4, dtype=torch.long), torch.zeros(0, 1)), "empty"),
        (lambda: SparseTensor(torch.zeros(3, 3, dtype=torch.long), torch.zeros(3, 1)), r"\[N, 4\]"),
        (lambda: SparseTensor(torch.rand(3, 4), torch.zeros(3, 1)), "integer"),
        (lambda: SparseTensor(torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0]]), torch.zeros(3, 1)), r"\[2, C\]"),
        (lambda: SparseTensor(torch.tensor([[0, 0, 0, 0], [0, 0, 0, 0]]), torch.zeros(2, 1)), "duplicate"),
        (lambda: SparseTensor(torch.tensor([[0, 1, 0, 0]]), torch.zeros(1, 1), stride=2), "multiples"),
        (lambda: SparseTensor(torch.tensor([[-1, 0, 0, 0]]), torch.zeros(1, 1)), "non-negative"),
        (lambda: quantize(np.zeros((0, 3)), 0.1), "empty"),
        (lambda: quantize(np.array([[0.0, np.nan, 0.0]]), 0.1), "NaN"),
        (lambda: quantize(np.zeros((2, 3)), 0.0), "voxel_size"),
        (lambda: quantize(np.zeros((2, 2)), 0.1), r"\[N, 3\]"),
    ],
)
def test_invalid_inputs_raise_sparse_tensor_error(make, message):
    with pytest.raises(SparseTensorError, match=message):
        make()


def test_convolution_argument_errors():
    coords = random_sites(1, "cpu")
    x = SparseTensor(coords, torch.randn(len(coords), 2))
    down = SparseConv3d(2, 4, 3, stride=2)(x)
    with pytest.raises(SparseTensorError, match="expects 3 input channels, got 2"):
        SparseConv3d(3, 4, 3)(x)
    with pytest.raises(SparseTensorError, match="needs target"):
        SparseConv3d(4, 2, 3, stride=2, transposed=True)(down)
    with pytest.raises(SparseTensorError, match="target has tensor stride 2"):
        SparseConv3d(4, 2, 3, stride=2, transposed=True)(down, target=down)
    with pytest.raises(SparseTensorError, match="cannot undo"):
        SparseConv3d(2, 2, 3, stride=2, transposed=True)(x, target=x)
    with pytest.raises(SparseTensorError, match="different tensor strides"):
        cat(x, down)
    other = SparseTensor(coords[1:], torch.randn(len(coords) - 1, 2))
    with pytest.raises(SparseTensorError, match="different sites"):
        cat(x, other)
    with pytest.raises(SparseTensorError, match="identical sites"):
        x + other
    with pytest.raises(SparseTensorError, match="replacement feats"):
        x.replace(torch.zeros(3, 2))
