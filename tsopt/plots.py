"""Figures of studies (matplotlib, Agg backend: files only, no display needed)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

COLORS = {"original": "0.55", "lbfgsb": "tab:blue", "cmaes": "tab:red", "slsqp": "tab:green", "paper": "tab:purple"}


def _color(label: str) -> str:
    for key, col in COLORS.items():
        if key in label:
            return col
    return "black"


def plot_pendulum(t: np.ndarray, x: np.ndarray, title: str, path: Path) -> None:
    """theta(t) and r(t) of one design (the paper's Figure 7). ``x``: ``(T, 4)``."""
    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax[0].plot(t, np.degrees(x[:, 0]), color="black", lw=0.8)
    ax[0].set_ylabel(r"$\theta$ (deg)")
    ax[1].plot(t, x[:, 1], color="black", lw=0.8)
    ax[1].set_ylabel("r (m)")
    ax[1].set_xlabel("t (s)")
    ax[0].set_title(title)
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_pendulum_designs(
    t: np.ndarray, curves: Mapping[str, Mapping[str, np.ndarray]], path: Path, title: str = ""
) -> None:
    """theta(t), r(t) per concept (columns), one line per design (the paper's Figure 8).

    ``curves[concept][label] = x (T, 4)``.
    """
    concepts = list(curves)
    fig, ax = plt.subplots(2, len(concepts), figsize=(4.5 * len(concepts), 5.5), sharex=True, squeeze=False)
    for j, concept in enumerate(concepts):
        for label, x in curves[concept].items():
            lw = 1.2 if label != "original" else 0.8
            ax[0, j].plot(t, np.degrees(x[:, 0]), color=_color(label), lw=lw, label=label, alpha=0.9)
            ax[1, j].plot(t, x[:, 1], color=_color(label), lw=lw, label=label, alpha=0.9)
        ax[0, j].set_title(f"{concept} optimization")
        ax[1, j].set_xlabel("t (s)")
        ax[0, j].legend(fontsize=7, loc="upper right")
        for a in ax[:, j]:
            a.grid(alpha=0.3)
    ax[0, 0].set_ylabel(r"$\theta$ (deg)")
    ax[1, 0].set_ylabel("r (m)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_convergence(runs: Sequence[Mapping], path: Path) -> None:
    """Best psi against simulations, one panel per concept, one line per optimizer."""
    concepts = list(dict.fromkeys(r["concept"] for r in runs))
    fig, ax = plt.subplots(1, len(concepts), figsize=(4.5 * len(concepts), 3.6), squeeze=False)
    for j, concept in enumerate(concepts):
        a = ax[0, j]
        for r in (r for r in runs if r["concept"] == concept):
            h = r["history"]
            n = [e["n_simulations"] for e in h]
            psi = [e["psi_best"] for e in h]
            a.step(n, psi, where="post", color=_color(r["optimizer"]), label=r["optimizer"])
        a.set_xscale("symlog", linthresh=10)
        a.set_yscale("log")
        a.set_title(f"{concept}")
        a.set_xlabel("simulations")
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=8)
    ax[0, 0].set_ylabel(r"best $\psi$ (rad$^2$ s)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_states(t: np.ndarray, x: np.ndarray, labels: Sequence[str], state_names: Sequence[str], path: Path,
                title: str = "") -> None:
    """Every state against time, one panel per state, one line per design.

    ``x``: ``(T, D, n)`` for ``D`` designs labelled ``labels`` (the first drawn thin grey as the
    original); ``state_names``: ``n`` names.
    """
    n = len(state_names)
    cols = min(n, 2)
    rows = -(-n // cols)
    fig, ax = plt.subplots(rows, cols, figsize=(6.5 * cols, 2.6 * rows), sharex=True, squeeze=False)
    for i, name in enumerate(state_names):
        a = ax[i // cols, i % cols]
        for j, label in enumerate(labels):
            dashed = j > 1 and np.allclose(x[:, j, i], x[:, j - 1, i], rtol=1e-6, atol=1e-9)
            a.plot(t, x[:, j, i], color=_color(label) if j else COLORS["original"], lw=0.8 if j == 0 else 1.1,
                   ls="--" if dashed else "-", label=label)
        a.set_ylabel(name)
        a.grid(alpha=0.3)
    for a in ax[-1]:
        a.set_xlabel("t (s)")
    for k in range(n, rows * cols):
        ax[k // cols, k % cols].set_visible(False)
    ax[0, 0].legend(fontsize=7, loc="upper right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
