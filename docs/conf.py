"""Sphinx configuration of sb3_bcq's documentation: ``make docs`` builds it into docs/_build/html.

The pages are Markdown (MyST); the parameters come from the docstrings (autodoc), so the package must be importable:
``make docs`` installs it with the ``docs`` extra into the project's .venv first.
"""

import sb3_bcq

project = "sb3_bcq"
author = "the sb3_bcq developers"
copyright = "2026, the sb3_bcq developers"
version = release = sb3_bcq.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]
source_suffix = {".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "**/__pycache__"]

# MyST: $...$ and $$...$$ math, ::: fences, anchors for headings down to ### so that page#section links resolve.
myst_enable_extensions = ["dollarmath", "colon_fence", "deflist"]
myst_heading_anchors = 3

# Parameters are the docstrings' :param: lines; signatures show the annotations as written.
autodoc_default_options = {"member-order": "bysource"}
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented"
autoclass_content = "class"

html_theme = "furo"
html_title = f"sb3_bcq {release}"


def _orphan_figure_tables(app, docname, source):
    # docs/figures/*/*.md are the tables `python -m sb3_bcq.experiments table` writes, reached from RESULTS.md's
    # links rather than from a table of contents: built, and marked as such.
    if docname.startswith("figures/"):
        source[0] = "---\norphan: true\n---\n" + source[0]


def setup(app):
    app.connect("source-read", _orphan_figure_tables)
