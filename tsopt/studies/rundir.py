"""Run directories that cannot be hijacked or made contradictory.

- **One owner.** :class:`RunDirLock` holds ``<run dir>/.lock`` (``flock``, released by the
  kernel when the process dies, even by SIGKILL) for the whole run; a second run into the same
  directory is refused.
- **Checks before a run writes.** A completed directory (``results.json``) is not run into again
  unless ``overwrite=true`` (or ``resume=``); a resume must have the config of the run it
  continues (:func:`config_items`, :func:`check_same_config`). These refusals leave the
  directory exactly as it was (no ``failed.json``: it belongs to the run that made it).
- **Data-only checkpoints.** ``checkpoint.json`` holds JSON only (finished results, optimizer
  states as numbers and lists; CMA-ES states as the fitness values told to pycma, replayed on
  resume), so loading one runs no code. A ``checkpoint.pkl`` is never unpickled.
- **An honest history.** On resume ``history.csv`` is cut back to the checkpointed iterations
  (:func:`resume_history`) and a corrupted one is refused, not appended to.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
from collections.abc import Mapping
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from tsopt.studies.tracking.records import HISTORY_FIELDS, code_version, write_atomic

CHECKPOINT = "checkpoint.json"
LEGACY_CHECKPOINT = "checkpoint.pkl"
# version 2 adds "code" (code_version) and holds the resolved config; a version-1 checkpoint is
# read, and its unknown code version is refused unless resume_other_version=true
FORMAT, VERSION = "tsopt-checkpoint", 2
READS = (1, 2)
# Top-level keys that cannot change a result: a resume may differ in them.
NOT_HASHED = ("resume", "overwrite", "resume_other_version", "progress", "tracking", "figures", "plot_points",
              "checkpoint_every", "hydra")


class RunDirError(ValueError):
    """A run directory refused: busy, completed, another config's, or holding a bad file."""


# -- ownership --------------------------------------------------------------------------------
class RunDirLock:
    """Exclusive, non-blocking ownership of a run directory (``<dir>/.lock``, holding the pid)."""

    def __init__(self, directory: Path) -> None:
        self.path = Path(directory) / ".lock"
        self.fd: int | None = None

    def __enter__(self) -> RunDirLock:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX: no locking
            return self
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            owner = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunDirError(
                f"run directory {self.path.parent} is in use by another tsopt process (pid {owner}); wait for it to "
                "end, or give this run its own directory (hydra.run.dir=<new dir>)"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing the descriptor releases the flock
            self.fd = None


# -- the config a run belongs to ----------------------------------------------------------------
def _flatten(node, prefix: str = "") -> dict:
    if isinstance(node, Mapping) and node:
        out = {}
        for k, v in node.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: node}


def config_items(cfg: DictConfig | Mapping) -> dict:
    """The config as ``{dotted.key: value}``, resolved (an interpolation counts with the value it
    has now: ``t_end=${oc.env:TEND,40}`` resumed with another ``TEND`` is another config), without
    the keys in :data:`NOT_HASHED` (whose interpolations, Hydra's among them, are not evaluated)."""
    if isinstance(cfg, DictConfig):
        kept = OmegaConf.masked_copy(cfg, [k for k in cfg if k not in NOT_HASHED])
        tree = OmegaConf.to_container(kept, resolve=True)
    else:
        tree = dict(cfg)
    return _flatten({k: v for k, v in tree.items() if k not in NOT_HASHED})


def config_hash(items: Mapping) -> str:
    return hashlib.sha256(json.dumps(items, sort_keys=True, default=str).encode()).hexdigest()


def _short(v) -> str:
    text = json.dumps(v, default=str)
    return text if len(text) <= 40 else text[:37] + "..."


def config_diff(old: Mapping, new: Mapping) -> list[str]:
    """``key (old there, new here)`` for every differing key; a key under a leaf the other side
    has (``benchmark: null`` against ``benchmark.concepts``) is reported as that leaf."""
    missing = object()
    keys = []
    for k in sorted(set(old) | set(new)):
        if old.get(k, missing) == new.get(k, missing):
            continue
        parts = k.split(".")
        leaf = next((".".join(parts[:i]) for i in range(1, len(parts))
                     if ".".join(parts[:i]) in old or ".".join(parts[:i]) in new), k)
        if leaf not in keys:
            keys.append(leaf)

    def value(d, k):
        if k in d:
            return _short(d[k])
        return "{...}" if any(x.startswith(k + ".") for x in d) else "absent"

    return [f"{k} ({value(old, k)} there, {value(new, k)} here)" for k in keys]


def check_same_config(out: Path, stored: Mapping, items: Mapping, source: str) -> None:
    """Refuse a resume whose config differs from the one ``source`` recorded."""
    if config_hash(stored) == config_hash(items):
        return
    diff = config_diff(stored, items)
    shown = ", ".join(diff[:6]) + (f" and {len(diff) - 6} more" if len(diff) > 6 else "")
    raise RunDirError(
        f"resume={out}: the run there has another config ({source}); differing keys: {shown}; resume with the "
        f"overrides of that run (see {out / 'config.yaml'}) or start a new run directory"
    )


def stored_config(out: Path) -> dict | None:
    """The config items recorded in ``out/config.yaml`` (None when there is none): the fallback of a
    run killed before its first checkpoint, whose interpolations are evaluated now."""
    path = out / "config.yaml"
    if not path.is_file():
        return None
    try:
        return config_items(OmegaConf.load(path))
    except Exception as err:
        raise RunDirError(f"resume={out}: its config.yaml cannot be read ({type(err).__name__}: {err}); "
                          "this is not a run directory tsopt can continue") from None


# -- the code a run belongs to -------------------------------------------------------------------
def _describe(code: Mapping | None) -> str:
    if not code:
        return "unknown code (a checkpoint written before tsopt recorded its code version)"
    commit = code.get("commit") or "no git commit"
    return (f"tsopt {code.get('tsopt')}, commit {str(commit)[:12]}{' with local changes' if code.get('dirty') else ''}, "
            f"sources {code.get('sources')}")


def check_same_code(out: Path, stored: Mapping | None, allow_other: bool) -> bool:
    """Refuse a resume of a checkpoint written by other code unless ``allow_other``
    (``resume_other_version=true``); True where the code differs (and it was allowed)."""
    here = code_version()
    if stored and stored.get("sources") == here["sources"]:
        return False
    if allow_other:
        return True
    raise RunDirError(
        f"resume={out}: its checkpoint was written by other code ({_describe(stored)}; this is {_describe(here)}): "
        "the records would mix two versions. Resume with the code that started it, start a new run directory, or "
        "pass resume_other_version=true to continue anyway (recorded in provenance.json)"
    )


# -- checkpoints --------------------------------------------------------------------------------
def empty_checkpoint(items: Mapping) -> dict:
    return {"format": FORMAT, "version": VERSION, "config_hash": config_hash(items), "config": dict(items),
            "code": code_version(), "done": {}, "lbfgs": {}, "cma": {}}


def _refuse(path: Path, why: str):
    raise RunDirError(f"{path} is not a tsopt checkpoint ({why}); it is not loaded. Start afresh without resume "
                      "(or remove the file), or resume the run directory that wrote it")


def _valid(data, path: Path) -> dict:
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        _refuse(path, "no 'format': 'tsopt-checkpoint' header")
    if data.get("version") not in READS:
        _refuse(path, f"version {data.get('version')!r}, this tsopt reads versions {list(READS)}")
    shapes = {"config_hash": str, "config": dict, "done": dict, "lbfgs": dict, "cma": dict}
    for key, kind in shapes.items():
        if not isinstance(data.get(key), kind):
            _refuse(path, f"'{key}' missing or not a {kind.__name__}")
    for key in ("done", "lbfgs"):
        if not all(isinstance(v, dict) for v in data[key].values()):
            _refuse(path, f"an entry of '{key}' is not an object")
    if not all(isinstance(v, list) and all(isinstance(s, dict) for s in v) for v in data["cma"].values()):
        _refuse(path, "an entry of 'cma' is not a list of objects")
    return data


def load_checkpoint(out: Path) -> dict | None:
    """``out/checkpoint.json`` parsed as data (no code runs) and checked; None if there is none."""
    path = out / CHECKPOINT
    if not path.exists():
        legacy = out / LEGACY_CHECKPOINT
        if legacy.exists():
            raise RunDirError(
                f"{legacy} is a pickle and is not loaded: unpickling a file can run any code in it, and run "
                "directories are shared; this tsopt writes data-only checkpoint.json files. Start the run afresh "
                "(without resume) if you trust nothing in it, or resume a directory written by this version"
            )
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        _refuse(path, f"not valid JSON: {err}")
    return _valid(data, path)


def save_checkpoint(out: Path, data: Mapping) -> None:
    write_atomic(out / CHECKPOINT, json.dumps(data, allow_nan=True, separators=(",", ":")))


def checkpointed_histories(data: Mapping) -> dict[tuple[str, str], list[dict]]:
    """``{(concept, optimizer): history entries}`` of every run a checkpoint holds."""
    out: dict[tuple[str, str], list[dict]] = {}

    def put(label: str, history) -> None:
        concept, _, optimizer = label.rpartition("/")
        out[(concept, optimizer)] = list(history or [])

    for label, state in data["lbfgs"].items():
        put(label, state.get("history"))
    for key, states in data["cma"].items():
        for label, state in zip(key.split("+"), states):
            put(label, state.get("history"))
    for label, result in data["done"].items():
        put(label, result.get("history"))
    return out


# -- history.csv on resume ----------------------------------------------------------------------
def _rows(path: Path) -> list[list[str]]:
    """The data rows of ``history.csv``; raises RunDirError when it is corrupted. A last line
    without its newline (a kill during the write) is dropped: it is never checkpointed."""
    text = path.read_text(errors="replace")
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    try:
        rows = list(csv.reader(io.StringIO(text, newline=""), strict=True))
    except csv.Error as err:
        rows, bad = None, str(err)
    if rows is not None:
        bad = ""
        if not rows or tuple(rows[0]) != HISTORY_FIELDS:
            bad = f"line 1 is not the header {','.join(HISTORY_FIELDS)}"
        else:
            for n, row in enumerate(rows[1:], start=2):
                try:
                    if len(row) != len(HISTORY_FIELDS):
                        raise ValueError
                    int(row[2]), int(row[3]), float(row[4])
                except ValueError:
                    bad = f"line {n} is not a row of {len(HISTORY_FIELDS)} fields ({_short(','.join(row))})"
                    break
    if bad:
        raise RunDirError(f"{path} is corrupted ({bad}); it is not appended to. Move it away and resume again: "
                          "it is rebuilt from the checkpoint")
    return rows[1:]


def resume_history(path: Path, data: Mapping | None) -> None:
    """Cut ``history.csv`` back to the iterations the checkpoint holds (rows after the last
    checkpoint would come again on resume); rebuild it from the checkpoint if it is missing."""
    data = data or {"done": {}, "lbfgs": {}, "cma": {}}
    keep = checkpointed_histories(data)
    if path.exists():
        rows = _rows(path)
        seen: dict[tuple[str, str], int] = {}
        kept = []
        for row in rows:
            key = (row[0], row[1])
            if seen.get(key, 0) < len(keep.get(key, [])):
                seen[key] = seen.get(key, 0) + 1
                kept.append(row)
    else:
        kept = [[c, o] + [e.get(k, "") for k in HISTORY_FIELDS[2:]] for (c, o), h in keep.items() for e in h]
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(HISTORY_FIELDS)
    w.writerows(kept)
    write_atomic(path, buf.getvalue())
