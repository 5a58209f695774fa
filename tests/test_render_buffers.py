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
