"""The integration backends, one object each, and :func:`resolve`, which picks one per solve.

- ``numba``: the model's right-hand side traced into scalar code and compiled
  (:class:`NumbaDOP853`: scipy's DOP853 ported, each member with its own steps;
  :class:`NumbaImplicit`: scipy's Radau/BDF on the compiled right-hand side and Jacobian);
- ``scipy``: ``solve_ivp`` on the numpy right-hand side (:class:`ScipyBackend`);
- ``torchdiffeq``: torch, for autograd, the adjoint and the GPU (:class:`TorchdiffeqBackend`;
  :class:`TorchCompiledBackend` with ``Solver.compile``).

``Solver.backend="auto"`` is the compiled backend where the method has a compiled kernel and the
model traces, else scipy; the choice and its reason are in the solve's
:class:`~tsopt.integrate.ode.SolvePath`.
"""

from __future__ import annotations

import logging
import weakref
from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

from tsopt.integrate.backends.base import AbstractBackend
from tsopt.integrate.backends.numba import IMPLICIT_METHODS, NumbaDOP853, NumbaImplicit
from tsopt.integrate.backends.scipy_ivp import ScipyBackend
from tsopt.integrate.backends.torch_ode import TorchCompiledBackend, TorchdiffeqBackend
from tsopt.integrate.solver import NUMBA_METHODS, Solver
from tsopt.integrate.trace import TracedModel, TraceError, trace

log = logging.getLogger("tsopt")

__all__ = [
    "AbstractBackend", "NumbaDOP853", "NumbaImplicit", "ScipyBackend", "TorchCompiledBackend", "TorchdiffeqBackend",
    "TraceError", "resolve", "traced",
]


def _constant(v):
    """A hashable, exact image of a constant (None: not a constant a trace could bake in)."""
    if isinstance(v, (bool, int, float, str, type(None))):
        return v
    if isinstance(v, np.ndarray):
        return (v.dtype.str, v.shape, v.tobytes())
    if isinstance(v, torch.Tensor):
        return None if isinstance(v, nn.Parameter) else (str(v.dtype), tuple(v.shape), v.detach().cpu().numpy().tobytes())
    if isinstance(v, dict):  # item by item: repr() of tensors costs ~3 ms each and truncates arrays
        return tuple((k, _constant(x)) for k, x in v.items())
    if isinstance(v, (list, tuple)):
        return tuple(_constant(x) for x in v)
    return None


#: nn.Module's own bookkeeping (parameter, buffer and submodule dicts, hooks): what a trace reads of
#: it the fingerprint covers otherwise (buffers by name, submodules one by one; parameters and hooks
#: are no constants), so it is skipped: ~2.5x cheaper, the same fingerprint otherwise
_MODULE_INTERNALS = frozenset(vars(nn.Module())) - {"training"}


def _fingerprint(module) -> tuple:
    """What a trace may bake into the code: the plain attributes (numbers, strings, containers of
    them and arrays) and buffers of the module and its submodules. A changed attribute is a new
    trace (~1 ms); the compiled kernel is keyed by the traced source, so a constant the model
    reads from its prepared parameters compiles nothing new."""
    items: list = [type(module).__qualname__]
    for name, sub in module.named_modules():
        for k, v in vars(sub).items():
            if k in _MODULE_INTERNALS:
                continue
            c = _constant(v)
            if c is not None:
                items.append((name, k, c))
    for k, v in module.named_buffers():
        items.append(("buffer", k, _constant(v)))
    return tuple(items)


_TRACES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def constant_keys(system, values: Mapping[str, torch.Tensor]) -> frozenset:
    """The prepared parameters no design parameter moves (their trace leaves carry no tangent):
    :meth:`~tsopt.dynamics.base.AbstractSystem.prepare` run on the design parameters as autograd
    leaves, the model's constants as plain tensors; whatever comes out without a graph."""
    constants = set(system.constant_names())
    probe = {}
    for k, v in values.items():
        v = v.detach()
        v = v.real if v.is_complex() else v
        probe[k] = v if k in constants else v.clone().requires_grad_(True)
    with torch.enable_grad():
        pp = system.prepare(probe)
    return frozenset(k for k, v in pp.items() if isinstance(v, torch.Tensor) and not v.requires_grad)


def traced(system, criterion, values: Mapping[str, torch.Tensor], p: Mapping[str, torch.Tensor]) -> TracedModel:
    """:func:`~tsopt.integrate.trace.trace`, memoized per system, criterion, parameter names and
    the attributes a trace may read (a trace costs ~0.7 ms, as much as a 10 s pendulum solve); a
    failed trace is memoized too.

    Raises:
        TraceError: the model does not trace (the reason says what stopped it).
    """
    key = (_fingerprint(criterion), tuple(p), _fingerprint(system))
    per_system = _TRACES.setdefault(system, {})
    if key not in per_system:
        try:
            per_system[key] = trace(system, criterion, p, constant_keys(system, values))
        except TraceError as err:
            per_system[key] = err
    hit = per_system[key]
    if isinstance(hit, TraceError):
        raise hit
    return hit


def resolve(solver: Solver, system, criterion, values: Mapping[str, torch.Tensor], p: Mapping[str, torch.Tensor],
            kind: str = "values", autograd: str | None = None) -> AbstractBackend:
    """The backend object a solve runs on.

    Args:
        solver: the settings. system, criterion: the model and its bound criterion.
        values: the parameter values of the solve (design parameters and constants).
        p: the prepared parameters (what the right-hand side reads).
        kind: the task: ``"values"``, ``"forward"`` or ``"second_order"``.
        autograd: ``None``, ``"backprop"`` or ``"adjoint"`` (torch backends only).

    Raises:
        ValueError: for a combination that cannot run as asked (one line naming the setting),
            or ``solver.backend="numba"`` with a model that does not trace.
    """
    if solver.backend == "torchdiffeq":
        if solver.compile:
            if kind != "values" or autograd == "adjoint":
                what = "sensitivity=adjoint" if autograd == "adjoint" else f"{kind} tangents"
                raise ValueError(
                    f"solver.compile=true compiles the steps of values and sensitivity=backprop; {what} would run on "
                    "eager torchdiffeq instead: set solver.compile=false, or use sensitivity=backprop"
                )
            return TorchCompiledBackend(solver)
        return TorchdiffeqBackend(solver)
    if autograd is not None:
        raise ValueError(f"sensitivity={autograd} differentiates through the integrator and needs "
                         f"solver.backend='torchdiffeq' (got '{solver.backend}')")
    if solver.backend == "scipy":
        return ScipyBackend(solver, _traced_or_none(system, criterion, values, p) if kind == "second_order" else None)
    if solver.backend == "auto" and solver.method not in NUMBA_METHODS:
        note = f"method {solver.method} has no compiled kernel"
        return ScipyBackend(solver, _traced_or_none(system, criterion, values, p) if kind == "second_order" else None,
                            note=note)
    try:
        tm = traced(system, criterion, values, p)
    except TraceError as err:
        if solver.backend == "numba":
            raise ValueError(
                f"solver.backend='numba': the right-hand side of {type(system).__name__} cannot be "
                f"compiled ({err}); use solver.backend=scipy or auto"
            ) from None
        note = f"the model does not trace ({err})"
        log.debug("solve on scipy: %s", note)
        return ScipyBackend(solver, note=note)
    if solver.method == "DOP853":
        return NumbaDOP853(solver, tm)
    if solver.method in IMPLICIT_METHODS and kind == "second_order":
        return ScipyBackend(solver, tm, note=f"second-order tangents with {solver.method}: scipy on the generated code")
    return NumbaImplicit(solver, tm)


def _traced_or_none(system, criterion, values, p) -> TracedModel | None:
    try:
        return traced(system, criterion, values, p)
    except TraceError:
        return None
