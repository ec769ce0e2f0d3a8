"""Forward sensitivities by the complex step, integrated with the state in one solve.

The sensitivity equations ``S' = f_x S + f_p`` of every parameter in ``wrt`` are integrated
together with the state (the paper's automatic differentiation, section 2.4). ``f_x S + f_p`` is
evaluated by the complex step ``Im f(x + i eps S, p + i eps e_j) / eps`` (Squire & Trapp 1998;
Martins et al. 2003): exact to rounding for complex-analytic right-hand sides, with no
subtractive cancellation, and all ``h`` directions of all ``B`` designs are one batched complex
evaluation of the unchanged model. We use it rather than ``torch.func.jvp`` because it costs the
same eager op count as the primal right-hand side, where jvp+vmap costs ~15x (issue 2's
measurement). Sensitivities are part of the solver's error control, so the gradient is as
accurate as the state. Works with both backends.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from tsopt.dynamics.base import namespace
from tsopt.integrate.backends import choose_backend, freeze, integrate, solve_compiled, to_numpy
from tsopt.integrate.methods import AbstractGradientMethod, Solution

#: Complex-step size. Any value far below sqrt(machine eps) gives derivatives exact to rounding;
#: 1e-20 keeps eps * S far from underflow for sensitivities up to 1e280.
COMPLEX_STEP = 1e-20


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


class _ExtendedForward(nn.Module):
    """``[x, q, S, S_q]'`` with the tangents by one batched complex-step evaluation."""

    def __init__(self, system, criterion, pc, p_real, n, nf, h, counter):
        super().__init__()
        self.system, self.criterion = system, criterion
        self.pc, self.p_real = pc, p_real
        self.n, self.nf, self.h, self.counter = n, nf, h, counter

    def forward(self, t, s):
        self.counter[0] += 1
        xp = namespace(s)
        n, nf, h = self.n, self.nf, self.h
        B = s.shape[0]
        x = s[:, :n]
        S = s[:, n + nf : n + nf + h * n].reshape(B, h, n)
        z = (x[:, None, :] + (1j * COMPLEX_STEP) * S).reshape(B * h, n)
        f = self.system.rhs(t, z, self.pc)
        g = xp.concatenate([f, self.criterion.integrand(t, z, f, self.pc)], axis=-1)
        g = g.reshape(B, h, n + nf)
        tangent = g.imag / COMPLEX_STEP
        out = xp.concatenate(
            [g[:, 0].real, tangent[..., :n].reshape(B, h * n), tangent[..., n:].reshape(B, h * nf)],
            axis=-1,
        )
        return freeze(xp, out, self.system.valid(x, self.p_real))


class ForwardSensitivity(AbstractGradientMethod):
    """Forward sensitivities of psi and the state with respect to the parameters ``wrt``.

    Args:
        wrt: parameter names; empty: every parameter whose value requires grad (the free
            parameters of a :class:`~tsopt.params.DesignSpace`).
    """

    name = "forward"

    def __init__(self, wrt: Sequence[str] = ()) -> None:
        self.wrt = list(wrt)

    def solve(self, system, criterion, values, B, t, t_given, solver, counter):
        wrt = self.wrt or [k for k, v in values.items() if v.requires_grad]
        unknown = set(wrt) - set(values)
        if not wrt or unknown:
            raise ValueError(f"wrt={wrt}: give design parameter names from {sorted(values)}")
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
        backend, traced = choose_backend(solver, system, criterion, pc)
        member_reasons = None
        if backend == "numba":
            P = traced.pack(pc, B * h).to(torch.complex128).reshape(B, h, -1)
            PV = traced.pack(p_real, B * h).reshape(B, h, -1)[:, 0]
            sol, member_reasons = solve_compiled(traced, True, s0, P, PV, t, solver, counter)
            reason = ""
        else:
            conv = to_numpy if backend == "scipy" else dict  # the scipy hot loop runs in numpy
            func = _ExtendedForward(system, criterion, conv(pc), conv(p_real), n, nf, h, counter)
            sol, reason = integrate(func, s0, t, solver, None, backend=backend)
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
        return Solution(t=t, x=x, q=q, psi=psi, params=p_real, reason=reason, dpsi=dpsi, dx=dx,
                        member_reasons=member_reasons)
