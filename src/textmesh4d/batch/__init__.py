"""Many prompts as one batch on a Ray cluster, resumable, with an evaluation report.

``textmesh4d batch PROMPTS --out DIR`` turns a prompt file into jobs (each prompt × each
seed), runs one Ray task per job, each in its own run directory ``DIR/<job>`` (the pipeline's
run directory with its checkpoints), and keeps ``DIR/manifest.jsonl`` up to date. The same
command again skips finished jobs, resumes interrupted ones from their checkpoint and starts
the rest. ``textmesh4d report DIR`` writes ``DIR/report.html`` and ``DIR/report.csv``. DIR
is a local folder or a URL of object storage (``s3://bucket/prefix``, any fsspec URL).

Modules, one concern each:

- :mod:`textmesh4d.batch.jobs`: prompt files, the shipped prompt sets, jobs and their
  directory names, what a run directory on disk says about its job.
- :mod:`textmesh4d.batch.manifest`: the manifest's entries, reading and writing it, the
  ``--status`` table.
- :mod:`textmesh4d.batch.driver`: the Ray driver (:func:`~textmesh4d.batch.driver.run_batch`)
  and the task that runs one job.
- :mod:`textmesh4d.batch.storage`: a local folder or an fsspec URL; the jobs' scratch folders,
  their checkpoint and run-directory uploads.
- :mod:`textmesh4d.batch.gpus`: GPUs per job, and which presets may share a GPU (measured peaks).
- :mod:`textmesh4d.batch.report`: ``report.html`` and ``report.csv``.
- :mod:`textmesh4d.batch.commands`: the ``batch`` and ``report`` commands of the CLI.

Importing this package imports neither Ray nor torch.
"""
