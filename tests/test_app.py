"""The web app (`textmesh4d app`): its job queue and progress lines, a pipeline stop and resume,
and the page end to end in headless Chromium with the cpu-tiny preset.

Set TEXTMESH4D_APP_SCREENSHOTS=docs/images to write the page's screenshots (docs/app.md)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from test_export_formats import khronos_validate
from test_viewer import CHROMIUM, CHROMIUM_ARGS, NEEDS_CHROMIUM
from textmesh4d.app.jobs import JobQueue, error_line
from textmesh4d.app.runs import describe_progress, job_line, list_runs, write_job
from textmesh4d.errors import RunStopped
from textmesh4d.progress import read_progress

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "src" / "textmesh4d" / "assets"
PROMPT = "a corgi wagging its tail"
# every stage of a real run, a few steps each; a preview at every step
TINY = [
    "threads=1",
    "static.optim.steps=2",
    "static.refine.steps=1",
    "dynamic.steps=2",
    "checkpoints.preview_every=1",
    "export.formats=glb,usd,obj,mp4,png",
    "evaluation.clip_score=false",
]
SHOTS = os.environ.get("TEXTMESH4D_APP_SCREENSHOTS")

# a stand-in for `python -m textmesh4d`: its first argument says how the "run" ends
FAKE_WORKER = """
import os, signal, sys, time
how = sys.argv[1]
print("started", how, flush=True)
time.sleep(0.3)
if how == "crash":
    os.kill(os.getpid(), signal.SIGKILL)
if how == "error":
    print("error: guidance.scale=-1 is out of range (must be > 0)", file=sys.stderr)
    sys.exit(2)
"""


def _wait(predicate, timeout: float, step: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step)
    raise AssertionError(f"not reached within {timeout} s")


def test_job_queue_runs_one_job_per_device_and_outlives_crashed_workers(tmp_path):
    queue = JobQueue(1, command=[sys.executable, "-c", FAKE_WORKER], poll_seconds=0.02)
    try:
        crash = queue.submit(tmp_path / "crash", ["crash"], "cpu", "generate")
        error = queue.submit(tmp_path / "error", ["error"], "cpu", "generate")
        ok = queue.submit(tmp_path / "ok", ["ok"], "cpu", "generate")
        other = queue.submit(tmp_path / "other", ["ok"], "cuda:7", "generate")
        _wait(lambda: queue.get(crash.id).status == "running", 10)
        # one job at a time on the CPU: the other two wait, in order; the other device runs
        assert (queue.position(error.id), queue.position(ok.id)) == (1, 2)
        assert queue.get(other.id).status == "running"
        assert queue.live_runs() == {"crash", "error", "ok", "other"}
        _wait(lambda: all(queue.get(j.id).final for j in (crash, error, ok, other)), 30)
        # a second job in the same run directory is judged by its own part of app.log
        again = queue.submit(tmp_path / "error", ["crash"], "cpu", "resume")
        waiting = queue.submit(tmp_path / "waiting", ["ok"], "cpu", "generate")
        assert queue.stop(waiting.id) == "removed from the queue"
        _wait(lambda: queue.get(again.id).final, 30)
    finally:
        queue.close()
    assert queue.get(again.id).error.startswith("the worker process was killed by SIGKILL")
    assert queue.get(waiting.id).status == "stopped" and queue.get(waiting.id).started is None
    assert [queue.get(j.id).status for j in (crash, error, ok)] == ["failed", "failed", "done"]
    assert queue.get(crash.id).returncode == -signal.SIGKILL
    assert queue.get(crash.id).error.startswith("the worker process was killed by SIGKILL")
    assert queue.get(error.id).error == "guidance.scale=-1 is out of range (must be > 0)"
    # strictly one after another on the CPU
    assert queue.get(crash.id).finished <= queue.get(error.id).started
    assert queue.get(error.id).finished <= queue.get(ok.id).started
    assert (tmp_path / "ok" / "app.log").read_text().startswith("started ok")
    record = json.loads((tmp_path / "ok" / "app.json").read_text())
    assert record["status"] == "done" and record["returncode"] == 0
    record = json.loads((tmp_path / "error" / "app.json").read_text())  # the latest job's
    assert record["status"] == "failed" and record["returncode"] == -signal.SIGKILL
    assert job_line(tmp_path / "error", "failed").startswith(
        "failed: the worker process was killed by SIGKILL (out of memory?); see "
    )


def test_progress_lines_and_run_status(tmp_path):
    progress = {
        "state": "running",
        "stage": "static",
        "phase": "neus",
        "step": 3,
        "total": 8,
        "losses": {"loss": 0.5, "eikonal": 0.25},
        "elapsed_seconds": 75.0,
        "remaining_seconds": 12.0,
        "updated": 1000.0,
    }
    line = describe_progress(progress, now=1002.0)
    assert line == (
        "running: static neus step 3/8 | loss 0.5, eikonal 0.25 | elapsed 1 min 17 s, "
        "about 10 s left in this phase"
    )
    finished = describe_progress({**progress, "phase": "done", "remaining_seconds": None}, 1000.0)
    assert finished.startswith("running: static finished step 3/8") and "done" not in finished
    assert describe_progress(None) == "starting: loading the priors"
    # a resumed run's old progress.json is not shown as the new execution's
    run = tmp_path / "resumed"
    run.mkdir()
    (run / "progress.json").write_text(json.dumps({**progress, "updated": 1000.0}))
    write_job(run, status="running", started=1001.0)
    assert job_line(run, "running") == "starting: loading the priors"
    write_job(run, started=999.0)
    assert job_line(run, "running").startswith("running: static neus step 3/8 | loss 0.5")
    assert "done" not in describe_progress({**progress, "state": "done"})
    assert error_line(Path("/nonexistent/app.log"), 3).startswith(
        "the worker process exited with code 3 (no output)"
    )


def test_list_runs_newest_first_with_status(tmp_path):
    for i, name in enumerate(["old", "new", "queued"]):
        run = tmp_path / name
        run.mkdir()
        (run / "config.json").write_text(json.dumps({"prompt": f"p {name}", "preset": "cpu-tiny"}))
        os.utime(run / "config.json", (1000 + i, 1000 + i))
    (tmp_path / "old" / "metrics.json").write_text('{"finished": true}')
    os.utime(tmp_path / "old" / "metrics.json", (1000, 1000))
    write_job(tmp_path / "queued", status="queued")
    os.utime(tmp_path / "queued" / "app.json", (900, 900))
    (tmp_path / ".gradio").mkdir()
    (tmp_path / "not-a-run").mkdir()
    infos = list_runs(tmp_path)
    assert [(i.name, i.status, i.prompt) for i in infos] == [
        ("queued", "interrupted", "p queued"),  # queued by an app that is gone
        ("new", "interrupted", "p new"),
        ("old", "done", "p old"),
    ]
    assert list_runs(tmp_path, live={"queued"})[0].status == "queued"


def test_requests_are_checked_before_anything_is_queued(tmp_path, monkeypatch):
    from textmesh4d.app.config import AppConfig
    from textmesh4d.app.submit import Submitter
    from textmesh4d.errors import ConfigError, MeshError, ModelNotAvailableError

    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-cache"))
    queue = JobQueue(1, command=[sys.executable, "-c", FAKE_WORKER], poll_seconds=0.02)
    runs = tmp_path / "runs"
    submit = Submitter(AppConfig(runs=str(runs), default_overrides=["threads=1"]), queue)
    try:
        # missing weights: the models' own message (the model and the download command)
        with pytest.raises(ModelNotAvailableError, match="textmesh4d models download"):
            submit.generate("a corgi", "paper", 0, 0, "")
        with pytest.raises(ConfigError, match="dynamic.no_such_key"):
            submit.generate("a corgi", "cpu-tiny", 0, 0, "dynamic.no_such_key=1")
        with pytest.raises(ConfigError, match="the prompt is empty"):
            submit.generate("  ", "cpu-tiny", 0, 0, "")
        assert not runs.exists() or list(runs.iterdir()) == []  # nothing was queued
        job = submit.generate("A Corgi!", "cpu-tiny", 7, 0, "# a comment\ndynamic.steps=3\n")
        assert job.run_dir.parent == runs and job.run_dir.name.startswith("a-corgi-")
        assert job.argv == ["generate", "A Corgi!", "--out", str(job.run_dir), "--force",
                            "--preset", "cpu-tiny", "--seed", "7", "--set", "threads=1",
                            "--set", "dynamic.steps=3", "--quiet"]  # fmt: skip
        assert job.device == "cpu"
        # resume: only a run with a checkpoint that is not queued, running or done
        stopped = runs / "stopped"
        (stopped / "checkpoints").mkdir(parents=True)
        (stopped / "config.json").write_text('{"prompt": "p", "device": "cpu"}')
        with pytest.raises(ConfigError, match="no checkpoint"):
            submit.resume("stopped")
        (stopped / "checkpoints" / "latest.pt").write_bytes(b"")
        write_job(stopped, status="stopped")
        again = submit.resume("stopped")
        assert again.argv == ["generate", "--resume", str(stopped), "--quiet"]
        with pytest.raises(ConfigError, match="not a run directory"):
            submit.resume("../elsewhere")
        # uploads: only mesh types, within the size limit, stored under generated names
        upload = tmp_path / "big.obj"
        upload.write_bytes(b"v 0 0 0\n" * 2000)
        small = Submitter(AppConfig(runs=str(runs), max_upload_mb=0.01), queue)
        with pytest.raises(
            MeshError, match=r"^big.obj: 0.016 MB is over the upload limit of 0.01 MB"
        ):
            small.store_upload(upload)
        with pytest.raises(MeshError, match=r"^notes.txt: not a mesh file Animate accepts"):
            submit.store_upload(upload, "notes.txt")
        stored = submit.store_upload(upload, "My Mesh.OBJ")
        assert stored.parent == runs / "uploads" and re.fullmatch(r"[0-9a-f]{32}\.obj", stored.name)
        assert stored.read_bytes() == upload.read_bytes()
    finally:
        queue.close()


def test_the_command_refuses_bad_options_in_one_line(tmp_path, capsys):
    from textmesh4d.cli import main

    runs = str(tmp_path / "runs")
    assert main(["app", "--runs", runs, "--preset", "nope"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: unknown preset 'nope' (known: paper, ") and err.count("\n") == 1
    assert main(["app", "--runs", runs, "--port", "70000"]) == 2
    assert "port=70000 is out of range (must be <= 65535)" in capsys.readouterr().err
    assert main(["app", "--runs", runs, "--set", "dynamic.nope=1"]) == 2
    assert "dynamic.nope" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_a_stop_request_keeps_a_checkpoint_and_resume_finishes(tmp_path, monkeypatch):
    # the app's Stop writes RUN/stop; the pipeline stops after that step with a checkpoint
    import torch

    from textmesh4d import progress as progress_module
    from textmesh4d.pipeline import CHECKPOINT_NAME, generate, resolve_config, resume

    report = progress_module.RunProgress.report

    def report_and_ask(self, stage, phase, step, total, *args, **kwargs):
        report(self, stage, phase, step, total, *args, **kwargs)
        if (stage, step) == ("dynamic", 2):
            self.stop_path.touch()

    monkeypatch.setattr(progress_module.RunProgress, "report", report_and_ask)
    overrides = [
        "threads=1",
        "dynamic.steps=4",
        "export.formats=glb",
        "evaluation.clip_score=false",
    ]
    cfg = resolve_config("cpu-tiny", prompt="a cube waving", from_mesh=ASSETS / "cube.obj",
                         overrides=overrides)  # fmt: skip
    run = tmp_path / "run"
    with pytest.raises(
        RunStopped,
        match=r"^stopped at dynamic step 2/4 with a checkpoint; continue with: textmesh4d generate --resume ",
    ):
        generate(cfg, run, progress=False)
    assert read_progress(run)["step"] == 2 and read_progress(run)["state"] == "running"
    saved = torch.load(run / CHECKPOINT_NAME, weights_only=True)
    assert saved["stage"] == "dynamic" and saved["dynamic"]["step"] == 2
    monkeypatch.setattr(progress_module.RunProgress, "report", report)
    (run / "stop").touch()  # a stale request is dropped when the run starts again
    result = resume(run, progress=False)
    assert not (run / "stop").exists()
    assert result.frames.shape[0] == 4 and (run / "animation.glb").is_file()
    assert read_progress(run)["state"] == "done"
    curves = result.metrics["loss_curves"]["dynamic/total"]
    assert len(curves) == 4 and curves[:2] == [r["total"] for r in saved["dynamic"]["history"]]


# ----------------------------------------------------------------------------- end to end


def _get(url: str) -> int:
    try:
        with urllib.request.urlopen(url, timeout=10) as resp:
            return resp.status
    except urllib.error.HTTPError as err:
        return err.code
    except OSError:  # not listening yet
        return 0


class App:
    """`textmesh4d app` in a subprocess on a free port."""

    def __init__(self, runs: Path) -> None:
        from textmesh4d.app.server import free_port

        self.port = free_port("127.0.0.1")
        self.url = f"http://127.0.0.1:{self.port}/"
        sets = [a for item in TINY for a in ("--set", item)]
        cmd = [sys.executable, "-m", "textmesh4d", "app", "--port", str(self.port),
               "--runs", str(runs), "--preset", "cpu-tiny", "--max-upload-mb", "1", *sets]  # fmt: skip
        env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
        self.log = runs.parent / f"app-{self.port}.log"
        runs.mkdir(parents=True, exist_ok=True)
        with open(self.log, "wb") as out:
            self.proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
        try:
            _wait(
                lambda: self.proc.poll() is not None or _get(self.url + "config") == 200, 90, 0.25
            )
        except BaseException:  # never leave the server running
            self.close()
            raise
        assert self.proc.poll() is None, self.log.read_text()[-3000:]

    def close(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.log.read_text()


def _value(page, elem_id: str) -> str:
    return page.locator(f"#{elem_id} textarea, #{elem_id} input").first.input_value()


def _shot(page, name: str) -> None:
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(SHOTS) / name), full_page=True)


def _viewer_canvas(page) -> np.ndarray:
    """The embedded viewer's picture once it has loaded the GLB, as (H,W,3) floats."""
    import io

    from PIL import Image

    page.locator("#viewer iframe").wait_for(timeout=20_000)
    frame = _wait(lambda: next((f for f in page.frames if "/viewer/" in f.url), None), 20)
    frame.wait_for_function("document.body.dataset.state !== 'loading'", timeout=30_000)
    assert frame.evaluate("document.body.dataset.state") == "ready", frame.inner_text("#status")
    page.wait_for_timeout(300)
    png = page.frame_locator("#viewer iframe").locator("#view canvas").screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), float)


@pytest.mark.browser
@NEEDS_CHROMIUM
def test_the_page_generates_plays_downloads_and_lists_runs(tmp_path):
    from playwright.sync_api import sync_playwright

    runs = tmp_path / "runs"
    background = np.array([0xD8, 0xD8, 0xD8], float)  # the viewer's
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        app = App(runs)
        try:
            page = browser.new_page(viewport={"width": 1000, "height": 900})
            page.goto(app.url)
            page.locator("#prompt textarea, #prompt input").first.wait_for(timeout=30_000)
            assert "tiny RANDOM weights" in page.inner_text("#priors-note")
            page.locator("#prompt textarea, #prompt input").first.fill(PROMPT)
            _shot(page, "app-start.png")
            page.click("#generate")
            seen: list[str] = []
            shot_running = not SHOTS
            deadline = time.monotonic() + 420  # a loaded machine compiles the kernels slowly
            while time.monotonic() < deadline:
                text = _value(page, "progress")
                if not seen or text != seen[-1]:
                    seen.append(text)
                if text.startswith(("done", "failed")):
                    break
                if not shot_running and text.startswith("running: static refine"):
                    if page.locator("#preview img").count():  # a preview is shown
                        _shot(page, "app-running.png")
                        shot_running = True
                page.wait_for_timeout(150)
            assert seen[-1].startswith("done: a-corgi-wagging-its-tail-"), seen
            assert len(seen) >= 3, seen  # the text changed at least twice on the way
            # a running state was shown (which one depends on the machine's speed: the page
            # polls, and a tiny NeuS phase can end between two polls)
            assert any(s.startswith("running: static") for s in seen), seen
            assert shot_running, seen
            (run,) = [p for p in runs.iterdir() if p.name.startswith("a-corgi")]

            picture = _viewer_canvas(page)
            assert (np.abs(picture - background).sum(-1) > 30).mean() > 0.02  # the mesh shows
            page.locator("#downloads a").first.wait_for()
            names = page.locator("#downloads a").evaluate_all("as => as.map(a => a.download)")
            assert names == ["animation.glb", "animation.usd", "animation_texture.png",
                             "animation_obj.zip", "animation.mp4"]  # fmt: skip
            href = page.locator("#downloads a[download='animation.glb']").get_attribute("href")
            glb = tmp_path / "downloaded.glb"
            glb.write_bytes(page.request.get(href).body())
            assert glb.read_bytes() == (run / "animation.glb").read_bytes()
            (report,) = khronos_validate([glb])
            assert report["errors"] == 0 and report["warnings"] == 0, report["messages"]
            _shot(page, "app-done.png")

            # served: the runs folder and the viewer, nothing else
            assert _get(app.url + f"viewer/{run.name}/files/config.json") == 200
            # a page that rebinds its DNS name to 127.0.0.1 is refused; a tunnel's other port is not
            for host, status in (("evil.example", 403), ("localhost:8000", 200)):
                request = urllib.request.Request(app.url + "config", headers={"Host": host})
                try:
                    with urllib.request.urlopen(request, timeout=10) as resp:
                        assert resp.status == status, host
                except urllib.error.HTTPError as err:
                    assert err.code == status, host
            for outside in (
                f"viewer/{run.name}/files/%2e%2e/app-{app.port}.log",
                f"viewer/{run.name}/files/../../app-{app.port}.log",
                f"viewer/{run.name}/vendor/three/package.json",
                "viewer/.gradio/files.json",
                f"gradio_api/file={tmp_path}/app-{app.port}.log",
                "gradio_api/file=/etc/passwd",
            ):
                assert _get(app.url + outside) in (403, 404), outside

            # Animate: a text file named .obj gets the CLI's one-line error, nothing queued
            bad = tmp_path / "notes.obj"
            bad.write_text("these are my notes\nnot a mesh\n")
            page.get_by_role("tab", name="Animate").click()
            page.locator("#mesh input[type=file]").set_input_files(str(bad))
            page.locator("#animate-prompt textarea").fill("a note waving")
            page.wait_for_timeout(500)
            page.click("#animate")
            _wait(lambda: _value(page, "progress").startswith("failed"), 20, 0.1)
            error = _value(page, "progress")
            assert error == "failed: notes.obj: no faces (not a mesh?); nothing was queued"
            assert list((runs / "uploads").iterdir()) == []  # the bad upload is not kept
            _shot(page, "app-animate-error.png")
            page.close()
        finally:
            logs = app.close()

        # a new app on the same folder lists the finished run and opens it
        again = App(runs)
        try:
            page = browser.new_page(viewport={"width": 1000, "height": 900})
            page.goto(again.url)
            page.get_by_role("tab", name="Runs").click()
            row = page.locator(f"#runs tr[data-run='{run.name}']")
            row.wait_for(timeout=30_000)
            assert PROMPT in row.inner_text() and row.locator(".status").inner_text() == "done"
            # the sheet: a row can be listed before its thumbnail has loaded, so wait for the
            # load to finish (a missing file also finishes, with width 0) before measuring it
            sheet = row.locator("img").element_handle()
            page.wait_for_function("img => img.complete", arg=sheet, timeout=30_000)
            assert sheet.evaluate("img => img.naturalWidth") > 0
            page.locator("#run-choice input").fill(run.name)
            page.keyboard.press("Enter")
            page.click("#open-run")
            _wait(lambda: _value(page, "progress").startswith("done"), 20, 0.1)
            src = page.locator("#viewer iframe").get_attribute("src")
            assert src.startswith(f"viewer/{run.name}/?file=animation.glb")
            picture = _viewer_canvas(page)
            assert (np.abs(picture - background).sum(-1) > 30).mean() > 0.02
            _shot(page, "app-runs.png")
        finally:
            logs += again.close()
            browser.close()
    assert "Traceback" not in logs, logs[-3000:]
