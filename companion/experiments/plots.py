"""One way to draw an experiment's figure: matplotlib on its file backend (no display on a companion
computer or a CI runner), laid out, saved at one resolution and closed, whatever the plot."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

DPI = 110
"""Resolution of every experiment figure (dots per inch)."""


@contextlib.contextmanager
def figure(path: Path, *args: Any, **kwargs: Any) -> Iterator[Any]:
    """`with figure(path, 1, 2, figsize=(10, 4)) as axes:` draw on `axes` (as plt.subplots gives them);
    on leaving, the figure is laid out and written to `path` (its folder made) and closed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(*args, **kwargs)
    try:
        yield axes
        fig.tight_layout()
        fig.savefig(path, dpi=DPI)
    finally:
        plt.close(fig)
