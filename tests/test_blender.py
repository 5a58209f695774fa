"""Blender as the checker: every format we write (morph and skinned GLB, USD, FBX, Alembic)
imported back with Blender's own importers, the evaluated world-space vertices of every frame
compared with the sequence; the FBX/ABC exports, `convert`, `blender check`, and the one-line
errors when Blender is missing or is not one."""

from __future__ import annotations

import json
import os
import stat
import struct
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from test_export_formats import khronos_validate, twisting_cube
from textmesh4d.cli import main
from textmesh4d.config import validate
from textmesh4d.errors import BlenderError, BlenderNotFoundError
from textmesh4d.export import write_all
from textmesh4d.export.blender import ENV, blender_exports, find_blender, run_jobs, sidecar_dir
from textmesh4d.export.rig import RigConfig
from textmesh4d.pipeline import ExportConfig

# one worker runs them all, so the files are written and sampled in Blender once
pytestmark = pytest.mark.xdist_group("blender")

MORPH_TOLERANCE = 1e-5
"""Morph and cache formats: worst vertex error as a fraction of the bounding-box diagonal
(float32 storage gives ~1e-7 of it)."""
SKIN_MARGIN = 5e-4
"""Skinned formats: the rig's own worst error plus this fraction of the diagonal (Blender's
float32 skinning and the bones' re-orientation on import)."""


@pytest.fixture(scope="module")
def blender():
    try:
        return find_blender()
    except BlenderNotFoundError as exc:
        pytest.fail(f"{exc} (make test creates the sidecar)")


def glb_animations(path: Path) -> list[str]:
    """The names of a GLB's animations, from its JSON chunk."""
    data = path.read_bytes()
    (length,) = struct.unpack("<I", data[12:16])
    return [a.get("name", "") for a in json.loads(data[20 : 20 + length]).get("animations", [])]


def match(got: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, float]:
    """Map Blender's vertices (L,G,3) to the sequence's (L,V,3) by whole trajectories (seam
    copies of a vertex share theirs); the map (G,) and the worst distance over all frames."""
    length = ref.shape[0]
    assert got.shape[0] == length, f"{got.shape[0]} frames, expected {length}"
    feats = [a.transpose(1, 0, 2).reshape(a.shape[1], -1) for a in (got, ref)]
    _, index = cKDTree(feats[1]).query(feats[0])
    assert set(index.tolist()) == set(range(ref.shape[1])), "a vertex of the sequence is missing"
    return index, float(np.linalg.norm(got - ref[:, index], axis=-1).max())


def corners(faces: np.ndarray, uvs: np.ndarray, uv_faces: np.ndarray) -> set:
    """Every triangle corner as (vertex, u, v), UVs rounded to float32 precision."""
    uv = np.round(uvs[uv_faces.reshape(-1)], 5)
    return {(int(v), float(a), float(b)) for v, (a, b) in zip(faces.reshape(-1), uv)}


@pytest.fixture(scope="module")
def written(tmp_path_factory, blender):
    """The twisting cube (texture, vertex colors, a normalization offset) in every format,
    the FBX twice (armature from the rig; shape keys through `convert`), all sampled in
    Blender in one process."""
    folder = tmp_path_factory.mktemp("blender") / "out dir é"
    seq = twisting_cube(6)
    formats = ("glb", "usd", "glb-skinned", "fbx", "abc")
    rig_config = RigConfig(bones=4, iterations=10, threads=1)
    paths = write_all(seq, folder, formats=formats, rig=rig_config)
    rig = json.loads((folder / "animation_rig.json").read_text())
    morph_fbx = folder / "morph.fbx"
    assert main(["convert", str(paths["glb"]), str(morph_fbx)]) == 0
    usd_abc = folder / "from usd.abc"  # any readable 4D mesh goes to Blender as a morph GLB
    assert main(["convert", str(paths["usd"]), str(usd_abc)]) == 0
    files = {**paths, "fbx-morph": morph_fbx, "abc-from-usd": usd_abc}
    jobs = [
        {"op": "sample", "src": str(files[k]), "fps": seq.fps, "out": str(folder / f"{k}.npz")}
        for k in ("glb", "glb-skinned", "usd", "fbx", "fbx-morph", "abc", "abc-from-usd")
    ]
    results = run_jobs(jobs, blender)
    samples = {job["src"]: (res, np.load(job["out"])) for job, res in zip(jobs, results)}
    return seq, files, rig, {k: samples[str(p)] for k, p in files.items() if str(p) in samples}


@pytest.mark.parametrize("fmt", ["glb", "usd", "fbx-morph", "abc", "abc-from-usd"])
def test_morph_and_cache_formats_give_every_frame(written, fmt):
    seq, files, _, samples = written
    ref = seq.world_frames().numpy()
    lo, hi = ref.reshape(-1, 3).min(0), ref.reshape(-1, 3).max(0)
    diagonal = float(np.linalg.norm(hi - lo))
    report, arrays = samples[fmt]
    assert len(report["clips"]) == 1
    clip = report["clips"][0]
    assert clip["frames"] == seq.num_frames
    index, worst = match(arrays[clip["key"]], ref)
    assert worst <= MORPH_TOLERANCE * diagonal, f"{fmt}: {worst / diagonal:.3g} of the diagonal"
    # the UVs: every Blender corner is one of the mesh's (vertex, uv) corners and all are there
    mesh = seq.mesh
    ours = corners(mesh.faces.numpy(), mesh.uvs.numpy(), mesh.uv_faces.numpy())
    loops = index[arrays["loops"].reshape(-1)]
    theirs = {(int(v), *map(float, np.round(uv, 5))) for v, uv in zip(loops, arrays["uv"])}
    assert theirs == ours
    if fmt in ("glb", "fbx-morph"):
        assert report["motion"] == "shape keys"
        assert report["fps"] == pytest.approx(seq.fps)  # the file's own rate
        name = glb_animations(files["glb"])[0]
        assert clip["action"].split("|")[-1] == name  # FBX's take is Key|<name>
        assert [tuple(s) for s in report["images"]] == [tuple(mesh.texture.shape[1::-1])]
        assert len(report["color_attributes"]) == 1  # the vertex colors
    else:
        assert report["motion"] == "cache"


@pytest.mark.parametrize("fmt", ["glb-skinned", "fbx"])
def test_skinned_formats_within_the_rigs_error(written, fmt):
    seq, files, rig, samples = written
    report, arrays = samples[fmt]
    assert report["motion"] == "armature"
    # a weighted vertex group per bone (the skinned GLB also has its root joint, unweighted)
    assert report["weighted_groups"] == rig["bones"]
    assert report["fps"] == pytest.approx(seq.fps)
    (clip,) = report["clips"]
    assert clip["frames"] == seq.num_frames
    assert clip["action"].split("|")[-1] == glb_animations(files["glb-skinned"])[0]
    _, worst = match(arrays[clip["key"]], seq.world_frames().numpy())
    diagonal = rig["error"]["diagonal"]
    bound = (rig["error"]["max"] + SKIN_MARGIN) * diagonal
    assert worst <= bound, f"{fmt}: {worst / diagonal:.4g} vs the rig's {rig['error']['max']:.4g}"
    if fmt == "fbx":
        assert [tuple(s) for s in report["images"]] == [tuple(seq.mesh.texture.shape[1::-1])]
        assert len(report["color_attributes"]) == 1


def with_reversed_clip(src: Path, dst: Path, name: str = "reverse") -> Path:
    """``src`` with a second animation ``name``: every sampler of the first with its keyframe
    values in reverse order (a second clip playing the frames backwards)."""
    data = src.read_bytes()
    (json_length,) = struct.unpack("<I", data[12:16])
    doc = json.loads(data[20 : 20 + json_length])
    blob = bytearray(data[28 + json_length :])
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}
    samplers = []
    for sampler in doc["animations"][0]["samplers"]:
        acc = doc["accessors"][sampler["output"]]
        start = doc["bufferViews"][acc["bufferView"]].get("byteOffset", 0) + acc.get(
            "byteOffset", 0
        )
        values = np.frombuffer(bytes(blob), np.float32, acc["count"] * width[acc["type"]], start)
        keys = doc["accessors"][sampler["input"]]["count"]
        reversed_bytes = values.reshape(keys, -1)[::-1].tobytes()
        doc["bufferViews"].append(
            {"buffer": 0, "byteOffset": len(blob), "byteLength": len(reversed_bytes)}
        )
        blob += reversed_bytes
        doc["accessors"].append(
            {"bufferView": len(doc["bufferViews"]) - 1}
            | {k: v for k, v in acc.items() if k in ("componentType", "count", "type")}
        )
        samplers.append({**sampler, "output": len(doc["accessors"]) - 1})
    channels = doc["animations"][0]["channels"]
    doc["animations"].append({"name": name, "samplers": samplers, "channels": channels})
    doc["buffers"][0]["byteLength"] = len(blob)
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text
    chunks += struct.pack("<II", len(blob), 0x004E4942) + bytes(blob)
    dst.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks)
    return dst


def test_two_clips_make_two_takes_and_two_caches(tmp_path, blender, written):
    """A GLB with two animations (the frames, and the frames backwards): the shape-key FBX
    and the rig's FBX have a take per clip, the Alembic a file per clip, each giving its
    clip's frames in Blender, named after it."""
    seq, files, rig, _ = written
    morph = with_reversed_clip(files["glb"], tmp_path / "two.glb")
    skinned = with_reversed_clip(files["glb-skinned"], tmp_path / "two_skinned.glb")
    assert [r["errors"] for r in khronos_validate([morph, skinned])] == [0, 0]
    pairs = [(morph, tmp_path / "two.fbx"), (skinned, tmp_path / "rig.fbx")]
    pairs.append((morph, tmp_path / "two.abc"))
    written_files = blender_exports(pairs, blender=blender)
    caches = [tmp_path / "two_animation.abc", tmp_path / "two_reverse.abc"]
    assert written_files == [[tmp_path / "two.fbx"], [tmp_path / "rig.fbx"], caches]
    sources = [morph, skinned, tmp_path / "two.fbx", tmp_path / "rig.fbx", *caches]
    jobs = [
        {"op": "sample", "src": str(p), "fps": seq.fps, "out": str(tmp_path / f"{i}.npz")}
        for i, p in enumerate(sources)
    ]
    reports = run_jobs(jobs, blender)
    ref = seq.world_frames().numpy()
    expected = {"animation": ref, "reverse": ref[::-1]}
    diagonal = rig["error"]["diagonal"]
    for source, job, report in zip(sources, jobs, reports):
        arrays = np.load(job["out"])
        skin = "skinned" in source.name or source.name == "rig.fbx"
        bound = (rig["error"]["max"] + SKIN_MARGIN if skin else MORPH_TOLERANCE) * diagonal
        if source.suffix == ".abc":
            (clip,) = report["clips"]
            names = [source.stem.removeprefix("two_")]
        else:
            names = [c["name"] for c in report["clips"]]
            assert sorted(names) == ["animation", "reverse"], source
        for name, clip in zip(names, report["clips"]):
            assert clip["frames"] == seq.num_frames
            _, worst = match(arrays[clip["key"]], expected[name])
            assert worst <= bound, (source.name, name, worst / diagonal)


def test_clips_of_write_all_give_one_fbx_with_a_take_each_and_a_cache_each(tmp_path, blender):
    """write_all of two named clips (the twist, and the twist backwards as a loop) with a
    rig: the morph GLB holds both, the FBX (the rig's armature) a take per clip, the
    Alembic a file per clip (``animation_<clip>.abc``); Blender gives each clip's frames,
    the loop's with frame 0 again at its end (the keyframe players loop on)."""
    from textmesh4d.export import MeshSequence
    from textmesh4d.export.clips import MeshClips

    seq = twisting_cube(6)
    back = MeshSequence(seq.mesh, seq.frames.flip(0), seq.fps, loop=True)
    clips = MeshClips({"twist": seq, "back": back})
    formats = ("glb", "glb-skinned", "fbx", "abc")
    paths = write_all(clips, tmp_path, formats=formats, rig=RigConfig(bones=4, threads=1))
    caches = {c: tmp_path / f"animation_{c}.abc" for c in ("twist", "back")}
    assert paths["fbx"] == tmp_path / "animation.fbx" and paths["fbx"].is_file()
    assert {k: paths[f"abc:{k}"] for k in caches} == caches
    assert all(p.is_file() for p in caches.values())
    assert not (tmp_path / "animation.abc").exists()
    assert glb_animations(paths["glb"]) == ["twist", "back"]
    rig = json.loads((tmp_path / "animation_rig.json").read_text())
    sources = [paths["fbx"], *caches.values()]
    jobs = [
        {"op": "sample", "src": str(p), "fps": seq.fps, "out": str(tmp_path / f"{i}.npz")}
        for i, p in enumerate(sources)
    ]
    reports = run_jobs(jobs, blender)
    ref = seq.world_frames().numpy()
    backwards = back.world_frames().numpy()
    expected = {"twist": ref, "back": np.concatenate([backwards, backwards[:1]])}
    diagonal = rig["error"]["diagonal"]
    fbx_names = sorted(c["name"] for c in reports[0]["clips"])
    assert fbx_names == ["back", "twist"]
    for source, job, report in zip(sources, jobs, reports):
        arrays = np.load(job["out"])
        skin = source.suffix == ".fbx"
        bound = (rig["error"]["max"] + SKIN_MARGIN if skin else MORPH_TOLERANCE) * diagonal
        names = [c["name"] for c in report["clips"]]
        if source.suffix == ".abc":
            names = [source.stem.removeprefix("animation_")]
        for name, clip in zip(names, report["clips"]):
            assert clip["frames"] == expected[name].shape[0], (source.name, name)
            _, worst = match(arrays[clip["key"]], expected[name])
            assert worst <= bound, (source.name, name, worst / diagonal)


def test_fps_sets_the_output_rate(tmp_path, blender, written):
    """`convert --fps` keeps the frames and changes their rate: Alembic at 24 fps of a 12 fps
    GLB samples at 24 fps into the same six frames."""
    seq, files, _, _ = written
    out = tmp_path / "fast.abc"
    assert main(["convert", str(files["glb"]), str(out), "--fps", "24"]) == 0
    job = {"op": "sample", "src": str(out), "fps": 24.0, "out": str(tmp_path / "s.npz")}
    (report,) = run_jobs([job], blender)
    _, worst = match(np.load(job["out"])["clip0"], seq.world_frames().numpy())
    assert report["clips"][0]["frames"] == seq.num_frames and worst < 1e-4


def fake_blender(tmp_path: Path, sidecar: Path) -> Path:
    """A stand-in for a Blender executable: answers --version as Blender does and runs
    `-b --factory-startup --python SCRIPT -- ARGS` with a Python that imports bpy."""
    script = tmp_path / "blender"
    script.write_text(
        "#!/bin/sh\n"
        'if [ "$1" = --version ]; then echo "Blender 5.0.1"; exit 0; fi\n'
        '[ "$1 $2 $3" = "-b --factory-startup --python" ] || exit 3\n'
        f'script="$4"; shift 4; exec "{sidecar}" "$script" "$@"\n'
    )
    script.chmod(script.stat().st_mode | stat.S_IEXEC)
    return script


def test_a_blender_executable_runs_the_child(tmp_path, blender, written, capsys):
    exe = fake_blender(tmp_path, blender.path)
    found = find_blender(exe)
    assert (found.kind, found.version, found.source) == ("blender", "5.0.1", "--blender")
    seq, files, _, _ = written
    out = tmp_path / "anim.fbx"
    assert main(["convert", str(files["glb"]), str(out), "--blender", str(exe)]) == 0
    assert out.read_bytes()[:18] == b"Kaydara FBX Binary"
    assert main(["blender", "check", "--blender", str(exe)]) == 0
    assert "Blender 5.0.1 (Blender)" in capsys.readouterr().out


def test_blender_check_says_what_and_how(blender, capsys):
    assert main(["blender", "check"]) == 0
    line = capsys.readouterr().out.strip()
    assert line == (
        f"Blender {blender.version} (Python with bpy) at {blender.path}, found by {blender.source}"
    )


def test_blender_install_skips_a_working_sidecar(blender, capsys):
    if blender.source != "sidecar":
        pytest.skip(f"Blender comes from {blender.source}, not the sidecar")
    marker = sidecar_dir() / ".installed"
    before = marker.stat().st_mtime_ns
    assert main(["blender", "install"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == [
        f"sidecar: {sidecar_dir()}",
        f"Blender {blender.version} (Python with bpy) at {blender.path}, found by sidecar",
    ]
    assert marker.stat().st_mtime_ns == before  # nothing was installed again


# ----------------------------------------------------------------------------- bad input


@pytest.fixture
def no_blender(monkeypatch, tmp_path):
    monkeypatch.delenv(ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "empty cache"))


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_fbx_without_blender_is_one_line_before_any_work(no_blender, tmp_path, capsys):
    with pytest.raises(BlenderNotFoundError, match="TEXTMESH4D_BLENDER.*blender install"):
        write_all(twisting_cube(3), tmp_path / "out", formats=("glb", "fbx"))
    assert not (tmp_path / "out").exists()  # nothing written
    with pytest.raises(BlenderNotFoundError, match="--blender PATH"):
        validate(ExportConfig(formats=("glb", "abc")))  # a run stops at its config
    validate(ExportConfig(formats=("glb",)))  # no Blender needed without fbx/abc
    run = tmp_path / "run"
    args = ["generate", "a flag", "--preset", "cpu-tiny", "--out", str(run)]
    assert main([*args, "--set", "export.formats=glb,fbx"]) == 2
    assert "textmesh4d blender install" in one_error_line(capsys) and not run.exists()
    src = tmp_path / "a.glb"
    write_all(twisting_cube(3), tmp_path, formats=("glb",), stem="a")
    assert main(["convert", str(src), str(tmp_path / "a.fbx")]) == 2
    line = one_error_line(capsys)
    assert "TEXTMESH4D_BLENDER" in line and "textmesh4d blender install" in line
    assert not (tmp_path / "a.fbx").exists()


@pytest.mark.parametrize("what", ["shell script", "python without bpy", "missing"])
def test_a_blender_that_is_not_one_is_one_line(what, monkeypatch, tmp_path, capsys):
    if what == "shell script":
        path = tmp_path / "not blender"
        path.write_text("#!/bin/sh\necho hello\n")
        path.chmod(0o755)
    elif what == "python without bpy":
        path = Path(os.sys.executable)  # the project's own Python: it has no bpy
    else:
        path = tmp_path / "nowhere" / "blender"
    monkeypatch.setenv(ENV, str(path))
    assert main(["blender", "check"]) == 2
    line = one_error_line(capsys)
    assert line.startswith(f"error: {ENV} {path}:") and "blender install" in line


@pytest.mark.parametrize("command", ["generate", "demo"])
def test_blender_option_of_a_run_is_checked_before_any_work(command, tmp_path, capsys):
    """`--blender PATH` on a run sets export.blender; one that is not a Blender stops the
    run before its folder exists, and a working one is recorded in the resolved config."""
    run = tmp_path / "run"
    args = ["generate", "a flag", "--preset", "cpu-tiny"] if command == "generate" else ["demo"]
    args += ["--out", str(run), "--set", "export.formats=glb,fbx"]
    assert main([*args, "--blender", "/bin/true"]) == 2
    line = one_error_line(capsys)
    assert line.startswith("error: --blender /bin/true: ") and "blender install" in line
    assert not run.exists()
    if command == "demo":  # the small one runs through
        good = find_blender()
        demo = [*args, "--blender", str(good.path), "--steps", "1", "--frames", "3", "--quiet"]
        assert main(demo) == 0
        assert json.loads((run / "config.json").read_text())["export"]["blender"] == str(good.path)
        assert (run / "animation.fbx").is_file()


def test_a_folder_that_refuses_writes_is_the_storage_line(tmp_path, blender, monkeypatch):
    """fbx/abc into a folder that refuses the temporary folder (injected at the seam:
    tests run as root, where permissions do not stop writes): StorageError, one line."""
    import errno
    import tempfile

    from textmesh4d.errors import StorageError

    glb = write_all(twisting_cube(3), tmp_path, formats=("glb",))["glb"]

    def refused(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(tempfile, "mkdtemp", refused)
    out = tmp_path / "out" / "a.fbx"
    with pytest.raises(StorageError) as info:
        blender_exports([(glb, out)], blender=blender)
    assert str(info.value) == f"cannot write {out}: permission denied"
    assert not out.exists()


def test_a_child_error_comes_back_as_one_line(tmp_path, blender, capsys):
    bad = tmp_path / "bad.glb"
    bad.write_text("not a glb")
    with pytest.raises(BlenderError, match="bad.glb: not a binary glTF file"):
        run_jobs([{"op": "export", "src": str(bad), "format": "fbx", "out": "x.fbx"}], blender)
    assert main(["convert", str(bad), str(tmp_path / "bad.fbx")]) == 2
    assert "not a binary glTF file" in one_error_line(capsys)
