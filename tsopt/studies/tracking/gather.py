"""Collect every run below a run or multirun directory into one table (CSV and markdown).

    tsopt-gather DIR [--out OUT]

One row per optimization run, with the Hydra overrides of its job, psi, parameters,
evaluations and wall time. A job directory without ``results.json`` is a row too: ``failed``
(with the error from ``failed.json``) or ``incomplete`` (killed, or still running). A job whose
files cannot be read (malformed or ``null`` JSON, a folder where a file belongs, results.json
beside failed.json, a number field such as ``n_failed`` or ``psi`` that is not a number) is a
``corrupt`` row with the reason; the other rows are written all the same. Numbers written as
strings (``"n_failed": "0"``) are read as numbers. A simulation study (no ``runs``) that
completed with a failed simulation counts it in ``n_failed``, its reasons in ``error``.
A directory name that is not UTF-8 is shown with its odd bytes escaped (``bad\\xff``); the
tables are always valid UTF-8.

Exits 0 when the tables are written, and 2 with a one-line error, writing nothing, when DIR
does not exist, is a file, holds no run (no results.json, failed.json, provenance.json or
.hydra/config.yaml below it), or the tables cannot be written there (then give ``--out``).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import sys
from pathlib import Path

import yaml

from tsopt.studies.tracking.records import write_atomic

MARKERS = ("results.json", "failed.json", "provenance.json", ".hydra/config.yaml")
INT_FIELDS = ("n_simulations", "n_gradients", "n_failed")
FLOAT_FIELDS = ("psi", "psi_tight", "psi_initial", "wall_s")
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


def readable(path: str | Path) -> str:
    """``path`` as text that encodes to UTF-8: bytes of a name that are not UTF-8 (which Python
    carries as lone surrogates) become ``\\xNN``."""
    return os.fsencode(path).decode("utf-8", "backslashreplace")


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


def _number(key: str, value, integer: bool):
    """``value`` of the results.json field ``key`` as a number (``None`` stays ``None``): a
    number written as a string counts; anything else, or a count that is not a whole number
    >= 0, is corrupt."""
    num = value
    if isinstance(value, str):
        try:
            num = float(value)
        except ValueError:
            pass
    if num is not None and (isinstance(num, bool) or not isinstance(num, (int, float))):
        raise _Corrupt(f"results.json: {key!r} is {value!r}, not a number")
    if integer and num is not None:
        if not (math.isfinite(num) and num == int(num) and num >= 0):
            raise _Corrupt(f"results.json: {key!r} is {value!r}, not a count (a whole number >= 0)")
        num = int(value) if isinstance(value, int) or str(value).strip().isdigit() else int(num)
    return num


def _numbers(row: dict) -> dict:
    for key in INT_FIELDS + FLOAT_FIELDS:
        if key in row:
            row[key] = _number(key, row[key], key in INT_FIELDS)
    return row


def _failed_count(record: dict) -> int:
    """Failed simulations of a simulation study: ``n_failed``, else 1 or 0 from ``failed``."""
    if "n_failed" in record:
        return _number("n_failed", record["n_failed"], integer=True) or 0
    failed = record["failed"]
    if isinstance(failed, str) and failed.strip().lower() in ("true", "false"):
        return int(failed.strip().lower() == "true")
    if failed in (None, True, False, 0, 1):
        return int(bool(failed))
    raise _Corrupt(f"results.json: 'failed' is {failed!r}, not true or false")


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
            rows.append(_numbers(row))
        if not runs:  # a simulation study: one record, its simulation may have failed
            row = {**base, "status": record.get("status", "completed"), "experiment": record.get("experiment", "")}
            if "n_failed" in record or "failed" in record:
                row["n_failed"] = _failed_count(record)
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
        base = {"run_dir": readable(run)}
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
    cols = [c for c in _columns(rows)
            if c in ("run_dir", "status") or (c != "error" and any(r.get(c) not in (None, "") for r in rows))]
    cols += ["error"] if any(r.get("error") for r in rows) else []

    def cell(v):
        if isinstance(v, float):
            return f"{v:.6g}"
        return "" if v is None else str(v).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _utf8(text: str) -> bytes:
    # a lone surrogate (a "\udcff" escape in a record) is written as the six characters \udcff
    return text.encode("utf-8", "backslashreplace")


def write_gathered(rows: list[dict], out: str | Path) -> tuple[Path, Path]:
    """Write ``gathered.csv`` and ``gathered.md`` (UTF-8) into ``out``; returns their paths.
    No rows give a header-only table each."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "gathered.csv", _utf8(to_csv(rows)))
    write_atomic(out / "gathered.md", _utf8(to_markdown(rows)))
    return out / "gathered.csv", out / "gathered.md"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="tsopt-gather", description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path, help="a run or multirun directory")
    ap.add_argument("--out", type=Path, default=None, help="where to write gathered.csv/md (default: DIR)")
    args = ap.parse_args(argv)
    try:
        rows = gather(args.dir)
    except (FileNotFoundError, NotADirectoryError) as err:
        print(f"tsopt-gather: error: {str(err).removeprefix('tsopt-gather: ')}", file=sys.stderr)
        return 2
    if not rows:
        print(f"tsopt-gather: error: no runs below {readable(args.dir)} (no {', '.join(MARKERS[:-1])} or {MARKERS[-1]}); "
              "nothing written", file=sys.stderr)
        return 2
    out = args.out or args.dir
    try:
        csv_path, md_path = write_gathered(rows, out)
    except OSError as err:
        why = "it is a file" if out.is_file() else f"{type(err).__name__}: {err.strerror or err}"
        print(f"tsopt-gather: error: cannot write gathered.csv and gathered.md into {readable(out)} ({why}); "
              "give another directory: --out OTHER_DIR", file=sys.stderr)
        return 2
    n_bad = sum(r["status"] != "completed" for r in rows)
    n_sim = sum(r["status"] == "completed" and bool(r.get("n_failed")) for r in rows)
    print(f"{len(rows)} rows ({n_bad} failed, corrupt or incomplete; {n_sim} completed with failed simulations) "
          f"-> {readable(csv_path)}, {readable(md_path)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
