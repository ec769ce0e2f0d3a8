"""The compiled backend: the traced right-hand side equals the model's, the compiled DOP853 equals
scipy's DOP853 to rounding, each batch member equals its solo solve, failing members end with their
own reason, never a hang, and the generated forward-mode code equals the complex step."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
import torch

from tsopt.criteria import SquaredStateIntegral
from tsopt.dynamics.base import AbstractSystem
from tsopt.integrate import Solver, simulate
from tsopt.integrate.backends import traced
from tsopt.integrate.backends.numba import kernels
from tsopt.integrate.backends.numba.dop853 import direction_groups
from tsopt.integrate.ode import COMPLEX_STEP, tangent_rows
from tsopt.integrate.trace import TraceError, trace
from tsopt.params import make_parameter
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
    # auto falls back to scipy and says why in the path, an explicit numba refuses
    with pytest.raises(ValueError, match="solver.backend='numba'.*cannot be compiled"):
        simulate(system, THETA, solver=NUMBA)
    tr = simulate(system, THETA)
    assert math.isfinite(tr.psi.item())
    assert tr.path.backend == "scipy" and "branches in Python" in tr.path.note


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
    if sensitivity:
        # control_tangents=False: the error norm controls the values only, the tangents ride on
        # the values' steps, so state and psi are the values solve's (to rounding: parameters
        # prepared in complex arithmetic differ in the last bit)
        free = simulate(pendulum, THETA, _designs(), t_eval=t, solver=Solver(backend="numba", control_tangents=False),
                        sensitivity=sensitivity, wrt=wrt)
        values = simulate(pendulum, THETA, _designs(), t_eval=t, solver=NUMBA)
        assert free.nfev == values.nfev < a.nfev  # the same steps, fewer than with the tangents controlled
        torch.testing.assert_close(free.x, values.x, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(free.psi, values.psi, rtol=1e-13, atol=0)
    for i in range(5):
        solo = simulate(pendulum, THETA, {k: v[i] for k, v in _designs().items()}, t_eval=t, solver=SCIPY,
                        sensitivity=sensitivity, wrt=wrt)
        torch.testing.assert_close(a.x[:, i], solo.x[:, 0], rtol=1e-9, atol=1e-10)
        torch.testing.assert_close(a.psi[i], solo.psi[0], rtol=1e-12, atol=0)
        if sensitivity:
            for k in wrt:
                torch.testing.assert_close(a.dpsi[k][i], solo.dpsi[k][0], rtol=1e-10, atol=1e-13)
                # the values-only error control: other steps, agreement to the tolerance
                torch.testing.assert_close(free.dpsi[k][i], solo.dpsi[k][0], rtol=2e-7, atol=1e-13)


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
                          (Solver(backend="numba", method="Radau", max_steps=huge, max_wall_s=0.5), 10.0),
                          (Solver(backend="torchdiffeq", method="dopri5", max_steps=huge, max_wall_s=0.5), 10.0)):
        t0 = time.perf_counter()
        tr = simulate(system, THETA, solver=solver)
        assert time.perf_counter() - t0 < limit, solver
        assert tr.failed.item() and "wall-time budget spent" in tr.reasons[0], (solver, tr.reasons)


class _SlowBackward(ElasticPendulum):
    """The pendulum, 50 ms per right-hand side evaluated with autograd on: only the adjoint's
    backward pass pays it (torchdiffeq's forward pass of odeint_adjoint runs without grad)."""

    def rhs(self, *args, **kwargs):
        if torch.is_grad_enabled():
            time.sleep(0.05)
        return super().rhs(*args, **kwargs)


def test_wall_time_budget_bounds_the_adjoint_backward_pass():
    """The adjoint's backward pass re-integrates the system: through value_and_grad (what the
    optimizers call) it runs under solver.max_wall_s of its own, and a spent one is a failed
    evaluation with its reason, not a run that goes on; with room the gradient is unchanged."""
    from tsopt.optim.gradients import value_and_grad
    from tsopt.params import DesignSpace

    slow = _SlowBackward(t_end=2.0)
    space = DesignSpace.for_concept(slow, "controller")
    budget = Solver(backend="torchdiffeq", method="dopri5", rtol=1e-6, atol=1e-8, max_wall_s=2.5)
    t0 = time.perf_counter()
    ev = value_and_grad(slow, THETA, space, np.array([0.5]), budget, "adjoint")
    wall = time.perf_counter() - t0
    assert ev.failed.all() and np.isnan(ev.grad).all() and np.isnan(ev.psi).all()
    assert "wall-time budget spent in the adjoint's backward pass (solver.max_wall_s=2.5)" in ev.reasons[0], ev.reasons
    # the forward pass (1208 fast evaluations, 0.5-1 s) + 2.5 s + one slowed evaluation; the whole
    # backward pass would take ~90 s
    assert wall < 10.0, wall
    fast = ElasticPendulum(t_end=2.0)
    ok = value_and_grad(fast, THETA, space, np.array([0.5]), dataclasses.replace(budget, max_wall_s=60.0), "adjoint")
    ref = value_and_grad(fast, THETA, space, np.array([0.5]), dataclasses.replace(budget, max_wall_s=None), "adjoint")
    assert not ok.failed.any() and ok.grad[0, 0] == ref.grad[0, 0] and np.isfinite(ok.grad).all()


def test_tuned_mass_damper_compiles_and_agrees():
    system = TunedMassDamper()
    crit = SquaredStateIntegral("x1")
    params = {"k_a": torch.tensor([0.03, 0.05], **F64), "c_a": torch.tensor([0.01, 0.02], **F64)}
    a = simulate(system, crit, params, solver=NUMBA, sensitivity="forward", wrt=["k_a", "c_a"])
    assert a.path.backend == "numba" and a.path.kernel == "dop853" and a.path.tangents == "jvp"
    for i in range(2):
        b = simulate(system, crit, {k: v[i] for k, v in params.items()}, solver=SCIPY, sensitivity="forward",
                     wrt=["k_a", "c_a"])
        torch.testing.assert_close(a.psi[i], b.psi[0], rtol=1e-11, atol=0)
        torch.testing.assert_close(a.dpsi["c_a"][i], b.dpsi["c_a"][0], rtol=1e-9, atol=0)


def test_a_new_constant_reuses_the_compiled_kernel(pendulum):
    """Constants are run-time inputs of the kernels: another value of any of them (a new model,
    or one value per batch member) loads no new kernel module; another structure (criterion) does.
    Counted, not timed."""
    simulate(pendulum, THETA)  # the kernels of this structure (both modes), loaded
    simulate(pendulum, THETA, sensitivity="forward", wrt=["c"])
    before = set(kernels.loaded())
    other = ElasticPendulum(t_end=20.0, g=9.0, m=1.2, theta0_deg=25.0, r_eq=1.4, W_ini=9.0, r_min=0.05)
    a = simulate(other, THETA)
    b = simulate(other, THETA, sensitivity="forward", wrt=["c"])
    assert set(kernels.loaded()) == before and a.path.backend == b.path.backend == "numba"
    assert a.psi.item() != simulate(pendulum, THETA).psi.item()  # the new values took effect
    simulate(pendulum, SquaredStateIntegral("r"))
    assert len(set(kernels.loaded()) - before) == 1  # a new criterion is a new structure


def test_traces_that_differ_only_in_their_constants_share_the_values_kernel(pendulum):
    """Which parameters carry tangents (the trace's constants: a quantity that is a design
    parameter in one study and frozen in another) shapes the forward-mode kernels only: the values
    and complex-step kernels are the same code, one module. Counted, not timed."""
    THETA.bind(pendulum)  # as simulate does; alone in a worker, no earlier solve has bound it
    values = pendulum.values()
    p = pendulum.prepare(values)
    free, frozen = trace(pendulum, THETA, p), trace(pendulum, THETA, p, constants=["c", "d"])
    assert free.source == frozen.source and free.digest != frozen.digest
    for mode in ("values", "complex"):
        assert kernels.module_source(free, mode) == kernels.module_source(frozen, mode), mode
    for mode in ("symbolic", "dual"):
        assert kernels.module_source(free, mode) != kernels.module_source(frozen, mode), mode
    before = set(kernels.loaded())
    module = kernels.load(free, "values")
    assert kernels.load(frozen, "values") is module and len(set(kernels.loaded()) - before) <= 1


def test_a_changed_attribute_of_the_same_objects_is_a_new_trace():
    """The trace memo is keyed by the attributes a trace may bake in, read every solve: an
    attribute changed in place (the criterion's weight, a buffer's values) gives a new trace,
    nn.Module's own bookkeeping (a hook, which the fingerprint skips) does not."""
    system, crit = ElasticPendulum(t_end=1.0), SquaredStateIntegral("theta")

    def tm():
        crit.bind(system)
        values = system.values()
        return traced(system, crit, values, system.prepare(values))

    first = tm()
    assert tm() is first
    handle = system.register_forward_hook(lambda *args: None)
    assert tm() is first
    handle.remove()
    crit.weight = 3.0
    weighted = tm()
    assert weighted is not first and weighted.source != first.source and "3.0" in weighted.source
    system.register_buffer("probe", torch.zeros(2, **F64))
    with_buffer = tm()
    system.probe[0] = 1.0  # in place
    assert tm() is not with_buffer


def test_a_batch_whose_members_differ_in_a_constant_equals_their_solo_models():
    """Constants given per member: each member bit for bit the solo solve of a model built with
    that constant (values and forward sensitivities)."""
    g = torch.tensor([9.81, 9.0, 9.5], **F64)
    theta0 = torch.tensor([30.0, 20.0, 25.0], **F64)
    base = ElasticPendulum(t_end=10.0)
    tr = simulate(base, THETA, {"g": g, "theta0_deg": theta0, "c": torch.tensor(25.0, **F64)}, sensitivity="forward",
                  wrt=["c", "k"])
    for i in range(3):
        solo_model = ElasticPendulum(t_end=10.0, g=float(g[i]), theta0_deg=float(theta0[i]), c=25.0)
        solo = simulate(solo_model, THETA, sensitivity="forward", wrt=["c", "k"])
        assert tr.psi[i].item() == solo.psi.item()
        assert tr.dpsi["c"][i].item() == solo.dpsi["c"].item() and tr.dpsi["k"][i].item() == solo.dpsi["k"].item()
        assert torch.equal(tr.x[-1, i], solo.x[-1, 0])


def test_an_unknown_override_names_the_parameters_and_constants(pendulum):
    with pytest.raises(KeyError, match=r"constants: \['W_ini', 'g', 'm', 'r_eq', 'r_min', 'theta0_deg'\]"):
        simulate(pendulum, THETA, {"gg": torch.tensor(1.0, **F64)})


def test_an_unwritable_kernel_cache_falls_back_to_a_temporary_one(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert kernels.usable_directory(tmp_path / "cache") == tmp_path / "cache"
    fallback = kernels.usable_directory(blocker / "cache")  # cannot be created below a file
    assert fallback != blocker / "cache" and fallback.is_dir()


# -- forward-mode derivative code (jvp) against the complex step ---------------------------------
#: single expressions of the state (x, y), the parameters (a, b) and t, at least one per op and
#: rule branch the tracer can emit
_OPS = {
    "add": lambda x, y, a, b, t: x + y + a + 1.0,
    "sub": lambda x, y, a, b, t: x - a * y - 3.0,
    "rsub": lambda x, y, a, b, t: 2.0 - x,
    "mul": lambda x, y, a, b, t: x * y * a * 1.5,
    "square": lambda x, y, a, b, t: x * x,
    "div": lambda x, y, a, b, t: x / y,
    "div-const": lambda x, y, a, b, t: x / 4.0,
    "div-of-const": lambda x, y, a, b, t: 2.0 / (y * a),
    "div-by-param": lambda x, y, a, b, t: 3.0 * t / a,
    "neg": lambda x, y, a, b, t: -(x * a),
    "pow-2": lambda x, y, a, b, t: y ** 2,
    "pow-3": lambda x, y, a, b, t: y ** 3.0,
    "pow-half": lambda x, y, a, b, t: y ** 0.5,
    "pow-negative": lambda x, y, a, b, t: y ** -1.5,
    "pow-1": lambda x, y, a, b, t: (x * y) ** 1,
    "pow-0": lambda x, y, a, b, t: (x * y) ** 0 + x,
    "pow-general": lambda x, y, a, b, t: y ** (x * a),
    "pow-const-base": lambda x, y, a, b, t: 2.5 ** (x * a),
    "sin": lambda x, y, a, b, t: x.sin(),
    "cos": lambda x, y, a, b, t: (x * a).cos(),
    "sin-and-cos": lambda x, y, a, b, t: x.sin() * x.cos() + (x * y).sin(),
    "tan": lambda x, y, a, b, t: x.tan(),
    "exp": lambda x, y, a, b, t: (x * b).exp(),
    "log": lambda x, y, a, b, t: y.log(),
    "sqrt": lambda x, y, a, b, t: (y * a).sqrt(),
    "arctan": lambda x, y, a, b, t: (x * y).arctan(),
    "tanh": lambda x, y, a, b, t: (x * a).tanh(),
    "compare": lambda x, y, a, b, t: (x > y) * x + (x < a) * y + (x >= b) * a + (y <= x) * b,
    "and-or": lambda x, y, a, b, t: ((x > 0.0) & (y < 5.0)) * y + ((x > 1.0) | (a > 0.0)) * x,
    "time": lambda x, y, a, b, t: t * x + t,
}


class _Expression(AbstractSystem):
    """``[x, y]' = [e, x y]`` with the criterion integrand ``e a + y``, ``e`` one expression of the
    state, the design parameters ``a``, ``b`` and ``t``: the traced code of one op at a time
    (traced only: the state is a ``(1, 2)`` and each parameter a ``(1,)`` array of trace nodes)."""

    state_names = ("x", "y")
    t_end = 1.0

    def __init__(self, expr):
        super().__init__()
        self.expr = expr
        self.a = make_parameter(0.4, dict(value=0.4, lower=-2.0, upper=2.0), name="a")
        self.b = make_parameter(-0.9, dict(value=-0.9, lower=-2.0, upper=2.0), name="b")

    def initial_state(self, p):
        return torch.tensor([[0.7, 1.3]], **F64)

    def e(self, t, x, p):
        return self.expr(x[0, 0], x[0, 1], p["a"][0], p["b"][0], t)

    def rhs(self, t, x, p):
        return np.array([[self.e(t, x, p), x[0, 0] * x[0, 1]]], dtype=object)


class _ExpressionCriterion(SquaredStateIntegral):
    def bind(self, system):
        self.system = system

    def integrand(self, t, x, xdot, p):
        return np.array([[self.system.e(t, x, p) * p["a"][0] + x[0, 1]]], dtype=object)


def _traced_expression(expr):
    """ext and jvp (plain Python) of the traced :class:`_Expression`."""
    system = _Expression(expr)
    crit = _ExpressionCriterion()
    crit.bind(system)
    tm = trace(system, crit, system.prepare(system.values()))
    ns = {"np": np}
    exec(tm.source + "\n\n" + tm.jvp_source, ns)
    return ns["ext"], ns["jvp"]


@pytest.mark.parametrize("op", list(_OPS))
def test_jvp_rule_of_each_op_equals_the_complex_step(op):
    """The generated tangents of every op equal Im ext(x + i eps S, p + i eps dp) / eps, in the
    kernel's layout [x', q', S' per direction, S_q' per direction], three directions."""
    EPS = COMPLEX_STEP
    ext, jvp = _traced_expression(_OPS[op])
    rng = np.random.default_rng(0)
    n, nf, h = 2, 1, 3
    S = rng.normal(size=(h, n))
    p, dp = np.array([0.4, -0.9]), rng.normal(size=(h, 2))
    s = np.concatenate([[0.7, 1.3], np.zeros(nf), S.ravel(), np.zeros(h * nf)])
    out = np.empty(s.size)
    jvp(0.25, s, np.vstack([p, dp]), out)
    ref = np.empty(s.size)
    g = np.empty(n + nf, dtype=complex)
    for j in range(h):
        ext(0.25, s[:n] + 1j * EPS * S[j], p + 1j * EPS * dp[j], g)
        ref[: n + nf] = g.real
        ref[n + nf + j * n : n + nf + (j + 1) * n] = g[:n].imag / EPS
        ref[n + nf + h * n + j * nf : n + nf + h * n + (j + 1) * nf] = g[n:].imag / EPS
    np.testing.assert_allclose(out, ref, rtol=1e-13, atol=1e-15)


class _NoRule(ElasticPendulum):
    """The pendulum times ``-(-1)^k`` = 1 at ``k = 1``: a constant base <= 0 has no real logarithm,
    so this power has no derivative rule and the generated forward-mode code does not exist (the
    complex step of the factor is 0 there, so the gradients are the pendulum's)."""

    def rhs(self, t, x, p):
        return super().rhs(t, x, p) * (-((-1.0) ** p["k"]))[..., None]


def test_an_op_without_a_derivative_rule_keeps_the_complex_step():
    system = _NoRule(t_end=5.0)
    tr = simulate(system, THETA, sensitivity="forward", wrt=["c", "k"])
    assert tr.path.backend == "numba" and tr.path.tangents == "complex" and "no derivative rule" in tr.path.note
    ref = simulate(ElasticPendulum(t_end=5.0), THETA, sensitivity="forward", wrt=["c", "k"])
    torch.testing.assert_close(tr.dpsi["c"], ref.dpsi["c"], rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="derivative rule"):
        simulate(system, THETA, sensitivity="forward", wrt=["c"], solver=STIFF[0])


def _tss():
    from tsopt.systems.tss import TetheredSatelliteSystem, TSSEnergyCriterion

    system = TetheredSatelliteSystem(
        n=3, t_end=20.0, control="longitudinal", normalized_gains=True, winch_reference="rest",
        k1={"value": -0.2, "lower": -0.5, "upper": 10}, k2={"value": 60.0, "lower": 0, "upper": 1000},
        in_plane_deg=40.0, longitudinal_m=5.0)
    return system, TSSEnergyCriterion(), None, ["k1", "k2", "EA", "D", "a_P"]


_SYSTEMS = {
    "pendulum": lambda: (ElasticPendulum(t_end=20.0), THETA, _designs(), ["c", "d", "k"]),
    "tmd": lambda: (TunedMassDamper(), SquaredStateIntegral("x1"),
                    {"k_a": torch.tensor([0.03, 0.05], **F64), "c_a": torch.tensor([0.01, 0.02], **F64)},
                    ["k_a", "c_a"]),
    "tss": _tss,
}


# the tether's pair of kernels costs ~35 s to compile (no other default test compiles its complex one):
# slow; the pendulum and the TMD check the same property in the default suite
@pytest.mark.parametrize("name", [pytest.param(k, marks=pytest.mark.slow) if k == "tss" else k for k in _SYSTEMS])
def test_symbolic_forward_sensitivities_equal_the_complex_step(name):
    """The generated jvp kernel (the default) and the complex-step kernel are exact derivatives
    of the same scheme: psi and dpsi agree to rounding, which the adaptive steps (the tangents
    are in the error norm) carry to ~1e-13 in psi, 3e-12 in dpsi; the complex path alone moves
    as much when the order of ``wrt`` changes (tether: 6e-13 / 2e-12). And the right-hand
    sides themselves: the same values (bit for bit where no complex arctan is involved: numba's
    complex arctan rounds its real part differently), tangents to rounding."""
    system, crit, params, wrt = _SYSTEMS[name]()
    res = {}
    for mode in ("complex", "symbolic"):
        res[mode] = simulate(system, crit, params, solver=Solver(backend="numba", tangents=mode), sensitivity="forward",
                             wrt=wrt)
    a, b = res["complex"], res["symbolic"]
    assert (a.path.tangents, b.path.tangents) == ("complex", "jvp")
    assert not a.failed.any() and not b.failed.any()
    torch.testing.assert_close(b.psi, a.psi, rtol=1e-12, atol=0)
    for k in wrt:
        torch.testing.assert_close(b.dpsi[k], a.dpsi[k], rtol=1e-10, atol=0, msg=f"d psi / d {k}")
        torch.testing.assert_close(b.dx[k][-1], a.dx[k][-1], rtol=1e-9, atol=1e-9 * float(a.dx[k][-1].abs().max()))

    # the right-hand sides at states around the end of the solve, random tangents
    crit.bind(system)
    values = system.values(params)
    p = system.prepare(values)
    tm = traced(system, crit, values, p)
    fwd, jvp = kernels.load(tm, "complex").fwd, kernels.load(tm, "symbolic").jvp
    n, nf, h = tm.n, tm.nf, len(wrt)
    m = (n + nf) * (1 + h)
    P0 = tm.pack(p, a.batch).detach().numpy()[0]
    rng = np.random.default_rng(1)
    for _ in range(20):
        P = (P0 * (1 + 1e-3 * rng.normal(size=P0.size)))[None, :] + 1j * 1e-20 * rng.normal(size=(h, P0.size))
        s = np.concatenate([a.x[-1, 0].numpy() * (1 + 1e-3 * rng.normal(size=n)), rng.normal(size=m - n)])
        ref, out = np.empty(m), np.empty(m)
        fwd(0.5, s, P, ref)
        live = np.array([k not in tm.constants for k in tm.keys])  # the constants carry no tangent
        jvp(0.5, s, tangent_rows(P[None])[0] * np.concatenate([[np.ones(len(live))], np.tile(live, (h, 1))]), out)
        Pc = P.real[:1] + 1j * (P.imag * live)
        fwd(0.5, s, Pc, ref)
        if name != "tss":  # the tether's phase is an arctan
            assert (out[: n + nf] == ref[: n + nf]).all()
        # (atol: the complex path's real parts carry -eps^2 Im a Im b, ~1e-40, where a value is 0)
        np.testing.assert_allclose(out[: n + nf], ref[: n + nf], rtol=1e-14, atol=1e-30)
        np.testing.assert_allclose(out[n + nf :], ref[n + nf :], rtol=1e-10, atol=1e-12 * np.abs(ref[n + nf :]).max())


def test_the_path_says_which_tangents_ran(pendulum):
    """jvp by default; dual for members of one direction each (directions split over idle threads);
    the complex step on request."""
    fwd = dict(sensitivity="forward", wrt=["c", "k"])
    assert simulate(pendulum, THETA, **fwd).path.tangents == "jvp"
    split = simulate(pendulum, THETA, solver=Solver(control_tangents=False, threads=2), **fwd).path
    assert split.tangents == "dual" and "2 directions in 2 groups" in split.note
    assert simulate(pendulum, THETA, solver=Solver(tangents="complex"), **fwd).path.tangents == "complex"
    assert simulate(pendulum, THETA).path.to_dict() == {
        "backend": "numba", "kernel": "dop853", "method": "DOP853", "gradient": "none", "tangents": "", "rtol": 1e-10,
        "atol": 1e-12, "note": "", "threads": kernels.numba_threads()}
    assert simulate(pendulum, THETA, solver=Solver(threads=3)).path.threads == 3
    with pytest.raises(ValueError, match="solver.tangents='dual' is unknown"):
        Solver(tangents="dual")


@pytest.mark.parametrize("groups", [2, 3])
def test_directions_in_groups_equal_one_solve_bit_for_bit(pendulum, groups):
    """The error norm controls the values only, so the tangent directions can be split over
    threads (a last group padded with a zero direction): the same values and tangents, bit for
    bit, failing members included."""
    design = {"c": torch.tensor([20.0], **F64)}
    wrt = ["c", "d", "k"]
    one = simulate(pendulum, THETA, design, solver=Solver(control_tangents=False, split_directions=False),
                   sensitivity="forward", wrt=wrt)
    split = simulate(pendulum, THETA, design, solver=Solver(control_tangents=False, threads=groups),
                     sensitivity="forward", wrt=wrt)
    assert f"3 directions in {groups} groups" in split.path.note
    assert torch.equal(split.x[:, 0], one.x[:, 0]) and split.psi[0].item() == one.psi[0].item()
    for k in wrt:
        assert split.dpsi[k][0].item() == one.dpsi[k][0].item()
        assert torch.equal(split.dx[k][:, 0], one.dx[k][:, 0])
    bad = simulate(pendulum, THETA, {"c": torch.tensor([float("nan")], **F64)},
                   solver=Solver(control_tangents=False, threads=groups), sensitivity="forward", wrt=wrt)
    assert bad.failed.tolist() == [True] and "non-finite" in bad.reasons[0]


def test_direction_groups_fill_idle_threads_only():
    assert direction_groups(1, 2, threads=2) == 2  # one L-BFGS-B design on 2 cores
    assert direction_groups(1, 5, threads=2) == 2
    assert direction_groups(1, 5, threads=8) == 5
    assert direction_groups(2, 3, threads=2) == 1  # the batch fills the threads
    assert direction_groups(1, 1, threads=4) == 1
    assert direction_groups(1, 5, threads=8, split=False) == 1


STIFF = [Solver(backend="numba", method=m, rtol=1e-8, atol=1e-10) for m in ("Radau", "BDF")]


@pytest.mark.parametrize("solver", STIFF, ids=lambda s: s.method)
def test_implicit_methods_on_the_compiled_rhs_agree_with_scipy(pendulum, solver):
    """scipy's Radau / BDF on the compiled right-hand side and the exact sparse Jacobian: the same
    method as on the numpy right-hand side (scipy's own finite-difference Jacobian), so the two
    agree to the tolerance, members solved alone, and the forward sensitivities agree with
    DOP853's to the tolerance."""
    t = torch.linspace(0.0, 20.0, 41, **F64)
    design = {k: v[:3] for k, v in _designs().items()}
    a = simulate(pendulum, THETA, design, t_eval=t, solver=solver, sensitivity="forward", wrt=["c", "d", "k"])
    ref = simulate(pendulum, THETA, design, t_eval=t, solver=Solver(rtol=1e-12, atol=1e-14), sensitivity="forward",
                   wrt=["c", "d", "k"])
    assert not a.failed.any()
    tol = 3e-6 if solver.method == "Radau" else 3e-5  # BDF (order <= 5, variable order) is the less accurate
    torch.testing.assert_close(a.psi, ref.psi, rtol=tol, atol=0)
    for k in ("c", "d", "k"):
        torch.testing.assert_close(a.dpsi[k], ref.dpsi[k], rtol=30 * tol, atol=1e-9)
    for i in range(3):
        on_numpy = simulate(pendulum, THETA, {k: v[i] for k, v in design.items()}, t_eval=t,
                            solver=Solver(backend="scipy", method=solver.method, rtol=1e-8, atol=1e-10))
        torch.testing.assert_close(a.x[:, i], on_numpy.x[:, 0], rtol=0, atol=10 * tol)
        solo = simulate(pendulum, THETA, {k: v[i] for k, v in design.items()}, t_eval=t, solver=solver,
                        sensitivity="forward", wrt=["c", "d", "k"])
        assert solo.psi.item() == a.psi[i].item()  # each member alone


def test_the_implicit_path_jacobian_is_exact_and_sparse():
    """The colored forward-mode Jacobian equals the dense one entry for entry in the state rows,
    with far fewer directions than states (24 for 48 here; 25 at n = 3 and at n = 20 for the Table 2
    model, tss_scaling.py: the chain's band, the two rigid bodies being dense blocks); the
    criterion's dense rows F_x are left zero (with them every position column would conflict:
    29 colors at n = 3, 77 at n = 20)."""
    from tsopt.integrate.backends.numba.implicit import model
    from tsopt.systems.tss import TetheredSatelliteSystem
    from tsopt.systems.tss.criteria import TSSEnergyCriterion

    system = TetheredSatelliteSystem(n=3, t_end=5.0)
    crit = TSSEnergyCriterion()
    crit.bind(system)
    with torch.no_grad():
        values = system.values()
        p = system.prepare(values)
        tm = traced(system, crit, values, p)
        prow = tm.pack(p, 1)[0].numpy()
        y0 = torch.cat([system.initial_state(p).reshape(-1), torch.zeros(tm.nf, **F64)]).numpy()
    m = model(tm)
    m.prepare(0.0, y0, prow)
    y = y0 * 1.01
    dense = m.dense_jacobian(1.0, y, prow)
    J = m.jacobian(1.0, y, prow).toarray()
    n = tm.n
    np.testing.assert_array_equal(J[:n], dense[:n])
    assert not J[n:].any() and dense[n:, :n].any()  # F_x exists, and is left out
    assert m.directions.shape[0] == 24 and len(m.rows) < 0.5 * tm.n**2  # colored, sparse
    # against central differences of the compiled rhs itself
    eps = 1e-6
    fd = np.empty_like(dense)
    for j in range(tm.n):
        e = np.zeros_like(y)
        e[j] = eps * max(1.0, abs(y[j]))
        a, b = np.empty_like(y), np.empty_like(y)
        m.module.ext(1.0, y + e, prow, a)
        m.module.ext(1.0, y - e, prow, b)
        fd[:, j] = (a - b) / (2 * e[j])
    fd[:, tm.n:] = 0.0
    np.testing.assert_allclose(dense, fd, rtol=1e-5, atol=1e-6 * np.abs(dense).max())


def test_implicit_path_reports_a_non_finite_member():
    system = ElasticPendulum(t_end=5.0)
    tr = simulate(system, THETA, {"c": torch.tensor([20.0, float("nan")], **F64)}, solver=STIFF[0])
    assert tr.failed.tolist() == [False, True]
    assert "non-finite" in tr.reasons[1]


# the tether's dual kernel costs ~15 s to compile and no other default test uses it: slow
@pytest.mark.parametrize("name", ["pendulum", "tmd", pytest.param("tether", marks=pytest.mark.slow)])
def test_one_pass_tangents_equal_jvp_bit_for_bit(name):
    """``dual`` (one direction, each tangent right after its value) is ``jvp``'s statements in
    another order: the same values and tangents to the last bit (the kernel modules' own
    functions, from the disk cache the solves use)."""
    from tsopt.systems.tss import TetheredSatelliteSystem
    from tsopt.systems.tss.criteria import TSSEnergyCriterion

    system, crit = {"pendulum": (ElasticPendulum(t_end=5.0), THETA),
                    "tmd": (TunedMassDamper(), SquaredStateIntegral("x1")),
                    "tether": (TetheredSatelliteSystem(n=3, t_end=5.0), TSSEnergyCriterion())}[name]
    crit.bind(system)
    with torch.no_grad():
        values = system.values()
        p = system.prepare(values)
        tm = traced(system, crit, values, p)
        x0 = torch.cat([system.initial_state(p).reshape(-1), torch.zeros(tm.nf, **F64)]).numpy()
        prow = tm.pack(p, 1)[0].numpy()
    jvp = kernels.load(tm, "symbolic").jvp
    dual = kernels.load(tm, "dual").dual
    rng = np.random.default_rng(0)
    for _ in range(3):
        y = np.concatenate([x0 * (1 + 1e-2 * rng.standard_normal(x0.shape)), rng.standard_normal(x0.shape)])
        P = np.stack([prow, rng.standard_normal(prow.shape)])
        a, b = np.empty_like(y), np.empty_like(y)
        jvp(0.7, y, P, a)
        dual(0.7, y, P, b)
        assert np.array_equal(a, b) and np.isfinite(a).all()
