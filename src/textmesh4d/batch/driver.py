"""The Ray driver of a batch: one Ray task per job, the manifest kept up to date.

:func:`run_batch` plans every job from what its run directory holds (finished: skipped;
started: resumed from its checkpoint; new: started), checks the priors' models once,
connects to Ray (a new local cluster by default, or ``address``), submits one task per job
with the job's CPUs, GPUs and ``max_retries``, and rewrites ``DIR/manifest.jsonl`` as jobs
start and finish. A job that fails with one of the project's errors is recorded as failed
with its one-line message; the other jobs go on. Ctrl-C cancels the running tasks (their
last checkpoints stay), writes the manifest and says how to continue.

:func:`execute_job` is the task: it runs in a Ray worker and decides from the run
directory what to do, so that Ray's retry of a task whose worker died resumes the job from
its last checkpoint instead of starting it again.

Example::

    jobs = make_jobs(read_prompts("prompts.txt"), preset="cpu-tiny", seeds=(0, 1))
    entries = run_batch(jobs, "runs/batch", BatchConfig(cpus_per_job=2))
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from textmesh4d.batch.jobs import Job, run_state
from textmesh4d.batch.manifest import (
    ATTEMPT_KEYS,
    MANIFEST_NAME,
    ManifestEntry,
    manifest_path,
    read_attempt,
    read_manifest,
    summarize_run,
    write_attempt,
)
from textmesh4d.batch.storage import BatchView, local_path, open_store
from textmesh4d.config import param, to_dict, validate
from textmesh4d.errors import OutputExistsError, TextMesh4DError
from textmesh4d.rundir import RunDirectory

log = logging.getLogger(__name__)

LOCAL_OBJECT_STORE_BYTES = 256 * 2**20
"""Object store of a local cluster: tasks return small dicts (results stay on disk)."""


REMOTE_POLL_SECONDS = 2.0
"""Seconds between the driver's downloads of the running jobs' metrics from object storage."""


class BatchError(TextMesh4DError):
    """A batch cannot run: its Ray cluster is unreachable or cannot hold one job."""


@dataclass
class BatchConfig:
    """How a batch runs its jobs on Ray."""

    address: str = "local"
    """Ray cluster: ``local`` starts a new local one; ``auto`` or ``HOST:PORT`` connects to a
    running cluster (``ray start --head``)."""
    gpus_per_job: float | None = param(None, ge=0)
    """GPUs reserved per job (None: 1 when the cluster has a GPU, else 0). Ray gives each task
    its own GPUs through CUDA_VISIBLE_DEVICES; a job runs on one device."""
    cpus_per_job: float = param(1.0, gt=0)
    """CPUs reserved per job."""
    max_retries: int = param(2, ge=0)
    """Times Ray runs a job again whose worker died; each retry resumes from the checkpoint."""
    force: bool = False
    """Start every job again from its beginning (finished ones too), and accept a non-empty
    output folder that is not a batch directory."""
    poll_seconds: float = param(0.5, gt=0)
    """Seconds between looks at the running jobs' run directories."""
    claim_wait_seconds: float = param(120.0, ge=0)
    """Seconds a job waits for its run directory while another process still writes it (a task
    of a killed driver that Ray has not stopped yet) before it fails with RunInUseError."""


# --------------------------------------------------------------------------- the task
def execute_job(
    config: dict[str, Any], run_dir: str, gpus: float = 0.0, wait_seconds: float = 0.0
) -> dict[str, Any]:
    """Run one job in a Ray worker: resume a started run, start a new one, skip a finished one.

    ``config`` is the job's resolved PipelineConfig as a dict, ``gpus`` the GPUs it reserved,
    ``wait_seconds`` how long it waits for a local run directory that another process holds
    (:meth:`~textmesh4d.rundir.RunDirectory.claim`); ``run_dir`` a local folder or the
    URL of the run in an object store (the job then runs in a scratch folder on this node:
    :func:`~textmesh4d.batch.storage.scratch_run`). Returns status (done/failed), error (one
    line), attempt_seconds, peak_memory (the task's own measurement, which the manifest keeps
    where the run's metrics.json has none), node, node_id, cuda_visible_devices, started_at and
    ended_at. The project's errors and any other exception become a failed status (the
    traceback of the latter goes to run.log).
    """
    import ray

    from textmesh4d.batch.storage import is_remote, scratch_run

    started_at = time.time()
    context = ray.get_runtime_context()
    gpu_ids = [str(i) for i in context.get_accelerator_ids().get("GPU", [])]
    if not gpu_ids:
        os.environ["CUDA_VISIBLE_DEVICES"] = ""  # a CPU job sees no GPU (Ray leaves it set)
    record = {
        "node": ray.util.get_node_ip_address(),
        "node_id": context.get_node_id(),
        "cuda_visible_devices": ",".join(gpu_ids),
        "started_at": started_at,
    }
    try:
        _check_device(gpus, str(config.get("preset")))
    except TextMesh4DError as exc:
        result = {"status": "failed", "error": one_line(str(exc)), "attempt_seconds": None}
        return {**result, **record, "ended_at": time.time()}
    if is_remote(run_dir):
        try:
            with scratch_run(run_dir, wait_seconds) as (local, _):
                result = _run_job(config, str(local), record)
        except TextMesh4DError as exc:  # a download or an upload failed
            result = {"status": "failed", "error": one_line(str(exc)), "attempt_seconds": None}
    else:
        result = _run_job(config, run_dir, record, wait_seconds)
    return {**record, "ended_at": time.time(), **result}


def _check_device(gpus: float, preset: str) -> None:
    """A GPU share must hold the preset's measured peak on this node's card."""
    if not 0 < gpus < 1:
        return
    import torch

    from textmesh4d.batch.gpus import check_share

    if torch.cuda.is_available():
        check_share(gpus, preset, torch.cuda.get_device_properties(0).total_memory)


def _run_job(
    config: dict[str, Any], run_dir: str, record: dict[str, Any], wait_seconds: float = 0.0
) -> dict[str, Any]:
    """The pipeline on the local run directory ``run_dir``: status, error, time, peaks (and,
    when it ran, ended_at).

    What the folder holds is read once no other process holds it (``wait_seconds``): a task
    of a killed driver may still be writing it, and may even finish it meanwhile. Once the
    pipeline has returned, ``record`` (this attempt's node, GPUs, start) and the result go to
    the run's attempt.json: the manifest's fields of a run that finished unseen by a killed
    driver come from there (:func:`plan_batch`)."""
    import torch

    from textmesh4d.config import from_dict
    from textmesh4d.memory import peak_rss_mib, reset_peak_rss
    from textmesh4d.pipeline import PipelineConfig, generate, resume

    cuda = torch.cuda.is_available()
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    reset_peak_rss()  # a worker runs many tasks: the peak is this job's
    start = time.perf_counter()
    status, error, state = "done", None, None
    try:
        if Path(run_dir).is_dir():
            with RunDirectory(run_dir, force=True).claim(wait_seconds):
                pass
        state = run_state(run_dir)
        if state == "started":
            resume(run_dir, progress=False, wait_seconds=wait_seconds)
        elif state == "new":
            generate(
                from_dict(PipelineConfig, config),
                run_dir,
                force=True,
                progress=False,
                wait_seconds=wait_seconds,
            )
    except TextMesh4DError as exc:
        status, error = "failed", one_line(str(exc))
    except Exception as exc:  # a bug or a library's failure: this job fails, the others go on
        status, error = "failed", one_line(f"{type(exc).__name__}: {exc}")
        if Path(run_dir).is_dir():
            with open(Path(run_dir) / "run.log", "a", encoding="utf-8") as f:
                f.write(traceback.format_exc())
    peak = {"cpu_max_rss_bytes": int(peak_rss_mib() * 2**20)}
    if cuda:
        peak["cuda_max_allocated_bytes"] = int(torch.cuda.max_memory_allocated())
        torch.cuda.empty_cache()
    result = {
        "status": status,
        "error": error,
        "attempt_seconds": time.perf_counter() - start,
        "peak_memory": peak,
    }
    if state in ("started", "new"):
        result["ended_at"] = time.time()
        if Path(run_dir).is_dir():  # not for a job refused before its run directory was made
            try:
                write_attempt(run_dir, {**record, **result})
            except TextMesh4DError as exc:  # the job's own result stands; the driver has it
                log.warning("%s", exc)
    return result


def one_line(text: str) -> str:
    """The first non-empty line of ``text``."""
    return next((s.strip() for s in str(text).splitlines() if s.strip()), "")


# --------------------------------------------------------------------------- the driver
def plan_batch(jobs: list[Job], out: Path, force: bool) -> tuple[list[ManifestEntry], list[dict]]:
    """Every job's manifest entry from its run directory, and its resolved config (as a dict).

    Configs are resolved (ConfigError on the first bad job) before anything is written.
    """
    configs = [to_dict(job.config()) for job in jobs]
    old: dict[str, ManifestEntry] = {}
    if manifest_path(out).is_file():
        old = {e.job: e for e in read_manifest(out)}
    entries = []
    for job, cfg in zip(jobs, configs):
        entry = ManifestEntry(
            job=job.name,
            prompt=job.prompt,
            seed=job.seed,
            kind=job.kind,
            mesh=job.mesh,
            run_dir=job.name,
        )
        run = out / job.name
        state = run_state(run)
        if force:
            pass  # every job starts again (run_batch forgets its run once the checks passed)
        elif state == "done":
            # the attempt that finished it: its own record, else what the manifest heard
            previous = old.get(job.name)
            attempt = read_attempt(run)
            for key in ATTEMPT_KEYS:
                setattr(entry, key, attempt.get(key) if attempt else getattr(previous, key, None))
            entry = summarize_run(dataclasses.replace(entry, status="done"), out)
        elif state == "started":
            try:
                saved = json.loads((run / "config.json").read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError):
                saved = {}  # not a config this project wrote
            if (saved.get("prompt"), saved.get("seed")) != (cfg["prompt"], cfg["seed"]):
                entry.status = "failed"
                entry.error = (
                    f"{run} holds the run of another job (prompt {saved.get('prompt')!r}, "
                    f"seed {saved.get('seed')}); pass --force to start this job there"
                )
            else:
                entry = summarize_run(entry, out)
        entries.append(entry)
    return entries, configs


def check_models(configs: list[dict]) -> None:
    """The priors' check (pipeline.check_priors) once per distinct set of priors."""
    from textmesh4d.config import from_dict
    from textmesh4d.pipeline import PipelineConfig, check_priors

    seen = set()
    for cfg in configs:
        key = json.dumps([cfg["priors"], bool(cfg["from_mesh"])], sort_keys=True)
        if key not in seen:
            seen.add(key)
            check_priors(from_dict(PipelineConfig, cfg))


def _connect(address: str) -> bool:
    """Connect to Ray (True when this call started it, so it shuts it down)."""
    import ray

    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {
        "include_dashboard": False,
        "log_to_driver": False,  # the jobs log to their run.log; the terminal shows the bar
        "logging_level": logging.WARNING,
    }
    if address == "local":
        kwargs["object_store_memory"] = LOCAL_OBJECT_STORE_BYTES
    try:
        ray.init(address=address, **kwargs)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        raise BatchError(
            f"cannot start or reach the Ray cluster {address!r}: {one_line(exc)}"
        ) from None
    return True


def _resources(config: BatchConfig, preset: str) -> tuple[float, float]:
    """(CPUs, GPUs) per job, checked against what the cluster has (and a GPU share against
    the preset's measured peak: textmesh4d/batch/gpus.py)."""
    import ray

    from textmesh4d.batch.gpus import check_gpus

    have = ray.cluster_resources()
    cpus, gpu_total = float(have.get("CPU", 0)), float(have.get("GPU", 0))
    gpus = config.gpus_per_job
    if gpus is None:
        gpus = 1.0 if gpu_total >= 1 else 0.0
    check_gpus(gpus, preset)
    if config.cpus_per_job > cpus or gpus > gpu_total:
        raise BatchError(
            f"a job asks for {config.cpus_per_job:g} CPUs and {gpus:g} GPUs; the Ray cluster has "
            f"{cpus:g} CPUs and {gpu_total:g} GPUs (see --cpus-per-job, --gpus-per-job)"
        )
    return config.cpus_per_job, gpus


def _task_error(exc: Exception, retries: int) -> str:
    import ray

    if isinstance(exc, ray.exceptions.RayTaskError) and exc.cause is not None:
        return one_line(f"{type(exc.cause).__name__}: {exc.cause}")
    if isinstance(exc, ray.exceptions.WorkerCrashedError):
        return f"the job's worker died {retries + 1} times: {one_line(exc)}"
    return one_line(f"{type(exc).__name__}: {exc}")


def run_batch(
    jobs: list[Job],
    out: str | Path,
    config: BatchConfig | None = None,
    *,
    progress: bool = True,
    command: str | None = None,
) -> list[ManifestEntry]:
    """Run ``jobs`` into the batch directory ``out``; returns the final manifest entries.

    ``out`` is a local folder or a URL of an fsspec file system (``s3://bucket/prefix``:
    textmesh4d/batch/storage.py). ``command`` is what a Ctrl-C message tells the user to run
    again (default: a generic hint). Raises ConfigError / ModelNotAvailableError /
    OutputExistsError / StorageError / BatchError before any job starts; a job's own failure
    is in its entry, not raised.
    """
    config = config or BatchConfig()
    validate(config)
    store = open_store(out)
    if not store.remote:
        return _run_batch(jobs, BatchView(store, local_path(out)), config, progress, command)
    store.check_writable()
    view = Path(tempfile.mkdtemp(prefix="textmesh4d-batch-"))
    try:
        return _run_batch(jobs, BatchView(store, view), config, progress, command)
    finally:
        shutil.rmtree(view, ignore_errors=True)


def _run_batch(jobs, view: BatchView, config: BatchConfig, progress, command):
    import ray

    out, store = view.path, view.store
    if store.remote:
        # a batch's manifest says it is one; only a URL without one is listed
        has_manifest = store.get_file(MANIFEST_NAME, manifest_path(out))
        busy = not has_manifest and bool(store.files())
        if has_manifest:
            view.pull([job.name for job in jobs])
    else:
        if out.exists() and not out.is_dir():
            raise OutputExistsError(f"{out} exists and is not a folder")
        busy = out.is_dir() and not manifest_path(out).is_file() and any(out.iterdir())
    if busy and not config.force:
        raise OutputExistsError(
            f"{store.uri} is not empty and holds no {MANIFEST_NAME}; pass --force to use it"
        )
    entries, configs = plan_batch(jobs, out, config.force)
    check_models([c for c, e in zip(configs, entries) if e.status == "pending"])
    out.mkdir(parents=True, exist_ok=True)
    view.write_manifest(entries)
    todo = [i for i, e in enumerate(entries) if e.status == "pending"]
    if not todo:
        return entries
    started = _connect(config.address)
    try:
        cpus, gpus = _resources(config, jobs[0].preset)
        task = ray.remote(execute_job).options(
            num_cpus=cpus, num_gpus=gpus, max_retries=config.max_retries
        )
        if config.force:
            for i in todo:  # the task starts a run whose config.json is gone from its beginning
                view.forget(entries[i].run_dir)
        seen = {i: _mtime(out / entries[i].run_dir) for i in todo}
        wait = config.claim_wait_seconds
        refs = {
            task.remote(configs[i], view.target(entries[i].run_dir), gpus, wait): i for i in todo
        }
        _drive(refs, entries, seen, view, config, progress, command)
    finally:
        if started:
            ray.shutdown()
    return entries


def _mtime(run_dir: Path) -> float | None:
    try:
        return (run_dir / "metrics.json").stat().st_mtime
    except OSError:
        return None


def _drive(refs, entries, seen, view: BatchView, config, progress, command) -> None:
    """Wait for the tasks, rewrite the manifest on every change; Ctrl-C stops cleanly."""
    import ray

    out = view.path

    def counts() -> dict[str, int]:
        return {s: sum(e.status == s for e in entries) for s in ("done", "failed", "running")}

    finished_before = sum(e.status in ("done", "failed") for e in entries)
    bar = tqdm(
        total=len(entries), initial=finished_before, desc="batch", unit="job", disable=not progress
    )
    try:
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=config.poll_seconds)
            changed = False
            for ref in ready:
                i = refs.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    result = {"status": "failed", "error": _task_error(exc, config.max_retries)}
                view.pull([entries[i].run_dir])
                e = entries[i]
                e.status, e.error = result["status"], result.get("error")
                for key in ATTEMPT_KEYS:
                    if result.get(key) is not None:
                        setattr(e, key, result[key])
                entries[i] = summarize_run(e, out)
                bar.update(1)
                changed = True
            view.pull([entries[i].run_dir for i in refs.values()], every=REMOTE_POLL_SECONDS)
            for i in refs.values():  # a job is running once its run directory moves
                now = _mtime(out / entries[i].run_dir)
                if now != seen[i]:
                    seen[i] = now
                    entries[i] = summarize_run(
                        dataclasses.replace(entries[i], status="running"), out
                    )
                    changed = True
            if changed:
                view.write_manifest(entries)
                bar.set_postfix(counts(), refresh=True)
    except KeyboardInterrupt:
        for ref in refs:
            ray.cancel(ref, force=True)
        for e in entries:
            if e.status == "running":
                e.status = "pending"
        view.write_manifest(entries)
        bar.close()
        c = counts()
        again = command or f"the same textmesh4d batch command (--out {view.store.uri})"
        print(
            f"stopped: {c['done']} done, {c['failed']} failed, {len(refs)} not finished "
            f"(their last checkpoints are kept); to continue, run {again}",
            file=sys.stderr,
        )
        raise
    finally:
        bar.close()
