"""Progress bars of long runs (`icjax.monte_carlo`, `icjax.tuning.tune`): tqdm's.

In a notebook tqdm's widget needs ipywidgets; without it ``tqdm.auto`` warns ("IProgress not
found", with a path of the machine) into every executed page. So the widget is used only where
ipywidgets is installed, and the text bar otherwise.
"""

from __future__ import annotations

import importlib.util

__all__ = ["progress_bar"]


def progress_bar(*args, **kwargs):
    """``tqdm(*args, **kwargs)``: the notebook widget where ipywidgets is installed, else the text bar."""
    if importlib.util.find_spec("ipywidgets") is not None:
        from tqdm.auto import tqdm
    else:
        from tqdm.std import tqdm
    return tqdm(*args, **kwargs)
