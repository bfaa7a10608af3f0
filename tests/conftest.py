"""Test order, and the tiny config's run that the workflow tests share.

The Monte Carlo tests (pmcxcl) run first.

pmcxcl brings its own OpenCL loader. In one process, once pyopencl has set up
PoCL (tests/test_diffusion_cl.py), a later pmcxcl simulation crashes the
interpreter (segmentation fault); the other order works. So the tests that
run pmcxcl go before all others.
"""

import pytest

MONTE_CARLO_MODULES = ("test_montecarlo.py",)


def pytest_collection_modifyitems(session, config, items):
    items.sort(key=lambda item: item.path.name not in MONTE_CARLO_MODULES)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """A copy of the workflow in which the tiny config has run, once per session: tests read it, or run on in
    a copy of it (``test_workflow_dag.copy_run``)."""
    from test_workflow_dag import TINY, copy_workflow, snakemake

    workdir = copy_workflow(tmp_path_factory.mktemp("tiny-run"))
    snakemake(workdir, TINY, dry_run=False)
    return workdir
