"""What one compiled kernel costs to build: the engine's DOP853 template against the template of
another git revision, each kernel compiled in a fresh process with an empty kernel cache.

Every (model, mode) kernel module is the model's traced code plus the DOP853 template
(``tsopt/integrate/backends/numba/_dop853_template.py``), compiled by numba on its first solve; the
test suite and a new user's first runs compile dozens of them. This script compiles each
``--models`` x ``--modes`` kernel with the current template and with the one at ``--against``
(a git revision), alternating, ``--repeats`` times each, every time in a fresh Python process with
a fresh cache (numba's compilation is what is timed, not the import of tsopt). It checks that the
two templates' kernels give the same values solve bit for bit (outputs, evaluations) and prints the
median compile seconds of each and their ratio:

    PYTHONPATH=. python experiments/benchmarks/compile_time.py --against 42a5963
    PYTHONPATH=. python experiments/benchmarks/compile_time.py --models pendulum --modes values --repeats 1

``pendulum``: the benchmark pendulum (100 s); ``tmd``: the tuned mass damper; a number ``n``: the
tether of ``tss_engine.py``'s section 4 with ``n`` particles (800 s).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TEMPLATE = "tsopt/integrate/backends/numba/_dop853_template.py"
MODES = ("values", "symbolic", "dual", "complex", "second_order")


def _model(name: str):
    import tsopt

    if name == "pendulum":
        return tsopt.ElasticPendulum(t_end=100.0), tsopt.SquaredStateIntegral("theta"), 1e-10, 1e-12
    if name == "tmd":
        return tsopt.TunedMassDamper(), tsopt.SquaredStateIntegral("x1"), 1e-8, 1e-10
    import importlib.util

    spec = importlib.util.spec_from_file_location("tss_engine", Path(__file__).with_name("tss_engine.py"))
    te = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(te)
    return te.TetheredSatelliteSystem(n=int(name), t_end=800.0, **te.MODEL), te.TSSEnergyCriterion(), te.RTOL, te.ATOL


def child(name: str, mode: str, template: Path) -> dict:
    """In this (fresh) process: compile ``name``'s ``mode`` kernel with ``template``; its compile
    seconds and a digest of a values solve's outputs."""
    import numpy as np
    import torch

    from tsopt.integrate.backends import traced
    from tsopt.integrate.backends.numba import kernels

    torch.set_default_dtype(torch.float64)
    system, crit, rtol, atol = _model(name)
    with torch.no_grad():
        crit.bind(system)
        values = system.values(None)
        p = system.prepare(values)
        tm = traced(system, crit, values, p)
        x0 = system.initial_state(p).reshape(-1).numpy()
        P = np.ascontiguousarray(tm.pack(p, 1).numpy(), dtype=np.float64)
    source = kernels.module_source(tm, mode, template=template.read_text())
    import numba  # noqa: F401  (its import and LLVM's start are not the kernel's cost)

    start = time.perf_counter()
    module = kernels._import(source)
    kernels._warm(module, mode, len(tm.keys))  # compiles the solve of this mode
    seconds = time.perf_counter() - start
    digest = ""
    if mode == "values":
        Y0 = np.ascontiguousarray(np.concatenate([x0, np.zeros(tm.nf)])[None])
        t = np.array([0.0, float(system.t_end)])
        out = np.empty((1, 2, Y0.shape[1]))
        status, nfev, steps = (np.empty(1, dtype=np.int64) for _ in range(3))
        module.solve_range(Y0, P, P, t, rtol, atol, 10**7, 0.0, Y0.shape[1], 0, 1, out, status, nfev, steps)
        digest = hashlib.sha1(out.tobytes() + nfev.tobytes() + status.tobytes()).hexdigest()
    return {"seconds": seconds, "digest": digest}


def _spawn(name: str, mode: str, template: Path) -> dict:
    with tempfile.TemporaryDirectory(prefix="tsopt-compile-time-") as cache:
        env = dict(os.environ, TSOPT_KERNEL_CACHE=cache)
        cmd = [sys.executable, __file__, "--child", name, mode, str(template)]
        done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"compile_time.py: {name} {mode}: the child failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", nargs="+", default=["pendulum", "tmd", "3"],
                    help="'pendulum', 'tmd' and/or tether particle counts (default: pendulum tmd 3)")
    ap.add_argument("--modes", nargs="+", default=["values", "symbolic"], choices=MODES)
    ap.add_argument("--against", default=None, help="a git revision whose template is the other arm (default: none)")
    ap.add_argument("--repeats", type=int, default=3, help="compilations of each kernel per template (default 3)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    a = ap.parse_args(argv)
    if a.repeats < 1:
        ap.error("--repeats must be >= 1")
    for name in a.models:
        if name not in ("pendulum", "tmd") and not name.isdigit():
            ap.error(f"--models: {name!r} is neither 'pendulum', 'tmd' nor a particle count")
    root = Path(__file__).resolve().parents[2]
    arms = {"current": root / TEMPLATE}
    with tempfile.TemporaryDirectory(prefix="tsopt-template-") as tmp:
        if a.against:
            shown = subprocess.run(["git", "-C", str(root), "show", f"{a.against}:{TEMPLATE}"], capture_output=True,
                                   text=True)
            if shown.returncode != 0:
                ap.error(f"--against {a.against}: {shown.stderr.strip()}")
            arms[a.against] = Path(tmp) / "template.py"
            arms[a.against].write_text(shown.stdout)
        rows = []
        for name in a.models:
            for mode in a.modes:
                got = {k: [] for k in arms}
                for _ in range(a.repeats):
                    for k, path in arms.items():  # alternating: the machine's drift hits both arms
                        got[k].append(_spawn(name, mode, path))
                digests = {r["digest"] for rs in got.values() for r in rs}
                if len(digests) != 1:
                    raise SystemExit(f"compile_time.py: {name} {mode}: the templates' kernels give different outputs")
                row = {"model": name, "mode": mode,
                       **{f"{k}_s": statistics.median(r["seconds"] for r in rs) for k, rs in got.items()}}
                text = f"{name} {mode}: current {row['current_s']:.2f} s"
                if a.against:
                    row["ratio"] = row["current_s"] / row[f"{a.against}_s"]
                    text += f", {a.against} {row[f'{a.against}_s']:.2f} s, ratio {row['ratio']:.2f}"
                    text += " (values solve bit for bit equal)" if mode == "values" else ""
                print(text, flush=True)
                rows.append(row)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        print(json.dumps(child(sys.argv[2], sys.argv[3], Path(sys.argv[4]))))
    else:
        main()
