"""Large output tensors on transparent huge pages (render/buffers.py)."""

from __future__ import annotations

import gc
import sys

import pytest
import torch

from textmesh4d.render import buffers

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux mmap advice")


def _mapped_bytes() -> int:
    """Total size of this process's memory mappings (/proc/self/maps)."""
    total = 0
    with open("/proc/self/maps") as maps:
        for line in maps:
            lo, hi = line.split()[0].split("-")
            total += int(hi, 16) - int(lo, 16)
    return total


@linux_only
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.int32])
def test_large_tensor_is_aligned_writable_and_of_the_asked_shape(dtype):
    shape = (3, 1024, 1024)  # 12 or 24 MiB: above the threshold
    t = buffers.empty(shape, dtype)
    assert t.shape == shape and t.dtype == dtype and t.is_contiguous()
    assert t.data_ptr() % buffers.HUGE_PAGE_BYTES == 0  # on the mapping, not torch's heap
    t.fill_(7)
    t[1, 2, 3] = 5
    assert int(t.sum()) == 7 * t.numel() - 2
    # it behaves as any tensor in autograd and NumPy round trips
    x = t.to(torch.float64, copy=True).requires_grad_(True)
    (x * 2).sum().backward()
    assert torch.equal(x.grad, torch.full(shape, 2.0, dtype=torch.float64))
    assert t.numpy()[1, 2, 3] == 5


@linux_only
def test_mapping_is_released_when_the_last_view_is_freed():
    gc.collect()
    before = _mapped_bytes()
    t = buffers.empty((64 * 2**20 // 4,), torch.float32)  # 64 MiB
    view = t[10:20]
    assert _mapped_bytes() - before >= 64 * 2**20
    del t
    gc.collect()
    assert _mapped_bytes() - before >= 64 * 2**20  # the view keeps the memory
    view += 1
    del view
    gc.collect()
    assert _mapped_bytes() - before < 8 * 2**20


def test_small_or_unsupported_tensors_come_from_torch():
    small = buffers.empty((4, 5), torch.float32)
    assert small.shape == (4, 5) and small.dtype == torch.float32
    assert small.numel() * 4 < buffers.HUGE_PAGE_MIN_BYTES
    odd = buffers.empty((3 * 2**20,), torch.bfloat16)  # no NumPy dtype: torch.empty
    assert odd.dtype == torch.bfloat16 and odd.shape == (3 * 2**20,)


BIG = (3 * 2**20,)  # 12 MiB of float32: above the threshold


def test_pool_never_hands_out_memory_that_a_tensor_or_view_still_uses():
    pool = buffers.RenderBuffers()
    t = pool.empty(BIG, torch.float32)
    first = t.data_ptr()
    view = t[5:]
    del t
    gc.collect()
    u = pool.empty(BIG, torch.float32)  # the view holds the first block
    assert u.data_ptr() != first and pool.allocated == 2 and pool.reused == 0
    del view
    gc.collect()
    assert pool.free_bytes == BIG[0] * 4
    # the same byte size in another dtype and shape takes the returned block
    w = pool.empty((2**20, 3), torch.int32)
    assert w.data_ptr() == first and pool.reused == 1 and pool.free_bytes == 0
    assert w.shape == (2**20, 3) and w.dtype == torch.int32 and w.is_contiguous()
    del u, w
    gc.collect()
    assert pool.free_bytes == 2 * BIG[0] * 4
    pool.clear()
    assert pool.free_bytes == 0
    pool.empty(BIG, torch.float32)
    assert pool.allocated == 3 and pool.reused == 1


def test_pool_keeps_at_most_max_free_bytes_and_small_tensors_bypass_it():
    pool = buffers.RenderBuffers(max_free_bytes=BIG[0] * 4)
    a, b = pool.empty(BIG, torch.float32), pool.empty(BIG, torch.float32)
    del a, b
    gc.collect()
    assert pool.free_bytes == BIG[0] * 4  # the second block was given back to the system
    small = pool.empty((4, 5), torch.float32)
    assert small.shape == (4, 5) and pool.allocated == 2
    with pytest.raises(ValueError, match="max_free_bytes"):
        buffers.RenderBuffers(max_free_bytes=-1)


def test_render_with_a_pool_gives_the_same_images_and_gradients():
    from textmesh4d.errors import RenderError
    from textmesh4d.geometry.primitives import uv_sphere
    from textmesh4d.render import Cameras, RenderBuffers, render

    verts, faces = uv_sphere(12, 24, radius=0.8)
    colors = torch.rand(verts.shape[0], 3, generator=torch.Generator().manual_seed(0))
    res = 1536  # face ids of 2 views: 18 MiB, pooled as rgb and alpha are
    cams = Cameras.orbit(
        torch.tensor([0.0, 20.0]), torch.tensor([0.0, 90.0]), 2.5, 40.0, (res, res)
    )
    grad = torch.rand(2, res, res, 3, generator=torch.Generator().manual_seed(1))

    def run(pool):
        v = verts.clone().requires_grad_(True)
        out = render(v, faces, cams, vertex_colors=colors, shading="lambert", buffers=pool)
        return v, out

    v_ref, ref = run(None)
    ref.rgb.backward(grad)
    pool = RenderBuffers()
    v1, out1 = run(pool)
    assert pool.allocated == 3 and pool.reused == 0
    # the first graph keeps its face ids while a second render runs; the returned memory
    # holds NaNs, which the second render must overwrite everywhere
    loss1 = (out1.rgb * grad).sum()
    out1.rgb.detach().fill_(float("nan"))
    out1.alpha.detach().fill_(float("nan"))
    del out1
    gc.collect()
    v2, out2 = run(pool)
    assert pool.reused == 2 and pool.allocated == 4  # rgb and alpha again, new face ids
    assert torch.equal(out2.rgb, ref.rgb) and torch.equal(out2.alpha, ref.alpha)
    loss1.backward()
    assert torch.equal(v1.grad, v_ref.grad)
    with pytest.raises(RenderError, match="buffers must be a RenderBuffers"):
        render(verts, faces, cams, buffers=object())
