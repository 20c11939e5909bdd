"""Matplotlib without a display: the Agg backend, and figures saved without the library's deprecation noise.

matplotlib is an optional dependency of the package's plots, so it is imported when a figure is made, not at import.
"""
from __future__ import annotations

import io
import warnings
from pathlib import Path
from typing import Any, Union

from rapid_planner.atomic_io import atomic_write


def pyplot() -> Any:
    """`matplotlib.pyplot` on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: Union[str, Path], dpi: int = 100) -> Path:
    """Lay `fig` out (tight), write it to `path` as PNG atomically (temporary file + rename) and close it."""
    buffer = io.BytesIO()
    with warnings.catch_warnings():  # matplotlib's mathtext tick labels trip pyparsing deprecation warnings
        warnings.simplefilter("ignore", DeprecationWarning)
        fig.tight_layout()
        fig.savefig(buffer, format="png", dpi=dpi)
    pyplot().close(fig)
    return atomic_write(path, lambda f: f.write(buffer.getvalue()))
