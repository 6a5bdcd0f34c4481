"""Precision-recall plots of evaluation reports (matplotlib)."""

from __future__ import annotations

from typing import Dict, Sequence, Tuple, Union

import numpy as np

Report = Dict


def _iso_f(ax):
    for f in np.linspace(0.2, 0.8, 4):
        x = np.linspace(0.01, 1, 200)
        y = f * x / (2 * x - f)
        ok = (y >= 0) & (y <= 1)
        ax.plot(x[ok], y[ok], color="green", alpha=0.25, linewidth=1)
        ax.annotate(f"F={f:.1f}", xy=(0.92, y[ok][-1] if ok.any() else 0), alpha=0.4, fontsize=7)


def plot_reports(reports: Union[Report, Sequence[Tuple[str, Report]]], path=None, sap_key: str = "sAP10"):
    """Plot the PR curves (sAP, LAP, FH) of one report or of ``[(label, report), ...]``.
    Saves to ``path`` when given; returns the matplotlib figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if isinstance(reports, dict):
        reports = [("", reports)]
    panels = [(sap_key, sap_key, "-"), ("LAP", "LAP", "-"), ("FH", "FH", "o-")]
    panels = [p for p in panels if any(p[0] in r.get("curves", {}) for _, r in reports)]
    fig, axes = plt.subplots(1, max(len(panels), 1), figsize=(4.2 * max(len(panels), 1), 4.2), squeeze=False)
    for ax, (curve, value, style) in zip(axes[0], panels):
        _iso_f(ax)
        for label, r in reports:
            c = r.get("curves", {}).get(curve)
            if not c:
                continue
            v = r.get(value)
            fmt = f"{v:.3f}" if curve == "FH" else f"{v:.1f}"
            ax.plot(c["recall"], c["precision"], style, markersize=3, linewidth=1.6,
                    label=f"{label} {value}={fmt}".strip())
        ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="recall", ylabel="precision", title=curve)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig
