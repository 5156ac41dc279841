"""`annotate --executor ray` on a real local Ray cluster (2 CPUs), through datatrove's Ray executor.

The cluster is started the way a user starts one (`ray start --head`), once for the module, and the CLI
connects to it with `--executor-option address=...`.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import psutil
import pytest

from gaze_common.sidecar import WORK
from tests.support.prep import arrays, cli

ray = pytest.importorskip("ray", reason="Ray is not installed: `make install` installs the ray extra")
RAY = Path(sys.executable).parent / "ray"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class RayCluster:
    address: str
    head: subprocess.Popen

    def actors(self, class_name: str) -> list[psutil.Process]:
        """This cluster's actor processes of one class (a forked child of an actor has the same title,
        so only processes whose parent is not one of them)."""
        found = []
        for p in psutil.Process(self.head.pid).children(recursive=True):
            try:
                if p.cmdline()[:1] and p.cmdline()[0].startswith(f"ray::{class_name}"):
                    parent = p.parent()
                    if not (parent and parent.cmdline()[:1] and parent.cmdline()[0].startswith("ray::")):
                        found.append(p)
            except psutil.NoSuchProcess:
                pass
        return found


def _start_head(temp_dir: Path, log: Path) -> RayCluster:
    port = _free_port()
    cmd = [
        str(RAY),
        "start",
        "--head",
        "--block",
        f"--port={port}",
        "--num-cpus=2",
        "--include-dashboard=false",
        "--disable-usage-stats",
        f"--temp-dir={temp_dir}",
    ]
    with open(log, "ab") as out:
        head = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        if head.poll() is not None:
            _stop_head(head)  # what it started before failing lives on in its process group
            raise RuntimeError(f"`ray start` exited with {head.returncode}:\n{log.read_text()[-3000:]}")
        if "Ray runtime started" in log.read_text(errors="replace"):
            return RayCluster(f"127.0.0.1:{port}", head)
        time.sleep(0.5)
    _stop_head(head)
    raise RuntimeError(f"`ray start` did not come up in 240 s:\n{log.read_text()[-3000:]}")


def _stop_head(head: subprocess.Popen) -> None:
    if head.poll() is None:
        head.send_signal(signal.SIGINT)  # `ray start --block` shuts its processes down on Ctrl-C
        with contextlib.suppress(subprocess.TimeoutExpired):
            head.wait(timeout=60)
    with contextlib.suppress(ProcessLookupError):  # what is left of the process group we created
        os.killpg(head.pid, signal.SIGKILL)
    head.wait()


@pytest.fixture(scope="module")
def ray_cluster():
    # Short path: Ray's unix sockets live under it and socket paths are limited to 107 bytes.
    temp_dir = Path(tempfile.mkdtemp(prefix="gz-ray-", dir="/tmp"))
    log = temp_dir / "ray-start.log"
    # Ray >= 2.5x clusters authenticate with a token (a user runs `ray get-auth-token --generate` and
    # gives the file to every node); the head, its workers and the driver here all read this one.
    token = temp_dir / "auth_token"
    token.write_text(secrets.token_hex(32))
    env = pytest.MonkeyPatch()
    env.setenv("RAY_AUTH_TOKEN_PATH", str(token))
    try:
        for attempt in range(3):  # the raylet aborts if its agents take > 15 s to start (under load)
            try:
                cluster = _start_head(temp_dir, log)
                break
            except RuntimeError:
                if attempt == 2:
                    raise
        yield cluster
    finally:
        if ray.is_initialized():
            ray.shutdown()
        if "cluster" in locals():
            _stop_head(cluster.head)
        env.undo()
        shutil.rmtree(temp_dir, ignore_errors=True)


def _kill_one_worker_mid_job(cluster: RayCluster, sidecar: Path, report: dict) -> None:
    """Wait for the first staged episode, then SIGKILL one of datatrove's RankWorker actors."""
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        staged = list((sidecar / WORK / "episodes").glob("*.npz"))
        workers = cluster.actors("RankWorker")
        if staged and workers:
            report["staged_at_kill"] = len(staged)
            report["killed"] = workers[0].pid
            workers[0].kill()
            return
        time.sleep(0.05)


@pytest.mark.cluster
def test_ray_executor_matches_local_and_survives_a_killed_worker(lingzu, ray_cluster):
    args = ["annotate", lingzu, "--source", "saliency", "-o", "resolution=32", "--patch-grid", "8"]
    args += ["--workers", "2", "--no-progress"]
    on_ray = [*args, "--executor", "ray", "--executor-option", f"address={ray_cluster.address}"]
    cli(*args, "--name", "local")
    local = arrays(lingzu / "gaze" / "local")

    result = cli(*on_ray, "--name", "ray")
    assert "annotated 5 episodes (2108 frames)" in result.stdout
    on_cluster = arrays(lingzu / "gaze" / "ray")
    assert on_cluster.keys() == local.keys()
    for name in local:
        assert np.array_equal(on_cluster[name], local[name]), name

    # Kill one Ray worker while the job runs; the job (or, if it gave up, the rerun) finishes exactly.
    report: dict = {}
    killer = threading.Thread(
        target=_kill_one_worker_mid_job, args=(ray_cluster, lingzu / "gaze" / "killed", report)
    )
    killer.start()
    first = cli(*on_ray, "--name", "killed", expect=None)
    killer.join()
    assert report.get("killed"), "no RankWorker actor was found to kill"
    assert report["staged_at_kill"] < 5, "the worker was killed after the job's work was done"
    assert not psutil.pid_exists(report["killed"]) or psutil.Process(report["killed"]).status() == "zombie"
    rerun = cli(*on_ray, "--name", "killed")
    if first.exit_code == 0:  # datatrove resubmitted the killed task's ranks on a new actor
        assert "annotated 5 episodes (2108 frames)" in first.stdout
        assert "already complete" in rerun.stdout
    else:
        assert "annotated 5 episodes (2108 frames)" in rerun.stdout
    killed = arrays(lingzu / "gaze" / "killed")
    for name in local:
        assert np.array_equal(killed[name], local[name]), name


def test_ray_options_are_checked_before_any_work(lingzu):
    result = cli(
        "annotate", lingzu, "--source", "center", "--executor", "ray", "--executor-option", "cpus=2", expect=2
    )
    assert "--executor-option cpus: ray takes address, cpus_per_task, mem_per_cpu_gb" in result.stderr
    assert not (lingzu / "gaze").exists()
