"""Run records: atomic result files, the per-iteration history CSV, provenance, trackers.

A run directory holds ``config.yaml`` (the composed config), ``provenance.json`` (versions,
git commit, seed, device), ``history.csv`` (one row per optimizer iteration, appended and
flushed as it happens, so a killed run leaves a valid partial history), and at the end
``results.json`` / ``results.md``. A run that raised leaves ``failed.json`` with the error and
no ``results.json``. Trackers (``tracking=mlflow``) receive the same events.
"""

from __future__ import annotations

import abc
import csv
import datetime as _dt
import json
import logging
import math
import os
import platform
import re
import secrets
import socket
import subprocess
import sys
from collections.abc import Callable, Mapping
from pathlib import Path

log = logging.getLogger("tsopt")

HISTORY_FIELDS = ("concept", "optimizer", "iteration", "n_simulations", "psi_best", "elapsed_s")


#: the name of :func:`write_atomic`'s temporary file, ``.<name>.<16 hex digits>.tmp`` (a kill
#: between its creation and the rename leaves one behind; a run removes them from its directory)
TEMPORARY = re.compile(r"\..+\.[0-9a-f]{16}\.tmp")


def write_atomic(path: Path, text: str | bytes) -> None:
    """Write ``path`` via a temporary file in the same folder and a rename (never half-written).

    The file gets the permissions of any other file the run writes (``0o666`` less the umask);
    ``tempfile.mkstemp`` would make it ``0o600`` whatever the umask.
    """
    path = Path(path)
    mode = "wb" if isinstance(text, bytes) else "w"
    tmp = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, mode) as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def json_safe(obj):
    """``obj`` with every non-finite float (NaN, inf) as ``None``: JSON has no such numbers, and a
    record that holds one (a failed design's psi) must still be written. Where a value is
    ``None`` for a reason, the record carries the reason beside it (``psi_tight_failure``, ...)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def write_json(path: Path, obj) -> None:
    write_atomic(path, json.dumps(json_safe(obj), indent=2, allow_nan=False, default=str))


class HistoryCSV:
    """Appends one row per optimizer iteration to ``history.csv`` and flushes it at once."""

    def __init__(self, path: Path, keep: bool = False) -> None:
        self.path = Path(path)
        if not keep or not self.path.exists():
            with open(self.path, "w", newline="") as fh:
                csv.writer(fh).writerow(HISTORY_FIELDS)

    def __call__(self, concept: str, optimizer: str, entry: Mapping) -> None:
        row = [concept, optimizer] + [entry.get(k, "") for k in HISTORY_FIELDS[2:]]
        with open(self.path, "a", newline="") as fh:
            csv.writer(fh).writerow(row)
            fh.flush()
            os.fsync(fh.fileno())


def git_commit() -> dict:
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        if commit.returncode != 0:
            return {"commit": None, "dirty": None}
        # only the code and configs decide a result: a run writing into a tracked results folder
        # (experiments/pendulum/run) must not mark its own provenance dirty
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--",
                                ":/tsopt", ":/conf", ":/pyproject.toml"], cwd=here,
                               capture_output=True, text=True, timeout=5)
        return {"commit": commit.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def source_digest() -> str:
    """sha1 (12 hex digits) of every tsopt source file on disk, in path order: which code a process
    imported (with the git commit: whether uncommitted changes were in it), and whether the files
    changed during a long run (compare the digest at its start and its end)."""
    import hashlib

    root = Path(__file__).resolve().parents[2]
    digest = hashlib.sha1()
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:12]


def code_version() -> dict:
    """What code this process runs: the tsopt version, the git commit (and whether tsopt's files
    differ from it) and the digest of every tsopt source file (:func:`source_digest`), which
    decides: two processes with the same digest run the same code."""
    import tsopt

    return {"tsopt": tsopt.__version__, **git_commit(), "sources": source_digest()}


def provenance(cfg=None, seeds: Mapping | None = None) -> dict:
    """Versions, git commit, seeds, device and command line of this process."""
    import importlib.metadata

    import hydra
    import numpy
    import scipy
    import torch
    import torchdiffeq

    import tsopt

    return {
        "tsopt": tsopt.__version__,
        "git": git_commit(),
        "sources": source_digest(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "torchdiffeq": getattr(torchdiffeq, "__version__", "unknown"),
        "cma": importlib.metadata.version("cma"),  # its metadata, not an import: cma costs ~0.5 s to import
        "hydra": hydra.__version__,
        "device": None if cfg is None else str(cfg.device),
        "torch_threads": torch.get_num_threads(),
        "seeds": dict(seeds or {}),
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "argv": list(sys.argv),
        "started": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }


class AbstractTracker(abc.ABC):
    """Receives a study's events (the contract of ``tracking=...``)."""

    @abc.abstractmethod
    def start_study(self, name: str, config: Mapping, output_dir: Path) -> None:
        """A study begins (``config``: the composed config as a plain dict)."""

    @abc.abstractmethod
    def start_run(self, concept: str, optimizer: str, params: Mapping) -> None:
        """One optimization run of the study begins."""

    @abc.abstractmethod
    def log_iteration(self, concept: str, optimizer: str, entry: Mapping) -> None:
        """One history entry (``iteration``, ``n_simulations``, ``psi_best``, ``elapsed_s``)."""

    @abc.abstractmethod
    def end_run(self, concept: str, optimizer: str, result: Mapping) -> None:
        """A run ended with its result record."""

    def update_run(self, concept: str, optimizer: str, metrics: Mapping) -> None:  # noqa: B027 - an optional event
        """Metrics of an ended run computed after it (the tight re-evaluation's ``psi_tight``,
        ``psi_initial_tight``; ``None`` values are skipped). Optional: a tracker that keeps no
        per-run record inherits this no-op."""

    @abc.abstractmethod
    def end_study(self, output_dir: Path, status: str) -> None:
        """The study ended (``status``: ``FINISHED`` or ``FAILED``); log its files."""


class NullTracker(AbstractTracker):
    """``tracking=none``: the run directory is the whole record."""

    def start_study(self, name, config, output_dir):
        pass

    def start_run(self, concept, optimizer, params):
        pass

    def log_iteration(self, concept, optimizer, entry):
        pass

    def end_run(self, concept, optimizer, result):
        pass

    def end_study(self, output_dir, status):
        pass


class ObservedTracker(AbstractTracker):
    """A tracker as an observer: building it or any of its calls may fail (a missing package, an
    unreachable server, a locked or broken store); the failure is a warning, tracking stops for
    the rest of the run, and the run goes on with all its local files.

    Args:
        factory: builds the tracker (e.g. ``lambda: instantiate(cfg.tracking)``).
    """

    def __init__(self, factory: Callable[[], AbstractTracker]) -> None:
        self.inner: AbstractTracker | None = None
        self.error: str | None = None
        try:
            self.inner = factory()
        except Exception as err:
            self._failed("setting up the tracker", err)

    def _failed(self, what: str, err: BaseException) -> None:
        cause = err.__cause__ if err.__cause__ is not None else err
        self.error = f"{type(cause).__name__}: {str(cause).splitlines()[0] if str(cause) else ''}"
        self.inner = None
        log.warning("tracking: %s failed (%s); the run goes on without tracking, its run directory is complete",
                    what, self.error)

    def _call(self, name: str, *args) -> None:
        if self.inner is None:
            return
        try:
            getattr(self.inner, name)(*args)
        except Exception as err:
            self._failed(name, err)

    def start_study(self, name, config, output_dir):
        self._call("start_study", name, config, output_dir)

    def start_run(self, concept, optimizer, params):
        self._call("start_run", concept, optimizer, params)

    def log_iteration(self, concept, optimizer, entry):
        self._call("log_iteration", concept, optimizer, entry)

    def end_run(self, concept, optimizer, result):
        self._call("end_run", concept, optimizer, result)

    def update_run(self, concept, optimizer, metrics):
        self._call("update_run", concept, optimizer, metrics)

    def end_study(self, output_dir, status):
        self._call("end_study", output_dir, status)
