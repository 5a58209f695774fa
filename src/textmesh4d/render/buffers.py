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

Fresh memory still costs the kernel's zeroing of every page at first write (about 0.8 ms
per 512² view of rgb, alpha and face ids). A loop that renders batches of one size can
keep a :class:`RenderBuffers` and pass it to every ``render`` call: the images' memory then
goes back to it when their tensors are freed and the next call writes into it.
"""

from __future__ import annotations

import mmap
import sys
import threading
import weakref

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


def _byte_size(shape: tuple[int, ...], dtype: torch.dtype) -> tuple[type | None, int]:
    """(NumPy dtype or None, bytes) of a tensor of shape and dtype; 0 bytes for a dtype
    without a NumPy twin (such tensors come from ``torch.empty``)."""
    n = 1
    for s in shape:
        n *= int(s)
    np_dtype = _TORCH_TO_NUMPY.get(dtype)
    return np_dtype, 0 if np_dtype is None else n * np.dtype(np_dtype).itemsize


def _huge_page_block(nbytes: int) -> np.ndarray | None:
    """:func:`_huge_page_array` of nbytes where it applies: at least
    :data:`HUGE_PAGE_MIN_BYTES` on Linux with ``MADV_HUGEPAGE``; else None."""
    use_huge = (
        nbytes >= HUGE_PAGE_MIN_BYTES
        and sys.platform.startswith("linux")
        and hasattr(mmap, "MADV_HUGEPAGE")
    )
    return _huge_page_array(nbytes) if use_huge else None


def empty(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised contiguous CPU tensor of shape and dtype, on transparent huge pages
    when it is large and the system allows it (see the module docstring)."""
    np_dtype, nbytes = _byte_size(shape, dtype)
    raw = _huge_page_block(nbytes)
    if raw is None:
        return torch.empty(shape, dtype=dtype)
    return torch.from_numpy(raw.view(np_dtype).reshape(shape))


class RenderBuffers:
    """Memory for large output images, reused from one render call to the next.

    ``render(..., buffers=pool)`` takes its rgb, alpha and face-id images from the pool.
    When every tensor on an image's memory is gone (the caller's, its views and what
    autograd saved for backward), the memory returns to the pool, and a later image of the
    same byte size is written into it instead of into fresh pages. Nothing still referenced
    is ever handed out again. A training loop holds the previous step's images while it
    renders the next, so the pool then cycles through two sets.

    Example::

        pool = RenderBuffers()
        for step in range(steps):
            out = render(vertices, faces, cams, vertex_colors=colors, buffers=pool)
            loss(out.rgb).backward()

    Only the compiled CPU render uses it (the PyTorch and nvdiffrast paths allocate through
    PyTorch), and only for tensors of at least :data:`HUGE_PAGE_MIN_BYTES`. The contents of a
    reused image are the previous image's: the render overwrites every pixel. Thread-safe.
    """

    def __init__(self, max_free_bytes: int = 2**30) -> None:
        """max_free_bytes: at most this much unused memory is kept; memory returned beyond it
        is given back to the system."""
        if max_free_bytes < 0:
            raise ValueError(f"max_free_bytes must be >= 0, got {max_free_bytes}")
        self.max_free_bytes = int(max_free_bytes)
        self._free: dict[int, list[np.ndarray]] = {}
        self._free_bytes = 0
        self._lock = threading.Lock()
        self.allocated = 0
        """Blocks taken from the system so far."""
        self.reused = 0
        """Tensors served from returned memory so far."""

    @property
    def free_bytes(self) -> int:
        """Bytes of returned memory the pool holds now."""
        return self._free_bytes

    def empty(self, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
        """An uninitialised contiguous CPU tensor of shape and dtype, from returned memory of
        its byte size when there is some (see the class docstring), else as :func:`empty`."""
        np_dtype, nbytes = _byte_size(shape, dtype)
        if nbytes < HUGE_PAGE_MIN_BYTES:
            return empty(shape, dtype)
        with self._lock:
            blocks = self._free.get(nbytes)
            raw = blocks.pop() if blocks else None
            if raw is not None:
                self._free_bytes -= nbytes
                self.reused += 1
        if raw is None:
            # on huge pages where the system allows it (as :func:`empty`), else ordinary
            raw = _huge_page_block(nbytes)
            if raw is None:
                raw = np.empty(nbytes, np.uint8)
            with self._lock:
                self.allocated += 1
        array = raw.view(np_dtype).reshape(shape)
        # torch holds this array until the tensor's storage is freed: its end frees the block
        weakref.finalize(array, _return_block, weakref.ref(self), raw).atexit = False
        return torch.from_numpy(array)

    def clear(self) -> None:
        """Give all returned memory back to the system (images still in use are not affected)."""
        with self._lock:
            self._free.clear()
            self._free_bytes = 0

    def _take_back(self, raw: np.ndarray) -> None:
        with self._lock:
            if self._free_bytes + raw.nbytes > self.max_free_bytes:
                return  # dropped: unmapped once nothing refers to it
            self._free.setdefault(raw.nbytes, []).append(raw)
            self._free_bytes += raw.nbytes


def _return_block(pool_ref: weakref.ref, raw: np.ndarray) -> None:
    pool = pool_ref()
    if pool is not None:
        pool._take_back(raw)
