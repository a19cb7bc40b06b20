"""Sphinx configuration of the ttlqg documentation (``make docs``; CI builds it with warnings as errors).

The site follows the scientific-Python conventions: the PyData theme (numpy, scipy,
xarray), numpydoc, a copy button on code, the examples as a gallery (sphinx-gallery runs
them and shows their figures) and, where the build can reach the web (Read the Docs),
intersphinx links to numpy, scipy and python-control.
"""

from __future__ import annotations

import os
import sys
from importlib.metadata import version as installed_version
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))  # gallery_hooks, named by string below

project = "ttlqg"
author = "the ttlqg developers"
copyright = "2026, the ttlqg developers"
release = installed_version("ttlqg")
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "numpydoc",
    "myst_parser",
    "sphinx_copybutton",
    "sphinx_gallery.gen_gallery",
]
# Inventories are fetched over the network: Read the Docs (READTHEDOCS is set there) has
# it; a build machine that reaches only the package registries (CI here) does not try.
if os.environ.get("READTHEDOCS") or os.environ.get("TTLQG_DOCS_INTERSPHINX"):
    extensions.append("sphinx.ext.intersphinx")
intersphinx_mapping = {
    "python": ("https://docs.python.org/3", None),
    "numpy": ("https://numpy.org/doc/stable/", None),
    "scipy": ("https://docs.scipy.org/doc/scipy/", None),
    "control": ("https://python-control.readthedocs.io/en/latest/", None),
    "matplotlib": ("https://matplotlib.org/stable/", None),
}

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "_generated", "auto_examples/*.ipynb", "auto_examples/*.py", "auto_examples/*.zip"]

html_theme = "pydata_sphinx_theme"
html_title = "ttlqg"
html_static_path = ["_static"]
html_css_files = ["ttlqg.css"]  # the gallery's figures at the text's width
html_theme_options = {
    "navigation_with_keys": False,
    "show_toc_level": 2,
    "header_links_before_dropdown": 5,
}

autodoc_member_order = "bysource"
autodoc_typehints = "none"  # the numpydoc sections say the types, in words
autodoc_default_options = {"members": True, "show-inheritance": False}
numpydoc_show_class_members = False  # dataclass fields are in each class's Attributes section
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False

copybutton_prompt_text = r">>> |\.\.\. |\$ "
copybutton_prompt_is_regexp = True

# The README's pages link to files of the repository (examples/, benchmarks/), which are
# not pages: they stay plain text here.
suppress_warnings = ["myst.xref_missing", "myst.header"]
myst_heading_anchors = 3

EXECUTED = ("identify_your_telemetry", "close_a_loop_on_the_bench")
"""The examples the gallery runs (the others are shown, not run: a driver, a long paper run, a data writer)."""

sphinx_gallery_conf = {
    "examples_dirs": str(ROOT / "examples"),
    "gallery_dirs": "auto_examples",
    "filename_pattern": r"/(" + "|".join(EXECUTED) + r")\.py$",
    "ignore_pattern": r"__init__\.py",
    "reset_argv": "gallery_hooks.arguments",
    "image_scrapers": ("gallery_hooks.written_figures",),
    "abort_on_example_error": True,
    "download_all_examples": False,
    "remove_config_comments": True,
    "show_memory": False,
    "plot_gallery": "True",
}
