"""Storage faults and interrupts of a run: one line, a distinct exit code, nothing lost, resumable.

A full disk is a file-size limit (``RLIMIT_FSIZE``) in a child process: torch.save's C++ writer
stops short as it does on a full disk (a RuntimeError without an errno). A read-only ``--out``
is a read-only bind mount in a private mount namespace of the child (``unshare -m``; the tests
run as root, where chmod stops no write); skipped where mounting is not permitted. ENOSPC
itself is injected at the write seam (``os.replace`` raising it). Ctrl-C is a SIGINT sent to a
child ``generate`` once progress.json shows a dynamic step.
"""

from __future__ import annotations

import errno
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from textmesh4d.cli import main
from textmesh4d.errors import StorageError
from textmesh4d.fileio import storage_error, write_bytes
from textmesh4d.pipeline.state import read_checkpoint
from textmesh4d.progress import read_progress

SRC = Path(__file__).resolve().parents[1] / "src"
TINY = [
    "threads=1",
    "static.optim.steps=2",
    "static.refine.steps=1",
    "dynamic.steps=12",
    "checkpoints.every=1",
    "export.formats=glb",
    "checkpoints.preview_every=0",
]
CHECKPOINT_LIMIT = 400_000
"""A file-size limit between the checkpoints of the static stage (321 KB at its end) and of the
dynamic stage (625 KB from its first step on), for the TINY run."""


def generate_args(out: Path) -> list[str]:
    sets = [a for o in TINY for a in ("--set", o)]
    return [
        "generate",
        "a cat walking",
        "--preset",
        "cpu-tiny",
        "--out",
        str(out),
        "--quiet",
        *sets,
    ]


def child(args: list[str], *, prefix: list[str] = (), **kwargs) -> subprocess.Popen:
    return subprocess.Popen(
        [*prefix, sys.executable, "-m", "textmesh4d", *args],
        env={**os.environ, "PYTHONPATH": str(SRC)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The TINY run, uninterrupted."""
    out = tmp_path_factory.mktemp("reference") / "run"
    assert main(generate_args(out)) == 0
    return out


def same_result(a: Path, b: Path) -> None:
    left, right = load_file(a / "result.safetensors"), load_file(b / "result.safetensors")
    assert left.keys() == right.keys()
    assert all(torch.equal(left[k], right[k]) for k in left)
    assert (a / "animation.glb").read_bytes() == (b / "animation.glb").read_bytes()


def error_line(stderr: str) -> str:
    assert "Traceback" not in stderr, stderr[-3000:]
    return stderr.strip().splitlines()[-1]


def _files(run: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


def _file_size_limit() -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails instead of the process
    resource.setrlimit(resource.RLIMIT_FSIZE, (CHECKPOINT_LIMIT, CHECKPOINT_LIMIT))


def half_way(out: Path) -> tuple[subprocess.Popen, str]:
    """The TINY run into ``out`` under the file-size limit: it stops at its first dynamic
    checkpoint, the static stage's last one kept."""
    proc = child(generate_args(out), preexec_fn=_file_size_limit)
    _, err = proc.communicate(timeout=600)
    return proc, err


def test_out_of_space_at_the_write_seam_is_one_line_and_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "data.bin"
    path.write_bytes(b"old")

    def full(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(StorageError) as info:
        write_bytes(path, b"x" * 3 * 2**20)
    monkeypatch.undo()
    message = str(info.value)
    assert message.startswith(f"cannot write {path}: no space left on the device; ")
    assert "it needs about 3.0 MiB" in message and "free there" in message
    assert "\n" not in message
    assert path.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["data.bin"]
    # torch.save's short write on a full disk: judged by the space free there
    short = RuntimeError(
        "[enforce fail at inline_container.cc:672] . unexpected pos 42752 vs 42640"
    )
    monkeypatch.setattr("textmesh4d.fileio.free_bytes", lambda p: 1000)
    assert "no space left on the device (the write stopped short)" in str(
        storage_error(short, path, 42752)
    )
    assert storage_error(RuntimeError("a bug"), path) is None  # not storage's: raised as it is
    assert storage_error(PermissionError(errno.EACCES, "denied"), path).args[0] == (
        f"cannot write {path}: permission denied"
    )


def test_a_full_disk_during_a_checkpoint_keeps_the_last_one_and_resume_finishes(
    reference, tmp_path
):
    out = tmp_path / "run"
    proc, err = half_way(out)
    assert proc.returncode == StorageError.exit_code == 74, err[-3000:]
    line = error_line(err)
    assert line.startswith(f"error: cannot write {out / 'checkpoints' / 'latest.pt'}: ")
    assert "the write stopped short" in line and "it needs about 0.6 MiB" in line
    assert line.endswith(f"continue with: textmesh4d generate --resume {out}")
    last = read_checkpoint(out / "checkpoints" / "latest.pt")  # the previous one, whole
    assert last["stage"] == "dynamic" and "dynamic" not in last  # taken as the stage began
    assert not [p for p in out.rglob(".*") if ".tmp" in p.name]
    assert read_progress(out)["state"] == "failed"  # small enough to be written under the limit
    assert main(["generate", "--resume", str(out), "--quiet"]) == 0
    assert read_progress(out)["state"] == "done"
    same_result(reference, out)


def test_ctrl_c_inside_a_compiled_kernel_is_the_same_interrupt(
    reference, tmp_path, monkeypatch, capsys
):
    """Ctrl-C that lands inside a numba kernel reaches Python as CPython's SystemError
    ("returned a result with an exception set") caused by the KeyboardInterrupt: the run
    says where it stopped and exits 130 as for any Ctrl-C, and resume finishes."""
    from textmesh4d.dynamic.stage import DynamicStage
    from textmesh4d.errors import is_interrupt

    step = DynamicStage.step

    def interrupted_at_3(self, i):
        if i == 3:
            try:
                raise KeyboardInterrupt
            except KeyboardInterrupt as exc:
                raise SystemError("CPUDispatcher returned a result with an exception set") from exc
        return step(self, i)

    monkeypatch.setattr(DynamicStage, "step", interrupted_at_3)
    out = tmp_path / "run"
    assert main(generate_args(out)) == 130
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("error: interrupted at dynamic step ") and line.endswith(
        f"continue from its last checkpoint with: textmesh4d generate --resume {out}"
    )
    assert read_progress(out)["state"] == "interrupted"
    monkeypatch.undo()
    assert main(["generate", "--resume", str(out), "--quiet"]) == 0
    same_result(reference, out)
    assert not is_interrupt(SystemError("a bug"))  # other SystemErrors keep their traceback


def test_ctrl_c_says_where_it_stopped_and_resume_finishes(reference, tmp_path):
    out = tmp_path / "run"
    proc = child(generate_args(out))
    progress = None
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        progress = read_progress(out)
        if progress and progress["stage"] == "dynamic" and progress["step"] >= 2:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-3000:]
    line = error_line(err)
    saved = read_progress(out)
    assert saved["state"] == "interrupted" and saved["stage"] == "dynamic"
    step, total = saved["step"], saved["total"]
    assert total == 12 and 2 <= step < 12
    assert line == (
        f"error: interrupted at dynamic step {step}/12; continue from its last checkpoint with: "
        f"textmesh4d generate --resume {out}"
    )
    assert main(["generate", "--resume", str(out), "--quiet"]) == 0
    assert read_progress(out)["state"] == "done"
    same_result(reference, out)


def _read_only(out: Path) -> list[str]:
    """A command prefix running the child with ``out`` mounted read-only (None: not allowed)."""
    script = f'mount --bind "{out}" "{out}" && mount -o remount,bind,ro "{out}" && exec "$@"'
    return ["unshare", "-m", "sh", "-c", script, "sh"]


def test_a_read_only_out_is_one_line_and_resume_finishes_once_writable(reference, tmp_path):
    if shutil.which("unshare") is None:
        pytest.skip("needs unshare(1)")
    probe = tmp_path / "probe"
    probe.mkdir()
    check = subprocess.run([*_read_only(probe), "touch", str(probe / "x")], capture_output=True)
    if b"Read-only file system" not in check.stderr:
        pytest.skip(f"cannot mount read-only here: {check.stderr.decode().strip()[:200]}")
    # a new run into a read-only folder: refused before any work
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    proc = child(generate_args(fresh), prefix=_read_only(fresh))
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 74, err[-3000:]
    assert error_line(err).startswith(f"error: cannot write {fresh}/")
    assert "the file system is read-only" in err and list(fresh.iterdir()) == []
    # a run half-way (a full disk stopped it), resumed while its folder is read-only
    out = tmp_path / "run"
    assert half_way(out)[0].returncode == 74
    before = _files(out)
    proc = child(["generate", "--resume", str(out), "--quiet"], prefix=_read_only(out))
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 74, err[-3000:]
    line = error_line(err)
    assert "the file system is read-only" in line
    assert line.endswith(f"continue with: textmesh4d generate --resume {out}")
    assert _files(out) == before  # nothing lost, nothing half-written
    assert main(["generate", "--resume", str(out), "--quiet"]) == 0
    same_result(reference, out)
    assert json.loads((out / "metrics.json").read_text())["finished"] is True
