"""The readable index of each run (results/runs/<run>/index.json and one symlink per stage; for a sweep,
results/runs/<run.name>/compare links its comparison), and what the terminal says when a run ends.

The index names a run, not a stage key, so it is written by hooks, never by a
job (a job would rerun whenever the config switched between runs that share
their keyed results). It is written for every run whose outputs all exist:
after a successful run (onsuccess), and when the main process exits, because
Snakemake skips onsuccess when there is nothing to be done, which is exactly
the case of switching back to a config whose results are already there. A dry
run writes nothing.

After a successful run each run's summary is printed (:func:`sssfab.summary.run_summary`:
the job archive, the layout or the errors, the warnings); after a failed one,
each failed stage's one-line message (:func:`sssfab.summary.failure_messages`).
"""

import atexit
import json
import os
import time

from snakemake.logging import logger
from snakemake_interface_executor_plugins.settings import ExecMode

from sssfab import summary as sssfab_summary

RUNS_DIR = "results/runs"
STARTED = time.time()


def write_complete_run_indexes():
    """Index every run whose outputs all exist; return {run name: its outputs} of those."""
    complete = {}
    for name, run in RUNS.items():
        outputs = {stage: stage_outputs(stage, key) for stage, key in run["keys"].items()}
        if all(os.path.exists(path) for files in outputs.values() for path in files.values()):
            write_run_index(name, run, outputs)
            complete[name] = outputs
    if COMPARISON and all(os.path.exists(path) for path in COMPARISON["outputs"].values()):
        folder = os.path.join(RUNS_DIR, config["run"]["name"])
        os.makedirs(folder, exist_ok=True)
        link_atomically(os.path.join(folder, "compare"), os.path.dirname(COMPARISON["outputs"]["table"]))
    return complete


def write_run_index(name, run, outputs):
    folder = os.path.join(RUNS_DIR, name)
    os.makedirs(folder, exist_ok=True)
    stages = {}
    for stage, files in outputs.items():
        stage_dir = os.path.dirname(next(iter(files.values())))
        stages[stage] = {"key": run["keys"][stage], "dir": stage_dir, "outputs": files}
        link_atomically(os.path.join(folder, stage), stage_dir)
    index = {"run": name, "stages": stages, "config": run["config"]}
    path = os.path.join(folder, "index.json")
    with open(f"{path}.tmp", "w") as handle:
        json.dump(index, handle, indent=2)
        handle.write("\n")
    os.replace(f"{path}.tmp", path)


def link_atomically(link, target):
    """Make ``link`` a relative symlink to ``target``, replacing what was there."""
    temporary = f"{link}.tmp"
    if os.path.lexists(temporary):
        os.remove(temporary)
    os.symlink(os.path.relpath(target, os.path.dirname(link)), temporary)
    os.replace(temporary, link)


def index_at_exit():
    if not workflow.dryrun:
        write_complete_run_indexes()


if workflow.exec_mode == ExecMode.DEFAULT:
    atexit.register(index_at_exit)


onsuccess:
    for name, outputs in write_complete_run_indexes().items():
        logger.info("\n".join(sssfab_summary.run_summary(name, outputs, RUNS_DIR)))


onerror:
    stage_logs = [stage_log(stage).format(key=key) for run in RUNS.values() for stage, key in run["keys"].items()]
    for message in sssfab_summary.failure_messages(stage_logs, STARTED):
        logger.error(message)
