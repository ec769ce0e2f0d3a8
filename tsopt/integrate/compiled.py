"""The compiled backend: scipy's DOP853, per batch member, compiled with numba.

Why our own integrator loop: scipy's ``solve_ivp`` runs its step loop in Python (~40 us per
step at any problem size) and treats a batch as one big system, so the stiffest member sets
every member's step and the error norm averaged over the batch lets single members' accuracy
slip (issue 9). No maintained library gives a compiled explicit Runge-Kutta solver with a
solo step sequence per member that numba code can call (numbalsoda does not build here,
numbakit-ode fails on current numba; torchode runs in eager torch, whose per-op dispatch is
the cost we are removing). So this module ports scipy's DOP853 step, error norm, initial step
selection and dense output line by line (scipy/integrate/_ivp/rk.py, common.py), with scipy's
own coefficient tables, and runs it once per member with that member's own step sequence: each
member is exactly as accurate as a solo scipy solve (tested to agree with scipy's DOP853 to
rounding) and the batch is a loop over members (``prange`` over the cores).

The right-hand side is the model's own, traced into scalar code by :mod:`tsopt.integrate.trace`.
Forward sensitivities integrate ``[x, q, S, S_q]``; their right-hand side is the traced model's
forward-mode derivative code (``jvp``: the values once, then every direction's tangent in real
arithmetic, sharing the values' subexpressions), or the complex step of ``ext`` (one complex
evaluation per direction) where :data:`TANGENTS` says so or a model uses an op without a
derivative rule. Both are exact derivatives of the same discrete scheme; on the 20-bead tether
one evaluation with two directions costs 2.5 us by ``jvp``, 8.9 us by the complex step, 0.55 us
for the values alone.

The error norm controls the first ``ne`` components: all of them (``Solver.control_tangents``,
the default, as scipy and CVODES' ``errconS = True`` do), or the values ``[x, q]`` only, so that
forward sensitivities take the values solve's steps (``errconS = False``). The latter saves the
20-bead tether 31 % of its evaluations over 800 s and makes the directions separable: a member
whose directions are solved in groups (:func:`direction_groups`, one thread each where a batch
leaves threads idle) gives the same values and tangents bit for bit. Members of one direction
each run ``dual``, the same forward-mode statements emitted in one pass (each tangent right after
its value, :func:`tsopt.integrate.trace._dual_source`), which keeps fewer values live than
``jvp``'s values-then-tangent-loop layout; its output is ``jvp``'s bit for bit.

Budgets (issue 10): every member has a step budget (``max_steps``) and the solver's minimum
step (10 ulp of t); a non-finite start or right-hand side, a step too small, or a spent budget
ends that member with a status, never a hang or an exception.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

from tsopt.integrate.trace import TracedModel

#: member status codes (as in _dop853_kernel) and their reasons
OK, INVALID, TOO_SMALL, BUDGET, NONFINITE, WALL = 0, 1, 2, 3, 4, 5
REASONS = {
    TOO_SMALL: "DOP853: required step size is less than spacing between numbers",
    BUDGET: "DOP853: step budget spent (solver.max_steps={max_steps})",
    NONFINITE: "non-finite initial state or right-hand side at the start",
    WALL: "DOP853: wall-time budget spent (solver.max_wall_s={max_wall_s})",
}
#: how the forward-sensitivity kernels evaluate the tangents: "symbolic" (the generated
#: ``jvp``) or "complex" (the complex step of ``ext``, the reference the tests hold ``jvp`` to)
TANGENTS = "symbolic"
#: solve the tangent directions of a batch smaller than numba's thread count in groups, one
#: thread each (:func:`direction_groups`); False: one solve per member on one thread
SPLIT_DIRECTIONS = True
_TEMPLATE = Path(__file__).with_name("_dop853_kernel.py")
_CACHE: dict[tuple, tuple] = {}
_LOCK = threading.Lock()


def cache_dir() -> Path:
    """Where generated kernel modules and numba's machine-code cache live:
    ``$TSOPT_KERNEL_CACHE``, else ``$XDG_CACHE_HOME/tsopt/kernels`` (``~/.cache/...``)."""
    env = os.environ.get("TSOPT_KERNEL_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "tsopt" / "kernels"


def _writable(directory: Path) -> Path:
    """``directory``, created; a per-user temporary one where it cannot be written (a
    read-only home on a cluster node): the kernels then compile once per machine and boot."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        probe = directory / f".probe-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
        return directory
    except OSError:
        fallback = Path(tempfile.gettempdir()) / f"tsopt-kernels-{os.getuid()}"
        fallback.mkdir(parents=True, exist_ok=True)
        return fallback


@functools.cache
def _template() -> str:
    return _TEMPLATE.read_text()


def _mode(traced: TracedModel, forward: bool) -> str:
    if not forward:
        return "values"
    if TANGENTS not in ("symbolic", "complex"):
        raise ValueError(f"tsopt.integrate.compiled.TANGENTS={TANGENTS!r}: use 'symbolic' or 'complex'")
    return "symbolic" if TANGENTS == "symbolic" and traced.jvp_source is not None else "complex"


def _module_source(traced: TracedModel, mode: str) -> str:
    """The kernel module: the template bound to ``f = ext`` (values), ``f = fwd`` (complex
    step) or ``f = jvp`` (the traced model's forward-mode code, appended to its source). The
    values and complex-step modules read as before ``jvp`` existed, so their disk caches stay."""
    binding = {"values": "f = ext", "complex": "f = fwd", "symbolic": "f = jvp", "dual": "f = dual"}[mode]
    header = f"forward={mode != 'values'}"
    jvp = ""
    if mode == "symbolic":
        header += " tangents=symbolic"
        # numpy's error model: a tangent's 1 / sqrt(0) is inf, not an exception in the batch loop
        jvp = f"\n\n{traced.jvp_source}\n\n\njvp = numba.njit(cache=True, error_model='numpy')(jvp)\n"
    elif mode == "dual":  # one direction per member, in one pass (trace._dual_source)
        header += " tangents=dual"
        jvp = f"\n\n{traced.dual_source}\n\n\ndual = numba.njit(cache=True, error_model='numpy')(dual)\n"
    template = _template()
    return (
        f"# generated by tsopt.integrate.compiled: {traced.digest} {header}\n"
        f"import numba\n{traced.source}{jvp}\n\nN = {traced.n}\nNF = {traced.nf}\n"
        "ext = numba.njit(cache=True)(ext)\nvalid = numba.njit(cache=True)(valid)\n\n"
        f"{template}\n\n{binding}\n"
    )


def tangent_rows(P):
    """The complex-step parameter rows ``(B, h, n_p)`` of the forward path as ``jvp`` reads
    them: ``(B, 1 + h, n_p)`` real, the values then the tangent of each direction."""
    from tsopt.integrate.forward import COMPLEX_STEP  # forward imports this module

    out = np.empty((P.shape[0], 1 + P.shape[1], P.shape[2]))
    out[:, 0] = P[:, 0].real
    out[:, 1:] = P.imag / COMPLEX_STEP
    return out


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)  # concurrent jobs write the same text: any winner is right


def _solve_symbolic(solve_batch, Y0, P, *rest):
    return solve_batch(Y0, tangent_rows(P), *rest)


def import_generated(source: str, prefix: str):
    """Import generated kernel ``source`` as the module ``prefix`` + its digest, written to the
    kernel cache first where it is not there yet (numba's disk cache finds its machine code by
    that module name, so a later process compiles nothing). Callers hold their own lock."""
    name = prefix + hashlib.sha1(source.encode()).hexdigest()[:16]
    path = _writable(cache_dir()) / f"{name}.py"
    if not path.exists() or path.read_text() != source:
        _write_atomic(path, source)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # numba's cache looks the module up by name
    spec.loader.exec_module(module)
    return module


def _load(traced: TracedModel, mode: str):
    """``(module, solve_batch)`` of ``traced`` in ``mode`` ("values", "complex", "symbolic"):
    the generated module written to the kernel cache and imported, once per process."""
    key = (traced.digest, mode)
    with _LOCK:
        if key not in _CACHE:
            module = import_generated(_module_source(traced, mode), "tsopt_kernel_")
            solve = module.solve_batch
            if mode in ("symbolic", "dual"):  # jvp / dual read real parameter rows and their tangents
                solve = functools.partial(_solve_symbolic, module.solve_batch)
            _CACHE[key] = (module, solve)
        return _CACHE[key]


def direction_groups(B: int, h: int, threads: int | None = None) -> int:
    """How many groups the ``h`` tangent directions of ``B`` members are solved in.

    Where the error norm controls the values only (``Solver.control_tangents`` False), a member's steps do not
    depend on which directions ride along: a member solved once per group of directions
    gives bit for bit the values and the tangents of one solve with all of them. Where a
    batch leaves threads idle (one L-BFGS-B design on 2 cores), each group runs on its own
    thread: the values are computed once per group (more CPU), the wall time falls to about
    the cost of the largest group. 1 where the batch already fills the threads."""
    threads = numba_threads() if threads is None else threads
    if not SPLIT_DIRECTIONS or h < 2 or B >= threads:
        return 1
    return min(h, max(1, threads // B))


def numba_threads() -> int:
    import numba  # noqa: PLC0415 - numba's import costs ~0.3 s; only the compiled path needs it

    return int(numba.get_num_threads())


def split_directions(Y0: np.ndarray, P: np.ndarray, n: int, nf: int, groups: int):
    """``(Y0, P)`` of ``B`` members with ``h`` directions (``[x, q, S, S_q]`` rows, ``(B, h,
    n_p)`` parameter rows) as ``B * groups`` members of ``c = ceil(h / groups)`` directions
    each, member ``b`` first; a last group short of ``c`` is padded with zero directions."""
    B, h = P.shape[0], P.shape[1]
    c = -(-h // groups)
    m1 = n + nf
    S = np.zeros((B, groups * c, n))
    Sq = np.zeros((B, groups * c, nf))
    S[:, :h] = Y0[:, m1 : m1 + h * n].reshape(B, h, n)
    Sq[:, :h] = Y0[:, m1 + h * n :].reshape(B, h, nf)
    Pp = np.empty((B, groups * c, P.shape[2]), dtype=P.dtype)
    Pp[:, :h] = P
    Pp[:, h:] = P[:, :1].real  # zero tangent
    Ys = np.concatenate([
        np.repeat(Y0[:, None, :m1], groups, axis=1),
        S.reshape(B, groups, c * n),
        Sq.reshape(B, groups, c * nf),
    ], axis=2)
    return np.ascontiguousarray(Ys.reshape(B * groups, -1)), np.ascontiguousarray(Pp.reshape(B * groups, c, -1))


def join_directions(out: np.ndarray, status: np.ndarray, B: int, h: int, n: int, nf: int, groups: int):
    """The outputs ``(B * groups, T, m)`` of :func:`split_directions`' members as ``(B, T,
    m1 + h (n + nf))`` rows of ``B`` members, and one status per member (its first failure)."""
    c = -(-h // groups)
    m1 = n + nf
    T = out.shape[1]
    o = out.reshape(B, groups, T, -1)
    S = o[..., m1 : m1 + c * n].reshape(B, groups, T, c, n).transpose(0, 2, 1, 3, 4).reshape(B, T, groups * c, n)
    Sq = o[..., m1 + c * n :].reshape(B, groups, T, c, nf).transpose(0, 2, 1, 3, 4).reshape(B, T, groups * c, nf)
    joined = np.concatenate([o[:, 0, :, :m1], S[:, :, :h].reshape(B, T, h * n), Sq[:, :, :h].reshape(B, T, h * nf)],
                            axis=2)
    st = status.reshape(B, groups)
    first = np.where((st != OK).any(axis=1), st[np.arange(B), np.argmax(st != OK, axis=1)], OK)
    return joined, first


def functions(traced: TracedModel):
    """The compiled module of ``traced`` whose ``ext``, ``valid`` and ``jvp`` (where every op has
    a derivative rule, else None) other integrators call (:mod:`tsopt.integrate.stiff`)."""
    with _LOCK:
        mode = _mode(traced, True)
    if mode != "symbolic":
        raise ValueError("the implicit methods need the generated forward-mode code (an op of this model has no derivative rule)")
    return _load(traced, mode)[0]


def kernels(traced: TracedModel, forward: bool, one_direction: bool = False):
    """The compiled batch solver ``solve_batch(Y0, P, PV, t_eval, rtol, atol, max_steps, deadline, ne)`` of
    a traced model: values (``forward=False``) or forward sensitivities (``P`` the ``(B, h, n_p)``
    complex-step parameter rows, tangents as :data:`TANGENTS` says). Compiled once per
    model and machine (numba's disk cache), loaded once per process: a later call with the
    same trace costs one dictionary look-up (it runs once per simulation)."""
    with _LOCK:  # the first jvp_source adds the chain-rule factors to the trace's graph
        mode = _mode(traced, forward)
        if one_direction and mode == "symbolic" and traced.dual_source is not None:
            mode = "dual"  # members of one direction each: the one-pass tangents, bit for bit jvp's
    return _load(traced, mode)[1]
