"""geometry/mesh.py: loading every format, UV seams, validation, repairs, normalization, mesh-info."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from textmesh4d.cli import main
from textmesh4d.errors import MeshError
from textmesh4d.geometry import primitives
from textmesh4d.geometry.mesh import Mesh, load_mesh, mesh_summary, normalize_mesh, save_obj

ASSETS = Path(__file__).resolve().parents[1] / "src" / "textmesh4d" / "assets"


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _load_quiet(path, **kwargs) -> Mesh:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_mesh(path, **kwargs)


def _oriented_triangles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,9) corner positions, each face rotated to start at its smallest corner, rows sorted.

    Independent of vertex numbering and face order, sensitive to orientation.
    """
    corners = vertices[faces]  # (F,3,3)
    keys = [tuple(c) for c in corners.reshape(-1, 3)]
    rank = {k: i for i, k in enumerate(sorted(set(keys)))}
    ids = np.array([rank[k] for k in keys]).reshape(-1, 3)
    start = ids.argmin(axis=1)
    rolled = np.stack([np.roll(c, -s, axis=0) for c, s in zip(corners, start)])
    flat = rolled.reshape(-1, 9)
    return flat[np.lexsort(flat.T[::-1])]


def _seamed_cube() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The bundled cube's data: welded vertices, faces, uvs, uv_faces, texture (uint8)."""
    m = _load_quiet(ASSETS / "cube.obj")
    tex = (m.texture.numpy() * 255).round().astype(np.uint8)
    return m.vertices.numpy(), m.faces.numpy(), m.uvs.numpy(), m.uv_faces.numpy(), tex


# ---------------------------------------------------------------------------------------
# formats


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "off", "glb"])
def test_format_round_trip(tmp_path, ext):
    v, f = primitives.icosphere(1)
    v = v * torch.tensor([1.0, 2.0, 0.5]) + torch.tensor([0.25, -1.0, 3.0])
    path = tmp_path / f"sphere.{ext}"
    if ext == "obj":
        save_obj(Mesh(v, f), path)
    else:
        trimesh.Trimesh(v.numpy(), f.numpy(), process=False).export(path)
    m = load_mesh(path)
    assert m.vertices.dtype == torch.float32 and m.faces.dtype == torch.int64
    assert (m.num_vertices, m.num_faces) == (42, 80)
    np.testing.assert_allclose(
        _oriented_triangles(m.vertices.numpy(), m.faces.numpy()),
        _oriented_triangles(v.numpy(), f.numpy()),
        atol=1e-6,
    )
    assert (m.report.components, m.report.boundary_loops, m.report.non_manifold_edges) == (1, 0, 0)


def test_obj_uv_seams_do_not_cut_the_surface(tmp_path):
    v, f, uv, ft, tex = _seamed_cube()
    assert (len(v), len(f), len(uv)) == (98, 192, 125)  # 6 sides of 5×5, welded: 6·16+2
    # the same cube written with one OBJ vertex per UV (as many exporters do)
    corners = v[f].reshape(-1, 3)
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in corners]
    lines += [f"vt {a:.9g} {b:.9g}" for a, b in uv[ft].reshape(-1, 2)]
    lines += [
        f"f {3 * i + 1}/{3 * i + 1} {3 * i + 2}/{3 * i + 2} {3 * i + 3}/{3 * i + 3}"
        for i in range(len(f))
    ]
    m = load_mesh(_write(tmp_path / "split.obj", "\n".join(lines) + "\n"))
    assert m.num_vertices == 98 and m.report.duplicate_vertices_merged == 3 * 192 - 98
    np.testing.assert_array_equal(m.vertices.numpy()[m.faces.numpy()], v[f])
    np.testing.assert_array_equal(m.uvs.numpy()[m.uv_faces.numpy()], uv[ft])
    assert m.report.components == 1 and m.report.boundary_loops == 0


def test_glb_uv_seams_welded_texture_kept(tmp_path):
    v, f, uv, ft, tex = _seamed_cube()
    corners, corner_uv = v[f].reshape(-1, 3), uv[ft].reshape(-1, 2)
    visual = trimesh.visual.TextureVisuals(uv=corner_uv, image=Image.fromarray(tex))
    trimesh.Trimesh(
        corners, np.arange(len(corners)).reshape(-1, 3), visual=visual, process=False
    ).export(tmp_path / "cube.glb")
    m = load_mesh(tmp_path / "cube.glb")
    assert m.num_vertices == 98
    np.testing.assert_array_equal(m.vertices.numpy()[m.faces.numpy()], v[f])
    # glTF stores v flipped (1 - v) in float32: equal up to that rounding
    np.testing.assert_allclose(m.uvs.numpy()[m.uv_faces.numpy()], uv[ft], atol=1e-6)
    assert len(m.uvs) == 125
    np.testing.assert_array_equal((m.texture.numpy() * 255).round().astype(np.uint8), tex)


def test_glb_scene_merged_with_node_transforms(tmp_path):
    v, f = primitives.box((1.0, 2.0, 0.5))
    rot = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0])
    rot[:3, 3] = [-3.0, 0.0, 0.0]
    shift = np.eye(4)
    shift[:3, 3] = [3.0, 1.0, 0.0]
    scene = trimesh.Scene()
    scene.add_geometry(
        trimesh.Trimesh(v.numpy(), f.numpy(), process=False), node_name="a", transform=shift
    )
    scene.add_geometry(
        trimesh.Trimesh(v.numpy(), f.numpy(), process=False), node_name="b", transform=rot
    )
    scene.export(tmp_path / "two.glb")
    m = load_mesh(tmp_path / "two.glb")
    expected_v = np.concatenate([trimesh.transform_points(v.numpy(), t) for t in (shift, rot)])
    expected_f = np.concatenate([f.numpy(), f.numpy() + len(v)])
    np.testing.assert_allclose(
        _oriented_triangles(m.vertices.numpy(), m.faces.numpy()),
        _oriented_triangles(expected_v.astype(np.float32), expected_f),
        atol=1e-6,
    )
    assert m.report.components == 2 and m.report.boundary_loops == 0


def test_save_obj_round_trip_exact(tmp_path):
    v, f, uv, ft, tex = _seamed_cube()
    colors = torch.rand(len(v), 3)
    mesh = Mesh(
        torch.from_numpy(v) * 3.7 + 0.1, torch.from_numpy(f), torch.from_numpy(uv), torch.from_numpy(ft),
        torch.from_numpy(tex.astype(np.float32) / 255), colors,
    )  # fmt: skip
    save_obj(mesh, tmp_path / "out.obj")
    assert {p.name for p in tmp_path.iterdir()} == {"out.obj", "out.mtl", "out.png"}
    back = load_mesh(tmp_path / "out.obj")
    assert torch.equal(back.vertices, mesh.vertices) and torch.equal(back.faces, mesh.faces)
    assert torch.equal(back.uvs[back.uv_faces], mesh.uvs[mesh.uv_faces])
    assert torch.equal(back.texture, mesh.texture)
    np.testing.assert_allclose(back.vertex_colors.numpy(), colors.numpy(), atol=1e-6, rtol=0)
    with pytest.raises(Exception, match="exists"):
        save_obj(mesh, tmp_path / "out.obj")


def test_missing_mtl_and_texture_warn(tmp_path):
    body = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nusemtl m\nf 1/1 2/2 3/3\n"
    _write(tmp_path / "a.obj", "mtllib gone.mtl\n" + body)
    with pytest.warns(UserWarning, match="gone.mtl not found"):
        m = load_mesh(tmp_path / "a.obj")
    assert m.num_faces == 1 and m.has_uvs and m.texture is None
    assert any("gone.mtl" in w for w in m.report.warnings)

    _write(tmp_path / "b.mtl", "newmtl m\nKd 1 1 1\nmap_Kd -s 1 1 1 nothere.png\n")
    _write(tmp_path / "b.obj", "mtllib b.mtl\n" + body)
    with pytest.warns(UserWarning, match="nothere.png not found"):
        m = load_mesh(tmp_path / "b.obj")
    assert m.num_faces == 1 and m.has_uvs and m.texture is None


def test_gltf_missing_texture_warns_missing_buffer_fails(tmp_path):
    visual = trimesh.visual.TextureVisuals(
        uv=[[0, 0], [1, 0], [0, 1]], image=Image.fromarray(np.full((4, 4, 3), 200, np.uint8))
    )
    tm = trimesh.Trimesh(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], visual=visual, process=False
    )
    files = trimesh.Scene(tm).export(file_type="gltf")
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    gltf = json.loads((tmp_path / "model.gltf").read_text())
    gltf["images"] = [{"uri": "lost%20texture.png", "mimeType": "image/png"}]
    (tmp_path / "model.gltf").write_text(json.dumps(gltf))
    with pytest.warns(UserWarning, match="lost%20texture.png not found"):
        m = load_mesh(tmp_path / "model.gltf")
    assert m.num_faces == 1 and m.has_uvs and m.texture is None
    for name in files:
        if name.endswith(".bin"):
            (tmp_path / name).unlink()
    with pytest.raises(MeshError, match="references is missing"):
        _load_quiet(tmp_path / "model.gltf")


def test_two_textures_packed_into_one_atlas(tmp_path):
    red = np.zeros((4, 4, 3), np.uint8)
    red[..., 0] = np.arange(16).reshape(4, 4) * 10
    blue = np.zeros((2, 8, 3), np.uint8)
    blue[..., 2] = np.arange(16).reshape(2, 8) * 10 + 50
    Image.fromarray(red).save(tmp_path / "red.png")
    Image.fromarray(blue).save(tmp_path / "blue.png")
    _write(tmp_path / "t.mtl", "newmtl r\nmap_Kd red.png\nnewmtl b\nmap_Kd blue.png\n")
    # UVs on texel centers: (u, v) of texel (row, col) of an h×w image
    tc = lambda r, c, h, w: ((c + 0.5) / w, 1 - (r + 0.5) / h)  # noqa: E731
    uv_r = [tc(0, 0, 4, 4), tc(3, 1, 4, 4), tc(2, 3, 4, 4)]
    uv_b = [tc(0, 7, 2, 8), tc(1, 0, 2, 8), tc(1, 5, 2, 8)]
    lines = ["mtllib t.mtl", "v 0 0 0", "v 1 0 0", "v 0 1 0", "v 1 1 0"]
    lines += [f"vt {u} {v}" for u, v in uv_r + uv_b]
    lines += ["usemtl r", "f 1/1 2/2 3/3", "usemtl b", "f 2/4 4/5 3/6"]
    m = load_mesh(_write(tmp_path / "t.obj", "\n".join(lines) + "\n"))
    atlas = m.texture.numpy()
    assert atlas.shape == (4, 12, 3)
    expected = [red[0, 0], red[3, 1], red[2, 3], blue[0, 7], blue[1, 0], blue[1, 5]]
    corner_uv = m.uvs.numpy()[m.uv_faces.numpy()].reshape(-1, 2)
    rows = np.floor((1 - corner_uv[:, 1]) * 4).astype(int)
    cols = np.floor(corner_uv[:, 0] * 12).astype(int)
    np.testing.assert_array_equal(
        (atlas[rows, cols] * 255).round(), np.asarray(expected, np.float32)
    )


def test_polygons_and_vertex_colors(tmp_path):
    text = "v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 1 1 0 0 0 1\nv 0 1 0 255 255 0\nf 1 2 3 4\n"
    m = load_mesh(_write(tmp_path / "quad.obj", text))
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    # values above 1 mean the 0–255 convention for the whole file
    np.testing.assert_allclose(m.vertex_colors[0].numpy(), [1 / 255, 0.0, 0.0], atol=1e-7)
    assert m.report.boundary_loops == 1 and m.report.components == 1

    # PLY and OFF polygons: a pentagon and a quad, triangulated with their area kept
    ply = "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
    ply += "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    ply += "0 0 0\n1 0 0\n1 1 0\n0.5 1.5 0\n0 1 0\n5 0 1 2 3 4\n"
    off = "OFF\n4 1 0\n0 0 0\n2 0 0\n2 1 0\n0 1 0\n4 0 1 2 3\n"
    for name, text, n_faces, area in [("p.ply", ply, 3, 1.25), ("q.off", off, 2, 2.0)]:
        m = load_mesh(_write(tmp_path / name, text))
        p = m.vertices.double()[m.faces]
        total = 0.5 * torch.linalg.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])[:, 2].sum()
        assert m.num_faces == n_faces and abs(float(total) - area) < 1e-12

    cols = np.array([[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 255]], np.uint8)
    tm = trimesh.Trimesh(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], vertex_colors=cols, process=False
    )
    tm.export(tmp_path / "c.ply")
    m = load_mesh(tmp_path / "c.ply")
    np.testing.assert_array_equal(m.vertex_colors.numpy(), np.eye(3))


# ---------------------------------------------------------------------------------------
# repairs and topology


def test_repairs_counted_and_attributes_remapped(tmp_path):
    pos = [(0, 0), (1, 0), (2, 0), (0, 1), (1, 1), (2, 1), (1, 0), (3, 0)]  # 6 = copy of 1
    lines = [f"v {x} {y} 0 {x / 3} {y} 0.5" for x, y in pos] + ["v 5 5 5 0 0 0"]  # 8 unused
    lines += [f"vt {x / 3} {y}" for x, y in pos] + ["vt 0.9 0.9"]
    faces = [
        (0, 1, 4), (0, 4, 3), (6, 2, 5), (1, 5, 4),  # the 2×1 grid, one corner via the copy
        (1, 2, 7),  # zero area: three collinear points
        (0, 0, 3),  # repeats a vertex
        (4, 0, 1), (1, 0, 4),  # the first face again, rotated and flipped
    ]  # fmt: skip
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in faces]
    with pytest.warns(UserWarning) as record:
        m = load_mesh(_write(tmp_path / "r.obj", "\n".join(lines) + "\n"))
    r = m.report
    assert r.duplicate_vertices_merged == 1
    assert r.degenerate_faces_removed == 2
    assert r.duplicate_faces_removed == 2
    assert r.unreferenced_vertices_removed == 2  # vertex 8 and, once its face is gone, vertex 7
    assert (m.num_vertices, m.num_faces, r.components, r.boundary_loops) == (6, 4, 1, 1)
    assert len(record) == 3 and len(r.warnings) == 3
    grid = np.array([(x, y, 0) for x, y in pos[:6]], np.float32)
    np.testing.assert_array_equal(
        _oriented_triangles(m.vertices.numpy(), m.faces.numpy()),
        _oriented_triangles(grid, np.array(faces[:2] + [(1, 2, 5), (1, 5, 4)])),
    )
    # UVs and colors still belong to their positions
    xy = m.vertices.numpy()[:, :2]
    np.testing.assert_allclose(
        m.vertex_colors.numpy(), np.c_[xy[:, 0] / 3, xy[:, 1], np.full(6, 0.5)], atol=1e-7
    )
    corner_xy = m.vertices.numpy()[m.faces.numpy()][..., :2]
    np.testing.assert_allclose(m.uvs.numpy()[m.uv_faces.numpy()], corner_xy / [3, 1], atol=1e-7)
    assert len(m.uvs) == 6


def test_own_obj_parser_keeps_seams_welded_where_trimesh_splits_them(tmp_path):
    """Why OBJ files have a parser of their own: the seamed cube as stored (shared ``v``,
    separate ``vt`` per corner) stays one welded surface even with ``process=False``, while
    trimesh's reader makes a vertex per (v, vt) pair."""
    v, f, uv, ft, _ = _seamed_cube()
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
    lines += [f"vt {a:.9g} {b:.9g}" for a, b in uv]
    lines += [f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(f + 1, ft + 1)]
    path = _write(tmp_path / "seamed.obj", "\n".join(lines) + "\n")
    m = load_mesh(path, process=False)
    assert (m.num_vertices, m.num_faces, len(m.uvs)) == (98, 192, 125)
    np.testing.assert_array_equal(m.faces.numpy(), f)
    np.testing.assert_array_equal(m.uv_faces.numpy(), ft)
    assert m.report.components == 1 and m.report.boundary_loops == 0
    split = trimesh.load(path, force="mesh", process=False)
    assert len(split.vertices) > 98  # cut at the seams


def test_process_false_keeps_the_file_as_stored(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 0 0\nv 9 9 9\nf 1 2 3\nf 1 4 3\nf 1 1 2\n"
    m = _load_quiet(_write(tmp_path / "p.obj", text), process=False)
    assert (m.num_vertices, m.num_faces) == (5, 3)
    assert m.report.duplicate_vertices_merged == m.report.degenerate_faces_removed == 0


def test_components_boundaries_non_manifold(tmp_path):
    parts = [primitives.icosphere(1), primitives.grid(3, 2), primitives.tube(8, 3, capped=False)]
    shifts = [0.0, 5.0, 10.0]
    vs, fs, off = [], [], 0
    for (v, f), s in zip(parts, shifts):
        vs.append(v.numpy() + [s, 0, 0])
        fs.append(f.numpy() + off)
        off += len(v)
    trimesh.Trimesh(np.concatenate(vs), np.concatenate(fs), process=False).export(
        tmp_path / "p.ply"
    )
    m = load_mesh(tmp_path / "p.ply")
    assert (m.report.components, m.report.boundary_loops, m.report.non_manifold_edges) == (3, 3, 0)
    assert m.num_vertices == sum(len(v) for v, _ in parts)

    # three triangles on one edge (a "book"): 1 non-manifold edge
    book = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nv 0 -1 0\nf 1 2 3\nf 2 1 4\nf 1 2 5\n"
    with pytest.warns(UserWarning, match="non-manifold"):
        m = load_mesh(_write(tmp_path / "book.obj", book))
    assert m.report.non_manifold_edges == 1 and m.report.components == 1

    # two triangles touching at one vertex: one component, two boundary loops
    bowtie = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv -1 0 0\nv -1 -1 0\nf 1 2 3\nf 1 4 5\n"
    m = load_mesh(_write(tmp_path / "bowtie.obj", bowtie))
    assert (m.report.components, m.report.boundary_loops) == (1, 2)


# ---------------------------------------------------------------------------------------
# normalization


def test_normalization_unit_box_and_undo(tmp_path):
    v, f = primitives.torus()
    original = v * torch.tensor([3.0, 1.5, 2.0]) + torch.tensor([100.0, -20.0, 7.0])
    save_obj(Mesh(original, f), tmp_path / "t.obj")
    m = load_mesh(tmp_path / "t.obj", normalize=True)
    lo, hi = m.vertices.min(0).values, m.vertices.max(0).values
    np.testing.assert_allclose(((hi + lo) / 2).numpy(), np.zeros(3), atol=1e-6)
    assert abs(float((hi - lo).max()) - 1.0) < 1e-6
    err = (m.normalization.undo(m.vertices.double()) - original.double()).abs().max()
    assert err <= 1e-6
    # normalizing again composes: undo still returns the file's units
    again = normalize_mesh(normalize_mesh(m))
    err = (again.normalization.undo(again.vertices.double()) - original.double()).abs().max()
    assert err <= 1e-6


# ---------------------------------------------------------------------------------------
# broken input: one-line MeshError, and the same line from the command


def _broken_cases(tmp_path: Path) -> dict[str, Path]:
    (tmp_path / "folder.obj").mkdir()
    trimesh.PointCloud(np.random.default_rng(0).random((10, 3))).export(tmp_path / "cloud.ply")
    (tmp_path / "garbage.ply").write_bytes(b"ply\nformat nonsense\n\x00\x01\x02")
    (tmp_path / "garbage.glb").write_bytes(b"glTF\x02\x00\x00\x00garbage")
    tri = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"
    return {
        "missing": tmp_path / "nothere.obj",
        "directory": tmp_path / "folder.obj",
        "empty": _write(tmp_path / "empty.stl", ""),
        "text file": _write(tmp_path / "notes.txt", "hello\nworld\n"),
        "text as obj": _write(tmp_path / "notes.obj", "hello world\nthis is not a mesh\n"),
        "point cloud": tmp_path / "cloud.ply",
        "garbage ply": tmp_path / "garbage.ply",
        "garbage glb": tmp_path / "garbage.glb",
        "no faces": _write(tmp_path / "nofaces.obj", tri),
        "nan": _write(tmp_path / "nan.obj", tri.replace("v 1 0 0", "v nan 0 0") + "f 1 2 3\n"),
        "inf": _write(tmp_path / "inf.obj", tri.replace("v 0 1 0", "v 0 inf 0") + "f 1 2 3\n"),
        "index out of range": _write(tmp_path / "range.obj", tri + "f 1 2 4\n"),
        "index zero": _write(tmp_path / "zero.obj", tri + "f 0 1 2\n"),
        "uv index out of range": _write(tmp_path / "uvrange.obj", tri + "vt 0 0\nf 1/1 2/1 3/2\n"),
        "malformed": _write(tmp_path / "bad.obj", "v 0 zero 0\n"),
        "only degenerate": _write(
            tmp_path / "degen.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 1 2\n"
        ),
        "off out of range": _write(
            tmp_path / "range.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n"
        ),
    }


def test_broken_inputs_raise_one_line_mesh_error(tmp_path, capsys):
    for name, path in _broken_cases(tmp_path).items():
        with pytest.raises(MeshError) as info:
            _load_quiet(path)
        message = str(info.value)
        assert message and "\n" not in message and str(path) in message, (name, message)
        capsys.readouterr()
        code = main(["mesh-info", str(path)])
        out, err = capsys.readouterr()
        assert code != 0 and out == "", name
        assert err == f"error: {message}\n", name


# ---------------------------------------------------------------------------------------
# mesh-info


def test_mesh_info_prints_summary(capsys):
    assert main(["mesh-info", str(ASSETS / "cube.obj")]) == 0
    out = capsys.readouterr().out
    for line in ("vertices:", "faces:", "components:", "boundary loops:", "non-manifold edges:"):
        assert line in out
    assert "98" in out and "192" in out and "256x192" in out
    assert main(["mesh-info", "--json", str(ASSETS / "cube.obj")]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary == mesh_summary(_load_quiet(ASSETS / "cube.obj"))
    assert (summary["vertices"], summary["faces"], summary["uvs"]) == (98, 192, 125)
    assert summary["bbox_size"] == [1.0, 1.0, 1.0] and summary["texture"] == [256, 192]


def test_bundled_asset_is_small():
    assert sum(p.stat().st_size for p in ASSETS.glob("cube.*")) < 200_000
