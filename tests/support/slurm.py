"""A private single-node Slurm cluster for tests: munged + slurmctld + slurmd in one temporary directory.

Everything (config, munge key and socket, state, spool, logs, ports) lives under the directory, so it
does not touch a system Slurm or munge and several can run side by side. Clients find it through
`SLURM_CONF`, which `env()` returns. Needs Debian's `slurm-wlm` and `munge` (`make system-deps`) and root
(slurmd launches jobs as their submitting user; one node runs as root here).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

DAEMONS = ("munged", "slurmctld", "slurmd", "slurmstepd", "sbatch", "squeue", "scontrol")


def missing() -> str | None:
    """Why a cluster cannot start here, or None."""
    absent = [d for d in DAEMONS if shutil.which(d) is None and not Path(f"/usr/sbin/{d}").exists()]
    if absent:
        return f"Slurm/munge not installed ({', '.join(absent)} missing): run `make system-deps` as root on Debian"
    if os.geteuid() != 0:
        return "a private slurmd must run as root to launch jobs"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sbin(name: str) -> str:
    return shutil.which(name) or f"/usr/sbin/{name}"


class SlurmCluster:
    """`with SlurmCluster(dir) as cluster:` starts the daemons and waits until the node is idle."""

    def __init__(self, root: Path, cpus: int = 2, partition: str = "debug"):
        self.root, self.cpus, self.partition = Path(root), cpus, partition
        self.host = socket.gethostname()
        self.conf = self.root / "slurm.conf"
        self.munge_socket = self.root / "munge" / "munge.socket"
        self.procs: list[subprocess.Popen] = []

    def env(self) -> dict[str, str]:
        return {**os.environ, "SLURM_CONF": str(self.conf)}

    def _write_config(self) -> None:
        for sub in ("munge", "state", "spool", "log"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        (self.root / "munge").chmod(0o700)
        key = self.root / "munge" / "munge.key"
        key.write_bytes(os.urandom(1024))
        key.chmod(0o400)
        r = self.root
        self.conf.write_text(
            f"""ClusterName=gazetest
SlurmctldHost={self.host}
SlurmctldPort={_free_port()}
SlurmdPort={_free_port()}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket={self.munge_socket}
CredType=cred/munge
StateSaveLocation={r}/state
SlurmdSpoolDir={r}/spool
SlurmctldPidFile={r}/slurmctld.pid
SlurmdPidFile={r}/slurmd.pid
SlurmctldLogFile={r}/log/slurmctld.log
SlurmdLogFile={r}/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
SchedulerType=sched/builtin
MaxArraySize=1001
InactiveLimit=0
KillWait=5
MinJobAge=300
NodeName={self.host} CPUs={self.cpus} RealMemory=16000 State=UNKNOWN
PartitionName={self.partition} Nodes={self.host} Default=YES MaxTime=INFINITE State=UP
"""
        )

    def _start(self, *argv: str) -> None:
        log = open(self.root / "log" / f"{Path(argv[0]).name}.console", "ab")  # noqa: SIM115 - lives with the process
        self.procs.append(subprocess.Popen(argv, stdout=log, stderr=log, env=self.env()))

    def __enter__(self) -> SlurmCluster:
        self._write_config()
        r = self.root
        self._start(
            _sbin("munged"),
            "--foreground",
            "--force",
            f"--socket={self.munge_socket}",
            f"--key-file={r}/munge/munge.key",
            f"--pid-file={r}/munge/munged.pid",
            f"--seed-file={r}/munge/munged.seed",
            f"--log-file={r}/log/munged.log",
        )
        self._wait(lambda: self.munge_socket.exists(), "munged", 30)
        self._start(_sbin("slurmctld"), "-D", "-i", "-f", str(self.conf))
        self._start(_sbin("slurmd"), "-D", "-f", str(self.conf), "-N", self.host)
        self._wait(self._node_idle, "slurmd to register with slurmctld", 90)
        return self

    def _node_idle(self) -> bool:
        out = subprocess.run(
            ["sinfo", "-h", "-N", "-o", "%T"], capture_output=True, text=True, env=self.env()
        ).stdout
        return out.strip().startswith("idle")

    def _wait(self, ready, what: str, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            dead = [p for p in self.procs if p.poll() is not None]
            if dead:
                raise RuntimeError(f"{dead[0].args[0]} exited with {dead[0].returncode}: {self.logs()}")
            if ready():
                return
            time.sleep(0.5)
        raise RuntimeError(f"timed out waiting for {what}: {self.logs()}")

    def logs(self) -> str:
        parts = []
        for path in sorted((self.root / "log").glob("*")):
            text = path.read_text(errors="replace").strip().splitlines()[-15:]
            parts.append(f"--- {path.name}\n" + "\n".join(text))
        return "\n".join(parts)

    def wait_idle_queue(self, seconds: float) -> None:
        """Wait until no job is pending or running."""
        self._wait(
            lambda: (
                not subprocess.run(
                    ["squeue", "-h"], capture_output=True, text=True, env=self.env()
                ).stdout.strip()
            ),
            "the Slurm queue to drain",
            seconds,
        )

    def jobs(self) -> list[dict[str, str]]:
        """Every job slurmctld still knows (finished ones for MinJobAge seconds), as scontrol's fields:
        JobId, ArrayJobId, ArrayTaskId, JobState, Dependency, ExitCode, ..."""
        out = subprocess.run(
            ["scontrol", "show", "job", "-o"], capture_output=True, text=True, env=self.env()
        ).stdout
        return [
            dict(f.split("=", 1) for f in line.split() if "=" in f)
            for line in out.splitlines()
            if "JobId=" in line
        ]

    def __exit__(self, *exc) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
        for p in reversed(self.procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
