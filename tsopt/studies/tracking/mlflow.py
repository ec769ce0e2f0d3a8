"""MLflow as an observer of a study (``tracking=mlflow``): a parent run per study, a child run per
optimization; a tracking failure is a warning, never the end of the run."""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Mapping
from pathlib import Path
from urllib.parse import urlparse

from tsopt.studies.tracking.records import AbstractTracker

log = logging.getLogger("tsopt")


def _retry_locked(fn, budget_s: float, *args, **kwargs):
    """``fn(*args, **kwargs)``, retried with exponential backoff while a SQLite store answers
    ``database is locked`` (another process holds it), for up to ``budget_s`` seconds."""
    deadline, delay = time.monotonic() + float(budget_s), 0.05
    while True:
        try:
            return fn(*args, **kwargs)
        except Exception as err:
            if "database is locked" not in str(err) or time.monotonic() + delay > deadline:
                raise
            time.sleep(delay)
            delay = min(2 * delay, 2.0)


class _Retrying:
    """The MLflow client with every call under :func:`_retry_locked`."""

    def __init__(self, client, budget_s: float) -> None:
        self._client, self._budget = client, float(budget_s)

    def __getattr__(self, name):
        fn = getattr(self._client, name)
        if not callable(fn):
            return fn
        return lambda *args, **kwargs: _retry_locked(fn, self._budget, *args, **kwargs)


class _FileLock:
    """A blocking ``flock`` on ``path`` (no-op where there is no fcntl)."""

    def __init__(self, path: Path) -> None:
        self.path, self.fd = Path(path), None

    def __enter__(self):
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            return self
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        fcntl.flock(self.fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def check_reachable(uri: str, timeout_s: float) -> None:
    """Raise ``ConnectionError`` within ``timeout_s`` when an http(s) tracking server does not
    accept connections (MLflow itself would retry for minutes)."""
    url = urlparse(uri)
    if url.scheme not in ("http", "https"):
        return
    port = url.port or (443 if url.scheme == "https" else 80)
    try:
        socket.create_connection((url.hostname, port), timeout=timeout_s).close()
    except OSError as err:
        raise ConnectionError(f"tracking.uri={uri} is unreachable within {timeout_s:g} s ({err})") from None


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
        retry_s: how long a call retries while a SQLite store is locked by another process.
        connect_timeout_s: an http(s) server that does not accept a connection within this is
            reported unreachable at once (MLflow's own HTTP retries are capped to 2 tries of
            10 s unless ``MLFLOW_HTTP_REQUEST_MAX_RETRIES`` / ``_TIMEOUT`` are set).

    A SQLite store's schema and the experiment are created under a file lock
    (``<db>.lock``), so that parallel jobs starting on a fresh store do not race. Use it through
    :class:`ObservedTracker` (the study does), so that no tracking failure ends a run.

    Needs the optional extra: ``pip install -e ".[mlflow]"``.
    """

    def __init__(self, uri: str | None = None, experiment: str = "tsopt", retry_s: float = 60.0,
                 connect_timeout_s: float = 3.0) -> None:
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
        self.experiment = experiment
        self.parent: str | None = None
        self.runs: dict[tuple[str, str], str] = {}
        check_reachable(uri, float(connect_timeout_s))
        os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "2")
        os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "10")
        self.db = Path(uri[len("sqlite:///"):]) if uri.startswith("sqlite:///") else None
        if self.db is not None:
            self.db.parent.mkdir(parents=True, exist_ok=True)
            with _FileLock(self.db.with_name(self.db.name + ".lock")):  # schema and experiment once
                self.client = _Retrying(_retry_locked(MlflowClient, retry_s, tracking_uri=uri), retry_s)
                self.exp_id = self._experiment_id()
        else:
            self.client = _Retrying(MlflowClient(tracking_uri=uri), retry_s)
            self.exp_id = self._experiment_id()

    def _experiment_id(self) -> str:
        exp = self.client.get_experiment_by_name(self.experiment)
        if exp is not None:
            return exp.experiment_id
        location = None if self.db is None else (self.db.parent / "mlartifacts").as_uri()
        try:
            return self.client.create_experiment(self.experiment, artifact_location=location)
        except Exception:
            exp = self.client.get_experiment_by_name(self.experiment)  # another job created it meanwhile
            if exp is None:
                raise
            return exp.experiment_id

    def start_study(self, name, config, output_dir):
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
        if entry["psi_best"] is not None:  # None: no feasible design yet (a constrained run)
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

    def update_run(self, concept, optimizer, metrics):
        rid = self.runs.get((concept, optimizer))  # None: a run finished before a resume, in another process
        if rid is None:
            return
        for key, value in metrics.items():
            if value is not None:
                self.client.log_metric(rid, key, float(value))  # an ended run still takes metrics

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
