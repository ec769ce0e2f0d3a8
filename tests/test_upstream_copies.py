"""The tables and helpers tsopt copied from its dependencies, against the originals: DOP853's
coefficients (scipy), torchdiffeq's Butcher tableaus, RMS norm and initial step selection. The
library itself imports none of these private names; only this test does, to check the copies."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tsopt.integrate.backends import torch_ode
from tsopt.integrate.backends.numba import tableau
from tsopt.integrate.backends.torch_tableaus import TABLEAUS


def test_dop853_coefficients_equal_scipys_bit_for_bit():
    upstream = pytest.importorskip("scipy.integrate._ivp.dop853_coefficients")
    for name in ("N_STAGES", "N_STAGES_EXTENDED", "INTERPOLATOR_POWER"):
        assert getattr(tableau, name) == getattr(upstream, name), name
    for name in ("A", "B", "C", "E3", "E5", "D"):
        ours, theirs = getattr(tableau, name), np.asarray(getattr(upstream, name), dtype=np.float64)
        assert ours.shape == theirs.shape and ours.tobytes() == theirs.tobytes(), name


def test_torchdiffeq_tableaus_equal_torchdiffeqs():
    odeint = pytest.importorskip("torchdiffeq._impl.odeint")
    for method, (order, alpha, beta, c_sol, c_error) in TABLEAUS.items():
        solver = odeint.SOLVERS[method]
        tab = solver.tableau
        assert order == solver.order, method
        assert alpha == tuple(tab.alpha.tolist()), method
        assert beta == tuple(tuple(b.tolist()) for b in tab.beta), method
        assert c_sol == tuple(tab.c_sol.tolist()) and c_error == tuple(tab.c_error.tolist()), method
    assert set(TABLEAUS) == set(torch_ode.METHODS)


def test_rms_norm_and_initial_step_equal_torchdiffeqs():
    misc = pytest.importorskip("torchdiffeq._impl.misc")
    rng = np.random.default_rng(0)
    for _ in range(20):
        y0 = torch.from_numpy(rng.normal(size=(3, 5)))
        A = torch.from_numpy(rng.normal(size=(5, 5)))

        def f(t, y):
            return torch.sin(t) * y @ A

        t0 = torch.tensor(float(rng.uniform(0, 2)), dtype=torch.float64)
        rtol = torch.tensor(10.0 ** rng.uniform(-10, -4), dtype=torch.float64)
        atol = torch.tensor(10.0 ** rng.uniform(-12, -6), dtype=torch.float64)
        order = int(rng.integers(1, 8))
        assert torch_ode.rms_norm(y0).item() == misc._rms_norm(y0).item()
        ours = torch_ode.select_initial_step(f, t0, y0, order, rtol, atol, torch_ode.rms_norm)
        theirs = misc._select_initial_step(f, t0, y0, order, rtol, atol, misc._rms_norm)
        assert ours.item() == theirs.item()
    zero = torch.zeros(3, 5, dtype=torch.float64)  # the tiny-derivative branches
    assert (torch_ode.select_initial_step(lambda t, y: 0 * y, t0, zero, 4, rtol, atol, torch_ode.rms_norm).item()
            == misc._select_initial_step(lambda t, y: 0 * y, t0, zero, 4, rtol, atol, misc._rms_norm).item())
