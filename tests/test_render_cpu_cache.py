"""numba's cache of the compiled CPU kernels follows every file of render/cpu/, not only the
kernel's own (the kernels inline helpers of the package's other modules)."""

from __future__ import annotations

import pytest

pytest.importorskip("numba", reason="the compiled CPU path needs numba")


def test_the_package_stamp_changes_with_any_of_its_files(tmp_path, monkeypatch):
    from textmesh4d.render.cpu import _cache

    (tmp_path / "kernel.py").write_text("x = 1\n")
    (tmp_path / "helper.py").write_text("y = 2\n")
    monkeypatch.setattr(_cache, "PACKAGE_DIR", tmp_path)
    stamps = []
    for edit in (None, "helper.py", "kernel.py"):
        if edit is not None:
            (tmp_path / edit).write_text((tmp_path / edit).read_text() + "# edited\n")
        _cache.package_stamp.cache_clear()
        stamps.append(_cache.package_stamp())
    _cache.package_stamp.cache_clear()
    assert len(set(stamps)) == 3


def test_package_kernels_carry_the_package_stamp_and_others_keep_numbas_locator():
    import numba

    from textmesh4d.render import cpu
    from textmesh4d.render.cpu import _cache

    assert _cache.install()  # idempotent: already installed by the package's import
    for kernel in (cpu.zbuffer, cpu.edge_topology):
        locator = kernel._cache._impl._locator
        assert getattr(locator, "_textmesh4d_package", False)
        assert locator.get_source_stamp() == _cache.package_stamp()
        assert locator.get_cache_path()  # numba's own directory for the file

    @numba.njit(cache=True)
    def outside(x):
        return x + 1

    assert outside(1) == 2
    assert not getattr(outside._cache._impl._locator, "_textmesh4d_package", False)
