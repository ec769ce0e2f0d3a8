"""Final conditions, eq. (3) (issue 12, item 4): the simulation ends at the k-th root of
H_end(t, x, p), psi is evaluated there, and its gradient includes d t_end / d p."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hydra_config import compose_config

import tsopt
from tsopt.dynamics.base import AbstractSystem, namespace, stack_last
from tsopt.params import make_parameter


class Oscillator(AbstractSystem):
    """``x'' + 2 zeta w x' + w^2 x = 0`` from ``x = 1, x' = 0``: ``x = exp(-s t) (cos w_d t +
    s / w_d sin w_d t)`` with ``s = zeta w``, ``w_d = w sqrt(1 - zeta^2)``."""

    state_names = ("x", "v")
    t_end = 20.0  # s: the horizon of the event search

    def __init__(self) -> None:
        super().__init__()
        self.w = make_parameter(2.0, {"value": 2.0, "lower": 0.1, "upper": 4.0}, name="w")
        self.zeta = make_parameter(0.1, {"value": 0.1, "lower": 0.0, "upper": 0.9}, name="zeta")

    def initial_state(self, p):
        shape = torch.broadcast_shapes(p["w"].shape, p["zeta"].shape)
        x0 = torch.zeros(shape[0] if shape else 1, 2, dtype=torch.float64)
        x0[:, 0] = 1.0
        return x0

    def rhs(self, t, x, p):
        w, z = p["w"], p["zeta"]
        return stack_last(namespace(x), [x[..., 1], -2.0 * z * w * x[..., 1] - w * w * x[..., 0]])


def kth_zero(w: float, zeta: float, k: int) -> float:
    """The k-th zero of x: ``tan(w_d t) = -w_d / s``, so ``w_d t_k = k pi - atan2(w_d, s)``."""
    wd = w * math.sqrt(1.0 - zeta * zeta)
    return (k * math.pi - math.atan2(wd, zeta * w)) / wd


# rtol 1e-11: event times and psi to ~1e-12, so central differences with h = 1e-5 resolve the
# derivatives to ~1e-9 relative (truncation h^2 ~ 1e-10, noise 1e-12 / 1e-5 ~ 1e-7 at worst)
SOLVER = tsopt.Solver(backend="scipy", rtol=1e-11, atol=1e-13)
CRIT = tsopt.SquaredStateIntegral("x")


def designs(w, zeta, requires_grad=False):
    return {"w": torch.tensor(w, dtype=torch.float64, requires_grad=requires_grad),
            "zeta": torch.tensor(zeta, dtype=torch.float64, requires_grad=requires_grad)}


W, ZETA = [1.0, 2.0, 3.0, 0.7], [0.05, 0.2, 0.4, 0.0]


@pytest.mark.parametrize("k", [1, 3])
def test_kth_zero_crossing_time_and_psi_are_analytic(k):
    tr = tsopt.simulate(Oscillator(), CRIT, designs(W, ZETA), solver=SOLVER, final_condition=tsopt.ZeroCrossing("x", count=k))
    expected = [kth_zero(w, z, k) for w, z in zip(W, ZETA)]
    assert not tr.failed.any() and bool(tr.event.all())
    np.testing.assert_allclose(tr.t_end.numpy(), expected, rtol=1e-10)
    # undamped member: int_0^t_k cos^2(w t) dt = t_k / 2 (sin(2 w t_k) = 0)
    assert tr.psi[-1].item() == pytest.approx(expected[-1] / 2.0, rel=1e-10)
    assert tr.x_end[:, 0].abs().max().item() < 1e-10  # the state at t_end is on H = 0


def test_state_threshold_direction_and_count():
    """Undamped, x = cos(w t): x = -0.5 falling at w t = 2 pi / 3, rising at 4 pi / 3."""
    w = [1.0, 2.5]
    for direction, count, phase in [("falling", 1, 2 * math.pi / 3), ("rising", 1, 4 * math.pi / 3),
                                    ("both", 3, 2 * math.pi + 2 * math.pi / 3)]:
        cond = tsopt.StateThreshold("x", -0.5, direction=direction, count=count)
        tr = tsopt.simulate(Oscillator(), CRIT, designs(w, [0.0, 0.0]), solver=SOLVER, final_condition=cond)
        np.testing.assert_allclose(tr.t_end.numpy(), [phase / v for v in w], rtol=1e-10, err_msg=direction)


CONDITIONS = {
    "zero crossing": tsopt.ZeroCrossing("x", count=3),
    # H depends on a design parameter: the H_p term of d t_e / d p
    "expression": tsopt.FinalCondition(expr="x - 0.2 * zeta", count=2, direction="falling"),
}


@pytest.mark.parametrize("name", list(CONDITIONS))
def test_event_time_and_psi_gradients_match_central_differences(name):
    cond = CONDITIONS[name]
    w, z = np.array([1.0, 2.0, 3.0]), np.array([0.05, 0.2, 0.1])
    tr = tsopt.simulate(Oscillator(), CRIT, designs(w, z), solver=SOLVER, final_condition=cond, sensitivity="forward",
                        wrt=["w", "zeta"])
    h = 1e-5
    # all perturbed designs in one batch (value_and_grad's "fd" does the same)
    W2 = np.concatenate([w + h, w - h, w, w])
    Z2 = np.concatenate([z, z, z + h, z - h])
    fd = tsopt.simulate(Oscillator(), CRIT, designs(W2, Z2), solver=SOLVER, final_condition=cond)
    assert not fd.failed.any()
    te, psi = fd.t_end.numpy().reshape(4, 3), fd.psi.numpy().reshape(4, 3)
    for j, k in enumerate(["w", "zeta"]):
        dt_fd = (te[2 * j] - te[2 * j + 1]) / (2 * h)
        dpsi_fd = (psi[2 * j] - psi[2 * j + 1]) / (2 * h)
        # measured: <= 5e-8 relative (scipy DOP853, rtol 1e-11; the largest, the expression's d t_e / d zeta, is
        # the h^2 truncation: 4e-6 at h = 1e-4)
        np.testing.assert_allclose(tr.dt_end[k].numpy(), dt_fd, rtol=1e-7, err_msg=f"d t_end / d {k}")
        np.testing.assert_allclose(tr.dpsi[k].numpy(), dpsi_fd, rtol=1e-7, err_msg=f"d psi / d {k}")
        assert np.abs(tr.dt_end[k].numpy()).min() > 1e-3  # the event time does move with the design


def test_gradient_is_not_the_fixed_horizon_one():
    """Leaving out d t_e / d p would be wrong by psi_dot * d t_e / d p: check that term is there."""
    cond = tsopt.ZeroCrossing("x", count=2)
    tr = tsopt.simulate(Oscillator(), CRIT, designs([2.0], [0.1]), solver=SOLVER, final_condition=cond,
                        sensitivity="forward", wrt=["w"])
    # at a zero of x the integrand x^2 vanishes, so psi_dot = 0 and the event term is zero here;
    # with psi = int v^2 it is v(t_e)^2 d t_e / d w, which is not
    crit_v = tsopt.SquaredStateIntegral("v")
    tv = tsopt.simulate(Oscillator(), crit_v, designs([2.0], [0.1]), solver=SOLVER, final_condition=cond,
                        sensitivity="forward", wrt=["w"])
    h = 1e-5
    fd = tsopt.simulate(Oscillator(), crit_v, designs([2.0 + h, 2.0 - h], [0.1, 0.1]), solver=SOLVER, final_condition=cond)
    dpsi_fd = (fd.psi[0] - fd.psi[1]).item() / (2 * h)
    v_end = tv.x_end[0, 1].item()
    assert tv.dpsi["w"].item() == pytest.approx(dpsi_fd, rel=1e-7)
    assert abs(v_end**2 * tv.dt_end["w"].item()) > 0.1 * abs(dpsi_fd)
    assert tr.dt_end["w"].item() == pytest.approx(-tr.t_end.item() / 2.0, rel=1e-8)  # t_k ~ 1 / w_d


def test_batch_members_with_different_event_times_agree_with_solo_solves():
    cond = tsopt.ZeroCrossing("x", count=2)
    w, z = [0.5, 1.5, 3.5], [0.3, 0.1, 0.02]
    tr = tsopt.simulate(Oscillator(), CRIT, designs(w, z), solver=SOLVER, final_condition=cond, sensitivity="forward",
                        wrt=["w", "zeta"])
    assert len(set(np.round(tr.t_end.numpy(), 3))) == 3
    for b in range(3):
        solo = tsopt.simulate(Oscillator(), CRIT, designs([w[b]], [z[b]]), solver=SOLVER, final_condition=cond,
                              sensitivity="forward", wrt=["w", "zeta"])
        # batched and solo runs take different steps: agreement to the tolerance's level
        assert tr.t_end[b].item() == pytest.approx(solo.t_end.item(), rel=1e-9)
        assert tr.psi[b].item() == pytest.approx(solo.psi.item(), rel=1e-8)
        for k in ("w", "zeta"):
            assert tr.dpsi[k][b].item() == pytest.approx(solo.dpsi[k].item(), rel=1e-7, abs=1e-12)


def test_no_event_before_the_horizon_fails_with_a_reason_or_takes_the_horizon():
    # w = 0.2: the 3rd zero at 2.5 pi / 0.2 = 39 s, beyond the 20 s horizon; w = 2: at 3.9 s
    d = designs([2.0, 0.2], [0.0, 0.0])
    tr = tsopt.simulate(Oscillator(), CRIT, d, solver=SOLVER, final_condition=tsopt.ZeroCrossing("x", count=3),
                        sensitivity="forward", wrt=["w"])
    assert tr.failed.tolist() == [False, True] and tr.event.tolist() == [True, False]
    assert math.isnan(tr.psi[1].item()) and math.isfinite(tr.psi[0].item()) and math.isnan(tr.dpsi["w"][1].item())
    assert "final condition not reached" in tr.reasons[1] and "system.t_end=20" in tr.reasons[1] and tr.reasons[0] == ""
    cond = tsopt.ZeroCrossing("x", count=3, if_missing="horizon")
    th = tsopt.simulate(Oscillator(), CRIT, d, solver=SOLVER, final_condition=cond, sensitivity="forward", wrt=["w"])
    plain = tsopt.simulate(Oscillator(), CRIT, designs([0.2], [0.0]), solver=SOLVER, sensitivity="forward", wrt=["w"])
    assert not th.failed.any() and th.event.tolist() == [True, False] and th.t_end[1].item() == 20.0
    assert th.psi[1].item() == pytest.approx(plain.psi.item(), rel=1e-10)
    assert th.dpsi["w"][1].item() == pytest.approx(plain.dpsi["w"].item(), rel=1e-8)
    assert th.psi[0].item() == pytest.approx(tr.psi[0].item(), rel=1e-12)


def test_t_eval_outputs_stop_at_each_members_event():
    t_eval = torch.linspace(0.0, 20.0, 401)
    d = designs([1.0, 3.0], [0.1, 0.1])
    cond = tsopt.ZeroCrossing("x", count=2)
    tr = tsopt.simulate(Oscillator(), CRIT, d, solver=SOLVER, final_condition=cond, t_eval=t_eval)
    plain = tsopt.simulate(Oscillator(), CRIT, d, solver=SOLVER, t_eval=t_eval)
    before = t_eval[:, None] <= tr.t_end[None, :]
    assert bool(torch.isfinite(tr.x[..., 0])[before].all()) and bool(torch.isnan(tr.x[..., 0])[~before].all())
    np.testing.assert_allclose(tr.x[before].numpy(), plain.x[before].numpy(), atol=1e-9)
    np.testing.assert_allclose(tr.integrals[before].numpy(), plain.integrals[before].numpy(), atol=1e-9)
    with pytest.raises(ValueError, match="t_eval runs from 0"):
        tsopt.simulate(Oscillator(), CRIT, d, solver=SOLVER, final_condition=cond, t_eval=[1.0, 2.0])


@pytest.mark.parametrize("method", ["backprop", "adjoint"])
def test_autograd_methods_match_forward_sensitivities(method):
    cond = tsopt.ZeroCrossing("x", count=2)
    d = designs([1.5, 2.5], [0.1, 0.3], requires_grad=True)
    solver = tsopt.Solver(backend="torchdiffeq", method="dopri5", rtol=1e-10, atol=1e-12, adjoint_grid=41)
    tr = tsopt.simulate(Oscillator(), CRIT, d, solver=solver, final_condition=cond, sensitivity=method)
    g = torch.autograd.grad(tr.psi.sum(), [d["w"], d["zeta"]], retain_graph=True)
    gt = torch.autograd.grad(tr.t_end.sum(), [d["w"], d["zeta"]])
    ref = tsopt.simulate(Oscillator(), CRIT, designs([1.5, 2.5], [0.1, 0.3]), solver=SOLVER, final_condition=cond,
                         sensitivity="forward", wrt=["w", "zeta"])
    for j, k in enumerate(["w", "zeta"]):
        np.testing.assert_allclose(g[j].numpy(), ref.dpsi[k].numpy(), rtol=1e-6, err_msg=k)
        np.testing.assert_allclose(gt[j].numpy(), ref.dt_end[k].numpy(), rtol=1e-6, err_msg=k)


def pendulum_problem(sensitivity="forward", fd_step=1e-6):
    pend = tsopt.ElasticPendulum(t_end=10.0)
    crit = tsopt.UntilEvent(tsopt.SquaredStateIntegral("theta"), tsopt.ZeroCrossing("theta", count=2))
    space = tsopt.DesignSpace.for_concept(pend, "global")
    return tsopt.DesignProblem(pend, crit, space, tsopt.Solver(backend="scipy"), sensitivity=sensitivity, fd_step=fd_step)


def test_pendulum_value_and_grad_forward_matches_finite_differences():
    """Through value_and_grad, as every optimizer sees it: the start r(0) depends on c too."""
    pr = pendulum_problem()
    u = pr.space.start()
    fwd = tsopt.value_and_grad(pr.system, pr.criterion, pr.space, u, pr.solver, "forward")
    fd = tsopt.value_and_grad(pr.system, pr.criterion, pr.space, u, pr.solver, "fd", fd_step=1e-5)
    assert not fwd.failed[0] and not fd.failed[0]
    assert fwd.psi[0] == pytest.approx(fd.psi[0], rel=1e-9)
    # measured: <= 3e-9 relative (scipy DOP853, rtol 1e-10; the batched stencil shares its steps)
    np.testing.assert_allclose(fwd.grad[0], fd.grad[0], rtol=1e-6, atol=1e-9)


def test_lbfgsb_on_an_event_terminated_criterion_through_design_problem():
    pr = pendulum_problem()
    res = tsopt.LBFGSB(maxiter=4).minimize(pr)
    assert res.psi < res.psi_initial and res.n_failed == 0
    assert all(0.0 <= x <= 1.0 for x in res.x)
    # the optimizer's psi is the event-terminated one
    assert pr.psi_at(np.asarray(res.x), pr.solver) == pytest.approx(res.psi, rel=1e-9)


def test_config_composes_and_builds_the_final_condition():
    from tsopt.studies.run import build

    system, criterion, _, _ = build(compose_config(["system=pendulum_crossing"]))
    assert isinstance(criterion, tsopt.UntilEvent) and isinstance(criterion.condition, tsopt.ZeroCrossing)
    assert criterion.condition.count == 4 and "4th zero crossing of theta" in criterion.describe()
    _, crit, _, _ = build(compose_config(
        ["system=pendulum", "system.final_condition={_target_: tsopt.StateThreshold, state: r, value: 1.6}"]))
    assert isinstance(crit.condition, tsopt.StateThreshold) and crit.condition.value == 1.6
    _, plain, _, _ = build(compose_config(["system=pendulum"]))
    assert not isinstance(plain, tsopt.UntilEvent)
    with pytest.raises(KeyError, match="no state 'thetaa'"):
        build(compose_config(["system=pendulum_crossing", "system.final_condition.state=thetaa"]))


def test_invalid_final_conditions_raise():
    with pytest.raises(ValueError, match="count=0"):
        tsopt.ZeroCrossing("x", count=0)
    with pytest.raises(ValueError, match="direction='up'"):
        tsopt.ZeroCrossing("x", direction="up")
    with pytest.raises(ValueError, match="if_missing='never'"):
        tsopt.ZeroCrossing("x", if_missing="never")
    with pytest.raises(ValueError, match="exactly one of"):
        tsopt.FinalCondition()
    with pytest.raises(ValueError, match="standard form"):
        tsopt.UntilEvent(tsopt.PeakValue("x"), tsopt.ZeroCrossing("x"))
    crit = tsopt.UntilEvent(CRIT, tsopt.ZeroCrossing("x"))
    with pytest.raises(ValueError, match="do not give"):
        tsopt.simulate(Oscillator(), crit, solver=SOLVER, final_condition=tsopt.ZeroCrossing("x"))
    with pytest.raises(ValueError, match="uses \\['y'\\]"):
        tsopt.simulate(Oscillator(), CRIT, solver=SOLVER, final_condition=tsopt.FinalCondition(expr="y - 1"))


def test_a_max_type_scalarization_keeps_its_smooth_surrogate_under_a_final_condition():
    """Gradient optimizers get the KS surrogate of a min-max criterion at the same event."""
    from tsopt.criteria import UntilEvent

    crit = tsopt.MinMax([tsopt.SquaredStateIntegral("theta"), tsopt.SquaredStateIntegral("theta_dot")])
    wrapped = UntilEvent(crit, tsopt.ZeroCrossing(state="theta", count=2))
    smooth = wrapped.surrogate()
    assert isinstance(smooth, UntilEvent) and smooth.condition is wrapped.condition
    assert type(smooth.criterion) is type(crit.surrogate())
    plain = UntilEvent(tsopt.SquaredStateIntegral("theta"), tsopt.ZeroCrossing(state="theta", count=2))
    assert plain.surrogate() is plain


def test_the_tether_ends_at_a_depth_per_member():
    """The tether until the payload reaches a depth (issue 12's second example): each member of a
    batch (two tether stiffnesses) stops at its own crossing, as it does solved alone, and the
    event time's derivative agrees with central differences."""
    from tsopt.systems.tss import TetheredSatelliteSystem

    model = TetheredSatelliteSystem(n=2, t_end=200.0, control="longitudinal")
    solver = tsopt.Solver(backend="scipy", rtol=1e-9, atol=1e-9)
    # the payload's radial coordinate P_x starts at -20019 m and rises: the event is its crossing of -19950 m
    depth = tsopt.StateThreshold(state="P_x", value=-19950.0)
    EA = model.EA.item()
    batch = tsopt.simulate(model, None, {"EA": torch.tensor([EA, 0.5 * EA], dtype=torch.float64)},
                           final_condition=depth, solver=solver)
    assert not batch.failed.any() and batch.event.all()
    assert 60.0 < float(batch.t_end[0]) < float(batch.t_end[1]) < 120.0
    for j, value in enumerate((EA, 0.5 * EA)):
        solo = tsopt.simulate(model, None, {"EA": torch.tensor(value, dtype=torch.float64)}, final_condition=depth,
                              solver=solver)
        assert float(solo.t_end[0]) == pytest.approx(float(batch.t_end[j]), rel=1e-9)
    fwd = tsopt.simulate(model, None, {"EA": torch.tensor(EA, dtype=torch.float64)}, final_condition=depth,
                         solver=solver, sensitivity="forward", wrt=["EA"])
    h = 1e-3 * EA
    t_plus, t_minus = (float(tsopt.simulate(model, None, {"EA": torch.tensor(EA + s, dtype=torch.float64)},
                                            final_condition=depth, solver=solver).t_end[0]) for s in (h, -h))
    assert float(fwd.dt_end["EA"][0]) == pytest.approx((t_plus - t_minus) / (2 * h), rel=1e-4)


def test_the_tether_takes_a_final_condition_from_the_config():
    from tsopt.studies.run import build

    cfg = compose_config(["system=tss_deorbit", "system.n=2",
                          "system.final_condition={_target_: tsopt.StateThreshold, state: P_x, value: -19950}"])
    _, criterion, _, _ = build(cfg)
    assert isinstance(criterion, tsopt.UntilEvent) and criterion.condition.state == "P_x"


# -- found in review: each of these was silently wrong or crashed -----------------------------------
def test_a_fixed_step_stays_a_physical_step_under_a_final_condition():
    """rk4 with step_size h ends at the 7th zero of x as accurately as the same rk4 over that fixed
    horizon (before, h was a step in rescaled time, T h seconds: 65 % error in psi)."""
    w, k = 2.0, 7
    t_k = (k - 0.5) * math.pi / w  # the undamped oscillator's k-th zero
    exact = t_k / 2 + math.sin(2 * w * t_k) / (4 * w)
    rk4 = tsopt.Solver(backend="torchdiffeq", method="rk4", options={"step_size": 0.05})
    tr = tsopt.simulate(Oscillator(), tsopt.SquaredStateIntegral("x"), designs([w], [0.0]), solver=rk4,
                        final_condition=tsopt.ZeroCrossing("x", count=k))
    fixed = Oscillator()
    fixed.t_end = t_k
    ref = tsopt.simulate(fixed, tsopt.SquaredStateIntegral("x"), designs([w], [0.0]), solver=rk4)
    assert abs(float(tr.psi[0]) - exact) < 10 * abs(float(ref.psi[0]) - exact) + 1e-9


def test_an_event_ending_member_of_a_multi_criterion_is_refused():
    ue = tsopt.UntilEvent(tsopt.SquaredStateIntegral("x"), tsopt.ZeroCrossing("x", count=2))
    with pytest.raises(ValueError, match="ends at a final condition"):
        tsopt.WeightedSum([ue, tsopt.SquaredStateIntegral("v")])


class _TimeWeighted(tsopt.AbstractCriterion):
    """int t x^2 dt, written for a scalar t only."""

    n_integrands = 1

    def integrand(self, t, x, xdot, p):
        return t * x[..., 0:1] ** 2


def test_an_integrand_that_cannot_take_one_time_per_member_says_why():
    with pytest.raises(ValueError, match=r"t is one time per member, shape \(B,\)"):
        tsopt.simulate(Oscillator(), _TimeWeighted(), designs([2.0, 1.0], [0.0, 0.0]), solver=SOLVER,
                       final_condition=tsopt.ZeroCrossing("x", count=2))


def test_a_multi_criterion_under_a_final_condition_reports_its_components_at_the_event():
    from tsopt.optim.multicriteria import criteria_vector

    crit = tsopt.WeightedSum([tsopt.SquaredStateIntegral("x"), tsopt.SquaredStateIntegral("v")])
    ue = tsopt.UntilEvent(crit, tsopt.ZeroCrossing("x", count=2))
    ue.bind(Oscillator())
    v = criteria_vector(Oscillator(), ue, designs([2.0, 1.0], [0.0, 0.0]), SOLVER)
    for j, w in enumerate((2.0, 1.0)):  # undamped: psi_x = t/2 + sin(2wt)/(4w), psi_v = w^2 (t/2 - sin(2wt)/(4w))
        t2 = 1.5 * math.pi / w
        assert v[j, 0] == pytest.approx(t2 / 2 + math.sin(2 * w * t2) / (4 * w), rel=1e-8)
        assert v[j, 1] == pytest.approx(w * w * (t2 / 2 - math.sin(2 * w * t2) / (4 * w)), rel=1e-8)
    assert float(tsopt.simulate(Oscillator(), ue, designs([2.0], [0.0]), solver=SOLVER).psi[0]) == pytest.approx(
        v[0].sum(), rel=1e-8)


def test_reverse_hessian_products_are_refused_under_a_final_condition():
    from tsopt.optim.hessian import hessian_vector_product

    pend = tsopt.ElasticPendulum(t_end=10.0)
    space = tsopt.DesignSpace.for_concept(pend, "controller")
    ue = tsopt.UntilEvent(tsopt.SquaredStateIntegral("theta"), tsopt.ZeroCrossing("theta_dot", count=4))
    ue.bind(pend)
    solver = tsopt.Solver(backend="torchdiffeq", method="dopri5")
    with pytest.raises(ValueError, match="method='fd'"):
        hessian_vector_product(pend, ue, space, space.start(), np.ones(1), solver, method="reverse")


def test_the_lexicographic_optimizer_refuses_a_final_condition_with_the_reason():
    crit = tsopt.WeightedSum([tsopt.SquaredStateIntegral("x"), tsopt.SquaredStateIntegral("v")])
    osc = Oscillator()
    problem = tsopt.DesignProblem(osc, tsopt.UntilEvent(crit, tsopt.ZeroCrossing("x", count=2)),
                                  tsopt.DesignSpace(osc, ["structural"]), SOLVER)
    from tsopt.optim.multicriteria import Lexicographic

    with pytest.raises(ValueError, match="does not take a final condition"):
        Lexicographic().minimize(problem)
