"""matplotlib for the tools that draw (analyze, review --plot, demo): the ``plot`` extra, not the service's."""

from __future__ import annotations

from types import ModuleType

from tvc.errors import MissingExtra


def pyplot() -> ModuleType:
    """matplotlib.pyplot on the Agg backend, or MissingExtra naming the extra to install."""
    try:
        import matplotlib
    except ImportError as exc:
        raise MissingExtra("plotting needs matplotlib: pip install 'tvc[plot]'") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
