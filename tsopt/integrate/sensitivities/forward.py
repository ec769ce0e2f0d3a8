"""Forward sensitivities, integrated with the state in one solve.

The sensitivity equations ``S' = f_x S + f_p`` of every parameter in ``wrt`` are integrated
together with the state (the paper's automatic differentiation, section 2.4). The parameters
enter as complex-step directions (``p + i eps e_j``, Squire & Trapp 1998; Martins et al. 2003):
the backend evaluates ``f_x S + f_p`` either by the generated forward-mode code of the traced
model (compiled backend, ``Solver.tangents="symbolic"``) or as ``Im f(x + i eps S, p + i eps
e_j) / eps``, exact to rounding for complex-analytic right-hand sides, with no subtractive
cancellation, all ``h`` directions of all ``B`` designs one batched complex evaluation of the
unchanged model. We use it rather than ``torch.func.jvp`` because it costs the same eager op
count as the primal right-hand side, where jvp+vmap costs ~15x. Sensitivities are part of the
solver's error control (unless ``Solver.control_tangents`` is off), so the gradient is as
accurate as the state.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch

from tsopt.integrate.backends import AbstractBackend
from tsopt.integrate.ode import COMPLEX_STEP, Task
from tsopt.integrate.sensitivities.base import AbstractGradientMethod, Problem, Solution


def complex_directions(values, names: Sequence[str], B: int, device) -> dict[str, torch.Tensor]:
    """Parameter values for ``B * h`` complex-step members: member ``(b, j)`` is design ``b``
    with ``i * COMPLEX_STEP`` added to ``names[j]``; the others repeated per direction."""
    h = len(names)
    eye = torch.eye(h, dtype=torch.float64, device=device)
    vc = {}
    for name, v in values.items():
        v = v.detach()
        if name in names:
            base = v.expand(B).unsqueeze(1).expand(B, h)
            vc[name] = torch.complex(base, COMPLEX_STEP * eye[names.index(name)].expand(B, h)).reshape(B * h)
        elif v.ndim == 1:
            vc[name] = v.repeat_interleave(h)
        else:
            vc[name] = v
    return vc


class ForwardSensitivity(AbstractGradientMethod):
    """Forward sensitivities of psi and the state with respect to the parameters ``wrt``.

    Args:
        wrt: design parameter names; empty: every parameter whose value requires grad (the free
            parameters of a :class:`~tsopt.params.DesignSpace`).
    """

    name = "forward"
    kind = "forward"

    def __init__(self, wrt: Sequence[str] = ()) -> None:
        self.wrt = list(wrt)

    def names(self, system, values) -> list[str]:
        """The directions of a solve of ``values``, checked against the system's design parameters."""
        wrt = self.wrt or [k for k, v in values.items() if v.requires_grad]
        design = sorted(set(values) - set(system.constant_names()))
        unknown = set(wrt) - set(design)
        if not wrt or unknown:
            raise ValueError(f"wrt={wrt}: give design parameter names from {design}")
        return wrt

    def solve(self, problem: Problem, backend: AbstractBackend) -> Solution:
        system, criterion, values, B, t = problem.system, problem.criterion, problem.values, problem.batch, problem.t
        wrt = self.names(system, values)
        n, nf = system.n_state, criterion.n_integrands
        t_end = float(system.t_end)
        ref = next(iter(values.values()))
        h = len(wrt)
        pc = system.prepare(complex_directions(values, wrt, B, ref.device))
        x0c = system.initial_state(pc).expand(B * h, n).reshape(B, h, n)
        if not x0c.is_complex():  # the start does not depend on any parameter in wrt
            x0c = x0c.to(torch.complex128)
        x0 = x0c[:, 0].real
        S0 = (x0c.imag / COMPLEX_STEP).reshape(B, h * n)
        s0 = torch.cat([x0, x0.new_zeros(B, nf), S0, x0.new_zeros(B, h * nf)], dim=-1)
        p_real = {k: (v.real if v.is_complex() else v) for k, v in pc.items()}
        task = Task(system, criterion, s0, t, pc, p_real, problem.budget, problem.counter, kind="forward", h=h)
        outcome = backend.solve(task)
        sol = outcome.out
        x = sol[..., :n]
        q = sol[..., n : n + nf]
        S = sol[..., n + nf : n + nf + h * n].reshape(len(t), B, h, n)
        Sq = sol[..., n + nf + h * n :].reshape(len(t), B, h, nf)
        zc = torch.complex(x[-1].unsqueeze(1).expand(B, h, n), COMPLEX_STEP * S[-1]).reshape(B * h, n)
        qc = torch.complex(q[-1].unsqueeze(1).expand(B, h, nf), COMPLEX_STEP * Sq[-1]).reshape(B * h, nf)
        psic = torch.as_tensor(criterion(t_end, zc, qc, pc)).to(torch.complex128).expand(B * h).reshape(B, h)
        psi = psic[:, 0].real.clone()
        dpsi = {name: psic[:, j].imag / COMPLEX_STEP for j, name in enumerate(wrt)}
        dx = {name: S[:, :, j] for j, name in enumerate(wrt)}
        return Solution(t=t, x=x, q=q, psi=psi, params=p_real, reasons=outcome.reasons,
                        path=dataclasses.replace(outcome.path, gradient=self.name), dpsi=dpsi, dx=dx,
                        stats=outcome.stats)
