"""GLB, USD and OBJ-sequence exports: round trips, the Khronos validator, USD as usd-core reads it,
topology errors, overwrite protection and awkward paths."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from textmesh4d.cli import main
from textmesh4d.errors import ExportError, OutputExistsError
from textmesh4d.export import (
    MeshSequence,
    convert_sequence,
    read_glb,
    read_obj_sequence,
    read_sequence,
    read_usd,
    write_all,
    write_glb,
    write_obj_sequence,
    write_usd,
)
from textmesh4d.export.gltf import split_seams
from textmesh4d.export.usd import texture_path
from textmesh4d.geometry.mesh import Mesh, Normalization
from textmesh4d.geometry.primitives import box, grid_uv

VIEWER = Path(__file__).resolve().parents[1] / "viewer"


# ----------------------------------------------------------------------------- test sequences


def checker(size: int = 32, squares: int = 4) -> torch.Tensor:
    """(size,size,3) checkerboard with a red tint in the top-left square (orientation shows)."""
    r, c = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    cell = size // squares
    tex = (((r // cell) + (c // cell)) % 2).float()[..., None].repeat(1, 1, 3) * 0.8 + 0.1
    tex[:cell, :cell] = torch.tensor([0.9, 0.1, 0.1])
    return tex


def cube_atlas_uvs(
    vertices: torch.Tensor, faces: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Face-varying UVs laying the six sides of a box out in a 3×2 atlas: seams on every edge."""
    tri = vertices[faces]  # (F,3,3)
    normal = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    axis = normal.abs().argmax(1)
    side = axis * 2 + (normal.gather(1, axis[:, None])[:, 0] > 0).long()
    u_ax, v_ax = (axis + 1) % 3, (axis + 2) % 3
    u = tri.gather(2, u_ax[:, None, None].expand(-1, 3, 1))[..., 0] + 0.5
    v = tri.gather(2, v_ax[:, None, None].expand(-1, 3, 1))[..., 0] + 0.5
    corner_uv = torch.stack(
        [(side[:, None] % 3 + u) / 3, (side[:, None] // 3 + v) / 2], -1
    ).reshape(-1, 2)
    uvs, uv_faces = torch.unique(torch.round(corner_uv * 1e6) / 1e6, dim=0, return_inverse=True)
    return uvs, uv_faces.reshape(-1, 3)


def twisting_cube(frames: int = 6) -> MeshSequence:
    """A 3×3-segment cube twisting about Y, atlas UVs (seams everywhere), vertex colors, and a
    normalization with an offset and a scale, so exports must undo it."""
    v, f = box(segments=3)
    uvs, uv_faces = cube_atlas_uvs(v, f)
    out = []
    for i in range(frames):
        angle = 0.6 * i / max(frames - 1, 1) * (v[:, 1] + 0.5)
        c, s = torch.cos(angle), torch.sin(angle)
        out.append(torch.stack([c * v[:, 0] + s * v[:, 2], v[:, 1], -s * v[:, 0] + c * v[:, 2]], 1))
    norm = Normalization(offset=torch.tensor([0.75, -1.5, 2.25]), scale=0.4)
    mesh = Mesh(
        v, f, uvs, uv_faces, checker(), vertex_colors=(v + 0.5).clamp(0, 1), normalization=norm
    )
    return MeshSequence(mesh, torch.stack(out), fps=12.0)


def waving_plane(frames: int = 5) -> MeshSequence:
    """A checker-textured plane with a traveling wave and per-frame analytic normals."""
    v, f, uvs, uv_faces = grid_uv(6, 4)
    pos, nrm = [], []
    for i in range(frames):
        phase = 2 * math.pi * i / frames
        z = 0.2 * torch.sin(2.0 * v[:, 0] + phase)
        dz = 0.4 * torch.cos(2.0 * v[:, 0] + phase)  # ∂z/∂x
        pos.append(torch.stack([v[:, 0], v[:, 1], z], 1))
        nrm.append(
            torch.nn.functional.normalize(
                torch.stack([-dz, torch.zeros_like(dz), torch.ones_like(dz)], 1), dim=1
            )
        )
    mesh = Mesh(v, f, uvs, uv_faces, checker())
    return MeshSequence(mesh, torch.stack(pos), fps=24.0, normals=torch.stack(nrm))


def seam_plane(frames: int = 4) -> MeshSequence:
    """A plane whose right half is a separate UV island (a hand-made seam along x = 0)."""
    v, f, _, _ = grid_uv(4, 2)
    right = v[f].mean(1)[:, 0] > 0  # faces right of the seam
    corner_uv = (v[f][..., :2] + 1) / 2  # (F,3,2)
    corner_uv[right] = corner_uv[right] * 0.5 + torch.tensor([0.5, 0.0])  # moved island
    corner_uv[~right] = corner_uv[~right] * 0.5
    uvs, uv_faces = torch.unique(corner_uv.reshape(-1, 2), dim=0, return_inverse=True)
    out = torch.stack([v + torch.tensor([0.0, 0.1 * i, 0.0]) * v[:, :1] for i in range(frames)])
    mesh = Mesh(v, f, uvs, uv_faces.reshape(-1, 3), checker(16, 2))
    return MeshSequence(mesh, out, fps=8.0)


CASES = {"twisting_cube": twisting_cube, "waving_plane": waving_plane, "seam_plane": seam_plane}


def expected_world(seq: MeshSequence) -> torch.Tensor:
    """(L,V,3) float64 positions in the user's units, computed independently of the exporters."""
    frames = seq.frames.double()
    norm = seq.mesh.normalization
    return frames if norm is None else frames / norm.scale + norm.offset.double()


def assert_same_sequence(back: MeshSequence, seq: MeshSequence, *, canonical: bool = True) -> None:
    """Every element of ``back`` equals ``seq`` (positions to 1e-6 of the bounding box)."""
    want = expected_world(seq)
    tol = 1e-6 * float((want.amax((0, 1)) - want.amin((0, 1))).norm())
    assert back.mesh.normalization is None
    assert back.frames.shape == seq.frames.shape
    assert float((back.frames.double() - want).abs().max()) <= tol
    if canonical:
        rest = seq.mesh.vertices.double()
        norm = seq.mesh.normalization
        rest = rest if norm is None else rest / norm.scale + norm.offset.double()
        assert float((back.mesh.vertices.double() - rest).abs().max()) <= tol
    assert torch.equal(back.mesh.faces, seq.mesh.faces)
    assert back.fps == pytest.approx(seq.fps, rel=1e-6)
    m, b = seq.mesh, back.mesh
    assert torch.allclose(b.uvs[b.uv_faces], m.uvs[m.uv_faces], atol=1e-6, rtol=0)  # per corner
    assert torch.equal(b.texture, torch.round(m.texture * 255) / 255)  # 8-bit PNG
    if m.vertex_colors is None:
        assert b.vertex_colors is None
    else:
        assert torch.allclose(b.vertex_colors, m.vertex_colors, atol=1e-6, rtol=0)
    if seq.normals is None:
        assert back.normals is None
    else:
        assert torch.allclose(back.normals, seq.normals, atol=1e-6, rtol=0)


def khronos_validate(paths: list[Path]) -> list[dict]:
    """Reports of the Khronos glTF-Validator (viewer/validate.mjs) for each file."""
    node = shutil.which("node")
    if node is None or not (VIEWER / "node_modules" / "gltf-validator").is_dir():
        pytest.fail("the glTF validator is not installed: run `make viewer` (npm ci in viewer/)")
    run = subprocess.run(
        [node, str(VIEWER / "validate.mjs"), *map(str, paths)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    reports = [json.loads(line) for line in run.stdout.splitlines() if line.startswith("{")]
    assert len(reports) == len(paths), run.stderr
    return reports


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("case", sorted(CASES))
def test_every_format_round_trips_and_glb_validates(case, tmp_path):
    seq = CASES[case]()
    glb = write_glb(seq, tmp_path / "a.glb")
    usd = write_usd(seq, tmp_path / "a.usda")
    usdc = write_usd(seq, tmp_path / "b.usdc")
    obj = write_obj_sequence(seq, tmp_path / "frames")
    assert_same_sequence(read_glb(glb), seq)
    assert_same_sequence(read_usd(usd), seq)
    assert_same_sequence(read_sequence(usdc), seq)
    # OBJ has no rest pose: frame 0 is the canonical mesh read back
    assert_same_sequence(read_obj_sequence(obj), seq, canonical=False)
    assert sorted(p.name for p in obj.iterdir())[:2] == ["frame_0000.obj", "frame_0001.obj"]
    (report,) = khronos_validate([glb])
    assert report["errors"] == 0, report["messages"]
    assert report["warnings"] == 0, report["messages"]


def test_glb_layout_morph_targets_and_one_hot_animation(tmp_path):
    seq = twisting_cube(frames=4)
    path = write_glb(seq, tmp_path / "cube.glb")
    data = path.read_bytes()
    magic, version, total = np.frombuffer(data[:12], "<u4")
    assert (magic, version, total) == (0x46546C67, 2, len(data))
    json_len = int(np.frombuffer(data[12:16], "<u4")[0])
    doc = json.loads(data[20 : 20 + json_len])
    prim = doc["meshes"][0]["primitives"][0]
    assert (
        len(prim["targets"]) == 4 and doc["meshes"][0]["extras"]["targetNames"][3] == "frame_0003"
    )
    # seams split vertices: every glTF vertex is a distinct (vertex, uv) corner pair
    split = split_seams(seq.mesh)
    pairs = {
        (int(a), int(b)) for a, b in zip(seq.mesh.faces.reshape(-1), seq.mesh.uv_faces.reshape(-1))
    }
    assert len(split.canonical) == len(pairs) > seq.mesh.num_vertices
    assert doc["accessors"][prim["attributes"]["POSITION"]]["count"] == len(pairs)
    sampler = doc["animations"][0]["samplers"][0]
    assert sampler["interpolation"] == "LINEAR"
    assert doc["animations"][0]["channels"][0]["target"]["path"] == "weights"
    bin_start = 20 + json_len + 8

    def accessor(i):
        acc = doc["accessors"][i]
        view = doc["bufferViews"][acc["bufferView"]]
        start = bin_start + view["byteOffset"] + acc.get("byteOffset", 0)
        n = acc["count"] * {"SCALAR": 1, "VEC2": 2, "VEC3": 3}[acc["type"]]
        return np.frombuffer(data, "<f4", n, start)

    # glTF's texture origin is the top-left: stored v = 1 − v
    canon = accessor(prim["attributes"]["_CANONICAL_INDEX"]).astype(int)
    stored = accessor(prim["attributes"]["TEXCOORD_0"]).reshape(-1, 2)
    corner_uv = seq.mesh.uvs[seq.mesh.uv_faces].reshape(-1, 2).numpy()
    want = {
        (int(a), round(float(u), 5), round(1.0 - float(w), 5))
        for a, (u, w) in zip(seq.mesh.faces.reshape(-1), corner_uv)
    }
    assert {
        (int(a), round(float(u), 5), round(float(w), 5)) for a, (u, w) in zip(canon, stored)
    } == want
    np.testing.assert_allclose(accessor(sampler["input"]), np.arange(4) / 12.0, rtol=1e-7)
    np.testing.assert_array_equal(accessor(sampler["output"]).reshape(4, 4), np.eye(4))
    # the normalization offset lives in the node (double precision), not in the float32 data
    assert doc["nodes"][0]["translation"] == pytest.approx([0.75, -1.5, 2.25])


def test_usd_as_usd_core_reads_it(tmp_path):
    from pxr import Usd, UsdGeom, UsdShade

    seq = waving_plane(frames=5)
    path = write_usd(seq, tmp_path / "plane.usd")
    stage = Usd.Stage.Open(str(path))
    assert stage.GetTimeCodesPerSecond() == 24.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, 4.0)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Root/Mesh"))
    points = mesh.GetPointsAttr()
    assert points.GetTimeSamples() == [0.0, 1.0, 2.0, 3.0, 4.0]
    for i in range(5):
        np.testing.assert_allclose(np.array(points.Get(i)), seq.frames[i].numpy(), atol=1e-7)
    assert list(mesh.GetFaceVertexCountsAttr().Get()) == [3] * seq.mesh.num_faces
    np.testing.assert_array_equal(
        np.array(mesh.GetFaceVertexIndicesAttr().Get()), seq.mesh.faces.reshape(-1).numpy()
    )
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying
    assert str(st.GetTypeName()) == "texCoord2f[]"
    np.testing.assert_allclose(
        np.array(st.ComputeFlattened()), seq.mesh.uvs[seq.mesh.uv_faces].reshape(-1, 2).numpy()
    )
    material, _ = UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()
    surface = material.ComputeSurfaceSource()[0]
    assert surface.GetIdAttr().Get() == "UsdPreviewSurface"
    texture = UsdShade.Shader(
        surface.GetInput("diffuseColor").GetConnectedSources()[0][0].source.GetPrim()
    )
    assert texture.GetIdAttr().Get() == "UsdUVTexture"
    assert Path(texture.GetInput("file").Get().resolvedPath) == texture_path(path).resolve()
    assert texture_path(path).is_file()
    # usd-core's shading and geometry validators find nothing (varname is a string input)
    from pxr import UsdValidation

    registry = UsdValidation.ValidationRegistry()
    checks = [
        registry.GetOrLoadValidatorByName(m.name)
        for m in registry.GetAllValidatorMetadata()
        if m.name.startswith(("usdShadeValidators:", "usdGeomValidators:"))
    ]
    assert len(checks) >= 2
    assert [e.GetMessage() for e in UsdValidation.ValidationContext(checks).Validate(stage)] == []


def test_read_glb_without_our_index_or_animation(tmp_path):
    """A plain glTF mesh (no _CANONICAL_INDEX, no animation): one frame per morph target."""
    seq = seam_plane(frames=3)
    path = write_glb(seq, tmp_path / "x.glb")
    data = bytearray(path.read_bytes())
    json_len = int(np.frombuffer(bytes(data[12:16]), "<u4")[0])
    doc = json.loads(data[20 : 20 + json_len])
    del doc["meshes"][0]["primitives"][0]["attributes"]["_CANONICAL_INDEX"]
    del doc["animations"], doc["meshes"][0]["extras"]
    text = json.dumps(doc).encode().ljust(json_len)
    assert len(text) == json_len
    data[20 : 20 + json_len] = text
    (tmp_path / "y.glb").write_bytes(bytes(data))
    back = read_glb(tmp_path / "y.glb")
    split = split_seams(seq.mesh)
    assert back.num_frames == 3 and back.num_vertices == len(split.canonical)
    np.testing.assert_allclose(
        back.frames.numpy(), seq.frames[:, split.canonical].numpy(), atol=1e-6
    )


# ----------------------------------------------------------------------------- errors and safety


def test_obj_sequence_with_a_bad_frame_names_it(tmp_path):
    seq = waving_plane(frames=4)
    folder = write_obj_sequence(seq, tmp_path / "frames")
    bad = folder / "frame_0002.obj"
    lines = bad.read_text().splitlines()
    last_face = max(i for i, ln in enumerate(lines) if ln.startswith("f "))
    lines[last_face] = "f 1/1/1 2/2/2 3/3/3"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(ExportError) as err:
        read_obj_sequence(folder)
    assert str(err.value).startswith("frame_0002.obj: faces differ from frame_0000.obj")
    assert "\n" not in str(err.value)
    # a missing vertex is named too, and the frame order is natural (frame_10 after frame_9)
    lines = (folder / "frame_0003.obj").read_text().splitlines()
    first_v = next(i for i, ln in enumerate(lines) if ln.startswith("v "))
    (folder / "frame_0002.obj").unlink()
    (folder / "frame_10.obj").write_text("\n".join(lines[:first_v] + lines[first_v + 1 :]) + "\n")
    with pytest.raises(
        ExportError, match=r"^frame_10\.obj: 34 vertices where frame_0000\.obj has 35"
    ):
        read_obj_sequence(folder)


def test_bad_sequences_are_export_errors():
    v, f, uvs, uv_faces = grid_uv(2, 2)
    mesh = Mesh(v, f, uvs, uv_faces)
    with pytest.raises(ExportError, match=r"frames must have shape \(\*,9,3\), got \(2, 8, 3\)"):
        MeshSequence(mesh, torch.zeros(2, 8, 3))
    with pytest.raises(ExportError, match="normals must have shape"):
        MeshSequence(mesh, torch.zeros(2, 9, 3), normals=torch.zeros(1, 9, 3))
    with pytest.raises(ExportError, match="NaN"):
        MeshSequence(mesh, torch.full((1, 9, 3), float("nan")))
    with pytest.raises(ExportError, match="fps"):
        MeshSequence(mesh, torch.zeros(1, 9, 3), fps=0.0)
    with pytest.raises(ExportError, match="mesh.uv_faces must have shape"):
        MeshSequence(Mesh(v, f, uvs, uv_faces[:3]), torch.zeros(1, 9, 3))


def test_no_overwrite_without_force_and_odd_paths(tmp_path):
    seq = seam_plane(frames=2)
    folder = tmp_path / "my results" / "ñandú 动画"
    paths = write_all(seq, folder, formats=("glb", "usd", "obj"), stem="waves and ü")
    assert paths["glb"].name == "waves and ü.glb" and paths["obj"].is_dir()
    before = {p: p.stat().st_mtime_ns for p in folder.rglob("*")}
    for fmt in ("glb", "usd", "obj"):
        with pytest.raises(OutputExistsError, match="--force"):
            write_all(seq, folder, formats=(fmt,), stem="waves and ü")
    assert {p: p.stat().st_mtime_ns for p in folder.rglob("*")} == before
    seq2 = seam_plane(frames=3)
    paths = write_all(seq2, folder, formats=("glb", "usd", "obj"), stem="waves and ü", force=True)
    for path in paths.values():
        assert read_sequence(path).num_frames == 3
    assert not [p for p in folder.rglob("*") if ".tmp" in p.name]  # no temporary leftovers


def test_convert_chain_and_cli(tmp_path, capsys):
    seq = twisting_cube(frames=3)
    obj = write_obj_sequence(seq, tmp_path / "in frames")
    glb = convert_sequence(obj, tmp_path / "out" / "cube.glb")
    usd = convert_sequence(glb, tmp_path / "out" / "cube.usda", fps=30.0)
    back = convert_sequence(usd, tmp_path / "out" / "back")
    final = read_sequence(back)
    want = expected_world(seq)
    assert float((final.frames.double() - want).abs().max()) <= 1e-6 * float(
        (want.amax((0, 1)) - want.amin((0, 1))).norm()
    )
    assert final.fps == 30.0 and torch.equal(final.mesh.faces, seq.mesh.faces)
    # the command line: an existing output needs --force, errors are one line
    assert main(["convert", str(glb), str(tmp_path / "out" / "cube.usda")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "--force" in err and err.count("\n") == 1
    assert main(["convert", str(glb), str(tmp_path / "out" / "cube.usda"), "--force"]) == 0
    assert main(["convert", str(tmp_path / "missing.glb"), str(tmp_path / "x.glb")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_malformed_files_are_one_line_errors(tmp_path):
    glb = write_glb(seam_plane(frames=2), tmp_path / "x.glb")
    data = glb.read_bytes()
    (tmp_path / "cut.glb").write_bytes(data[: len(data) - 400])  # the binary chunk cut short
    (tmp_path / "text.glb").write_text("not a glb")
    for name, message in [("cut.glb", "malformed glTF"), ("text.glb", "not a binary glTF")]:
        with pytest.raises(ExportError, match=message) as err:
            read_sequence(tmp_path / name)
        assert "\n" not in str(err.value)
    (tmp_path / "bad.usda").write_text("#usda 1.0\n(\n")
    with pytest.raises(ExportError, match="usd-core cannot open it"):
        read_sequence(tmp_path / "bad.usda")
    (tmp_path / "x.ply").write_bytes(b"")
    with pytest.raises(ExportError, match="cannot read .ply files"):
        read_sequence(tmp_path / "x.ply")
