"""Collect every run below a run or multirun directory into one table (CSV and markdown).

    tsopt-gather DIR [--out OUT]

One row per optimization run, with the Hydra overrides of its job, psi, parameters,
evaluations and wall time. A job directory without ``results.json`` is a row too: ``failed``
(with the error from ``failed.json``) or ``incomplete`` (killed, or still running). A job whose
files cannot be read (malformed or ``null`` JSON, a folder where a file belongs, results.json
beside failed.json) is a ``corrupt`` row with the reason; the other rows are written all the
same. A simulation study (no ``runs``) that completed with a failed simulation counts it in
``n_failed``, its reasons in ``error``.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from pathlib import Path

import yaml

from tsopt.studies.tracking.records import write_atomic

MARKERS = ("results.json", "failed.json", "provenance.json", ".hydra/config.yaml")
FIELDS = ("run_dir", "status", "overrides", "experiment", "concept", "optimizer", "psi", "psi_tight",
          "psi_initial", "n_simulations", "n_gradients", "n_failed", "wall_s", "stop_reason", "error")


def find_runs(root: str | Path) -> list[Path]:
    """Job directories below ``root`` (itself included), sorted."""
    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(f"tsopt-gather: {root} does not exist")
    if not root.is_dir():
        raise NotADirectoryError(f"tsopt-gather: {root} is a file, not a run or multirun directory; "
                                 f"give the directory (here perhaps {root.parent})")
    found = {p.parent.parent if p.parent.name == ".hydra" else p.parent
             for m in MARKERS for p in root.rglob(m)}
    return sorted(found)


def _overrides(run: Path) -> str:
    path = run / ".hydra" / "overrides.yaml"
    if not path.exists():
        return ""
    return " ".join(str(o) for o in (yaml.safe_load(path.read_text()) or []))


class _Corrupt(Exception):
    pass


def _json_object(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise _Corrupt(f"{path.name}: {type(err).__name__}: {err}") from None
    if not isinstance(data, dict):
        raise _Corrupt(f"{path.name} holds {type(data).__name__}, not a JSON object")
    return data


def _rows_of(run: Path, base: dict) -> list[dict]:
    res, failed = run / "results.json", run / "failed.json"
    if res.exists():
        if failed.exists():
            raise _Corrupt("results.json and failed.json side by side (a failed re-run over a completed run); "
                           f"failed.json says: {_json_object(failed).get('error', '')}")
        record = _json_object(res)
        runs = record.get("runs", [])
        if not isinstance(runs, list) or not all(isinstance(r, dict) for r in runs):
            raise _Corrupt("results.json: 'runs' is not a list of objects")
        rows = []
        for r in runs:
            row = {**base, "status": "completed", "experiment": record.get("experiment", "")}
            row.update({k: r.get(k) for k in FIELDS if k in r})
            params = r.get("params", {})
            if not isinstance(params, dict):
                raise _Corrupt("results.json: a run's 'params' is not an object")
            row.update({f"param.{k}": v for k, v in params.items()})
            rows.append(row)
        if not runs:  # a simulation study: one record, its simulation may have failed
            row = {**base, "status": record.get("status", "completed"), "experiment": record.get("experiment", "")}
            if "n_failed" in record or "failed" in record:
                row["n_failed"] = int(record.get("n_failed", 1 if record.get("failed") else 0))
            reasons = record.get("reasons") or []
            if row.get("n_failed"):
                row["error"] = "simulation failed: " + ("; ".join(map(str, reasons)) if reasons else "no reason recorded")
            rows.append(row)
        return rows
    if failed.exists():
        return [{**base, "status": "failed", "error": _json_object(failed).get("error", "")}]
    return [{**base, "status": "incomplete", "error": "no results.json: killed or still running"}]


def gather(root: str | Path) -> list[dict]:
    """Rows of every run below ``root``; see the module docstring. One unreadable job is a
    ``corrupt`` row, never the end of the gathering."""
    rows = []
    for run in find_runs(root):
        base = {"run_dir": str(run)}
        try:
            base["overrides"] = _overrides(run)
            rows.extend(_rows_of(run, base))
        except (_Corrupt, OSError, ValueError, TypeError, AttributeError, yaml.YAMLError) as err:
            reason = str(err) if isinstance(err, _Corrupt) else f"{type(err).__name__}: {err}"
            rows.append({**base, "status": "corrupt", "error": reason})
    return rows


def _columns(rows: list[dict]) -> list[str]:
    extra = sorted({k for r in rows for k in r if k not in FIELDS})
    return list(FIELDS) + extra


def to_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=_columns(rows), extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def to_markdown(rows: list[dict]) -> str:
    cols = [c for c in _columns(rows) if c not in ("error",) and any(r.get(c) not in (None, "") for r in rows)]
    cols += ["error"] if any(r.get("error") for r in rows) else []

    def cell(v):
        if isinstance(v, float):
            return f"{v:.6g}"
        return "" if v is None else str(v).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_gathered(rows: list[dict], out: str | Path) -> tuple[Path, Path]:
    """Write ``gathered.csv`` and ``gathered.md`` into ``out``; returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "gathered.csv", to_csv(rows))
    write_atomic(out / "gathered.md", to_markdown(rows))
    return out / "gathered.csv", out / "gathered.md"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="tsopt-gather", description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path, help="a run or multirun directory")
    ap.add_argument("--out", type=Path, default=None, help="where to write gathered.csv/md (default: DIR)")
    args = ap.parse_args(argv)
    try:
        rows = gather(args.dir)
    except (FileNotFoundError, NotADirectoryError) as err:
        print(f"tsopt-gather: error: {err}", file=sys.stderr)
        return 2
    csv_path, md_path = write_gathered(rows, args.out or args.dir)
    n_bad = sum(r["status"] != "completed" for r in rows)
    n_sim = sum(r["status"] == "completed" and bool(r.get("n_failed")) for r in rows)
    print(f"{len(rows)} rows ({n_bad} failed, corrupt or incomplete; {n_sim} completed with failed simulations) "
          f"-> {csv_path}, {md_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
