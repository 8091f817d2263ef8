"""Summaries and the learning-curve picture from an attempt store."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np


def block_rates(labels: np.ndarray, block: int = 25) -> np.ndarray:
    """Success share per complete block of ``block`` attempts, (n_blocks,)."""
    labels = np.asarray(labels, dtype=float)
    n = len(labels) // block
    return labels[: n * block].reshape(n, block).mean(axis=1) if n else np.zeros(0)


def read_labels(db: Path) -> tuple[np.ndarray, np.ndarray]:
    """(labels (n,), model versions at decision time (n,), -1 = stage 1) in order."""
    con = sqlite3.connect(f"file:{Path(db).as_posix()}?mode=ro", uri=True)
    try:
        rows = con.execute("SELECT label, model_version FROM attempts ORDER BY id").fetchall()
    finally:
        con.close()
    lab = np.array([r[0] for r in rows], dtype=np.int8)
    ver = np.array([-1 if r[1] is None else r[1] for r in rows], dtype=np.int64)
    return lab, ver


def plot_learning_curve(series: dict[str, tuple[np.ndarray, np.ndarray]], out: Path,
                        block: int = 25, title: str = "Success per block of 25 attempts"):
    """series: name -> (labels, model versions). Marks model-update moments."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    for name, (lab, ver) in series.items():
        r = block_rates(lab, block)
        x = (np.arange(len(r)) + 0.5) * block
        (line,) = ax.plot(x, r, marker="o", ms=3, label=name)
        changes = np.flatnonzero(np.diff(ver) != 0) + 1 if len(ver) > 1 else []
        for c in changes:
            ax.axvline(c, color=line.get_color(), alpha=0.15, lw=0.8)
    ax.set_xlabel("attempt")
    ax.set_ylabel("success share")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.set_title(title + " (faint lines: model updates)")
    ax.legend(loc="lower right")
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def learning_report(db: Path, png: Path) -> str:
    lab, ver = read_labels(db)
    if len(lab) == 0:
        return f"no attempts in {db}"
    plot_learning_curve({"zenpickd": (lab, ver)}, png)
    r = block_rates(lab)
    blocks = " ".join(f"{100 * v:.0f}" for v in r)
    return (f"attempts {len(lab)}, successes {int(lab.sum())} ({100 * lab.mean():.0f} %), "
            f"models used {len(set(ver.tolist()) - {-1})}\n"
            f"success % per block of 25: {blocks}\nlearning curve: {png}")
