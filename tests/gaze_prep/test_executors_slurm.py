"""`annotate --executor slurm` on a real single-node Slurm cluster (munged + slurmctld + slurmd started
for this module, see slurm_cluster.py): the array job and the dependent consolidation job run and the
arrays equal a local run's."""

from __future__ import annotations

import re
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

from gaze_common.lerobot_io import LeRobotReader
from gaze_common.sidecar import WORK
from gaze_prep.sidecar_validate import validate
from tests.support.prep import arrays, cli
from tests.support.slurm import SlurmCluster, missing


@pytest.fixture(scope="module")
def slurm():
    why = missing()
    if why:
        pytest.skip(why)
    root = Path(tempfile.mkdtemp(prefix="gz-slurm-", dir="/tmp"))
    try:
        with SlurmCluster(root) as cluster:
            yield cluster
    finally:
        shutil.rmtree(root, ignore_errors=True)


@pytest.mark.cluster
def test_slurm_array_and_consolidation_jobs_match_local(lingzu, slurm, monkeypatch):
    monkeypatch.setenv("SLURM_CONF", str(slurm.conf))  # sbatch, and through --export=ALL the jobs
    args = ["annotate", lingzu, "--source", "saliency", "-o", "resolution=32", "--patch-grid", "8"]
    args += ["--workers", "2", "--no-progress"]
    cli(*args, "--name", "local")
    result = cli(
        *args,
        "--name",
        "slurm",
        "--executor",
        "slurm",
        "--executor-option",
        f"partition={slurm.partition}",
        "--executor-option",
        "mem_per_cpu_gb=1",
        "--executor-option",
        "time=00:10:00",
    )
    found = re.search(r"array job (\d+), then consolidation job (\d+)", result.stdout)
    assert found, result.stdout
    array_job, consolidate_job = found.groups()
    slurm.wait_idle_queue(400)
    jobs = slurm.jobs()
    tasks = [j for j in jobs if j.get("ArrayJobId") == array_job]
    final = [j for j in jobs if j["JobId"] == consolidate_job]
    assert len(tasks) == 5 and all(j["JobState"] == "COMPLETED" for j in tasks), (tasks, slurm.logs())
    assert final and final[0]["JobState"] == "COMPLETED", (final, slurm.logs())
    assert final[0]["Dependency"] == "(null)"  # it waited for afterok on the array job, now satisfied

    out = lingzu / "gaze" / "slurm"
    assert validate(out, LeRobotReader.open(lingzu).fingerprint()) == []
    assert not (out / WORK).exists()
    assert list((out / ".slurm" / "annotate" / "slurm_logs").glob(f"{array_job}_*.out"))
    local, on_slurm = arrays(lingzu / "gaze" / "local"), arrays(out)
    assert on_slurm.keys() == local.keys()
    for name in local:
        assert np.array_equal(on_slurm[name], local[name]), name
    rerun = cli(*args, "--name", "slurm", "--executor", "slurm", "--executor-option", "partition=debug")
    assert "already complete" in rerun.stdout
