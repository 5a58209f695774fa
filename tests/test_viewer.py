"""The viewer: what the local server serves (and refuses), and the page end to end in headless
Chromium: it loads the GLB without console errors and the frame slider changes the picture."""

from __future__ import annotations

import contextlib
import io
import json
import math
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from textmesh4d.errors import ExportError
from textmesh4d.export import MeshSequence, serve, write_glb
from textmesh4d.geometry.mesh import Mesh
from textmesh4d.geometry.primitives import grid_uv

CHROMIUM = Path("/usr/bin/chromium")
# Headless Chromium has no GPU here: WebGL runs on SwiftShader through ANGLE. --no-sandbox
# because the tests may run as root (in containers and CI).
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox"]
NEEDS_CHROMIUM = pytest.mark.skipif(
    not CHROMIUM.exists(), reason="needs headless Chromium at /usr/bin/chromium (make browser)"
)
"""The skip of the tests that drive the browser."""


def waving_flag(frames: int = 8) -> MeshSequence:
    v, f, uvs, uv_faces = grid_uv(8, 6)
    r, c = torch.meshgrid(torch.arange(32), torch.arange(32), indexing="ij")
    tex = (((r // 4) + (c // 4)) % 2).float()[..., None].repeat(1, 1, 3) * 0.8 + 0.1
    out = [
        torch.stack(
            [v[:, 0], v[:, 1], 0.4 * torch.sin(2.5 * v[:, 0] + 2 * math.pi * i / frames)], 1
        )
        for i in range(frames)
    ]
    return MeshSequence(Mesh(v, f, uvs, uv_faces, tex), torch.stack(out), fps=12.0)


@contextlib.contextmanager
def viewer_page(url: str, problems: list[str], viewport: tuple[int, int] = (480, 360)):
    """Headless Chromium showing the viewer at ``url`` once it has left its loading state;
    console errors and page errors are appended to ``problems``."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
            page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: problems.append(str(e)))
            page.goto(url)
            page.wait_for_function("document.body.dataset.state !== 'loading'", timeout=20_000)
            yield page
        finally:
            browser.close()


def get(url: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=10) as resp:
            return resp.status, resp.read()
    except urllib.error.HTTPError as err:
        return err.code, b""


def test_server_serves_the_folder_and_three_only(tmp_path):
    folder = tmp_path / "run ü"
    glb = write_glb(waving_flag(2), folder / "flag é.glb")
    (tmp_path / "secret.txt").write_text("outside")
    with serve(glb) as server:
        assert server.url.startswith("http://127.0.0.1:")
        status, body = get(server.url + "files.json")
        assert status == 200 and json.loads(body) == {
            "files": ["flag é.glb"],
            "default": "flag é.glb",
        }
        status, body = get(server.url + "files/flag%20%C3%A9.glb")
        assert status == 200 and body == glb.read_bytes()
        status, body = get(server.url)
        assert status == 200 and b'"three": "./vendor/three/build/three.module.js"' in body
        assert get(server.url + "vendor/three/build/three.module.js")[0] == 200
        assert get(server.url + "vendor/three/examples/jsm/controls/OrbitControls.js")[0] == 200
        for outside in (
            "files/../secret.txt",
            "files/%2e%2e/secret.txt",
            "vendor/three/package.json",
            "files//etc/passwd",
        ):
            assert get(server.url + outside)[0] == 404, outside
        rebound = urllib.request.Request(
            server.url + "files.json", headers={"Host": "evil.example:80"}
        )
        with pytest.raises(urllib.error.HTTPError, match="403"):
            urllib.request.urlopen(rebound, timeout=10)
    with pytest.raises(ExportError, match="no such file"):
        serve(tmp_path / "missing.glb")


@pytest.mark.browser
@NEEDS_CHROMIUM
def test_page_plays_the_glb_in_headless_chromium(tmp_path):
    glb = write_glb(waving_flag(8), tmp_path / "flag.glb")
    problems: list[str] = []
    with serve(tmp_path) as server, viewer_page(server.url, problems) as page:
        assert page.evaluate("document.body.dataset.state") == "ready", page.inner_text("#status")
        assert page.evaluate("viewer.frames") == 8 and page.evaluate("viewer.fps") == 12.0
        assert page.inner_text("#status") == glb.name
        page.click("#play")  # pause the playback
        assert page.inner_text("#play") == "Play"

        def shot(path: Path) -> np.ndarray:
            page.wait_for_timeout(100)  # a few animation frames: the canvas shows the new state
            return np.asarray(
                Image.open(io.BytesIO(page.locator("#view canvas").screenshot(path=path))).convert(
                    "RGB"
                ),
                float,
            )

        page.fill("#frame", "0")
        first = shot(tmp_path / "frame_0.png")
        assert page.inner_text("#counter") == "frame 1 / 8"
        page.fill("#frame", "4")
        middle = shot(tmp_path / "frame_4.png")
        assert page.inner_text("#counter") == "frame 5 / 8"
        page.fill("#frame", "0")
        again = shot(tmp_path / "frame_0_again.png")
        page.check("#wireframe")
        wire = shot(tmp_path / "wireframe.png")
    assert problems == []
    background = np.array([0xD8, 0xD8, 0xD8], float)
    assert (np.abs(first - background).sum(-1) > 30).mean() > 0.05  # the mesh is in the picture
    changed = (np.abs(middle - first).sum(-1) > 30).mean()
    assert changed > 0.02  # moving the slider moves the mesh
    assert (np.abs(again - first).sum(-1) > 30).mean() < 0.1 * changed  # and frame 0 comes back
    assert np.abs(wire - first).mean() > 1.0
    assert (tmp_path / "frame_4.png").is_file()


@pytest.mark.browser
@NEEDS_CHROMIUM
def test_page_plays_a_skinned_glb_and_shows_its_bones(tmp_path):
    from textmesh4d.export.gltf_skin import write_skinned_glb
    from textmesh4d.export.rig import RigConfig, rig_sequence

    seq = waving_flag(8)
    rig = rig_sequence(seq, RigConfig(bones=4, iterations=10, threads=1))
    glb = write_skinned_glb(seq, rig, tmp_path / "flag_skinned.glb")
    problems: list[str] = []
    with serve(glb) as server, viewer_page(server.url, problems) as page:
        assert page.evaluate("document.body.dataset.state") == "ready", page.inner_text("#status")
        assert page.evaluate("viewer.skinned") is True
        assert page.evaluate("viewer.frames") == 8 and page.evaluate("viewer.fps") == 12.0
        assert page.evaluate("viewer.bones") == rig.num_bones + 1  # and the root joint
        assert page.is_enabled("#bones") and not page.is_checked("#bones")
        page.click("#play")  # pause the playback

        def shot() -> np.ndarray:
            page.wait_for_timeout(100)
            data = page.locator("#view canvas").screenshot()
            return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), float)

        page.fill("#frame", "0")
        first = shot()
        page.fill("#frame", "4")
        middle = shot()
        assert page.inner_text("#counter") == "frame 5 / 8"
        page.fill("#frame", "0")
        again = shot()
        page.check("#bones")
        bones = shot()
        # three.js's own skinning of every keyframe is the rig's frame
        skinned = []
        for i in range(8):
            page.evaluate(f"viewer.setFrame({i})")
            skinned.append(page.evaluate("viewer.skinnedPositions()"))
    assert problems == []
    background = np.array([0xD8, 0xD8, 0xD8], float)
    assert (np.abs(first - background).sum(-1) > 30).mean() > 0.05  # the mesh is in the picture
    changed = (np.abs(middle - first).sum(-1) > 30).mean()
    assert changed > 0.02  # the bones move the skin between keyframes
    assert (np.abs(again - first).sum(-1) > 30).mean() < 0.1 * changed  # and frame 0 comes back
    assert (np.abs(bones - first).sum(-1) > 30).mean() > 0.001  # the skeleton's lines show
    for i, frame in enumerate(skinned):
        canonical = np.rint(frame["canonical"]).astype(int)
        got = np.asarray(frame["positions"])
        assert np.abs(got - rig.frames.numpy()[i][canonical]).max() < 1e-5, i


def test_view_command_serves_until_stopped(tmp_path):
    import os
    import signal
    import subprocess
    import sys

    write_glb(waving_flag(2), tmp_path / "flag.glb")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    env["PYTHONFAULTHANDLER"] = "1"  # SIGABRT dumps every thread's stack (see below)
    # the child inherits its parent's SIGINT disposition, and a test worker may ignore SIGINT
    # (Python then installs no KeyboardInterrupt handler): restore it as a terminal has it
    boot = (
        "import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
        "runpy.run_module('textmesh4d', run_name='__main__', alter_sys=True)"
    )
    cmd = [sys.executable, "-c", boot, "view", str(tmp_path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()
        assert line.startswith("viewer at http://127.0.0.1:"), (
            proc.stderr.read() if proc.poll() is not None else line
        )
        url = line.split()[2]
        status, body = get(url + "files.json")
        assert status == 200 and json.loads(body)["default"] == "flag.glb"
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)
            out, err = proc.communicate(timeout=30)
            pytest.fail(f"the viewer did not stop on SIGINT; its threads:\n{err[-4000:]}")
    assert proc.returncode == 0, err[-2000:]
    assert "stopped" in out


@pytest.mark.browser
@NEEDS_CHROMIUM
def test_a_built_wheel_carries_a_working_viewer(tmp_path):
    # setup.py copies the page and the three.js files it imports into the wheel: the page
    # served from the wheel's copy alone must load the GLB without errors
    import shutil
    import subprocess
    import sys
    import zipfile

    # build from a copy: pip builds in the source tree, and a stale build/ there would hide
    # a file missing from the list
    root = Path(__file__).resolve().parents[1]
    source = tmp_path / "source"
    source.mkdir()
    for name in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy2(root / name, source / name)
    shutil.copytree(
        root / "src", source / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info")
    )
    (source / "viewer").mkdir()
    for name in ("index.html", "main.js"):
        shutil.copy2(root / "viewer" / name, source / "viewer" / name)
    (source / "viewer" / "node_modules").symlink_to(root / "viewer" / "node_modules")
    build = tmp_path / "build"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
         "--no-cache-dir", str(source), "-w", str(build)],
        check=True, capture_output=True, cwd=tmp_path,
    )  # fmt: skip
    (wheel,) = build.glob("textmesh4d-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = [n for n in archive.namelist() if n.startswith("textmesh4d/viewer_dist/")]
        archive.extractall(tmp_path / "wheel", members=names)
    viewer_dir = tmp_path / "wheel" / "textmesh4d" / "viewer_dist"
    write_glb(waving_flag(4), tmp_path / "glb" / "flag.glb")
    problems: list[str] = []
    with (
        serve(tmp_path / "glb", viewer_dir=viewer_dir) as server,
        viewer_page(server.url, problems, viewport=(320, 240)) as page,
    ):
        assert page.evaluate("document.body.dataset.state") == "ready"
        assert page.evaluate("viewer.frames") == 4
    assert problems == []


def wave_and_bend(frames: int):
    """Two clips of the flag: its wave of ``frames`` frames, and a 4-frame looping bend."""
    from textmesh4d.export.clips import MeshClips

    wave = waving_flag(frames)
    v = wave.mesh.vertices
    bend = torch.stack(
        [torch.stack([v[:, 0], v[:, 1], 0.3 * k * v[:, 0] ** 2], 1) for k in (0, 1, 2, 1)]
    )
    return MeshClips({"wave": wave, "bend": MeshSequence(wave.mesh, bend, 12.0, loop=True)})


@pytest.mark.browser
@NEEDS_CHROMIUM
def test_page_lists_the_clips_and_plays_the_chosen_one_on_loop(tmp_path):
    clips = wave_and_bend(8)
    glb = write_glb(clips, tmp_path / "flag.glb")
    problems: list[str] = []
    with serve(glb) as server, viewer_page(server.url, problems) as page:
        assert page.evaluate("document.body.dataset.state") == "ready", page.inner_text("#status")
        assert page.evaluate("viewer.clips") == ["wave", "bend"]
        assert page.is_visible("#clip") and page.evaluate("viewer.clip") == "wave"
        assert page.evaluate("viewer.frames") == 8 and page.evaluate("viewer.loop") is False
        page.select_option("#clip", "bend")
        assert page.evaluate("viewer.clip") == "bend" and page.evaluate("viewer.loop") is True
        assert page.evaluate("viewer.frames") == 4  # the repeated frame 0 is not a frame
        assert page.inner_text("#play") == "Pause"  # it plays the chosen clip
        page.wait_for_timeout(1000)  # three times the clip's 1/3 s: it wrapped around
        assert page.evaluate("viewer.time") < 4 / 12.0 + 1e-6
        assert page.inner_text("#play") == "Pause"
        page.click("#play")

        def shot() -> np.ndarray:
            page.wait_for_timeout(100)
            data = page.locator("#view canvas").screenshot()
            return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), float)

        page.fill("#frame", "0")
        flat = shot()
        page.fill("#frame", "2")
        bent = shot()
        assert page.inner_text("#counter") == "frame 3 / 4"
        page.select_option("#clip", "wave")
        assert page.evaluate("viewer.frames") == 8 and page.inner_text("#play") == "Play"
        page.fill("#frame", "2")
        waved = shot()
    assert problems == []
    assert (np.abs(bent - flat).sum(-1) > 30).mean() > 0.02  # the bend clip moves the flag
    assert (np.abs(waved - bent).sum(-1) > 30).mean() > 0.02  # frame 2 of another clip


@pytest.mark.browser
@NEEDS_CHROMIUM
def test_page_skins_each_clip_of_a_rig_to_its_frames(tmp_path):
    from textmesh4d.export.gltf_skin import write_skinned_glb
    from textmesh4d.export.rig import RigConfig, rig_clips

    clips = wave_and_bend(6)
    rig = rig_clips(clips, RigConfig(bones=4, iterations=10, threads=1))
    glb = write_skinned_glb(clips, rig, tmp_path / "flag_skinned.glb")
    problems: list[str] = []
    with serve(glb) as server, viewer_page(server.url, problems) as page:
        assert page.evaluate("document.body.dataset.state") == "ready", page.inner_text("#status")
        assert page.evaluate("viewer.clips") == ["wave", "bend"]
        page.select_option("#clip", "bend")
        assert page.evaluate("viewer.frames") == 4 and page.evaluate("viewer.loop") is True
        page.click("#play")
        skinned = []
        for i in range(4):
            page.evaluate(f"viewer.setFrame({i})")
            skinned.append(page.evaluate("viewer.skinnedPositions()"))
    assert problems == []
    for i, frame in enumerate(skinned):  # bend's frames follow wave's 6 in the rig
        canonical = np.rint(frame["canonical"]).astype(int)
        got = np.asarray(frame["positions"])
        assert np.abs(got - rig.frames.numpy()[6 + i][canonical]).max() < 1e-5, i
