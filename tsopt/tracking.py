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
import os
import platform
import socket
import subprocess
import sys
import tempfile
from collections.abc import Mapping
from pathlib import Path

HISTORY_FIELDS = ("concept", "optimizer", "iteration", "n_simulations", "psi_best", "elapsed_s")


def write_atomic(path: Path, text: str | bytes) -> None:
    """Write ``path`` via a temporary file in the same folder and a rename (never half-written)."""
    path = Path(path)
    mode = "wb" if isinstance(text, bytes) else "w"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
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


def write_json(path: Path, obj) -> None:
    write_atomic(path, json.dumps(obj, indent=2, allow_nan=False, default=str))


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


def _git_commit() -> dict:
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


def provenance(cfg=None, seeds: Mapping | None = None) -> dict:
    """Versions, git commit, seeds, device and command line of this process."""
    import cma
    import hydra
    import numpy
    import scipy
    import torch
    import torchdiffeq

    import tsopt

    return {
        "tsopt": tsopt.__version__,
        "git": _git_commit(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "torchdiffeq": getattr(torchdiffeq, "__version__", "unknown"),
        "cma": cma.__version__,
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


def _flatten(d: Mapping, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


class MLflowTracker(AbstractTracker):
    """Logs to MLflow: one parent run per study, one child run per optimization run.

    Params (the flattened config; each run's start values), per-iteration metrics
    (``psi_best``, ``n_simulations``), final metrics, and the study's figures and result files
    as artifacts of the parent run.

    Args:
        uri: tracking URI; ``None`` means a local SQLite store ``outputs/mlflow.db`` below the
            working directory (no server needed); give ``http://host:5000`` for a server.
        experiment: MLflow experiment name.

    Needs the optional extra: ``pip install -e ".[mlflow]"``.
    """

    def __init__(self, uri: str | None = None, experiment: str = "tsopt") -> None:
        try:
            from mlflow.tracking import MlflowClient
        except ImportError as err:  # pragma: no cover - depends on the environment
            raise ImportError(
                "tracking=mlflow needs MLflow: pip install -e '.[mlflow]' (mlflow-skinny, sqlalchemy, alembic)"
            ) from err
        if uri is None:
            store = Path.cwd() / "outputs"
            store.mkdir(parents=True, exist_ok=True)
            uri = f"sqlite:///{store / 'mlflow.db'}"
        self.uri = uri
        self.client = MlflowClient(tracking_uri=uri)
        self.experiment = experiment
        self.parent: str | None = None
        self.runs: dict[tuple[str, str], str] = {}

    def _experiment_id(self) -> str:
        exp = self.client.get_experiment_by_name(self.experiment)
        if exp is not None:
            return exp.experiment_id
        location = None
        if self.uri.startswith("sqlite:///"):
            location = (Path(self.uri[len("sqlite:///"):]).parent / "mlartifacts").as_uri()
        return self.client.create_experiment(self.experiment, artifact_location=location)

    def start_study(self, name, config, output_dir):
        self.exp_id = self._experiment_id()
        run = self.client.create_run(self.exp_id, run_name=name, tags={"tsopt.output_dir": str(output_dir)})
        self.parent = run.info.run_id
        for k, v in _flatten(config).items():
            self.client.log_param(self.parent, k[:250], str(v)[:500])

    def start_run(self, concept, optimizer, params):
        tags = {"mlflow.parentRunId": self.parent, "concept": concept, "optimizer": optimizer}
        run = self.client.create_run(self.exp_id, run_name=f"{concept}/{optimizer}", tags=tags)
        self.runs[(concept, optimizer)] = run.info.run_id
        for k, v in params.items():
            self.client.log_param(run.info.run_id, f"start.{k}", v)

    def log_iteration(self, concept, optimizer, entry):
        rid = self.runs.get((concept, optimizer))
        if rid is None:
            return
        step = int(entry["iteration"])
        self.client.log_metric(rid, "psi_best", float(entry["psi_best"]), step=step)
        self.client.log_metric(rid, "n_simulations", float(entry["n_simulations"]), step=step)

    def end_run(self, concept, optimizer, result):
        rid = self.runs[(concept, optimizer)]
        for k, v in result["params"].items():
            self.client.log_param(rid, f"opt.{k}", v)
        for key in ("psi", "psi_initial", "psi_tight", "psi_initial_tight", "n_simulations", "n_gradients",
                    "n_failed", "wall_s"):
            if result.get(key) is not None:
                self.client.log_metric(rid, key, float(result[key]))
        self.client.set_tag(rid, "stop_reason", str(result["stop_reason"])[:5000])
        self.client.set_terminated(rid, "FINISHED")

    def end_study(self, output_dir, status):
        if self.parent is None:
            return
        for path in sorted(Path(output_dir).iterdir()):
            if path.suffix in (".png", ".json", ".md", ".csv", ".yaml"):
                self.client.log_artifact(self.parent, str(path))
        for rid in self.runs.values():
            if self.client.get_run(rid).info.status == "RUNNING":
                self.client.set_terminated(rid, status)
        self.client.set_terminated(self.parent, status)
