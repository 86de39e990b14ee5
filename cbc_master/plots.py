"""Bifurcation plot of a traced branch (optional extra: the data files are the result)."""
from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from .records import PointRecord  # noqa: E402


def bifurcation_plot(points: list[PointRecord], path: str | Path, parameter: str, scale: float = 1.0,
                     unit: str = "", amplitude: str = "A1", marks: dict[str, float] | None = None,
                     title: str = "", rate_axis: bool = False) -> Path:
    """Amplitude (times `scale`) against the parameter: stable blue, unstable red, open-loop dots.

    ``rate_axis`` plots omega * amplitude instead (the rate amplitude, as measured on a rig).
    """
    fig, ax = plt.subplots(figsize=(7, 4.5))

    def y(p):
        a = getattr(p, amplitude)
        return scale * (a * p.omega if rate_axis else a)

    ol = sorted((p for p in points if p.branch == "stable-openloop"), key=lambda p: p.parameter)
    cbc = sorted((p for p in points if p.branch != "stable-openloop"), key=lambda p: p.A1_target)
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
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
