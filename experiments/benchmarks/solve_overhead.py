"""The cost of one ``simulate`` call of the tsopt importable here, for comparisons between commits.

Rows, each the median of ``--calls`` calls after warm-up calls (kernels built and cached first):

- the pendulum, one forward (values, no gradient), t_end = 100 s, the default solver;
- the tether of ``tss_engine.py`` section 4 (the Table 2 model, compiled DOP853, rtol 1e-8 /
  atol 1e-6, 800 s) for each ``--ns`` (none: pendulum only), with its right-hand-side count.

Only the public API (``tsopt.simulate``, the models, ``Solver``) and ``tss_engine.py``'s model
constants are used, so the same file runs against an older checkout: run it from that checkout's
root with its environment, alternating with this one, so that both see the same machine:

    for i in 1 2 3; do
      (cd ../old && PYTHONPATH=. .venv/bin/python "$OLDPWD"/experiments/benchmarks/solve_overhead.py --ns 10 20 50)
      PYTHONPATH=. .venv/bin/python experiments/benchmarks/solve_overhead.py --ns 10 20 50
    done

``tss_engine.py`` is read from the current directory (the checkout under test).

``--split`` also times the compiled kernel's call inside each pendulum ``simulate`` (a timing
wrapper around the engine's kernel call: ``tsopt.integrate.backends.numba.dop853.solve_batch``
today, the function ``tsopt.integrate.compiled.kernels`` returns in the engine before the
one-engine rework, 012a70c), so that the rest of the call, the Python around the kernel, is the
difference. The wrapper only measures; it is removed after the timing.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import subprocess
import time
from pathlib import Path

import torch

import tsopt
from tsopt.integrate import Solver, simulate


def median_call(fn, calls: int, warm: int = 3) -> float:
    for _ in range(warm):
        fn()
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


class KernelTimer:
    """Times every call of the engine's compiled kernel while active (see ``--split``)."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self._undo = None

    def _wrap(self, fn):
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.times.append(time.perf_counter() - t0)
        return timed

    def __enter__(self):
        try:  # main: one function runs every batch of the numba DOP853 backend
            from tsopt.integrate.backends.numba import dop853 as owner
            name, original = "solve_batch", owner.solve_batch
            setattr(owner, name, self._wrap(original))
        except ImportError:  # 012a70c: kernels() returns the compiled batch function
            from tsopt.integrate import compiled as owner
            name, original = "kernels", owner.kernels
            setattr(owner, name, lambda *a, **k: self._wrap(original(*a, **k)))
        self._undo = (owner, name, original)
        return self

    def __exit__(self, *exc) -> None:
        owner, name, original = self._undo
        setattr(owner, name, original)


def commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=300, help="pendulum calls timed (default 300; the tether: a tenth, >= 3)")
    ap.add_argument("--ns", type=int, nargs="*", default=[], help="tether particle counts (default none)")
    ap.add_argument("--split", action="store_true", help="also time the kernel call inside the pendulum's simulate")
    ap.add_argument("--json", type=Path, default=None, help="also write the record here")
    a = ap.parse_args(argv)
    if a.calls < 1:
        ap.error("--calls must be >= 1")
    rec = {"commit": commit(), "tsopt": str(Path(tsopt.__file__).parent), "pendulum_ms": None, "kernel_ms": None,
           "tether": []}
    model, crit = tsopt.ElasticPendulum(t_end=100.0), tsopt.SquaredStateIntegral("theta")
    with torch.no_grad():
        rec["pendulum_ms"] = 1e3 * median_call(lambda: simulate(model, crit), a.calls)
        if a.split:
            with KernelTimer() as timer:
                median_call(lambda: simulate(model, crit), a.calls)
            if not timer.times:
                raise SystemExit("--split: no kernel call was timed (the pendulum did not run on the compiled backend)")
            rec["kernel_ms"] = 1e3 * statistics.median(timer.times)
        if a.ns:
            spec = importlib.util.spec_from_file_location("tss_engine", Path("experiments/benchmarks/tss_engine.py"))
            te = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(te)
            for n in a.ns:
                system, tcrit = te.TetheredSatelliteSystem(n=n, t_end=800.0, **te.MODEL), te.TSSEnergyCriterion()
                solver = Solver("auto", "DOP853", te.RTOL, te.ATOL)
                simulate(system, tcrit, t_eval=[0.0, 1.0], solver=solver)  # the kernel build, untimed
                wall = median_call(lambda s=system, c=tcrit, so=solver: simulate(s, c, solver=so), max(3, a.calls // 10), 1)
                nfev = int(simulate(system, tcrit, solver=solver).nfev)
                rec["tether"].append({"n": n, "wall_s": wall, "nfev": nfev})
    tether = "; ".join(f"tether n={r['n']} {r['wall_s']:.4f} s (nfev {r['nfev']})" for r in rec["tether"])
    split = "" if rec["kernel_ms"] is None else (f" (kernel call {rec['kernel_ms']:.3f} ms, the rest "
                                                 f"{rec['pendulum_ms'] - rec['kernel_ms']:.3f} ms)")
    print(f"{rec['commit']}: pendulum one forward {rec['pendulum_ms']:.3f} ms{split}" + (f"; {tether}" if tether else ""))
    if a.json:
        a.json.write_text(json.dumps(rec, indent=1))
    return rec


if __name__ == "__main__":
    main()
