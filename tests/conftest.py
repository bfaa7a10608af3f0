"""Test order: the Monte Carlo tests (pmcxcl) run first.

pmcxcl brings its own OpenCL loader. In one process, once pyopencl has set up
PoCL (tests/test_diffusion_cl.py), a later pmcxcl simulation crashes the
interpreter (segmentation fault); the other order works. So the tests that
run pmcxcl go before all others.
"""

MONTE_CARLO_MODULES = ("test_montecarlo.py",)


def pytest_collection_modifyitems(session, config, items):
    items.sort(key=lambda item: item.path.name not in MONTE_CARLO_MODULES)
