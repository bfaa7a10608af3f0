"""Test order, and the tiny config's run that the workflow tests share.

The tests run in one process per core (pytest-xdist, ``addopts`` in pyproject.toml), each
module in one process (``--dist loadscope``: a module's fixtures are made once), the modules
in the order below (``--no-loadscope-reorder``). The modules that simulate with pmcxcl run
first, so no process runs them after it has used pyopencl.

pmcxcl brings its own OpenCL loader. In one process, once pyopencl has set up
PoCL (tests/test_diffusion_cl.py), a later pmcxcl simulation crashes the
interpreter (segmentation fault); the other order works.
"""

import fcntl
import os
import shutil

import pytest

if os.environ.get("PYTEST_XDIST_WORKER"):
    # One process per core: BLAS threads of their own (here and in the workflows' jobs) would only contend.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

MONTE_CARLO_MODULES = ("test_montecarlo.py", "test_verification.py")  # the modules that simulate with pmcxcl
# Modules that take minutes (whole-workflow runs), started next in this order so that the processes end
# together; the first of them to need the tiny run (test_workflow_dag) makes it.
LONG_MODULES = ("test_workflow_heterogeneous.py", "test_workflow_dag.py", "test_workflow_fabrication.py",
                "test_slurm.py")


def _rank(name: str) -> int:
    if name in MONTE_CARLO_MODULES:
        return 0
    return 1 + LONG_MODULES.index(name) if name in LONG_MODULES else 1 + len(LONG_MODULES)


def pytest_collection_modifyitems(session, config, items):
    items.sort(key=lambda item: _rank(item.path.name))


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """A copy of the workflow in which the tiny config has run, once per test run (the first process that needs
    it makes it while the others wait): tests read it, or run on in a copy of it (``test_workflow_dag.copy_run``)."""
    from test_workflow_dag import TINY, copy_workflow, snakemake

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # this run's directory, shared by its processes
    workdir, made = root / "tiny-run", root / "tiny-run.made"
    with open(root / "tiny-run.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not made.exists():
            shutil.rmtree(workdir, ignore_errors=True)  # what a process that failed left
            copy_workflow(workdir)
            snakemake(workdir, TINY, dry_run=False)
            made.touch()
    return workdir
