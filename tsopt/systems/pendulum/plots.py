"""Figures of the pendulum benchmark: the paper's Figures 7 and 8, the concepts, phase portraits."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from tsopt.studies.plots import line_color, plt, save


def plot_pendulum(t: np.ndarray, x: np.ndarray, title: str, path: Path) -> None:
    """theta(t) and r(t) of one design (the paper's Figure 7). ``x``: ``(T, 4)``."""
    fig, ax = plt.subplots(2, 1, figsize=(8.5, 5), sharex=True)
    ax[0].plot(t, np.degrees(x[:, 0]), color="black", lw=0.8)
    ax[0].set_ylabel(r"$\theta$ (deg)")
    ax[1].plot(t, x[:, 1], color="black", lw=0.8)
    ax[1].set_ylabel("r (m)")
    ax[1].set_xlabel("t (s)")
    ax[0].set_title(title, fontsize=9)
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    save(fig, path)


def plot_pendulum_designs(
    t: np.ndarray, curves: Mapping[str, Mapping[str, np.ndarray]], path: Path, title: str = ""
) -> None:
    """theta(t), r(t) per concept (columns), one line per design (the paper's Figure 8).

    ``curves[concept][label] = x (T, 4)``.
    """
    concepts = list(curves)
    fig, ax = plt.subplots(2, len(concepts), figsize=(5.2 * len(concepts), 6.6), sharex=True, squeeze=False)
    for j, concept in enumerate(concepts):
        drawn: list[np.ndarray] = []
        for label, x in curves[concept].items():
            lw = 1.2 if label != "original" else 0.8
            # a design another optimizer also reached would hide under its curve (the two differ
            # by less than 0.5 % of the plotted range): dashed, and said in the legend
            same = any(np.abs(x - y).max(0).max() < 0.005 * np.ptp(y, 0).max() for y in drawn[1:])
            ls, label = ("--", f"{label} (same design as above)") if same else ("-", label)
            ax[0, j].plot(t, np.degrees(x[:, 0]), color=line_color(label), lw=lw, ls=ls, label=label, alpha=0.9)
            ax[1, j].plot(t, x[:, 1], color=line_color(label), lw=lw, ls=ls, label=label, alpha=0.9)
            drawn.append(x)
        ax[0, j].set_title(f"{concept} optimization")
        ax[1, j].set_xlabel("t (s)")
        ax[1, j].legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.22))  # below: curves stay visible
        for a in ax[:, j]:
            a.grid(alpha=0.3)
    ax[0, 0].set_ylabel(r"$\theta$ (deg)")
    ax[1, 0].set_ylabel("r (m)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    save(fig, path)


def plot_pendulum_concepts(t: np.ndarray, designs: Mapping[str, tuple[np.ndarray, float]], k_gain: Mapping[str, float],
                           path: Path, title: str = "") -> None:
    """The concepts compared on shared axes: theta(t), psi as it accrues (the cumulative
    integral of theta^2, trapezoid on the plotted grid) and the actuator's acceleration
    u''(t) = -k theta theta' (eq. 34). ``designs[label] = (x (T, 4), psi)``; ``k_gain[label]``."""
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    styles = ["0.55", "tab:orange", "tab:green", "tab:blue", "tab:red"]
    for (label, (x, psi)), col in zip(designs.items(), styles):
        theta, theta_dot = x[:, 0], x[:, 2]
        lw = 0.7 if label.startswith("original") else 1.0
        ax[0].plot(t, np.degrees(theta), color=col, lw=lw, label=f"{label}: psi = {psi:.4g}")
        acc = np.concatenate([[0.0], np.cumsum(0.5 * (theta[1:] ** 2 + theta[:-1] ** 2) * np.diff(t))])
        ax[1].plot(t, acc, color=col, lw=1.2)
        ax[2].plot(t, -k_gain[label] * theta * theta_dot, color=col, lw=lw)
    ax[0].set_ylabel(r"$\theta$ (deg)")
    ax[1].set_ylabel(r"$\int_0^t \theta^2\,d\tau$ (rad$^2$ s)")
    ax[2].set_ylabel(r"$\ddot u = -k\,\theta\,\dot\theta$ (m/s$^2$)")
    ax[2].set_xlabel("t (s)")
    ax[0].legend(fontsize=7, loc="upper right")
    for a in ax:
        a.grid(alpha=0.3)
    if title:
        ax[0].set_title(title)
    fig.tight_layout()
    save(fig, path)


def plot_phase_portraits(designs: Mapping[str, np.ndarray], path: Path, title: str = "") -> None:
    """theta against theta' and r against r' for each design (``designs[label] = x (T, 4)``)."""
    fig, ax = plt.subplots(1, 2, figsize=(10, 4.2))
    for (label, x), col in zip(designs.items(), ["0.55", "tab:blue", "tab:red", "tab:green"]):
        ax[0].plot(np.degrees(x[:, 0]), np.degrees(x[:, 2]), color=col, lw=0.6, label=label)
        ax[1].plot(x[:, 1], x[:, 3], color=col, lw=0.6, label=label)
    ax[0].set_xlabel(r"$\theta$ (deg)")
    ax[0].set_ylabel(r"$\dot\theta$ (deg/s)")
    ax[1].set_xlabel("r (m)")
    ax[1].set_ylabel(r"$\dot r$ (m/s)")
    ax[0].legend(fontsize=7)
    for a in ax:
        a.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    save(fig, path)
