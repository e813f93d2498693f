"""The slurm tier: a real one-node SLURM cluster on localhost, started for the session.

``cluster`` (session) writes a ``slurm.conf`` into a temporary folder (its state, spool,
logs and pid files there too), starts ``slurmctld -D`` and ``slurmd -D`` as children in
process groups of their own, waits (at most 60 s) until the node is idle and yields a
:class:`Cluster` whose :meth:`Cluster.run` runs SLURM's client commands against it
(``SLURM_CONF``). At the end every job is cancelled and every process that carries this
cluster's ``SLURM_CONF`` (the daemons, ``slurmstepd``, the tasks and their renderers) is
ended, SIGTERM then SIGKILL: nothing is left running.

Authentication: ``AuthType=auth/none`` with ``CredType=cred/none`` (both plugins ship in
Debian's slurm-wlm 22.05 and work there): no munged and no key to generate, one daemon
fewer to start and stop. Debian's ``munge`` is still installed by ``build.py setup`` (it
is slurm-wlm's dependency). Cgroups are not used (``ProctrackType=proctrack/linuxproc``,
``TaskPlugin=task/none``), so the tier runs in a container as root.

A machine that cannot run the daemons ends the session with one line that says why
(``pytest.exit``, exit status 3): the tier never skips.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 20.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _mem_mb() -> int:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemTotal:"):
            return int(line.split()[1]) // 1024
    raise RuntimeError("no MemTotal in /proc/meminfo")


CONF = """\
ClusterName=ddcccae-test
SlurmctldHost=localhost
SlurmctldPort={ctld_port}
SlurmdPort={d_port}
AuthType=auth/none
CredType=cred/none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
SwitchType=switch/none
SlurmUser=root
SlurmdUser=root
StateSaveLocation={root}/state
SlurmdSpoolDir={root}/spool
SlurmctldPidFile={root}/slurmctld.pid
SlurmdPidFile={root}/slurmd.pid
SlurmctldLogFile={root}/log/slurmctld.log
SlurmdLogFile={root}/log/slurmd.log
SchedulerType=sched/builtin
ReturnToService=2
MaxArraySize=1001
KillWait=10
MinJobAge=600
NodeName=localhost CPUs={cpus} RealMemory={mem} State=UNKNOWN
PartitionName=ci Nodes=localhost Default=YES MaxTime=INFINITE State=UP
"""


@dataclass
class Cluster:
    root: Path
    conf: Path
    env: dict
    daemons: list = field(default_factory=list)

    def run(self, *cmd, timeout: float = 60.0, check: bool = True) -> subprocess.CompletedProcess:
        done = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=self.env, timeout=timeout)
        if check and done.returncode != 0:
            raise AssertionError(f"{' '.join(map(str, cmd))}: exit {done.returncode}: {done.stderr.strip()}")
        return done

    def tasks(self, job_id: str) -> dict[str, str]:
        """{array task id: JobState} of an array job (``scontrol -o show job``)."""
        out = self.run("scontrol", "-o", "show", "job", job_id).stdout
        states = {}
        for line in out.splitlines():
            fields = dict(f.split("=", 1) for f in line.split() if "=" in f)
            states[fields.get("ArrayTaskId", "?")] = fields.get("JobState", "?")
        return states

    def wait(self, job_id: str, timeout: float) -> dict[str, str]:
        """Wait until no task of ``job_id`` is pending or running; AssertionError after
        ``timeout`` seconds. Returns the tasks' final states."""
        deadline = time.monotonic() + timeout
        while True:
            states = self.tasks(job_id)
            if states and not any(s in ("PENDING", "RUNNING", "CONFIGURING", "COMPLETING", "SUSPENDED")
                                  for s in states.values()):
                return states
            if time.monotonic() > deadline:
                raise AssertionError(f"job {job_id} still not done after {timeout:.0f} s: {states}")
            time.sleep(0.5)

    def ours(self) -> list[int]:
        """Processes carrying this cluster's SLURM_CONF: daemons, steps, tasks, renderers."""
        marker = f"SLURM_CONF={self.conf}".encode() + b"\0"
        found = []
        for entry in Path("/proc").iterdir():
            if entry.name.isdigit() and int(entry.name) != os.getpid():
                try:
                    if marker in (entry / "environ").read_bytes():
                        found.append(int(entry.name))
                except OSError:
                    pass
        return found

    def stop(self) -> None:
        try:
            if self.daemons and self.daemons[0].poll() is None:
                self.run("scancel", "--full", "--user=root", check=False, timeout=20)
        except (subprocess.TimeoutExpired, OSError):
            pass
        for proc in self.daemons:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for proc in self.daemons:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for pid in self.ours():
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + 5
            while self.ours() and time.monotonic() < deadline:
                time.sleep(0.1)
        left = self.ours()
        assert not left, f"processes of the test cluster still running: {left}"


def _cannot(reason: str):
    pytest.exit(f"slurm tier: cannot run a SLURM cluster here: {reason}", returncode=3)


@pytest.fixture(scope="session")
def cluster():
    for exe in ("slurmctld", "slurmd", "sbatch", "squeue", "scontrol", "scancel", "sinfo"):
        if shutil.which(exe) is None:
            _cannot(f"{exe} is not on the PATH (python3 build.py setup installs Debian's slurm-wlm)")
    root = Path(tempfile.mkdtemp(prefix="ddcccae-slurm-"))
    for sub in ("state", "spool", "log"):
        (root / sub).mkdir()
    conf = root / "slurm.conf"
    conf.write_text(CONF.format(root=root, ctld_port=_free_port(), d_port=_free_port(),
                                cpus=os.cpu_count() or 1, mem=int(_mem_mb() * 0.9)))
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "SBATCH_", "SQUEUE_"))}
    env["SLURM_CONF"] = str(conf)
    c = Cluster(root=root, conf=conf, env=env)
    try:
        for name, cmd in (("slurmctld", ["slurmctld", "-D", "-i", "-f", str(conf)]),
                          ("slurmd", ["slurmd", "-D", "-N", "localhost", "-f", str(conf)])):
            with open(root / "log" / f"{name}.out", "wb") as out:
                c.daemons.append(subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env,
                                                  start_new_session=True))
        deadline = time.monotonic() + START_TIMEOUT_S
        state = ""
        while time.monotonic() < deadline:
            for name, proc in zip(("slurmctld", "slurmd"), c.daemons):
                if proc.poll() is not None:
                    tail = (root / "log" / f"{name}.out").read_text(errors="replace").strip().splitlines()
                    _cannot(f"{name} exited {proc.returncode}: {tail[-1] if tail else '(no output)'}")
            done = c.run("sinfo", "-h", "-n", "localhost", "-o", "%T", check=False, timeout=20)
            state = done.stdout.strip()
            if state == "idle":
                break
            time.sleep(0.5)
        else:
            _cannot(f"the node did not become idle within {START_TIMEOUT_S:.0f} s (state {state!r}; "
                    f"logs in {root / 'log'})")
        yield c
    finally:
        c.stop()
        shutil.rmtree(root, ignore_errors=True)
