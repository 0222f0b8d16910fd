"""The native backward kernels against the torch ops they replace; building and falling back."""

from __future__ import annotations

import shutil
import sys

import pytest
import torch

from train import kernels

native = pytest.mark.skipif(not kernels.available(), reason="native kernels not built here")


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(0)


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or shutil.which("cc") is None, reason="needs Linux and a C compiler"
)
def test_kernels_build_where_a_compiler_exists():
    assert kernels.available()


@native
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("threads", [1, 3])
@pytest.mark.parametrize("in_place", [False, True])
def test_relu_backward_colsum_matches_torch(gen, monkeypatch, dtype, threads, in_place):
    monkeypatch.setattr(kernels, "_threads", lambda: threads)
    n, h = 7001, 37  # rows split unevenly over threads; a width that is no vector multiple
    grad = torch.randn(n, h, generator=gen).to(dtype)
    y = torch.relu(torch.randn(n, h, generator=gen)).to(dtype)
    want = torch.ops.aten.threshold_backward(grad, y, 0)
    if in_place:
        buffer = grad.clone()
        got, colsum = kernels.relu_backward_colsum(buffer, y, out=buffer)
        assert got.data_ptr() == buffer.data_ptr()
    else:
        got, colsum = kernels.relu_backward_colsum(grad, y)
    assert torch.equal(got, want)  # a mask copies values exactly
    torch.testing.assert_close(colsum, want.float().sum(0), rtol=1e-5, atol=1e-3)
    assert colsum.dtype == torch.float32


@native
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("threads", [1, 3])
def test_outer_relu_backward_matches_torch(gen, monkeypatch, dtype, threads):
    monkeypatch.setattr(kernels, "_threads", lambda: threads)
    n, h = 7001, 37
    grad = torch.randn(n, generator=gen).to(dtype)
    w = torch.randn(h, generator=gen).to(dtype)
    y = torch.relu(torch.randn(n, h, generator=gen)).to(dtype)
    want = torch.ops.aten.threshold_backward(grad[:, None].mm(w[None]), y, 0)
    got, colsum, weight_grad = kernels.outer_relu_backward(grad, w, y)
    assert torch.equal(got, want)  # both round the fp32 product once, to nearest even
    torch.testing.assert_close(colsum, want.float().sum(0), rtol=1e-5, atol=1e-3)
    torch.testing.assert_close(weight_grad, y.float().t() @ grad.float(), rtol=1e-4, atol=1e-3)


@native
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("threads", [1, 3])
def test_relu_backward_xtg_matches_torch(gen, monkeypatch, dtype, threads):
    monkeypatch.setattr(kernels, "_threads", lambda: threads)
    n, h, k = 7001, 37, 9
    grad = torch.randn(n, h, generator=gen).to(dtype)
    y = torch.relu(torch.randn(n, h, generator=gen)).to(dtype)
    x = torch.randn(n, k, generator=gen).to(dtype)
    masked = torch.ops.aten.threshold_backward(grad, y, 0).float()
    colsum, xtg = kernels.relu_backward_xtg(grad, y, x)
    assert xtg.shape == (k, h) and xtg.dtype == colsum.dtype == torch.float32
    torch.testing.assert_close(colsum, masked.sum(0), rtol=1e-5, atol=1e-3)
    torch.testing.assert_close(xtg, x.float().t() @ masked, rtol=1e-4, atol=1e-3)


@native
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("threads", [1, 3])
def test_stacked_kernels_keep_each_networks_sums_apart(gen, monkeypatch, dtype, threads):
    """G networks' rows in one call: sums per network, though row blocks and thread ranges end
    mid-network (1003 rows is no multiple of the kernels' 8-row blocks) and the width spans two
    column blocks of the kernels (300 > 256)."""
    monkeypatch.setattr(kernels, "_threads", lambda: threads)
    groups, n, h, k = 3, 1003, 300, 5
    grad = torch.randn(groups, n, h, generator=gen).to(dtype)
    y = torch.relu(torch.randn(groups, n, h, generator=gen)).to(dtype)
    x = torch.randn(groups, n, k, generator=gen).to(dtype)
    masked = torch.ops.aten.threshold_backward(grad, y, 0)

    got, colsum = kernels.relu_backward_colsum(grad, y)
    assert torch.equal(got, masked) and colsum.shape == (groups, h)
    torch.testing.assert_close(colsum, masked.float().sum(1), rtol=1e-5, atol=1e-3)

    sums, xtg = kernels.relu_backward_xtg(grad, y, x)
    torch.testing.assert_close(sums, masked.float().sum(1), rtol=1e-5, atol=1e-3)
    torch.testing.assert_close(xtg, x.float().transpose(1, 2) @ masked.float(), rtol=1e-4, atol=1e-3)

    g1, w = grad[..., 0].contiguous(), torch.randn(groups, h, generator=gen).to(dtype)
    want = torch.ops.aten.threshold_backward(g1[..., None] * w[:, None].float(), y.float(), 0).to(dtype)
    got, colsum, weight_grad = kernels.outer_relu_backward(g1, w, y)
    assert torch.equal(got, want)
    torch.testing.assert_close(colsum, want.float().sum(1), rtol=1e-5, atol=1e-3)
    torch.testing.assert_close(weight_grad, (y.float() * g1.float()[..., None]).sum(1), rtol=1e-4, atol=1e-3)


@native
def test_kernels_reject_tensors_they_cannot_take(gen):
    y = torch.relu(torch.randn(10, 4, generator=gen))
    assert kernels.supports(y, y)
    assert not kernels.supports(y, y.double())
    assert not kernels.supports(y.t(), y.t())
    assert not kernels.supports(y.half(), y.half())


def test_disabled_or_unbuildable_kernels_fall_back(monkeypatch, tmp_path):
    monkeypatch.setenv("RELABEL_CACHE", str(tmp_path))
    kernels.library.cache_clear()
    try:
        monkeypatch.setenv("RELABEL_NATIVE_KERNELS", "0")
        assert kernels.library() is None
        kernels.library.cache_clear()
        monkeypatch.delenv("RELABEL_NATIVE_KERNELS")
        monkeypatch.setenv("CC", shutil.which("false") or "false")
        if sys.platform.startswith("linux") and shutil.which("false"):
            with pytest.warns(RuntimeWarning, match="native training kernels unavailable"):
                assert kernels.library() is None
            assert not list((tmp_path / "kernels").glob("*.so"))  # nothing half-built left behind
    finally:
        monkeypatch.undo()
        kernels.library.cache_clear()


@native
def test_built_library_is_cached_by_source_and_cpu(monkeypatch, tmp_path):
    monkeypatch.setenv("RELABEL_CACHE", str(tmp_path))
    kernels.library.cache_clear()
    try:
        assert kernels.library() is not None
        built = list((tmp_path / "kernels").glob("relu_backward-*.so"))
        assert len(built) == 1
        stamp = built[0].stat().st_mtime_ns
        kernels.library.cache_clear()
        assert kernels.library() is not None
        assert built[0].stat().st_mtime_ns == stamp  # loaded, not rebuilt
    finally:
        monkeypatch.undo()
        kernels.library.cache_clear()


@native
def test_disabled_switches_the_kernels_off_for_a_block():
    with kernels.disabled():
        assert not kernels.available()
        assert not kernels.supports(torch.ones(2, 2))
    assert kernels.available()
