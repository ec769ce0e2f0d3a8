"""Gradients on a long horizon: the gradient methods of ``tsopt.simulate`` compared on the
tethered satellite system's longitudinal optimization (issue 11, section 3).

The problem is the Table 2 study (``conf/system/tss_longitudinal.yaml``): n = 20 beads, the
winch law F_act = k1 l + k2 l' with the gains in Table 2's units (k1 / c_1, k2 / d_1), the
energy criterion (30)-(31), at Table 2's start design (k1, k2) = (0, 10). For each horizon
(default 200 s, 800 s and one orbit, 2 pi / W = 5554 s) and each method it prints one row
of a markdown table (``--json`` writes the same as JSON):

- d psi / d k1 and d psi / d k2;
- the relative disagreement (max over k1, k2 of |g - g_ref| / |g_ref|) with two yardsticks,
  both on the compiled DOP853 at the tight tolerance rtol 1e-12 / atol 1e-10: central finite
  differences with a Richardson step search ("fd ref": a halving sequence of steps, the
  extrapolation (4 D(h/2) - D(h)) / 3 where three successive extrapolations agree best; that
  agreement is printed as its error estimate), and forward sensitivities;
- the wall time as a ratio to one values-only simulation on the same backend in the same run
  (compiled rows: after a warm-up call that loads the kernel, ``--repeats`` rounds of one
  values-only solve and one call of the method, interleaved in the row's own child, ratio of
  the medians; torchdiffeq rows: one call each, over the torchdiffeq values row's one call,
  they take minutes), and the right-hand-side evaluations (of the forward pass);
- the peak memory: ``ru_maxrss`` at the end of a forked child process that runs just that
  method, minus that of a child that only builds the model (so one method's memory cannot
  hide another's).

The methods, all at rtol 1e-10 / atol 1e-8 (the values-only rows are the time denominators):

- ``forward``: forward sensitivities on the compiled DOP853 (``sensitivity="forward"``), the
  tangents by the generated forward-mode code (``Solver.tangents="symbolic"``, the default);
- ``forward-free``: the same with ``Solver(control_tangents=False)``: the error norm on the values
  only, the tangents on the values' steps, the two directions on the two cores;
- ``forward-complex``: the same as ``forward`` with ``Solver.tangents="complex"`` (the complex step);
- ``fd``: the library's central differences, ``value_and_grad(method="fd")`` with its default
  ``fd_step`` (1e-6 in the scaled coordinates: 1.05e-5 in k1, 1e-3 in k2), compiled;
- ``adjoint``: ``torchdiffeq.odeint_adjoint``, dopri8, on an output grid of spacing
  ``--adjoint-dt`` (default: ln(10) / lambda, lambda the fastest decay rate of the linearized
  model, so that a state error grows at most 10x over one grid interval of the backward
  re-integration; 0.13 s for n = 20);
- ``backprop``: autograd through torchdiffeq's dopri8.

Two guards keep the default run on a 2-core, 24 GiB machine: backprop keeps every
right-hand-side evaluation's graph (0.45 MB each at n = 20, measured), so a backprop run whose
predicted peak (the growth per evaluation measured at the ``--short`` horizons times the
predicted evaluations) exceeds ``--max-memory-gb`` (default half the memory available at the
start) is refused with the prediction instead of run; a torchdiffeq row whose predicted time
(its time at a shorter horizon of this run, scaled by the compiled values solve's evaluation
counts at the two horizons) exceeds ``--max-torch-s`` is not run either. Such rows are marked
"not run", with their measured cost per simulated second and their extrapolated time or memory
(and a time ratio from extrapolated times), marked as extrapolated.

Two diagnostics follow the table: backprop's memory growth per evaluation (two runs at the
``--short`` horizons) and the adjoint's error against its output grid at the longer ``--short``
horizon T2 (the spacings of ``--adjoint-study``, one >= T2 being the two-point grid [0, T2] that
``simulate(..., t_eval=[0, T], sensitivity="adjoint")`` uses; the finest one also with
torchdiffeq's dense-output interpolation, ``step_t=None``; a run still going after
``--study-timeout`` s is stopped and reported as not finished), which shows where the adjoint's
error comes from.

Usage:
    PYTHONPATH=. python experiments/benchmarks/tss_gradients.py        # ~30 min here (28.5 min at load 3-4)
    PYTHONPATH=. python experiments/benchmarks/tss_gradients.py [--horizons 200 800 orbit]
        [--methods forward forward-free forward-complex fd adjoint backprop] [--n 20] [--repeats 5] [--json PATH]
        [--short 10 20] [--adjoint-study 20 1 0.5 0.25 0.1] [--study-timeout 240] [--adjoint-dt S]
        [--max-memory-gb G] [--max-torch-s 300]
    PYTHONPATH=. python experiments/benchmarks/tss_gradients.py --n 3 --horizons 10 --short 1 2 \\
        --adjoint-study 0.5 --repeats 1                                    # smoke run, ~30 s
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing
import os
import resource
import statistics
import time
import traceback
from pathlib import Path

import numpy as np
import torch

from tsopt.integrate import Solver, simulate
from tsopt.optim.gradients import full_params, value_and_grad
from tsopt.params import DesignSpace
from tsopt.studies.tracking.records import source_digest
from tsopt.systems.tss import TetheredSatelliteSystem, linearize
from tsopt.systems.tss.criteria import TSSEnergyCriterion

METHODS = ("forward", "forward-free", "forward-complex", "fd", "adjoint", "backprop")
NAMES = ("k1", "k2")
RTOL, ATOL = 1e-10, 1e-8
COMPILED = Solver("auto", "DOP853", RTOL, ATOL)
COMPILED_COMPLEX = dataclasses.replace(COMPILED, tangents="complex")
#: the values-only error norm: the tangents ride on the values' steps, directions over idle threads
COMPILED_FREE = Solver("auto", "DOP853", RTOL, ATOL, control_tangents=False)
TIGHT = Solver("auto", "DOP853", 1e-12, 1e-10)
TORCH_METHOD = "dopri8"
#: backprop's memory per right-hand-side evaluation at n = 20 (issue 11), scaled with the state
#: size: the guard's prior where this run has not measured it
PRIOR_MB_PER_EVAL_N20, N_STATE_N20 = 0.35, 150
#: the fd reference's steps: FD_H0 x (upper - lower), halved FD_LEVELS - 1 times
FD_H0, FD_LEVELS = 1.6e-3, 12
#: a backward grid interval may amplify a state error by at most this factor (--adjoint-dt)
ADJOINT_AMPLIFICATION = 10.0
ROOT = Path(__file__).resolve().parents[2]


# -- the problem ------------------------------------------------------------------------------
def build(n: int, t_end: float):
    """The Table 2 study's model (conf/system/tss_longitudinal.yaml), its criterion and the
    controller design space (k1, k2 free)."""
    system = TetheredSatelliteSystem(
        n=n, L_T=20e3, rho_T=0.3e-3, M_P=170.0, EA=31548.6, D=2500.0, control="longitudinal",
        k1={"value": 0.0, "lower": -0.5, "upper": 10.0}, k2={"value": 10.0, "lower": 0.0, "upper": 1000.0},
        normalized_gains=True, winch_reference="equilibrium", in_plane_deg=40.0, longitudinal_m=5.0, t_end=t_end,
    )
    space = DesignSpace.for_concept(system, "controller")
    assert tuple(space.names) == NAMES, space.names
    return system, TSSEnergyCriterion(), space


def orbit_period() -> float:
    return 2.0 * math.pi / build(3, 1.0)[0].W


def torch_solver(**kw) -> Solver:
    return Solver("torchdiffeq", TORCH_METHOD, RTOL, ATOL, **kw)


def adjoint_dt_default(n: int) -> tuple[float, float]:
    """``(dt, lambda)``: ln(ADJOINT_AMPLIFICATION) / lambda, lambda = the fastest decay rate
    (max -Re of the eigenvalues) of the model linearized at its equilibrium. Backward in time a
    state error grows like exp(lambda t); odeint_adjoint re-integrates the state backwards
    between output points, so their spacing bounds that growth."""
    system, _, _ = build(n, 1.0)
    J, *_ = linearize(system)
    lam = float(np.max(-np.linalg.eigvals(J).real))
    return math.log(ADJOINT_AMPLIFICATION) / lam, lam


def adjoint_grid(t_end: float, dt: float) -> int:
    return max(2, int(math.ceil(t_end / dt - 1e-9)) + 1)


def rel_err(g, ref) -> float:
    g, ref = np.asarray(g, dtype=float), np.asarray(ref, dtype=float)
    return float(np.max(np.abs(g - ref) / np.abs(ref)))


# -- one measurement, in a forked child -------------------------------------------------------
def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


class _Counting:
    """Counts the model's right-hand-side calls (forward and backward passes on torchdiffeq)."""

    def __init__(self, rhs):
        self.rhs, self.calls = rhs, 0

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return self.rhs(*args, **kwargs)


def measure(kind: str, n: int, t_end: float, repeats: int = 1, adjoint_dt: float = 0.1, options: dict | None = None):
    """Run one measurement ``kind`` and return a dict: gradient (d psi / d (k1, k2) in Table
    2's units), psi, wall times, right-hand-side evaluations, ``maxrss_mb``.

    kinds: ``baseline`` (build only), ``warmup`` (compile or load the kernels), ``values-compiled``,
    ``values-torch``, the METHODS, and ``reference`` (the two tight yardsticks)."""
    torch.set_num_threads(1)
    system, criterion, space = build(n, t_end)
    u = space.start()
    scale = space.scale()
    out: dict = {"kind": kind, "t_end": t_end}
    if kind == "baseline":
        out["maxrss_mb"] = _maxrss_mb()
        return out
    if kind == "warmup":  # compile (or load) every compiled kernel once, so no row's memory is a compile's
        t0 = time.perf_counter()
        simulate(system, criterion, solver=COMPILED)
        simulate(system, criterion, solver=COMPILED, sensitivity="forward", wrt=list(NAMES))
        simulate(system, criterion, solver=COMPILED_COMPLEX, sensitivity="forward", wrt=list(NAMES))
        out["time_s"] = time.perf_counter() - t0
        return out
    if kind == "reference":
        return {**out, **_references(system, criterion, space, u, t_end)}
    torch_row = kind in ("values-torch", "adjoint", "backprop")
    counter = None
    if torch_row:
        counter = _Counting(system.rhs)
        system.rhs = counter  # the instance attribute shadows the method: Extended calls it

    def call():
        if kind == "values-compiled":
            tr = simulate(system, criterion, solver=COMPILED)
            return float(tr.psi.detach()[0]), None, tr.nfev
        if kind == "values-torch":
            tr = simulate(system, criterion, solver=torch_solver())
            return float(tr.psi.detach()[0]), None, tr.nfev
        if kind in ("forward", "forward-free", "forward-complex"):
            solver = {"forward": COMPILED, "forward-free": COMPILED_FREE, "forward-complex": COMPILED_COMPLEX}[kind]
            tr = simulate(system, criterion, solver=solver, sensitivity="forward", wrt=list(NAMES))
            return float(tr.psi.detach()[0]), np.array([float(tr.dpsi[k][0]) for k in NAMES]), tr.nfev
        if kind == "fd":
            ev = value_and_grad(system, criterion, space, u, solver=COMPILED, method="fd")
            return float(ev.psi[0]), ev.grad[0] / scale, None
        if kind in ("adjoint", "backprop"):
            # what value_and_grad(method=...) does, with the Trajectory kept for its nfev
            solver = torch_solver(adjoint_grid=adjoint_grid(t_end, adjoint_dt), options=options or {})
            ut = torch.tensor(u[None], requires_grad=True)
            tr = simulate(system, criterion, full_params(space, ut), solver=solver, sensitivity=kind)
            if bool(tr.failed.any()):
                raise RuntimeError(f"{kind} solve failed: {tr.reasons[0]}")
            (g,) = torch.autograd.grad(tr.psi.sum(), ut)
            return float(tr.psi.detach()[0]), g.detach().numpy()[0] / scale, tr.nfev
        raise ValueError(f"unknown measurement '{kind}'")

    times = []
    t0 = time.perf_counter()
    psi, grad, nfev = call()
    first = time.perf_counter() - t0
    out["maxrss_mb"] = _maxrss_mb()  # before any repeat: the method's own peak
    out["rhs_calls"] = counter.calls if counter is not None else None
    if torch_row:  # no compile step to warm up; one call costs minutes
        times = [first]
    else:
        # rounds of [values-only, method], interleaved so that a change of load hits both
        values_times = []
        simulate(system, criterion, solver=COMPILED)  # loads the values kernel
        for _ in range(max(1, repeats)):
            t0 = time.perf_counter()
            simulate(system, criterion, solver=COMPILED)
            values_times.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            call()
            times.append(time.perf_counter() - t0)
        out["values_time_s"] = statistics.median(values_times)
        out["ratio"] = statistics.median(times) / out["values_time_s"]
    out.update(psi=psi, grad=None if grad is None else [float(x) for x in grad], nfev=nfev,
               time_s=statistics.median(times), times_s=times, first_call_s=first)
    if kind == "adjoint":
        out["adjoint_grid"] = adjoint_grid(t_end, adjoint_dt)
    return out


def _fd_reference(system, criterion, space, t_end):
    """Central differences at TIGHT with a Richardson step search, per parameter: steps
    h_i = FD_H0 (upper - lower) / 2^i; D_i = (psi(p + h_i) - psi(p - h_i)) / (2 h_i) has the
    error c h^2 + noise / h; R_i = (4 D_{i+1} - D_i) / 3 removes the h^2 term; the estimate is
    the R_i whose larger distance to its two neighbours is smallest (the middle of the flattest
    run of three), that distance its error estimate. All steps of both parameters are one
    batched compiled solve (each member its own steps)."""
    nominal = {k: float(space.free[k].nominal) for k in NAMES}
    cols = {k: [] for k in NAMES}
    steps = {}
    for name, (lo, hi) in zip(NAMES, space.bounds()):
        hs = FD_H0 * (hi - lo) / 2.0 ** np.arange(FD_LEVELS)
        steps[name] = hs
        for sign in (1.0, -1.0):
            for h in hs:
                for k in NAMES:
                    cols[k].append(nominal[k] + (sign * h if k == name else 0.0))
    params = {k: torch.tensor(v, dtype=torch.float64) for k, v in cols.items()}
    t0 = time.perf_counter()
    tr = simulate(system, criterion, params, solver=TIGHT)
    wall = time.perf_counter() - t0
    if bool(tr.failed.any()):
        raise RuntimeError(f"fd reference: a perturbed solve failed: {tr.reasons}")
    psi = tr.psi.numpy().reshape(len(NAMES), 2, FD_LEVELS)
    grad, err, h_used = [], [], []
    for j, name in enumerate(NAMES):
        D = (psi[j, 0] - psi[j, 1]) / (2.0 * steps[name])
        R = (4.0 * D[1:] - D[:-1]) / 3.0  # R[i] from the steps h_i and h_{i+1}
        jumps = np.abs(np.diff(R))
        # a plateau of three: R[i] against both neighbours (in the noise-dominated small steps
        # two neighbours can agree by chance; three rarely do)
        both = np.maximum(jumps[:-1], jumps[1:])
        i = int(np.argmin(both)) + 1
        grad.append(float(R[i]))
        err.append(float(both[i - 1] / abs(R[i])))
        h_used.append(float(steps[name][i + 1]))
    return {"grad": grad, "err_est": err, "h": h_used, "time_s": wall, "members": len(tr.psi)}


def _references(system, criterion, space, u, t_end):
    t0 = time.perf_counter()
    tr = simulate(system, criterion, solver=TIGHT, sensitivity="forward", wrt=list(NAMES))
    fwd = {"grad": [float(tr.dpsi[k][0]) for k in NAMES], "psi": float(tr.psi.detach()[0]), "nfev": tr.nfev,
           "time_s": time.perf_counter() - t0}
    return {"forward_tight": fwd, "fd_ref": _fd_reference(system, criterion, space, t_end)}


def _child(conn, args, kwargs):
    try:
        conn.send(("ok", measure(*args, **kwargs)))
    except BaseException as err:  # noqa: BLE001  (report everything to the parent)
        conn.send(("error", f"{type(err).__name__}: {err}\n{traceback.format_exc(limit=3)}"))
    finally:
        conn.close()


class ChildTimeout(RuntimeError):
    pass


def in_child(*args, timeout: float | None = None, **kwargs) -> dict:
    """``measure(*args, **kwargs)`` in a forked child: its ``ru_maxrss`` is its own peak (the
    parent holds only imports; it never runs numba's thread pool, which is not fork-safe).
    A child still running after ``timeout`` seconds is killed (ChildTimeout)."""
    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(send, args, kwargs))
    proc.start()
    send.close()
    try:
        if timeout is not None and not recv.poll(timeout):
            proc.kill()
            proc.join()
            raise ChildTimeout(f"measurement {args[:3]} did not finish in {timeout:g} s")
        status, payload = recv.recv()
    except EOFError:
        status, payload = "error", "the child died without a result (killed: out of memory?)"
    proc.join()
    if status != "ok":
        raise RuntimeError(f"measurement {args[:3]} failed: {payload}")
    return payload


# -- the table --------------------------------------------------------------------------------
def parse_horizon(text: str) -> float:
    return orbit_period() if text == "orbit" else float(text)


def mem_available_gb() -> float:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return float(line.split()[1]) / 2**20
    except OSError:
        pass
    return float("nan")


def load() -> str:
    try:
        return f"{os.getloadavg()[0]:.2f}"
    except OSError:
        return "n/a"


def row_line(r: dict) -> str:
    def fmt(x, spec):
        return "-" if x is None else format(x, spec)

    g = r.get("grad") or [None, None]
    status = r["status"] if r["status"] != "ok" else ""
    return (f"| {r['horizon_s']:.0f} | {r['method']} | {r['backend']} | {fmt(g[0], '.8g')} | {fmt(g[1], '.8g')} | "
            f"{fmt(r.get('err_fd'), '.1e')} | {fmt(r.get('err_fwd'), '.1e')} | {fmt(r.get('ratio'), '.3g')} | "
            f"{fmt(r.get('time_s'), '.3g')} | {fmt(r.get('nfev'), 'd')} | {fmt(r.get('mem_mb'), '.0f')} | {status} |")


TABLE_HEAD = ("| T (s) | method | backend | d psi / d k1 | d psi / d k2 | vs fd ref | vs forward tight | "
              "time / values | time (s) | nfev | peak memory (MB) | note |\n"
              "|---|---|---|---|---|---|---|---|---|---|---|---|")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--horizons", nargs="+", default=["200", "800", "orbit"],
                    help="horizons in s, or 'orbit' (2 pi / W); default 200 800 orbit")
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--n", type=int, default=20, help="tether particles (default 20, Table 2)")
    ap.add_argument("--repeats", type=int, default=5, help="timed rounds per compiled row (median; default 5)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results as JSON here")
    ap.add_argument("--short", type=float, nargs=2, default=[10.0, 20.0], metavar=("T1", "T2"),
                    help="short horizons (s) of the diagnostics: backprop's memory per evaluation "
                         "(both), the adjoint's error against its grid (T2)")
    ap.add_argument("--adjoint-study", type=float, nargs="*", default=[20.0, 1.0, 0.5, 0.25, 0.1],
                    help="grid spacings (s) of the adjoint diagnostic at T2, a spacing >= T2 being the two-point "
                         "grid [0, T2] (empty: skip it)")
    ap.add_argument("--study-timeout", type=float, default=240.0,
                    help="seconds after which an adjoint diagnostic run is stopped and reported as not finished")
    ap.add_argument("--adjoint-dt", type=float, default=None,
                    help="output grid spacing (s) of the adjoint rows; default ln(10) / fastest decay rate")
    ap.add_argument("--max-memory-gb", type=float, default=None,
                    help="refuse a backprop run predicted above this peak (default: half of MemAvailable)")
    ap.add_argument("--max-torch-s", type=float, default=300.0,
                    help="do not run a torchdiffeq row predicted to take longer (s; default 300)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    horizons = sorted(parse_horizon(h) for h in a.horizons)
    mem_limit = a.max_memory_gb if a.max_memory_gb is not None else 0.5 * mem_available_gb()
    dt, lam = adjoint_dt_default(a.n) if a.adjoint_dt is None else (a.adjoint_dt, float("nan"))
    t_start = time.perf_counter()
    meta = {"n": a.n, "horizons_s": horizons, "methods": a.methods, "rtol": RTOL, "atol": ATOL,
            "tight": [TIGHT.rtol, TIGHT.atol], "torch_method": TORCH_METHOD, "adjoint_dt_s": dt,
            "fastest_decay_rate": lam, "max_memory_gb": mem_limit, "max_torch_s": a.max_torch_s,
            "load_start": load(), "cores": os.cpu_count(), "sources": source_digest(),
            "compiled_tangents": COMPILED.tangents}
    print(f"load average at start {meta['load_start']} ({meta['cores']} cores); n = {a.n}; horizons "
          f"{', '.join(f'{h:g}' for h in horizons)} s; methods {' '.join(a.methods)}; rtol {RTOL:g} / atol {ATOL:g} "
          f"(yardsticks: rtol {TIGHT.rtol:g} / atol {TIGHT.atol:g}); compiled forward tangents: {COMPILED.tangents}")
    print(f"sources: {meta['sources']}")
    print(f"adjoint output grid spacing {dt:.3g} s" + (f" (= ln({ADJOINT_AMPLIFICATION:g}) / {lam:.3g} 1/s, the "
          "fastest decay rate of the linearized model)" if a.adjoint_dt is None else " (--adjoint-dt)")
          + f"; backprop memory guard {mem_limit:.1f} GB; torchdiffeq time guard {a.max_torch_s:g} s", flush=True)

    warm = in_child("warmup", a.n, 1.0)["time_s"]
    base_mb = in_child("baseline", a.n, horizons[0])["maxrss_mb"]
    print(f"compiled kernels compiled or loaded in {warm:.1f} s; baseline child (imports + model): {base_mb:.0f} MB",
          flush=True)

    # backprop's memory per evaluation, from two short runs (the guard's estimate)
    growth = None
    n_state = build(a.n, 1.0)[0].n_state
    mb_per_eval = PRIOR_MB_PER_EVAL_N20 * n_state / N_STATE_N20
    if "backprop" in a.methods:
        runs = []
        for T in a.short:
            pred = mb_per_eval * 102.0 * T * a.n / 20.0 / 1024  # ~102 evaluations per second at n = 20
            if pred > mem_limit:
                runs = []
                print(f"backprop growth run at {T:g} s refused: predicted {pred:.1f} GB > guard {mem_limit:.1f} GB")
                break
            runs.append(in_child("backprop", a.n, T, adjoint_dt=dt))
        if len(runs) == 2:
            (r1, r2) = runs
            slope = (r2["maxrss_mb"] - r1["maxrss_mb"]) / (r2["rhs_calls"] - r1["rhs_calls"])
            growth = {"horizons_s": list(a.short), "rhs_calls": [r1["rhs_calls"], r2["rhs_calls"]],
                      "mem_mb": [r1["maxrss_mb"] - base_mb, r2["maxrss_mb"] - base_mb], "mb_per_eval": slope}
            mb_per_eval = slope
            print(f"backprop memory: {growth['mem_mb'][0]:.0f} MB after {r1['rhs_calls']} right-hand-side "
                  f"evaluations ({a.short[0]:g} s), {growth['mem_mb'][1]:.0f} MB after {r2['rhs_calls']} "
                  f"({a.short[1]:g} s): {slope:.3f} MB per evaluation", flush=True)

    rows, refs = [], {}
    # what the guards extrapolate from: each torchdiffeq row at the first horizon where it ran
    seen: dict[str, dict] = {}
    for T in horizons:
        print(f"\n-- T = {T:g} s", flush=True)
        ref = in_child("reference", a.n, T)
        refs[T] = ref
        fr, ft = ref["fd_ref"], ref["forward_tight"]
        print(f"yardsticks: fd ref {fr['grad']} (Richardson error estimate {max(fr['err_est']):.1e}, steps "
              f"{fr['h'][0]:.2e}, {fr['h'][1]:.2e}; {fr['members']} members, {fr['time_s']:.1f} s), forward tight "
              f"{ft['grad']}; they differ by {rel_err(ft['grad'], fr['grad']):.1e}", flush=True)
        values = {}
        for backend, kind in (("compiled", "values-compiled"), ("torchdiffeq", "values-torch")):
            if backend == "torchdiffeq" and not {"adjoint", "backprop"} & set(a.methods):
                continue
            values[backend] = _row(T, kind, backend, a, base_mb, ref, seen, mem_limit, mb_per_eval, dt, values)
            if backend == "torchdiffeq" and values[backend].get("time_s") is not None:
                values[backend]["ratio"] = 1.0
            rows.append(values[backend])
        for method in a.methods:
            backend = "torchdiffeq" if method in ("adjoint", "backprop") else "compiled"
            r = _row(T, method, backend, a, base_mb, ref, seen, mem_limit, mb_per_eval, dt, values)
            den = values[backend].get("time_s")
            if "ratio" in r:  # compiled: timed against values-only solves interleaved in its own child
                pass
            elif r.get("time_s") is not None and den is not None:
                r["ratio"] = r["time_s"] / den
                r["extrapolated"] = bool(r["extrapolated"] or values[backend]["extrapolated"])
            rows.append(r)

    study = _adjoint_study(a, base_mb) if "adjoint" in a.methods and a.adjoint_study else []
    meta["load_end"] = load()
    meta["wall_s"] = time.perf_counter() - t_start
    meta["sources_unchanged"] = source_digest() == meta["sources"]

    print("\n" + TABLE_HEAD)
    for r in rows:
        print(row_line(r))
    print("\nvs fd ref / vs forward tight: max over k1, k2 of |g - g_ref| / |g_ref|; time / values: the row's "
          "time over one values-only solve on the same backend in this run (compiled rows: interleaved in the "
          "row's own child; the values row's ratio is its own repeat noise); peak memory: the child's ru_maxrss "
          f"minus the baseline child's ({base_mb:.0f} MB); 'extrapolated' rows were not run.")
    if study:
        print(f"\nadjoint error against its output grid, T = {a.short[1]:g} s (vs forward tight):")
        print("| grid spacing (s) | grid points | dense output | vs forward tight | time (s) | rhs calls |\n|---|---|---|---|---|---|")
        for s in study:
            if s["status"] != "ok":
                print(f"| {s['dt']:g} | {s['grid']} | {s['dense_output']} | {s['status']} | - | - |")
            else:
                print(f"| {s['dt']:g} | {s['grid']} | {s['dense_output']} | {s['err_fwd']:.1e} | {s['time_s']:.1f} | "
                      f"{s['rhs_calls']} |")
    print(f"\nload average at end {meta['load_end']}; wall {meta['wall_s']:.0f} s; sources unchanged during the "
          f"run: {meta['sources_unchanged']}")
    result = {"meta": meta, "rows": rows, "references": {f"{T:g}": r for T, r in refs.items()},
              "backprop_growth": growth, "adjoint_study": study}
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(result, indent=1))
    return result


def _work(T: float, values: dict) -> float:
    """How much a solve over ``T`` costs relative to others: the compiled values-only solve's
    right-hand-side evaluations at ``T`` (measured in every horizon's first row). dopri8 takes
    about the same steps (1.16x the evaluations at n = 20, 200 s), so a torchdiffeq row's time
    and evaluations are extrapolated in proportion to it, not to ``T`` (the evaluations per
    simulated second grow with the horizon: 88 at 200 s, 116 at 800 s, 100 over an orbit)."""
    return float(values["compiled"]["nfev"])


def _extrapolate(kind: str, key: str, T: float, seen: dict, values: dict) -> float | None:
    """``key`` ("time_s" or "nfev") of a torchdiffeq row ``kind`` at ``T``, scaled from the
    shortest horizon where it ran by the compiled evaluation counts (None: never ran)."""
    if kind not in seen:
        return None
    m = seen[kind]
    return m[key] * _work(T, values) / m["work"]


def _pred_nfev(T: float, seen: dict, values: dict) -> float:
    """dopri8's right-hand-side evaluations over ``T``: measured where the torchdiffeq values
    row ran at ``T``, else extrapolated from a shorter horizon, else 1.2x the compiled count."""
    row = values.get("torchdiffeq")
    if row is not None and row["status"] == "ok":
        return float(row["nfev"])
    pred = _extrapolate("values-torch", "nfev", T, seen, values)
    return pred if pred is not None else 1.2 * _work(T, values)


def _row(T, kind, backend, a, base_mb, ref, seen, mem_limit, mb_per_eval, dt, values) -> dict:
    """One row: measured in a child, or refused by a guard with the extrapolation."""
    method = "values" if kind.startswith("values") else kind
    row = {"horizon_s": T, "method": method, "backend": backend, "status": "ok", "extrapolated": False}
    if backend == "torchdiffeq":
        pred_s = _extrapolate(kind, "time_s", T, seen, values)
        if pred_s is not None and pred_s > a.max_torch_s:
            m = seen[kind]
            row.update(status=f"not run: extrapolated {pred_s:.0f} s (measured {m['time_s']:.0f} s at {m['T']:g} s, "
                              f"{m['time_s'] / m['T']:.2f} s per simulated second, scaled by the compiled solve's "
                              f"evaluations x{_work(T, values) / m['work']:.2f}) > --max-torch-s {a.max_torch_s:g}",
                       time_s=pred_s, extrapolated=True)
        if kind == "backprop":
            nfev = _pred_nfev(T, seen, values)
            pred_gb = mb_per_eval * nfev / 1024
            if pred_gb > mem_limit:
                row.update(status=f"not run (memory guard): extrapolated peak {pred_gb:.1f} GB = {mb_per_eval:.3f} MB "
                                  f"x {nfev:.0f} evaluations > --max-memory-gb {mem_limit:.1f}",
                           mem_mb=pred_gb * 1024, extrapolated=True)
                if pred_s is not None:
                    row["time_s"] = pred_s
    if row["status"] != "ok":
        print(f"  {method:8s} {backend:11s} {row['status']}", flush=True)
        return row
    r = in_child(kind, a.n, T, repeats=a.repeats, adjoint_dt=dt)
    row.update(time_s=r["time_s"], nfev=r["nfev"], mem_mb=r["maxrss_mb"] - base_mb, grad=r["grad"], psi=r["psi"],
               rhs_calls=r.get("rhs_calls"))
    if backend == "compiled":
        row.update(ratio=r["ratio"], values_time_s=r["values_time_s"])
    if kind == "adjoint":
        row["adjoint_grid"] = r["adjoint_grid"]
    if backend == "torchdiffeq" and kind not in seen:
        seen[kind] = {"T": T, "time_s": r["time_s"], "nfev": r["nfev"], "work": _work(T, values)}
    if r["grad"] is not None:
        row["err_fd"] = rel_err(r["grad"], ref["fd_ref"]["grad"])
        row["err_fwd"] = rel_err(r["grad"], ref["forward_tight"]["grad"])
        g = f"grad {r['grad'][0]:.8g}, {r['grad'][1]:.8g}  vs fd {row['err_fd']:.1e}  vs fwd {row['err_fwd']:.1e}  "
    else:
        g = f"psi {r['psi']:.10g}  "
    print(f"  {method:8s} {backend:11s} {g}{r['time_s']:.3g} s  nfev {r['nfev']}  memory {row['mem_mb']:.0f} MB",
          flush=True)
    return row


def _adjoint_study(a, base_mb) -> list[dict]:
    """The adjoint's error against the spacing of its output grid at the short horizon T2; the
    finest spacing also with torchdiffeq's dense output (``step_t=None``: output points
    interpolated instead of stepped on)."""
    T = a.short[1]
    ref = in_child("reference", a.n, T)["forward_tight"]["grad"]
    out = []
    finest = min(a.adjoint_study)
    cases = [(dt, "stepped on (tsopt)", {}) for dt in a.adjoint_study]
    cases.append((finest, "interpolated (step_t=None)", {"step_t": None}))
    for dt, label, options in cases:
        case = {"dt": dt, "grid": adjoint_grid(T, dt), "dense_output": label}
        try:
            r = in_child("adjoint", a.n, T, adjoint_dt=dt, options=options, timeout=a.study_timeout)
        except ChildTimeout:
            case.update(err_fwd=None, time_s=None, rhs_calls=None, status=f"not finished in {a.study_timeout:g} s")
            print(f"adjoint study T = {T:g} s, spacing {dt:g} s ({label}): {case['status']}", flush=True)
            out.append(case)
            continue
        case.update(err_fwd=rel_err(r["grad"], ref), grad=r["grad"], time_s=r["time_s"], rhs_calls=r["rhs_calls"],
                    mem_mb=r["maxrss_mb"] - base_mb, status="ok")
        out.append(case)
        print(f"adjoint study T = {T:g} s, spacing {dt:g} s ({label}): error {case['err_fwd']:.1e}, "
              f"{r['time_s']:.1f} s", flush=True)
    return out


if __name__ == "__main__":
    main()
