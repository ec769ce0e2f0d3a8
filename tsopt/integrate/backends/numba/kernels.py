"""The compiled kernels of a traced model: generated modules, compiled by numba, cached on disk.

One kernel module per traced model and mode, written into the kernel cache directory and
imported (numba's disk cache finds its machine code by the module's name, so a later process
compiles nothing), loaded once per process. The modes (what the DOP853 template integrates):

- ``"values"``: ``[x, q]`` with the traced ``ext``;
- ``"complex"``: ``[x, q, S, S_q]`` by the complex step of ``ext`` (``fwd``, one complex
  evaluation per direction);
- ``"symbolic"``: the same with the generated forward-mode code ``jvp`` (the values once, then
  every direction's tangent in real arithmetic);
- ``"dual"``: ``jvp`` for one direction per member, emitted in one pass (fewer live values);
- ``"second_order"``: ``[x, q, S, S_q, W, W_q]``, the complex step along a direction over
  ``jvp`` (``sofwd``, :mod:`tsopt.integrate.sensitivities.second_order`).

Every module also exposes ``ext``, ``valid`` and ``jvp`` (where generated) for the implicit
methods (:mod:`tsopt.integrate.backends.numba.implicit`).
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

from tsopt.integrate.trace import TracedModel

#: member status codes (as in the DOP853 template) and their reasons
OK, INVALID, TOO_SMALL, BUDGET, NONFINITE, WALL = 0, 1, 2, 3, 4, 5
REASONS = {
    TOO_SMALL: "DOP853: required step size is less than spacing between numbers",
    BUDGET: "DOP853: step budget spent (solver.max_steps={max_steps})",
    NONFINITE: "non-finite initial state or right-hand side at the start",
    WALL: "DOP853: wall-time budget spent (solver.max_wall_s={max_wall_s})",
}
MODES = ("values", "complex", "symbolic", "dual", "second_order")
_TEMPLATE = Path(__file__).with_name("_dop853_template.py")
_MODULES: dict[tuple[str, str], object] = {}
_LOCK = threading.Lock()

#: the right-hand side of the second-order kernels, appended to the kernel template
_SOFWD = '''
@numba.njit(cache=True)
def sofwd(t, s, pc, out):
    """[x, q, S, S_q, W, W_q]': the complex step along v over the traced forward-mode code."""
    h = pc.shape[0] - 1
    npar = pc.shape[1] - h
    m1 = N + NF
    M1 = m1 * (1 + h)
    z = np.empty(M1, dtype=np.complex128)
    g = np.empty(M1, dtype=np.complex128)
    for i in range(N):
        sv = 0.0
        for j in range(h):
            sv += pc[0, npar + j].real * s[m1 + j * N + i]
        z[i] = complex(s[i], COMPLEX_STEP * sv)
    for i in range(NF):
        z[N + i] = s[N + i]
    for i in range(M1 - m1):
        z[m1 + i] = complex(s[m1 + i], COMPLEX_STEP * s[M1 + i])
    jvp(t, z, pc, g)
    for i in range(M1):
        out[i] = g[i].real
    for i in range(M1 - m1):
        out[M1 + i] = g[m1 + i].imag / COMPLEX_STEP


f = sofwd
'''


def cache_dir() -> Path:
    """Where generated kernel modules and numba's machine-code cache live:
    ``$TSOPT_KERNEL_CACHE``, else ``$XDG_CACHE_HOME/tsopt/kernels`` (``~/.cache/...``)."""
    env = os.environ.get("TSOPT_KERNEL_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "tsopt" / "kernels"


def usable_directory(directory: Path) -> Path:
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


def module_source(traced: TracedModel, mode: str) -> str:
    """The kernel module of ``traced`` in ``mode``: the model's code, the template, the binding."""
    if mode not in MODES:
        raise ValueError(f"kernel mode {mode!r} is unknown; allowed: {list(MODES)}")
    header = f"forward={mode != 'values'}"
    extra = ""
    if mode in ("symbolic", "second_order"):
        if traced.jvp_source is None:
            raise ValueError(f"kernel mode {mode!r} needs the generated forward-mode code, which this model has not "
                             "(an op without a derivative rule)")
        header += " tangents=symbolic" if mode == "symbolic" else " second_order"
        # numpy's error model: a tangent's 1 / sqrt(0) is inf, not an exception in the batch loop
        extra = f"\n\n{traced.jvp_source}\n\n\njvp = numba.njit(cache=True, error_model='numpy')(jvp)\n"
    elif mode == "dual":
        header += " tangents=dual"
        extra = f"\n\n{traced.dual_source}\n\n\ndual = numba.njit(cache=True, error_model='numpy')(dual)\n"
    binding = {"values": "\nf = ext\n", "complex": "\nf = fwd\n", "symbolic": "\nf = jvp\n", "dual": "\nf = dual\n",
               "second_order": _SOFWD}[mode]
    return (
        f"# generated by tsopt.integrate.backends.numba.kernels: {traced.digest} {header}\n"
        f"import numba\n{traced.source}{extra}\n\nN = {traced.n}\nNF = {traced.nf}\n"
        "ext = numba.njit(cache=True)(ext)\nvalid = numba.njit(cache=True)(valid)\n\n"
        f"{_template()}\n{binding}"
    )


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)  # concurrent jobs write the same text: any winner is right


def _import(source: str):
    """Import ``source`` as the module ``tsopt_kernel_<digest>``, written to the kernel cache
    first where it is not there yet."""
    name = "tsopt_kernel_" + hashlib.sha1(source.encode()).hexdigest()[:16]
    path = usable_directory(cache_dir()) / f"{name}.py"
    if not path.exists() or path.read_text() != source:
        _write_atomic(path, source)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # numba's cache looks the module up by name
    spec.loader.exec_module(module)
    return module


def load(traced: TracedModel, mode: str):
    """The kernel module of ``traced`` in ``mode`` (its ``solve_batch``, ``ext``, ``valid`` and
    ``jvp``/``dual`` where generated): compiled once per model and machine (numba's disk
    cache), loaded once per process; a later call costs one dictionary look-up."""
    key = (traced.digest, mode)
    with _LOCK:  # the first jvp_source adds the chain-rule factors to the trace's graph
        if key not in _MODULES:
            _MODULES[key] = _import(module_source(traced, mode))
        return _MODULES[key]


def loaded() -> list[tuple[str, str]]:
    """``(digest, mode)`` of every kernel module this process loaded (compiled or read from the
    disk cache): what the tests count to check that a changed constant reuses a kernel."""
    with _LOCK:
        return list(_MODULES)


def numba_threads() -> int:
    import numba  # numba's import costs ~0.3 s; only the compiled path needs it

    return int(numba.get_num_threads())
