"""Shared test configuration for tsopt.

- float64 default dtype and one intra-op thread (the physics is float64; one thread keeps the
  numbers reproducible and the suite fair on the 2-core CI machine).
- ``@pytest.mark.slow``: skipped unless ``--runslow`` is given or the marker is selected
  explicitly with ``-m slow`` (e.g. ``pytest -m slow`` or ``pytest -m "slow or not slow"``).
- ``core``: the tests of the modules in :data:`CORE` (the engine, gradients, optimizers, configs,
  and the copies of third-party tables against upstream), which ``.ci/run`` also runs at the
  declared minimum versions of the dependencies (``pytest -m core``).
- Parallel by default (``-n auto --dist loadgroup`` in pyproject.toml, pytest-xdist): the tests
  that ``torch.compile`` (its first compilation costs ~10 s in each process) run in one worker;
  the numba kernels are compiled once and shared through the kernel cache (a file lock makes
  the second worker wait for the first's compilation and load it). ``-n 0`` runs in-process.
- Small fixtures used by several test files.
"""

from __future__ import annotations

import pytest
import torch

torch.set_default_dtype(torch.float64)
torch.set_num_threads(1)


def pytest_addoption(parser):
    parser.addoption(
        "--runslow", action="store_true", default=False,
        help="also run tests marked @pytest.mark.slow (long simulations, t_end=100 adjoints)",
    )


#: test modules whose tests are marked ``core``
CORE = ("test_upstream_copies", "test_simulate", "test_compiled", "test_params", "test_optim", "test_config")


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "slow: long-running test (minutes); skipped unless --runslow or -m slow"
    )
    config.addinivalue_line("markers", "core: run at the declared minimum dependency versions too (.ci/run)")
    config.addinivalue_line("markers", "xdist_group(name): tests that one pytest-xdist worker runs together")
    config.addinivalue_line("markers", "torch_compile: the test torch.compiles (run in the worker that does)")


def _uses_torch_compile(item) -> bool:
    return (item.module.__name__.endswith("test_torch_path") or "compiled-step" in item.nodeid
            or item.get_closest_marker("torch_compile") is not None)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module.__name__.rsplit(".", 1)[-1] in CORE:
            item.add_marker(pytest.mark.core)
        if _uses_torch_compile(item):  # read by pytest-xdist's loadgroup scheduling; a no-op without it
            item.add_marker(pytest.mark.xdist_group("torch_compile"))
    if config.getoption("--runslow"):
        return
    # An explicit marker expression that mentions "slow" (e.g. ``-m slow``) selects them.
    if "slow" in (config.getoption("-m") or ""):
        return
    skip = pytest.mark.skip(reason="slow test: run with --runslow or -m slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def criterion():
    """The paper's criterion, eq. (43): psi = int_0^t_end theta^2 dt."""
    from tsopt.criteria import SquaredStateIntegral

    return SquaredStateIntegral("theta")


@pytest.fixture
def short_pendulum():
    """The benchmark pendulum with a 10 s horizon (a full 100 s solve costs ~0.5-1 s here)."""
    from tsopt.systems.pendulum import ElasticPendulum

    return ElasticPendulum(t_end=10.0)
