"""Figures written to PNG (matplotlib, Agg backend — no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_lap(trace: dict[str, np.ndarray], path: str | Path, title: str = "") -> None:
    """Driven path on the track, and e_y, e_ψ, δ over arc length."""
    from sim_ecu.track import default_track

    plt = _pyplot()
    track = default_track()
    fig = plt.figure(figsize=(11, 7))
    ax0 = fig.add_subplot(2, 1, 1)
    ax0.plot(track.x, track.y, color="0.7", lw=3, label="reference path")
    ax0.plot(trace["x"], trace["y"], color="C0", lw=1, label="driven")
    ax0.set_aspect("equal")
    ax0.set_xlabel("x [m]")
    ax0.set_ylabel("y [m]")
    ax0.legend(loc="upper right")
    ax0.set_title(title)
    for i, (key, label) in enumerate(
        (("e_y", "e_y [m]"), ("e_psi", "e_ψ [rad]"), ("delta", "δ [rad]"))
    ):
        ax = fig.add_subplot(2, 3, 4 + i)
        ax.plot(trace["s"], trace[key], lw=0.8)
        ax.set_xlabel("s [m]")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


REGRET_FLOOR = 1e-5  # log plots: regret ≤ 0 (found J ≤ the dense-search J*) is drawn at this floor


def plot_regret(studies: dict, path: str | Path, title: str, labels: dict[str, str]) -> None:
    """Median simple regret with its min–max band, log scale, one panel per study (Fig. 6/7).

    Each method keeps one colour and legend place in every panel: its place in ``labels``."""
    plt = _pyplot()
    names = list(studies)
    order = {m: i for i, m in enumerate(labels)}
    fig, axes = plt.subplots(1, len(names), figsize=(4.6 * len(names), 3.8), squeeze=False)
    for ax, name in zip(axes[0], names):
        place = {m: order.get(m, len(order)) for m in studies[name] if not m.startswith("_")}
        for method in sorted(place, key=place.get):
            colour = f"C{place[method] % 10}"
            arr = np.maximum(np.asarray(studies[name][method], dtype=float), REGRET_FLOOR)
            q = np.arange(1, arr.shape[1] + 1)
            ax.plot(q, np.median(arr, axis=0), color=colour, label=labels.get(method, method))
            ax.fill_between(q, arr.min(axis=0), arr.max(axis=0), color=colour, alpha=0.2)
        ax.set_yscale("log")
        ax.set_xlabel("HF evaluations")
        ax.set_ylabel("simple regret")
        ax.set_title(name)
        ax.grid(alpha=0.3, which="both")
        ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_sim_vs_true(trials, sim_costs, path: str | Path) -> None:
    """The paper's Fig. 8: simulated vs. true (car) cost of every lap, numbered in order."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 5))
    for t, js in zip(trials, sim_costs):
        if t.model_cost is None:
            continue
        jt = t.model_cost
        marker = "s" if t.kind.startswith("baseline") else ("x" if t.status == "failed" else "o")
        ax.scatter(js, jt, marker=marker, color="C1" if t.kind.startswith("baseline") else "C0")
        ax.annotate(str(t.number), (js, jt), textcoords="offset points", xytext=(4, 3), fontsize=8)
    lo = 0.0
    hi = max([1.05] + [float(j) for j in sim_costs])
    ax.plot([lo, hi], [lo, hi], color="0.6", lw=0.8, ls="--")
    ax.set_xlabel("simulated cost (nominal model)")
    ax.set_ylabel("true cost (test vehicle)")
    ax.set_title("Simulated vs. true cost (□ baselines, × failed)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_cost_per_query(proposals, refs: dict[str, float], path: str | Path) -> None:
    """The paper's Fig. 9: true cost per query, with the baselines as dashed lines."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    q = [i + 1 for i, t in enumerate(proposals) if t.model_cost is not None]
    j = [t.model_cost for t in proposals if t.model_cost is not None]
    ax.plot(q, j, "o-", color="C2", label="AR1GP-BO")
    if j:
        ax.plot(q, np.minimum.accumulate(j), color="C2", alpha=0.4, lw=3, label="best so far")
    for i, (label, c) in enumerate(refs.items()):
        if c is not None:
            ax.axhline(c, ls="--", color=f"C{i}", label=label)
    ax.set_xlabel("query")
    ax.set_ylabel("true cost J")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
