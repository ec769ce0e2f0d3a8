"""Non-differentiable criteria (issue 12, item 3): the paper's max-value and threshold functions,
their smooth surrogates for gradient optimizers, and the true criterion for everything else."""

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
    """``x'' + 2 zeta w x' + w^2 x = 0`` from ``x = 0, x' = 1``: first peak ``exp(-zeta w t*) / w``."""

    state_names = ("x", "v")
    t_end = 20.0
    w = 2.0

    def __init__(self) -> None:
        super().__init__()
        self.zeta = make_parameter(0.1, {"value": 0.1, "lower": 0.02, "upper": 0.9}, name="zeta")

    def initial_state(self, p):
        B = p["zeta"].shape[0] if p["zeta"].ndim else 1
        x0 = torch.zeros(B, 2, dtype=torch.float64)
        x0[:, 1] = 1.0
        return x0

    def rhs(self, t, x, p):
        return stack_last(namespace(x), [x[..., 1], -2.0 * p["zeta"] * self.w * x[..., 1] - self.w**2 * x[..., 0]])


def first_peak(zeta, w=2.0):
    wd = w * math.sqrt(1 - zeta**2)
    ts = math.atan(math.sqrt(1 - zeta**2) / zeta) / wd
    return math.exp(-zeta * w * ts) / w


SOLVER = tsopt.Solver(backend="scipy", rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("zeta", [0.05, 0.3, 0.8])
def test_peak_value_is_the_analytic_first_peak(zeta):
    psi = tsopt.simulate(Oscillator(), tsopt.PeakValue("x", grid=20001), {"zeta": torch.tensor(zeta, dtype=torch.float64)},
                         solver=SOLVER).psi.item()
    # the grid misses the peak by at most its curvature * dt^2 / 8 (dt = 1e-3 s, curvature <= 1 w)
    assert psi == pytest.approx(first_peak(zeta), abs=1e-6)


def test_surrogates_tend_to_the_true_criteria():
    osc, z = Oscillator(), {"zeta": torch.tensor(0.05, dtype=torch.float64)}
    true = tsopt.simulate(osc, tsopt.PeakValue("x"), z, solver=SOLVER).psi.item()
    means = [tsopt.simulate(osc, tsopt.PeakValue("x", q=q).surrogate(), z, solver=SOLVER).psi.item() for q in (2, 8, 32, 128)]
    assert all(a < b for a, b in zip(means, means[1:])) and means[-1] < true and means[-1] > 0.9 * true, (means, true)
    c = 0.2
    above = tsopt.simulate(osc, tsopt.TimeAboveThreshold("x", c, grid=20001), z, solver=SOLVER).psi.item()
    # analytic: the envelope exp(-zeta w t)/w... count the crossings numerically on a very fine grid instead
    t = np.linspace(0, 20, 400001)
    wd = 2 * math.sqrt(1 - 0.05**2)
    x = np.exp(-0.05 * 2 * t) * np.sin(wd * t) / wd
    assert above == pytest.approx(np.trapezoid((np.abs(x) > c).astype(float), t), abs=2e-3)
    smooth = [tsopt.simulate(osc, tsopt.TimeAboveThreshold("x", c, width=w).surrogate(), z, solver=SOLVER).psi.item()
              for w in (0.2, 0.05, 0.01)]
    errors = [abs(s - above) for s in smooth]
    assert errors[0] > errors[1] > errors[2] and errors[2] < 0.02 * above, (smooth, above)


def test_surrogate_gradients_match_finite_differences_and_the_true_criterion_refuses_them():
    osc = Oscillator()
    for crit in (tsopt.PeakValue("x").surrogate(), tsopt.TimeAboveThreshold("x", 0.2).surrogate()):
        tr = tsopt.simulate(osc, crit, solver=SOLVER, sensitivity="forward", wrt=["zeta"])
        h = 1e-5
        up = tsopt.simulate(osc, crit, {"zeta": torch.tensor(0.1 + h, dtype=torch.float64)}, solver=SOLVER).psi.item()
        down = tsopt.simulate(osc, crit, {"zeta": torch.tensor(0.1 - h, dtype=torch.float64)}, solver=SOLVER).psi.item()
        assert tr.dpsi["zeta"].item() == pytest.approx((up - down) / (2 * h), rel=1e-6)
    with pytest.raises(ValueError, match="PeakValue is not differentiable"):
        tsopt.simulate(osc, tsopt.PeakValue("x"), sensitivity="forward", wrt=["zeta"])


def test_problem_gives_gradient_optimizers_the_surrogate_and_reports_the_true_criterion(tmp_path):
    """Tuned mass damper, time the primary spends above 0.3 m: CMA-ES on the true criterion,
    L-BFGS-B on its surrogate; the study re-evaluates both optima on the true criterion."""
    from tsopt.studies.run import run

    cfg = compose_config([
        "experiment=tmd_benchmark", "benchmark.concepts=[structural]", "system.model.t_end=60", "progress=false",
        "figures=false", "benchmark.optimizer_configs.cmaes.maxiter=15",
        "system.criterion=null", "++system.criterion={_target_: tsopt.TimeAboveThreshold, state: x1, threshold: 0.3, grid: 2001}"])
    rec = run(cfg, output_dir=tmp_path)
    by = {r["optimizer"]: r for r in rec["runs"]}
    assert by["lbfgsb"]["objective"].startswith("int logistic((x1^2 - 0.3^2)") and by["cmaes"]["objective"] == ""
    system = tsopt.TunedMassDamper(t_end=60.0)
    for r in by.values():  # psi_tight is the true criterion at the optimum
        p = {k: torch.tensor(v, dtype=torch.float64) for k, v in r["params"].items()}
        true = tsopt.simulate(system, tsopt.TimeAboveThreshold("x1", 0.3, grid=2001), p,
                              solver=tsopt.Solver(rtol=1e-11, atol=1e-13)).psi.item()
        assert r["psi_tight"] == pytest.approx(true, rel=1e-9, abs=1e-9)
    # the start spends 16.3 s above 0.3 m; the passive damper brings that to ~9 s, and the
    # surrogate's optimum is as good on the true criterion as CMA-ES's (measured 9.06 s vs 9.03 s)
    start = by["cmaes"]["psi_initial_tight"]
    assert start > 15.0
    for r in by.values():
        assert r["psi_tight"] < 0.6 * start
    assert abs(by["lbfgsb"]["psi_tight"] - by["cmaes"]["psi_tight"]) < 0.02 * start
