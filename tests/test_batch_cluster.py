"""A batch on a multi-node Ray cluster that loses a node (opt-in: ``TEXTMESH4D_MULTINODE=1``).

``ray.cluster_utils.Cluster`` starts a head with no CPUs for jobs and two worker nodes of one
CPU each, as separate raylets on this machine. The batch (a driver in a child process) runs 4
cpu-tiny jobs; once both workers run one, one worker node is removed without warning
(``allow_graceful=False``: its raylet and workers are killed). Ray runs the lost job again on the
other node, which resumes it from its checkpoint, and the batch finishes every job. Opt-in
because it starts a cluster of its own (three raylets) and takes about a minute on the shared
2-core machine.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from textmesh4d.batch.manifest import read_manifest
from textmesh4d.export import read_sequence

pytestmark = pytest.mark.skipif(
    os.environ.get("TEXTMESH4D_MULTINODE") != "1",
    reason="multi-node cluster test: set TEXTMESH4D_MULTINODE=1 to run it",
)
SRC = Path(__file__).resolve().parents[1] / "src"
TINY = [
    "threads=1",
    "static.optim.steps=2",
    "static.refine.steps=1",
    "dynamic.steps=16",
    "checkpoints.every=2",
    "export.formats=glb",
    "checkpoints.preview_every=0",
]


def test_a_batch_survives_the_loss_of_a_worker_node(tmp_path):
    from ray.cluster_utils import Cluster

    prompts = tmp_path / "four.txt"
    prompts.write_text("a cat walking\na dog running\na bird flapping\na fish swimming\n")
    out = tmp_path / "batch"
    cluster = Cluster(
        initialize_head=True,
        head_node_args={"num_cpus": 0, "include_dashboard": False},
    )
    try:
        workers = [cluster.add_node(num_cpus=1) for _ in range(2)]
        cluster.wait_for_nodes()
        sets = [a for o in TINY for a in ("--set", o)]
        args = ["batch", str(prompts), "--out", str(out), "--preset", "cpu-tiny", "--quiet"]
        args += ["--address", cluster.address, "--gpus-per-job", "0", *sets]
        proc = subprocess.Popen(
            [sys.executable, "-m", "textmesh4d", *args],
            env={**os.environ, "PYTHONPATH": str(SRC)},
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        deadline = time.time() + 300
        running: list[Path] = []
        while time.time() < deadline and proc.poll() is None and len(running) < 2:
            # a job is under way once its run has a checkpoint; one CPU a worker: one job each
            running = [p for p in out.glob("*/checkpoints/latest.pt")] if out.is_dir() else []
            time.sleep(0.1)
        assert len(running) >= 2, proc.communicate()
        lost = workers[0]
        cluster.remove_node(lost, allow_graceful=False)
        stdout, stderr = proc.communicate(timeout=600)
        assert proc.returncode == 0, (stdout, stderr[-3000:])
        entries = read_manifest(out)
        assert [e.status for e in entries] == ["done"] * 4
        assert lost.unique_id not in {e.node_id for e in entries[2:]}
        for e in entries:
            seq = read_sequence(out / e.exports["glb"])
            assert seq.frames.shape[0] == 4 and seq.frames.isfinite().all()
            assert json.loads((out / e.run_dir / "metrics.json").read_text())["finished"]
        resumed = [
            e for e in entries if "resuming at stage" in (out / e.run_dir / "run.log").read_text()
        ]
        assert resumed  # the lost node's job went on from its checkpoint
    finally:
        cluster.shutdown()
