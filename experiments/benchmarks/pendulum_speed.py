"""Speed and accuracy of tsopt's simulation engine on the elastic pendulum (issue 9's table).

Every row is a ratio of two wall times (``time.perf_counter``, median of interleaved
repeats) measured in the same section of one run, beside its reference, with the accuracy
of both against a tight solve (DOP853 rtol 1e-12 / atol 1e-14, each design alone):

- references, independent of tsopt: ``scipy.integrate.solve_ivp`` DOP853 at tsopt's default
  tolerance on eqs. (33)-(34) written out here once more, with the right-hand side compiled by
  numba ("numba"), or on python floats ("numpy"); the forward-sensitivity reference integrates
  [x, q, S, S_q] with the tangents by the complex step in the same numba function;
- one forward, value + gradient (c, d, k), 64 designs (values), 1024 designs (forward
  sensitivities; the reference loop is timed on its first ``--loop-sample`` designs, per
  design), torchdiffeq dopri8 (its steps compiled, ``Solver(compile=True)``; eager torchdiffeq
  beside it), the adjoint's gradient error, and each batch member's error against its solo
  solve (the issue's "within a factor 2").

GPU rows (torchdiffeq dopri8, eager and with compiled steps, 1024 and 16384 designs) run where
CUDA is available; ``--device cpu --device-sizes 4`` runs the same code on the CPU (a dry run:
the test suite's, so that the rows cannot rot before a device runs them).

    PYTHONPATH=. python experiments/benchmarks/pendulum_speed.py           # ~2-4 min here, t_end=100 s
    PYTHONPATH=. python experiments/benchmarks/pendulum_speed.py --t-end 10 --repeats 1   # smoke run
    PYTHONPATH=. python experiments/benchmarks/pendulum_speed.py --device cuda --device-sizes 1024 16384
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numba
import numpy as np
import scipy.integrate
import torch

from tsopt.criteria import SquaredStateIntegral
from tsopt.integrate import Solver, simulate
from tsopt.optim.gradients import value_and_grad
from tsopt.params import DesignSpace
from tsopt.systems.pendulum import ElasticPendulum

DEFAULT = Solver()
DOPRI8 = Solver("torchdiffeq", "dopri8", 1e-8, 1e-10)
#: the same method with each step one torch.compile'd function (tsopt.integrate.backends.torch_ode)
DOPRI8_COMPILED = Solver("torchdiffeq", "dopri8", 1e-8, 1e-10, compile=True)
TIGHT = Solver("numba", "DOP853", 1e-12, 1e-14)
EPS = 1e-20
#: issue 9's targets: ratio of tsopt's time to the reference's (per design for batches)
TARGETS = {"forward": 1.5, "vg": 2.0, "batch64": 0.1, "batch1024": 0.25, "dopri8": 3.0}


# -- the independent references ------------------------------------------------------------------
@numba.njit
def _rhs(y, g, k, cm, l0, dm):
    theta, r, theta_dot, r_dot = y[0], y[1], y[2], y[3]
    g_eff = g + k * theta * theta_dot  # g - u'', u'' = -k theta theta' (eq. 34)
    return (theta_dot, r_dot, (-2.0 * r_dot * theta_dot - g_eff * np.sin(theta)) / r,
            theta_dot * theta_dot * r + g_eff * np.cos(theta) - cm * (r - l0) - dm * r_dot, theta * theta)


@numba.njit
def numba_values(t, y, g, k, cm, l0, dm):
    out = np.empty(5)
    a = _rhs(y, g, k, cm, l0, dm)
    for i in range(5):
        out[i] = a[i]
    return out


@numba.njit
def numba_forward(t, y, g, m, c, d, k, r_eq):
    """[x, q, S (3 x 4), S_q (3)]' for p = (c, d, k), tangents by the complex step."""
    out = np.empty(20)
    for j in range(3):
        cj = c + (1j * EPS if j == 0 else 0.0)
        dj = d + (1j * EPS if j == 1 else 0.0)
        kj = k + (1j * EPS if j == 2 else 0.0)
        z = np.empty(4, dtype=np.complex128)
        for i in range(4):
            z[i] = complex(y[i], EPS * y[5 + 4 * j + i])
        a = _rhs(z, g, kj, cj / m, r_eq - m * g / cj, dj / m)
        if j == 0:
            for i in range(5):
                out[i] = a[i].real
        for i in range(4):
            out[5 + 4 * j + i] = a[i].imag / EPS
        out[17 + j] = a[4].imag / EPS
    return out


def reference_start(system, design):
    """tsopt's initial state and its sensitivity (the start depends on c), as the reference's
    initial condition: the references check the integration, not eq. (42)."""
    values = system.values({k: torch.tensor(float(v), dtype=torch.float64) for k, v in design.items()})
    x0 = system.initial_state(system.prepare(values)).detach().numpy().reshape(-1)
    dr0_dc = float(torch.autograd.functional.jacobian(
        lambda c: system.initial_state(system.prepare({**values, "c": c}))[0, 1], values["c"].detach()))
    return x0, dr0_dc


def ref_values(system, design, numpy_rhs=False, rtol=DEFAULT.rtol, atol=DEFAULT.atol):
    x0, _ = reference_start(system, design)
    m, g = system.m, system.g
    c, d, k = (float(design[n]) for n in "cdk")
    args = (g, k, c / m, system.r_eq - m * g / c, d / m)
    if numpy_rhs:
        gg, kk, cm, l0, dm = args

        def fun(t, y):
            theta, r, theta_dot, r_dot, _ = y.tolist()
            g_eff = gg + kk * theta * theta_dot
            return [theta_dot, r_dot, (-2.0 * r_dot * theta_dot - g_eff * math.sin(theta)) / r,
                    theta_dot * theta_dot * r + g_eff * math.cos(theta) - cm * (r - l0) - dm * r_dot, theta * theta]
    else:
        def fun(t, y):
            return numba_values(t, y, *args)
    sol = scipy.integrate.solve_ivp(fun, (0.0, float(system.t_end)), np.concatenate([x0, [0.0]]), method="DOP853",
                                    rtol=rtol, atol=atol)
    return float(sol.y[4, -1])


def ref_forward(system, design):
    x0, dr0_dc = reference_start(system, design)
    c, d, k = (float(design[n]) for n in "cdk")
    y0 = np.zeros(20)
    y0[:4] = x0
    y0[5 + 1] = dr0_dc  # dS_r/dc at t = 0

    def fun(t, y):
        return numba_forward(t, y, system.g, system.m, c, d, k, system.r_eq)

    sol = scipy.integrate.solve_ivp(fun, (0.0, float(system.t_end)), y0, method="DOP853",
                                    rtol=DEFAULT.rtol, atol=DEFAULT.atol)
    return float(sol.y[4, -1]), sol.y[17:20, -1].copy()


# -- helpers ----------------------------------------------------------------------------------------
def bench(rows: dict, repeats: int) -> tuple[dict, dict]:
    """Interleaved rounds; medians (s) and each row's last result."""
    times = {k: [] for k in rows}
    last = {}
    for _ in range(repeats):
        for name, fn in rows.items():
            t0 = time.perf_counter()
            last[name] = fn()
            times[name].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}, last


def verdict(ratio: float, target: float) -> str:
    return f"target <= {target:g}x: " + ("meets" if ratio <= target else "MISSES")


def designs(system, n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random designs inside Table 3's bounds that keep r > r_min over the horizon (collapsing
    ones redrawn)."""
    rng = np.random.default_rng(seed)
    out = {"c": [], "d": [], "k": []}
    while len(out["c"]) < n:
        cand = {"c": rng.uniform(10, 40, 256), "d": rng.uniform(0.1, 10, 256), "k": rng.uniform(-4, 4, 256)}
        tr = simulate(system, SquaredStateIntegral("theta"), {k: torch.tensor(v) for k, v in cand.items()})
        for i in np.flatnonzero(~tr.failed.numpy()):
            for key in out:
                out[key].append(cand[key][i])
    return {k: torch.tensor(v[:n], dtype=torch.float64) for k, v in out.items()}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--t-end", type=float, default=100.0, help="horizon in s (default 100)")
    ap.add_argument("--repeats", type=int, default=5, help="repeats of the fast rows (default 5; slow rows 1-3)")
    ap.add_argument("--big", type=int, default=1024, help="designs of the large forward-sensitivity batch")
    ap.add_argument("--device", default=None, help="device of the GPU rows (default cuda where available; cpu: a dry run)")
    ap.add_argument("--device-sizes", type=int, nargs="+", default=[1024, 16384], help="designs per GPU row")
    ap.add_argument("--loop-sample", type=int, default=16, help="designs of the reference loop timed for --big")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    print(f"load average at start {os.getloadavg()[0]:.2f} (2 cores); numba threads {numba.get_num_threads()}; "
          f"t_end = {args.t_end:g} s, DOP853 rtol {DEFAULT.rtol:g} / atol {DEFAULT.atol:g}")
    system = ElasticPendulum(t_end=args.t_end)
    crit = SquaredStateIntegral("theta")
    space = DesignSpace.for_concept(system, "global")
    u = space.start()
    nominal = {"c": 20.0, "d": 1.0, "k": 1.0}
    nominal_t = {k: torch.tensor(v, dtype=torch.float64) for k, v in nominal.items()}
    tight = simulate(system, crit, nominal_t, solver=TIGHT, sensitivity="forward", wrt=["c", "d", "k"])
    psi_ref = float(tight.psi[0])
    g_ref = np.array([float(tight.dpsi[k][0]) for k in "cdk"])
    # warm-up: compile/load kernels outside the timings
    simulate(system, crit, nominal_t)
    value_and_grad(system, crit, space, u)
    ref_values(system, nominal), ref_forward(system, nominal)

    def rel(a, b):
        return float(np.max(np.abs(np.asarray(a) - b) / np.abs(b)))

    lines = []

    def row(name, t_ts, t_ref, target, acc_ts, acc_ref, per=""):
        ratio = t_ts / t_ref
        lines.append((name, t_ts, t_ref, ratio, verdict(ratio, TARGETS[target]), acc_ts, acc_ref, per))

    # (a) one forward, (b) value + gradient, (e) dopri8
    fast, last = bench({
        "tsopt": lambda: float(simulate(system, crit, nominal_t).psi[0]),
        "tsopt scipy": lambda: float(simulate(system, crit, nominal_t, solver=Solver(backend="scipy")).psi[0]),
        "ref numba": lambda: ref_values(system, nominal),
        "tsopt vg": lambda: value_and_grad(system, crit, space, u),
        "ref numba vg": lambda: ref_forward(system, nominal),
    }, args.repeats)
    vg = last["tsopt vg"]
    g_ts = np.asarray(vg.grad[0]) / np.array([30.0, 9.9, 8.0])  # d psi / d u -> physical units (Table 3's ranges)
    row("one forward (values)", fast["tsopt"], fast["ref numba"], "forward",
        rel(last["tsopt"], psi_ref), rel(last["ref numba"], psi_ref))
    row("value + gradient (c, d, k), forward sens.", fast["tsopt vg"], fast["ref numba vg"], "vg",
        rel(g_ts, g_ref), rel(last["ref numba vg"][1], g_ref))
    t0 = time.perf_counter()  # the compile, outside the timings (once per model, batch shape and grad mode)
    simulate(system, crit, nominal_t, solver=DOPRI8_COMPILED)
    compile_s = time.perf_counter() - t0
    slow, slast = bench({
        "dopri8": lambda: float(simulate(system, crit, nominal_t, solver=DOPRI8_COMPILED).psi[0]),
        "dopri8 eager": lambda: float(simulate(system, crit, nominal_t, solver=DOPRI8).psi[0]),
        "ref numpy": lambda: ref_values(system, nominal, numpy_rhs=True, rtol=DOPRI8.rtol, atol=DOPRI8.atol),
    }, max(1, min(3, args.repeats)))
    row("torchdiffeq dopri8 rtol 1e-8, one forward", slow["dopri8"], slow["ref numpy"], "dopri8",
        rel(slast["dopri8"], psi_ref), rel(slast["ref numpy"], psi_ref))

    # (c) 64 designs, values; (d) big batch, forward sensitivities
    d64 = designs(system, 64)
    tr64 = simulate(system, crit, d64, solver=TIGHT)
    b64, l64 = bench({
        "tsopt": lambda: simulate(system, crit, d64).psi.numpy(),
        "ref loop": lambda: np.array([ref_values(system, {k: float(v[i]) for k, v in d64.items()}) for i in range(64)]),
    }, max(1, min(3, args.repeats)))
    row("64 designs, values, per design", b64["tsopt"] / 64, b64["ref loop"] / 64, "batch64",
        rel(l64["tsopt"], tr64.psi.numpy()), rel(l64["ref loop"], tr64.psi.numpy()))
    big = designs(system, args.big, seed=1)
    sample = min(args.loop_sample, args.big)
    trb = simulate(system, crit, big, solver=TIGHT, sensitivity="forward", wrt=["c", "d", "k"])
    gb_ref = np.stack([trb.dpsi[k].numpy() for k in "cdk"], -1)
    bb, lb = bench({
        "tsopt": lambda: simulate(system, crit, big, sensitivity="forward", wrt=["c", "d", "k"]),
        "ref loop": lambda: np.array([ref_forward(system, {k: float(v[i]) for k, v in big.items()})[1]
                                      for i in range(sample)]),
    }, 1)
    gb = np.stack([lb["tsopt"].dpsi[k].numpy() for k in "cdk"], -1)
    norm_err = lambda g, r: float(np.max(np.abs(g - r).max(-1) / np.abs(r).max(-1)))  # noqa: E731
    row(f"{args.big} designs, forward sens., per design", bb["tsopt"] / args.big, bb["ref loop"] / sample,
        "batch1024", norm_err(gb[:sample], gb_ref[:sample]), norm_err(lb["ref loop"], gb_ref[:sample]),
        f"(reference loop timed on its first {sample} designs, errors over those; tsopt over all "
        f"{args.big}: {norm_err(gb, gb_ref):.1e})")

    print(f"\n{'row':46s} {'tsopt':>9s} {'reference':>9s} {'ratio':>7s}  {'verdict':24s} {'err tsopt':>9s} {'err ref':>9s}")
    for name, a, b, r, v, ea, eb, per in lines:
        print(f"{name:46s} {a:8.4f}s {b:8.4f}s {r:6.3f}x  {v:24s} {ea:9.1e} {eb:9.1e} {per}")
    print("references: 'one forward', 'value + gradient', the batches: scipy DOP853 + numba RHS; dopri8: scipy DOP853 "
          "+ python-float RHS at dopri8's rtol 1e-8 / atol 1e-10. err: psi (values rows) or gradient (max_i "
          "relative; batches: per design, norm-wise, worst design) against DOP853 rtol 1e-12 solo solves.")
    print(f"old default for comparison (scipy backend, numpy RHS): one forward {fast['tsopt scipy']:.4f}s = "
          f"{fast['tsopt scipy'] / fast['ref numba']:.2f}x the numba reference")
    print(f"dopri8 row: compile=True (each step one torch.compile'd function; its compile {compile_s:.1f}s, the first "
          f"call, not timed); eager torchdiffeq dopri8 {slow['dopri8 eager']:.4f}s = "
          f"{slow['dopri8 eager'] / slow['ref numpy']:.1f}x the same reference, psi error {rel(slast['dopri8 eager'], psi_ref):.1e}")

    # each batch member as accurate as alone: error in the batch / error solo, worst member
    solo = np.array([float(simulate(system, crit, {k: v[i] for k, v in d64.items()}).psi[0]) for i in range(16)])
    eb = np.abs(l64["tsopt"][:16] - tr64.psi.numpy()[:16])
    es = np.abs(solo - tr64.psi.numpy()[:16])
    scipy64 = simulate(system, crit, {k: v[:16] for k, v in d64.items()}, solver=Solver(backend="scipy")).psi.numpy()
    print(f"batch members vs solo solves (16 of the 64): max |psi_batch - psi_solo| = {np.max(np.abs(eb - es)):.1e} "
          f"(each member is a solo solve); scipy's one-system batch: worst member error / solo error = "
          f"{np.max(np.abs(scipy64 - tr64.psi.numpy()[:16]) / np.maximum(es, 1e-300)):.1f}")

    # (f) adjoint gradient error
    adj = value_and_grad(system, crit, space, u, solver=DOPRI8, method="adjoint")
    bp = value_and_grad(system, crit, space, u, solver=DOPRI8, method="backprop")
    g_tight = value_and_grad(system, crit, space, u, solver=TIGHT, method="forward").grad[0]
    print(f"adjoint gradient error at rtol 1e-8: {rel(adj.grad[0], g_tight):.1e} (target <= 1e-7); "
          f"backprop {rel(bp.grad[0], g_tight):.1e}; forward sensitivities (default) {rel(vg.grad[0], g_tight):.1e}")

    device = args.device or ("cuda" if torch.cuda.is_available() else None)
    if device is None:
        print("GPU rows: no CUDA device here (they run where torch.cuda.is_available(); --device cpu runs them here)")
    else:
        device_rows(system, crit, torch.device(device), args.device_sizes)
    print(f"load average at end {os.getloadavg()[0]:.2f}")


def device_rows(system, crit, device: torch.device, sizes) -> None:
    """The GPU rows: torchdiffeq dopri8, eager and with compiled steps, on batches of ``sizes``
    designs whose parameters live on ``device`` (``cpu`` too: a dry run of this code)."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU (dry run of the GPU rows)"
    for n in sizes:
        dn = {k: v.to(device) for k, v in designs(system, n, seed=2).items()}
        for label, sol, warm in (("eager", DOPRI8, {k: v[:8] for k, v in dn.items()}),
                                 ("compiled steps", DOPRI8_COMPILED, dn)):  # its compile: this batch shape
            simulate(system, crit, warm, solver=sol)
            sync()
            t0 = time.perf_counter()
            tr = simulate(system, crit, dn, solver=sol)
            sync()
            dt = time.perf_counter() - t0
            bad = int(tr.failed.sum())
            print(f"{name}: dopri8 ({label}) {n} designs {dt:.2f}s = {n / dt:.0f} designs/s; psi on {tr.psi.device}, "
                  f"{bad} failed")


if __name__ == "__main__":
    main()
