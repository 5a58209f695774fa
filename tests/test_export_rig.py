"""The rig exports: skinning decomposition (Dem Bones) on an articulated and a cloth scene,
the skinned GLB and the UsdSkel stage read back and skinned independently (our parser with
the shared LBS kernel; usd-core's UsdSkel), the Khronos validator, write_all, the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from test_export_formats import khronos_validate, twisting_cube
from textmesh4d.cli import main
from textmesh4d.config import apply_overrides
from textmesh4d.dynamic.scenes import load_scene
from textmesh4d.errors import ConfigError, ExportError
from textmesh4d.export import MeshSequence, read_glb, read_usd, write_all, write_glb
from textmesh4d.export import rig as rig_module
from textmesh4d.export.gltf_skin import read_skinned_glb, rotation_quaternions, write_skinned_glb
from textmesh4d.export.obj_sequence import write_obj_sequence
from textmesh4d.export.rig import Rig, RigConfig, RigError, decompose, rig_sequence
from textmesh4d.export.usd_skel import read_usd_skel, write_usd_skel
from textmesh4d.geometry.skinning import linear_blend_skinning
from textmesh4d.pipeline import ExportConfig

FAST = dict(iterations=12, threads=1)


def random_rotations(shape: tuple[int, ...], gen: torch.Generator) -> torch.Tensor:
    """(*shape,3,3) float64 rotations from random unit quaternions."""
    q = torch.nn.functional.normalize(
        torch.randn(*shape, 4, generator=gen, dtype=torch.float64), dim=-1
    )
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
         2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
         2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1
    ).reshape(*shape, 3, 3)  # fmt: skip


def hand_made_rig(seq: MeshSequence, bones: int, influences: int, seed: int = 0) -> Rig:
    """A rig of known random bones and sparse weights over ``seq``'s canonical mesh, no solver:
    the exporters are checked against it independently of the decomposition."""
    gen = torch.Generator().manual_seed(seed)
    rest = torch.from_numpy(seq.canonical_positions())
    v = rest.shape[0]
    scores = torch.rand(v, bones, generator=gen, dtype=torch.float64)
    top = scores.topk(influences, dim=1)
    weights = torch.zeros(v, bones, dtype=torch.float64).scatter(1, top.indices, top.values)
    weights = weights / weights.sum(1, keepdim=True)
    rotations = random_rotations((seq.num_frames, bones), gen)
    translations = 0.3 * torch.randn(seq.num_frames, bones, 3, generator=gen, dtype=torch.float64)
    frames = linear_blend_skinning(rest, weights, rotations, translations)
    return Rig(rest, weights, rotations, translations, frames, RigError(1.0, 0.0, 0.0), RigConfig())


def world(rig: Rig, seq: MeshSequence) -> np.ndarray:
    """(L,V,3) the rig's frames in the file's world units (the normalization offset added)."""
    return rig.frames.numpy() + seq.offset()


# ----------------------------------------------------------------------------- decomposition


def test_rigid_parts_are_recovered_to_1e_3_of_the_diagonal():
    scene = load_scene("flapping", 8)  # a body and two wings, each moving rigidly
    for bones in (3, 6):
        rig = decompose(
            scene.mesh.vertices, scene.gt_frames, scene.mesh.faces, RigConfig(bones=bones, **FAST)
        )
        assert rig.num_bones == bones
        assert rig.error.rmse < 1e-3 and rig.error.max < 1e-3, (bones, rig.error)
        assert len(rig.error.rmse_per_frame) == 8 and max(rig.error.max_per_frame) == rig.error.max
        # the error is the distance of the LBS frames from the input, relative to the diagonal
        dist = (rig.frames - scene.gt_frames.double()).norm(dim=-1)
        assert math.isclose(float(dist.max()) / rig.error.diagonal, rig.error.max, rel_tol=1e-9)
        pts = scene.gt_frames.reshape(-1, 3).double()
        assert math.isclose(
            rig.error.diagonal, float((pts.amax(0) - pts.amin(0)).norm()), rel_tol=1e-9
        )
        # what the exporters encode: weights on the simplex with <= K nonzeros, true rotations
        w = rig.weights
        assert (w >= 0).all() and torch.allclose(w.sum(1), torch.ones(len(w), dtype=w.dtype))
        assert int((w > 0).sum(1).max()) <= 4 and bool((w > 0).any(0).all())
        eye = torch.eye(3, dtype=torch.float64)
        assert torch.allclose(rig.rotations.transpose(-1, -2) @ rig.rotations, eye, atol=1e-12)
        assert torch.allclose(torch.linalg.det(rig.rotations), torch.ones(()).double())
        lbs = linear_blend_skinning(rig.rest, w, rig.rotations, rig.translations)
        assert torch.allclose(rig.frames, lbs, atol=1e-12, rtol=0)


def test_cloth_error_falls_as_bones_grow():
    scene = load_scene("flag", 8)
    errors = [
        decompose(
            scene.mesh.vertices, scene.gt_frames, scene.mesh.faces, RigConfig(bones=b, **FAST)
        ).error.rmse
        for b in (2, 4, 8, 16)
    ]
    assert all(a > b for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 0.25 * errors[0], errors


def test_pruning_keeps_k_influences_and_drops_unused_bones(monkeypatch):
    seq = twisting_cube(frames=3)
    v = seq.num_vertices
    # the solver's answer replaced by a known one: 6 bones, bone 2 unused, 5 influences a vertex
    solved = np.zeros((v, 6))
    solved[:, [0, 1, 3, 4, 5]] = [0.4, 0.3, 0.15, 0.1, 0.05]
    transforms = np.tile(np.eye(4), (3, 6, 1, 1))
    transforms[:, :, :3, 3] = np.arange(6)[None, :, None] * [1.0, 0.0, 0.0]
    monkeypatch.setattr(rig_module, "_solve", lambda *a: (solved.copy(), transforms))
    rig = rig_sequence(seq, RigConfig(bones=6, max_influences=3))
    assert rig.num_bones == 3  # bone 2 never used, bones 4 and 5 pruned away
    expect = np.array([0.4, 0.3, 0.15]) / 0.85  # the 3 largest, renormalized
    assert np.allclose(rig.weights.numpy(), expect)
    # bones keep their transforms after the drop: bone 3 became column 2 (translation x = 3)
    assert np.allclose(rig.translations.numpy()[:, 2], [3.0, 0.0, 0.0])
    shift = (expect * [0.0, 1.0, 3.0]).sum()
    assert np.allclose(rig.frames.numpy(), rig.rest.numpy() + [shift, 0.0, 0.0])


def test_bad_inputs_get_one_line_errors():
    scene = load_scene("flapping", 3)
    rest, frames, faces = scene.mesh.vertices, scene.gt_frames, scene.mesh.faces
    with pytest.raises(ExportError, match="share the rest mesh's topology") as err:
        decompose(rest, frames[:, :-5], faces)
    assert "\n" not in str(err.value)
    with pytest.raises(ExportError, match="at least 2 frames"):
        decompose(rest, frames[:1], faces)
    with pytest.raises(ConfigError, match=r"bones=0 is out of range"):
        decompose(rest, frames, faces, RigConfig(bones=0))
    with pytest.raises(ConfigError, match="unknown format"):
        apply_overrides(ExportConfig(), ["formats=[glb,blend]"]).check()


def test_quaternions_match_the_rotations():
    gen = torch.Generator().manual_seed(3)
    r = random_rotations((50,), gen).numpy()
    r[0], r[1] = np.eye(3), np.diag([1.0, -1.0, -1.0])  # identity and a half turn
    q = rotation_quaternions(r)
    x, y, z, w = q.T
    back = np.stack(
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
         2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
         2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1
    ).reshape(-1, 3, 3)  # fmt: skip
    assert np.allclose(back, r, atol=1e-12) and np.allclose(np.linalg.norm(q, axis=1), 1)
    assert ((q[1:] * q[:-1]).sum(1) >= 0).all()  # consecutive keyframes: the short way


# ----------------------------------------------------------------------------- the files


@pytest.mark.parametrize("influences", [4, 6])
def test_skinned_glb_reproduces_the_rig_at_every_keyframe(tmp_path, influences):
    seq = twisting_cube(frames=5)  # normalization offset, seams, texture, vertex colors
    rig = hand_made_rig(seq, bones=7, influences=influences)
    path = write_skinned_glb(seq, rig, tmp_path / "rig é.glb")
    back = read_skinned_glb(path)
    assert back["weights"].shape == (seq.num_vertices, 8)  # the root joint and 7 bones
    assert np.allclose(back["weights"].sum(1), 1.0, atol=1e-6) and back["times"].shape == (5,)
    assert np.allclose(back["times"], np.arange(5) / 12.0) and back["fps"] == 12.0
    assert np.array_equal(back["faces"], seq.mesh.faces.numpy())
    skinned = linear_blend_skinning(
        *(torch.from_numpy(back[k]) for k in ("rest", "weights", "rotations", "translations"))
    ).numpy()
    assert np.abs(skinned - world(rig, seq)).max() < 1e-5
    # read_glb (and so convert, and rig itself) skins it at every keyframe; UVs, texture
    # and colors come back as the morph-target GLB's do
    base = read_glb(path)
    assert base.num_frames == 5 and base.fps == 12.0
    assert np.abs(base.frames.numpy() - world(rig, seq)).max() < 1e-5
    m = seq.mesh
    assert torch.allclose(base.mesh.uvs[base.mesh.uv_faces], m.uvs[m.uv_faces], atol=1e-6)
    assert torch.equal(base.mesh.texture, torch.round(m.texture * 255) / 255)
    assert torch.allclose(base.mesh.vertex_colors, m.vertex_colors, atol=1e-6)
    (report,) = khronos_validate([path])
    assert report["errors"] == 0 and report["warnings"] == 0, report["messages"]


def test_decomposed_rig_glb_validates_and_matches(tmp_path):
    scene = load_scene("flapping", 6)
    seq = MeshSequence(scene.mesh, scene.gt_frames, fps=12.0)
    rig = rig_sequence(seq, RigConfig(bones=4, **FAST))
    path = write_skinned_glb(seq, rig, tmp_path / "flapping.glb")
    back = read_skinned_glb(path)
    skinned = linear_blend_skinning(
        *(torch.from_numpy(back[k]) for k in ("rest", "weights", "rotations", "translations"))
    ).numpy()
    assert np.abs(skinned - world(rig, seq)).max() < 1e-5
    (report,) = khronos_validate([path])
    assert report["errors"] == 0 and report["warnings"] == 0, report["messages"]
    doc_rig = json.loads(
        path.read_bytes()[20 : 20 + int.from_bytes(path.read_bytes()[12:16], "little")]
    )
    assert doc_rig["skins"][0]["joints"] == list(range(1, 6))
    assert len(doc_rig["animations"][0]["channels"]) == 2 * 5  # translation + rotation per joint


@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_usd_skel_skins_to_the_rig_in_usd_core(tmp_path, suffix):
    from pxr import Usd, UsdSkel

    seq = twisting_cube(frames=4)
    rig = hand_made_rig(seq, bones=5, influences=3, seed=1)
    path = write_usd_skel(seq, rig, tmp_path / f"rig{suffix}")
    points = read_usd_skel(path)  # UsdSkel.Cache → SkinningQuery.ComputeSkinnedPoints
    assert points.shape == (4, seq.num_vertices, 3)
    assert np.abs(points - world(rig, seq)).max() < 1e-5
    stage = Usd.Stage.Open(str(path))
    assert stage.GetDefaultPrim().IsA(UsdSkel.Root)
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath("/Root/Skeleton"))
    assert list(skel.GetJointsAttr().Get())[:2] == ["root", "root/bone_00"]
    binding = UsdSkel.BindingAPI(stage.GetPrimAtPath("/Root/Mesh"))
    assert binding.GetJointWeightsPrimvar().GetElementSize() == 3
    assert stage.GetTimeCodesPerSecond() == 12.0 and stage.GetEndTimeCode() == 3
    # usd-core's own UsdSkel validators find nothing wrong
    from pxr import UsdValidation

    registry = UsdValidation.ValidationRegistry()
    skel_checks = [
        registry.GetOrLoadValidatorByName(m.name)
        for m in registry.GetAllValidatorMetadata()
        if m.name.startswith("usdSkelValidators:")
    ]
    assert len(skel_checks) >= 2
    assert list(UsdValidation.ValidationContext(skel_checks).Validate(stage)) == []
    base = read_usd(path)  # the rest mesh with its UVs and texture
    assert torch.allclose(base.mesh.uvs[base.mesh.uv_faces], seq.mesh.uvs[seq.mesh.uv_faces])
    assert base.mesh.texture is not None and (tmp_path / "rig_texture.png").is_file()


def test_write_all_writes_the_rigs_only_when_asked(tmp_path):
    scene = load_scene("flapping", 4)
    seq = MeshSequence(scene.mesh, scene.gt_frames, fps=8.0)
    assert "glb-skinned" not in ExportConfig().formats  # the default run writes no rig
    cfg = apply_overrides(
        ExportConfig(), ["formats=[glb,glb-skinned,usd-skel]", "rig.bones=3", "rig.iterations=10"]
    )
    cfg.check()
    paths = write_all(seq, tmp_path, formats=cfg.formats, rig=cfg.rig)
    assert {p.name for p in paths.values()} == {
        "animation.glb",
        "animation_skinned.glb",
        "animation_skel.usd",
    }
    summary = json.loads((tmp_path / "animation_rig.json").read_text())
    assert summary["bones"] == 3 and summary["error"]["max"] < 1e-3
    assert summary["outputs"] == {
        "glb-skinned": "animation_skinned.glb",
        "usd-skel": "animation_skel.usd",
    }
    assert (
        np.abs(read_usd_skel(paths["usd-skel"]) - scene.gt_frames.numpy()).max()
        < 1e-3 * summary["error"]["diagonal"]
    )


# ----------------------------------------------------------------------------- the command


def test_rig_command_from_a_run_directory(tmp_path, capsys):
    scene = load_scene("flapping", 5)
    run = tmp_path / "run"
    write_all(MeshSequence(scene.mesh, scene.gt_frames, fps=10.0), run, formats=("glb",))
    (run / "config.json").write_text("{}")
    out = tmp_path / "out dir" / "bird.glb"
    assert (
        main(
            [
                "rig",
                str(run),
                "--out",
                str(out),
                "--bones",
                "4",
                "--iterations",
                "10",
                "--threads",
                "1",
            ]
        )
        == 0
    )
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("rig: 4 bones (of 4 asked), 4 influences, 5 frames")
    assert lines[1].startswith("error: RMSE ") and "of the bounding-box diagonal" in lines[1]
    summary = json.loads((out.parent / "bird.json").read_text())  # named after OUT
    assert summary["bones"] == 4 and summary["error"]["rmse"] < 1e-3 and summary["frames"] == 5
    assert lines[2] == f"wrote {out} and {out.parent / 'bird.json'}"
    # a second rig into the same folder has its own report
    second = out.with_name("bird 2.glb")
    assert main(["rig", str(run), "--out", str(second), "--bones", "2", "--iterations", "5"]) == 0
    assert json.loads((out.parent / "bird 2.json").read_text())["bones"] == 2
    assert json.loads((out.parent / "bird.json").read_text()) == summary
    capsys.readouterr()
    back = read_skinned_glb(out)
    assert back["fps"] == 10.0 and back["rotations"].shape == (5, 5, 3, 3)
    # the same again needs --force; --json prints the report
    assert main(["rig", str(run), "--out", str(out), "--bones", "2", "--iterations", "5"]) == 2
    assert "exists" in capsys.readouterr().err
    usd = tmp_path / "bird.usda"
    assert (
        main(
            [
                "rig",
                str(run / "animation.glb"),
                "--out",
                str(usd),
                "--bones",
                "3",
                "--iterations",
                "5",
                "--json",
            ]
        )
        == 0
    )
    assert json.loads(capsys.readouterr().out)["bones"] == 3
    # an OBJ folder: frame 0 is the rest pose, so the rig reproduces it exactly
    frames = write_obj_sequence(MeshSequence(scene.mesh, scene.gt_frames), tmp_path / "frames")
    obj_out = tmp_path / "from obj" / "bird.usdc"
    assert main(["rig", str(frames), "--out", str(obj_out), "--bones", "3", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["error"]["max_per_frame"][0] < 1e-6 and summary["error"]["max"] < 1e-3
    assert np.abs(read_usd_skel(obj_out) - scene.gt_frames.numpy()).max() < 1e-5


def test_rig_command_bad_inputs_are_one_line(tmp_path, capsys):
    scene = load_scene("flapping", 3)
    seq = MeshSequence(scene.mesh, scene.gt_frames)
    frames = write_obj_sequence(seq, tmp_path / "frames")
    lines = (frames / "frame_0002.obj").read_text().splitlines()
    (frames / "frame_0002.obj").write_text("\n".join(lines[:-1]) + "\n")  # a face fewer
    single = write_glb(MeshSequence(scene.mesh, scene.gt_frames[:1]), tmp_path / "still.glb")
    (tmp_path / "emptyrun").mkdir()
    (tmp_path / "emptyrun" / "config.json").write_text("{}")
    cases = [
        ([str(frames)], "frames must share topology"),
        ([str(single)], "at least 2 frames"),
        ([str(single), "--bones", "0"], "bones=0 is out of range"),
        ([str(tmp_path / "emptyrun")], "a run directory with no animation.glb"),
        ([str(tmp_path / "missing.glb")], "no such file"),
    ]
    for args, message in cases:
        code = main(["rig", *args, "--out", str(tmp_path / "o.glb")])
        err = capsys.readouterr().err
        assert code == 2 and message in err and err.count("\n") == 1, (args, err)
    assert main(["rig", str(single), "--out", str(tmp_path / "o.fbx")]) == 2
    assert "the rig is written as .glb" in capsys.readouterr().err
    assert not (tmp_path / "o.glb").exists()
