"""matplotlib for the picture-writing commands (``learn --plot``, ``plot``), imported lazily."""

from __future__ import annotations

from typing import Any


class PlotUnavailableError(RuntimeError):
    """matplotlib is not installed (``pip install 'epuck-hil[plot]'``)."""


def pyplot(what: str) -> Any:
    """``matplotlib.pyplot`` on the Agg backend; PlotUnavailableError naming ``what`` without it."""
    try:
        import matplotlib
    except ImportError as err:
        raise PlotUnavailableError(f"{what} needs matplotlib: pip install 'epuck-hil[plot]'") \
            from err
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
