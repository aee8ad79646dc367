"""Figures of the harness studies: curves against training time, one panel per quantity (:func:`plot_panels`).

Every PNG carries the command that made it in a ``Command`` text chunk (read it with
``PIL.Image.open(path).text["Command"]``); the title names the machine, torch and the commit.
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any, Dict, Optional, Sequence

from benchmarks.files import write_atomically

METHOD_COLOURS = {"poro-nerfacto-mse": "C0", "poro-nerfacto-mle": "C1", "nerfacto": "C2", "nerfacto-tuned": "C3"}


def png_metadata(command: Optional[str]) -> Dict[str, str]:
    """The PNG text chunks of a figure made by ``command`` (none without one)."""
    return {"Command": command} if command else {}


def plot_panels(path: Path, title: str, panels: Sequence[Dict[str, Any]], command: Optional[str] = None) -> None:
    """One figure, one panel per dict: ``{"title", "ylabel", "series": {label: [(seconds, value), ...]}}``, and
    optionally ``"xlabel"`` (default: training time) and ``"logy"``; written atomically, ``command`` in its
    metadata."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncols = min(len(panels), 2)
    nrows = math.ceil(len(panels) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(max(7.0, 5.6 * ncols), 0.6 + 3.8 * nrows), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax, panel in zip(axes.flat, panels):
        for label, points in panel["series"].items():
            points = [(x, y) for x, y in points if y is not None]
            if points:
                xs, ys = zip(*points)
                ax.plot(xs, ys, marker="o", label=label, color=METHOD_COLOURS.get(label))
        ax.set_xlabel(panel.get("xlabel", "training time (s)"))
        ax.set_ylabel(panel["ylabel"])
        ax.set_title(panel["title"])
        if panel.get("logy"):
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata=png_metadata(command))
    plt.close(fig)
    write_atomically(Path(path), lambda f: f.write(buf.getvalue()))
