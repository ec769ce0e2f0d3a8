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

import contextlib
import functools
import hashlib
import logging
import os
import stat
import sys
import tempfile
import threading
import time
import types
from pathlib import Path

import numpy as np

from tsopt.integrate.trace import TracedModel

log = logging.getLogger("tsopt")

#: member status codes (as in the DOP853 template) and their reasons
OK, INVALID, TOO_SMALL, BUDGET, NONFINITE, WALL = 0, 1, 2, 3, 4, 5
ZERO_DIVISION = 6  # set in Python (dop853.solve_batch): numba's complex division raised
REASONS = {
    ZERO_DIVISION: "division by zero in the model's complex arithmetic (complex-step tangents)",
    TOO_SMALL: "DOP853: required step size is less than spacing between numbers",
    BUDGET: "DOP853: step budget spent (solver.max_steps={max_steps})",
    NONFINITE: "non-finite initial state or right-hand side at the start",
    WALL: "DOP853: wall-time budget spent (solver.max_wall_s={max_wall_s})",
}
MODES = ("values", "complex", "symbolic", "dual", "second_order")
_TEMPLATE = Path(__file__).with_name("_dop853_template.py")
_MODULES: dict[tuple[str, str], object] = {}  # (trace digest, mode) -> module
_BY_NAME: dict[str, object] = {}  # module name -> module (traces that differ only in constants share one)
_LOCK = threading.Lock()
_ANNOUNCED: set[Path] = set()  # fallback cache directories already announced

#: the right-hand side of the second-order kernels, appended to the kernel template
_SOFWD = '''
@numba.njit(cache=True, error_model="numpy")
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


def untrusted(directory: Path) -> str:
    """Why tsopt must not load code or pickles from ``directory`` (``""``: it may): numba loads
    its cached machine code from pickles there, so the directory (and its ``__pycache__``, where
    the pickles are) must be a real directory owned by this user and writable by nobody else,
    checked with ``lstat`` (a symbolic link is refused, not followed)."""
    for d in (directory, directory / "__pycache__"):
        try:
            st = os.lstat(d)
        except FileNotFoundError:
            continue  # numba creates __pycache__ itself, with this user's umask
        if stat.S_ISLNK(st.st_mode):
            return f"{d} is a symbolic link"
        if not stat.S_ISDIR(st.st_mode):
            return f"{d} is not a directory"
        if st.st_uid != os.getuid():
            return f"{d} is owned by uid {st.st_uid}, not by this user (uid {os.getuid()})"
        if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
            return f"{d} is writable by group or others (mode {stat.S_IMODE(st.st_mode):o})"
    return ""


def _writable(directory: Path) -> bool:
    try:
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        probe = directory / f".probe-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
        return True
    except OSError:
        return False


def usable_directory(directory: Path) -> Path:
    """``directory`` (created, 0700), where this user can write it and it is trusted
    (:func:`untrusted`); else the per-user ``<tmp>/tsopt-kernels-<uid>`` (created 0700, trusted
    likewise), else a fresh private temporary directory: the kernels then compile again in this
    process. A fallback is announced once with the reason and the directory used."""
    why = untrusted(directory) if _writable(directory) else f"{directory} cannot be created or written"
    if not why:
        return directory
    fallback = Path(tempfile.gettempdir()) / f"tsopt-kernels-{os.getuid()}"
    why_fallback = untrusted(fallback) if _writable(fallback) else f"{fallback} cannot be created or written"
    if not why_fallback:
        chosen = fallback
    else:
        why, chosen = f"{why}; {why_fallback}", _private_directory()
    if chosen not in _ANNOUNCED:
        _ANNOUNCED.add(chosen)
        log.warning("kernel cache: %s; using %s", why, chosen)
    return chosen


@functools.cache
def _private_directory() -> Path:
    return Path(tempfile.mkdtemp(prefix="tsopt-kernels-"))  # 0700, new: nobody else's files


@functools.cache
def _template() -> str:
    return _TEMPLATE.read_text()


def module_source(traced: TracedModel, mode: str, template: str | None = None) -> str:
    """The kernel module of ``traced`` in ``mode``: the model's code, the template, the binding.
    ``template``: another DOP853 template's text (experiments/benchmarks/compile_time.py compares
    two); None: the engine's."""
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
    # the values and complex-step kernels do not depend on which parameters carry tangents (the
    # trace's constants): keyed by the model's code alone, the concepts of one model share them
    digest = traced.digest if mode in ("symbolic", "second_order", "dual") else hashlib.sha1(traced.source.encode()).hexdigest()
    return (
        f"# generated by tsopt.integrate.backends.numba.kernels: {digest} {header}\n"
        f"import numba\n{traced.source}{extra}\n\nN = {traced.n}\nNF = {traced.nf}\n"
        "ext = numba.njit(cache=True, error_model='numpy')(ext)\n"
        "valid = numba.njit(cache=True, error_model='numpy')(valid)\n\n"
        f"{_template() if template is None else template}\n{binding}"
    )


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)  # concurrent jobs write the same text: any winner is right


def _module_name(source: str) -> str:
    return "tsopt_kernel_" + hashlib.sha1(source.encode()).hexdigest()[:16]


def _import(source: str):
    """Import ``source`` as the module ``tsopt_kernel_<digest>``. The module runs the source in
    memory, never a file's contents (a file planted in the cache cannot run); the file written
    into the kernel cache (:func:`usable_directory`) is what numba keys its disk cache of machine
    code on, so a later process compiles nothing. A cached file that differs from the source
    (corrupted) is rewritten, with a line naming it."""
    name = _module_name(source)
    path = usable_directory(cache_dir()) / f"{name}.py"
    data = source.encode()
    try:
        on_disk = path.read_bytes()
    except FileNotFoundError:
        on_disk = None
    if on_disk != data:
        if on_disk is not None:
            log.warning("kernel cache: %s does not hold its generated source (corrupted?); rewriting it", path)
        _write_atomic(path, source)
    module = types.ModuleType(name)
    module.__file__ = str(path)  # numba's cache locator and stamp read the source file's path and mtime
    sys.modules[name] = module  # numba's cache looks the module up by name
    exec(compile(source, str(path), "exec"), module.__dict__)  # noqa: S102 - tsopt's own generated code
    return module


def _evict(module) -> list[Path]:
    """Remove the numba cache files of ``module`` (``__pycache__/<name>.*``); the removed paths."""
    folder = Path(module.__file__).parent / "__pycache__"
    removed = []
    for f in folder.glob(module.__name__ + ".*"):
        with contextlib.suppress(OSError):
            f.unlink()
            removed.append(f)
    return removed


def _warm(module, mode: str, width: int) -> None:
    """Load (or compile) the module's machine code now, with inputs of the types the solves pass
    (``width`` packed parameters, one tangent direction): a corrupted cache file fails here, where
    :func:`load` repairs it, not in the middle of a study. With a step budget of 0 nothing is
    integrated."""
    m1 = module.N + module.NF
    real, cplx = np.float64, np.complex128
    P, m = {
        "values": (np.zeros((1, width), dtype=real), m1),
        "symbolic": (np.zeros((1, 2, width), dtype=real), 2 * m1),
        "dual": (np.zeros((1, 2, width), dtype=real), 2 * m1),
        "complex": (np.zeros((1, 1, width), dtype=cplx), 2 * m1),
        "second_order": (np.zeros((1, 2, width + 1), dtype=cplx), 3 * m1),
    }[mode]
    PV, Y0, t = np.zeros((1, width)), np.ones((1, m)), np.array([0.0, 1.0])
    out = np.empty((1, 2, m))
    status, nfev, steps = (np.empty(1, dtype=np.int64) for _ in range(3))
    calls = [(module.solve_range, (Y0, P, PV, t, 1e-8, 1e-10, 0, 0.0, m, 0, 1, out, status, nfev, steps))]
    if mode == "symbolic":  # the implicit methods call these from Python
        calls += [(module.ext, (0.0, Y0[0, :m1].copy(), PV[0].copy(), np.empty(m1))),
                  (module.valid, (Y0[0, :m1].copy(), PV[0].copy())),
                  (module.jvp, (0.0, Y0[0].copy(), P[0].copy(), np.empty(m)))]
    with np.errstate(all="ignore"):
        for fn, args in calls:
            try:
                fn(*args)
            except ArithmeticError:  # a complex zero divisor of the dummy inputs (numba's complex division raises
                # under any error model): the model's code ran, so it loaded
                pass


def load(traced: TracedModel, mode: str):
    """The kernel module of ``traced`` in ``mode`` (its ``solve_range``, ``ext``, ``valid`` and
    ``jvp``/``dual`` where generated): compiled once per model and machine (numba's disk
    cache), loaded once per process; a later call costs one dictionary look-up. A cached
    machine-code file that fails to load (corrupted, truncated) is removed and the kernel
    compiled again, with a line naming the files."""
    key = (traced.digest, mode)
    with _LOCK:  # the first jvp_source adds the chain-rule factors to the trace's graph
        if key not in _MODULES:
            source = module_source(traced, mode)
            name = _module_name(source)
            if name not in _BY_NAME:  # traces that differ only in constants share one module
                _BY_NAME[name] = _build(source, traced, mode)
            _MODULES[key] = _BY_NAME[name]
        return _MODULES[key]


def _build(source: str, traced: TracedModel, mode: str):
    """Import (and so compile, or read from numba's cache) the module of ``source`` and warm it."""
    # one process compiles a kernel, the others wait and load its cache (parallel test
    # workers, a joblib sweep's jobs): the same machine code, compiled once
    t0 = time.perf_counter()
    with _compile_lock(source):
        module = _import(source)
        try:
            _warm(module, mode, len(traced.keys))
        except Exception as err:  # whatever numba's loader raised on a bad file: repair, once
            removed = _evict(module)
            log.warning("kernel cache: %s could not be loaded (%s: %s); removed %s and compiling it again",
                        module.__file__, type(err).__name__, err, [str(f) for f in removed] or "nothing")
            module = _import(source)
            _warm(module, mode, len(traced.keys))
    log.debug("kernel %s (%s, %d states): ready in %.2f s (compiled, or read from numba's cache in %s)",
              module.__name__, mode, traced.n, time.perf_counter() - t0, Path(module.__file__).parent)
    return module


@contextlib.contextmanager
def _compile_lock(source: str):
    """An exclusive ``flock`` on ``<cache>/<module>.lock`` while a kernel is imported and warmed."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock, every process compiles (correct, slower)
        yield
        return
    fd = os.open(usable_directory(cache_dir()) / f"{_module_name(source)}.lock", os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def loaded() -> list[str]:
    """The names of the kernel modules this process loaded (compiled or read from the disk cache),
    one per compiled kernel: what the tests count to check that a changed constant reuses one."""
    with _LOCK:
        return sorted(_BY_NAME)


def numba_threads() -> int:
    import numba  # numba's import costs ~0.3 s; only the compiled path needs it

    return int(numba.get_num_threads())
