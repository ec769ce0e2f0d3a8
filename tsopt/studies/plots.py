"""Figures of studies (matplotlib, Agg backend: files only, no display needed)."""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np


class _Pyplot:
    """``matplotlib.pyplot`` with the Agg backend, imported on first use: matplotlib costs ~0.5 s
    of every process's start (the CLI, each sweep job, each run with ``figures=false``), which a
    run that draws nothing should not pay."""

    def __getattr__(self, name: str):
        matplotlib = importlib.import_module("matplotlib")
        matplotlib.use("Agg")
        pyplot = importlib.import_module("matplotlib.pyplot")
        return getattr(pyplot, name)


plt = _Pyplot()

COLORS = {"original": "0.55", "lbfgsb": "tab:blue", "cmaes": "tab:red", "slsqp": "tab:green", "paper": "tab:purple"}


def save(fig, path: Path, dpi: int = 150) -> None:
    """Write ``fig`` as PNG (``dpi``) and, beside it, PDF (for papers); then close it."""
    fig.savefig(path, dpi=dpi)
    fig.savefig(Path(path).with_suffix(".pdf"))
    plt.close(fig)


def line_color(label: str) -> str:
    """The colour of a curve whose label names an optimizer (or ``original``/``paper``)."""
    for key, col in COLORS.items():
        if key in label:
            return col
    return "black"


def psi_scale(values) -> str:
    """``"log"`` where the best psi spans more than a decade, else ``"linear"`` (a log axis over
    1.38-1.49 labels its ticks 1.48x10^0)."""
    v = np.asarray([x for x in values if np.isfinite(x) and x > 0], dtype=float)
    return "log" if v.size and v.max() / v.min() > 10.0 else "linear"


def _work(run: Mapping) -> str:
    """What one of a run's simulations is (they are not the same work)."""
    return "solves with sensitivities" if run.get("n_gradients", 0) else "plain solves"


def plot_convergence(runs: Sequence[Mapping], path: Path) -> None:
    """Best psi against simulations (top) and wall time (bottom), one column per concept, one
    line per optimizer; written as PNG and, beside it, PDF.

    A gradient method's simulation is a solve with forward sensitivities (more work than a
    plain solve), a CMA-ES one a plain solve inside a batched call: the legend says which.
    Runs advanced in lockstep share their wall time.
    """
    from matplotlib.ticker import ScalarFormatter

    concepts = list(dict.fromkeys(r["concept"] for r in runs))
    fig, ax = plt.subplots(2, len(concepts), figsize=(4.6 * len(concepts), 6.4), squeeze=False)
    for j, concept in enumerate(concepts):
        mine = [r for r in runs if r["concept"] == concept]
        scale = psi_scale([e["psi_best"] for r in mine for e in r["history"] if e["psi_best"] is not None])
        for r in mine:
            h = [e for e in r["history"] if e["psi_best"] is not None]  # None: no feasible design yet
            psi = [e["psi_best"] for e in h]
            label = f"{r['optimizer']} ({_work(r)})"
            ax[0, j].step([max(e["n_simulations"], 1) for e in h], psi, where="post", color=line_color(r["optimizer"]),
                          label=label)
            ax[1, j].step([e.get("elapsed_s", np.nan) for e in h], psi, where="post", color=line_color(r["optimizer"]),
                          label=label)
        ax[0, j].set_xscale("log")
        ax[0, j].set_title(f"{concept}")
        ax[0, j].set_xlabel("simulations")
        ax[1, j].set_xlabel("wall time (s)")
        for a in ax[:, j]:
            a.set_yscale(scale)
            if scale == "linear":
                a.yaxis.set_major_formatter(ScalarFormatter(useOffset=False))
            a.grid(alpha=0.3, which="both")
        ax[0, j].legend(fontsize=7)
    for i in range(2):
        ax[i, 0].set_ylabel(r"best $\psi$ (rad$^2$ s)")
    fig.tight_layout()
    save(fig, path)


def plot_states(t: np.ndarray, x: np.ndarray, labels: Sequence[str], state_names: Sequence[str], path: Path,
                title: str = "", state_units: Sequence[str] = ()) -> None:
    """Every state against time, one panel per state, one line per design.

    ``x``: ``(T, D, n)`` for ``D`` designs labelled ``labels`` (``"original"`` first, drawn thin
    grey, then ``"concept/optimizer"``: one colour per concept, solid for the first optimizer of a
    concept and dashed for the others, so that two optimizers reaching the same design stay
    visible); ``state_names``: ``n`` names, ``state_units`` their units (``""``: dimensionless).
    """
    n = len(state_names)
    cols = min(n, 2)
    rows = -(-n // cols)
    fig, ax = plt.subplots(rows, cols, figsize=(6.5 * cols, 2.6 * rows + 0.5), sharex=True, squeeze=False)
    concept_colors = {"controller": "tab:blue", "structural": "tab:green", "global": "tab:red"}
    seen: dict[str, int] = {}
    styles = []
    for j, label in enumerate(labels):
        if j == 0:
            styles.append((COLORS["original"], "-", 0.8))
            continue
        concept = label.split("/")[0]
        k = seen[concept] = seen.get(concept, -1) + 1
        styles.append((concept_colors.get(concept, line_color(label)), "-" if k == 0 else (0, (4, 3)), 1.2 if k == 0 else 1.0))
    for i, name in enumerate(state_names):
        a = ax[i // cols, i % cols]
        for j, label in enumerate(labels):
            col, ls, lw = styles[j]
            a.plot(t, x[:, j, i], color=col, lw=lw, ls=ls, label=label)
        unit = state_units[i] if i < len(state_units) else ""
        a.set_ylabel(f"{name} ({unit})" if unit else name)
        a.grid(alpha=0.3)
    for a in ax[-1]:
        a.set_xlabel("t (s)")
    for k in range(n, rows * cols):
        ax[k // cols, k % cols].set_visible(False)
    handles, names = ax[0, 0].get_legend_handles_labels()
    fig.legend(handles, names, fontsize=8, loc="lower center", ncol=min(len(labels), 4), frameon=False)
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.55 / (2.6 * rows + 0.5), 1, 1))
    save(fig, path)
