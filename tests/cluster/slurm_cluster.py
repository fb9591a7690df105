"""A real single-node SLURM cluster in a temporary folder, for the tests (no mocks).

Debian's ``slurm-wlm`` + ``munge`` (``.ci/ensure-slurm`` installs them): a private ``munged`` (own key,
socket, pid, log and seed files), ``slurmctld`` and ``slurmd`` on loopback with their own ``slurm.conf``,
state, spool and log files, and free ports, all under one temporary folder. Nothing under ``/etc/slurm``
or ``/etc/munge`` is read or written, and no system ``munged`` is involved: ``AuthInfo=socket=...`` points
the daemons *and* every client command (``sbatch``, ``squeue``, ``scontrol``, ``scancel``, ``srun``, also
``srun`` inside a job) at the private socket, and ``SLURM_CONF`` in :attr:`SlurmCluster.env` points them
at the private ``slurm.conf``.

Use it through the pytest fixtures (registered for every test folder by ``tests/conftest.py``)::

    def test_x(slurm_cluster):            # the session's cluster, queue drained after each test
        job = slurm_cluster.sbatch("--wrap", "echo hi", "-o", str(tmp_path / "out.txt"))
        info = slurm_cluster.wait_for(job, "COMPLETED")
        subprocess.run(["squeue"], env=slurm_cluster.env)   # any client command: pass .env

or directly (a cluster of one's own, e.g. with another ``MinJobAge``)::

    with SlurmCluster.start(extra_conf={"MinJobAge": "2"}) as cluster: ...

``python tests/cluster/slurm_cluster.py`` starts one and keeps it up until Ctrl-C (prints the env).

Needs only the binaries; else :func:`unavailable_reason` says why and the fixtures skip with that
reason. As root the daemons run as root (as on a real cluster: slurmd can start jobs of any user). As
another user they run as that user (``SlurmUser``/``SlurmdUser``), which works for that user's own jobs
(``sbatch``, ``srun``, signals, time limits); a job of any other user fails to launch
(``launch_failed_requeued_held``: slurmstepd cannot chown its spool directory). Findings about what such a
cluster shows (states, timings, signals, requeue): ``/work/team/slurm.md``.
"""

from __future__ import annotations

import contextlib
import os
import pwd
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import pytest

T = TypeVar("T")

DAEMONS = ("munged", "slurmctld", "slurmd")
CLIENTS = ("sbatch", "srun", "squeue", "scontrol", "scancel", "sinfo")

# States in which a job will not change any more (on its own); `scontrol show job` shows the base state
# with COMPLETING while its processes are still being cleaned up.
FINAL_STATES = frozenset(
    {
        "COMPLETED",
        "FAILED",
        "CANCELLED",
        "TIMEOUT",
        "NODE_FAIL",
        "PREEMPTED",
        "OUT_OF_MEMORY",
        "BOOT_FAIL",
        "DEADLINE",
    }
)

#: The partitions of the test conf: ``debug`` (default, preempted jobs are requeued), ``scavenger``
#: (preempted jobs are cancelled: state PREEMPTED) and ``urgent`` (a higher PriorityTier, preempts both).
PARTITIONS = {
    "debug": "Default=YES PriorityTier=1 PreemptMode=REQUEUE",
    "scavenger": "PriorityTier=1 PreemptMode=CANCEL",
    "urgent": "PriorityTier=2 PreemptMode=OFF",
}


class SlurmError(RuntimeError):
    """A daemon did not start, or a client command failed; the message holds its output / log tail."""


def unavailable_reason() -> str | None:
    """Why no cluster can be started here (for a skip), or None when it can."""
    missing = [b for b in DAEMONS + CLIENTS if _which(b) is None]
    if missing:
        return (
            f"SLURM test cluster unavailable: {', '.join(missing)} not installed "
            "(run `bash .ci/ensure-slurm` as root, or `sudo apt-get install slurm-wlm munge`)"
        )
    return None


def _user() -> str:
    return pwd.getpwuid(os.geteuid()).pw_name


def _which(name: str) -> str | None:
    return shutil.which(name) or shutil.which(name, path="/usr/sbin:/sbin:/usr/bin:/bin")


def _node_memory_mb() -> int:
    """80 % of this machine's memory in MiB (slurmd drains a node whose RealMemory exceeds what it has)."""
    with open("/proc/meminfo") as f:
        total_kib = next(int(line.split()[1]) for line in f if line.startswith("MemTotal:"))
    return max(256, int(total_kib / 1024 * 0.8))


def wait_until(what: str, predicate: Callable[[], T], timeout: float = 240.0) -> T:
    """Poll ``predicate`` (with backoff) until it returns something truthy; TimeoutError naming ``what``."""
    deadline, delay = time.monotonic() + timeout, 0.1
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}: not within {timeout:.0f} s")
        time.sleep(delay)
        delay = min(delay * 1.5, 1.0)


def free_port() -> int:
    """A TCP port that is free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def parse_scontrol_line(line: str) -> dict[str, str]:
    """``Key=Value Key2=Value two ...`` (one ``scontrol show ... -o`` record) as a dict.

    Values may hold spaces (``Command=``, ``WorkDir=``, ``Reason=``), so a field ends where the next
    ``Key=`` begins; keys look like ``JobId``, ``CPUs/Task``, ``ReqB:S:C:T``, ``AllocNode:Sid``.
    """
    out: dict[str, str] = {}
    matches = list(re.finditer(r"(?:^|(?<= ))([A-Za-z][A-Za-z0-9_/:]*)=", line.strip()))
    text = line.strip()
    for i, m in enumerate(matches):
        end = matches[i + 1].start() if i + 1 < len(matches) else len(text)
        out[m.group(1)] = text[m.end() : end].rstrip()
    return out


@dataclass
class SlurmCluster:
    """A running single-node cluster; :attr:`env` is what every client command needs."""

    root: Path
    node: str
    cpus: int
    ctld_port: int
    slurmd_port: int
    memory_mb: int
    conf: dict[str, str]
    partition: str = "debug"
    env: dict[str, str] = field(default_factory=dict)
    _procs: dict[str, subprocess.Popen] = field(default_factory=dict, repr=False)

    # ----------------------------------------------------------------------------------------- paths
    @property
    def conf_path(self) -> Path:
        return self.root / "etc" / "slurm.conf"

    @property
    def munge_socket(self) -> Path:
        return self.root / "munge" / "munge.socket"

    @property
    def log_dir(self) -> Path:
        return self.root / "log"

    @property
    def ctld_log(self) -> Path:
        return self.log_dir / "slurmctld.log"

    @property
    def slurmd_log(self) -> Path:
        return self.log_dir / "slurmd.log"

    @property
    def munged_log(self) -> Path:
        return self.log_dir / "munged.log"

    # ----------------------------------------------------------------------------------- lifecycle
    @classmethod
    @contextlib.contextmanager
    def start(
        cls,
        *,
        extra_conf: Mapping[str, str] | None = None,
        cpus: int | None = None,
        timeout: float = 90.0,
        base_env: Mapping[str, str] | None = None,
    ) -> Iterator[SlurmCluster]:
        """Start munged, slurmctld and slurmd in a new temporary folder; stop all and remove it on exit.

        ``extra_conf`` adds or overrides ``slurm.conf`` keys (``{"MinJobAge": "2"}``); ``cpus`` defaults
        to the CPUs this machine has. Raises :class:`SlurmError` (with the daemons' log tails) when the
        cluster does not come up within ``timeout`` seconds; everything started is stopped even then.
        """
        reason = unavailable_reason()
        if reason:
            raise SlurmError(reason)
        # Short root: the munge socket path must stay under the 108-byte limit of AF_UNIX.
        root = Path(tempfile.mkdtemp(prefix="unit-slurm-"))
        cluster = None
        try:
            for attempt in range(3):  # a port taken between free_port() and the bind: new ports, again
                cluster = cls._create(root, extra_conf or {}, cpus, base_env)
                try:
                    cluster._start_daemons(timeout)
                    break
                except SlurmError:
                    cluster._stop_daemons()
                    if attempt == 2 or not cluster._port_clash():
                        raise
                    shutil.rmtree(root, ignore_errors=True)
                    root.mkdir(mode=0o700)
            yield cluster
        finally:
            if cluster is not None:
                cluster.stop()
            shutil.rmtree(root, ignore_errors=True)

    @classmethod
    def _create(
        cls,
        root: Path,
        extra_conf: Mapping[str, str],
        cpus: int | None,
        base_env: Mapping[str, str] | None,
    ) -> SlurmCluster:
        os.chmod(root, 0o755)  # munged wants to see its socket directory reachable; jobs cd here
        for sub in ("etc", "munge", "state", "spool", "log", "jobs"):
            (root / sub).mkdir(exist_ok=True)
        os.chmod(root / "munge", 0o700)
        node = socket.gethostname().split(".")[0] or "localhost"
        ncpu = cpus or os.cpu_count() or 1
        c = cls(
            root=root,
            node=node,
            cpus=ncpu,
            ctld_port=free_port(),
            slurmd_port=free_port(),
            memory_mb=_node_memory_mb(),
            conf={},
        )
        c.conf = c._conf(dict(extra_conf))
        c.conf_path.write_text(
            "# written by tests/cluster/slurm_cluster.py: a throwaway single-node loopback cluster\n"
            + "".join(f"{k}={v}\n" for k, v in c.conf.items())
            + f"NodeName={node} NodeAddr=127.0.0.1 CPUs={ncpu} RealMemory={c.memory_mb} State=UNKNOWN\n"
            + "".join(
                f"PartitionName={p} Nodes=ALL MaxTime=INFINITE State=UP {o}\n" for p, o in PARTITIONS.items()
            )
        )
        key = root / "munge" / "munge.key"
        key.write_bytes(os.urandom(1024))
        os.chmod(key, 0o400)
        env = {
            k: v
            for k, v in (base_env or os.environ).items()
            if not k.startswith(("SLURM_", "SBATCH_", "SRUN_", "SALLOC_", "SQUEUE_", "PYTEST_"))
        }
        env["SLURM_CONF"] = str(c.conf_path)
        c.env = env
        return c

    def _conf(self, extra: dict[str, str]) -> dict[str, str]:
        r = self.root
        conf = {
            "ClusterName": "unittest",
            "SlurmctldHost": f"{self.node}(127.0.0.1)",
            "SlurmctldPort": str(self.ctld_port),
            "SlurmdPort": str(self.slurmd_port),
            "SlurmUser": _user(),
            "SlurmdUser": _user(),
            "AuthType": "auth/munge",
            "AuthInfo": f"socket={self.munge_socket}",
            "CredType": "cred/munge",
            "StateSaveLocation": str(r / "state"),
            "SlurmdSpoolDir": str(r / "spool"),
            "SlurmctldPidFile": str(r / "slurmctld.pid"),
            "SlurmdPidFile": str(r / "slurmd.pid"),
            "SlurmctldLogFile": str(self.ctld_log),
            "SlurmdLogFile": str(self.slurmd_log),
            "SlurmctldDebug": "info",
            "SlurmdDebug": "info",
            "MailProg": "/bin/true",
            "ProctrackType": "proctrack/linuxproc",
            "TaskPlugin": "task/none",
            # Polls each step's memory (from /proc) every second and kills a step over its --mem:
            # OUT_OF_MEMORY without cgroups.
            "JobAcctGatherType": "jobacct_gather/linux",
            "JobAcctGatherFrequency": "task=1",
            "JobAcctGatherParams": "OverMemoryKill",
            "AccountingStorageType": "accounting_storage/none",
            "JobCompType": "jobcomp/none",
            "SelectType": "select/cons_tres",
            # Memory is a consumable resource, so --mem is enforced (see JobAcctGatherParams) and a
            # request above the node's RealMemory is refused at submission, as on real clusters.
            "SelectTypeParameters": "CR_CPU_Memory",
            "DefMemPerCPU": str(self.memory_mb // self.cpus),
            "SchedulerType": "sched/builtin",
            "MpiDefault": "none",
            "ReturnToService": "2",
            "PreemptType": "preempt/partition_prio",
            "PreemptMode": "REQUEUE",
            "JobRequeue": "1",
            # Seconds between SIGTERM and SIGKILL at cancel, time limit, preemption (default 30). A job
            # that exits on SIGTERM ends at once; 10 s leaves a training job on a busy 2-core machine
            # time to write its checkpoint.
            "KillWait": "10",
            # Finished jobs stay visible to squeue/scontrol this long (default 300 s); the whole session.
            "MinJobAge": "3600",
            "InactiveLimit": "0",
            "MessageTimeout": "10",
        }
        conf.update(extra)
        return conf

    def _start_daemons(self, timeout: float) -> None:
        r = self.root
        deadline = time.monotonic() + timeout
        self._spawn(
            "munged",
            [
                _which("munged") or "munged",
                "--foreground",
                "--force",
                f"--key-file={r / 'munge' / 'munge.key'}",
                f"--socket={self.munge_socket}",
                f"--pid-file={r / 'munge' / 'munged.pid'}",
                f"--log-file={self.munged_log}",
                f"--seed-file={r / 'munge' / 'munged.seed'}",
            ],
        )
        self._wait(lambda: self.munge_socket.exists(), deadline, "munged did not create its socket")
        self._spawn("slurmctld", [_which("slurmctld") or "slurmctld", "-D", "-i", "-f", str(self.conf_path)])
        self._wait(
            lambda: self._ok("scontrol", "ping"), deadline, "slurmctld does not answer `scontrol ping`"
        )
        self._spawn(
            "slurmd", [_which("slurmd") or "slurmd", "-D", "-N", self.node, "-f", str(self.conf_path)]
        )
        self._wait(self._node_idle, deadline, f"node {self.node} did not become idle in sinfo")

    def _spawn(self, name: str, argv: list[str]) -> None:
        out = open(self.log_dir / f"{name}.stdout", "ab")  # noqa: SIM115 (kept open with the process)
        env = dict(self.env, UNIT_SLURM_CLUSTER=str(self.root))
        self._procs[name] = subprocess.Popen(
            argv,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            cwd=self.root,
            start_new_session=True,
        )
        out.close()

    def _wait(self, ok, deadline: float, what: str) -> None:
        delay = 0.05
        while True:
            for name, p in self._procs.items():
                if p.poll() is not None:
                    raise SlurmError(f"{name} exited with {p.returncode} while starting\n{self.log_tails()}")
            if ok():
                return
            if time.monotonic() > deadline:
                raise SlurmError(f"{what}\n{self.log_tails()}")
            time.sleep(delay)
            delay = min(delay * 1.5, 1.0)

    def _ok(self, *args: str) -> bool:
        try:
            return self.run(*args, check=False, timeout=15).returncode == 0
        except subprocess.TimeoutExpired:
            return False

    def _node_idle(self) -> bool:
        return self.node_state() == "IDLE"

    def _port_clash(self) -> bool:
        text = self.log_tails()
        return "Address already in use" in text or "bind" in text.lower()

    def log_tails(self, lines: int = 25) -> str:
        """The last lines of every daemon log (for error messages)."""
        parts = []
        for path in sorted(self.log_dir.glob("*")):
            with contextlib.suppress(OSError):
                tail = path.read_text(errors="replace").splitlines()[-lines:]
                parts.append(f"--- {path.name}\n" + "\n".join(tail))
        return "\n".join(parts)

    def stop(self) -> None:
        """Cancel every job, stop the daemons, kill any process left from this cluster. Idempotent."""
        if self._procs.get("slurmctld") and self._procs["slurmctld"].poll() is None:
            with contextlib.suppress(Exception):
                self.cancel_all(timeout=30)
        self._stop_daemons()
        self._kill_strays()

    def _stop_daemons(self) -> None:
        for name in ("slurmd", "slurmctld", "munged"):
            p = self._procs.get(name)
            if p is None or p.poll() is not None:
                continue
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)

    def _kill_strays(self) -> None:
        """SIGKILL processes that belong to this cluster: slurmstepd and job processes carry SLURM_CONF
        (or the daemons' UNIT_SLURM_CLUSTER) naming our folder in their environment."""
        for _ in range(3):
            strays = list(self.stray_pids())
            if not strays:
                return
            for pid in strays:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.kill(pid, signal.SIGKILL)
            time.sleep(0.5)

    def stray_pids(self) -> Iterator[int]:
        """Pids (other than ours) whose environment or command line names this cluster's folder."""
        marker = str(self.root).encode()
        me = os.getpid()
        for d in Path("/proc").iterdir():
            if not d.name.isdigit() or int(d.name) == me:
                continue
            try:
                blob = (d / "environ").read_bytes() + (d / "cmdline").read_bytes()
            except OSError:
                continue
            if marker in blob:
                yield int(d.name)

    # ---------------------------------------------------------------------------- client commands
    def run(
        self,
        *args: str,
        check: bool = True,
        timeout: float = 60,
        env: Mapping[str, str] | None = None,
        cwd: str | os.PathLike | None = None,
    ) -> subprocess.CompletedProcess[str]:
        """Run a client command (``sbatch``, ``squeue``, ...) against this cluster."""
        p = subprocess.run(
            list(args),
            env=dict(env) if env is not None else self.env,
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=cwd or self.root / "jobs",
        )
        if check and p.returncode != 0:
            raise SlurmError(
                f"{' '.join(args)} exited {p.returncode}: {p.stderr.strip() or p.stdout.strip()}"
            )
        return p

    def sbatch(
        self, *args: str, env: Mapping[str, str] | None = None, cwd: str | os.PathLike | None = None
    ) -> int:
        """``sbatch --parsable ARGS``; returns the job id."""
        out = self.run("sbatch", "--parsable", *args, env=env, cwd=cwd).stdout.strip()
        return int(out.split(";")[0])

    def job(self, job_id: int) -> dict[str, str] | None:
        """``scontrol show job -o ID`` as a dict; None once slurmctld no longer knows the job."""
        p = self.run("scontrol", "show", "job", "-o", str(job_id), check=False)
        if p.returncode != 0:
            if "Invalid job id" in p.stderr:
                return None
            raise SlurmError(f"scontrol show job {job_id}: {p.stderr.strip()}")
        line = p.stdout.strip().splitlines()[0] if p.stdout.strip() else ""
        return parse_scontrol_line(line) if line else None

    def state(self, job_id: int) -> str | None:
        info = self.job(job_id)
        return info["JobState"] if info else None

    def squeue_state(self, job_id: int) -> str | None:
        """``squeue -h -t all -j ID -o %T``: None when squeue no longer lists it."""
        p = self.run("squeue", "-h", "-t", "all", "-j", str(job_id), "-o", "%T", check=False)
        return p.stdout.strip() or None

    def wait_for(self, job_id: int, states: str | Iterable[str], timeout: float = 120.0) -> dict[str, str]:
        """Poll (with backoff, 0.1 s to 2 s) until the job's ``JobState`` is one of ``states``; returns
        its scontrol record. While the job's processes are being cleaned up scontrol shows
        ``COMPLETING`` instead of the final state, so a final state returned here means they are gone.
        Raises TimeoutError naming the last state and reason seen.
        """
        wanted = {states} if isinstance(states, str) else set(states)
        deadline = time.monotonic() + timeout
        delay, last = 0.1, None
        while True:
            last = self.job(job_id)
            if last is not None and last.get("JobState") in wanted:
                return last
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"job {job_id} not in {sorted(wanted)} after {timeout:.0f} s; last: "
                    f"{(last or {}).get('JobState')} reason={(last or {}).get('Reason')}"
                )
            time.sleep(delay)
            delay = min(delay * 1.5, 2.0)

    def active_jobs(self) -> list[int]:
        out = self.run("squeue", "-h", "-o", "%i").stdout.split()
        return [int(j.split("_")[0]) for j in out if j]

    def cancel_all(self, timeout: float = 60.0) -> None:
        """scancel every job still queued or running and wait until squeue lists none."""
        jobs = self.active_jobs()
        if jobs:
            self.run("scancel", *map(str, jobs), check=False)
        deadline = time.monotonic() + timeout
        delay = 0.1
        while self.active_jobs():
            if time.monotonic() > deadline:
                raise TimeoutError(f"jobs still listed after scancel: {self.active_jobs()}")
            time.sleep(delay)
            delay = min(delay * 1.5, 1.0)

    def node_info(self) -> dict[str, str]:
        """``scontrol show node -o NODE`` as a dict (``State``, ``Reason``, ``CPUAlloc``, ...)."""
        return parse_scontrol_line(self.run("scontrol", "show", "node", "-o", self.node).stdout)

    def node_state(self) -> str | None:
        """``sinfo``'s state of the node in upper case (``IDLE``, ``MIXED``, ``ALLOCATED``, ``DOWN``...)."""
        p = self.run("sinfo", "-h", "-N", "-n", self.node, "-o", "%T", check=False, timeout=15)
        states = p.stdout.split()
        return states[0].upper().rstrip("*~#!%$@^-") if p.returncode == 0 and states else None

    @property
    def kill_wait(self) -> int:
        """Seconds between SIGTERM and SIGKILL (``KillWait``)."""
        return int(self.conf["KillWait"])

    def check_alive(self) -> None:
        """Raise :class:`SlurmError` (with the log tails) when a daemon has died."""
        dead = {n: p.returncode for n, p in self._procs.items() if p.poll() is not None}
        if dead:
            raise SlurmError(f"SLURM test daemons died: {dead}\n{self.log_tails()}")

    def reset(self, timeout: float = 60.0) -> None:
        """Between tests: no jobs left, the node back in service and idle."""
        self.check_alive()
        self.cancel_all(timeout=timeout)
        if self.node_state() not in ("IDLE", None):
            self.run("scontrol", "update", f"NodeName={self.node}", "State=RESUME", check=False)
        self._wait(self._node_idle, time.monotonic() + timeout, f"node {self.node} not idle after a test")


# ------------------------------------------------------------------------------------------ fixtures
# Registered for every test folder by tests/conftest.py.


@pytest.fixture(scope="session")
def slurm_cluster_session() -> Iterator[SlurmCluster]:
    """The session's single-node cluster (started on first use, stopped and removed at the end).

    Skips, with the reason, only when the binaries are missing; a cluster that is
    installed but does not come up is an error, not a skip.
    """
    reason = unavailable_reason()
    if reason:
        pytest.skip(reason)
    with SlurmCluster.start() as cluster:
        yield cluster


@pytest.fixture
def slurm_cluster(slurm_cluster_session: SlurmCluster) -> Iterator[SlurmCluster]:
    """The session's cluster for one test: afterwards every job left is cancelled and the node is
    resumed (if a test set it DOWN) and idle again, so tests do not see each other's jobs."""
    slurm_cluster_session.check_alive()
    yield slurm_cluster_session
    slurm_cluster_session.reset()


if __name__ == "__main__":  # a cluster to poke at by hand
    with SlurmCluster.start(extra_conf=dict(a.split("=", 1) for a in sys.argv[1:])) as c:
        print(f"export SLURM_CONF={c.conf_path}   # cluster up in {c.root}; Ctrl-C stops it", flush=True)
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        signal.sigwait({signal.SIGINT, signal.SIGTERM})
