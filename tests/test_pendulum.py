"""The elastic pendulum of section 4: initial conditions, equations of motion, energy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tsopt.criteria import SquaredStateIntegral
from tsopt.dynamics.base import AbstractStandardFormSystem
from tsopt.integrate import Solver, simulate
from tsopt.integrate import to_numpy as _to_numpy
from tsopt.systems.pendulum import ElasticPendulum

# Exact algebra on O(10) numbers (the quadratic for dr, then the energy of the result): the
# residual is a few ulps of the O(10) terms that cancel, i.e. ~1e-14; 1e-12 keeps margin.
ALGEBRA_ATOL = 1e-12


def conservative(**kwargs) -> ElasticPendulum:
    """d = 0 (Table 3's lower bound 0.1 moved to 0) and k = 0: W is conserved."""
    return ElasticPendulum(d={"value": 0.0, "lower": 0.0, "upper": 10.0}, k=0.0, **kwargs)


def prepared(system, **values):
    return system.prepare(system.values({k: torch.as_tensor(v) for k, v in values.items()}))


# -- initial conditions, eqs. (36)-(42) ------------------------------------------------------


def literal_w_ini(m, g, r_eq, theta0, c, r0):
    """Section 4.2 word for word: "the initial energy due to gravity and the initial stretch of
    the spring": gravity from the equilibrium position, spring stretch from l0 (eq. 41)."""
    l0 = r_eq - m * g / c
    return m * g * (r_eq - r0 * math.cos(theta0)) + 0.5 * c * (r0 - l0) ** 2


def above_equilibrium_w_ini(m, g, r_eq, theta0, c, r0):
    """The other reading: potential energy of the start above that of the equilibrium."""
    l0 = r_eq - m * g / c
    V = lambda r, th: -m * g * r * math.cos(th) + 0.5 * c * (r - l0) ** 2  # noqa: E731
    return V(r0, theta0) - V(r_eq, 0.0)


@pytest.mark.parametrize("reading, definition", [("literal", literal_w_ini), ("above_equilibrium", above_equilibrium_w_ini)])
@pytest.mark.parametrize("branch", ["compressed", "stretched"])
@pytest.mark.parametrize("c", [10.0, 17.3, 25.0, 40.0])
def test_initial_state_has_energy_w_ini(c, branch, reading, definition):
    system = ElasticPendulum(r0_branch=branch, W_ini_reading=reading)
    p = prepared(system, c=c)
    x0 = system.initial_state(p)
    assert x0.shape == (1, 4)
    theta0, r0, theta_dot0, r_dot0 = x0[0].tolist()
    assert theta0 == pytest.approx(math.radians(30.0), abs=1e-15)  # eq. (36)
    assert theta_dot0 == 0.0 and r_dot0 == 0.0  # eqs. (37), (38)
    # eq. (41): rest length from the equilibrium r_eq = 1.5 m
    assert p["l0"].item() == pytest.approx(1.5 - 1.0 * 9.81 / c, abs=ALGEBRA_ATOL)
    # eq. (42) with W_ini = 8 N m, whatever c: the definition written out here, independently
    # of the model's own energy(), and the model's energy() in the same datum
    assert definition(1.0, 9.81, 1.5, math.radians(30.0), c, r0) == pytest.approx(8.0, abs=ALGEBRA_ATOL)
    assert system.energy(x0, p).item() == pytest.approx(8.0, abs=ALGEBRA_ATOL)
    if branch == "compressed":
        assert 0.0 < r0 < 1.5  # dr > 0: the mass starts above the equilibrium
    else:
        assert r0 > 1.5


def test_the_two_readings_differ_by_the_spring_energy_at_equilibrium():
    # the literal start has (m g)^2 / (2 c) less energy to spend above the equilibrium, so it
    # starts closer to it; the difference shrinks as c grows (r0 at c = 20: 0.8288 vs 0.6551 m,
    # the latter the value the earlier default gave)
    r0 = {}
    for reading in ("literal", "above_equilibrium"):
        system = ElasticPendulum(W_ini_reading=reading)
        r0[reading] = system.initial_state(prepared(system, c=torch.tensor([10.0, 20.0, 40.0])))[:, 1]
    assert r0["literal"][1].item() == pytest.approx(0.828823213704, abs=1e-9)
    assert r0["above_equilibrium"][1].item() == pytest.approx(0.655071252291, abs=1e-9)
    gap = (r0["literal"] - r0["above_equilibrium"]).tolist()
    assert all(g > 0 for g in gap) and gap[0] > gap[1] > gap[2]


def test_no_literal_start_below_c_min():
    # the spring alone stores (m g)^2 / (2 c) at the equilibrium; below c_min that exceeds what
    # W_ini leaves after the angular offset, so no real root of eq. (42) exists
    a = 9.81 * (1 - math.cos(math.radians(30.0)))
    c_min = (9.81**2 - a * a) / (2 * (8.0 - 1.5 * a))
    system = ElasticPendulum()
    assert system.c_min() == pytest.approx(c_min, rel=1e-14)
    assert 7.8 < c_min < 7.9
    at = prepared(system, c=c_min * (1 + 1e-12))
    assert torch.isfinite(system.initial_state(at)).all()
    with pytest.raises(ValueError, match="c.lower=7.0"):
        ElasticPendulum(c={"value": 20.0, "lower": 7.0, "upper": 40.0})
    # the other reading has a start for every c > 0
    assert ElasticPendulum(W_ini_reading="above_equilibrium", c={"value": 20.0, "lower": 1.0, "upper": 40.0}).c_min() == 0.0


@pytest.mark.parametrize("reading, definition", [("literal", literal_w_ini), ("above_equilibrium", above_equilibrium_w_ini)])
def test_initial_state_energy_batched_and_other_scenario(reading, definition):
    # a different mass, gravity, angle, r_eq and W_ini; a batch of stiffnesses in one call
    system = ElasticPendulum(m=2.5, g=9.0, theta0_deg=20.0, r_eq=2.0, W_ini=50.0, W_ini_reading=reading)
    c = torch.tensor([10.0, 12.0, 30.0, 40.0])
    p = prepared(system, c=c)
    x0 = system.initial_state(p)
    assert x0.shape == (4, 4)
    np.testing.assert_allclose(p["l0"].numpy(), 2.0 - 2.5 * 9.0 / c.numpy(), rtol=0, atol=ALGEBRA_ATOL)
    np.testing.assert_allclose(system.energy(x0, p).detach().numpy(), 50.0, rtol=0, atol=ALGEBRA_ATOL)
    for ci, r0 in zip(c.tolist(), x0[:, 1].tolist()):
        assert definition(2.5, 9.0, 2.0, math.radians(20.0), ci, r0) == pytest.approx(50.0, abs=ALGEBRA_ATOL)


def test_initial_length_is_differentiable_in_c():
    # dr is computed in torch from c, so gradients see the start move with the design
    system = ElasticPendulum()
    c = torch.tensor(20.0, requires_grad=True)
    r0 = system.initial_state(system.prepare(system.values({"c": c})))[0, 1]
    (grad,) = torch.autograd.grad(r0, c)
    h = 1e-5
    with torch.no_grad():
        rp = system.initial_state(prepared(system, c=20.0 + h))[0, 1]
        rm = system.initial_state(prepared(system, c=20.0 - h))[0, 1]
    fd = (rp - rm) / (2 * h)
    # central difference: truncation h^2 r0''' ~ 1e-12, rounding 1e-16 / h ~ 1e-11
    assert grad.item() == pytest.approx(fd.item(), rel=1e-8)
    assert abs(grad.item()) > 1e-3  # it really depends on c


# -- equations of motion, eqs. (33)-(34) -----------------------------------------------------


def random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack(
        [rng.uniform(-1.0, 1.0, n), rng.uniform(0.3, 2.5, n), rng.uniform(-2, 2, n), rng.uniform(-2, 2, n)],
        axis=-1,
    )


def paper_rhs(x, m, g, c, d, k, l0):
    """Eq. (33) as printed, with u'' = -k theta theta' (eq. 34), solved for the accelerations."""
    theta, r, td, rd = x.T
    udd = -k * theta * td
    M = np.stack([m * r * r, m + 0 * r], axis=-1)
    kvec = np.stack([2 * m * rd * td * r, -m * td**2 * r], axis=-1)
    q = np.stack(
        [
            -m * g * r * np.sin(theta) + m * udd * r * np.sin(theta),
            m * g * np.cos(theta) - m * udd * np.cos(theta) - c * (r - l0) - d * rd,
        ],
        axis=-1,
    )
    return np.concatenate([x[:, 2:], (q - kvec) / M], axis=-1)


# Fused and generic rhs are the same algebra in a different operation order: they differ by a
# few ulps of the O(10..100) intermediate terms; rtol 1e-12 / atol 1e-11 is ~1000 ulps.
RHS_RTOL, RHS_ATOL = 1e-12, 1e-11


@pytest.mark.parametrize("batched_params", [False, True])
def test_fused_rhs_equals_standard_form_and_paper(batched_params):
    # m != 1 so that per-unit-mass terms are exercised; W_ini = 50 N m so that a start exists
    system = ElasticPendulum(m=2.5, g=9.0, W_ini=50.0)
    B = 16
    x = random_states(B)
    rng = np.random.default_rng(1)
    if batched_params:
        values = dict(c=rng.uniform(10, 40, B), d=rng.uniform(0.1, 10, B), k=rng.uniform(-4, 4, B))
    else:
        values = dict(c=27.0, d=0.7, k=-2.5)
    p = prepared(system, **values)

    xt = torch.from_numpy(x)
    fused_t = system.rhs(0.0, xt, p)
    generic_t = AbstractStandardFormSystem.rhs(system, 0.0, xt, p)
    assert isinstance(fused_t, torch.Tensor) and fused_t.shape == (B, 4)
    torch.testing.assert_close(fused_t, generic_t, rtol=RHS_RTOL, atol=RHS_ATOL)

    pn = _to_numpy(p)
    fused_n = system.rhs(0.0, x, pn)
    generic_n = AbstractStandardFormSystem.rhs(system, 0.0, x, pn)
    assert isinstance(fused_n, np.ndarray) and fused_n.shape == (B, 4)
    np.testing.assert_allclose(fused_n, generic_n, rtol=RHS_RTOL, atol=RHS_ATOL)
    # numpy and torch evaluate the same float64 operations: equal to rounding
    np.testing.assert_allclose(fused_n, fused_t.detach().numpy(), rtol=1e-14, atol=1e-14)

    ref = paper_rhs(x, 2.5, 9.0, values["c"], values["d"], values["k"], pn["l0"])
    np.testing.assert_allclose(fused_n, ref, rtol=RHS_RTOL, atol=RHS_ATOL)


def test_rhs_accepts_complex_states():
    # the forward sensitivities evaluate the rhs at complex arguments (complex step)
    system = ElasticPendulum()
    p = prepared(system, c=20.0, d=1.0, k=1.0)
    x = torch.from_numpy(random_states(3))
    dx = torch.from_numpy(random_states(3, seed=5))
    eps = 1e-20
    f = system.rhs(0.0, torch.complex(x, eps * dx), p)
    assert f.is_complex()
    # Im f(x + i eps dx) / eps = f_x dx, compared with autograd's Jacobian
    xr = x.clone().requires_grad_(True)
    fr = system.rhs(0.0, xr, {k: v.detach() for k, v in p.items()})
    # rows are independent designs: row i of the Jacobian of every state is one backward pass
    jac = torch.stack([torch.autograd.grad(fr[:, i].sum(), xr, retain_graph=True)[0] for i in range(4)], dim=1)
    jvp = torch.einsum("bij,bj->bi", jac, dx)
    # complex step has no cancellation: agreement to rounding
    torch.testing.assert_close(f.imag / eps, jvp, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(f.real, system.rhs(0.0, x, p), rtol=1e-14, atol=1e-14)


def test_equilibrium_is_a_rest_point_for_every_design():
    # (theta, r) = (0, r_eq) at rest must stay there: l0 of eq. (41) balances gravity
    system = ElasticPendulum()
    rng = np.random.default_rng(3)
    p = prepared(system, c=rng.uniform(10, 40, 8), d=rng.uniform(0.1, 10, 8), k=rng.uniform(-4, 4, 8))
    x = torch.tensor([[0.0, 1.5, 0.0, 0.0]]).expand(8, 4)
    f = system.rhs(0.0, x, p)
    # m g - c (m g / c): cancellation of O(10) terms, a few ulps
    torch.testing.assert_close(f, torch.zeros_like(f), rtol=0, atol=1e-13)


# -- energy ---------------------------------------------------------------------------------


def test_energy_is_conserved_without_damping_and_control_scipy():
    system = conservative(t_end=100.0)
    t = torch.linspace(0.0, 100.0, 2001)
    tr = simulate(system, SquaredStateIntegral(), t_eval=t, solver=Solver(rtol=1e-10, atol=1e-12))
    assert not bool(tr.failed.any())
    assert tr.x.shape == (2001, 1, 4)
    E = system.energy(tr.x, tr.params).detach()[:, 0]
    assert E[0].item() == pytest.approx(8.0, abs=ALGEBRA_ATOL)
    drift = ((E - E[0]).abs() / E[0]).max().item()
    # measured 2.0e-9 over 100 s with DOP853 at rtol 1e-10 (dense output included); 2e-8 is
    # 10x margin and still ~1e5x below the drift of an rhs with a wrong term
    assert drift < 2e-8
    # and it really moves: energy sloshes between the two modes
    assert tr.x[:, 0, 1].max() - tr.x[:, 0, 1].min() > 0.5


def test_energy_is_conserved_without_damping_and_control_torchdiffeq():
    system = conservative(t_end=5.0)
    t = torch.linspace(0.0, 5.0, 26)
    solver = Solver(backend="torchdiffeq", method="dopri8", rtol=1e-10, atol=1e-12)
    tr = simulate(system, SquaredStateIntegral(), t_eval=t, solver=solver)
    E = system.energy(tr.x, tr.params).detach()[:, 0]
    drift = ((E - E[0]).abs() / E[0]).max().item()
    # measured 1.8e-7 at 51 output points, 1.1e-9 at the final point: torchdiffeq evaluates
    # dopri8's output points with its 4th-order (quartic midpoint) interpolant, so the dense
    # output is far less accurate than the steps; 1e-6 leaves 5x margin over that.
    assert drift < 1e-6


def test_damping_dissipates_energy():
    # d > 0, k = 0: dW/dt = -d r'^2 <= 0
    system = ElasticPendulum(k=0.0, t_end=10.0)
    t = torch.linspace(0.0, 10.0, 201)
    tr = simulate(system, SquaredStateIntegral(), t_eval=t, solver=Solver(rtol=1e-10, atol=1e-12))
    E = system.energy(tr.x, tr.params).detach()[:, 0]
    # non-increasing up to the integration error (measured ~1e-9 relative on the undamped case)
    assert bool((E[1:] - E[:-1] <= 1e-8 * E[0]).all())
    assert E[-1].item() < 0.5 * E[0].item()


# -- validation -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, key",
    [
        (dict(m=0.0), "m="),
        (dict(m=-1.0), "m="),
        (dict(m=float("nan")), "m="),
        (dict(g=0.0), "g="),
        (dict(r_eq=-1.5), "r_eq="),
        (dict(t_end=0.0), "t_end="),
        (dict(t_end=-10.0), "t_end="),
        (dict(r_min=0.0), "r_min="),
        (dict(r0_branch="sideways"), "r0_branch"),
        (dict(W_ini_reading="pivot"), "W_ini_reading"),
        (dict(W_ini=1.0), "W_ini"),  # below m g r_eq (1 - cos 30 deg) = 1.97 N m
        (dict(W_ini=-8.0), "W_ini"),
    ],
)
def test_bad_inputs_raise_naming_the_key(kwargs, key):
    with pytest.raises(ValueError, match=key):
        ElasticPendulum(**kwargs)


def test_w_ini_just_above_the_angular_offset_is_accepted():
    # the smallest W_ini with a start at every c > 0 (energies measured from the equilibrium)
    offset = 1.0 * 9.81 * 1.5 * (1 - math.cos(math.radians(30.0)))
    system = ElasticPendulum(W_ini=offset + 1e-3, W_ini_reading="above_equilibrium")
    for c in (10.0, 40.0):
        p = prepared(system, c=c)
        x0 = system.initial_state(p)
        assert torch.isfinite(x0).all()
        assert system.energy(x0, p).item() == pytest.approx(offset + 1e-3, abs=ALGEBRA_ATOL)


def test_literal_w_ini_with_c_min_at_the_lower_bound_is_accepted():
    # the smallest W_ini whose literal start exists over Table 3's bounds: c_min = c.lower = 10
    a = 9.81 * (1 - math.cos(math.radians(30.0)))
    w = 1.5 * a + (9.81**2 - a * a) / 20.0 + 1e-9
    system = ElasticPendulum(W_ini=w)
    for c in (10.0, 40.0):
        p = prepared(system, c=c)
        x0 = system.initial_state(p)
        assert torch.isfinite(x0).all()
        assert system.energy(x0, p).item() == pytest.approx(w, abs=ALGEBRA_ATOL)
    with pytest.raises(ValueError, match="no start with W_ini"):
        ElasticPendulum(W_ini=w - 1e-3)
