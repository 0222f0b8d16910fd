"""Training curves of a run (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

PANELS = (
    ("q_loss", "TD loss"),
    ("cql_gap", "CQL gap (logsumexp - data Q)"),
    ("policy_loss", "actor loss"),
    ("q_mean", "mean data Q"),
    ("alpha", "entropy temperature"),
    ("success", "success rate (average over tasks)"),
)


def plot_curves(rows: list[dict[str, Any]], path: str | Path) -> Path:
    """Plot the metrics.jsonl rows of a run into one PNG of small panels (temp name, rename).

    Args:
        rows: metric rows, each with ``step`` and any of the keys in :data:`PANELS`
            (evaluation rows also carry ``success/<task>``).
        path: PNG file to write.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), constrained_layout=True)
    for ax, (key, title) in zip(axes.flat, PANELS, strict=True):
        points = [(r["step"], r[key]) for r in rows if key in r]
        if key == "success":
            _plot_success(ax, rows)
        elif points:
            steps, values = zip(*points, strict=True)
            ax.plot(steps, values, lw=1.2)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("update")
        ax.grid(alpha=0.3)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def _plot_success(ax: Any, rows: list[dict[str, Any]]) -> None:
    evals = [r for r in rows if "success" in r]
    if not evals:
        ax.text(0.5, 0.5, "not evaluated", ha="center", va="center", transform=ax.transAxes)
        return
    steps = [r["step"] for r in evals]
    tasks = sorted({k for r in evals for k in r if k.startswith("success/")})
    for key in tasks:
        ax.plot(
            steps,
            [r.get(key, float("nan")) for r in evals],
            lw=0.8,
            alpha=0.6,
            label=key.removeprefix("success/"),
        )
    ax.plot(steps, [r["success"] for r in evals], "k-o", lw=1.8, ms=3, label="average")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7)
