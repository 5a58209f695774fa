"""The ``batch`` and ``report`` commands (registered in :mod:`textmesh4d.cli`).

Only typer is imported here; Ray, torch and the pipeline are imported inside the commands.
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Annotated

import typer


def batch_command(
    prompts: Annotated[
        Path | None,
        typer.Argument(
            help="Prompt file: text (one prompt a line, # comments) or .jsonl (prompt, seed, "
            "frames, mesh, set per line)."
        ),
    ] = None,
    out: Annotated[
        str | None,
        typer.Option(
            "--out",
            help="Batch directory: one run directory per job. A local folder, or a URL of "
            "object storage: s3://bucket/prefix, gs://bucket/prefix, any fsspec URL.",
        ),
    ] = None,
    prompt_set: Annotated[
        str | None,
        typer.Option(
            "--prompt-set", help="A shipped prompt set instead of PROMPTS: paper-user-study."
        ),
    ] = None,
    preset: Annotated[
        str,
        typer.Option(
            "--preset",
            help="The pipeline preset of every job: paper (GPU, published weights), "
            "paper-lowvram, paper-rehearsal or cpu-tiny (docs/pipeline.md).",
        ),
    ] = "paper",
    seeds: Annotated[
        str, typer.Option("--seeds", help="Seeds, e.g. 0,1,2: each prompt runs with each.")
    ] = "0",
    overrides: Annotated[
        list[str] | None,
        typer.Option("--set", help="Config override key=value for every job (repeatable)."),
    ] = None,
    address: Annotated[
        str,
        typer.Option(
            "--address", help="Ray cluster: local (start one), auto, or HOST:PORT of `ray start`."
        ),
    ] = "local",
    gpus_per_job: Annotated[
        float | None,
        typer.Option(
            "--gpus-per-job", help="GPUs per job (default: 1 if the cluster has GPUs, else 0)."
        ),
    ] = None,
    cpus_per_job: Annotated[float, typer.Option("--cpus-per-job", help="CPUs per job.")] = 1.0,
    max_retries: Annotated[
        int, typer.Option("--max-retries", help="Retries of a job whose worker died.")
    ] = 2,
    force: Annotated[
        bool,
        typer.Option("--force", help="Start every job again, finished ones too (replacing files)."),
    ] = False,
    status: Annotated[
        str | None,
        typer.Option("--status", help="Print the manifest of batch directory DIR (or URL)."),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
) -> None:
    """Many prompts × seeds on a Ray cluster, one run directory each; the same command resumes."""
    from textmesh4d.batch.jobs import make_jobs, parse_seeds, prompt_set_path, read_prompts
    from textmesh4d.batch.manifest import read_manifest, status_table
    from textmesh4d.errors import ConfigError

    if status is not None:
        from textmesh4d.batch.storage import pulled

        with pulled(status, manifest_only=True) as (view, _):
            typer.echo(status_table(read_manifest(view)))
        return
    if (prompts is None) == (prompt_set is None):
        raise ConfigError("give a prompt file or --prompt-set NAME (one of them)")
    if out is None:
        raise ConfigError("give the batch directory: --out DIR")
    from textmesh4d.batch.driver import BatchConfig, run_batch
    from textmesh4d.batch.storage import check_uri

    check_uri(out)
    source = prompt_set_path(prompt_set) if prompt_set else prompts
    jobs = make_jobs(
        read_prompts(source),
        preset=preset,
        seeds=parse_seeds(seeds),
        overrides=tuple(overrides or ()),
    )
    config = BatchConfig(
        address=address,
        gpus_per_job=gpus_per_job,
        cpus_per_job=cpus_per_job,
        max_retries=max_retries,
        force=force,
    )
    again = ["textmesh4d", "batch"]
    again += ["--prompt-set", prompt_set] if prompt_set else [str(prompts)]
    again += ["--out", out, "--preset", preset, "--seeds", seeds]
    again += [a for o in overrides or () for a in ("--set", o)]
    again += ["--address", address, "--cpus-per-job", f"{cpus_per_job:g}"]
    again += ["--gpus-per-job", f"{gpus_per_job:g}"] if gpus_per_job is not None else []
    entries = run_batch(jobs, out, config, progress=not quiet, command=shlex.join(again))
    done = sum(e.status == "done" for e in entries)
    failed = [e for e in entries if e.status == "failed"]
    typer.echo(f"{done} done, {len(failed)} failed of {len(entries)} jobs in {out}")
    for e in failed:
        typer.echo(f"  failed {e.job}: {e.error}")
    if failed:
        raise typer.Exit(1)


def report_command(
    directory: Annotated[
        str,
        typer.Argument(
            help="A batch directory (with manifest.jsonl) or one run directory; a local folder "
            "or a URL (s3://bucket/prefix)."
        ),
    ],
) -> None:
    """Write DIR/report.html (opens from disk) and DIR/report.csv: previews, metrics, loss curves."""
    from textmesh4d.batch.report import REPORT_CSV, REPORT_HTML, write_report
    from textmesh4d.batch.storage import open_store, pulled

    store = open_store(directory)
    with pulled(directory) as (view, files):  # a local folder is its own view
        written = write_report(view, files=files)
        for name, path in zip((REPORT_HTML, REPORT_CSV), written):
            if store.remote:
                store.put_file(path, name)
            typer.echo(f"wrote {store.url(name) if store.remote else path}")
