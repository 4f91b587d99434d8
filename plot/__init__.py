"""cookstate's figures (pip install 'cookstate[plot]'): kept out of the runtime so it never needs matplotlib."""

from .figure import plot_series

__all__ = ["plot_series"]
