"""Matplotlib without a display: the Agg backend, and figures saved without the library's deprecation noise.

matplotlib is an optional dependency of the package's plots, so it is imported when a figure is made, not at import.
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Union


def pyplot() -> Any:
    """`matplotlib.pyplot` on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: Union[str, Path], dpi: int = 100) -> Path:
    """Lay `fig` out, write it to `path` and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with warnings.catch_warnings():  # matplotlib's mathtext tick labels trip pyparsing deprecation warnings
        warnings.simplefilter("ignore", DeprecationWarning)
        fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return Path(path)
