"""What a new value of a constant costs: the TMD command of the one-engine issue, run as a user runs
it (a fresh ``tsopt`` process each time), with an empty kernel cache of its own.

Constants that are not design variables (here the mass ratio) are run-time inputs of the compiled
kernels, so only a change of structure compiles. Rows, each a fresh process:

- ``cold``: the default mass ratio, empty cache (every kernel compiled);
- ``cached``: the same command again (every kernel read from the cache);
- ``new value``: ``system.model.mass_ratio=<a value never run>`` (a fresh value per repeat).

``cached`` and ``new value`` are interleaved ``--repeats`` times; the medians and their difference
are printed (target: the new value costs at most 2 s more than the cached one), with the number of
kernel modules the new values added to the cache (0: nothing compiled).

    PYTHONPATH=. python experiments/benchmarks/new_constant.py            # ~2-3 min here
    PYTHONPATH=. python experiments/benchmarks/new_constant.py --repeats 1 --maxiter 2   # smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COMMAND = ["system=tmd", "concept=structural", "optimizer=lbfgsb"]
TARGET_S = 2.0


def run(args: list[str], cache: Path, out: Path) -> float:
    """Wall time of one ``tsopt`` process (``python -m tsopt.cli``) with ``cache`` as its kernel cache."""
    env = dict(os.environ, TSOPT_KERNEL_CACHE=str(cache))
    cmd = [sys.executable, "-m", "tsopt.cli", *COMMAND, *args, f"hydra.run.dir={out}"]
    start = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    took = time.perf_counter() - start
    if done.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-2000:]}")
    return took


def kernels(cache: Path) -> int:
    return len(list(cache.glob("tsopt_kernel_*.py")))


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--maxiter", type=int, default=None, help="optimizer.maxiter (default: the config's)")
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    ap.add_argument("--cache", type=Path, default=None,
                    help="use this kernel cache instead of an empty one, and leave the 'cold' row out (it would not be cold)")
    a = ap.parse_args(argv)
    extra = [] if a.maxiter is None else [f"optimizer.maxiter={a.maxiter}"]
    with tempfile.TemporaryDirectory(prefix="tsopt-new-constant-") as tmp:
        tmp = Path(tmp)
        cache = a.cache or tmp / "kernels"
        cache.mkdir(mode=0o700, exist_ok=True)
        cold = None if a.cache else run(extra, cache, tmp / "cold")
        compiled = kernels(cache)
        cached, new, added = [], [], 0
        for i in range(a.repeats):
            cached.append(run(extra, cache, tmp / f"cached{i}"))
            before = kernels(cache)
            value = 0.0731 + 0.0011 * i  # never run before in this cache
            new.append(run([*extra, f"system.model.mass_ratio={value}"], cache, tmp / f"new{i}"))
            added += kernels(cache) - before
    rec = {"command": "tsopt " + " ".join(COMMAND + extra), "repeats": a.repeats, "cold_s": cold,
           "cached_s": statistics.median(cached), "new_value_s": statistics.median(new),
           "kernels_compiled_cold": compiled if cold is not None else None, "kernels_added_by_new_values": added}
    rec["extra_s"] = rec["new_value_s"] - rec["cached_s"]
    print(f"{rec['command']}  (fresh process each; median of {a.repeats})")
    if cold is not None:
        print(f"  cold, empty cache      {cold:7.1f} s   ({compiled} kernel modules compiled)")
    print(f"  cached                 {rec['cached_s']:7.1f} s")
    print(f"  new mass_ratio value   {rec['new_value_s']:7.1f} s   ({added} kernel modules added)")
    print(f"  new value - cached     {rec['extra_s']:+7.1f} s   (target <= {TARGET_S:+.1f} s)")
    if a.json:
        a.json.write_text(json.dumps(rec, indent=2) + "\n")
    return rec


if __name__ == "__main__":
    main()
