"""Large CPU output tensors on transparent huge pages (Linux).

A batch of rendered images is large: rgb, alpha and face ids of 16 views at 512² are 84 MB.
glibc gives blocks this large back to the system when they are freed, so every call gets
fresh anonymous memory, and each of its 4 KiB pages costs a page fault at first write. On
a virtual machine a fault takes about 1–2 µs: 20–35 ms per such call, more than a quarter
of the render's own time at 10k faces. Memory advised for transparent huge pages (``MADV_HUGEPAGE``) faults once per
2 MiB instead.

:func:`empty` allocates such a tensor when it is at least :data:`HUGE_PAGE_MIN_BYTES`, the
system is Linux and the kernel accepts the advice; otherwise it returns ``torch.empty``.
Where transparent huge pages are off (``/sys/kernel/mm/transparent_hugepage/enabled`` is
``never``) the advice is accepted but has no effect: the tensor is then ordinary memory.
The tensor owns its mapping (through a NumPy array whose base is the :class:`mmap.mmap`):
the memory is unmapped when the tensor and every view of it are freed. Its contents start
as zeros, but callers must not rely on that (the fallback is uninitialised). Tensors made
here cannot be resized in place (``resize_``), like any tensor made from a NumPy array.
"""

from __future__ import annotations

import mmap
import sys

import numpy as np
import torch

HUGE_PAGE_BYTES = 2 * 2**20
"""Size of a transparent huge page on x86-64 and arm64 with 4 KiB base pages."""

HUGE_PAGE_MIN_BYTES = 8 * 2**20
"""Tensors smaller than this come from ``torch.empty``: a few MiB save few faults, and the
mapping's alignment slack and a partly used huge page cost memory."""

_TORCH_TO_NUMPY = {
    torch.float32: np.float32,
    torch.float64: np.float64,
    torch.int32: np.int32,
    torch.int64: np.int64,
}


def _huge_page_array(nbytes: int) -> np.ndarray | None:
    """A uint8 array of nbytes on memory advised for huge pages, aligned to
    :data:`HUGE_PAGE_BYTES`, or None when the system refuses the mapping or the advice."""
    try:
        region = mmap.mmap(
            -1,
            nbytes + HUGE_PAGE_BYTES,
            flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS,
            prot=mmap.PROT_READ | mmap.PROT_WRITE,
        )
    except (OSError, ValueError):
        return None
    whole = np.frombuffer(region, dtype=np.uint8)
    # the mapping is page aligned; its first 2 MiB boundary starts the tensor
    offset = -whole.ctypes.data % HUGE_PAGE_BYTES
    try:
        region.madvise(mmap.MADV_HUGEPAGE, offset, nbytes)
    except (OSError, ValueError):
        return None
    return whole[offset : offset + nbytes]


def empty(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised contiguous CPU tensor of shape and dtype, on transparent huge pages
    when it is large and the system allows it (see the module docstring)."""
    n = 1
    for s in shape:
        n *= int(s)
    np_dtype = _TORCH_TO_NUMPY.get(dtype)
    nbytes = 0 if np_dtype is None else n * np.dtype(np_dtype).itemsize
    use_huge = (
        nbytes >= HUGE_PAGE_MIN_BYTES
        and sys.platform.startswith("linux")
        and hasattr(mmap, "MADV_HUGEPAGE")
    )
    raw = _huge_page_array(nbytes) if use_huge else None
    if raw is None:
        return torch.empty(shape, dtype=dtype)
    return torch.from_numpy(raw.view(np_dtype).reshape(shape))
