"""Sphinx configuration: API reference from the docstrings, the example gallery, the guide pages.

Build offline with ``make -C docs html`` (or ``python -m sphinx -b html docs docs/_build/html``).
The gallery scripts in ``examples/`` are executed at build time in their quick mode
(``TOOLKIT_EXAMPLES_SMOKE=1``, set here), writing their files under ``docs/_build/examples_out``.
``TOOLKIT_DOCS_GALLERY=0`` skips executing them (the pages then show the code only).
Markdown pages (``capture.md``, ``performance.md``) are read with MyST when ``myst_parser`` is
installed, and shown as preformatted text otherwise.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))

# the gallery runs every example in its quick mode, headless, writing outside the source tree
os.environ.setdefault("TOOLKIT_EXAMPLES_SMOKE", "1")
os.environ.setdefault("TOOLKIT_EXAMPLES_OUT", str(DOCS / "_build" / "examples_out"))
os.environ.setdefault("MPLBACKEND", "Agg")

project = "toolkit"
author = "toolkit authors"
try:
    import toolkit

    release = version = getattr(toolkit, "__version__", "")
except Exception:  # the API pages will say what failed to import
    release = version = ""

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "sphinx.ext.doctest",
]

try:
    import sphinx_gallery  # noqa: F401

    extensions.append("sphinx_gallery.gen_gallery")
    HAVE_GALLERY = True
except ImportError:
    HAVE_GALLERY = False

try:
    import myst_parser  # noqa: F401

    extensions.append("myst_parser")
    HAVE_MYST = True
except ImportError:
    HAVE_MYST = False

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store", "auto_examples/*.ipynb", "auto_examples/*.py",
                    "auto_examples/*.zip", "auto_examples/*.json"]
templates_path = []
nitpicky = False
suppress_warnings = ["myst.header", "myst.xref_missing", "config.cache"]

# autodoc: members in source order, Google-style "Args:" sections (napoleon)
autodoc_default_options = {"members": True, "member-order": "bysource", "show-inheritance": True}
autodoc_typehints = "description"
autodoc_mock_imports = []
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_custom_sections = [("Call", "params_style"), ("Shapes", "params_style"), ("Derived", "params_style"),
                            ("Training hooks", "params_style")]

myst_enable_extensions = ["dollarmath"] if HAVE_MYST else []
myst_heading_anchors = 3

if HAVE_GALLERY:
    sphinx_gallery_conf = {
        "examples_dirs": str(ROOT / "examples"),
        "gallery_dirs": "auto_examples",
        "filename_pattern": r"/plot_",
        "plot_gallery": os.environ.get("TOOLKIT_DOCS_GALLERY", "1") != "0",
        "download_all_examples": False,
        "remove_config_comments": True,
        "abort_on_example_error": False,
        "only_warn_on_example_error": True,
        "image_scrapers": ("matplotlib",),
        "matplotlib_animations": False,
        "reset_modules": ("matplotlib",),
        "within_subsection_order": "FileNameSortKey",
        "show_memory": False,
        "min_reported_time": 1,
        "backreferences_dir": None,
        "reference_url": {},
    }

html_theme = "alabaster"
try:
    import furo  # noqa: F401

    html_theme = "furo"
except ImportError:
    pass
html_title = "toolkit: neural fields and NeRF"
html_static_path = []
html_show_sourcelink = False
mathjax_path = os.environ.get("TOOLKIT_DOCS_MATHJAX", "https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js")


def _markdown_fallback(app):
    """Without MyST, read ``.md`` pages as a title plus their text preformatted (no markup lost)."""
    from docutils import nodes
    from docutils.parsers import Parser

    class PlainMarkdownParser(Parser):
        supported = ("markdown", "md")

        def parse(self, inputstring, document):
            lines = inputstring.splitlines()
            title = next((ln.lstrip("# ").strip() for ln in lines if ln.startswith("#")), document.get("source", "page"))
            section = nodes.section(ids=[nodes.make_id(title)], names=[nodes.fully_normalize_name(title)])
            section += nodes.title(text=title)
            section += nodes.literal_block(inputstring, inputstring, language="markdown")
            document += section

    app.add_source_parser(PlainMarkdownParser)


def setup(app):
    if not HAVE_MYST:
        _markdown_fallback(app)
