"""Collect every run below a run or multirun directory into one table (CSV and markdown).

    tsopt-gather DIR [--out OUT]

One row per optimization run, with the Hydra overrides of its job, psi, parameters,
evaluations and wall time. A job directory without ``results.json`` is a row too: ``failed``
(with the error from ``failed.json``) or ``incomplete`` (killed, or still running).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
from pathlib import Path

import yaml

from tsopt.tracking import write_atomic

MARKERS = ("results.json", "failed.json", "provenance.json", ".hydra/config.yaml")
FIELDS = ("run_dir", "status", "overrides", "experiment", "concept", "optimizer", "psi", "psi_tight",
          "psi_initial", "n_simulations", "n_gradients", "n_failed", "wall_s", "stop_reason", "error")


def find_runs(root: str | Path) -> list[Path]:
    """Job directories below ``root`` (itself included), sorted."""
    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(f"tsopt-gather: {root} does not exist")
    found = {p.parent.parent if p.parent.name == ".hydra" else p.parent
             for m in MARKERS for p in root.rglob(m)}
    return sorted(found)


def _overrides(run: Path) -> str:
    path = run / ".hydra" / "overrides.yaml"
    if not path.exists():
        return ""
    return " ".join(str(o) for o in (yaml.safe_load(path.read_text()) or []))


def gather(root: str | Path) -> list[dict]:
    """Rows of every run below ``root``; see the module docstring."""
    rows = []
    for run in find_runs(root):
        base = {"run_dir": str(run), "overrides": _overrides(run)}
        res = run / "results.json"
        if res.exists():
            record = json.loads(res.read_text())
            for r in record.get("runs", []):
                row = {**base, "status": "completed", "experiment": record.get("experiment", "")}
                row.update({k: r.get(k) for k in FIELDS if k in r})
                row.update({f"param.{k}": v for k, v in r.get("params", {}).items()})
                rows.append(row)
            if not record.get("runs"):
                rows.append({**base, "status": record.get("status", "completed"), "experiment": record.get("experiment", "")})
            continue
        failed = run / "failed.json"
        if failed.exists():
            rows.append({**base, "status": "failed", "error": json.loads(failed.read_text()).get("error", "")})
        else:
            rows.append({**base, "status": "incomplete", "error": "no results.json: killed or still running"})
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
    except FileNotFoundError as err:
        print(f"tsopt-gather: error: {err}")
        return 2
    csv_path, md_path = write_gathered(rows, args.out or args.dir)
    n_bad = sum(r["status"] != "completed" for r in rows)
    print(f"{len(rows)} rows ({n_bad} failed or incomplete) -> {csv_path}, {md_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
