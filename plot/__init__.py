"""cookstate's figures (pip install 'cookstate[plot]'): kept out of the runtime so it never needs matplotlib.

May import: matplotlib, and `cookstate.runtime`'s stored runs and every layer below them.
"""

from .figure import plot_series

__all__ = ["plot_series"]
