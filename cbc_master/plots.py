"""Bifurcation plot of a traced branch (optional extra: the data files are the result)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .records import PointRecord


def pyplot():
    """matplotlib.pyplot on the Agg backend, imported at first use: half a second that a run's
    start-up need not wait for (``reproduce`` imports it in a thread while the trace runs)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def bifurcation_plot(points: list[PointRecord], path: str | Path, parameter: str, scale: float = 1.0,
                     unit: str = "", amplitude: str = "A1", marks: dict[str, float] | None = None,
                     title: str = "", rate_axis: bool = False) -> Path:
    """Amplitude (times `scale`) against the parameter: stable blue, unstable red, open-loop dots."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    draw_branch(ax, points, parameter, scale, unit, amplitude, marks, rate_axis)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def draw_branch(ax, points: list[PointRecord], parameter: str, scale: float = 1.0, unit: str = "",
                amplitude: str = "A1", marks: dict[str, float] | None = None, rate_axis: bool = False) -> None:
    """``rate_axis`` plots omega * amplitude instead (the rate amplitude, as measured on a rig)."""

    def y(p):
        a = getattr(p, amplitude)
        return scale * (a * p.omega if rate_axis else a)

    ol = sorted((p for p in points if p.branch == "stable-openloop"), key=lambda p: p.parameter)
    cbc = sorted((p for p in points if p.branch != "stable-openloop"), key=lambda p: p.seq)
    if ol:
        ax.plot([p.parameter for p in ol], [y(p) for p in ol], "o-", color="tab:blue", ms=4, lw=1.2,
                label="stable (open-loop runs)")
    for label, colour in (("unstable", "tab:red"), ("stable", "tab:blue"), ("undetermined", "0.5")):
        sel = [p for p in cbc if p.stability == label]
        if sel:
            ax.plot([p.parameter for p in sel], [y(p) for p in sel], "s", mfc="none", color=colour, ms=6,
                    label=f"{label} (CBC)")
    if cbc:
        ax.plot([p.parameter for p in cbc], [y(p) for p in cbc], "-", color="tab:red", lw=0.8, alpha=0.6)
    for name, value in (marks or {}).items():
        if value is not None and math.isfinite(value):
            ax.axvline(value, color="k", ls="--", lw=0.8)
            ax.text(value, ax.get_ylim()[1] * 0.97, f" {name}", rotation=90, va="top", ha="right", fontsize=8)
    what = "rate amplitude" if rate_axis else "amplitude"
    ax.set_xlabel(parameter)
    ax.set_ylabel(f"{what} {amplitude} [{unit}{'/s' if rate_axis else ''}]" if unit else f"{what} {amplitude}")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")


def orbit_figure(orbits: list[tuple[str, dict, str, float]], path: str | Path, scale: float = 1.0, unit: str = "",
                 regions: dict | None = None) -> Path:
    """Per orbit (label, series, caption, period): phase portrait with the control target, time
    profile, and, when ``regions`` names the boundary outputs, a map of the sliding regions; the
    time axes show one period.

    ``regions``: {"front": name, "rear": name, "split": name, "full": name, "half_length": a}.
    """
    rows = 3 if regions else 2
    plt = pyplot()
    fig, axes = plt.subplots(rows, len(orbits), figsize=(4.2 * len(orbits), 3.1 * rows), squeeze=False)
    for j, (label, s, caption, period) in enumerate(orbits):
        t = np.asarray(s["t"]) - s["t"][0]
        x, v, xt = (scale * np.asarray(s[k]) for k in ("angle", "rate", "target"))
        ax = axes[0, j]
        ax.plot(x, v, color="tab:blue", lw=1.2, label="orbit")
        if np.any(np.asarray(s["control"]) != 0):
            # the target curve, drawn in the same plane from the target angle and its rate
            vt = np.gradient(xt, t)
            ax.plot(xt, vt, "k--", lw=0.9, label="control target")
        ax.set_xlabel(f"angle [{unit}]")
        ax.set_ylabel(f"rate [{unit}/s]")
        ax.set_title(f"{label}: {caption}", fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
        ax = axes[1, j]
        ax.plot(t, x, color="tab:blue", lw=1.2, label="angle")
        if np.any(np.asarray(s["control"]) != 0):
            ax.plot(t, xt, "k--", lw=0.9, label="target")
        ax.set_xlabel("time over one period [s]")
        ax.set_ylabel(f"angle [{unit}]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
        ax.set_xlim(0, period)
        if regions:
            _region_map(axes[2, j], t, s, regions)
            axes[2, j].set_xlim(0, period)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _region_map(ax, t: np.ndarray, s: dict, r: dict) -> None:
    """Sliding (grey) and sticking (white) parts of the contact over time, boundaries as lines."""
    a = float(r["half_length"])
    xL = np.asarray(s[r["front"]], float) / a
    xR = np.asarray(s[r["rear"]], float) / a
    x2 = np.asarray(s[r["split"]], float) / a if r.get("split") in s else np.full_like(xL, np.nan)
    full = np.asarray(s[r["full"]], float) > 0.5 if r.get("full") in s else np.zeros_like(xL, bool)
    ax.fill_between(t, np.where(np.isfinite(xL), xL, 1.0), 1.0, color="0.75", lw=0, step="mid")
    ax.fill_between(t, -1.0, np.where(np.isfinite(xR), xR, -1.0), color="0.75", lw=0, step="mid")
    ax.fill_between(t, -1.0, 1.0, where=full, color="0.55", lw=0, step="mid", label="full sliding")
    ax.plot(t, xL, color="tab:blue", lw=1.0, label="x_L")
    ax.plot(t, xR, color="tab:red", lw=1.0, label="x_R")
    ax.plot(t, x2, color="tab:green", lw=1.0, label="x_R2")
    ax.set_ylim(-1, 1)
    ax.set_xlabel("time over one period [s]")
    ax.set_ylabel("x / a  (grey: sliding)")
    ax.legend(fontsize=7, loc="upper right", ncol=2)
