"""Nobody else's code runs from the kernel cache, and a corrupted cache heals itself.

The compiled backend keeps generated modules and numba's machine code (pickles: numba loads an
index file with ``pickle.load`` before any freshness check) in the kernel cache. A directory
another user could write is not used (a fresh private one is, with a warning naming both); a
cached file that fails to load is removed and rebuilt with a line naming it.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tsopt.integrate.backends.numba.kernels import cache_dir

#: one worker runs these tests: the module's fixture copies the TMD's kernel into a fresh cache,
#: once, not once in every worker
pytestmark = pytest.mark.xdist_group("kernel_cache_safety")

SCRIPT = """
import json, sys, tsopt
tr = tsopt.simulate(tsopt.TunedMassDamper(t_end=10.0), tsopt.SquaredStateIntegral("x1"))
modules = sorted(m.__file__ for name, m in sys.modules.items() if name.startswith("tsopt_kernel_"))
print(json.dumps({"psi": float(tr.psi[0]), "failed": bool(tr.failed[0]), "path": tr.path.to_dict(), "modules": modules}))
"""


def _simulate(cache: Path, tmp: Path) -> tuple[dict, str]:
    tmp.mkdir(exist_ok=True)
    env = {**os.environ, "TSOPT_KERNEL_CACHE": str(cache), "TMPDIR": str(tmp)}
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


@pytest.fixture(scope="module")
def compiled(tmp_path_factory):
    """A private kernel cache holding the TMD's values kernel, and the psi it gives.

    The kernel is the suite's own (the kernel cache every test uses, where it is compiled once or
    found), copied with its mtimes (numba's stamps match), so that no test here compiles it again."""
    out, _ = _simulate(cache_dir(), tmp_path_factory.mktemp("tmp"))
    assert out["path"]["backend"] == "numba" and not out["failed"]
    (module,) = map(Path, out["modules"])
    cache = tmp_path_factory.mktemp("trusted")
    os.chmod(cache, 0o700)
    (cache / "__pycache__").mkdir()
    shutil.copy2(module, cache)
    for f in module.parent.glob(f"__pycache__/{module.stem}.*"):
        shutil.copy2(f, cache / "__pycache__")
    again, err = _simulate(cache, tmp_path_factory.mktemp("tmp"))
    assert again["psi"] == out["psi"] and "kernel cache" not in err
    assert list(cache.glob("__pycache__/*.nbi")), "numba wrote no index files: nothing to plant"
    return cache, out["psi"]


class _Marker:
    """Unpickled, it writes its marker file: what planted code could do as the victim."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        return (exec, (f"open({self.path!r}, 'w').write('planted code ran')",))


def _seed_fallback(source: Path, tmp: Path) -> Path:
    """``<tmp>/tsopt-kernels-<uid>``, the directory a refused cache falls back to, holding a copy of
    the trusted cache (mtimes kept: numba's stamps match), so that the run loads the kernel instead
    of compiling it again (~10 s a test with an empty cache)."""
    fallback = tmp / f"tsopt-kernels-{os.getuid()}"
    shutil.copytree(source, fallback)
    return fallback


def _plant(source: Path, planted: Path, marker: Path) -> None:
    shutil.copytree(source, planted)
    for index in planted.glob("__pycache__/*.nbi"):  # numba's first read: pickle.load(index)
        index.write_bytes(pickle.dumps(_Marker(str(marker))))
    for d in (planted, planted / "__pycache__"):
        os.chmod(d, 0o777)


@pytest.mark.parametrize("owner", ["another user", "writable by others"])
def test_a_planted_kernel_cache_runs_nothing(compiled, tmp_path, owner):
    # old code: the directory was used whoever owned it; numba unpickled the planted index and the
    # marker was written, rc 0, no warning
    source, psi = compiled
    planted, marker = tmp_path / "planted", tmp_path / "marker"
    _plant(source, planted, marker)
    if owner == "another user":
        if os.geteuid() != 0:
            pytest.skip("chown to another user needs root")
        for d in (planted, *planted.rglob("*")):
            os.lchown(d, 65534, 65534)  # nobody
        os.chmod(planted, 0o755)
        os.chmod(planted / "__pycache__", 0o755)
    fallback = _seed_fallback(source, tmp_path / "tmp")
    out, err = _simulate(planted, tmp_path / "tmp")
    assert not marker.exists(), "planted code ran"
    why = (f"is owned by uid 65534, not by this user (uid {os.getuid()})" if owner == "another user"
           else "is writable by group or others (mode 777)")
    assert f"kernel cache: {planted} {why}; using {fallback}" in err  # the directory used instead is named
    assert out["psi"] == psi


def test_a_symbolic_link_as_kernel_cache_is_not_followed(compiled, tmp_path):
    source, psi = compiled
    planted, marker = tmp_path / "planted", tmp_path / "marker"
    _plant(source, planted, marker)
    os.chmod(planted, 0o700)
    os.chmod(planted / "__pycache__", 0o700)
    link = tmp_path / "link"
    link.symlink_to(planted)
    fallback = _seed_fallback(source, tmp_path / "tmp")
    out, err = _simulate(link, tmp_path / "tmp")
    assert not marker.exists() and f"kernel cache: {link} is a symbolic link; using {fallback}" in err
    assert out["psi"] == psi


@pytest.mark.parametrize("what", ["generated module", "machine code"])
def test_a_corrupted_kernel_cache_is_rebuilt_naming_the_files(compiled, tmp_path, what):
    # old code: UnicodeDecodeError / UnpicklingError naming neither the file nor the cache, in
    # every later run
    source, psi = compiled
    cache = tmp_path / "cache"
    shutil.copytree(source, cache)
    module = next(cache.glob("tsopt_kernel_*.py"))
    if what == "generated module":
        module.write_bytes(os.urandom(4096))
        expected = f"kernel cache: {module} does not hold its generated source (corrupted?); rewriting it"
    else:
        for data in cache.glob("__pycache__/*.nbc"):
            data.write_bytes(data.read_bytes()[:40])  # truncated
        expected = f"kernel cache: {module} could not be loaded"
    out, err = _simulate(cache, tmp_path / "tmp")
    assert out["psi"] == psi and expected in err
    again, err = _simulate(cache, tmp_path / "tmp")  # healed: the next run loads it quietly
    assert again["psi"] == psi and "kernel cache" not in err
