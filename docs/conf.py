"""Sphinx configuration of the ttlqg documentation (``make docs``; CI builds it with warnings as errors)."""

from __future__ import annotations

import runpy
import sys
from importlib.metadata import version as installed_version
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FIGURES = Path(__file__).resolve().parent / "_generated"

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
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "_generated/*.h5"]
html_theme = "alabaster"
html_static_path: list[str] = []

autodoc_member_order = "bysource"
autodoc_typehints = "none"  # the numpydoc sections say the types, in words
autodoc_default_options = {"members": True, "show-inheritance": False}
numpydoc_show_class_members = False  # dataclass fields are in each class's Attributes section
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False

# The README's pages link to files of the repository (examples/, benchmarks/), which are
# not pages: they stay plain text here.
suppress_warnings = ["myst.xref_missing", "myst.header"]
myst_heading_anchors = 3


def _run_examples(app: object) -> None:
    """Run the two examples once per build: their figures are what the example pages show."""
    FIGURES.mkdir(exist_ok=True)
    for name in ("identify_your_telemetry", "close_a_loop_on_the_bench"):
        out = FIGURES / name
        if (out / ".done").exists():
            continue
        argv = sys.argv
        sys.argv = [name, "--out", str(out)]
        try:
            runpy.run_path(str(ROOT / "examples" / f"{name}.py"), run_name="__main__")
        finally:
            sys.argv = argv
        (out / ".done").touch()


def setup(app: object) -> None:
    app.connect("builder-inited", _run_examples)  # type: ignore[attr-defined]
