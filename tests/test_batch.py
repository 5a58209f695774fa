"""``textmesh4d batch`` on a local Ray cluster (2 CPUs, started here) and ``textmesh4d report``.

The jobs are cpu-tiny runs made tiny through ``--set`` (2 NeuS steps, 1 refinement step,
2 dynamic steps; one job 200 dynamic steps, about 9 s more, so that it is still running when
another one has finished and uploaded). The Ray tests share one cluster and one uninterrupted batch, and run in one xdist
worker (``xdist_group``; ``make test`` passes ``--dist loadgroup``).
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from textmesh4d.batch.driver import plan_batch
from textmesh4d.batch.jobs import (
    Job,
    make_jobs,
    parse_seeds,
    prompt_set_path,
    read_prompts,
    run_state,
    slug,
)
from textmesh4d.batch.manifest import (
    ATTEMPT_KEYS,
    ManifestEntry,
    read_attempt,
    read_manifest,
    status_table,
    summarize_run,
    write_attempt,
    write_manifest,
)
from textmesh4d.batch.report import CSV_COLUMNS, curve_svg, write_report
from textmesh4d.cli import main
from textmesh4d.errors import ConfigError, RunInUseError, StorageError
from textmesh4d.export import read_sequence
from textmesh4d.rundir import hold

SRC = Path(__file__).resolve().parents[1] / "src"
CUBE = SRC / "textmesh4d" / "assets" / "cube.obj"
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox"]
TINY = [
    "threads=1",
    "static.optim.steps=2",
    "static.refine.steps=1",
    "dynamic.steps=2",
    "export.formats=glb,gif,png",
    "checkpoints.preview_every=0",
]
SETS = [a for o in TINY for a in ("--set", o)]
LONG_STEPS = 200
"""Dynamic steps of the long job (a cpu-tiny step takes about 45 ms: 12 left it under half a
second behind a 2-step job, which a loaded machine's upload and manifest lag could exceed)."""
PROMPTS = [
    {"prompt": "a cat walking"},
    {"prompt": "a dog running", "set": [f"dynamic.steps={LONG_STEPS}"]},
    {"prompt": "a bird flapping its wings"},
    {"prompt": "a fish swimming"},
]


# --------------------------------------------------------------------------- no Ray
def test_text_and_json_lines_prompt_files(tmp_path):
    text = tmp_path / "prompts.txt"
    text.write_text("# a comment\n\n  a corgi wagging its tail  \na robot waving\n")
    lines = read_prompts(text)
    assert [(p.prompt, p.line) for p in lines] == [
        ("a corgi wagging its tail", 3),
        ("a robot waving", 4),
    ]
    jobs = make_jobs(lines, preset="cpu-tiny", seeds=parse_seeds("0,1,2"), overrides=("a=1",))
    assert [(j.prompt, j.seed) for j in jobs] == [
        (p, s) for p in ("a corgi wagging its tail", "a robot waving") for s in (0, 1, 2)
    ]
    assert len({j.name for j in jobs}) == 6
    (tmp_path / "meshes").mkdir()
    jsonl = tmp_path / "prompts.jsonl"
    jsonl.write_text(
        '{"prompt": "a box hopping", "seed": 7, "frames": 5, "mesh": "meshes/box.obj", '
        '"set": ["dynamic.steps=3"]}\n# skipped\n{"prompt": "a flag"}\n'
    )
    box, flag = make_jobs(read_prompts(jsonl), seeds=(0, 1), overrides=("threads=1",))[:2]
    assert (box.seed, box.frames, box.kind) == (7, 5, "animate")
    assert box.mesh == str((tmp_path / "meshes" / "box.obj").resolve())
    assert box.overrides == ("threads=1", "dynamic.steps=3")  # the command's, then the line's
    assert (flag.kind, flag.seed) == ("generate", 0)
    assert len(make_jobs(read_prompts(jsonl), seeds=(0, 1))) == 3  # the box has its own seed


def test_job_names_are_stable_and_follow_every_setting():
    job = Job(prompt="a corgi wagging its tail", seed=0, preset="cpu-tiny")
    # the same job maps to the same directory in every version (a resumed batch finds it)
    assert job.name == "a-corgi-wagging-its-tail-s0-bbfa68e3"
    assert Job(prompt="a corgi wagging its tail", seed=1, preset="cpu-tiny").name == (
        "a-corgi-wagging-its-tail-s1-3aad6cda"
    )
    variants = [
        Job(prompt="a corgi wagging its tail", seed=0, preset="paper"),
        Job(prompt="a corgi wagging its tail", seed=0, preset="cpu-tiny", frames=8),
        Job(prompt="a corgi wagging its tail", seed=0, preset="cpu-tiny", mesh="/m.obj"),
        Job(prompt="a corgi wagging its tail", seed=0, preset="cpu-tiny", overrides=("a=1",)),
        Job(prompt="A corgi wagging its tail!", seed=0, preset="cpu-tiny"),
    ]
    names = {v.name for v in variants}
    assert len(names) == 5 and job.name not in names
    assert slug("Ünïcode -- only!!") == "n-code-only" and slug("???") == "job"
    assert len(slug("x" * 100)) == 40


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ('{"prompt": "x", "sed": 1}\n', "unknown key 'sed'"),
        ('{"prompt": ""}\n', "non-empty string"),
        ('{"prompt": "x", "seed": "1"}\n', "'seed' must be an integer"),
        ('{"prompt": "x", "set": [1]}\n', "key=value strings"),
        ("not json\n", "not JSON"),
        ('{"prompt": "x"}\n{"prompt": "x"}\n', "line 2 repeats the job of line 1"),
        ("# only a comment\n", "holds no prompt"),
    ],
)
def test_bad_prompt_files_are_rejected_with_their_line(tmp_path, content, message):
    path = tmp_path / "p.jsonl"
    path.write_text(content)
    with pytest.raises(ConfigError, match=message):
        make_jobs(read_prompts(path))


def test_the_papers_user_study_prompts_ship_as_a_prompt_set():
    lines = read_prompts(prompt_set_path("paper-user-study"))
    assert len(lines) == 48
    assert lines[0].prompt == "A bee fluttering its wings fast."
    assert lines[-1].prompt == "Volcano eruption."
    shared = Path(__file__).resolve().parents[2] / "shared" / "paper-prompts.txt"
    if shared.is_file():  # the list the set was taken from, where this checkout has it
        assert [p.prompt for p in lines] == [p.prompt for p in read_prompts(shared)]
    with pytest.raises(ConfigError, match="known: paper-user-study"):
        prompt_set_path("paper")


def test_missing_weights_stop_the_batch_before_any_job(tmp_path, monkeypatch, capsys):
    # the paper's 48 prompts × 2 seeds resolve; the paper's models are not in this cache
    monkeypatch.setenv("HF_HOME", str(tmp_path / "empty-cache"))
    out = tmp_path / "batch"
    args = ["batch", "--prompt-set", "paper-user-study", "--seeds", "0,1", "--out", str(out)]
    assert main(args) == 2
    assert "textmesh4d models download" in capsys.readouterr().err
    assert not out.exists()
    prompts = tmp_path / "p.txt"
    prompts.write_text("a cat\n")
    with pytest.raises(ConfigError, match="unknown config key"):
        make_jobs(read_prompts(prompts), overrides=("static.stepz=1",))[0].config()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([], "give a prompt file or --prompt-set NAME"),
        (["--prompt-set", "paper-user-study"], "give the batch directory: --out DIR"),
        (["--prompt-set", "paper-user-study", "--out", "x", "--seeds", "0,a"], "--seeds '0,a'"),
        (["--prompt-set", "nope", "--out", "x"], "unknown prompt set 'nope'"),
        (["--status", "."], "is not a batch directory (no manifest.jsonl)"),
    ],
)
def test_bad_batch_commands_are_one_line_errors(args, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["batch", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_a_folder_that_is_not_a_batch_needs_force(tmp_path, capsys):
    prompts = tmp_path / "p.txt"
    prompts.write_text("a cat\n")
    out = tmp_path / "busy"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(["batch", str(prompts), "--out", str(out), "--preset", "cpu-tiny"]) == 2
    assert "holds no manifest.jsonl; pass --force" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_curve_svg_puts_the_values_on_the_plot():
    svg = curve_svg("dynamic/total", [3.0, None, 1.0, float("nan"), 2.0], 108, 56, 100)
    # x = 4 + 100 i / 4 over the 5 steps; y = 16 + 36 (3 - v) / 2 between the min and max
    assert '<polyline points="4.0,16.0 54.0,52.0 104.0,34.0"/>' in svg
    assert "1 … 3" in svg and "<title>dynamic/total: 3 steps" in svg
    assert curve_svg("x", [None, float("nan")], 108, 56, 100) == ""
    assert '<circle cx="4.0" cy="16.0" r="2.5"/>' in curve_svg("x", [5.0], 108, 56, 100)
    # 1000 steps at most 10 points: every 100th, and the last one
    long = curve_svg("x", [float(i) for i in range(1000)], 108, 56, 10)
    points = long.split('points="')[1].split('"')[0].split()
    assert len(points) == 11 and points[0] == "4.0,52.0" and points[-1] == "104.0,16.0"


def test_summarize_run_reads_the_runs_metrics(tmp_path):
    run = tmp_path / "job-s0-1"
    run.mkdir()
    metrics = {
        "stage": "done",
        "finished": True,
        "wall_time_seconds": {"setup": 1.5, "static": 2.0, "dynamic": 0.25},
        "peak_memory": {
            "cpu_max_rss_bytes": 3 * 2**30,
            "cuda_max_allocated_bytes": 2**30,  # the last phase's: the pipeline resets it per phase
            "phases": {
                "static": {"peak_rss_mib": 3072.0, "cuda_peak_allocated_mib": 5120.0},
                "dynamic": {"peak_rss_mib": 2048.0, "cuda_peak_allocated_mib": 1024.0},
            },
        },
        "exports": {"glb": "animation.glb"},
        "clip": {"clip_score": None, "reason": "not cached"},
        "geometry": {"jitter_mean": 0.5, "flipped_fraction_mean": 0.0, "volume_ratio_mean": None},
    }
    (run / "metrics.json").write_text(json.dumps(metrics))
    entry = ManifestEntry(job=run.name, prompt="p", seed=0, run_dir=run.name)
    entry.peak_memory = {"cpu_max_rss_bytes": 1}  # the task's measurement: the run's wins
    out = summarize_run(entry, tmp_path)
    assert out.stage == "done" and out.wall_time_seconds == 3.75
    assert out.peak_memory == {
        "cpu_max_rss_bytes": 3 * 2**30,
        "cuda_max_allocated_bytes": 5 * 2**30,
    }
    assert out.exports == {"glb": f"{run.name}/animation.glb"}
    assert (out.clip_score, out.clip_reason) == (None, "not cached")
    assert out.geometry == {
        "flipped_fraction": 0.0,
        "edge_distortion": None,
        "jitter": 0.5,
        "volume_ratio": None,
    }
    assert run_state(run) == "done"
    missing = ManifestEntry(job="x", prompt="p", seed=0, run_dir="x", peak_memory={"a_bytes": 2})
    assert summarize_run(missing, tmp_path) == missing  # no metrics: the entry as it was


def test_a_finished_run_keeps_its_own_attempt_record_in_the_plan(tmp_path):
    # three finished runs: one whose end no manifest heard (a driver killed at that moment),
    # one killed after the pipeline ended but before its record was completed, one from before
    # runs kept a record
    prompts = tmp_path / "prompts.txt"
    prompts.write_text("a cat\na dog\na fish\n")
    jobs = make_jobs(read_prompts(prompts), preset="cpu-tiny")
    heard = dict(node="10.0.0.9", node_id="old", cuda_visible_devices="1", started_at=1.0)
    heard.update(ended_at=2.0, attempt_seconds=1.0)
    write_manifest(
        tmp_path,
        [ManifestEntry(job=j.name, prompt=j.prompt, seed=0, run_dir=j.name, **heard) for j in jobs],
    )
    for job in jobs:
        (tmp_path / job.name).mkdir()
        (tmp_path / job.name / "metrics.json").write_text('{"finished": true, "stage": "done"}')
    full = dict(node="10.0.0.2", node_id="n2", cuda_visible_devices="", started_at=5.0)
    full.update(ended_at=9.5, attempt_seconds=4.25, peak_memory={"cpu_max_rss_bytes": 7})
    write_attempt(tmp_path / jobs[0].name, full)
    started = dict(node="10.0.0.3", node_id="n3", cuda_visible_devices="0", started_at=6.0)
    write_attempt(tmp_path / jobs[1].name, started)
    entries, _ = plan_batch(jobs, tmp_path, force=False)
    assert [e.status for e in entries] == ["done"] * 3
    for key in ATTEMPT_KEYS:
        assert getattr(entries[0], key) == full[key], key
        assert getattr(entries[1], key) == started.get(key), key  # none of the older attempt's
        assert getattr(entries[2], key) == heard.get(key), key
    assert read_attempt(tmp_path / jobs[2].name) == {}
    (tmp_path / jobs[2].name / "attempt.json").write_text("[1, 2")  # not JSON: no record
    assert read_attempt(tmp_path / jobs[2].name) == {}


def test_status_table_lists_every_job_and_counts_them():
    entries = [
        ManifestEntry(job="a-s0-1", prompt="a", seed=0, status="done", wall_time_seconds=12.25),
        ManifestEntry(job="b-s0-2", prompt="b", seed=0, status="failed", error="no faces"),
        ManifestEntry(job="c-s0-3", prompt="c", seed=0),
    ]
    table = status_table(entries).splitlines()
    assert table[0].split() == ["job", "status", "stage", "wall", "s", "peak", "MiB", "clip"] + [
        "flipped",
        "jitter",
    ]
    assert table[1].split()[:4] == ["a-s0-1", "done", "-", "12.2"]
    assert "  b-s0-2: no faces" in table
    assert table[-1] == "1 done, 1 failed, 0 running, 1 pending of 3 jobs"


# --------------------------------------------------------------------------- on Ray
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3_server():
    """moto's S3 server on a free loopback port, its bucket ``test-bucket``, and the standard
    AWS variables pointing at it (set before the cluster starts: Ray's workers inherit them)."""
    try:  # the `dev` extra's; without them only the object-storage tests are skipped
        import boto3
        import moto.server as moto_server
        import s3fs  # noqa: F401
    except ImportError:
        yield None
        return

    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # a line per request otherwise
    port = _free_port()
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    env = {
        "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}",
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
    }
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        boto3.client("s3").create_bucket(Bucket="test-bucket")
        yield env
    finally:
        for k, v in saved.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
        server.stop()


@pytest.fixture(scope="module")
def cluster(s3_server):
    """A local Ray cluster of 2 CPUs and 2 GPUs that only Ray's scheduler sees (no device is
    used: Ray reserves ``num_gpus`` and sets CUDA_VISIBLE_DEVICES) for this module; yields its
    address. Its workers reach the module's S3 server through the AWS variables."""
    import ray

    temp = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # short: Ray's socket paths are limited
    ray.init(
        num_cpus=2,
        num_gpus=2,
        include_dashboard=False,
        log_to_driver=False,
        configure_logging=False,  # Ray's handler would outlive pytest's captured stderr
        object_store_memory=128 * 2**20,
        _temp_dir=temp,
        # keep this driver's idle workers (and their imports) while a second driver runs
        _system_config={"num_workers_soft_limit": 6},
    )
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


@pytest.fixture(scope="module")
def prompt_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("prompts") / "four.jsonl"
    path.write_text("".join(json.dumps(p) + "\n" for p in PROMPTS))
    return path


def batch_args(prompts: Path, out: Path | str, address: str, gpus: str = "0") -> list[str]:
    """The batch command; by default its jobs take none of the cluster's (declared) GPUs."""
    return [
        "batch",
        str(prompts),
        "--out",
        str(out),
        "--preset",
        "cpu-tiny",
        "--address",
        address,
        "--quiet",
        "--gpus-per-job",
        gpus,
        *SETS,
    ]


@pytest.fixture(scope="module")
def whole(cluster, prompt_file, tmp_path_factory):
    """The four jobs run as one uninterrupted batch, one (declared) GPU and half a CPU each: the
    GPUs decide how many run at once."""
    out = tmp_path_factory.mktemp("batch") / "whole"
    start = time.perf_counter()
    args = [*batch_args(prompt_file, out, cluster, gpus="1"), "--cpus-per-job", "0.5"]
    assert main(args) == 0
    return out, time.perf_counter() - start


def _files(run_dir: Path) -> dict[str, tuple[str, int]]:
    return {
        str(p.relative_to(run_dir)): (
            hashlib.sha256(p.read_bytes()).hexdigest(),
            p.stat().st_mtime_ns,
        )
        for p in sorted(run_dir.rglob("*"))
        if p.is_file()
    }


def _wait_for(predicate) -> None:
    """Until ``predicate()`` holds; failing after 30 s."""
    deadline = time.monotonic() + 30
    while not predicate():
        assert time.monotonic() < deadline
        time.sleep(0.02)


def _held(paths: list[Path]) -> bool:
    """Whether a process (a killed driver's task that Ray has not stopped yet) holds one of
    ``paths`` (run directories, or scratch folders' lock files): :func:`rundir.hold`."""
    for path in paths:
        try:
            with hold(path, 0.0, lambda: "held"):
                pass
        except RunInUseError:
            return True
    return False


def _same_results(a: Path, b: Path) -> None:
    left, right = load_file(a / "result.safetensors"), load_file(b / "result.safetensors")
    assert left.keys() == right.keys()
    for key in left:
        assert torch.equal(left[key], right[key]), (a.name, key)
    assert (a / "animation.glb").read_bytes() == (b / "animation.glb").read_bytes()


ON_RAY = pytest.mark.xdist_group("ray-batch")
"""The Ray tests share the cluster and the uninterrupted batch: one xdist worker runs them."""


@ON_RAY
def test_a_batch_of_four_prompts_finishes_with_four_valid_glbs(whole, prompt_file, cluster, capsys):
    out, seconds = whole
    entries = read_manifest(out)
    assert [e.prompt for e in entries] == [p["prompt"] for p in PROMPTS]
    assert [e.status for e in entries] == ["done"] * 4
    for e in entries:
        assert e.run_dir == e.job and e.error is None and e.stage == "done"
        assert set(e.exports) == {"glb", "gif", "png"}
        frames = 4
        seq = read_sequence(out / e.exports["glb"])
        assert seq.frames.shape[0] == frames and seq.frames.isfinite().all()
        result = load_file(out / e.run_dir / "result.safetensors")
        assert torch.allclose(seq.frames, result["frames"], atol=1e-5)
        assert e.peak_memory["cpu_max_rss_bytes"] > 100 * 2**20
        assert e.wall_time_seconds > 0 and e.attempt_seconds > 0
        assert e.clip_score is None and "models download" in e.clip_reason
        metrics = json.loads((out / e.run_dir / "metrics.json").read_text())
        assert e.peak_memory["cpu_max_rss_bytes"] == metrics["peak_memory"]["cpu_max_rss_bytes"]
        assert e.geometry["jitter"] == metrics["geometry"]["jitter_mean"]
        assert e.geometry["flipped_fraction"] == metrics["geometry"]["flipped_fraction_mean"]
        attempt = read_attempt(out / e.run_dir)  # the task's record: what it returned
        assert attempt.keys() == set(ATTEMPT_KEYS)
        for key in set(ATTEMPT_KEYS) - {"peak_memory"}:  # the manifest's peaks: the run's
            assert attempt[key] == getattr(e, key), key
        assert attempt["started_at"] < attempt["ended_at"]
    curves = json.loads((out / entries[1].run_dir / "metrics.json").read_text())["loss_curves"]
    assert (
        len(curves["dynamic/total"]) == LONG_STEPS
    )  # the line's own set applies after the command's
    # the same command again: every job is finished, nothing runs, nothing is rewritten
    before = {e.job: _files(out / e.run_dir) for e in entries}
    capsys.readouterr()
    assert main([*batch_args(prompt_file, out, cluster, gpus="1"), "--cpus-per-job", "0.5"]) == 0
    assert "4 done, 0 failed of 4 jobs" in capsys.readouterr().out
    assert {e.job: _files(out / e.run_dir) for e in entries} == before
    assert read_manifest(out) == entries  # the plan of finished jobs changes none of their fields
    assert main(["batch", "--status", str(out)]) == 0
    table = capsys.readouterr().out
    assert table.strip().endswith("4 done, 0 failed, 0 running, 0 pending of 4 jobs")
    assert all(e.job in table for e in entries)
    print(f"uninterrupted batch of 4: {seconds:.1f} s")


@ON_RAY
def test_sigkill_of_the_driver_then_the_same_command_finishes_the_batch(
    whole, prompt_file, cluster, tmp_path
):
    reference, _ = whole
    out = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    args = batch_args(prompt_file, out, cluster)
    proc = subprocess.Popen(
        [sys.executable, "-m", "textmesh4d", *args],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    done: list[ManifestEntry] = []
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None and not done:
        if (out / "manifest.jsonl").exists():  # replaced atomically on every change
            # a run's own metrics say it finished at once; the manifest only at the driver's
            # next look, by when the long job may have finished too
            done = [e for e in read_manifest(out) if run_state(out / e.run_dir) == "done"]
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate()
    errors = [e.error for e in read_manifest(out)] if (out / "manifest.jsonl").exists() else []
    assert done, (proc.returncode, errors, err.decode()[-3000:])
    assert proc.returncode == -signal.SIGKILL
    # Ray stops the dead driver's tasks; wait until no run directory changes any more
    snapshot = None
    for _ in range(100):  # until no run directory is held or changes (checkpoints are 2 s apart)
        now = {p.name: _files(p) for p in out.iterdir() if p.is_dir()}
        if now == snapshot and not _held([p for p in out.iterdir() if p.is_dir()]):
            break
        snapshot = now
        time.sleep(1.0)
    states = {e.job: run_state(out / e.run_dir) for e in read_manifest(out)}
    interrupted = [
        job
        for job, state in states.items()
        if state == "started" and (out / job / "checkpoints" / "latest.pt").is_file()
    ]
    assert interrupted, states  # the long job was stopped half-way, with its checkpoint
    finished = {e.job: _files(out / e.run_dir) for e in done}

    assert main(args) == 0  # the same command again
    entries = read_manifest(out)
    assert [e.status for e in entries] == ["done"] * 4
    for job, files in finished.items():
        assert _files(out / job) == files, job  # untouched: not recomputed, not rewritten
    for job in interrupted:
        assert "resuming at stage" in (out / job / "run.log").read_text()
    for e in entries:
        _same_results(reference / e.run_dir, out / e.run_dir)
        a = json.loads((reference / e.run_dir / "metrics.json").read_text())["loss_curves"]
        b = json.loads((out / e.run_dir / "metrics.json").read_text())["loss_curves"]
        assert a == b, e.job


@ON_RAY
def test_a_job_with_a_bad_mesh_fails_alone(cluster, tmp_path, capsys, monkeypatch):
    (tmp_path / "bad.obj").write_text("garbage\nnot a mesh\n")
    prompts = tmp_path / "meshes.jsonl"
    prompts.write_text(
        json.dumps({"prompt": "a box hopping", "mesh": str(CUBE)})
        + "\n"
        + json.dumps({"prompt": "a broken thing waving", "mesh": "bad.obj"})
        + "\n"
    )
    out = tmp_path / "batch"
    import textmesh4d.pipeline as pipeline

    checks = []
    check_priors = pipeline.check_priors
    monkeypatch.setattr(pipeline, "check_priors", lambda c: checks.append(c) or check_priors(c))
    assert main(batch_args(prompts, out, cluster)) == 1
    assert len(checks) == 1  # the driver checks the models once for both jobs
    printed = capsys.readouterr().out
    good, bad = read_manifest(out)
    assert (good.status, good.kind, good.error) == ("done", "animate", None)
    assert read_sequence(out / good.exports["glb"]).frames.shape[0] == 4
    assert bad.status == "failed" and bad.kind == "animate"
    assert bad.error == f"{tmp_path / 'bad.obj'}: no faces (not a mesh?)"
    assert not (out / bad.run_dir).exists()  # refused before its run directory was made
    assert "1 done, 1 failed of 2 jobs" in printed and bad.error in printed
    # --force runs every job again, the finished one too, to the same result
    result = out / good.run_dir / "result.safetensors"
    first, stamp = load_file(result), result.stat().st_mtime_ns
    assert main([*batch_args(prompts, out, cluster), "--force"]) == 1
    assert result.stat().st_mtime_ns != stamp
    again = load_file(result)
    assert all(torch.equal(first[k], again[k]) for k in first) and first.keys() == again.keys()


@ON_RAY
def test_report_writes_one_entry_per_job_and_the_csv_of_the_manifests_numbers(whole, capsys):
    out, _ = whole
    assert main(["report", str(out)]) == 0
    assert "report.html" in capsys.readouterr().out
    entries = read_manifest(out)
    lines = (out / "report.csv").read_text().splitlines()
    assert lines[0].split(",") == list(CSV_COLUMNS)
    rows = list(csv.DictReader(lines))
    assert [r["job"] for r in rows] == [e.job for e in entries]
    for row, e in zip(rows, entries):
        assert float(row["jitter"]) == e.geometry["jitter"]
        assert float(row["wall_time_seconds"]) == e.wall_time_seconds
        assert row["status"] == "done" and row["clip_score"] == ""
    page = (out / "report.html").read_text()
    assert page.count('<section class="entry"') == 4
    assert 'src="http' not in page and "<script src" not in page  # nothing from a network
    # one run directory makes a report of one entry, written inside it
    single, _ = write_report(out / entries[0].run_dir)
    assert single.read_text().count('<section class="entry"') == 1


@ON_RAY
@pytest.mark.browser
@pytest.mark.skipif(
    not CHROMIUM.exists(), reason="needs headless Chromium at /usr/bin/chromium (make browser)"
)
def test_report_page_in_headless_chromium_shows_every_job_and_sorts(whole):
    from playwright.sync_api import sync_playwright

    out, _ = whole
    if not (out / "report.html").is_file():
        write_report(out)
    entries = read_manifest(out)
    problems: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            view = browser.new_page()
            view.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
            view.on("pageerror", lambda e: problems.append(str(e)))
            view.goto((out / "report.html").as_uri())
            view.wait_for_load_state("load")
            assert view.locator("section.entry").count() == 4
            shown = view.eval_on_selector_all("section.entry", "s => s.map(e => e.dataset.job)")
            assert shown == [e.job for e in entries]
            sizes = view.eval_on_selector_all("img", "s => s.map(i => i.naturalWidth)")
            assert len(sizes) == 8 and min(sizes) > 0  # every preview and sheet loaded
            assert view.locator("svg.curve").count() == 12
            order = lambda: view.eval_on_selector_all(  # noqa: E731
                "#summary tbody tr", "r => r.map(e => e.dataset.job)"
            )
            by_jitter = sorted(entries, key=lambda e: e.geometry["jitter"])
            view.click("#summary th:has-text('jitter')")
            assert order() == [e.job for e in by_jitter]
            view.click("#summary th:has-text('jitter')")
            assert order() == [e.job for e in reversed(by_jitter)]
        finally:
            browser.close()
    assert problems == []


# --------------------------------------------------------------------------- object storage
BUCKET = "test-bucket"


def _bucket(prefix: str) -> dict[str, tuple[str, object]]:
    """Key (relative to ``prefix``) → (ETag, LastModified) of every object under it."""
    import boto3

    client = boto3.client("s3")
    out = {}
    for page in client.get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=prefix):
        for o in page.get("Contents", []):
            out[o["Key"][len(prefix) + 1 :]] = (o["ETag"], o["LastModified"])
    return out


def _get(key: str) -> bytes | None:
    import boto3

    try:
        return boto3.client("s3").get_object(Bucket=BUCKET, Key=key)["Body"].read()
    except boto3.client("s3").exceptions.NoSuchKey:
        return None


def _s3_manifest(prefix: str) -> list[ManifestEntry]:
    data = _get(f"{prefix}/manifest.jsonl")
    lines = (data or b"").decode().splitlines()
    return [ManifestEntry.from_dict(json.loads(line)) for line in lines if line.strip()]


def _need_s3(server) -> None:
    if server is None:
        pytest.skip("needs s3fs and moto[server] (the dev extra)")


@pytest.fixture(scope="module")
def s3_batch(whole, cluster, s3_server, tmp_path_factory):
    """Three jobs to s3://test-bucket/runs: the driver SIGKILLed once the first job is done,
    then the same command again. Returns what the bucket held between the two."""
    _need_s3(s3_server)
    folder = tmp_path_factory.mktemp("s3")
    prompts = folder / "three.jsonl"
    prompts.write_text("".join(json.dumps(p) + "\n" for p in PROMPTS[:3]))
    uri = f"s3://{BUCKET}/runs"
    args = batch_args(prompts, uri, cluster)
    proc = subprocess.Popen(
        [sys.executable, "-m", "textmesh4d", *args],
        env={**os.environ, "PYTHONPATH": str(SRC)},
        cwd=folder,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    done: list[ManifestEntry] = []
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None and not done:
        # a run's metrics in the bucket say it finished at once (uploaded last); the manifest
        # only after the driver's next look, by when the long job may have finished too
        done = [
            e
            for e in _s3_manifest("runs")
            if json.loads(_get(f"runs/{e.job}/metrics.json") or b"{}").get("finished")
        ]
        time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate()
    assert done, (proc.returncode, err.decode()[-3000:])
    from textmesh4d.batch.storage import scratch_lock

    snapshot = None
    scratch = [scratch_lock(f"{uri}/{e.job}") for e in _s3_manifest("runs")]
    for _ in range(100):  # until the killed driver's tasks have ended (they hold their scratch)
        now = _bucket("runs")
        if now == snapshot and not _held(scratch):
            break
        snapshot = now
        time.sleep(1.0)
    interrupted = [
        e.job
        for e in _s3_manifest("runs")
        if f"{e.job}/checkpoints/latest.pt" in snapshot
        and not json.loads(_get(f"runs/{e.job}/metrics.json") or b"{}").get("finished")
    ]
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        code = main(args)
    finally:
        os.chdir(cwd)
    return uri, folder, code, snapshot, [e.job for e in done], interrupted


@ON_RAY
def test_a_batch_to_s3_resumes_after_sigkill_and_ends_with_every_run_in_the_bucket(
    s3_batch, whole, tmp_path, capsys
):
    uri, folder, code, snapshot, done, interrupted = s3_batch
    reference, _ = whole
    assert code == 0
    assert not (folder / "s3:").exists()  # nothing written to a local folder named after the URL
    entries = _s3_manifest("runs")
    assert [e.prompt for e in entries] == [p["prompt"] for p in PROMPTS[:3]]
    assert [e.status for e in entries] == ["done"] * 3
    assert {e.cuda_visible_devices for e in entries} == {""}  # --gpus-per-job 0 on a GPU cluster
    assert interrupted, snapshot.keys()  # the long job was stopped with its checkpoint uploaded
    now = _bucket("runs")
    for job in done:  # finished before the kill: not one object rewritten
        mine = {k: v for k, v in snapshot.items() if k.startswith(f"{job}/")}
        assert mine and {k: now[k] for k in mine} == mine, job
    for job in interrupted:
        assert b"resuming at stage" in _get(f"runs/{job}/run.log")
    for e in entries:
        assert json.loads(_get(f"runs/{e.job}/metrics.json"))["finished"] is True
        assert {"glb", "gif", "png"} <= set(e.exports)
        local = tmp_path / e.job
        local.mkdir()
        for name in ("result.safetensors", "animation.glb"):
            (local / name).write_bytes(_get(f"runs/{e.job}/{name}"))
        _same_results(reference / e.run_dir, local)  # as if never interrupted
        assert not any(k.startswith(f"{e.job}/.") or "/.tmp" in k for k in now if e.job in k)
    for e in entries:  # every scratch copy removed, the killed attempt's too (same folder)
        digest = hashlib.sha256(f"{uri}/{e.job}".encode()).hexdigest()[:16]
        assert not (Path(tempfile.gettempdir()) / f"textmesh4d-job-{digest}").exists()
    assert main(["batch", "--status", uri]) == 0
    assert (
        capsys.readouterr().out.strip().endswith("3 done, 0 failed, 0 running, 0 pending of 3 jobs")
    )


@ON_RAY
def test_report_of_an_s3_batch_writes_the_page_into_the_bucket(s3_batch, capsys):
    uri = s3_batch[0]
    assert main(["report", uri]) == 0
    assert f"wrote {uri}/report.html" in capsys.readouterr().out
    page = _get("runs/report.html").decode()
    assert page.count('<section class="entry"') == 3
    for e in _s3_manifest("runs"):  # the previews the bucket holds, by their relative paths
        assert f'src="{e.exports["gif"]}"' in page
    rows = list(csv.DictReader(_get("runs/report.csv").decode().splitlines()))
    assert [r["status"] for r in rows] == ["done"] * 3


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize(
    ("uri", "message"),
    [
        ("nope://bucket/runs", "--out nope://bucket/runs: unknown storage scheme 'nope'"),
        ("gs://bucket/runs", "--out gs://bucket/runs: Please install gcsfs"),
    ],
)
def test_an_unsupported_url_is_refused_before_any_work(uri, message, tmp_path, monkeypatch, capsys):
    if message.endswith("gcsfs"):
        pytest.importorskip("fsspec")
        if __import__("importlib").util.find_spec("gcsfs") is not None:
            pytest.skip("gcsfs is installed: gs:// is supported here")
    monkeypatch.chdir(tmp_path)
    prompts = tmp_path / "p.txt"
    prompts.write_text("a cat\n")
    assert main(["batch", str(prompts), "--out", uri, "--preset", "cpu-tiny"]) == 2
    assert message in _one_line_error(capsys)
    assert list(tmp_path.iterdir()) == [prompts]  # no folder named after the URL


def test_a_scratch_run_waits_for_another_task_of_its_job_on_this_node(s3_server):
    _need_s3(s3_server)
    from textmesh4d.batch.storage import scratch_folder, scratch_run

    url = f"s3://{BUCKET}/held/job"
    scratch = scratch_folder(url)
    lock = scratch.with_name(scratch.name + ".lock")
    with hold(lock, 0.0, str):  # a killed driver's task of the same job, still running here
        (scratch / "held" / "job").mkdir(parents=True, exist_ok=True)
        mine = scratch / "held" / "job" / "checkpoint.pt"
        mine.write_bytes(b"its own")
        start = time.monotonic()
        with pytest.raises(RunInUseError, match=f"^{url} is being run by another task on this"):
            with scratch_run(url, wait_seconds=0.5):
                pass
        assert time.monotonic() - start >= 0.5
        assert mine.read_bytes() == b"its own"  # its scratch copy was not removed under it
    with scratch_run(url, wait_seconds=0.0) as (local, _):
        (local / "config.json").write_text("{}")
    assert _get("held/job/config.json") == b"{}" and not scratch.exists()


def test_a_failed_upload_is_tried_again_and_a_lasting_one_fails_the_job_in_one_line(
    s3_server, monkeypatch
):
    _need_s3(s3_server)
    from textmesh4d.batch import storage
    from textmesh4d.batch.storage import Store, scratch_run

    monkeypatch.setattr(storage, "UPLOAD_RETRY_SECONDS", 0.05)
    monkeypatch.setattr(storage, "FINAL_UPLOAD_TRIES", 3)
    put, refusals, tries = Store.put_file, [0], []

    def refusing(self, local, rel):
        tries.append(rel)
        if refusals[0] > 0:
            refusals[0] -= 1
            raise StorageError(f"cannot write {self.url(rel)}: the connection was reset")
        return put(self, local, rel)

    monkeypatch.setattr(Store, "put_file", refusing)

    # two refusals in a row: the checkpoint goes up on the third try, while the job runs
    refusals[0] = 2
    with scratch_run(f"s3://{BUCKET}/flaky/job") as (local, uploader):
        (local / "checkpoints").mkdir(parents=True, exist_ok=True)
        (local / "checkpoints" / "latest.pt").write_bytes(b"step 10")
        _wait_for(lambda: uploader.failures == 0 and uploader.seen is not None)
        assert _get("flaky/job/checkpoints/latest.pt") == b"step 10" and uploader.error is None
        assert tries.count("job/checkpoints/latest.pt") == 3
        (local / "metrics.json").write_text('{"finished": true}')
    assert _get("flaky/job/metrics.json") == b'{"finished": true}'

    # a store that stays away: the job ends with the store's one line; the last checkpoint
    # that went up stays there to resume from
    with pytest.raises(StorageError, match=r"^cannot write s3://test-bucket/flaky/job/\S+: the"):
        with scratch_run(f"s3://{BUCKET}/flaky/job") as (local, uploader):
            refusals[0] = 10**6
            (local / "checkpoints" / "latest.pt").write_bytes(b"step 20")
            _wait_for(lambda: uploader.failures >= 2)
    assert _get("flaky/job/checkpoints/latest.pt") == b"step 10"


def test_the_url_shows_a_run_finished_only_once_all_of_it_is_there(s3_server):
    _need_s3(s3_server)
    from textmesh4d.batch.storage import scratch_run

    with scratch_run(f"s3://{BUCKET}/ending/job") as (local, uploader):
        (local / "checkpoints").mkdir(parents=True, exist_ok=True)
        (local / "metrics.json").write_text('{"stage": "dynamic"}')
        checkpoint = local / "checkpoints" / "latest.pt"
        checkpoint.write_bytes(b"step 50")
        _wait_for(lambda: uploader.seen == checkpoint.stat().st_mtime_ns)  # its round is over
        assert _get("ending/job/metrics.json") == b'{"stage": "dynamic"}'
        # the pipeline's end: exports, the done checkpoint, metrics that say finished
        (local / "animation.glb").write_bytes(b"glTF")
        (local / "metrics.json").write_text('{"stage": "done", "finished": true}')
        stamp = checkpoint.stat().st_mtime_ns
        checkpoint.write_bytes(b"done")
        os.utime(checkpoint, ns=(stamp + 10**9, stamp + 10**9))  # newer, however coarse the clock
        _wait_for(lambda: uploader.seen == checkpoint.stat().st_mtime_ns)  # its round is over
        assert _get("ending/job/checkpoints/latest.pt") == b"done"
        assert _get("ending/job/metrics.json") == b'{"stage": "dynamic"}'  # not yet finished
        assert _get("ending/job/animation.glb") is None
    assert _get("ending/job/metrics.json") == b'{"stage": "done", "finished": true}'
    assert _get("ending/job/animation.glb") == b"glTF"
    assert not any(".metrics-upload" in k for k in _bucket("ending"))


def test_s3_faults_are_one_line_errors_before_any_job(s3_server, tmp_path, monkeypatch, capsys):
    _need_s3(s3_server)
    import boto3
    import s3fs
    from moto import settings

    prompts = tmp_path / "p.txt"
    prompts.write_text("a cat\n")

    def batch(uri: str) -> int:
        s3fs.S3FileSystem.clear_instance_cache()  # it caches a client with the credentials
        return main(["batch", str(prompts), "--out", uri, "--preset", "cpu-tiny", "--quiet"])

    code = StorageError.exit_code
    assert batch("s3://no-such-bucket/runs") == code
    assert _one_line_error(capsys) == (
        "error: cannot write s3://no-such-bucket/runs: the bucket does not exist; "
        "fix that and run the command again"
    )
    # a user who may list and read the bucket but not write to it (moto checks IAM policies
    # once its authentication is on)
    iam = boto3.client("iam")
    iam.create_user(UserName="reader")
    read_only = {
        "Version": "2012-10-17",
        "Statement": [
            {
                "Effect": "Allow",
                "Action": ["s3:ListBucket", "s3:GetObject"],
                "Resource": [f"arn:aws:s3:::{BUCKET}", f"arn:aws:s3:::{BUCKET}/*"],
            }
        ],
    }
    iam.put_user_policy(UserName="reader", PolicyName="read", PolicyDocument=json.dumps(read_only))
    key = iam.create_access_key(UserName="reader")["AccessKey"]
    with monkeypatch.context() as m:
        m.setattr(settings, "INITIAL_NO_AUTH_ACTION_COUNT", 0)
        m.setenv("AWS_ACCESS_KEY_ID", key["AccessKeyId"])
        m.setenv("AWS_SECRET_ACCESS_KEY", key["SecretAccessKey"])
        assert batch(f"s3://{BUCKET}/denied") == code
    assert _one_line_error(capsys) == (
        f"error: cannot write s3://{BUCKET}/denied: no permission to write there; "
        "fix that and run the command again"
    )
    with monkeypatch.context() as m:
        for name in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"):
            m.delenv(name)
        m.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "none"))
        m.setenv("AWS_CONFIG_FILE", str(tmp_path / "none"))
        m.setenv("AWS_EC2_METADATA_DISABLED", "true")
        assert batch(f"s3://{BUCKET}/anonymous") == code
    assert "no credentials (set AWS_ACCESS_KEY_ID" in _one_line_error(capsys)
    s3fs.S3FileSystem.clear_instance_cache()
    assert not [k for k in _bucket("denied")] and not [k for k in _bucket("anonymous")]


@ON_RAY
def test_a_job_whose_run_directory_refuses_writes_fails_with_the_storage_line(
    cluster, tmp_path, capsys
):
    # root ignores file modes: an immutable folder (chattr +i) refuses root's writes too
    if shutil.which("chattr") is None:
        pytest.skip("needs chattr(1)")
    prompts = tmp_path / "p.jsonl"
    prompts.write_text(json.dumps(PROMPTS[0]) + "\n")
    out = tmp_path / "batch"
    job = make_jobs(read_prompts(prompts), preset="cpu-tiny", overrides=tuple(TINY))[0]
    (out / job.name).mkdir(parents=True)
    if subprocess.run(["chattr", "+i", str(out / job.name)], capture_output=True).returncode:
        pytest.skip("this file system does not take chattr +i")
    try:
        assert main([*batch_args(prompts, out, cluster), "--force"]) == 1
    finally:
        subprocess.run(["chattr", "-i", str(out / job.name)], check=True)
    (entry,) = read_manifest(out)
    assert entry.status == "failed"
    assert entry.error == f"cannot write {out / job.name / 'config.json'}: permission denied"
    assert f"failed {job.name}: {entry.error}" in capsys.readouterr().out


# --------------------------------------------------------------------------- GPUs
def _overlap(a: ManifestEntry, b: ManifestEntry) -> bool:
    return a.started_at < b.ended_at and b.started_at < a.ended_at


@ON_RAY
def test_one_gpu_per_job_never_puts_two_running_jobs_on_one_id(whole, cluster):
    import ray

    out, _ = whole
    entries = read_manifest(out)
    ids = {e.cuda_visible_devices for e in entries}
    assert ids <= {"0", "1"} and len(ids) == 2  # one declared GPU each, both GPUs used
    node = ray.nodes()[0]
    assert {(e.node, e.node_id) for e in entries} == {(node["NodeManagerAddress"], node["NodeID"])}
    for i, a in enumerate(entries):
        assert a.started_at < a.ended_at
        for b in entries[i + 1 :]:
            if a.cuda_visible_devices == b.cuda_visible_devices:
                assert not _overlap(a, b), (a.job, b.job)
    # two jobs did run at once (half a CPU each: the two GPUs were the limit)
    assert sum(_overlap(a, b) for a in entries for b in entries if a is not b) >= 2


@ON_RAY
def test_half_a_gpu_per_job_runs_two_jobs_at_once_on_one_id(whole, prompt_file, cluster, tmp_path):
    reference, _ = whole
    out = tmp_path / "half"
    args = [*batch_args(prompt_file, out, cluster, gpus="0.5"), "--cpus-per-job", "0.5"]
    assert main(args) == 0
    entries = read_manifest(out)
    assert [e.status for e in entries] == ["done"] * 4
    assert {e.cuda_visible_devices for e in entries} <= {"0", "1"}
    shared = [
        (a.job, b.job)
        for i, a in enumerate(entries)
        for b in entries[i + 1 :]
        if a.cuda_visible_devices == b.cuda_visible_devices and _overlap(a, b)
    ]
    assert shared, [(e.cuda_visible_devices, e.started_at, e.ended_at) for e in entries]
    for e in entries:
        _same_results(reference / e.run_dir, out / e.run_dir)


@pytest.mark.parametrize(
    ("gpus", "message"),
    [
        (
            "0.5",
            "--gpus-per-job 0.5 shares a GPU, but preset paper has no measured peak GPU memory",
        ),
        ("1.5", "--gpus-per-job 1.5: give a whole number above 1"),
    ],
)
def test_an_unmeasured_gpu_share_is_refused_in_one_line(gpus, message):
    from textmesh4d.batch.gpus import GpuShareError, check_gpus

    with pytest.raises(GpuShareError, match=re.escape(message)):
        check_gpus(float(gpus), "paper")
    check_gpus(0.5, "cpu-tiny")  # runs on the CPU: any share fits
