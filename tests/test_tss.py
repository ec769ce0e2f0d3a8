"""Tethered satellite system (paper section 3): invariants, equilibrium, batching, gradients.

Small particle counts and short horizons keep the file fast; the physics checked does not
depend on n (the bead model's invariants hold for every n).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hydra_config import compose_config
from scipy.integrate import solve_ivp

from tsopt.dynamics.gravity import MU_EARTH, R_EARTH, gravity_gradient_body, point_gravity
from tsopt.dynamics.rigid_body import euler_rate, quat_rate, quat_to_matrix, rotate, rotate_transposed
from tsopt.dynamics.tether import link_tension
from tsopt.integrate import Solver, simulate
from tsopt.systems.tss import TetheredSatelliteSystem, TSSEnergyCriterion, linearize

STATIONKEEPING = dict(L_T=100e3, rho_T=5.76e-3, M_P=500.0, I_P=(47.0, 38.0, 38.0), EA=2.8e5, D=2500.0)  # eq. (26)
SWING = dict(L_T=20e3, rho_T=0.3e-3, M_P=170.0, I_P=(17.0, 14.0, 14.0), EA=31548.6, D=2500.0)  # eq. (28)


def _np(p):
    return {k: v.detach().numpy() for k, v in p.items()}


def test_equilibrium_is_a_fixed_point_of_the_rotating_frame():
    s = TetheredSatelliteSystem(n=8, **STATIONKEEPING)
    _, _, residual, w, _ = linearize(s)
    # accelerations of ~1e-1 m/s^2 (tidal, centripetal) cancel to rounding: 1e-9 m/s^2 is
    # ~1e-8 of the individual terms and would move a particle by < 1 m in a day
    assert residual.max() < 1e-9
    assert abs(w / s.W - 1) < 1e-3  # the station-dominated system orbits near the Kepler rate


@pytest.mark.parametrize("n", [5, 20])
def test_equilibrium_tension_matches_gravity_gradient(n):
    s = TetheredSatelliteSystem(n=n, **STATIONKEEPING)
    p = s.prepare(s.values())
    eq = s.equilibrium(p)
    w = float(eq["w"][0].detach())
    depth = -float(eq["rho"][0, -1].detach())  # payload centre of mass below the station's (m)
    T = eq["T"][0].detach().numpy()
    tip = 3 * w**2 * s.M_P * depth
    # linear gravity gradient: neglects the second-order term 3 w^2 l^2 / R (l / R = 1.5%)
    assert T[-1] == pytest.approx(tip, rel=0.02)
    # second order: + 3 W^2 l^2 / R, and the system orbits slightly faster than Kepler at R0
    # (w^2 - W^2 ~ T_0 / (M_S R0), ~1e-4 relative, but multiplied by R0 it is 0.2% of 3 W^2 l)
    W2 = s.mu / s.R0**3
    second = s.M_P * (3 * W2 * depth * (1 + depth / s.R0) - (w**2 - W2) * (s.R0 - depth))
    # the next neglected term is (4/3)(l/R)^2 ~ 3e-4 relative
    assert T[-1] == pytest.approx(second, rel=5e-4)
    # at the station: the payload plus the tether's own share 3 w^2 rho L^2 / 2
    top = 3 * w**2 * (s.M_P * depth + s.rho_T * s.L_T**2 / 2)
    assert T[0] == pytest.approx(top, rel=0.03)


def test_numpy_and_torch_right_hand_sides_agree_and_are_complex_analytic():
    s = TetheredSatelliteSystem(n=4, control="sum", k1=1.0, k2=50.0, k3=2.0, k4=3.0, k5=5.0, in_plane_deg=20,
                                out_of_plane_deg=10, longitudinal_m=5.0, **SWING)
    p = s.prepare(s.values())
    x0 = s.initial_state(p).detach()
    x0 = x0 + 1e-3 * torch.randn_like(x0, generator=torch.Generator().manual_seed(0))
    ft = s.rhs(torch.tensor(12.0), x0, {k: v.detach() for k, v in p.items()})
    fn = s.rhs(12.0, x0.numpy(), _np(p))
    np.testing.assert_allclose(fn, ft.numpy(), rtol=1e-12, atol=1e-14)
    # complex step in a state direction equals the autograd directional derivative
    dx = torch.randn_like(x0, generator=torch.Generator().manual_seed(1))
    fc = s.rhs(12.0, x0.numpy() + 1e-20j * dx.numpy(), _np(p))
    _, jvp = torch.autograd.functional.jvp(lambda z: s.rhs(torch.tensor(12.0), z, {k: v.detach() for k, v in p.items()}), x0, dx)
    np.testing.assert_allclose(fc.imag / 1e-20, jvp.numpy(), rtol=1e-8, atol=1e-12)


ORBIT = 2 * math.pi / math.sqrt(MU_EARTH / (R_EARTH + 400e3) ** 3)  # s, ~5554 s


@pytest.mark.parametrize(
    "horizon", [600.0, pytest.param(ORBIT, marks=pytest.mark.slow, id="one_orbit")], ids=lambda h: f"{h:.0f}s"
)
def test_energy_and_angular_momentum_conserved(horizon):
    """D = 0, no actuator: total energy and angular momentum about the Earth's centre are invariants.

    The default run covers 600 s (~1/9 orbit, ~10 s here); the one-orbit run is marked slow
    (~100 s on this machine). Measured over one orbit (n = 2, rtol 1e-9): |dE| = 6e-3 J (the
    rounding of a 1.2e13 J total), |dH| / |H| = 2e-16.
    """
    kw = dict(n=2, longitudinal_m=30.0, in_plane_deg=5.0, out_of_plane_deg=3.0, **{**STATIONKEEPING, "D": 0.0})
    s = TetheredSatelliteSystem(t_end=horizon, **kw)
    tr = simulate(s, TSSEnergyCriterion(), solver=Solver("scipy", "DOP853", rtol=1e-9, atol=1e-7))
    assert not bool(tr.failed.any())
    p = _np(tr.params)
    E0, H0 = s.invariants(0.0, tr.x[0].numpy(), p)
    E1, H1 = s.invariants(float(tr.t[-1]), tr.x[-1].numpy(), p)
    # scale of the motion on top of the rigid orbit: the Jacobi integral E - w_e H_z of the
    # start above that of the equilibrium (the energy of the vibration in the orbiting frame)
    s_eq = TetheredSatelliteSystem(**{**kw, "longitudinal_m": 0.0, "in_plane_deg": 0.0, "out_of_plane_deg": 0.0})
    p_eq = s_eq.prepare(s_eq.values())
    E_eq, H_eq = s_eq.invariants(0.0, s_eq.initial_state(p_eq).detach().numpy(), p)
    w_e = float(s_eq.equilibrium(p_eq)["w"][0].detach())
    E_vib = float((E0[0] - E_eq[0]) - w_e * (H0[0, 2] - H_eq[0, 2]))
    assert E_vib > 1e3  # J: the start is a real vibration (30 m of stretch, 5 deg / 3 deg of swing)
    # 1e-5 of the vibration energy; the totals are ~1.2e13 J, whose float64 rounding is ~2e-3 J
    assert abs(float(E1[0] - E0[0])) < 1e-5 * E_vib
    # |H| ~ 2e16 kg m^2/s; 1e-13 relative is ~7 orders below what a missing torque/force pair
    # would leak over this horizon (the payload's orbital momentum alone is ~2e13)
    assert np.abs(H1 - H0).max() < 1e-13 * np.abs(H0).max()
    assert abs(float(H0[0, 0])) > 1.0  # the out-of-plane swing makes H three-dimensional


def test_single_body_keeps_a_circular_orbit_with_keplers_period():
    """The rigid-body and gravity pieces alone: one period returns the body to its start."""
    R0, M = R_EARTH + 400e3, 415e3
    inertia = (1.0e8, 2.0e8, 2.8e8)
    W = math.sqrt(MU_EARTH / R0**3)
    period = 2 * math.pi * math.sqrt(R0**3 / MU_EARTH)

    def f(t, y):
        X, V, q, w = y[:3], y[3:6], y[6:10], y[10:]
        R = quat_to_matrix(q)
        tau, F2, _ = gravity_gradient_body(rotate_transposed(R, X), inertia)
        a = point_gravity(X) + rotate(R, F2) / M
        return np.concatenate([V, a, quat_rate(q, w), euler_rate(inertia, w, tau)])

    y0 = np.array([R0, 0, 0, 0, R0 * W, 0, 1, 0, 0, 0, 0, 0, W], dtype=float)
    sol = solve_ivp(f, (0, period), y0, method="DOP853", rtol=1e-12, atol=1e-9)
    assert np.abs(sol.y[:3, -1] - y0[:3]).max() < 1e-2  # m, after 4.3e7 m of flight
    r = np.sqrt((sol.y[:3] ** 2).sum(0))
    assert np.abs(r - R0).max() < 1e-2  # m: circular
    # the gravity-gradient-stable attitude (min inertia radial, max normal) stays locked to the
    # local vertical: after one orbit the body has turned once, R ~ identity
    assert np.abs(quat_to_matrix(sol.y[6:10, -1]) - np.eye(3)).max() < 1e-6


def test_batched_equals_one_by_one():
    s = TetheredSatelliteSystem(n=3, in_plane_deg=20.0, out_of_plane_deg=10.0, longitudinal_m=5.0, t_end=30.0,
                                control="longitudinal", k2=20.0, **SWING)
    solver = Solver("scipy", "DOP853", rtol=1e-10, atol=1e-10)
    EA = torch.tensor([25e3, 31548.6, 40e3])
    D = torch.tensor([1000.0, 2500.0, 4000.0])
    k2 = torch.tensor([0.0, 20.0, 80.0])
    tb = simulate(s, TSSEnergyCriterion(), {"EA": EA, "D": D, "k2": k2}, t_eval=[0.0, 15.0, 30.0], solver=solver)
    for b in range(3):
        t1 = simulate(s, TSSEnergyCriterion(), {"EA": EA[b], "D": D[b], "k2": k2[b]}, t_eval=[0.0, 15.0, 30.0], solver=solver)
        # a batch shares the step sizes of its most demanding member, so members differ at the
        # level of the tolerance: 1e-7 relative on psi, 1e-4 m on offsets of up to 7e3 m
        assert float(tb.psi[b]) == pytest.approx(float(t1.psi[0]), rel=1e-7)
        np.testing.assert_allclose(tb.x[-1, b].numpy(), t1.x[-1, 0].numpy(), rtol=1e-7, atol=1e-4)
    # a batch in one parameter only (the others 0-d, shared by the batch)
    tm = simulate(s, TSSEnergyCriterion(), {"EA": EA}, t_eval=[0.0, 30.0], solver=solver)
    t1 = simulate(s, TSSEnergyCriterion(), {"EA": EA[2]}, t_eval=[0.0, 30.0], solver=solver)
    assert float(tm.psi[2]) == pytest.approx(float(t1.psi[0]), rel=1e-7)


@pytest.mark.parametrize("modes", [("backprop",), pytest.param(("adjoint",), marks=pytest.mark.slow, id="adjoint")],
                         ids=lambda m: m[0])
def test_gradients_agree_forward_backprop_adjoint_fd(modes):
    """d psi / d (EA, D, k2) by complex-step forward sensitivities (scipy), backprop or adjoint
    (torchdiffeq) and central finite differences.

    The adjoint run is marked slow: its backward pass re-integrates in eager torch (~30 s here
    for a 10 s horizon). Measured (t_end = 10 s, rtol 1e-10): forward, backprop and adjoint agree
    to 1e-9 relative, finite differences to 1e-6.
    """
    s = TetheredSatelliteSystem(n=2, in_plane_deg=15.0, longitudinal_m=10.0, t_end=10.0, control="longitudinal",
                                k2=30.0, **SWING)
    crit = TSSEnergyCriterion()
    names = ["EA", "D", "k2"]
    base = {"EA": 31548.6, "D": 2500.0, "k2": 30.0}
    tight = Solver("scipy", "DOP853", rtol=1e-12, atol=1e-12)
    fwd = simulate(s, crit, {k: torch.tensor(v) for k, v in base.items()}, solver=tight, sensitivity="forward", wrt=names)
    g_fwd = np.array([float(fwd.dpsi[k][0]) for k in names])
    # central differences, step 1e-3 relative: truncation ~1e-6 relative; smaller steps drown
    # in the integration noise (psi carries the large static-stretch energy, the k2-dependent
    # part is ~1e-4 of it)
    h = {k: 1e-3 * abs(v) for k, v in base.items()}
    batch = {k: torch.tensor([v] * (2 * len(names))) for k, v in base.items()}
    for i, k in enumerate(names):
        batch[k][2 * i] += h[k]
        batch[k][2 * i + 1] -= h[k]
    fd = simulate(s, crit, batch, solver=tight).psi.numpy()
    g_fd = np.array([(fd[2 * i] - fd[2 * i + 1]) / (2 * h[k]) for i, k in enumerate(names)])
    np.testing.assert_allclose(g_fwd, g_fd, rtol=1e-5)
    td = Solver("torchdiffeq", "dopri5", rtol=1e-8, atol=1e-8)
    for mode in modes:
        leaves = {k: torch.tensor(v, requires_grad=True) for k, v in base.items()}
        tr = simulate(s, crit, leaves, solver=td, sensitivity=mode)
        grads = torch.autograd.grad(tr.psi.sum(), [leaves[k] for k in names])
        np.testing.assert_allclose(np.array([float(g) for g in grads]), g_fwd, rtol=1e-4, err_msg=mode)


def test_full_overturn_of_the_payload_integrates():
    """A payload spinning fast enough to go over the top of its attachment: quaternions carry it
    through every attitude; energy stays conserved (D = 0) through the tumbling."""
    s = TetheredSatelliteSystem(n=2, payload_spin=(0.0, 0.0, 2.0), t_end=20.0, **{**SWING, "D": 0.0})
    t_eval = np.linspace(0, 20.0, 401)
    tr = simulate(s, TSSEnergyCriterion(), t_eval=t_eval, solver=Solver("scipy", "DOP853", rtol=1e-10, atol=1e-10))
    assert not bool(tr.failed.any())
    x = tr.x.numpy()
    att = s.payload_attitude(t_eval, x)
    assert att["tilt"].max() > math.radians(175)  # upside down, i.e. over the top
    turns = np.abs(np.diff(np.unwrap(att["gamma"][:, 0]))).sum() / (2 * math.pi)
    assert turns > 3
    qn = (x[:, 0, s.i_q + 4 : s.i_q + 8] ** 2).sum(-1)
    assert np.abs(qn - 1).max() < 1e-8
    p = _np(tr.params)
    E0, _ = s.invariants(0.0, x[0], p)
    E1, _ = s.invariants(20.0, x[-1], p)
    spin = 0.5 * 14.0 * 2.0**2  # J of payload spin
    # 1e-3 of the spin energy is 0.03 J: the float64 rounding of the 1.2e13 J total is ~1e-2 J
    assert abs(float(E1[0] - E0[0])) < 1e-3 * spin


def test_slack_links_carry_no_compression():
    L = torch.tensor([[9.0, 10.0, 11.0]])
    Ld = torch.tensor([[1.0, -1.0, 0.5]])
    c, d = torch.tensor(2.0), torch.tensor(0.5)
    T = link_tension(L, Ld, c, d, 10.0, slack=False)
    Ts = link_tension(L, Ld, c, d, 10.0, slack=True)
    np.testing.assert_allclose(T.numpy(), [[-1.5, -0.5, 2.25]])
    np.testing.assert_allclose(Ts.numpy(), [[0.0, 0.0, 2.25]])


def test_unknown_control_law_and_unused_gain_fail_loudly():
    with pytest.raises(ValueError, match="control="):
        TetheredSatelliteSystem(control="pid")
    with pytest.raises(ValueError, match="k3"):
        TetheredSatelliteSystem(control="longitudinal", k3=1.0)


def record_system(cfg):
    from hydra.utils import instantiate

    return instantiate(cfg.system.model)


@pytest.mark.parametrize("experiment", ["tss_stationkeeping", "tss_swing", "tss_deorbit"])
def test_experiment_smoke_run_writes_results(experiment, tmp_path):
    """Each tss experiment runs end to end with a tiny budget and writes its results.json."""
    import json

    from tsopt.studies.run import run

    cfg = compose_config([f"experiment={experiment}", "system.n=2", "system.model.t_end=40",
                          "analysis.convergence_horizon=0", "figures=false", "progress=false"])
    record = run(cfg, tmp_path)
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["n"] == 2 and not saved["failed"]
    assert (tmp_path / "trajectory.npz").exists()
    # whether the tether went slack is part of the record (issue 10); checked against the
    # link lengths recomputed here from the saved trajectory
    slack = saved["slack"]
    assert slack["evaluated"] and slack["model"].startswith("bilateral")
    system = record_system(cfg)
    traj = np.load(tmp_path / "trajectory.npz")
    with torch.no_grad():
        _, L, _, _ = system.kinematics.links(torch.from_numpy(traj["x"]), system.prepare(system.values())["a_P"])
    strain = L.numpy() / system.l0 - 1.0
    # trajectory.npz may keep every k-th output only: the record's minimum over all outputs is
    # at most the saved ones' (and equal where nothing was thinned out)
    assert slack["min_strain"] <= float(strain.min()) + 1e-12
    assert slack["any"] == bool(slack["min_strain"] < 0) and (slack["any"] or not (strain < 0).any())
    if experiment == "tss_stationkeeping":
        keys = {"libration_in_plane", "libration_out_of_plane", "longitudinal_1", "transversal_in_plane_1",
                "transversal_out_of_plane_1"}
        assert set(record["frequencies"]) == keys and set(record["frequencies_fft"]) == keys
        assert record["frequencies"]["libration_in_plane"] == pytest.approx(1.755, abs=0.01)
        assert record["omega_orbit"] == pytest.approx(1.1314e-3, rel=1e-3)


# -- the longitudinal optimization (section 3.4.1, Table 2) -----------------------------------
LONGITUDINAL = dict(SWING, control="longitudinal", normalized_gains=True, in_plane_deg=40.0, longitudinal_m=5.0,
                    k1={"value": 0.0, "lower": -0.5, "upper": 10.0}, k2={"value": 10.0, "lower": 0.0, "upper": 1000.0})


@pytest.mark.parametrize("reading", ["equilibrium", "rest"])
def test_longitudinal_gradient_on_the_compiled_backend_matches_finite_differences(reading):
    """Forward sensitivities of psi (30) with respect to k1/c_1 and k2/d_1 on the compiled backend.

    k1 moves the start in the ``rest`` reading (the equilibrium includes the winch spring):
    before the fix the equilibrium dropped k1's complex-step tangent and d psi / d k1 was ~2x off.
    """
    s = TetheredSatelliteSystem(n=3, t_end=30.0, winch_reference=reading, **LONGITUDINAL)
    c = TSSEnergyCriterion()
    p0 = {"k1": torch.tensor(-0.2, dtype=torch.float64), "k2": torch.tensor(60.0, dtype=torch.float64)}
    sol = Solver(rtol=1e-12, atol=1e-10)
    tr = simulate(s, c, p0, solver=sol, sensitivity="forward", wrt=["k1", "k2"])
    for name, h in (("k1", 1e-4), ("k2", 1e-2)):
        up = simulate(s, c, {**p0, name: p0[name] + h}, solver=sol).psi.item()
        down = simulate(s, c, {**p0, name: p0[name] - h}, solver=sol).psi.item()
        fd = (up - down) / (2 * h)
        assert abs(tr.dpsi[name].item() - fd) <= 1e-5 * abs(fd) + 1e-6 * abs(tr.psi.item()) * h, (name, tr.dpsi[name], fd)


def test_longitudinal_start_and_its_energy_do_not_depend_on_the_gains():
    """winch_reference=equilibrium: l is measured from the uncontrolled equilibrium, so F_act = 0 at
    rest and every gain starts from the same state with the same energy (section 3.4's advice);
    in the rest reading k1 stiffens the first link and the start moves with it."""
    gains = [(-0.4, 0.0), (0.0, 10.0), (5.0, 500.0)]
    for reading, same in (("equilibrium", True), ("rest", False)):
        s = TetheredSatelliteSystem(n=4, t_end=10.0, winch_reference=reading, **LONGITUDINAL)
        starts, energies = [], []
        for k1, k2 in gains:
            p = s.prepare(s.values({"k1": torch.tensor(k1, dtype=torch.float64), "k2": torch.tensor(k2, dtype=torch.float64)}))
            x0 = s.initial_state(p).detach()
            starts.append(x0)
            energies.append(s.invariants(0.0, x0, p)[0].item())
        spread = max(float((x - starts[0]).abs().max()) for x in starts)
        if same:
            assert spread == 0.0 and max(energies) == min(energies)
        else:  # 5 c_1 at the top link: its static stretch falls 6-fold, the payload rises by ~0.4 m
            assert spread > 0.1 and max(energies) - min(energies) > 1.0


def test_longitudinal_physical_values():
    s = TetheredSatelliteSystem(n=20, winch_reference="equilibrium", **LONGITUDINAL)
    c1, d1 = 31548.6 * 21 / 20e3, 2500.0 * 21 / 20e3  # EA / l0, D / l0 with l0 = L_T / (n + 1)
    phys = s.physical_values({"k1": -0.275, "k2": 101.08})
    assert phys == pytest.approx({"k1 (N/m)": -0.275 * c1, "k2 (N s/m)": 101.08 * d1}, rel=1e-12)


def test_tss_longitudinal_experiment_smoke(tmp_path):
    """tsopt experiment=tss_longitudinal through run(cfg), tiny budgets and horizon."""
    import json

    from tsopt.studies.run import run

    cfg = compose_config([
        "experiment=tss_longitudinal", "system.n=3", "system.model.t_end=20", "progress=false",
        "benchmark.optimizer_configs.lbfgsb.maxiter=2", "benchmark.optimizer_configs.cmaes.maxiter=2",
        "benchmark.optimizer_configs.cmaes.popsize=4", "plot_points=21"])
    record = run(cfg, output_dir=tmp_path)
    assert [(r["concept"], r["optimizer"]) for r in record["runs"]] == [("controller", "lbfgsb"), ("controller", "cmaes")]
    for r in record["runs"]:
        for key in ("params", "params_physical", "psi", "psi_initial", "n_simulations", "n_gradients", "wall_s",
                    "stop_reason", "feasible", "history", "psi_tight"):
            assert key in r, key
        assert r["params_physical"]["k1 (N/m)"] == pytest.approx(r["params"]["k1"] * 31548.6 * 4 / 20e3, rel=1e-12)
    assert record["reference_designs"][0]["params"]["k1"] == -0.275
    md = (tmp_path / "results.md").read_text()
    assert "## Table 2 beside the paper's" in md and "| k1/c_1 | 0 | 0 [0 N/m] |" in md
    for name in ("fig5_longitudinal.png", "fig5_longitudinal.pdf", "figure5.npz", "convergence.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert json.loads((tmp_path / "results.json").read_text())["experiment"] == "tss_longitudinal"
    from readme_promises import assert_readme_outputs

    assert_readme_outputs("tss_longitudinal", tmp_path)


def _jacobi_energy_above_equilibrium(s, EA):
    """Energy of the start above the equilibrium in the frame rotating with it, ``E - w_e H_z`` (J):
    the energy of the vibration and swing the scenario puts in (E alone changes at first order with
    a radial displacement at fixed rate)."""
    with torch.no_grad():
        p = s.prepare(s.values({"EA": torch.tensor([EA], dtype=torch.float64)}))
        w = s.equilibrium(p)["w"]

        def jacobi(x):
            E, H = s.invariants(0.0, x, p)
            return E - w * H[:, 2]

        return float(jacobi(s.initial_state(p)) - jacobi(s.equilibrium_state(p)))


def test_offset_energy_fixed_makes_the_start_energy_independent_of_EA():
    """offset_energy_fixed scales the longitudinal offset as sqrt(EA_nominal / EA): the energy it
    puts into the tether (~ EA dl^2 / (2 L_T), 19.7 J for 5 m here) is then the same for every EA,
    which section 3.4 asks of structural design variables; without it, it grows with EA."""
    base = dict(LONGITUDINAL, in_plane_deg=0.0, EA={"value": 31548.6, "lower": 1e4, "upper": 1e5})
    EAs = (1.5e4, 31548.6, 8e4)
    fixed = [_jacobi_energy_above_equilibrium(TetheredSatelliteSystem(n=6, winch_reference="equilibrium",
                                                                     offset_energy_fixed=True, **base), EA) for EA in EAs]
    plain = [_jacobi_energy_above_equilibrium(TetheredSatelliteSystem(n=6, winch_reference="equilibrium", **base), EA)
             for EA in EAs]
    assert max(fixed) / min(fixed) - 1 < 5e-3, fixed  # measured 0.2 % (the gravity-gradient stiffness part)
    assert plain[2] / plain[0] > 4.0, plain  # ~ EA: 9.4 J -> 50 J


def test_attitude_criterion_vanishes_at_rest_and_measures_the_swing():
    from tsopt.systems.tss import TSSAttitudeCriterion

    c = TSSAttitudeCriterion(weight_lateral=1.0)
    s = TetheredSatelliteSystem(n=4, t_end=10.0, **SWING)
    c.bind(s)
    p = s.prepare(s.values())
    x_eq = s.equilibrium_state(p).detach()
    f_eq = c.integrand(0.0, x_eq, s.rhs(0.0, x_eq, p), p)
    assert abs(float(f_eq.detach())) < 1e-12  # payload aligned with the tether, no lateral offset
    tilted = TetheredSatelliteSystem(n=4, t_end=10.0, in_plane_deg=30.0, **SWING)
    c.bind(tilted)
    p = tilted.prepare(tilted.values())
    x0 = tilted.initial_state(p).detach()
    f0 = float(c.integrand(0.0, x0, tilted.rhs(0.0, x0, p), p).detach())
    # a rigid rotation about the station's attachment point (h_S below its centre of mass): the
    # payload stays aligned with the tether (no tilt term) and sits at u_P = (depth - h_S) tan 30 deg
    dx = float(x0[0, 3 * (tilted.N - 1)] - x0[0, 0])  # radial, at t = 0 the orbital frame is inertial
    assert f0 == pytest.approx(((-dx - tilted.h_S) * math.tan(math.radians(30.0)) / 20e3) ** 2, rel=1e-9)


def test_attitude_criterion_gradient_on_the_compiled_backend():
    from tsopt.systems.tss import TSSAttitudeCriterion

    # the tss_lateral model at n = 3 (its smoke test below compiles the same kernels)
    s = TetheredSatelliteSystem(n=3, t_end=20.0, control="sum", normalized_gains=True, winch_reference="equilibrium",
                                in_plane_deg=30.0, out_of_plane_deg=20.0, longitudinal_m=5.0,
                                k1={"value": 0.0, "lower": -0.5, "upper": 10.0}, k2={"value": 10.0, "lower": 0.0, "upper": 1000.0},
                                k3={"value": 5.0, "lower": -100, "upper": 100}, k4={"value": 100.0, "lower": -1e4, "upper": 1e4},
                                k5={"value": 0.0, "lower": -5e6, "upper": 5e6}, **SWING)
    c = TSSAttitudeCriterion()
    sol = Solver(rtol=1e-12, atol=1e-10)
    tr = simulate(s, c, solver=sol, sensitivity="forward", wrt=["k3", "k4"])
    for name, h in (("k3", 1e-3), ("k4", 1e-1)):
        v = float(getattr(s, name).nominal)
        up = simulate(s, c, {name: torch.tensor(v + h, dtype=torch.float64)}, solver=sol).psi.item()
        down = simulate(s, c, {name: torch.tensor(v - h, dtype=torch.float64)}, solver=sol).psi.item()
        fd = (up - down) / (2 * h)
        assert tr.dpsi[name].item() == pytest.approx(fd, rel=1e-5, abs=1e-9), (name, tr.dpsi[name], fd)


@pytest.mark.parametrize("experiment", ["tss_codesign", "tss_lateral"])
def test_tss_codesign_and_lateral_experiments_smoke(experiment, tmp_path):
    from tsopt.studies.run import run

    concepts = ["controller", "structural", "global"] if experiment == "tss_codesign" else ["controller"]
    cfg = compose_config([
        f"experiment={experiment}", "system.n=3", "system.model.t_end=20", "progress=false",
        "benchmark.optimizer_configs.lbfgsb.maxiter=2", "benchmark.optimizer_configs.cmaes.maxiter=2",
        "benchmark.optimizer_configs.cmaes.popsize=4", "plot_points=21"])
    record = run(cfg, output_dir=tmp_path)
    assert [r["concept"] for r in record["runs"]] == [c for c in concepts for _ in range(2)]
    from readme_promises import assert_readme_outputs

    assert_readme_outputs(experiment, tmp_path)
    md = (tmp_path / "results.md").read_text()
    if experiment == "tss_codesign":
        free = {"controller": {"k1", "k2"}, "structural": {"EA", "D", "a_P"}, "global": {"EA", "D", "a_P", "k1", "k2"}}
        for r in record["runs"]:  # only the concept's parameters moved
            nominal = {"EA": 31548.6, "D": 2500.0, "a_P": 0.4, "k1": 0.0, "k2": 10.0}
            moved = {k for k, v in nominal.items() if r["params"][k] != v}
            assert moved <= free[r["concept"]], (r["concept"], moved)
        assert "separate_optima_combined" in record and "fig5_longitudinal.png" in {p.name for p in tmp_path.iterdir()}
    else:
        assert "## Does winch control stop the tumbling?" in md and "| no control |" in md
        assert "longitudinal law (29) only: k1, k2 |" in md and "lateral laws (24), (25) only: k3, k4, k5 |" in md
        assert (tmp_path / "fig_lateral.png").exists() and (tmp_path / "fig_lateral.pdf").exists()
