"""numba's error model in the DOP853 kernels: Python's (a division by zero raises) against numpy's
(it gives inf or NaN), the same kernel otherwise, timed in one process, calls interleaved.

The engine compiles its kernels under numpy's error model (``tsopt.integrate.backends.numba``):
a zero divisor in a model then makes that member non-finite, so it fails with a reason instead
of raising ZeroDivisionError out of the whole batch, and no zero check is compiled into the
divisions. This script builds the engine's own kernel module for a model twice, once as it is
and once with every ``error_model`` setting removed (numba's default, Python's), checks that both
give the same output bit for bit, and times the kernel call of each, alternating, the median of
``--calls`` calls each:

    PYTHONPATH=. python experiments/benchmarks/error_model.py --models pendulum 10 20

``pendulum``: the benchmark pendulum over 100 s at the default tolerances; a number ``n``: the
tether of ``tss_engine.py`` section 4 with ``n`` particles over 800 s (rtol 1e-8, atol 1e-6).
The Python variant is a kernel of its own, compiled once per machine (~10-30 s each).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
import statistics
import time
from pathlib import Path

import numpy as np
import torch

import tsopt
from tsopt.integrate.backends import traced
from tsopt.integrate.backends.numba import kernels


def model(name: str):
    """``(system, criterion, rtol, atol)`` of a ``--models`` entry."""
    if name == "pendulum":
        return tsopt.ElasticPendulum(t_end=100.0), tsopt.SquaredStateIntegral("theta"), 1e-10, 1e-12
    spec = importlib.util.spec_from_file_location("tss_engine", Path("experiments/benchmarks/tss_engine.py"))
    te = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(te)
    return te.TetheredSatelliteSystem(n=int(name), t_end=800.0, **te.MODEL), te.TSSEnergyCriterion(), te.RTOL, te.ATOL


def compare(name: str, calls: int) -> dict:
    system, crit, rtol, atol = model(name)
    with torch.no_grad():
        first = tsopt.simulate(system, crit, solver=tsopt.Solver(rtol=rtol, atol=atol))  # the start, the engine's kernel built
        crit.bind(system)
        values = system.values(None)
        p = system.prepare(values)
        tm = traced(system, crit, values, p)
        source = kernels.module_source(tm, "values")
        python_source = re.sub(r",\s*error_model=['\"]numpy['\"]", "", source)
        if python_source == source:
            raise SystemExit("error_model.py: the kernel module sets no error model; nothing to compare")
        variants = {"numpy": kernels.load(tm, "values"), "python": kernels._import(python_source)}
        Y0 = np.ascontiguousarray(np.concatenate([first.x[0, 0].numpy(), np.zeros(tm.nf)])[None])
        P = np.ascontiguousarray(tm.pack(p, 1).numpy(), dtype=np.float64)
    t = np.array([0.0, float(system.t_end)])

    def call(module):
        out = np.empty((1, 2, Y0.shape[1]))
        status, nfev, steps = (np.empty(1, dtype=np.int64) for _ in range(3))
        module.solve_range(Y0, P, P, t, rtol, atol, 10**7, 0.0, Y0.shape[1], 0, 1, out, status, nfev, steps)
        return out, int(nfev[0])

    results = {k: call(m) for k, m in variants.items()}  # also the Python variant's compilation, untimed
    (a, na), (b, nb) = results["numpy"], results["python"]
    if not (np.array_equal(a, b) and na == nb):
        raise SystemExit(f"error_model.py: {name}: the two error models give different outputs")
    times = {k: [] for k in variants}
    for _ in range(calls):
        for k, m in variants.items():
            t0 = time.perf_counter()
            call(m)
            times[k].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    return {"model": name, "nfev": na, "numpy_ms": 1e3 * med["numpy"], "python_ms": 1e3 * med["python"],
            "ratio": med["numpy"] / med["python"], "bit_for_bit": True}


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", nargs="+", default=["pendulum"], help="'pendulum' and/or tether particle counts")
    ap.add_argument("--calls", type=int, default=40, help="timed calls of each variant (default 40)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    a = ap.parse_args(argv)
    if a.calls < 1:
        ap.error("--calls must be >= 1")
    for name in a.models:
        if name != "pendulum" and not name.isdigit():
            ap.error(f"--models: {name!r} is neither 'pendulum' nor a particle count")
    rows = []
    for name in a.models:
        r = compare(name, a.calls)
        rows.append(r)
        print(f"{name}: numpy's error model {r['numpy_ms']:.3f} ms, Python's {r['python_ms']:.3f} ms, ratio "
              f"{r['ratio']:.3f} (nfev {r['nfev']}, outputs bit for bit equal)")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
