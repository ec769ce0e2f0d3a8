"""Table 1 of the paper: eigenfrequencies (eq. 27) by linearization for n = 10, 20, 50.

Writes ``experiments/tss/table1.json`` (with ``--out DIR``: ``DIR/table1.json``) and prints a
Markdown table beside Modi et al.'s, the paper's and the analytic values. The spectrum (FFT)
column comes from the stationkeeping runs (``tsopt experiment=tss_stationkeeping
[system.n=...]``, ``results.json`` beside this script), read if present.

    PYTHONPATH=. python experiments/tss/table1.py [--out experiments/tss]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from tsopt.systems.tss import (
    MODE_KEYS,
    TABLE1_MODI,
    TABLE1_PAPER,
    TetheredSatelliteSystem,
    analytic_longitudinal,
    analytic_transversal,
    modes,
)

HERE = Path(__file__).resolve().parent
SK = dict(L_T=100e3, rho_T=5.76e-3, M_P=500.0, I_P=(47.0, 38.0, 38.0), EA=2.8e5, D=2500.0)  # eq. (26)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=HERE, help="folder for table1.json (default: this script's folder)")
    args = ap.parse_args(argv)
    torch.set_default_dtype(torch.float64)
    rows = {}
    for n in (10, 20, 50):
        m = modes(TetheredSatelliteSystem(n=n, **SK))
        rows[n] = {"omega_orbit": m["omega_orbit"], "residual_max": m["residual_max"], **m["frequencies"],
                   "low_modes": [e for e in m["all"] if e["normalized"] < 70]}
    w = rows[20]["omega_orbit"]
    analytic = {"libration_in_plane": 3**0.5, "libration_out_of_plane": 2.0,
                "longitudinal_1": analytic_longitudinal(2.8e5, 5.76e-3, 100e3, 500.0, w),
                "transversal_in_plane_1": analytic_transversal(5.76e-3, 100e3, 500.0, w),
                "transversal_out_of_plane_1": None}
    fft = {}
    for n, sub in ((20, "stationkeeping"), (50, "stationkeeping_n50"), (10, "stationkeeping_n10")):
        f = HERE / sub / "results.json"
        if f.exists():
            fft[n] = json.loads(f.read_text())["frequencies_fft"]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table1.json").write_text(json.dumps({"linearization": rows, "analytic": analytic, "fft": fft,
                                                  "paper": TABLE1_PAPER, "modi": TABLE1_MODI}, indent=2))
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    head = "| mode | Modi et al. | paper | analytic | lin. n=10 | lin. n=20 | lin. n=50 | " + " | ".join(
        f"FFT n={n}" for n in sorted(fft)) + " |"
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for k in MODE_KEYS:
        cells = [TABLE1_MODI.get(k), TABLE1_PAPER.get(k), analytic[k]] + [rows[n][k] for n in (10, 20, 50)]
        cells += [fft[n][k] for n in sorted(fft)]
        print(f"| {k} | " + " | ".join(fmt(c) for c in cells) + " |")


if __name__ == "__main__":
    main()
