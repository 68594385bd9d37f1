"""Sphinx configuration of the icjax documentation site.

Build (warnings are errors; what .ci/run does)::

    pip install -e ".[docs]"
    python -m sphinx -W --keep-going -b html docs docs/_build/html

The user guide's pages are MyST notebooks (``file_format: mystnb``): myst-nb executes every one
of them at each build (``nb_execution_mode = "force"``) and a cell that raises fails the build.
The docstrings' ``Examples`` run as doctests::

    python -m sphinx -W -b doctest -D nb_execution_mode=off docs docs/_build/doctest
"""

from __future__ import annotations

import doctest
import os
import re
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent

# One persistent JAX compilation cache for the build: the notebooks' kernels (which inherit this
# environment) and the doctests then compile each design's assembly and each closed loop once
# per build, not once per page. It lives in the build directory (never committed).
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(DOCS / "_build" / ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")

import icjax  # noqa: E402  (after the environment above: JAX reads it at import)

# -- project ----------------------------------------------------------------------------------
project = "icjax"
author = "the icjax authors"
copyright = "2026, the icjax authors"
release = icjax.__version__
version = ".".join(release.split(".")[:2])

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.doctest",
    "sphinx.ext.mathjax",
    "numpydoc",
    "myst_nb",
    "sphinx_copybutton",
]

exclude_patterns = ["_build", "**.ipynb_checkpoints", "README.md"]
templates_path = ["_templates"]
default_role = "py:obj"  # `name` in docstrings: a cross-reference where it resolves, code where not

# -- API reference ----------------------------------------------------------------------------
autosummary_generate = True  # stubs under api/generated/, rewritten at every build (not committed)
autosummary_imported_members = False
autodoc_member_order = "bysource"
autodoc_typehints = "none"  # the numpydoc sections state the types
numpydoc_show_class_members = False  # the class template lists members (no stub per method)
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False

# -- executed examples (myst-nb) --------------------------------------------------------------
nb_execution_mode = "force"  # every build runs every page: outputs never drift from the code
nb_execution_timeout = 300  # seconds per cell
nb_execution_raise_on_error = True  # a cell that raises fails the build
nb_execution_show_tb = True
nb_merge_streams = True
nb_execution_excludepatterns = []
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3
suppress_warnings = ["mystnb.unknown_mime_type"]

# -- doctests of the docstrings' Examples -----------------------------------------------------
doctest_global_setup = """
import jax
import numpy as np

import icjax

jax.config.update("jax_enable_x64", True)
np.set_printoptions(precision=4, suppress=True)
"""
doctest_default_flags = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE | doctest.DONT_ACCEPT_TRUE_FOR_1

# -- HTML ---------------------------------------------------------------------------------------
html_theme = "furo"
html_title = f"icjax {release}"
html_last_updated_fmt = None
copybutton_prompt_text = r">>> |\.\.\. "
copybutton_prompt_is_regexp = True


# -- checks -------------------------------------------------------------------------------------
def _check_api_complete(app):
    """Every name of ``icjax.__all__`` is in the API reference (a warning fails ``-W`` builds)."""
    from sphinx.util import logging

    text = (DOCS / "api" / "index.md").read_text()
    listed = set(re.findall(r"^\s*(?:icjax\.)?([A-Za-z_][A-Za-z0-9_]*)\s*$", text, flags=re.M))  # table and toctree lines
    missing = sorted(set(icjax.__all__) - listed)
    if missing:
        logging.getLogger(__name__).warning("api/index.md lacks these names of icjax.__all__: %s", ", ".join(missing))


_RESULTS = re.compile(r"^```\{include-results\}[ \t]+(\S+)[ \t]*\n```[ \t]*$", flags=re.M)


def _include_results(app, docname, source):
    """Expand ```` ```{include-results} results/PATTERN ``` ```` into a MyST ``{include}`` of each
    file of the repository that matches (sorted; their headings two levels down, their images
    relative to them), so that a results file committed later appears without editing the page."""

    def expand(match):
        pattern = match.group(1)
        found = sorted(ROOT.glob(pattern))
        if not found:
            return f"*Not in this checkout yet: `{pattern}`.*"
        here = (DOCS / docname).parent
        return "\n\n".join(
            f"```{{include}} {os.path.relpath(f, here)}\n:heading-offset: 2\n:relative-images:\n```" for f in found
        )

    source[0] = _RESULTS.sub(expand, source[0])


def _skip_tuple_fields(app, what, name, obj, skip, options):
    """NamedTuple fields ("Alias for field number 0"): their numpydoc ``Attributes`` say more."""
    if (getattr(obj, "__doc__", None) or "").startswith("Alias for field number"):
        return True
    return None


def setup(app):
    app.connect("builder-inited", _check_api_complete)
    app.connect("autodoc-skip-member", _skip_tuple_fields)
    app.connect("source-read", _include_results)
