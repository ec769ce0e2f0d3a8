"""What the README promises every experiment writes: its table of experiments, read back, and a
check of a run directory against it. The experiments' own smoke tests call
:func:`assert_readme_outputs` on their tiny runs (one run per experiment, not a second one here)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
COMMON = ["config.yaml", "provenance.json", "results.json", "results.md"]
OPTIMIZATION = ["history.csv", "convergence.png", "trajectories.npz"]
SIMULATIONS = ("tss_stationkeeping", "tss_swing", "tss_deorbit")  # simulation studies, no optimizer


def readme_experiments() -> dict[str, list[str]]:
    """``{experiment: [its own files]}`` from the README's table of experiments."""
    rows = {}
    for line in README.splitlines():
        m = re.match(r"\| `(\w+)` \| [^|]+ \| ([^|]+) \| [^|]+ \|$", line)
        if m and (ROOT / "conf" / "experiment" / f"{m[1]}.yaml").exists():
            rows[m[1]] = re.findall(r"`([\w.]+)`", m[2])
    return rows


def assert_readme_outputs(experiment: str, out: Path) -> None:
    """Every file the README names for ``experiment`` is in ``out``, each PNG with its PDF."""
    files = {p.name for p in Path(out).iterdir()}
    # the README: the optimization studies write convergence.png and trajectories.npz unless figures=false
    figures = "\nfigures: false\n" not in (Path(out) / "config.yaml").read_text()
    extra = [] if experiment in SIMULATIONS else OPTIMIZATION if figures else ["history.csv"]
    named = COMMON + extra + readme_experiments()[experiment]
    for name in named:
        assert name in files, (experiment, name, sorted(files))
        if name.endswith(".png"):
            assert name[:-4] + ".pdf" in files, (experiment, name)
    assert (Path(out) / "results.md").read_text().startswith("# ")
