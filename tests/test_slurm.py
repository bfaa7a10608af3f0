"""The workflow on a real SLURM cluster, through the shipped profile (profiles/slurm).

The test starts a one-node cluster from the distribution's packages (munged,
slurmctld, slurmd) in a temporary directory: its own slurm.conf, munge key,
sockets, ports, state, spool and log files; nothing of the machine's own SLURM
or munge setup is read or changed. It runs the tiny config's first stages (up
to the homogeneous mapping: every stage's rule comes from the one stage table)
through the SLURM executor plugin as a user would, checks that each ran as a
SLURM job with the threads, memory and time its rule declares, and that the
outputs equal those of a local run. It stops only the daemons it started, by the pids they
recorded.

What a cluster without an accounting database needs:
- ``sacct`` cannot answer, so the plugin queries job states with ``squeue``,
  which lists finished jobs for MinJobAge seconds; the plugin accepts that only
  if MinJobAge is at least 3 times its first status check delay;
- no cgroups: process tracking by /proc, no task plugin, no accounting gatherer;
- slurmd is named by the node's name in slurm.conf (``-N localhost``), whatever
  the host is called, and the node's memory must not exceed what ``slurmd -C``
  finds, or the node is marked invalid.
The plugin's job step (snakemake-executor-plugin-slurm-jobstep 0.6.1) runs each
job under ``srun`` with every SLURM_* variable removed, SLURM_CONF included, so
an srun there cannot find a slurm.conf that is not in /etc/slurm; the test puts
a wrapper first on PATH that gives srun the test cluster's config.
"""

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from test_workflow_dag import STAGES, TINY, copy_workflow, run_index

pytest.importorskip("snakemake_executor_plugin_slurm", reason="snakemake-executor-plugin-slurm is not installed")

SEARCH_PATH = os.pathsep.join([os.environ.get("PATH", ""), "/usr/sbin", "/sbin"])
PROGRAMS = ("mungekey", "munged", "slurmctld", "slurmd", "sbatch", "srun", "squeue", "scancel", "sinfo")
MISSING = [name for name in PROGRAMS if shutil.which(name, path=SEARCH_PATH) is None]
INSTALL = "apt-get install -y slurmctld slurmd slurm-client munge"

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(bool(MISSING),
                       reason=f"SLURM is not installed (no {', '.join(MISSING)}); on Debian: {INSTALL}"),
    pytest.mark.skipif(sys.platform != "linux" or os.geteuid() != 0,
                       reason="slurmd starts jobs as their user, so it must run as root (on Linux)"),
]

PARTITION = "sssfab-test"  # not the default partition: a job gets it only through the profile's setting
FIRST_STATUS_CHECK_S = 2  # the plugin's first squeue this long after a submission, then every 10 s more
MIN_JOB_AGE_S = 1800  # squeue lists a finished job this long (longer than the run); the plugin wants >= 3 *
# FIRST_STATUS_CHECK_S
STARTUP_S = 30
RUN_TIMEOUT_S = 300
UNTIL = "homogeneous"  # the stages run on the cluster: this one and what it needs
ON_SLURM = STAGES[:STAGES.index(UNTIL) + 1]
SLURM_ENV_PREFIXES = ("SLURM_", "SBATCH_", "SRUN_", "SQUEUE_", "SINFO_")
RULE_JOB = re.compile(r"^rule (\w+):\n((?:    .*\n)*)", re.MULTILINE)  # a remote job Snakemake plans (its block)
SUBMITTED = re.compile(r"^Job (\d+) has been submitted with SLURM jobid (\d+)", re.MULTILINE)


def program(name: str) -> str:
    return shutil.which(name, path=SEARCH_PATH)


@dataclass
class Cluster:
    root: Path
    env: dict  # the environment that reaches this cluster (SLURM_CONF, PATH with the srun wrapper)

    def query(self, *command: str) -> str:
        done = subprocess.run([program(command[0]), *command[1:]], env=self.env, capture_output=True, text=True,
                              timeout=30)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(command)} failed: {done.stderr}\n{self.logs()}")
        return done.stdout

    def node_state(self) -> str:
        """The node's state, or '' while the cluster cannot tell."""
        try:
            return self.query("sinfo", "--noheader", "--format=%T").strip()
        except RuntimeError:
            return ""

    def logs(self) -> str:
        """The end of each daemon's log, for failure messages."""
        logs = sorted((self.root / "log").glob("*"))
        return "\n".join(f"--- {log.name} (end)\n{log.read_text()[-3000:]}" for log in logs)


def free_ports(count: int) -> list[int]:
    probes = [socket.socket() for _ in range(count)]
    try:
        for probe in probes:
            probe.bind(("127.0.0.1", 0))
        return [probe.getsockname()[1] for probe in probes]
    finally:
        for probe in probes:
            probe.close()


def this_node() -> str:
    """The node line of slurm.conf for this machine, as slurmd detects it, named localhost."""
    detected = subprocess.run([program("slurmd"), "-C"], capture_output=True, text=True, check=True, timeout=30)
    line = detected.stdout.splitlines()[0]
    return re.sub(r"^NodeName=\S+", "NodeName=localhost NodeAddr=127.0.0.1", line)


def slurm_conf(root: Path, munge_socket: Path) -> str:
    controller_port, node_port = free_ports(2)
    return f"""\
ClusterName=sssfabtest
SlurmctldHost=localhost
SlurmctldPort={controller_port}
SlurmdPort={node_port}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={munge_socket}
StateSaveLocation={root}/state
SlurmdSpoolDir={root}/spool
SlurmctldPidFile={root}/run/slurmctld.pid
SlurmdPidFile={root}/run/slurmd.pid
SlurmctldLogFile={root}/log/slurmctld.log
SlurmdLogFile={root}/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
MinJobAge={MIN_JOB_AGE_S}
MailProg=/bin/true
{this_node()}
PartitionName={PARTITION} Nodes=localhost Default=NO MaxTime=INFINITE State=UP
"""


def wait_for(condition, what: str, cluster_logs):
    deadline = time.monotonic() + STARTUP_S
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.2)
    raise RuntimeError(f"{what} within {STARTUP_S} s\n{cluster_logs()}")


def read_pid(pid_file: Path):
    try:
        return int(pid_file.read_text().split()[0])
    except (FileNotFoundError, IndexError, ValueError):
        return None


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state != "Z"  # an orphaned daemon's zombie waits for a reaper that may never come


def stop(pid: int, name: str):
    """Stop the daemon ``name`` that recorded ``pid``, unless that pid is no longer it."""
    try:
        if Path(f"/proc/{pid}/comm").read_text().strip() != name:
            return
        os.kill(pid, signal.SIGTERM)
        deadline = time.monotonic() + 15
        while alive(pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        if alive(pid):
            os.kill(pid, signal.SIGKILL)
    except (FileNotFoundError, ProcessLookupError):
        pass


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    root = tmp_path_factory.mktemp("slurm")
    for folder in ("munge", "state", "spool", "log", "run", "bin"):
        (root / folder).mkdir()
    (root / "munge").chmod(0o755)  # munged wants its socket's folder searchable by all
    key, munge_socket = root / "munge" / "munge.key", root / "munge" / "munge.socket"
    subprocess.run([program("mungekey"), "--create", f"--keyfile={key}"], check=True, timeout=30)
    conf = root / "slurm.conf"
    conf.write_text(slurm_conf(root, munge_socket))
    srun = root / "bin" / "srun"
    srun.write_text(f'#!/bin/sh\nSLURM_CONF={conf} exec {program("srun")} "$@"\n')
    srun.chmod(0o755)
    env = {name: value for name, value in os.environ.items() if not name.startswith(SLURM_ENV_PREFIXES)}
    env["SLURM_CONF"] = str(conf)
    env["PATH"] = os.pathsep.join([str(root / "bin"), str(Path(sys.executable).parent), SEARCH_PATH])
    running = Cluster(root, env)

    daemons = [
        # --force: the socket lies under pytest's private temporary folder, which munged would refuse
        # as inaccessible to other users; only root talks to it here
        ("munged", root / "run" / "munged.pid",
         ["--force", f"--socket={munge_socket}", f"--key-file={key}", f"--pid-file={root}/run/munged.pid",
          f"--log-file={root}/log/munged.log", f"--seed-file={root}/munge/munged.seed"]),
        ("slurmctld", root / "run" / "slurmctld.pid", ["-f", str(conf)]),
        ("slurmd", root / "run" / "slurmd.pid", ["-f", str(conf), "-N", "localhost"]),
    ]
    started = []
    try:
        for name, pid_file, arguments in daemons:
            with open(root / "log" / f"{name}.out", "w") as out:  # each forks, detaches and records its pid
                done = subprocess.run([program(name), *arguments], env=env, stdin=subprocess.DEVNULL, stdout=out,
                                      stderr=subprocess.STDOUT, timeout=30)
            if done.returncode != 0:
                raise RuntimeError(f"{name} did not start (exit status {done.returncode})\n{running.logs()}")
            started.append((wait_for(lambda: read_pid(pid_file), f"{name} wrote no pid file", running.logs), name))
        wait_for(lambda: running.node_state() == "idle", "the node did not come up idle", running.logs)
        yield running
    finally:
        for pid, name in reversed(started):
            stop(pid, name)


def snakemake_on_slurm(workdir: Path, cluster: Cluster) -> str:
    """Run the tiny config's stages up to ``UNTIL`` with the SLURM profile; return the output. SIGINT on a
    timeout cancels the jobs."""
    command = [
        sys.executable, "-m", "snakemake", "--workflow-profile", "profiles/slurm", "--configfile", TINY, "--until", UNTIL,
        "--slurm-status-command", "squeue", "--slurm-init-seconds-before-status-checks", str(FIRST_STATUS_CHECK_S),
        "--slurm-keep-successful-logs", "--retries", "0",
    ]
    env = dict(cluster.env, SSSFAB_SLURM_PARTITION=PARTITION, PYTHONDONTWRITEBYTECODE="1")
    with subprocess.Popen(command, cwd=workdir, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True) as run:
        try:
            output, _ = run.communicate(timeout=RUN_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            run.send_signal(signal.SIGINT)
            try:
                output, _ = run.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                run.kill()
                output, _ = run.communicate()
            pytest.fail(f"the SLURM run took more than {RUN_TIMEOUT_S} s:\n{output}\n{cluster.logs()}")
    assert run.returncode == 0, f"{output}\n{cluster.logs()}"
    return output


def time_limit(minutes: int) -> str:
    """A runtime in minutes as squeue writes a time limit."""
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:00" if hours else f"{minutes}:00"


TIMING_KEYS = ("timings_s", "peak_memory_mb", "seconds", "run_time_s")


def without_timings(value):
    """A JSON value without the entries that time a job or measure its memory (they differ run to run)."""
    if isinstance(value, dict):
        return {key: without_timings(item) for key, item in value.items() if key not in TIMING_KEYS}
    if isinstance(value, list):
        return [without_timings(item) for item in value]
    return value


def test_the_tiny_config_runs_as_slurm_jobs_and_makes_what_a_local_run_makes(cluster, tiny_run, tmp_path):
    on_slurm = copy_workflow(tmp_path / "slurm")
    output = snakemake_on_slurm(on_slurm, cluster)
    local = tiny_run

    # each stage was submitted once, and ran to completion on the cluster with what its rule declares
    slurm_job_ids = dict(SUBMITTED.findall(output))
    submitted = {
        rule: (block, slurm_job_ids.get(re.search(r"^    jobid: (\d+)$", block, re.MULTILINE)[1]))
        for rule, block in RULE_JOB.findall(output)
    }
    assert sorted(submitted) == sorted(ON_SLURM) and len(slurm_job_ids) == len(ON_SLURM), output
    assert all(job_id is not None for _, job_id in submitted.values()), output
    assert not re.search(r"^localrule ", output, re.MULTILINE)
    queue = cluster.query("squeue", "--states=all", "--noheader", "--format=%i|%k|%T|%P|%C|%m|%l")
    jobs = {job_id: rest for job_id, *rest in (line.split("|") for line in queue.splitlines())}
    assert len(jobs) == len(ON_SLURM), queue
    # the keys of the local run (an index is written only for a run whose outputs all exist): each job's name
    # holds its key, and its outputs lie under it
    local_index = run_index(local, "tiny")
    keys = {stage: entry["key"] for stage, entry in local_index["stages"].items()}
    for rule, (block, job_id) in submitted.items():
        threads = re.search(r"^    threads: (\d+)$", block, re.MULTILINE)
        resources = dict(re.findall(r"(\w+)=([^,\n]+)", re.search(r"^    resources: (.*)$", block, re.MULTILINE)[1]))
        assert resources["slurm_partition"] == PARTITION
        assert jobs[job_id] == [
            f"rule_{rule}_wildcards_{keys[rule]}", "COMPLETED", PARTITION, threads[1] if threads else "1",
            f"{resources['mem_mb']}M", time_limit(int(resources["runtime"])),
        ]
        job_log = on_slurm / ".snakemake" / "slurm_logs" / f"rule_{rule}" / keys[rule] / f"{job_id}.log"
        assert f"Finished jobid: 0 (Rule: {rule})" in job_log.read_text()

    # the same numbers as a local run
    for stage in ON_SLURM:
        for path in local_index["stages"][stage]["outputs"].values():
            if path.endswith(".json"):
                made, expected = (json.loads((run / path).read_text()) for run in (on_slurm, local))
                assert without_timings(made) == without_timings(expected), path
            elif path.endswith(".npz"):
                with np.load(on_slurm / path) as made, np.load(local / path) as expected:
                    assert sorted(made.files) == sorted(expected.files), path
                    for name in expected.files:
                        np.testing.assert_array_equal(made[name], expected[name], err_msg=f"{path}: {name}")
