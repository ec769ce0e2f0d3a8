"""tsopt.integrate.simulation: batching, backends, output shapes, validation and failed designs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.integrate import simpson

from tsopt.criteria import SquaredStateIntegral, WeightedSum
from tsopt.integrate import Solver, simulate
from tsopt.optim.gradients import full_params
from tsopt.params import DesignSpace
from tsopt.systems.pendulum import ElasticPendulum

TIGHT = Solver(rtol=1e-10, atol=1e-12)
#: the tests of what a criterion computes run on scipy: the same model code, no kernel compiled for
#: a criterion structure no other test uses (~5 s each with an empty kernel cache)
SCIPY_TIGHT = Solver(backend="scipy", rtol=1e-10, atol=1e-12)

#: A design that leaves the model's domain mid-run: with the controller pumping energy in
#: (k = -4) and almost no damping the pendulum overturns and r reaches r_min at t ~ 6.1 s.
COLLAPSING = {"c": 40.0, "d": 0.1, "k": -4.0}


def rel(a, b):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return np.abs(a - b) / np.abs(b)


def random_designs(system, n, seed=0):
    space = DesignSpace.for_concept(system, "global")
    U = np.random.default_rng(seed).uniform(size=(n, 3))
    return space, U


# -- batching -------------------------------------------------------------------------------


def test_batched_solve_equals_one_by_one(short_pendulum, criterion):
    space, U = random_designs(short_pendulum, 5)
    batch = simulate(short_pendulum, criterion, full_params(space, U), solver=TIGHT)
    assert batch.psi.shape == (5,) and batch.batch == 5
    assert not bool(batch.failed.any())
    solo = [simulate(short_pendulum, criterion, full_params(space, u), solver=TIGHT).psi.item() for u in U]
    # scipy's error norm is the RMS over the whole batch, so batch and solo take different
    # steps: they agree to the solver's accuracy, not to rounding. Measured max 1.5e-10 at
    # rtol 1e-10; 1e-8 leaves ~60x margin.
    assert rel(batch.psi.numpy(), solo).max() < 1e-8
    # the designs really differ (a batch of copies would pass trivially)
    assert np.ptp(solo) > 0.1


def test_scipy_and_torchdiffeq_backends_agree(short_pendulum, criterion):
    space, U = random_designs(short_pendulum, 3, seed=1)
    p = full_params(space, U)
    a = simulate(short_pendulum, criterion, p, solver=Solver(rtol=1e-9, atol=1e-11))
    b = simulate(
        short_pendulum, criterion, p,
        solver=Solver(backend="torchdiffeq", method="dopri8", rtol=1e-9, atol=1e-11),
    )
    # Two different integrators at rtol 1e-9. torchdiffeq returns psi(t_end) from dopri8's
    # 4th-order dense-output interpolant, so its error is ~1e-8, not 1e-9: measured 1.6e-8
    # relative between the backends; 1e-7 leaves 6x margin.
    assert rel(b.psi.numpy(), a.psi.numpy()).max() < 1e-7
    # final states (interpolated too): measured 9.7e-8 absolute on O(0.1..1.5) values
    torch.testing.assert_close(b.x[-1], a.x[-1], rtol=1e-6, atol=1e-6)


def test_psi_is_the_time_integral_of_theta_squared(short_pendulum, criterion):
    t = torch.linspace(0.0, 10.0, 2001)
    tr = simulate(short_pendulum, criterion, t_eval=t, solver=TIGHT)
    theta = tr.x[:, 0, 0].numpy()
    quad = simpson(theta**2, x=t.numpy())
    # Simpson on 2001 points (h = 5 ms) of the dense output: measured 3e-11 relative; 1e-7 is
    # safe, and a wrong integrand (theta instead of theta^2, a factor, a missed interval) is O(1).
    assert tr.psi.item() == pytest.approx(quad, rel=1e-7)
    assert tr.integrals[-1, 0, 0].item() == pytest.approx(tr.psi.item(), rel=1e-14)
    assert tr.integrals[0, 0, 0].item() == 0.0
    # the quadrature state is a running integral: non-decreasing
    assert bool((tr.integrals[1:, 0, 0] >= tr.integrals[:-1, 0, 0]).all())


def _check_weighted_sum(system, solver):
    theta, r = SquaredStateIntegral("theta"), SquaredStateIntegral("r")
    combo = WeightedSum([theta, r], [2.0, 0.5])
    tw = simulate(system, combo, solver=solver)
    tt = simulate(system, theta, solver=solver)
    tr_ = simulate(system, r, solver=solver)
    # the combined solve has its own step sequence (two quadrature states): agreement at the
    # solver accuracy (rtol 1e-10 solves, measured 4e-13 on torchdiffeq); 1e-8 relative
    expected = 2.0 * tt.psi.item() + 0.5 * tr_.psi.item()
    assert tw.psi.item() == pytest.approx(expected, rel=1e-8)
    parts = combo.components(system.t_end, tw.x[-1], tw.integrals[-1], tw.params)
    assert parts[0].item() == pytest.approx(tt.psi.item(), rel=1e-8)
    assert parts[1].item() == pytest.approx(tr_.psi.item(), rel=1e-8)


def test_weighted_sum_combines_member_criteria_torchdiffeq():
    system = ElasticPendulum(t_end=2.0)
    _check_weighted_sum(system, Solver(backend="torchdiffeq", method="dopri5", rtol=1e-10, atol=1e-12))


def test_weighted_sum_combines_member_criteria_scipy(short_pendulum):
    _check_weighted_sum(short_pendulum, SCIPY_TIGHT)


def test_weighted_sum_needs_one_weight_per_criterion():
    with pytest.raises(ValueError, match="weight"):
        WeightedSum([SquaredStateIntegral("theta"), SquaredStateIntegral("r")], [1.0])


def test_weighted_criterion_scales(short_pendulum):
    a = simulate(short_pendulum, SquaredStateIntegral("theta", weight=3.0), solver=SCIPY_TIGHT)
    b = simulate(short_pendulum, SquaredStateIntegral("theta"), solver=SCIPY_TIGHT)
    # the weighted integrand changes the step sequence slightly: solver-accuracy agreement,
    # measured 2e-12 at rtol 1e-10; 1e-8
    assert a.psi.item() == pytest.approx(3.0 * b.psi.item(), rel=1e-8)


def test_unknown_state_name_raises(short_pendulum):
    with pytest.raises(KeyError, match="phi"):
        simulate(short_pendulum, SquaredStateIntegral("phi"))


# -- output shapes ----------------------------------------------------------------------------


@pytest.mark.parametrize("backend", ["scipy", "torchdiffeq"])
def test_t_eval_output_shapes(criterion, backend):
    system = ElasticPendulum(t_end=2.0)
    t = torch.linspace(0.0, 2.0, 7)
    p = {"c": torch.tensor([15.0, 20.0, 30.0]), "k": torch.tensor([0.0, 1.0, -1.0])}
    solver = Solver(backend=backend, method="DOP853" if backend == "scipy" else "dopri5")
    tr = simulate(system, criterion, p, t_eval=t, solver=solver)
    assert tr.t.shape == (7,)
    torch.testing.assert_close(tr.t, t)
    assert tr.x.shape == (7, 3, 4)
    assert tr.integrals.shape == (7, 3, 1)
    assert tr.psi.shape == (3,) and tr.failed.shape == (3,)
    assert tr.reasons == ["", "", ""]
    assert tr.nfev > 0
    # the first output is the initial state
    x0 = system.initial_state(tr.params)
    torch.testing.assert_close(tr.x[0], x0, rtol=0, atol=1e-15)


def test_default_output_is_start_and_end(short_pendulum, criterion):
    tr = simulate(short_pendulum, criterion)
    assert tr.t.tolist() == [0.0, 10.0]
    assert tr.x.shape == (2, 1, 4)


def test_forward_mode_output_shapes(short_pendulum, criterion):
    t = torch.linspace(0.0, 10.0, 5)
    p = {"c": torch.tensor([15.0, 25.0])}
    tr = simulate(short_pendulum, criterion, p, t_eval=t, sensitivity="forward", wrt=["c", "k"])
    assert set(tr.dpsi) == {"c", "k"} and set(tr.dx) == {"c", "k"}
    assert tr.dpsi["c"].shape == (2,)
    assert tr.dx["k"].shape == (5, 2, 4)
    # dx at t = 0 is d x0 / dp: r0 depends on c (eq. 42) and nothing depends on k
    assert tr.dx["c"][0, :, 1].abs().min() > 1e-3
    assert bool((tr.dx["k"][0] == 0).all())


# -- validation -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, key",
    [
        (dict(backend="jax"), "backend"),
        (dict(method="dopri8"), "method"),  # a torchdiffeq method on the scipy backend
        (dict(backend="torchdiffeq", method="RK45"), "method"),
        (dict(rtol=0.0), "rtol"),
        (dict(rtol=-1e-8), "rtol"),
        (dict(rtol=float("nan")), "rtol"),
        (dict(atol=0.0), "atol"),
        (dict(atol=float("inf")), "atol"),
        (dict(adjoint_grid=1), "adjoint_grid"),
    ],
)
def test_invalid_solver_settings_raise(kwargs, key):
    with pytest.raises(ValueError, match=key):
        Solver(**kwargs)


@pytest.mark.parametrize("mode", ["backprop", "adjoint"])
def test_differentiating_through_scipy_raises(short_pendulum, criterion, mode):
    with pytest.raises(ValueError, match="torchdiffeq"):
        simulate(short_pendulum, criterion, solver=Solver(backend="scipy"), sensitivity=mode)


def test_invalid_simulate_arguments_raise(short_pendulum, criterion):
    with pytest.raises(ValueError, match="sensitivity"):
        simulate(short_pendulum, criterion, sensitivity="reverse")
    frozen = ElasticPendulum(t_end=2.0)
    frozen.requires_grad_(False)  # wrt=[] means "what requires grad": here nothing does
    with pytest.raises(ValueError, match="wrt"):
        simulate(frozen, criterion, sensitivity="forward", wrt=[])
    with pytest.raises(ValueError, match="wrt"):
        simulate(short_pendulum, criterion, sensitivity="forward", wrt=["mass"])
    with pytest.raises(ValueError, match="t_eval"):
        simulate(short_pendulum, criterion, t_eval=[0.0, 5.0, 5.0, 10.0])
    with pytest.raises(ValueError, match="t_eval"):
        simulate(short_pendulum, criterion, t_eval=[0.0])
    with pytest.raises(ValueError, match="batch shape"):
        simulate(short_pendulum, criterion, {"c": torch.full((2, 2), 20.0)})


def test_no_criterion_torchdiffeq_gives_zero_psi():
    tr = simulate(ElasticPendulum(t_end=1.0), None, solver=Solver(backend="torchdiffeq", method="dopri5"))
    assert tr.psi.tolist() == [0.0]
    assert tr.integrals.shape == (2, 1, 0)


def test_no_criterion_scipy_gives_zero_psi():
    tr = simulate(ElasticPendulum(t_end=1.0), solver=Solver(backend="scipy"))  # the documented default: psi = 0
    assert tr.path.backend == "scipy"
    assert tr.psi.tolist() == [0.0]
    assert not bool(tr.failed.any())


# -- failed designs ---------------------------------------------------------------------------


def test_design_collapsing_mid_run_fails_alone(short_pendulum, criterion):
    designs = {"c": [20.0, COLLAPSING["c"], 25.0], "d": [1.0, COLLAPSING["d"], 0.5], "k": [1.0, COLLAPSING["k"], 2.0]}
    p = {k: torch.tensor(v) for k, v in designs.items()}
    batch = simulate(short_pendulum, criterion, p, solver=TIGHT)
    assert batch.failed.tolist() == [False, True, False]
    assert np.isnan(batch.psi[1].item())
    assert batch.reasons[1] == short_pendulum.invalid_reason and batch.reasons[1]
    assert batch.reasons[0] == batch.reasons[2] == ""
    # the failed member was frozen where it left the domain
    assert batch.x[-1, 1, 1].item() <= short_pendulum.r_min
    for i in (0, 2):
        solo = simulate(short_pendulum, criterion, {k: v[i] for k, v in p.items()}, solver=TIGHT)
        # different step sequences (RMS norm over the batch): measured 2e-11; 1e-8 is margin
        assert batch.psi[i].item() == pytest.approx(solo.psi.item(), rel=1e-8)


@pytest.mark.parametrize(
    "solver, sensitivity",
    [
        (TIGHT, None),
        (Solver(backend="torchdiffeq", method="dopri5", rtol=1e-10, atol=1e-12), None),
        (TIGHT, "forward"),
    ],
    ids=["scipy", "torchdiffeq", "scipy-forward"],
)
def test_design_invalid_from_the_start_fails_alone(criterion, solver, sensitivity):
    # r_min = 0.85 m: the compressed start r0 = 0.793 m of c = 15 is outside the domain at
    # t = 0, while c = 30 and c = 40 start at r0 = 0.911 m and 0.975 m, their minimum lengths
    # over the 2 s (measured)
    system = ElasticPendulum(t_end=2.0, r_min=0.85)
    c = torch.tensor([30.0, 15.0, 40.0])
    kw = dict(sensitivity=sensitivity, wrt=["c", "d"]) if sensitivity else {}
    batch = simulate(system, criterion, {"c": c}, solver=solver, **kw)
    assert batch.failed.tolist() == [False, True, False]
    assert np.isnan(batch.psi[1].item())
    assert batch.reasons == ["", "pendulum length r collapsed below r_min", ""]
    if sensitivity:
        assert np.isnan(batch.dpsi["c"][1].item()) and np.isfinite(batch.dpsi["c"][[0, 2]].numpy()).all()
    for i in (0, 2):
        solo = simulate(system, criterion, {"c": c[i]}, solver=solver, **kw)
        assert not bool(solo.failed.any())
        # solver-accuracy agreement (see above); rtol 1e-10 solves, 1e-8 relative
        assert batch.psi[i].item() == pytest.approx(solo.psi.item(), rel=1e-8)
        if sensitivity:
            assert batch.dpsi["c"][i].item() == pytest.approx(solo.dpsi["c"].item(), rel=1e-7)
