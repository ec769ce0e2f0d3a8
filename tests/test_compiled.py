"""The compiled backend (issue 9): the traced right-hand side equals the model's, the compiled
DOP853 equals scipy's DOP853 to rounding, each batch member equals its solo solve, and failing
members end with their own reason, never a hang (issue 10's budgets)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch

from tsopt.criteria import SquaredStateIntegral
from tsopt.integrate import Solver, simulate
from tsopt.integrate.backends import choose_backend
from tsopt.integrate.compiled import kernels
from tsopt.integrate.trace import TraceError, trace
from tsopt.systems.pendulum import ElasticPendulum
from tsopt.systems.tmd import TunedMassDamper

THETA = SquaredStateIntegral("theta")
NUMBA, SCIPY = Solver(backend="numba"), Solver(backend="scipy")
F64 = dict(dtype=torch.float64)


def _designs():
    # nominal, both global optima of the benchmark, a soft spring, a stiff one
    return {
        "c": torch.tensor([20.0, 40.0, 12.81, 10.0, 33.0], **F64),
        "d": torch.tensor([1.0, 0.1358, 0.1, 3.0, 0.5], **F64),
        "k": torch.tensor([1.0, 4.0, -4.0, 0.0, 1.3], **F64),
    }


@pytest.fixture(scope="module")
def pendulum():
    return ElasticPendulum(t_end=20.0)


def test_traced_source_evaluates_like_the_model(pendulum):
    """The generated scalar code, run as plain Python, gives the model's rhs and integrand."""
    THETA.bind(pendulum)
    p = pendulum.prepare(pendulum.values(_designs()))
    traced = trace(pendulum, THETA, p)
    ns: dict = {}
    exec(traced.source, ns)
    P = traced.pack(p, 5).detach().numpy()
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(-1, 1, 5), rng.uniform(0.5, 2, 5), rng.normal(size=5), rng.normal(size=5)])
    f = pendulum.rhs(0.0, torch.from_numpy(x), p).detach().numpy()
    for b in range(5):
        out = np.empty(5)
        ns["ext"](0.0, x[b], P[b], out)
        np.testing.assert_allclose(out[:4], f[b], rtol=1e-15, atol=1e-15)
        assert out[4] == x[b, 0] ** 2
        assert bool(ns["valid"](x[b], P[b])) is True
    assert bool(ns["valid"](np.array([0.0, 0.001, 0.0, 0.0]), P[0])) is False  # r below r_min


def test_a_python_branch_on_the_state_is_refused():
    class Branchy(ElasticPendulum):
        def rhs(self, t, x, p):
            if (x[..., 1] > 0).all():  # data-dependent Python control flow cannot be traced
                return super().rhs(t, x, p)
            raise AssertionError("r > 0 along the whole solve")

    system = Branchy(t_end=1.0)
    THETA.bind(system)
    with pytest.raises(TraceError, match="branches in Python"):
        trace(system, THETA, system.prepare(system.values()))
    # auto falls back to scipy, an explicit numba says why
    assert choose_backend(Solver(), system, THETA, system.prepare(system.values()))[0] == "scipy"
    with pytest.raises(ValueError, match="solver.backend='numba'.*cannot be compiled"):
        simulate(system, THETA, solver=NUMBA)
    assert math.isfinite(simulate(system, THETA).psi.item())


@pytest.mark.parametrize("sensitivity", [None, "forward"])
def test_compiled_dop853_equals_scipy_dop853(pendulum, sensitivity):
    """Same method, same step-size control, same dense output: agreement to rounding (1e-10
    over 20 s, 1e-12 in psi), far below the tolerance, on a grid of output times and in the gradient."""
    t = torch.linspace(0.0, 20.0, 81, **F64)
    wrt = ["c", "d", "k"] if sensitivity else ()
    a = simulate(pendulum, THETA, _designs(), t_eval=t, solver=NUMBA, sensitivity=sensitivity, wrt=wrt)
    b = simulate(pendulum, THETA, _designs(), t_eval=t, solver=SCIPY, sensitivity=sensitivity, wrt=wrt)
    assert not a.failed.any()
    # scipy's batch is one system with one step sequence, so its members agree with solo
    # solves only to the tolerance (5e-7 relative in psi here); each compiled member is a
    # solo solve and agrees with solo scipy solves to rounding
    torch.testing.assert_close(a.psi, b.psi, rtol=1e-5, atol=0)
    for i in range(5):
        solo = simulate(pendulum, THETA, {k: v[i] for k, v in _designs().items()}, t_eval=t, solver=SCIPY,
                        sensitivity=sensitivity, wrt=wrt)
        torch.testing.assert_close(a.x[:, i], solo.x[:, 0], rtol=1e-9, atol=1e-10)
        torch.testing.assert_close(a.psi[i], solo.psi[0], rtol=1e-12, atol=0)
        if sensitivity:
            for k in wrt:
                torch.testing.assert_close(a.dpsi[k][i], solo.dpsi[k][0], rtol=1e-10, atol=1e-13)


def test_batch_members_equal_their_solo_solves_with_failing_members(pendulum):
    """Each member has its own step sequence: its result is bit for bit its solo solve, and a
    failing member (NaN or infinite parameter, a collapse, a spent step budget) fails alone."""
    c = torch.tensor([20.0, float("nan"), 20.0, 10.0, 40.0, 20.0], **F64)
    d = torch.tensor([1.0, 1.0, float("inf"), 0.1, 0.1358, 1e300], **F64)
    k = torch.tensor([1.0, 1.0, 1.0, -4.0, 4.0, 1.0], **F64)
    system = ElasticPendulum(t_end=100.0)
    solver = Solver(backend="numba", max_steps=20_000)
    tr = simulate(system, THETA, {"c": c, "d": d, "k": k}, solver=solver, sensitivity="forward", wrt=["c", "d", "k"])
    assert tr.failed.tolist() == [False, True, True, True, False, True]
    assert "non-finite" in tr.reasons[1] and "non-finite" in tr.reasons[2]
    assert tr.reasons[3] == system.invalid_reason
    assert "step budget spent (solver.max_steps=20000)" in tr.reasons[5]
    for i in range(6):
        solo = simulate(system, THETA, {"c": c[i], "d": d[i], "k": k[i]}, solver=solver, sensitivity="forward",
                        wrt=["c", "d", "k"])
        assert solo.reasons[0] == tr.reasons[i]
        if not tr.failed[i]:
            assert solo.psi.item() == tr.psi[i].item()
            assert solo.dpsi["d"].item() == tr.dpsi["d"][i].item()


def test_scipy_backend_refuses_a_nan_start_instead_of_looping(pendulum):
    """scipy's initial step selection loops forever on a NaN derivative: the member is taken
    out with a reason and the others are solved."""
    tr = simulate(pendulum, THETA, {"c": torch.tensor([20.0, float("nan")], **F64)}, solver=SCIPY)
    assert tr.failed.tolist() == [False, True]
    assert "non-finite initial state" in tr.reasons[1]
    ref = simulate(pendulum, THETA, {"c": torch.tensor(20.0, **F64)}, solver=SCIPY)
    torch.testing.assert_close(tr.psi[0], ref.psi[0], rtol=1e-6, atol=0)  # one step sequence: to the tolerance


def test_step_budget_on_every_backend(pendulum):
    for solver in (Solver(backend="numba", max_steps=50), Solver(backend="scipy", max_steps=50),
                   Solver(backend="torchdiffeq", method="dopri5", max_steps=50)):
        tr = simulate(pendulum, THETA, solver=solver)
        assert tr.failed.item(), solver
        assert "max_steps" in tr.reasons[0] or "max_num_steps" in tr.reasons[0], tr.reasons


@pytest.mark.parametrize("value", [0, -1, 1.5, True])
def test_bad_step_budget_is_refused(value):
    with pytest.raises(ValueError, match="solver.max_steps"):
        Solver(max_steps=value)


@pytest.mark.parametrize("value", [0, -1.0, float("inf"), "x"])
def test_bad_wall_budget_is_refused(value):
    with pytest.raises(ValueError, match="solver.max_wall_s"):
        Solver(max_wall_s=value)


def test_wall_time_budget_on_every_backend():
    """A long horizon at a tight tolerance ends with the wall-time reason, not a hang (issue 10:
    t_end = 1e6 gave no first evaluation in 240 s)."""
    system = ElasticPendulum(t_end=1e6)
    huge = 10**9  # the step budget out of the way: the wall-time budget must end these solves
    for solver, limit in ((Solver(backend="numba", rtol=1e-12, atol=1e-14, max_steps=huge, max_wall_s=0.2), 5.0),
                          (Solver(backend="scipy", max_steps=huge, max_wall_s=0.5), 10.0),
                          (Solver(backend="torchdiffeq", method="dopri5", max_steps=huge, max_wall_s=0.5), 10.0)):
        t0 = time.perf_counter()
        tr = simulate(system, THETA, solver=solver)
        assert time.perf_counter() - t0 < limit, solver
        assert tr.failed.item() and "wall-time budget spent" in tr.reasons[0], (solver, tr.reasons)


def test_tuned_mass_damper_compiles_and_agrees():
    system = TunedMassDamper()
    crit = SquaredStateIntegral("x1")
    params = {"k_a": torch.tensor([0.03, 0.05], **F64), "c_a": torch.tensor([0.01, 0.02], **F64)}
    crit.bind(system)
    assert choose_backend(Solver(), system, crit, system.prepare(system.values(params)))[0] == "numba"
    a = simulate(system, crit, params, solver=NUMBA, sensitivity="forward", wrt=["k_a", "c_a"])
    for i in range(2):
        b = simulate(system, crit, {k: v[i] for k, v in params.items()}, solver=SCIPY, sensitivity="forward",
                     wrt=["k_a", "c_a"])
        torch.testing.assert_close(a.psi[i], b.psi[0], rtol=1e-11, atol=0)
        torch.testing.assert_close(a.dpsi["c_a"][i], b.dpsi["c_a"][0], rtol=1e-9, atol=0)


def test_kernels_are_compiled_once_per_model(pendulum):
    THETA.bind(pendulum)
    p = pendulum.prepare(pendulum.values())
    assert kernels(trace(pendulum, THETA, p), False) is kernels(trace(pendulum, THETA, p), False)
    other = ElasticPendulum(t_end=20.0, g=9.0)  # a model constant is compiled into the code
    assert trace(other, THETA, other.prepare(other.values())).source != trace(pendulum, THETA, p).source


def test_an_unwritable_kernel_cache_falls_back_to_a_temporary_one(tmp_path):
    from tsopt.integrate.compiled import _writable

    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert _writable(tmp_path / "cache") == tmp_path / "cache"
    fallback = _writable(blocker / "cache")  # cannot be created below a file
    assert fallback != blocker / "cache" and fallback.is_dir()
