"""Loops and clips in the exports: a looping clip ends with frame 0 again (GLB, skinned GLB,
USD, UsdSkel) and previews without a seam frame; several named clips of one mesh make one
GLB with one animation per clip, one USD per clip, one rig for all of them."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from test_export_formats import assert_same_sequence, khronos_validate, twisting_cube
from test_export_rig import FAST, hand_made_rig, world
from textmesh4d.dynamic.scenes import load_scene
from textmesh4d.errors import ExportError
from textmesh4d.export import MeshSequence, read_glb, read_usd, write_all, write_glb, write_usd
from textmesh4d.export.clips import MeshClips, unique_clip_names
from textmesh4d.export.convert import read_clips
from textmesh4d.export.gltf import read_glb_clips
from textmesh4d.export.gltf_core import _Glb
from textmesh4d.export.gltf_skin import read_skinned_glb, write_skinned_glb
from textmesh4d.export.rig import RigConfig
from textmesh4d.export.usd_skel import read_usd_skel, usd_skel_clips, write_usd_skel
from textmesh4d.geometry.mesh import Mesh
from textmesh4d.geometry.skinning import linear_blend_skinning


def looping(seq: MeshSequence) -> MeshSequence:
    return MeshSequence(seq.mesh, seq.frames, seq.fps, seq.normals, loop=True)


def bending(base: MeshSequence, frames: int = 4) -> MeshSequence:
    """Another motion of ``base``'s mesh: a bend about X growing with height."""
    v = base.mesh.vertices
    out = []
    for i in range(frames):
        a = 0.5 * math.sin(2 * math.pi * i / frames) * (v[:, 1] + 0.5)
        c, s = torch.cos(a), torch.sin(a)
        out.append(torch.stack([v[:, 0], c * v[:, 1] - s * v[:, 2], s * v[:, 1] + c * v[:, 2]], 1))
    return MeshSequence(base.mesh, torch.stack(out), fps=8.0, loop=True)


def two_clips() -> MeshClips:
    twist = twisting_cube(frames=5)
    return MeshClips({"twist": twist, "bend": bending(twist)})


# ----------------------------------------------------------------------------- loops


def test_looping_glb_ends_with_frame_0_and_reads_back(tmp_path):
    seq = looping(twisting_cube(frames=5))
    path = write_glb(seq, tmp_path / "loop.glb")
    glb = _Glb(path)
    sampler = glb.doc["animations"][0]["samplers"][0]
    times = glb.accessor(sampler["input"]).reshape(-1)
    weights = glb.accessor(sampler["output"]).reshape(len(times), -1)
    assert np.allclose(times, np.arange(6) / 12.0)  # key L at L / fps
    assert np.array_equal(weights[-1], weights[0]) and weights[0, 0] == 1.0
    back = read_glb(path)
    assert back.loop and back.num_frames == 5
    assert_same_sequence(back, seq)
    (report,) = khronos_validate([path])
    assert report["errors"] == 0 and report["warnings"] == 0, report["messages"]


def test_looping_skinned_glb_and_usd_skel_end_with_frame_0(tmp_path):
    seq = looping(twisting_cube(frames=4))
    rig = hand_made_rig(seq, bones=5, influences=3)
    path = write_skinned_glb(seq, rig, tmp_path / "rig.glb")
    glb = _Glb(path)
    anim = glb.doc["animations"][0]
    for sampler in anim["samplers"]:
        out = glb.accessor(sampler["output"])
        assert len(out) == 5
        assert np.allclose(out[-1], out[0], atol=1e-7) or np.allclose(out[-1], -out[0], atol=1e-7)
    back = read_skinned_glb(path)
    assert back["loop"] and back["rotations"].shape[0] == 4
    skinned = linear_blend_skinning(
        *(torch.from_numpy(back[k]) for k in ("rest", "weights", "rotations", "translations"))
    ).numpy()
    assert np.abs(skinned - world(rig, seq)).max() < 1e-5
    assert read_glb(path).loop
    (report,) = khronos_validate([path])
    assert report["errors"] == 0 and report["warnings"] == 0, report["messages"]

    from pxr import Usd

    usd = write_usd_skel(seq, rig, tmp_path / "rig.usda")
    stage = Usd.Stage.Open(str(usd))
    assert stage.GetEndTimeCode() == 4
    points = read_usd_skel(usd)  # the repeated time code dropped
    assert points.shape[0] == 4 and np.abs(points - world(rig, seq)).max() < 1e-5


def test_looping_usd_repeats_frame_0_at_time_L(tmp_path):
    from pxr import Usd, UsdGeom

    seq = looping(twisting_cube(frames=5))
    path = write_usd(seq, tmp_path / "loop.usda")
    stage = Usd.Stage.Open(str(path))
    assert stage.GetStartTimeCode() == 0 and stage.GetEndTimeCode() == 5
    points = UsdGeom.Mesh(stage.GetPrimAtPath("/Root/Mesh")).GetPointsAttr()
    assert points.GetTimeSamples() == [0, 1, 2, 3, 4, 5]
    assert np.array_equal(np.array(points.Get(5)), np.array(points.Get(0)))
    back = read_usd(path)
    assert back.loop and back.num_frames == 5
    assert_same_sequence(back, seq)
    # a clip that does not loop keeps today's layout: time codes 0 … L−1, no loop flag
    plain = read_usd(write_usd(twisting_cube(frames=5), tmp_path / "plain.usda"))
    assert not plain.loop and plain.num_frames == 5


def test_looping_gif_has_no_seam_frame_and_loops(tmp_path):
    from PIL import Image

    from textmesh4d.export import PreviewConfig, write_videos

    seq = looping(twisting_cube(frames=5))
    (gif,) = write_videos(seq, [tmp_path / "a.gif"], config=PreviewConfig(resolution=32))
    with Image.open(gif) as img:
        assert img.n_frames == 5  # frame 0 is not shown twice at the seam
        assert img.info.get("loop") == 0  # loop forever


# ----------------------------------------------------------------------------- clips


def test_clips_need_one_mesh_and_distinct_valid_names():
    twist = twisting_cube(frames=3)
    other = Mesh(twist.mesh.vertices * 2, twist.mesh.faces)
    with pytest.raises(ExportError, match="another mesh"):
        MeshClips({"a": twist, "b": MeshSequence(other, twist.frames)})
    # an equal copy of the mesh is the same mesh
    copy = twisting_cube(frames=2)
    assert MeshClips({"a": twist, "b": copy}).names == ["a", "b"]
    with pytest.raises(ExportError, match="used twice"):
        MeshClips([("walk", twist), ("Walk", twist)])
    for bad in ("", "1st", "a b", "skel"):
        with pytest.raises(ExportError, match="clip"):
            MeshClips({bad: twist})
    with pytest.raises(ExportError, match="at least one"):
        MeshClips({})
    assert [n for n, _ in unique_clip_names([("Take 001", twist), ("Take_001", twist)])] == [
        "Take_001",
        "Take_001_2",
    ]


def test_one_glb_with_an_animation_per_clip(tmp_path):
    clips = two_clips()
    path = write_glb(clips, tmp_path / "clips.glb")
    glb = _Glb(path)
    doc = glb.doc
    assert [a["name"] for a in doc["animations"]] == ["twist", "bend"]
    names = doc["meshes"][0]["extras"]["targetNames"]
    assert names[:2] == ["twist_0000", "twist_0001"] and names[5] == "bend_0000"
    assert len(doc["meshes"][0]["primitives"][0]["targets"]) == 5 + 4
    # each animation drives its own targets: the other clip's weights stay 0
    bend = doc["animations"][1]["samplers"][0]
    w = glb.accessor(bend["output"]).reshape(5, 9)  # 4 frames + the loop's frame 0
    assert np.all(w[:, :5] == 0) and np.array_equal(w[:, 5:], np.eye(4)[[0, 1, 2, 3, 0]])
    back = read_glb_clips(path)
    assert back.names == ["twist", "bend"]
    assert_same_sequence(back["twist"], clips["twist"])
    assert_same_sequence(back["bend"], clips["bend"])
    assert back["bend"].loop and not back["twist"].loop and back["bend"].fps == 8.0
    assert read_glb(path).num_frames == 5  # the first clip
    (report,) = khronos_validate([path])
    assert report["errors"] == 0 and report["warnings"] == 0, report["messages"]


def test_write_all_with_clips_names_the_files(tmp_path):
    clips = two_clips()
    paths = write_all(clips, tmp_path, formats=["glb", "usd", "obj"])
    assert {k: p.name for k, p in paths.items()} == {
        "glb": "animation.glb",
        "usd:twist": "animation_twist.usd",
        "usd:bend": "animation_bend.usd",
        "obj:twist": "animation_twist_obj",
        "obj:bend": "animation_bend_obj",
    }
    for name in clips:
        assert_same_sequence(read_usd(paths[f"usd:{name}"]), clips[name])
    assert read_clips(paths["glb"]).names == ["twist", "bend"]
    # one clip: today's names, its animation named after it
    one = write_all(MeshClips({"walk": clips["twist"]}), tmp_path / "one", formats=["glb", "usd"])
    assert {p.name for p in one.values()} == {"animation.glb", "animation.usd"}
    assert _Glb(one["glb"]).doc["animations"][0]["name"] == "walk"


def test_one_rig_for_all_clips_with_an_animation_each(tmp_path):
    clips = two_clips()
    every = MeshSequence(clips.mesh, torch.cat([s.frames for s in clips.clips.values()]), 12.0)
    rig = hand_made_rig(every, bones=5, influences=3, seed=2)
    rig.clip_frames = {"twist": 5, "bend": 4}
    glb = write_skinned_glb(clips, rig, tmp_path / "rig.glb")
    doc = _Glb(glb).doc
    assert len(doc["skins"]) == 1 and [a["name"] for a in doc["animations"]] == ["twist", "bend"]
    back = read_glb_clips(glb)
    want = world(rig, clips.first)
    assert np.abs(back["twist"].frames.numpy() - want[:5]).max() < 1e-5
    assert np.abs(back["bend"].frames.numpy() - want[5:]).max() < 1e-5 and back["bend"].loop
    (report,) = khronos_validate([glb])
    assert report["errors"] == 0 and report["warnings"] == 0, report["messages"]

    usd = write_usd_skel(clips, rig, tmp_path / "rig.usda")
    assert usd_skel_clips(usd) == ["twist", "bend"]
    assert np.abs(read_usd_skel(usd) - want[:5]).max() < 1e-5  # the bound animation
    assert np.abs(read_usd_skel(usd, "bend") - want[5:]).max() < 1e-5
    with pytest.raises(ExportError, match="frames"):
        write_skinned_glb(MeshClips({"twist": clips["twist"]}), rig, tmp_path / "x.glb")


def test_rig_clips_decomposes_all_frames_and_reports_each_clip(tmp_path):
    scene = load_scene("flapping", 6)
    flap = MeshSequence(scene.mesh, scene.gt_frames, fps=12.0)
    slow = MeshSequence(scene.mesh, scene.gt_frames[::2].clone(), fps=12.0, loop=True)
    clips = MeshClips({"flap": flap, "slow": slow})
    paths = write_all(
        clips, tmp_path, formats=["glb", "glb-skinned"], rig=RigConfig(bones=4, **FAST)
    )
    summary = json.loads((tmp_path / "animation_rig.json").read_text())
    assert summary["frames"] == 6 + 3 and set(summary["clips"]) == {"flap", "slow"}
    back = read_glb_clips(paths["glb-skinned"])
    diagonal = summary["error"]["diagonal"]
    for name, seq in clips.items():
        err = np.linalg.norm(back[name].frames.double().numpy() - seq.frames.numpy(), axis=-1)
        assert summary["clips"][name]["frames"] == seq.num_frames
        # the file's error per clip is the reported one (float32 storage aside)
        assert err.max() / diagonal == pytest.approx(summary["clips"][name]["max"], abs=1e-5)
    worst = max(c["max"] for c in summary["clips"].values())
    assert worst == pytest.approx(summary["error"]["max"])


def test_rig_command_on_a_run_directory_with_clips(tmp_path, capsys):
    from textmesh4d.cli import main

    scene = load_scene("flapping", 5)
    flap = MeshSequence(scene.mesh, scene.gt_frames, fps=10.0)
    back_and_forth = MeshSequence(scene.mesh, scene.gt_frames.flip(0)[1:].clone(), fps=10.0)
    run = tmp_path / "run"
    write_all(MeshClips({"flap": flap, "back": back_and_forth}), run, formats=("glb",))
    (run / "config.json").write_text("{}")
    out = tmp_path / "bird.glb"
    args = ["rig", str(run), "--out", str(out), "--bones", "4", "--iterations", "10"]
    assert main([*args, "--threads", "1", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 9 and list(summary["clips"]) == ["flap", "back"]
    assert [c["frames"] for c in summary["clips"].values()] == [5, 4]
    clips = read_glb_clips(out)
    assert clips.names == ["flap", "back"] and clips["back"].num_frames == 4
    diagonal = summary["error"]["diagonal"]
    err = np.abs(clips["back"].frames.double().numpy() - back_and_forth.frames.numpy()).max()
    assert err <= (summary["clips"]["back"]["max"] + 1e-5) * diagonal


def test_convert_keeps_the_clips_in_a_glb_and_takes_the_first_elsewhere(tmp_path):
    from textmesh4d.export import convert_sequence

    clips = two_clips()
    src = write_glb(clips, tmp_path / "clips.glb")
    back = read_glb_clips(convert_sequence(src, tmp_path / "copy.glb", fps=6.0))
    assert back.names == ["twist", "bend"] and back["bend"].loop
    assert back["twist"].fps == 6.0 and back["bend"].fps == 6.0
    assert torch.allclose(back["bend"].frames, read_glb_clips(src)["bend"].frames)
    with pytest.warns(UserWarning, match="writing 'twist', not bend"):
        usd = convert_sequence(src, tmp_path / "first.usda")
    assert_same_sequence(read_usd(usd), clips["twist"])


def test_rig_command_on_a_run_with_a_usd_per_clip(tmp_path, capsys):
    from textmesh4d.cli import main

    scene = load_scene("flapping", 4)
    clips = MeshClips(
        {
            "flap": MeshSequence(scene.mesh, scene.gt_frames, fps=10.0),
            "back": MeshSequence(scene.mesh, scene.gt_frames.flip(0).clone(), fps=10.0),
        }
    )
    run = tmp_path / "run"
    write_all(clips, run, formats=("usd",))  # no GLB: the rig reads each clip's USD
    (run / "config.json").write_text(json.dumps({"clips": [{"name": "flap"}, {"name": "back"}]}))
    out = tmp_path / "bird.usda"
    args = ["rig", str(run), "--out", str(out), "--bones", "3", "--iterations", "8"]
    assert main([*args, "--threads", "1", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert list(summary["clips"]) == ["flap", "back"] and summary["frames"] == 8
    assert usd_skel_clips(out) == ["flap", "back"]
    back = read_usd_skel(out, "back")
    err = np.linalg.norm(back - clips["back"].frames.numpy(), axis=-1).max()
    assert err <= (summary["clips"]["back"]["max"] + 1e-5) * summary["error"]["diagonal"]
