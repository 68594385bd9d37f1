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


_FENCE = re.compile(r"^\s*(```|~~~)")
_LINK = re.compile(r"(!?)\[([^\]]*)\]\(([^)\s]+)\)")


def _results_text(path: Path, here: Path) -> str:
    """A results file as MyST text for a page in directory ``here``: headings two levels down,
    images relative to the page, and relative links to other files (a ``.json`` beside the
    table, another results page) as download links, since those files are not pages of this
    site (a plain link to them would be a missing cross-reference, a warning that fails ``-W``)."""

    def relink(match):
        bang, text, target = match.groups()
        if re.match(r"^[a-z][a-z0-9+.-]*:|^#", target):  # a URL or an anchor: as it is
            return match.group(0)
        file = (path.parent / target.split("#")[0]).resolve()
        rel = os.path.relpath(file, here)
        if bang:
            return f"![{text}]({rel})"
        if file.is_file():
            return f"{{download}}`{text or file.name} <{rel}>`"
        return f"{text} (`{target}`)"

    lines, fenced = [], False
    for line in path.read_text().splitlines():
        if _FENCE.match(line):
            fenced = not fenced
        elif not fenced:
            if re.match(r"#{1,6}(\s|$)", line):
                line = "##" + line
            line = _LINK.sub(relink, line)
        lines.append(line)
    return "\n".join(lines)


def _include_results(app, docname, source):
    """Expand ```` ```{include-results} results/PATTERN ``` ```` into the text of each file of the
    repository that matches (sorted; see `_results_text`), so that a results file committed later
    appears without editing the page."""

    def expand(match):
        pattern = match.group(1)
        found = sorted(ROOT.glob(pattern))
        if not found:
            return f"*Not in this checkout yet: `{pattern}`.*"
        here = (DOCS / docname).parent
        for f in found:  # a changed results file rebuilds the page (Sphinx's own dependency)
            app.env.note_dependency(str(f))
        return "\n\n".join(_results_text(f, here) for f in found)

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
