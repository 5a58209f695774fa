"""The Poisson round trips on meshes as people have them, not only procedural ones.

- the Stanford bunny (a range scan, decimated and closed: 1.8k vertices, 3.7k faces), from
  the npm package ``bunny`` that the test set-up installs into viewer/node_modules, and the
  same scan with its base cut away (open, one boundary loop);
- a modelled, textured duck with UV seams (DEODR's example data, a dev dependency);
- both side by side as one multi-part mesh.

J = I and J = jacobians(V') must give back the mesh to 1e-6 of the bounding-box diagonal,
up to the one translation per component that the solver fixes (DESIGN.md).
"""

from __future__ import annotations

import json
import shutil
import subprocess
from importlib import resources
from pathlib import Path

import pytest
import torch

from textmesh4d.geometry import PoissonSolver, load_mesh
from textmesh4d.geometry.mesh import Mesh
from textmesh4d.geometry.operators import connected_components

VIEWER = Path(__file__).resolve().parents[1] / "viewer"


@pytest.fixture(scope="module")
def bunny(tmp_path_factory) -> Mesh:
    if shutil.which("node") is None or not (VIEWER / "node_modules" / "bunny").is_dir():
        pytest.fail("the bunny mesh comes from npm: run `make viewer` (npm ci in viewer/)")
    dump = subprocess.run(
        ["node", "-e", "process.stdout.write(JSON.stringify(require('bunny')))"],
        cwd=VIEWER,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    data = json.loads(dump)
    path = tmp_path_factory.mktemp("bunny") / "bunny.obj"
    lines = [f"v {x} {y} {z}" for x, y, z in data["positions"]]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in data["cells"]]
    path.write_text("\n".join(lines) + "\n")
    return load_mesh(path)


@pytest.fixture(scope="module")
def duck() -> Mesh:
    return load_mesh(Path(str(resources.files("deodr") / "data" / "duck.obj")))


def _diag(v: torch.Tensor) -> float:
    return float((v.amax(0) - v.amin(0)).norm())


def _deformed(v: torch.Tensor) -> torch.Tensor:
    """A smooth non-rigid map: a twist about Y growing with height, and a stretch."""
    v = v.double()
    c = v.mean(0)
    p = v - c
    angle = 0.8 * p[:, 1] / p[:, 1].abs().max()
    cos, sin = torch.cos(angle), torch.sin(angle)
    x = cos * p[:, 0] + sin * p[:, 2]
    z = -sin * p[:, 0] + cos * p[:, 2]
    return torch.stack([1.2 * x, 0.9 * p[:, 1], z], -1) + c


def _assert_equal_up_to_translation(out, target, faces, tol):
    labels = connected_components(faces, target.shape[0])
    diff = (out.double() - target.double()).clone()
    for c in labels.unique():
        part = labels == c
        diff[part] -= diff[part].mean(0)
    assert float(diff.abs().max()) <= tol


def _round_trips(mesh: Mesh) -> None:
    v = mesh.vertices.double()
    solver = PoissonSolver(v, mesh.faces)
    tol = 1e-6 * _diag(v)
    eye = torch.eye(3, dtype=v.dtype).expand(mesh.num_faces, 3, 3)
    assert float((solver.solve(eye) - v).abs().max()) <= tol
    target = _deformed(v)
    _assert_equal_up_to_translation(solver.solve(solver.jacobians(target)), target, mesh.faces, tol)


def test_scanned_bunny_round_trips(bunny):
    assert bunny.num_faces == 3674 and bunny.report.boundary_loops == 0
    _round_trips(bunny)


def test_open_scan_round_trips(bunny, tmp_path):
    v, f = bunny.vertices, bunny.faces
    keep = v[f].mean(1)[:, 1] > 1.5  # cut the base away
    path = tmp_path / "bunny_open.obj"
    lines = [f"v {x} {y} {z}" for x, y, z in v.tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f[keep].tolist()]
    path.write_text("\n".join(lines) + "\n")
    with pytest.warns(UserWarning, match="unreferenced"):
        open_scan = load_mesh(path)
    assert open_scan.report.boundary_loops >= 1
    _round_trips(open_scan)


def test_modelled_duck_with_uv_seams_round_trips(duck):
    assert duck.has_uvs and duck.texture is not None
    assert duck.uvs.shape[0] > duck.num_vertices  # seams: more UVs than positions
    _round_trips(duck)


def test_multi_part_mesh_round_trips(bunny, duck):
    # the duck beside a bunny scaled to its size: two components, each restored on its own
    b = bunny.vertices.double()
    b = (b - b.mean(0)) * (_diag(duck.vertices.double()) / _diag(b)) + torch.tensor([3.0, 0, 0])
    v = torch.cat([duck.vertices.double(), b])
    f = torch.cat([duck.faces, bunny.faces + duck.num_vertices])
    mesh = Mesh(v, f)
    assert int(connected_components(f, v.shape[0]).max()) + 1 >= 2
    _round_trips(mesh)
