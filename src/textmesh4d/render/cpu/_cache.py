"""numba's on-disk cache for the kernels of this package, invalidated by any of its files.

numba keys a cached function on the source of its own file only. The kernels here inline
and call helpers from the other modules of the package (the one-pass forward inlines the
z-buffer's band, the shading's helpers and the silhouette pairs), so an edit to a helper's
file would leave its callers' cached machine code stale. :func:`install` puts a cache
locator in front of numba's own: for a function defined in this package it keeps the cache
directory numba would pick, and stamps the cache with the SHA-256 of all the package's
``.py`` files together, so an edit to any of them recompiles every kernel. Functions of
other packages are left to numba's locators.

It must run before the first ``@njit(cache=True)`` of the package is decorated (the package
``__init__`` imports this module first). On a numba whose cache internals differ it does
nothing, and the per-file invalidation applies.
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent


@functools.cache
def package_stamp() -> str:
    """SHA-256 over the names and contents of the package's ``.py`` files, in name order
    (computed once per process)."""
    digest = hashlib.sha256()
    for path in sorted(PACKAGE_DIR.glob("*.py")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def install() -> bool:
    """Put the package's locator first in numba's list (once); False where numba lacks the
    internals it relies on."""
    from numba.core import caching

    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)
    base = getattr(caching, "_CacheLocator", None)
    classes = getattr(impl, "_locator_classes", None)
    if base is None or not isinstance(classes, list):
        return False
    if any(getattr(cls, "_textmesh4d_package", False) for cls in classes):
        return True

    class PackageStampLocator(base):
        """numba's own locator for the function, with the package's stamp as its source's."""

        _textmesh4d_package = True

        def __init__(self, inner) -> None:
            self._inner = inner
            self._stamp = package_stamp()

        def ensure_cache_path(self):
            return self._inner.ensure_cache_path()

        def get_cache_path(self):
            return self._inner.get_cache_path()

        def get_source_stamp(self):
            return self._stamp

        def get_disambiguator(self):
            return self._inner.get_disambiguator()

        @classmethod
        def from_function(cls, py_func, py_file):
            try:
                inside = Path(py_file).resolve().parent == PACKAGE_DIR
            except (OSError, TypeError):
                return None
            if not inside:
                return None
            for other in impl._locator_classes:
                if other is cls:
                    continue
                inner = other.from_function(py_func, py_file)
                if inner is not None:
                    return cls(inner)
            return None

    impl._locator_classes = [PackageStampLocator, *classes]
    return True
