"""Shared test configuration for tsopt.

- float64 default dtype and one intra-op thread (the physics is float64; one thread keeps the
  numbers reproducible and the suite fair on the 2-core CI machine).
- ``@pytest.mark.slow``: skipped unless ``--runslow`` is given or the marker is selected
  explicitly with ``-m slow`` (e.g. ``pytest -m slow`` or ``pytest -m "slow or not slow"``).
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


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "slow: long-running test (minutes); skipped unless --runslow or -m slow"
    )


def pytest_collection_modifyitems(config, items):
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
