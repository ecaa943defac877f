"""Sphinx configuration of tpgen's documentation (``make docs``).

The pages are MyST markdown; the API reference is generated from the numpydoc
docstrings (autodoc + autosummary + numpydoc).  Figures quoted in the pages are written
into ``_generated/`` by ``docs/figures.py`` (run by ``make docs`` before this build), so
they are measured on the code being documented.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import tpgen  # noqa: E402

project = "tpgen"
author = "the tpgen developers"
copyright = "tpgen developers, MIT licence"
release = tpgen.__version__
version = tpgen.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "sphinx-mathjax-offline",                # MathJax shipped with the site: no CDN
    "numpydoc",
    "docstring_rest",                        # docs/docstring_rest.py
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
templates_path = ["_templates"]
exclude_patterns = ["_build", "_generated/*.md", "_generated/*.txt", "README.md"]

html_theme = "furo"
html_title = f"tpgen {release}"
html_static_path: list[str] = []

# MyST: markdown pages, `{include}` of the generated figures, heading anchors for links
myst_enable_extensions = ["colon_fence", "deflist", "substitution"]
myst_heading_anchors = 3

# the figures the pages quote inline ({{ name }}), measured by docs/figures.py
_FIGURES = Path(__file__).resolve().parent / "_generated" / "figures.json"
if not _FIGURES.exists():
    raise RuntimeError(f"{_FIGURES} is missing: run `python docs/figures.py` (make docs does)")
myst_substitutions = json.loads(_FIGURES.read_text(encoding="utf-8"))

# autodoc / autosummary / numpydoc
autosummary_generate = True
autosummary_ignore_module_all = False        # document what a module's __all__ exports
autodoc_default_options = {"members": True, "member-order": "bysource"}
autodoc_typehints = "none"                   # numpydoc's Parameters carry the types
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_attributes_as_param_list = True
numpydoc_xref_param_type = False
add_module_names = False
